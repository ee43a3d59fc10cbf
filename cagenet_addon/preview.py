"""Preview: a built-in test motion that swings each skinned bone in turn, so the user sees the weights work.

Starting stores the armature's pose, action (and slot), Pose Position and the scene's frame and frame range
as JSON in a custom property of the armature (so a saved file can still be restored), clears the pose,
shows the armature in Pose Position (an armature left in Rest Position would not move), assigns the test
action and plays it. Stopping puts every one of those back and deletes the test action.
"""

import json
import math

import bpy
import numpy as np
from mathutils import Matrix

from . import scene_io

STATE_PROPERTY = "cagenet_preview_state"
ACTION_NAME = "CageSkin Preview"
FRAMES_PER_BONE = 12
SWING_DEGREES = 45.0


def is_previewing(armature):
    """True while a preview started on this armature has not been stopped."""
    return armature is not None and STATE_PROPERTY in armature


def preview_armature(context):
    """The armature to preview: the active or selected armature, else the one deforming the active mesh."""
    candidates = [context.active_object, *context.selected_objects]
    for obj in candidates:
        if obj is not None and obj.type == "ARMATURE":
            return obj
    for obj in candidates:
        if obj is not None and obj.type == "MESH":
            for modifier in obj.modifiers:
                if modifier.type == "ARMATURE" and modifier.object is not None:
                    return modifier.object
    return None


def _save_state(armature, scene):
    animation = armature.animation_data
    action = animation.action if animation is not None else None
    # Action slots exist from Blender 4.4 on.
    slot = getattr(animation, "action_slot", None) if action is not None else None
    state = {
        "action": action.name if action is not None else None,
        "slot": slot.identifier if slot is not None else None,
        "frame_current": scene.frame_current,
        "frame_start": scene.frame_start,
        "frame_end": scene.frame_end,
        "pose_position": armature.data.pose_position,
        "pose": {
            bone.name: {
                "rotation_mode": bone.rotation_mode,
                "matrix_basis": np.array(bone.matrix_basis).ravel().tolist(),
            }
            for bone in armature.pose.bones
        },
    }
    armature[STATE_PROPERTY] = json.dumps(state)


def _swing_keys(bone, frame0, angle):
    """(data_path, index, frames, values) of one bone's swing: rest, +angle about X, -angle about Z, rest."""
    frames = [
        frame0,
        frame0 + FRAMES_PER_BONE // 3,
        frame0 + 2 * FRAMES_PER_BONE // 3,
        frame0 + FRAMES_PER_BONE,
    ]
    half = angle / 2
    if bone.rotation_mode == "QUATERNION":
        path = "rotation_quaternion"
        poses = [
            (1, 0, 0, 0),
            (math.cos(half), math.sin(half), 0, 0),
            (math.cos(half), 0, 0, -math.sin(half)),
            (1, 0, 0, 0),
        ]
    elif bone.rotation_mode == "AXIS_ANGLE":
        path = "rotation_axis_angle"
        poses = [(0, 0, 1, 0), (angle, 1, 0, 0), (-angle, 0, 0, 1), (0, 0, 1, 0)]
    else:
        path = "rotation_euler"
        poses = [(0, 0, 0), (angle, 0, 0), (0, 0, -angle), (0, 0, 0)]
    channels = np.array(poses, dtype=np.float64).T
    return [(path, index, frames, channels[index]) for index in range(len(channels))]


def _new_fcurve(action, armature, data_path, index, group_name):
    """An F-curve of `action` for `armature`: slotted actions (Blender 4.4+) or legacy ones (4.2, 4.3)."""
    if hasattr(action, "fcurve_ensure_for_datablock"):
        return action.fcurve_ensure_for_datablock(armature, data_path, index=index, group_name=group_name)
    return action.fcurves.new(data_path, index=index, action_group=group_name)


def build_test_motion(armature, bones):
    """An action on `armature` swinging each of `bones` in turn, FRAMES_PER_BONE frames each from frame 1.

    Returns
    -------
    action : bpy.types.Action
    last_frame : int
    """
    action = bpy.data.actions.new(ACTION_NAME)
    animation = armature.animation_data or armature.animation_data_create()
    animation.action = action
    angle = math.radians(SWING_DEGREES)
    for i, bone in enumerate(bones):
        pose_bone = armature.pose.bones[bone.name]
        for path, index, frames, values in _swing_keys(pose_bone, 1 + i * FRAMES_PER_BONE, angle):
            curve = _new_fcurve(action, armature, f'pose.bones["{bone.name}"].{path}', index, bone.name)
            curve.keyframe_points.add(len(frames))
            curve.keyframe_points.foreach_set(
                "co", np.column_stack([frames, values]).astype(np.float32).ravel()
            )
            curve.update()
    return action, 1 + len(bones) * FRAMES_PER_BONE


