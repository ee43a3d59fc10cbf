"""Headless batch: rig every given .blend / .fbx / .glb / .gltf file and save the result as a .blend.

    python -m cagenet_addon.batch FILES... --out DIR [--shard i/n] [--method heat|network] [options]
    blender --background --python cagenet_addon/batch.py -- FILES... --out DIR [options]

Each file is opened (or imported into an empty scene) and its meshes skinned to its armature (every mesh
in the scene when it holds one armature; else the armature moving the most vertices, with its meshes)
by the same code as the Skin button, and the scene saved as DIR/<file stem>.blend. A summary table goes
to stdout; the exit status is 1 when any file failed, 2 on bad arguments.
`--shard i/n` (0 <= i < n) keeps every n-th file of the sorted list starting at the i-th, so a render-farm
job array of n tasks covers a library once.
"""

import sys
from pathlib import Path

if __name__ == "__main__" and not __package__:
    # Run as a script (`blender --python .../batch.py -- ...`): load the package's own copy of this module.
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from cagenet_addon.batch import main

    sys.exit(main())

import argparse  # noqa: E402
import time  # noqa: E402
import traceback  # noqa: E402
from dataclasses import dataclass  # noqa: E402

import bpy  # noqa: E402  (bpy before the engine: both ship libembree4)

from . import core  # noqa: E402
from .properties import (  # noqa: E402
    SKIN_CHECKPOINT_ENV,
    SKIN_METHODS,
    SkinSettings,
    environment_checkpoint,
)

SUPPORTED_SUFFIXES = (".blend", ".fbx", ".glb", ".gltf")


@dataclass
class FileResult:
    """One row of the summary table."""

    path: Path
    ok: bool
    objects: int = 0
    vertices: int = 0
    bones: int = 0
    seconds: float = 0.0
    note: str = ""


def parse_shard(text):
    """'i/n' -> (i, n) with 0 <= i < n; raises argparse.ArgumentTypeError otherwise."""
    try:
        index, count = (int(part) for part in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--shard must look like i/n (for example 0/4), got {text!r}"
        ) from None
    if count < 1 or not 0 <= index < count:
        raise argparse.ArgumentTypeError(f"--shard {text}: need n >= 1 and 0 <= i < n")
    return index, count


def build_parser():
    defaults = SkinSettings()
    parser = argparse.ArgumentParser(
        prog="python -m cagenet_addon.batch",
        description="Rig characters with Cage Skin and save each as a .blend.",
    )
    parser.add_argument("files", nargs="+", type=Path, help="character files: .blend, .fbx, .glb or .gltf")
    parser.add_argument("--out", type=Path, required=True, help="folder for the rigged .blend files")
    parser.add_argument("--shard", type=parse_shard, default=(0, 1), help="i/n: rig only shard i of n")
    parser.add_argument(
        "--strip",
        action="store_true",
        help="remove every vertex group and Armature modifier first, so the result comes "
        "from Cage Skin alone",
    )
    parser.add_argument(
        "--method",
        choices=[identifier for identifier, _, _ in SKIN_METHODS],
        default=defaults.method,
        help=f"how the weights are computed (default: {defaults.method}): heat = bone heat on the mesh, "
        "welded and re-oriented so that soups and flipped faces work, no cage; network = the trained "
        "network on a cage around the mesh (--cage-faces, --eps, --skin-checkpoint)",
    )
    parser.add_argument(
        "--cage-faces",
        type=int,
        default=defaults.cage_faces,
        help="cage face budget (network); 0 (default) = the budget the network was trained with",
    )
    parser.add_argument(
        "--eps", type=float, default=defaults.eps, help="cage offset (unit-box units; network)"
    )
    parser.add_argument(
        "--max-influences",
        type=int,
        default=defaults.max_influences,
        help="most bones per vertex; 0 keeps all",
    )
    parser.add_argument(
        "--prune-threshold", type=float, default=defaults.prune_threshold, help="drop weights below this"
    )
    parser.add_argument(
        "--no-rigid-parts",
        action="store_true",
        help="keep smooth weights on small or single-bone pieces too (default: they follow one bone)",
    )
    parser.add_argument("--all-bones", action="store_true", help="skin non-deform bones too")
    parser.add_argument(
        "--skin-checkpoint",
        default=None,
        help=f"skinning checkpoint .npz for the network (default: ${SKIN_CHECKPOINT_ENV} or the shipped one)",
    )
    parser.add_argument("--quiet", action="store_true", help="print only the summary table")
    return parser


def load_scene(path):
    """Open a .blend, or import an .fbx / .glb / .gltf into an empty scene."""
    suffix = path.suffix.lower()
    if suffix == ".blend":
        bpy.ops.wm.open_mainfile(filepath=str(path), load_ui=False)
        return
    bpy.ops.wm.read_factory_settings(use_empty=True)
    if suffix == ".fbx":
        _allow_fbx_lights()
        bpy.ops.import_scene.fbx(filepath=str(path))
    else:
        bpy.ops.import_scene.gltf(filepath=str(path))


def _allow_fbx_lights():
    """Work around the bpy 5.0 FBX importer, which sets `light.cycles.cast_shadow` (gone from Cycles 5.0)
    and so aborts on any file holding a light: give the light settings that property back."""
    probe = bpy.data.lights.new("cagenet-probe", "POINT")
    settings_class = type(probe.cycles) if hasattr(probe, "cycles") else None
    bpy.data.lights.remove(probe)
    if settings_class is not None and "cast_shadow" not in settings_class.bl_rna.properties:
        settings_class.cast_shadow = bpy.props.BoolProperty(name="Cast Shadow", default=True)


