"""Re-rig the bundled wild Knight with Cage Skin, end to end, and draw the result.

    python examples/rig_knight.py [--character examples/knight/Knight.glb] [--out out/example]
                                  [--method heat|network]

1. Imports the character (KayKit Knight, CC0: 15 mesh parts, 7K vertices, 41 bones; armour, cape, four
   shields and three swords overlapping at the hands), removes every vertex group and Armature modifier
   it came with, so the result is Cage Skin's alone, and skins all parts at once: by default with Cage
   Skin's bone heat on the welded, re-oriented mesh; with `--method network`, by the network on one cage.
2. Saves the rigged scene as OUT/knight_rigged.blend (open it in Blender and pose the rig).
3. Runs Blender's own Automatic Weights (bone heat) on the same parts, as a user would, for comparison.
4. Draws OUT/knight.png with matplotlib (headless bpy has no GPU to render with): the Cage Skin weights
   as colours on the character at rest, the character posed by one of its own animations through
   Cage Skin's weights (evaluated by Blender's depsgraph), and the parts Automatic Weights leaves empty.

With `--method network` the weights come from the shipped checkpoint (`cagenet_engine/checkpoints/skin`)
or $CAGENET_SKIN_CHECKPOINT; with none, the run stops with the engine's "no trained checkpoint" error. A
checkpoint labelled untrained is stamped UNTRAINED on the picture.
"""

import argparse
import contextlib
import os
import sys
import time
from pathlib import Path

import bpy  # before the engine (pymeshlab): both ship libembree4
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from cagenet_addon import batch, core, scene_io  # noqa: E402
from cagenet_addon.properties import (  # noqa: E402
    SKIN_CHECKPOINT_ENV,
    SKIN_METHODS,
    SkinSettings,
    environment_checkpoint,
)

DEFAULT_ACTION, DEFAULT_FRAME = "Cheer", 20


def load_stripped(path):
    """Import the character with no weights left; returns (armature, meshes, number of groups removed)."""
    batch.load_scene(path)
    armature, meshes = batch.choose_rig(bpy.context.scene)
    removed = sum(len(o.vertex_groups) for o in meshes)
    batch.strip_weights(meshes)
    armature.data.pose_position = "REST"
    bpy.context.view_layer.update()
    return armature, meshes, removed


def world_weights(meshes, bone_names):
    """Merged rest-pose arrays and the weights stored in the vertex groups (n, B), read back from Blender."""
    merged = scene_io.merge_objects(meshes)
    weights = np.concatenate([scene_io.read_group_weights(o, bone_names) for o in merged.objects])
    return merged, weights


def posed_vertices(armature, merged, action_name, frame):
    """(n, 3) world positions of the merged meshes at `frame` of `action_name`, through the depsgraph."""
    armature.data.pose_position = "POSE"
    animation = armature.animation_data or armature.animation_data_create()
    animation.action = bpy.data.actions[action_name]
    if animation.action_slot is None and len(animation.action.slots):
        animation.action_slot = animation.action.slots[0]
    bpy.context.scene.frame_set(frame)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    parts = []
    for obj in merged.objects:
        evaluated = obj.evaluated_get(depsgraph)
        local = np.empty(len(evaluated.data.vertices) * 3)
        evaluated.data.vertices.foreach_get("co", local)
        world = np.array(evaluated.matrix_world)
        parts.append(local.reshape(-1, 3) @ world[:3, :3].T + world[:3, 3])
    return np.concatenate(parts)


def automatic_weights(armature, meshes):
    """Blender's Automatic Weights on every part; returns (seconds, {part name: unweighted vertex count})."""
    for obj in bpy.context.view_layer.objects:
        obj.select_set(obj in meshes or obj == armature)
    bpy.context.view_layer.objects.active = armature
    start = time.perf_counter()
    with open(os.devnull, "w") as sink, contextlib.redirect_stdout(sink):
        bpy.ops.object.parent_set(type="ARMATURE_AUTO")
    seconds = time.perf_counter() - start
    unweighted = {
        o.name: sum(1 for v in o.data.vertices if not any(g.weight > 0 for g in v.groups)) for o in meshes
    }
    return seconds, unweighted


def shaded_polygons(vertices, faces, colours, view):
    """2-D polygons, face colours and painter's order of an orthographic view.

    Parameters
    ----------
    vertices : (n, 3) float64, world space (Z up)
    faces : (m, 3) int64
    colours : (n, 3) float RGB per vertex
    view : "front" (looking along +Y) or "side" (looking along -X)

    Returns
    -------
    polygons : (m, 3, 2) float64, face_colours : (m, 3) float
    """
    right, depth = (
        (np.array([1.0, 0, 0]), np.array([0, 1.0, 0]))
        if view == "front"
        else (np.array([0, -1.0, 0]), np.array([1.0, 0, 0]))
    )
    corners = vertices[faces]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True) + 1e-12
    light = -depth + np.array([0.3, 0.0, 0.6])
    light /= np.linalg.norm(light)
    shade = 0.35 + 0.65 * np.abs(normals @ light)
    order = np.argsort(-(corners @ depth).mean(axis=1))  # far faces first
    screen = np.stack([corners @ right, corners[..., 2]], axis=-1)
    face_colours = np.clip(colours[faces].mean(axis=1) * shade[:, None], 0, 1)
    return screen[order], face_colours[order]


