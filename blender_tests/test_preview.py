"""Preview plays the built-in test motion through the depsgraph and Stop restores pose, action and frame."""

import bpy
import numpy as np
import pytest
import rigs

from cagenet_addon import preview, scene_io


def evaluated_world_vertices(obj):
    """(n, 3) float64 world positions of an object's evaluated (deformed) mesh."""
    evaluated = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    local = np.empty(len(evaluated.data.vertices) * 3)
    evaluated.data.vertices.foreach_get("co", local)
    world = np.array(evaluated.matrix_world)
    return local.reshape(-1, 3) @ world[:3, :3].T + world[:3, 3]


@pytest.fixture
def rig_with_rigid_weights():
    """The test character with every mesh weighted 1 to 'spine' (no engine involved)."""
    armature, meshes = rigs.make_character()
    for obj in meshes:
        weights = np.ones((len(obj.data.vertices), 1), dtype=np.float32)
        scene_io.write_group_weights(obj, ["spine"], weights)
        scene_io.ensure_armature_modifier(obj, armature)
        scene_io.parent_keep_transform(obj, armature)
    rigs.select([armature], armature)
    return armature, meshes


def user_state(armature, scene):
    animation = armature.animation_data
    return {
        "action": animation.action.name if animation and animation.action else None,
        "slot": animation.action_slot.identifier if animation and animation.action_slot else None,
        "frames": (scene.frame_current, scene.frame_start, scene.frame_end),
        "pose": {b.name: (b.rotation_mode, np.array(b.matrix_basis)) for b in armature.pose.bones},
    }


def test_preview_moves_the_mesh_and_stop_restores_everything(rig_with_rigid_weights):
    armature, meshes = rig_with_rigid_weights
    scene = bpy.context.scene
    hips = armature.pose.bones["hips"]
    hips.keyframe_insert("location", frame=3)
    hips.keyframe_insert("location", frame=40)
    armature.animation_data.action.name = "Walk"
    head = armature.pose.bones["head"]
    head.rotation_mode = "XYZ"
    head.rotation_euler = (0.3, 0.0, 0.1)
    scene.frame_start, scene.frame_end = 3, 40
    scene.frame_set(7)
    before = user_state(armature, scene)
    body = bpy.data.objects["Body"]
    rest = scene_io.mesh_world_arrays(body)[0]

    assert bpy.ops.object.cagenet_preview() == {"FINISHED"}
    assert preview.is_previewing(armature)
    assert armature.animation_data.action.name == preview.ACTION_NAME
    n_bones = len(rigs.DEFORM_BONES)
    assert (scene.frame_start, scene.frame_end) == (1, 1 + n_bones * preview.FRAMES_PER_BONE)
    spine_start = 1 + rigs.DEFORM_BONES.index("spine") * preview.FRAMES_PER_BONE
    scene.frame_set(spine_start)  # every bone at rest between two swings
    np.testing.assert_allclose(evaluated_world_vertices(body), rest, atol=1e-5)
    scene.frame_set(spine_start + preview.FRAMES_PER_BONE // 3)  # the spine swung by SWING_DEGREES
    moved = np.linalg.norm(evaluated_world_vertices(body) - rest, axis=1)
    assert moved.max() > 0.1

    assert bpy.ops.object.cagenet_preview() == {"FINISHED"}
    after = user_state(armature, scene)
    assert not preview.is_previewing(armature)
    assert preview.ACTION_NAME not in bpy.data.actions
    assert (after["action"], after["slot"], after["frames"]) == (
        before["action"],
        before["slot"],
        before["frames"],
    )
    for name, (mode, matrix) in before["pose"].items():
        assert after["pose"][name][0] == mode, name
        np.testing.assert_allclose(after["pose"][name][1], matrix, atol=1e-6, err_msg=name)


def test_preview_of_an_armature_in_rest_position_moves_it_and_puts_rest_position_back(
    rig_with_rigid_weights,
):
    armature, _ = rig_with_rigid_weights
    rigs.pose_with_action(armature)
    armature.data.pose_position = "REST"  # as Skin used to ask: Preview must still show the motion
    scene = bpy.context.scene
    before = user_state(armature, scene)
    body = bpy.data.objects["Body"]
    rest = scene_io.mesh_world_arrays(body)[0]
    assert bpy.ops.object.cagenet_preview(action="START") == {"FINISHED"}
    assert armature.data.pose_position == "POSE"
    scene.frame_set(
        1 + rigs.DEFORM_BONES.index("spine") * preview.FRAMES_PER_BONE + preview.FRAMES_PER_BONE // 3
    )
    assert np.linalg.norm(evaluated_world_vertices(body) - rest, axis=1).max() > 0.1
    assert bpy.ops.object.cagenet_preview(action="STOP") == {"FINISHED"}
    after = user_state(armature, scene)
    assert armature.data.pose_position == "REST"
    assert (after["action"], after["frames"]) == (before["action"], before["frames"]) == ("Walk", (1, 1, 250))
    for name, (mode, matrix) in before["pose"].items():
        assert after["pose"][name][0] == mode, name
        np.testing.assert_allclose(after["pose"][name][1], matrix, atol=1e-6, err_msg=name)


def test_preview_without_an_action_restores_no_action(rig_with_rigid_weights):
    armature, _ = rig_with_rigid_weights
    bpy.context.scene.frame_set(1)
    assert bpy.ops.object.cagenet_preview(action="START") == {"FINISHED"}
    assert bpy.ops.object.cagenet_preview(action="STOP") == {"FINISHED"}
    assert armature.animation_data.action is None
    assert len(bpy.data.actions) == 0


def test_preview_reports_bad_requests(rig_with_rigid_weights):
    armature, _ = rig_with_rigid_weights
    with pytest.raises(RuntimeError, match="is not being previewed"):
        bpy.ops.object.cagenet_preview(action="STOP")
    bpy.ops.object.cagenet_preview(action="START")
    with pytest.raises(RuntimeError, match="already being previewed"):
        bpy.ops.object.cagenet_preview(action="START")
    rigs.select([], None)
    with pytest.raises(RuntimeError, match="no armature"):
        bpy.ops.object.cagenet_preview()


def test_preview_finds_the_armature_of_a_selected_mesh(rig_with_rigid_weights):
    armature, meshes = rig_with_rigid_weights
    rigs.select([meshes[0]], meshes[0])
    assert bpy.ops.object.cagenet_preview() == {"FINISHED"}
    assert preview.is_previewing(armature)
