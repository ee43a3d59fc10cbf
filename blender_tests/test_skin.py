"""Skin on a multi-object character with wild parts, through the operator, on the real engine path.

The checkpoint is the untrained test one (conftest.py): these tests check what Skin writes into the
scene (groups, sums, influences, modifier, parent, deformation, locks, modes, posed rigs, bones outside
the mesh, cancel), not weight quality.
"""

import threading
import time
from pathlib import Path
from types import SimpleNamespace

import bpy
import numpy as np
import pytest
import rigs
from test_preview import evaluated_world_vertices

import cagenet_engine
from cagenet_addon import core, operators, scene_io
from cagenet_addon.properties import SKIN_CHECKPOINT_ENV, settings_from_context


def bone_weights(obj):
    """(n, B) stored weights of the deform-bone groups and (n,) count of groups per vertex."""
    weights = scene_io.read_group_weights(obj, rigs.DEFORM_BONES)
    counts = np.array([len(v.groups) for v in obj.data.vertices])
    return weights, counts


@pytest.fixture
def skinned(checkpoints, capfd):
    """The character skinned with defaults: (armature, meshes, world positions before, printed reports)."""
    armature, meshes = rigs.make_character()
    before = {o.name: scene_io.mesh_world_arrays(o)[0] for o in meshes}
    rigs.select([*meshes, armature], armature)
    assert bpy.ops.object.cagenet_skin() == {"FINISHED"}
    return armature, meshes, before, capfd.readouterr().out


def test_every_mesh_gets_a_group_per_deform_bone_summing_to_one(skinned):
    armature, meshes, _, _ = skinned
    max_influences = bpy.context.scene.cagenet_skin.max_influences
    for obj in meshes:
        assert {g.name for g in obj.vertex_groups} == set(rigs.DEFORM_BONES), obj.name
        weights, counts = bone_weights(obj)
        np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-5, err_msg=obj.name)
        assert counts.max() <= max_influences and counts.min() >= 1, obj.name
        np.testing.assert_array_equal(counts, (weights > 0).sum(axis=1))  # no zero weight is stored


def test_armature_modifier_and_parent_keep_every_part_in_place(skinned):
    armature, meshes, before, _ = skinned
    bpy.context.view_layer.update()
    for obj in meshes:
        modifiers = [m for m in obj.modifiers if m.type == "ARMATURE"]
        assert len(modifiers) == 1 and modifiers[0].object == armature, obj.name
        assert obj.parent == armature and obj.parent_type == "OBJECT", obj.name
        np.testing.assert_allclose(scene_io.mesh_world_arrays(obj)[0], before[obj.name], atol=1e-5)
        np.testing.assert_allclose(evaluated_world_vertices(obj), before[obj.name], atol=1e-4)


def test_posing_the_armature_moves_every_part(skinned):
    armature, meshes, before, _ = skinned
    # Every deform bone descends from the control bone, so moving it carries every weighted vertex along
    # by exactly the same offset when each vertex's weights sum to 1.
    armature.pose.bones["root_ctrl"].location = (0.0, 0.2, 0.0)
    for obj in meshes:
        moved = np.linalg.norm(evaluated_world_vertices(obj) - before[obj.name], axis=1)
        np.testing.assert_allclose(moved, 0.2, atol=1e-4, err_msg=obj.name)


def test_skin_at_its_defaults_uses_bone_heat_and_reads_no_checkpoint(skinned):
    *_, output = skinned
    assert bpy.context.scene.cagenet_skin.method == cagenet_engine.DEFAULT_SKIN_METHOD == "heat"
    assert "Skinned 8 objects" in output and "11 bones of 'Rig' by Bone Heat" in output
    assert "untrained" not in output  # the untrained test checkpoint is set, and bone heat never reads it


def test_untrained_checkpoint_is_reported_as_such_by_the_network_method(checkpoints, capfd):
    armature, meshes = rigs.make_character()
    bpy.context.scene.cagenet_skin.method = "network"
    rigs.select([*meshes, armature], armature)
    assert bpy.ops.object.cagenet_skin() == {"FINISHED"}
    output = capfd.readouterr().out
    assert "Warning:" in output and "untrained" in output
    assert "Skinned 8 objects" in output and "11 bones of 'Rig' by Network" in output