def bone_palette(n_bones):
    """(B, 3) distinct colours, neighbouring bone indices far apart in hue."""
    from matplotlib import colormaps

    hues = (np.arange(n_bones) * 0.618034) % 1.0
    return colormaps["hsv"](hues)[:, :3] * 0.85 + 0.1


def draw(path, rest, posed, faces, weights, unweighted_mask, titles, banner):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    colours = weights @ bone_palette(weights.shape[1])
    grey, red = np.array([0.8, 0.8, 0.8]), np.array([0.9, 0.1, 0.1])
    panels = [
        (rest, colours, "front"),
        (posed, colours, "front"),
        (rest, np.where(unweighted_mask[:, None], red, grey), "front"),
    ]
    figure, axes = plt.subplots(1, 3, figsize=(15, 6.2), dpi=110)
    drawn = [
        shaded_polygons(vertices, faces, vertex_colours, view) for vertices, vertex_colours, view in panels
    ]
    corners = np.concatenate([polygons.reshape(-1, 2) for polygons, _ in drawn])
    low, high = corners.min(axis=0), corners.max(axis=0)
    margin = 0.03 * (high - low).max()
    for axis, (polygons, face_colours), title in zip(axes, drawn, titles, strict=True):
        axis.add_collection(PolyCollection(polygons, facecolors=face_colours, edgecolors="none"))
        axis.set_xlim(low[0] - margin, high[0] + margin)  # one scale for all panels
        axis.set_ylim(low[1] - margin, high[1] + margin)
        axis.set_aspect("equal")
        axis.set_axis_off()
        axis.set_title(title, fontsize=10)
    if banner:
        figure.suptitle(banner, color="red", fontsize=14, fontweight="bold")
    figure.tight_layout()
    figure.savefig(path)
    plt.close(figure)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--character", type=Path, default=REPO / "examples" / "knight" / "Knight.glb")
    parser.add_argument("--out", type=Path, default=REPO / "out" / "example")
    parser.add_argument("--action", default=DEFAULT_ACTION, help="the character's animation to pose it with")
    parser.add_argument("--frame", type=int, default=DEFAULT_FRAME)
    parser.add_argument(
        "--method",
        choices=[identifier for identifier, _, _ in SKIN_METHODS],
        default=SkinSettings().method,
        help="heat: bone heat on the welded, re-oriented mesh; network: the network on a cage",
    )
    parser.add_argument("--cage-faces", type=int, default=SkinSettings().cage_faces, help="network only")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    settings = SkinSettings(
        method=args.method,
        cage_faces=args.cage_faces,
        skin_checkpoint=environment_checkpoint(SKIN_CHECKPOINT_ENV),
    )

    armature, meshes, removed = load_stripped(args.character)
    n_vertices = sum(len(o.data.vertices) for o in meshes)
    print(
        f"{args.character.name}: {len(meshes)} parts, {n_vertices:,} vertices, "
        f"{len(armature.data.bones)} bones; removed {removed} vertex groups it came with"
    )
    report = core.skin(armature, meshes, settings, progress=None)
    for warning in report.warnings:
        print(f"warning: {warning}")
    stages = ", ".join(f"{stage} {seconds:.1f} s" for stage, seconds in report.stage_seconds.items())
    print(
        f"Cage Skin: {len(report.objects)} parts skinned to {report.n_bones} bones in {report.seconds:.1f} s "
        f"({stages})"
    )
    blend_path = args.out / "knight_rigged.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend_path), check_existing=False)
    bone_names = [b.name for b in scene_io.skinned_bones(armature, deform_only=True)]
    merged, weights = world_weights(meshes, bone_names)
    assert np.allclose(weights.sum(axis=1), 1.0, atol=1e-4), "stored weights do not sum to 1"
    posed = posed_vertices(armature, merged, args.action, args.frame)
    part_names = [o.name for o in merged.objects]  # the objects themselves go with the next import

    armature, meshes, _ = load_stripped(args.character)
    auto_seconds, unweighted = automatic_weights(armature, meshes)
    empty_parts = sorted(
        name for name, count in unweighted.items() if count == len(bpy.data.objects[name].data.vertices)
    )
    n_unweighted = sum(unweighted.values())
    print(
        f"Blender Automatic Weights: {auto_seconds:.1f} s; {n_unweighted:,} of {len(merged.vertices):,} "
        f"vertices unweighted; parts left empty: {', '.join(empty_parts) or 'none'}"
    )
    unweighted_mask = np.concatenate(
        [
            np.array([not any(g.weight > 0 for g in v.groups) for v in bpy.data.objects[name].data.vertices])
            for name in part_names
        ]
    )

    untrained = any("untrained" in w for w in report.warnings)
    titles = (
        f"Cage Skin weights (one colour per bone), {len(meshes)} parts at once",
        f"Posed by Cage Skin weights: '{args.action}' frame {args.frame}",
        f"Blender Automatic Weights: {n_unweighted:,} of {len(merged.vertices):,} vertices unweighted (red)\n"
        f"{len(empty_parts)} of {len(meshes)} parts left empty",
    )
    banner = "UNTRAINED checkpoint: these weights are meaningless (test run only)" if untrained else ""
    picture_path = args.out / "knight.png"
    draw(picture_path, merged.vertices, posed, merged.faces, weights, unweighted_mask, titles, banner)
    print(f"wrote {blend_path}")
    print(f"wrote {picture_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
