"""Segment writes one coloured material per label and a face attribute, from a humanoid armature or by the
network; Show Cage shows a closed cage."""

import bpy
import numpy as np
import pytest
import rigs

import cagenet_engine
from cagenet_addon import core, scene_io
from cagenet_addon.properties import SEG_CHECKPOINT_ENV, settings_from_context


def segment_labels(obj):
    """(p,) int32: the 'cagenet_segment' label of every polygon of the object."""
    labels = np.empty(len(obj.data.polygons), dtype=np.int32)
    obj.data.attributes[scene_io.SEGMENT_ATTRIBUTE].data.foreach_get("value", labels)
    return labels


def test_segment_assigns_a_labelled_material_to_every_face(checkpoints, capfd):
    from cagenet_engine import SEGMENT_LABELS

    armature, meshes = rigs.make_character()
    # Segment By Network: the network runs although the armature is active and humanoid
    bpy.context.scene.cagenet_skin.segment_by = "NETWORK"
    rigs.select([*meshes, armature], armature)
    assert bpy.ops.object.cagenet_segment() == {"FINISHED"}
    output = capfd.readouterr().out
    assert "untrained" in output and "Segmented 8 objects" in output and "by the network in" in output
    assert "not used" not in output  # the armature was left aside as asked, not for a fault
    materials = [bpy.data.materials[scene_io.SEGMENT_MATERIAL_PREFIX + label] for label in SEGMENT_LABELS]
    colours = {tuple(np.round(m.diffuse_color[:3], 3)) for m in materials}
    assert len(colours) == len(SEGMENT_LABELS)
    for obj in meshes:
        labels = segment_labels(obj)
        assert labels.min() >= 0 and labels.max() < len(SEGMENT_LABELS), obj.name
        names = [obj.data.materials[p.material_index].name for p in obj.data.polygons]
        assert names == [materials[label].name for label in labels], obj.name


def test_segment_labels_a_humanoid_from_its_armature_with_no_network(monkeypatch, tmp_path, capfd):
    from cagenet_engine import SEGMENT_LABELS

    # no segmentation checkpoint to read: a run that reached the network would fail
    monkeypatch.setenv(SEG_CHECKPOINT_ENV, str(tmp_path / "missing"))
    # with IK pole targets outside the mesh (left out of the labelling), posed by an action (the rest
    # pose is read)
    armature, meshes = rigs.make_character(bones={**rigs.HUMANOID_BONES, **rigs.POLE_TARGETS})
    rigs.pose_with_action(armature)
    for obj in meshes:  # deformed through Armature modifiers; the sword is bone-parented
        if obj.parent is None:
            obj.modifiers.new("Armature", "ARMATURE").object = armature
    assert bpy.context.scene.cagenet_skin.segment_by == "ARMATURE"  # the default
    rigs.select(meshes, meshes[0])  # the armature is not selected: Segment finds it on the meshes
    assert bpy.ops.object.cagenet_segment() == {"FINISHED"}
    output = capfd.readouterr().out
    assert "Segmented 8 objects" in output and "from armature 'Rig' in" in output, output
    assert "untrained" not in output and "not used" not in output
    with core.rest_position([armature]):
        heights = np.concatenate(
            [[(obj.matrix_world @ p.center).z for p in obj.data.polygons] for obj in meshes]
        )
    labels = np.concatenate([segment_labels(obj) for obj in meshes])
    # the top of the head (it reaches 1.92) is head, the soles (at 0) are feet
    assert (labels[heights > 1.8] == SEGMENT_LABELS.index("head")).all()
    assert (labels[heights < 0.03] == SEGMENT_LABELS.index("foot")).all()
    assert set(labels.tolist()) == set(range(len(SEGMENT_LABELS)))  # every bone label is on the mesh
    report = core.segment(meshes, settings_from_context(bpy.context), armature=armature)
    assert report.method == "armature" and report.warnings == []


@pytest.mark.parametrize(
    ("case", "reason"),
    [
        ("two bones", "the armature is not humanoid: no arm chain on side L"),
        ("centimetres", "2 of 2 bones lie entirely outside the mesh's bounding box"),
        ("no deform bones", "it has no deform bones (Bone properties > Deform)"),
    ],
)
def test_segment_falls_back_on_the_network_and_says_why(checkpoints, capfd, case, reason):
    armature = rigs.make_armature(bones=rigs.TWO_BONE_CHAIN)
    if case == "centimetres":  # bones in centimetres on a mesh in metres: another frame
        armature.scale = (100.0, 100.0, 100.0)
    elif case == "no deform bones":
        for bone in armature.data.bones:
            bone.use_deform = False
    tube = rigs.mesh_object("Tube", *rigs.capsule(0.1, (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)))
    rigs.select([tube, armature], armature)
    assert bpy.ops.object.cagenet_segment() == {"FINISHED"}
    output = capfd.readouterr().out
    warnings = [line for line in output.splitlines() if "not used" in line]
    assert len(warnings) == 1, output
    assert f"Armature 'Rig' not used, so the network segmented the meshes: {reason}" in warnings[0]
    assert "untrained" in output and "Segmented 1 objects" in output and "by the network in" in output