# Stages each method reports to the progress callback, in order, between the add-on's own.
ENGINE_STAGES = {
    "heat": ["validate", "heat", "postprocess"],
    "network": ["validate", "cage", "operators", "features", "network", "mapping", "postprocess"],
}


@pytest.mark.parametrize("method", ["heat", "network"])
def test_skin_computes_what_the_engine_computes_by_the_chosen_method(checkpoints, method):
    armature, meshes = rigs.make_character()
    if method != "heat":  # heat is the default
        bpy.context.scene.cagenet_skin.method = method
    settings = settings_from_context(bpy.context)
    assert settings.method == method
    run = core.prepare_skin(armature, meshes, settings)
    stages = []
    run.compute(lambda stage, fraction: stages.append(stage))
    assert [s for s in dict.fromkeys(stages) if s in core.ENGINE_STAGE_LABELS] == ENGINE_STAGES[method]
    assert run.report.method == method
    expected, info = cagenet_engine.skin_weights(
        run.merged.vertices,
        run.merged.faces,
        cagenet_engine.Skeleton(run.names, run.heads, run.tails, run.parents),
        part_ids=run.merged.part_ids,
        eps=settings.eps,  # the panel's float32 0.01: the network's cage depends on it
        max_influences=settings.max_influences,
        prune_threshold=settings.prune_threshold,
        rigid_parts=settings.rigid_parts,
        checkpoint=settings.skin_checkpoint,
        method=method,
        return_info=True,
    )
    assert info["method"] == method and ("cage" in info) == (method == "network")
    np.testing.assert_allclose(run.weights, expected, rtol=0.0, atol=1e-6)


def test_with_nothing_selected_but_the_armature_it_skins_the_meshes_it_parents(skinned, capfd):
    armature, meshes, _, _ = skinned
    for obj in meshes:
        obj.vertex_groups.clear()
    rigs.select([armature], armature)
    assert bpy.ops.object.cagenet_skin() == {"FINISHED"}
    assert all(len(obj.vertex_groups) == len(rigs.DEFORM_BONES) for obj in meshes)


def _character_with_the_head_locked_on(bone):
    """rigs.make_character() with a vertex group `bone` on every vertex of the Head at 0.25, locked."""
    armature, meshes = rigs.make_character()
    head = bpy.data.objects["Head"]
    locked = head.vertex_groups.new(name=bone)
    locked.add(list(range(len(head.data.vertices))), 0.25, "REPLACE")
    locked.lock_weight = True
    return armature, meshes, head


def test_locked_groups_and_other_groups_are_left_untouched(checkpoints):
    # a group the head's own weights do not need: bone heat (and Rigid Parts) put the whole Head on "head"
    armature, meshes, head = _character_with_the_head_locked_on("spine")
    custom = head.vertex_groups.new(name="cloth_pin")
    custom.add([0, 1, 2], 0.7, "REPLACE")
    rigs.select([*meshes, armature], armature)
    assert bpy.ops.object.cagenet_skin() == {"FINISHED"}
    weights, _ = bone_weights(head)
    np.testing.assert_allclose(weights[:, rigs.DEFORM_BONES.index("spine")], 0.25, atol=1e-6)
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-5)  # the others fill the remaining 0.75
    np.testing.assert_allclose(scene_io.read_group_weights(head, ["cloth_pin"])[:3, 0], 0.7, atol=1e-6)


def test_a_group_locked_below_one_where_all_the_weight_goes_is_filled_by_the_other_bones(checkpoints):
    # bone heat and Rigid Parts put the whole Head on "head": locked at 0.25 there, the other 0.75 must
    # come from a run without "head" (the neck and spine), not be left missing
    armature, meshes, head = _character_with_the_head_locked_on("head")
    rigs.select([*meshes, armature], armature)
    assert bpy.ops.object.cagenet_skin() == {"FINISHED"}
    weights, _ = bone_weights(head)
    np.testing.assert_allclose(weights[:, rigs.DEFORM_BONES.index("head")], 0.25, atol=1e-6)
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-5)
    body, _ = bone_weights(bpy.data.objects["Body"])
    np.testing.assert_allclose(body.sum(axis=1), 1.0, atol=1e-5)  # no lock there: weights as without one