def choose_rig(scene):
    """The armature to skin to and the meshes to skin.

    With one armature in the scene, every mesh in the scene is skinned to it (except meshes that are bone
    display shapes). With several, the one that parents or deforms the most mesh vertices is chosen, with
    the meshes it moves.

    Returns
    -------
    armature : bpy.types.Object
    meshes : list of bpy.types.Object, sorted by name
    """
    armatures = [o for o in scene.objects if o.type == "ARMATURE" and len(o.data.bones) > 0]
    if not armatures:
        raise core.CageSkinError("no armature with bones in the file")
    bone_shapes = {b.custom_shape for a in armatures for b in a.pose.bones if b.custom_shape is not None}
    in_scene = [
        o for o in scene.objects if o.type == "MESH" and len(o.data.vertices) > 0 and o not in bone_shapes
    ]
    if len(armatures) == 1:
        armature, meshes = armatures[0], in_scene
    else:
        rigs = []
        for candidate in armatures:
            moved = [o for o in core.armature_meshes(candidate) if o in in_scene]
            rigs.append((sum(len(o.data.vertices) for o in moved), candidate.name, candidate, moved))
        _, _, armature, meshes = max(rigs, key=lambda rig: (rig[0], rig[1]))
    if not meshes:
        raise core.CageSkinError(f"no mesh with vertices for armature '{armature.name}' in the file")
    return armature, sorted(meshes, key=lambda o: o.name)


def strip_weights(meshes):
    """Remove every vertex group and Armature modifier of `meshes`."""
    for obj in meshes:
        obj.vertex_groups.clear()
        for modifier in [m for m in obj.modifiers if m.type == "ARMATURE"]:
            obj.modifiers.remove(modifier)


def rig_file(path, out_dir, settings, *, strip=False, progress=None):
    """Rig one file and save it as out_dir/<stem>.blend.

    Returns
    -------
    FileResult
    """
    start = time.perf_counter()
    load_scene(path)
    scene = bpy.context.scene
    armature, meshes = choose_rig(scene)
    if strip:
        strip_weights(meshes)
    # Imported characters often hold an animation: core.skin reads and writes in the rest pose and leaves
    # the pose, action, frame and Pose Position as they were, as the Skin button does.
    report = core.skin(armature, meshes, settings, progress)
    out_dir.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(out_dir / f"{path.stem}.blend"), check_existing=False)
    note = "; ".join(report.warnings)
    return FileResult(
        path, True, len(report.objects), report.n_vertices, report.n_bones, time.perf_counter() - start, note
    )


def format_table(results):
    """The summary table as text, one row per file and a total line."""
    header = ("file", "status", "objects", "vertices", "bones", "seconds", "note")
    rows = [
        (
            r.path.name,
            "ok" if r.ok else "FAILED",
            str(r.objects),
            f"{r.vertices:,}",
            str(r.bones),
            f"{r.seconds:.1f}",
            r.note[:100],
        )
        for r in results
    ]
    widths = [max(len(h), *(len(row[i]) for row in rows)) if rows else len(h) for i, h in enumerate(header)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)) for row in rows]
    failed = sum(not r.ok for r in results)
    lines.append(f"{len(results)} files, {len(results) - failed} rigged, {failed} failed")
    return "\n".join(lines)


def main(argv=None):
    """Command-line entry; returns the exit status."""
    if argv is None:
        argv = sys.argv[sys.argv.index("--") + 1 :] if "--" in sys.argv else sys.argv[1:]
    parser = build_parser()
    args = parser.parse_args(argv)
    files = sorted({path.resolve() for path in args.files})
    missing = [str(p) for p in files if not p.is_file()]
    unsupported = [str(p) for p in files if p.suffix.lower() not in SUPPORTED_SUFFIXES]
    if missing or unsupported:
        problems = ([f"not found: {', '.join(missing)}"] if missing else []) + (
            [f"not {'/'.join(SUPPORTED_SUFFIXES)}: {', '.join(unsupported)}"] if unsupported else []
        )
        parser.error("; ".join(problems))
    index, count = args.shard
    files = files[index::count]
    settings = SkinSettings(
        method=args.method,
        cage_faces=args.cage_faces,
        eps=args.eps,
        max_influences=args.max_influences,
        prune_threshold=args.prune_threshold,
        rigid_parts=not args.no_rigid_parts,
        deform_only=not args.all_bones,
        skin_checkpoint=args.skin_checkpoint or environment_checkpoint(SKIN_CHECKPOINT_ENV),
    )

    stages_seen = []

    def progress(stage, fraction):
        if not stages_seen or stages_seen[-1] != stage:
            stages_seen.append(stage)
            print(f"    {core.stage_label(stage)}", flush=True)

    results = []
    for path in files:
        if not args.quiet:
            print(f"rigging {path}", flush=True)
        start = time.perf_counter()
        try:
            result = rig_file(
                path, args.out, settings, strip=args.strip, progress=None if args.quiet else progress
            )
        except Exception as error:  # one bad file must not stop a library run; the table says why
            if not isinstance(error, core.CageSkinError | ValueError):
                traceback.print_exc()
            result = FileResult(
                path, False, seconds=time.perf_counter() - start, note=f"{type(error).__name__}: {error}"
            )
        results.append(result)
    print(format_table(results), flush=True)
    return 0 if results and all(r.ok for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
