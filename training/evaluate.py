"""Measure Cage Skin against what a user would otherwise use, on the held-out test characters.

    python training/evaluate.py                       # every method and variant; writes out/evaluation/
    python training/evaluate.py --methods bone_heat,bone_heat_merged,nearest_bone --variants clean,soup
    python training/evaluate.py --report              # only rebuild the tables from the rows already measured
    python training/evaluate.py --subset all --methods bone_heat,bone_heat_merged,nearest_bone \\
        --out out/evaluation_all                      # the baselines on every character (they learn nothing)
    python training/evaluate.py --report --figures    # also draw the pictures in docs/results/

Data: the character cache (`python -m training.data.build`, ``--cache``, default $CAGENET_CHARACTER_CACHE or
out/characters) and the test list of `training/split.json`. Every character is evaluated as
imported ("clean": seams split, parts separate, as a user has it) and in three wild variants made with
`training.data.augment` (seeded per character and variant): "soup" (every face its own vertices),
"soup_flipped" (soup with a random half of the faces reversed) and "soup_jitter" (soup with Gaussian vertex
noise, sigma 0.002 of the unit box). Ground truth follows every variant vertex to its source vertex.

Skinning methods (`SKIN_METHODS`): "ours" (`cagenet_engine.skin_weights` with the shipped checkpoint, raw
softmax weights); "ours_addon" (the same with the add-on's default clean-up: at most 8 bones per vertex,
weights below 0.01 dropped, `RIGGING_MAX_INFLUENCES` / `RIGGING_PRUNE_THRESHOLD`); "bone_heat" (Blender's
Automatic Weights on the mesh as given); "bone_heat_merged" (Merge by Distance at Blender's default 1e-4
first, what a user tries next); "nearest_bone"; "nocage" (the paper's baseline: DiffusionNet trained and run
on the mesh itself, no cage: `python -m training.train skin --no-cage`,
`training.baselines.diffusionnet_nocage_weights`); "bbw" (libigl, where TetGen can mesh the interior).
Every method gets the deform bones only (the bones that carry ground-truth weight), with child-rule tails by
default; ``--tails imported`` gives every method what a user's armature has in Blender instead (the
importer's tails for .glb/.gltf/.fbx files) and Cage Skin's own methods those tails as Skin repairs them
(`measure.evaluation_skeletons`); such rows go to their own ``--out``:

    python training/evaluate.py --tails imported --out out/evaluation_user_tails --publish test_user_tails

Metrics per row (one character, one variant, one method), in unit-box units (the cache stores unit-box
coordinates): RigNet's L1, precision, recall and F1 of influential bones (> 1e-4)
(`cagenet_engine.metrics.skinning_metrics`), mean and max LBS vertex distance over the character's own
sampled animation frames (`cagenet_engine.metrics.deformation_distances`), the fraction of vertices left
with no weight, seconds, and whether the method failed (bone heat's "failed to find solution" warning,
TetGen refusing or crashing, an exception). A failed method's weights are scored as the user gets them:
unweighted vertices have L1 1 against their ground truth, and, as Blender's Armature modifier does, they stay
at their rest position in the LBS frames.

Segmentation (skipped with `--no-seg`): face accuracy of `cagenet_engine.segment` ("ours") and of the
no-cage DiffusionNet ("nocage", `python -m training.train seg --no-cage`) on the humanoid test characters,
clean, souped, and souped with half the faces flipped (the paper's "souped" set); faces are
labelled by CageNet's rule (mean of the three vertices' logits), ground-truth faces by the label two or
three of their corners share.

Outputs in ``--out`` (default out/evaluation): ``skinning.jsonl`` and ``segmentation.jsonl`` (one row per
measurement; a rerun skips rows already there, so an interrupted run resumes), ``tables.md`` (the tables of
docs/RESULTS.md) and ``weights/`` (clean-variant weights for the pictures).

The work itself is in `training.evaluation`: `measure` (variants, methods, scores), `store` (the row and
weight files), `tables` and `figures`; this file is the command line.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

if __package__ in (None, ""):  # `python training/evaluate.py` from a fresh clone
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

# training.baselines imports numpy only; training.evaluation imports bpy before the engine's pymeshlab
from training import baselines  # noqa: E402
from training.evaluation import figures, measure, store, tables  # noqa: E402
from training.evaluation.measure import SEG_METHODS, SKIN_METHODS, SUBSETS, VARIANTS  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parent.parent
# where `python -m training.data.build --cache out/characters` writes it, as training reads it
DEFAULT_CACHE = Path(os.environ.get("CAGENET_CHARACTER_CACHE", REPO_ROOT / "out" / "characters"))
DEFAULT_SPLIT = REPO_ROOT / "training" / "split.json"
DEFAULT_OUT = REPO_ROOT / "out" / "evaluation"
# the no-cage baselines' checkpoints (python -m training.train {skin,seg} --no-cage, copied here from
# out/training/*_nocage/)
DEFAULT_NOCAGE_SKIN = baselines.NOCAGE_CHECKPOINT_DIR / "nocage_skin"
DEFAULT_NOCAGE_SEG = baselines.NOCAGE_CHECKPOINT_DIR / "nocage_seg"


def build_parser():
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__,
    )
    parser.add_argument("--cache", type=Path, default=DEFAULT_CACHE, help="character cache folder")
    parser.add_argument("--split", type=Path, default=DEFAULT_SPLIT, help="split.json (see --subset)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="where the rows and tables go")
    parser.add_argument("--methods", default=",".join(SKIN_METHODS), help="comma-separated skinning methods")
    parser.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated variants")
    parser.add_argument(
        "--subset",
        choices=SUBSETS,
        default="test",
        help="which characters of the split (all = every loaded character: for the baselines only)",
    )
    parser.add_argument("--characters", default="", help="comma-separated substrings of test paths to keep")
    parser.add_argument("--seed", type=int, default=0, help="seeds the wild variants")
    parser.add_argument(
        "--tails",
        choices=measure.TAILS,
        default="child",
        help="bone tails: child = every method the child rule (the tables' protocol); imported = what a "
        "user's armature has, the importer's tails for .glb/.gltf/.fbx files, repaired for Cage Skin's "
        "methods as Skin repairs them (measure into its own --out)",
    )
    parser.add_argument("--skin-checkpoint", default=None, help="skin checkpoint NAME (default: shipped)")
    parser.add_argument("--seg-checkpoint", default=None, help="seg checkpoint NAME (default: shipped)")
    parser.add_argument(
        "--nocage-skin-checkpoint", default=DEFAULT_NOCAGE_SKIN, help="no-cage skin NAME (%(default)s)"
    )
    parser.add_argument(
        "--nocage-seg-checkpoint", default=DEFAULT_NOCAGE_SEG, help="no-cage seg NAME (%(default)s)"
    )
    parser.add_argument("--seg-methods", default=",".join(SEG_METHODS), help="comma-separated seg methods")
    parser.add_argument(
        "--cage-faces",
        type=int,
        default=0,
        help="cage face budget for ours (0: the budget each checkpoint was trained with)",
    )
    parser.add_argument("--bbw-timeout", type=float, default=120, help="seconds allowed per BBW solve")
    parser.add_argument("--no-seg", action="store_true", help="skip segmentation")
    parser.add_argument("--report", action="store_true", help="only rebuild tables.md from the stored rows")
    parser.add_argument("--figures", action="store_true", help="also draw docs/results/*.png")
    parser.add_argument(
        "--publish", default="", help="also copy the tables and rows to docs/results/PUBLISH_*.md/.jsonl"
    )
    parser.add_argument(
        "--figure-characters",
        default="Goblin,Llama,player_robot,Animated_Human",
        help="comma-separated substrings of the test characters to draw",
    )
    return parser


def main(argv=None):
    args = build_parser().parse_args(argv)
    args.methods = [m for m in args.methods.split(",") if m]
    args.variants = [v for v in args.variants.split(",") if v]
    args.seg_methods = [m for m in args.seg_methods.split(",") if m]
    for name, chosen, allowed in (
        ("method", args.methods, SKIN_METHODS),
        ("variant", args.variants, VARIANTS),
        ("segmentation method", args.seg_methods, SEG_METHODS),
    ):
        bad = [c for c in chosen if c not in allowed]
        if bad:
            raise SystemExit(f"unknown {name}(s) {bad}; choose from {', '.join(allowed)}")
    args.out.mkdir(parents=True, exist_ok=True)
    only = [w for w in args.characters.split(",") if w]
    characters, split = measure.split_characters(args.cache, args.split, args.subset, only)
    unavailable = {}
    if args.report:
        skin_rows = store.read_rows(args.out / "skinning.jsonl")
        seg_rows = store.read_rows(args.out / "segmentation.jsonl")
    else:
        # the pipeline runs each network with the cage budget it was trained with unless told otherwise
        args.skin_options = args.seg_options = {"cage_faces": args.cage_faces} if args.cage_faces else {}
        skin_rows, unavailable = measure.evaluate_skinning(characters, split, args)
        seg_rows = [] if args.no_seg else measure.evaluate_segmentation(characters, split, args)
    in_split = {relative_path for relative_path, _ in characters}
    skin_rows = [r for r in skin_rows if r["character"] in in_split]
    seg_rows = [r for r in seg_rows if r["character"] in in_split]
    text = tables.report(
        skin_rows,
        seg_rows,
        unavailable,
        skin_checkpoint=args.skin_checkpoint,
        seg_checkpoint=args.seg_checkpoint,
        nocage_checkpoints=(
            ("no-cage skin", args.nocage_skin_checkpoint),
            ("no-cage seg", args.nocage_seg_checkpoint),
        ),
    )
    (args.out / "tables.md").write_text(text)
    print(text)
    if args.publish:
        store.publish(args.publish, text, skin_rows, seg_rows)
    if args.figures:
        names = [w for w in args.figure_characters.split(",") if w]
        figures.draw_figures(characters, args.out, store.RESULTS_DIR, names, seed=args.seed)


if __name__ == "__main__":
    main()