def test_add_mode_adds_onto_existing_weights_then_normalises(checkpoints):
    armature, meshes = rigs.make_character()
    body = bpy.data.objects["Body"]
    n = len(body.data.vertices)
    body.vertex_groups.new(name="spine").add(list(range(n)), 1.0, "REPLACE")
    bpy.context.scene.cagenet_skin.write_mode = "ADD"
    bpy.context.scene.cagenet_skin.max_influences = 0
    rigs.select([*meshes, armature], armature)
    assert bpy.ops.object.cagenet_skin() == {"FINISHED"}
    weights, _ = bone_weights(body)
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-5)
    assert weights[:, rigs.DEFORM_BONES.index("spine")].min() >= 0.5 - 1e-6  # (1 + w) / 2 >= 1/2


def test_modifiers_and_shape_keys_are_named_in_warnings(checkpoints, capfd):
    armature, meshes = rigs.make_character()
    bpy.data.objects["Head"].modifiers.new("Smooth Head", "SUBSURF")
    bpy.data.objects["Body"].shape_key_add(name="Basis")
    rigs.select([*meshes, armature], armature)
    assert bpy.ops.object.cagenet_skin() == {"FINISHED"}
    output = capfd.readouterr().out
    assert "'Head': modifiers Smooth Head are ignored; the weights are computed on the base mesh" in output
    assert "'Body' has shape keys: the weights are computed on the Basis shape" in output


def test_all_bones_setting_skins_control_bones_too(checkpoints):
    armature, meshes = rigs.make_character()
    bpy.context.scene.cagenet_skin.deform_only = False
    rigs.select([*meshes, armature], armature)
    assert bpy.ops.object.cagenet_skin() == {"FINISHED"}
    assert "root_ctrl" in meshes[0].vertex_groups


SHIPPED_SKIN = Path(cagenet_engine.__file__).resolve().parent / "checkpoints" / "skin.npz"


@pytest.mark.skipif(SHIPPED_SKIN.is_file(), reason="a trained checkpoint ships: covered by the next test")
def test_without_a_shipped_checkpoint_the_network_says_so_and_writes_nothing(monkeypatch):
    monkeypatch.delenv(SKIN_CHECKPOINT_ENV, raising=False)
    armature, meshes = rigs.make_character()
    bpy.context.scene.cagenet_skin.method = "network"
    rigs.select([*meshes, armature], armature)
    with pytest.raises(
        RuntimeError, match="no trained skinning checkpoint ships with this copy of Cage Skin"
    ):
        bpy.ops.object.cagenet_skin()
    assert all(len(o.vertex_groups) == 0 and len(o.modifiers) == 0 for o in meshes)


@pytest.mark.parametrize(
    "method",
    [
        "heat",
        pytest.param(
            "network",
            marks=pytest.mark.skipif(
                not SHIPPED_SKIN.is_file(), reason="needs the trained cagenet_engine/checkpoints/skin"
            ),
        ),
    ],
)
def test_bone_heat_and_the_shipped_checkpoint_give_each_limb_its_own_bones(monkeypatch, method):
    monkeypatch.delenv(SKIN_CHECKPOINT_ENV, raising=False)  # every setting but the method at its default
    armature, meshes = rigs.make_character()
    bpy.context.scene.cagenet_skin.method = method
    rigs.select([*meshes, armature], armature)
    assert bpy.ops.object.cagenet_skin() == {"FINISHED"}
    expected = {
        "Arm.L": ({"upper_arm.L", "lower_arm.L"}, None),
        "Arm.R": ({"upper_arm.R", "lower_arm.R"}, None),
        "Head": ({"head"}, None),
        "Legs": ({"thigh.L", "shin.L"}, 0),  # the left leg: vertices with x > 0
    }
    for part, (bones, left_only) in expected.items():
        obj = bpy.data.objects[part]
        weights, _ = bone_weights(obj)
        if left_only is not None:
            weights = weights[scene_io.mesh_world_arrays(obj)[0][:, 0] > left_only]
        dominant = np.array(rigs.DEFORM_BONES)[weights.argmax(axis=1)]
        share = np.isin(dominant, sorted(bones)).mean()
        assert share >= 0.8, f"{part}: only {share:.0%} of vertices are dominated by {sorted(bones)}"