def start_preview(context, armature):
    """Save the state, clear the pose, assign the test motion, set the frame range and play.

    Returns
    -------
    last_frame : int
    """
    scene = context.scene
    bones = scene_io.skinned_bones(armature, deform_only=True) or list(armature.data.bones)
    _save_state(armature, scene)
    armature.data.pose_position = "POSE"
    for pose_bone in armature.pose.bones:
        pose_bone.matrix_basis.identity()
    _, last_frame = build_test_motion(armature, bones)
    scene.frame_start, scene.frame_end = 1, last_frame
    scene.frame_set(1)
    if context.window is not None and not context.screen.is_animation_playing:
        bpy.ops.screen.animation_play()
    return last_frame


def stop_preview(context, armature):
    """Stop playback; put back the pose, action, slot, Pose Position, frame and range start_preview saved."""
    scene = context.scene
    if context.window is not None and context.screen.is_animation_playing:
        bpy.ops.screen.animation_cancel(restore_frame=False)
    state = json.loads(armature[STATE_PROPERTY])
    animation = armature.animation_data
    preview_action = animation.action if animation is not None else None
    if state["action"] is not None and state["action"] in bpy.data.actions:
        action = bpy.data.actions[state["action"]]
        animation = armature.animation_data or armature.animation_data_create()
        animation.action = action
        slot = next((s for s in getattr(action, "slots", ()) if s.identifier == state["slot"]), None)
        if slot is not None:
            animation.action_slot = slot
    elif animation is not None:
        animation.action = None
    if preview_action is not None and preview_action.name.startswith(ACTION_NAME):
        bpy.data.actions.remove(preview_action)
    for pose_bone in armature.pose.bones:
        saved = state["pose"].get(pose_bone.name)
        if saved is not None:
            pose_bone.rotation_mode = saved["rotation_mode"]
            pose_bone.matrix_basis = Matrix(np.array(saved["matrix_basis"]).reshape(4, 4).tolist())
    armature.data.pose_position = state.get("pose_position", "POSE")  # absent in files saved before it
    scene.frame_start, scene.frame_end = state["frame_start"], state["frame_end"]
    scene.frame_set(state["frame_current"])
    del armature[STATE_PROPERTY]


class CAGENET_OT_preview(bpy.types.Operator):
    """Preview: start or stop the built-in test motion."""

    bl_idname = "object.cagenet_preview"
    bl_label = "Preview"
    bl_description = (
        "Play a test motion that swings each bone in turn; press again to stop and restore the pose, "
        "action and frame"
    )
    bl_options = {"REGISTER", "UNDO"}

    action: bpy.props.EnumProperty(
        name="Action",
        description="Start or stop the preview, or toggle it",
        items=(
            ("TOGGLE", "Toggle", "Start the preview, or stop it when it runs"),
            ("START", "Start", "Start the preview"),
            ("STOP", "Stop", "Stop the preview and restore the pose, action and frame"),
        ),
        default="TOGGLE",
    )

    def execute(self, context):
        armature = preview_armature(context)
        if armature is None:
            self.report({"ERROR"}, "Preview: no armature; select the armature (or a mesh it deforms)")
            return {"CANCELLED"}
        running = is_previewing(armature)
        stop = self.action == "STOP" or (self.action == "TOGGLE" and running)
        if stop:
            if not running:
                self.report({"ERROR"}, f"Preview: '{armature.name}' is not being previewed")
                return {"CANCELLED"}
            stop_preview(context, armature)
            self.report({"INFO"}, f"Preview stopped; '{armature.name}' restored")
            return {"FINISHED"}
        if running:
            self.report({"ERROR"}, f"Preview: '{armature.name}' is already being previewed; stop it first")
            return {"CANCELLED"}
        if context.mode != "OBJECT" and context.mode != "POSE":
            self.report({"ERROR"}, "Preview works in Object or Pose Mode: leave Edit Mode first (Tab)")
            return {"CANCELLED"}
        deformed = [
            o
            for o in bpy.data.objects
            if o.type == "MESH" and any(m.type == "ARMATURE" and m.object == armature for m in o.modifiers)
        ]
        if not deformed:
            self.report(
                {"WARNING"}, f"'{armature.name}' deforms no mesh yet: press Skin first to see weights"
            )
        last_frame = start_preview(context, armature)
        self.report({"INFO"}, f"Preview of '{armature.name}': frames 1-{last_frame}; press Preview to stop")
        return {"FINISHED"}


def register():
    bpy.utils.register_class(CAGENET_OT_preview)


def unregister():
    bpy.utils.unregister_class(CAGENET_OT_preview)