def test_segment_armature_is_the_chosen_one_else_the_one_the_meshes_name():
    armature, meshes = rigs.make_character()
    other = rigs.make_armature("Other")
    body, head = bpy.data.objects["Body"], bpy.data.objects["Head"]
    assert core.segment_armature(other, meshes) is other  # the active or selected one comes first
    assert core.segment_armature(None, [body, head]) is None  # they name no armature
    assert core.segment_armature(None, meshes) is armature  # the sword's bone parent
    body.modifiers.new("Armature", "ARMATURE").object = armature
    assert core.segment_armature(None, [body, head]) is armature  # an Armature modifier
    holder = bpy.data.objects.new("Holder", None)
    bpy.context.scene.collection.objects.link(holder)
    holder.parent, head.parent = other, holder
    assert core.segment_armature(None, [head]) is other  # a parent at any depth
    assert core.segment_armature(None, meshes) is None  # two different armatures


def test_segment_twice_reuses_materials_and_slots(checkpoints):
    _, meshes = rigs.make_character()
    rigs.select(meshes[:2], meshes[0])
    bpy.ops.object.cagenet_segment()
    n_materials, n_slots = len(bpy.data.materials), len(meshes[0].data.materials)
    bpy.ops.object.cagenet_segment()
    assert (len(bpy.data.materials), len(meshes[0].data.materials)) == (n_materials, n_slots)


def closed_manifold(obj):
    """True when every edge of the mesh is shared by exactly two faces."""
    faces = np.array([p.vertices[:] for p in obj.data.polygons])
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return bool((counts == 2).all())


def test_show_cage_makes_one_wireframe_cage_around_the_selection(checkpoints):
    import igl

    armature, meshes = rigs.make_character()
    rigs.select([*meshes, armature], armature)
    assert bpy.ops.object.cagenet_show_cage() == {"FINISHED"}
    cages = [o for o in bpy.data.objects if o.get(scene_io.CAGE_MARKER)]
    assert len(cages) == 1
    cage = cages[0]
    assert cage.display_type == "WIRE" and cage.hide_render and cage.show_in_front
    # Cage Faces 0 (the default): the budget the skinning checkpoint records (the test one: 2000), up to twice
    budget = cagenet_engine.trained_cage_faces(checkpoints[0])
    assert budget == 2000 and 0 < len(cage.data.polygons) <= 2 * budget
    assert closed_manifold(cage)
    mesh_points = scene_io.merge_objects(meshes).vertices
    cage_points, cage_faces = scene_io.mesh_world_arrays(cage)
    assert (cage_points.min(axis=0) < mesh_points.min(axis=0)).all()
    assert (cage_points.max(axis=0) > mesh_points.max(axis=0)).all()
    # What the cage says about itself holds: every vertex of the character is inside it (winding >= 0.5).
    winding = igl.fast_winding_number(cage_points, cage_faces, mesh_points)
    assert cage["encloses"] is True and winding.min() >= 0.5
    assert abs(cage["min_winding"] - winding.min()) < 0.01
    assert cage["eps"] >= 0.01 - 1e-9
    # Asked again, it replaces the first cage, and the cage is never part of the next selection.
    rigs.select([*meshes, cage, armature], armature)
    assert bpy.ops.object.cagenet_show_cage() == {"FINISHED"}
    assert len([o for o in bpy.data.objects if o.get(scene_io.CAGE_MARKER)]) == 1


def test_show_cage_needs_no_armature_and_reports_the_cage(capfd):
    _, meshes = rigs.make_character()
    rigs.select(meshes[:1], meshes[0])
    assert bpy.ops.object.cagenet_show_cage() == {"FINISHED"}
    assert "Cage 'CageSkin Cage':" in capfd.readouterr().out


@pytest.mark.parametrize("operator", ["cagenet_segment", "cagenet_show_cage"])
def test_cage_object_alone_is_not_a_target(operator):
    bpy.data.objects.remove(bpy.data.objects["Cube"])
    _, meshes = rigs.make_character()
    rigs.select(meshes[:1], meshes[0])
    bpy.ops.object.cagenet_show_cage()
    cage = next(o for o in bpy.data.objects if o.get(scene_io.CAGE_MARKER))
    rigs.select([cage], cage)
    with pytest.raises(RuntimeError, match="No mesh"):
        getattr(bpy.ops.object, operator)()


def test_segment_colours_cover_every_label():
    from cagenet_engine import SEGMENT_LABELS

    assert len(core.SEGMENT_COLOURS) == len(SEGMENT_LABELS)