def user_state(armature):
    """What the user sees of an armature's animation: action, frame, Pose Position, every bone's pose."""
    animation = armature.animation_data
    return {
        "action": animation.action.name if animation is not None and animation.action else None,
        "frame": bpy.context.scene.frame_current,
        "pose_position": armature.data.pose_position,
        "pose": {bone.name: np.array(bone.matrix_basis) for bone in armature.pose.bones},
    }


def assert_same_user_state(after, before):
    assert {k: v for k, v in after.items() if k != "pose"} == {k: v for k, v in before.items() if k != "pose"}
    for name, matrix in before["pose"].items():
        np.testing.assert_array_equal(after["pose"][name], matrix, err_msg=name)


def posed_character():
    """The test character posed by an action at frame 1, plus an unkeyed change on top of it (which any
    re-evaluation of the action would undo), as an imported animated character arrives."""
    armature, meshes = rigs.make_character()
    rigs.pose_with_action(armature)
    armature.pose.bones["spine"].location = (0.0, 0.0, 0.03)
    return armature, meshes


def all_weights(meshes):
    return {obj.name: bone_weights(obj)[0] for obj in meshes}


def test_a_posed_armature_is_skinned_in_its_rest_pose_and_left_as_it_was(checkpoints):
    armature, meshes = rigs.make_character()
    rest_vertices = {o.name: scene_io.mesh_world_arrays(o)[0] for o in meshes}
    rigs.select([*meshes, armature], armature)
    assert bpy.ops.object.cagenet_skin() == {"FINISHED"}
    at_rest = all_weights(meshes)

    bpy.ops.wm.read_homefile(app_template="")
    armature, meshes = posed_character()
    sword = bpy.data.objects["Sword"]  # parented to the posed right forearm: shown away from its rest place
    assert np.abs(scene_io.mesh_world_arrays(sword)[0] - rest_vertices["Sword"]).max() > 0.1
    before = user_state(armature)
    rigs.select([*meshes, armature], armature)
    assert bpy.ops.object.cagenet_skin() == {"FINISHED"}
    assert_same_user_state(user_state(armature), before)
    for name, weights in all_weights(meshes).items():
        np.testing.assert_allclose(weights, at_rest[name], atol=1e-6, err_msg=name)
    # Skinned in the rest pose, the sword (now moved by its weights) sits at its rest place at rest.
    armature.data.pose_position = "REST"
    np.testing.assert_allclose(evaluated_world_vertices(sword), rest_vertices["Sword"], atol=1e-5)


def test_an_animated_gltf_character_as_blenders_importer_leaves_it_is_skinned(checkpoints, tmp_path, capfd):
    """The issue's case: an animated .glb with IK pole targets, just imported, skinned with its pose kept."""
    bpy.data.objects.remove(bpy.data.objects["Cube"])
    armature, _ = rigs.make_character(bones={**rigs.CHARACTER_BONES, **rigs.POLE_TARGETS})
    rigs.pose_with_action(armature)
    path = tmp_path / "hero.glb"
    bpy.ops.export_scene.gltf(filepath=str(path), export_format="GLB")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=str(path))
    armature = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    bone_shapes = {b.custom_shape for b in armature.pose.bones}  # the importer's Icosphere
    meshes = [o for o in bpy.data.objects if o.type == "MESH" and o not in bone_shapes]
    identity = np.eye(4)
    posed = [b.name for b in armature.pose.bones if not np.allclose(np.array(b.matrix_basis), identity)]
    assert bpy.data.objects["Sword"].parent_type == "BONE"
    assert len(meshes) == 8 and posed  # the importer leaves the first frame of the animation on the bones
    before = user_state(armature)
    rigs.select([*meshes, armature], armature)
    assert bpy.ops.object.cagenet_skin() == {"FINISHED"}
    assert_same_user_state(user_state(armature), before)
    assert "'PoleTarget.L', 'PoleTarget.R'" in capfd.readouterr().out  # skipped, with the one warning
    bones = [b.name for b in armature.data.bones]  # the importer marks every bone Deform
    for obj in meshes:
        weights = scene_io.read_group_weights(obj, bones)
        np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-5, err_msg=obj.name)
        assert not scene_io.read_group_weights(obj, list(rigs.POLE_TARGETS)).any(), obj.name


