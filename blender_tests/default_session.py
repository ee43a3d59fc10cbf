"""Run by test_defaults.py in a fresh interpreter: press one button at its default settings.

    python default_session.py skin|segment|show_cage

Registers the add-on, builds the test character posed by an action at frame 1 (as importers leave an
animated character), presses the button through `invoke` as the panel does (in background mode it runs
synchronously) and prints one line "RESULT {json}" with what happened. Checkpoints come from
$CAGENET_SKIN_CHECKPOINT / $CAGENET_SEG_CHECKPOINT.
"""

import json
import sys
from pathlib import Path

import bpy  # before pymeshlab: both ship libembree4
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import rigs  # noqa: E402

import cagenet_addon  # noqa: E402
from cagenet_addon import preview, scene_io  # noqa: E402


def pose_of(armature):
    return {bone.name: np.array(bone.matrix_basis) for bone in armature.pose.bones}


def same_pose(armature, pose, atol=0.0):
    return all(
        np.allclose(matrix, pose[name], rtol=0.0, atol=atol) for name, matrix in pose_of(armature).items()
    )


def press_skin_then_preview(armature, meshes, pose, result):
    rigs.select([*meshes, armature], armature)
    result["outcome"] = sorted(bpy.ops.object.cagenet_skin("INVOKE_DEFAULT"))
    result["groups"] = sorted({g.name for o in meshes for g in o.vertex_groups})
    result["pose_kept"] = same_pose(armature, pose)
    body = bpy.data.objects["Body"]
    result["preview_start"] = sorted(bpy.ops.object.cagenet_preview("INVOKE_DEFAULT"))
    spine_swing = rigs.DEFORM_BONES.index("spine") * preview.FRAMES_PER_BONE + preview.FRAMES_PER_BONE // 3
    bpy.context.scene.frame_set(1 + spine_swing)
    evaluated = body.evaluated_get(bpy.context.evaluated_depsgraph_get())
    base = [body.matrix_world @ v.co for v in body.data.vertices]
    result["preview_moves"] = max(
        (evaluated.matrix_world @ v.co - base[v.index]).length for v in evaluated.data.vertices
    )
    result["preview_stop"] = sorted(bpy.ops.object.cagenet_preview("INVOKE_DEFAULT"))
    # Stop puts the pose back through matrix_basis and the action at its frame: to float32 rounding
    result["pose_back"] = same_pose(armature, pose, atol=1e-6)


def main(button):
    engine_before = sorted(m for m in sys.modules if m.startswith("cagenet_engine."))
    cagenet_addon.register()
    bpy.ops.wm.read_homefile(app_template="")
    scene = bpy.context.scene
    armature, meshes = rigs.make_character()
    rigs.pose_with_action(armature)
    pose = pose_of(armature)
    result = {
        "engine_before": engine_before,
        "cage_faces": scene.cagenet_skin.cage_faces,
        "method": scene.cagenet_skin.method,
        "segment_by": scene.cagenet_skin.segment_by,
    }
    if button == "skin":
        press_skin_then_preview(armature, meshes, pose, result)
    elif button == "segment":
        rigs.select(meshes, meshes[0])
        result["outcome"] = sorted(bpy.ops.object.cagenet_segment("INVOKE_DEFAULT"))
        result["labelled"] = all(scene_io.SEGMENT_ATTRIBUTE in o.data.attributes for o in meshes)
        result["pose_kept"] = same_pose(armature, pose)
    elif button == "show_cage":
        rigs.select([*meshes, armature], armature)
        result["outcome"] = sorted(bpy.ops.object.cagenet_show_cage("INVOKE_DEFAULT"))
        cage = next(o for o in bpy.data.objects if o.get(scene_io.CAGE_MARKER))
        result["cage_faces_made"] = len(cage.data.polygons)
        result["encloses"] = bool(cage["encloses"])
        result["pose_kept"] = same_pose(armature, pose)
    else:
        raise SystemExit(f"unknown button {button!r}: skin, segment or show_cage")
    result["frame"] = scene.frame_current
    result["action"] = armature.animation_data.action.name
    result["pose_position"] = armature.data.pose_position
    print("RESULT " + json.dumps(result), flush=True)


if __name__ == "__main__":
    main(sys.argv[1])
