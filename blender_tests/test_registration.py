"""Registration is symmetric: unregister leaves no class or property behind, and register works again."""

import bpy
import pytest
import rigs

import cagenet_addon
from cagenet_addon import operators, panel, preview, properties

OPERATOR_IDS = ("cagenet_skin", "cagenet_segment", "cagenet_preview", "cagenet_show_cage")
CLASSES = (*properties.CLASSES, *operators.CLASSES, preview.CAGENET_OT_preview, panel.CAGENET_PT_cage_skin)


def registered_class_names():
    return {cls.__name__ for cls in CLASSES if cls.is_registered}


def operator_registered(identifier):
    try:
        getattr(bpy.ops.object, identifier).get_rna_type()
    except KeyError:
        return False
    return True


def test_registered_state_has_everything():
    assert registered_class_names() == {cls.__name__ for cls in CLASSES}
    assert all(operator_registered(op) for op in OPERATOR_IDS)
    assert isinstance(bpy.context.scene.cagenet_skin, properties.CAGENET_PG_settings)


def test_unregister_removes_everything_and_register_restores_it():
    cagenet_addon.unregister()
    try:
        assert registered_class_names() == set()
        assert not any(operator_registered(op) for op in OPERATOR_IDS)
        assert not hasattr(bpy.types.Scene, "cagenet_skin")
    finally:
        cagenet_addon.register()
    test_registered_state_has_everything()


def test_every_setting_and_operator_has_a_tooltip():
    settings = properties.CAGENET_PG_settings.bl_rna.properties
    names = [p.identifier for p in settings if p.identifier not in ("rna_type", "name")]
    assert len(names) == 11
    for name in names:
        assert len(settings[name].description) > 20, name
    for cls in (*operators.CLASSES, preview.CAGENET_OT_preview):
        assert len(cls.bl_description) > 20 and "\n" not in cls.bl_description, cls.bl_idname
        assert {"REGISTER", "UNDO"} <= cls.bl_options, cls.bl_idname


def test_defaults_match_the_paper_the_engine_and_game_engines():
    import inspect

    import cagenet_engine

    props = bpy.context.scene.cagenet_skin
    defaults = properties.SkinSettings()
    assert (defaults.cage_faces, defaults.eps, defaults.max_influences) == (0, 0.01, 8)
    # SkinSettings writes the engine's rigging defaults out (reading them would load the engine at
    # registration): they must stay the engine's, the post-processing the evaluation measures as "ours,
    # add-on defaults" (training/evaluate.py)
    assert (defaults.max_influences, defaults.prune_threshold) == (
        cagenet_engine.RIGGING_MAX_INFLUENCES,
        cagenet_engine.RIGGING_PRUNE_THRESHOLD,
    )
    assert defaults.eps == inspect.signature(cagenet_engine.skin_weights).parameters["eps"].default
    # the Skin methods are written out too: the engine's default and names, in its order
    assert defaults.method == cagenet_engine.DEFAULT_SKIN_METHOD
    assert tuple(identifier for identifier, _, _ in properties.SKIN_METHODS) == cagenet_engine.SKIN_METHODS
    method = properties.CAGENET_PG_settings.bl_rna.properties["method"]
    assert tuple(item.identifier for item in method.enum_items) == cagenet_engine.SKIN_METHODS
    # Segment from a humanoid armature unless told to use the network
    segment_by = properties.CAGENET_PG_settings.bl_rna.properties["segment_by"]
    assert [item.identifier for item in segment_by.enum_items] == ["ARMATURE", "NETWORK"]
    assert defaults.segment_by == "ARMATURE"
    for name in properties.CAGENET_PG_settings.__annotations__:
        expected = getattr(defaults, name)
        if isinstance(expected, float):  # FloatProperty stores float32
            expected = pytest.approx(expected, rel=1e-6)
        assert getattr(props, name) == expected, name


class RecordingLayout:
    """Stands in for a UILayout: records operator and prop calls so a test can check their names."""

    def __init__(self, calls):
        self.calls = calls
        self.scale_y, self.use_property_split, self.use_property_decorate = 1.0, False, True

    def column(self, **_):
        return self

    def operator(self, identifier, **options):
        self.calls.append(("operator", identifier, options.get("text")))

    def prop(self, data, name, **_):
        self.calls.append(("prop", name, data))


def test_panel_draws_every_button_and_setting():
    calls = []
    drawer = type("Drawer", (), {"layout": RecordingLayout(calls)})()
    panel.CAGENET_PT_cage_skin.draw(drawer, bpy.context)
    buttons = [identifier for kind, identifier, _ in calls if kind == "operator"]
    assert buttons == [
        f"object.{op}" for op in ("cagenet_skin", "cagenet_segment", "cagenet_preview", "cagenet_show_cage")
    ]
    settings = [name for kind, name, _ in calls if kind == "prop"]
    assert set(settings) == set(properties.CAGENET_PG_settings.__annotations__)
    assert settings[0] == "method"  # the first setting: it decides which of the others Skin uses
    armature = rigs.make_armature()
    rigs.select([armature], armature)
    bpy.ops.object.cagenet_preview(action="START")
    calls.clear()
    panel.CAGENET_PT_cage_skin.draw(drawer, bpy.context)
    assert ("operator", "object.cagenet_preview", "Stop Preview") in calls


def test_panel_draws_in_the_sidebar():
    assert panel.CAGENET_PT_cage_skin.bl_space_type == "VIEW_3D"
    assert panel.CAGENET_PT_cage_skin.bl_region_type == "UI"
    assert panel.CAGENET_PT_cage_skin.bl_category == "Cage Skin"