def test_segment_reads_a_posed_rig_in_its_rest_pose_and_leaves_it_posed(checkpoints):
    armature, meshes = rigs.make_character()
    at_rest = scene_io.merge_objects(meshes).vertices
    rigs.pose_with_action(armature)
    before = user_state(armature)
    settings = settings_from_context(bpy.context)
    np.testing.assert_allclose(core.prepare_segment(meshes, settings).merged.vertices, at_rest, atol=1e-6)
    assert np.abs(scene_io.merge_objects(meshes).vertices - at_rest).max() > 0.1  # the sword, posed
    rigs.select(meshes, meshes[0])
    assert bpy.ops.object.cagenet_segment() == {"FINISHED"}
    assert_same_user_state(user_state(armature), before)


def test_bones_outside_the_mesh_get_empty_groups_and_one_warning(checkpoints, capfd):
    armature, meshes = rigs.make_character(bones={**rigs.CHARACTER_BONES, **rigs.POLE_TARGETS})
    rigs.select([*meshes, armature], armature)
    assert bpy.ops.object.cagenet_skin() == {"FINISHED"}
    output = capfd.readouterr().out
    warnings = [line for line in output.splitlines() if "lie outside the mesh" in line]
    assert len(warnings) == 1, output
    assert (
        "2 bones lie outside the mesh, so Skin gave them no weight: 'PoleTarget.L', 'PoleTarget.R'"
        in (warnings[0])
    )
    assert "untick Deform on them" in warnings[0]
    assert f"{len(rigs.DEFORM_BONES)} bones of 'Rig'" in output
    for obj in meshes:
        assert {g.name for g in obj.vertex_groups} == {*rigs.DEFORM_BONES, *rigs.POLE_TARGETS}, obj.name
        assert not scene_io.read_group_weights(obj, list(rigs.POLE_TARGETS)).any(), obj.name
        weights, _ = bone_weights(obj)
        np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-5, err_msg=obj.name)
    # As the warning says: with Deform unticked on them, Skin runs without it.
    for name in rigs.POLE_TARGETS:
        armature.data.bones[name].use_deform = False
    assert bpy.ops.object.cagenet_skin() == {"FINISHED"}
    assert "lie outside the mesh" not in capfd.readouterr().out


def skin_fingerprint(meshes):
    """What Skin may write on the meshes: groups with their weights, modifiers, parents."""
    return {
        o.name: (
            [g.name for g in o.vertex_groups],
            [m.type for m in o.modifiers],
            o.parent,
            o.parent_type,
            scene_io.read_group_weights(o, [g.name for g in o.vertex_groups]).tobytes(),
        )
        for o in meshes
    }


@pytest.mark.parametrize("method", ["heat", "network"])
def test_a_progress_callback_that_raises_cancels_before_any_write(checkpoints, method):
    armature, meshes = posed_character()
    meshes[0].vertex_groups.new(name="spine").add([0, 1], 0.5, "REPLACE")
    bpy.context.scene.cagenet_skin.method = method
    before, state = skin_fingerprint(meshes), user_state(armature)
    stages = []

    def progress(stage, fraction):
        stages.append(stage)
        if stage == "postprocess":  # the engine's last stage: the weights are computed, not yet written
            raise core.Cancelled("the user pressed Esc")

    with pytest.raises(core.Cancelled):
        core.skin(armature, meshes, settings_from_context(bpy.context), progress)
    assert stages[-2:] == ENGINE_STAGES[method][-2:]
    assert skin_fingerprint(meshes) == before
    assert_same_user_state(user_state(armature), state)


def event(kind, value="PRESS"):
    return SimpleNamespace(type=kind, value=value)


@pytest.mark.parametrize("title", ["Skin", "Segment"])
def test_esc_cancels_a_running_skin_or_segment_and_leaves_the_scene_as_it_was(checkpoints, title):
    armature, meshes = posed_character()
    before, state = skin_fingerprint(meshes), user_state(armature)
    materials = len(bpy.data.materials)
    settings = settings_from_context(bpy.context)
    if title == "Skin":
        prepared = core.prepare_skin(armature, meshes, settings)
    else:
        prepared = core.prepare_segment(meshes, settings)
    held = threading.Event()
    compute = prepared.compute

    def held_compute(progress):  # the worker waits until Esc was pressed, then goes on as it would
        held.wait(60)
        compute(progress)

    prepared.compute = held_compute
    reports = []
    run = operators.ModalRun(title, prepared, str, lambda kind, message: reports.append((kind, message)))
    run.start(bpy.context)
    assert run.handle(bpy.context, event("TIMER", "NOTHING")) == {"RUNNING_MODAL"}
    assert run.handle(bpy.context, event("LEFTMOUSE")) == {"RUNNING_MODAL"}  # held back: no edits meanwhile
    assert run.handle(bpy.context, event("WHEELUPMOUSE")) == {"PASS_THROUGH"}  # looking around is fine
    assert run.handle(bpy.context, event("ESC")) == {"CANCELLED"}
    assert reports == [({"INFO"}, f"{title} cancelled: nothing was changed")]
    held.set()
    run.worker.join(60)
    assert run.worker.done and isinstance(run.worker.error, core.Cancelled)  # it stopped at the next stage
    assert skin_fingerprint(meshes) == before and len(bpy.data.materials) == materials
    assert all(scene_io.SEGMENT_ATTRIBUTE not in o.data.attributes for o in meshes)
    assert_same_user_state(user_state(armature), state)


def test_a_run_blender_ends_itself_stops_and_writes_nothing(checkpoints):
    armature, meshes = rigs.make_character()
    before = skin_fingerprint(meshes)
    prepared = core.prepare_skin(armature, meshes, settings_from_context(bpy.context))
    reports = []
    run = operators.ModalRun("Skin", prepared, str, lambda *report: reports.append(report))
    run.start(bpy.context)
    run.abandon(bpy.context)  # what the operator's cancel() does when a file is opened mid-run
    run.worker.join(60)
    assert isinstance(run.worker.error, core.Cancelled) and prepared.weights is None
    assert skin_fingerprint(meshes) == before and reports == []


def test_a_modal_skin_computes_on_a_worker_thread_and_writes_when_done(checkpoints):
    armature, meshes = posed_character()
    state = user_state(armature)
    prepared = core.prepare_skin(armature, meshes, settings_from_context(bpy.context))
    threads = []
    compute = prepared.compute

    def recorded_compute(progress):
        threads.append(threading.current_thread())
        compute(progress)

    prepared.compute = recorded_compute
    reports = []
    run = operators.ModalRun(
        "Skin", prepared, lambda report: f"to {report.n_bones} bones", lambda *r: reports.append(r)
    )
    run.start(bpy.context)
    outcome, deadline = {"RUNNING_MODAL"}, time.monotonic() + 120
    while outcome == {"RUNNING_MODAL"} and time.monotonic() < deadline:
        assert not any(o.vertex_groups for o in meshes)  # nothing is written while the engine runs
        time.sleep(0.05)
        outcome = run.handle(bpy.context, event("TIMER", "NOTHING"))
    assert outcome == {"FINISHED"}
    assert threads and threads[0] is not threading.main_thread()
    assert reports[-1] == ({"INFO"}, f"to {len(rigs.DEFORM_BONES)} bones")
    for obj in meshes:
        np.testing.assert_allclose(bone_weights(obj)[0].sum(axis=1), 1.0, atol=1e-5, err_msg=obj.name)
    assert_same_user_state(user_state(armature), state)


def test_a_part_rigged_to_its_own_armature_with_a_shared_bone_name_follows_the_skinned_one_only(
    checkpoints, capfd
):
    """Quaternius' Cowboy hat and Goblin face come rigged to a one-bone armature of their own whose bone
    shares a name with the body's: that modifier would read the new groups and move the part twice."""
    armature, meshes = rigs.make_character()
    hat_rig = rigs.make_armature("HatRig", bones={"head": ((0.0, 0.0, 1.9), (0.0, 0.0, 2.1), None, True)})
    prop_rig = rigs.make_armature("PropRig", bones={"prop": ((0.0, 0.0, 1.9), (0.0, 0.0, 2.1), None, True)})
    hat, other = meshes[0], meshes[1]
    own = hat.modifiers.new(name="HatArmature", type="ARMATURE")
    own.object = hat_rig
    kept = other.modifiers.new(name="PropArmature", type="ARMATURE")
    kept.object = prop_rig
    rigs.select([*meshes, armature], armature)
    assert bpy.ops.object.cagenet_skin() == {"FINISHED"}
    output = capfd.readouterr().out
    assert f"'{hat.name}' was also deformed by another armature through 'HatArmature' (HatRig)" in output
    assert [m.object for m in hat.modifiers if m.type == "ARMATURE"] == [armature]
    # an armature with none of the skinned bones' names cannot read the new groups: left as it was
    assert [m.object for m in other.modifiers if m.type == "ARMATURE"] == [armature, prop_rig]
    assert f"'{other.name}' was also deformed" not in output


def test_rigid_parts_by_default_give_each_eye_one_bone_and_the_option_turns_it_off(checkpoints):
    # The eyes are two small separate spheres: rigid whatever the (untrained) network says about them.
    armature, meshes = rigs.make_character()
    eyes = next(o for o in meshes if o.name == "Eyes")
    rigs.select([*meshes, armature], armature)
    assert bpy.context.scene.cagenet_skin.rigid_parts is True
    assert bpy.ops.object.cagenet_skin() == {"FINISHED"}
    weights, counts = bone_weights(eyes)
    assert (counts == 1).all()
    half = len(eyes.data.vertices) // 2  # the left eye's vertices, then the right eye's
    for eye in (weights[:half], weights[half:]):
        assert (eye == eye[0]).all() and eye[0].max() == 1.0

    # Off, the eyes keep the method's own weights: bone heat already puts them on the head alone (the
    # eye hides the head's bone from its own far side), the network spreads them over several bones.
    bpy.context.scene.cagenet_skin.rigid_parts = False
    bpy.context.scene.cagenet_skin.method = "network"
    assert bpy.ops.object.cagenet_skin() == {"FINISHED"}
    _, counts = bone_weights(eyes)
    assert counts.max() > 1


def test_made_up_bone_tails_are_repaired_and_said_so(capfd):
    # As Blender's glTF importer leaves an armature: every tail made up, pointing across its chain (+Y, a
    # tenth of a unit), none at its child's head. Skin uses child-rule tails instead and says so.
    across = {
        name: (head, (head[0], head[1] + 0.1, head[2]), parent, deform)
        for name, (head, _, parent, deform) in rigs.CHARACTER_BONES.items()
    }
    armature, meshes = rigs.make_character(bones=across)
    settings = settings_from_context(bpy.context)
    run = core.prepare_skin(armature, meshes, settings)
    made_up = np.array(run.tails)
    run.compute()
    assert any("do not follow its bone chains" in w for w in run.report.warnings)
    skeleton = cagenet_engine.Skeleton(run.names, run.heads, made_up, run.parents)
    repaired, changed = cagenet_engine.repair_tails(skeleton)
    assert changed and not np.allclose(repaired.tails, made_up)
    np.testing.assert_allclose(run.tails, repaired.tails)
    expected = cagenet_engine.skin_weights(
        run.merged.vertices, run.merged.faces, repaired, part_ids=run.merged.part_ids,
        max_influences=settings.max_influences, prune_threshold=settings.prune_threshold,
        rigid_parts=settings.rigid_parts,
    )
    np.testing.assert_allclose(run.weights, expected, rtol=0.0, atol=1e-6)
    # the armature itself keeps the tails it had
    bone = armature.data.bones["thigh.L"]
    offset = np.array(bone.tail_local) - np.array(bone.head_local)
    np.testing.assert_allclose(offset, [0.0, 0.1, 0.0], atol=1e-6)
    # the same armature with its tails on its chains (the fixture's) is used as it is
    armature_ok, meshes_ok = rigs.make_character(location=(5.0, 0.0, 0.0))
    run_ok = core.prepare_skin(armature_ok, meshes_ok, settings)
    run_ok.compute()
    assert not any("do not follow its bone chains" in w for w in run_ok.report.warnings)
