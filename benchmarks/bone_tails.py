"""Bone heat and Automatic Weights with the two sets of bone tails a character cache holds, side by side.

    .venv/bin/python benchmarks/bone_tails.py --subset test
    .venv/bin/python benchmarks/bone_tails.py --subset validation --importers-only

The evaluation (`training/evaluate.py`) gives every method the cache's skeleton, whose tails follow the
child rule (`training.data.character.derive_tails`: a bone points at its child's head, a leaf continues
its parent). In Blender a user's armature has the tails its importer made (`tails_imported` in the cache,
read from Blender for .glb/.gltf/.fbx), and that is what Skin (`cagenet_addon.scene_io.armature_skeleton`)
and Blender's own Automatic Weights use there. This prints, per character of a subset, L1 against the
artists' weights of `skin_weights` with the add-on's defaults (Rigid Parts, at most 8 bones, weights under
0.01 dropped) and of Automatic Weights after Merge by Distance, each with the child-rule tails and with
the importer's, and ours as Skin runs it (the importer's tails, repaired by `repair_tails` where they
are not the armature's chains). `--importers-only` keeps the characters Blender imported (.glb, .gltf,
.fbx): the other sources' `tails_imported` are their loaders' guesses, not what a Blender user sees.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import bpy  # noqa: F401  (before the engine's pymeshlab: both ship libembree4)
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cagenet_engine import (  # noqa: E402
    RIGGING_MAX_INFLUENCES,
    RIGGING_PRUNE_THRESHOLD,
    metrics,
    repair_tails,
    skin_weights,
)
from training import baselines  # noqa: E402
from training.data.character import load_character  # noqa: E402
from training.evaluation.measure import (  # noqa: E402
    IMPORTED_BY_BLENDER,
    add_character_arguments,
    artist_target,
    make_variant,
    split_characters,
    variant_rng,
)


def ours_l1(mesh, skeleton, target):
    """L1 of `skin_weights` with the add-on's defaults (Rigid Parts, the clean-up) against `target`."""
    weights = skin_weights(
        mesh.vertices, mesh.faces, skeleton, part_ids=mesh.part_ids, rigid_parts=True,
        max_influences=RIGGING_MAX_INFLUENCES, prune_threshold=RIGGING_PRUNE_THRESHOLD,
    )
    return metrics.skinning_metrics(weights.astype(np.float64), target)["l1"]


def blender_l1(mesh, skeleton, target):
    """L1 of Automatic Weights after Merge by Distance against `target` (unweighted rows count 1)."""
    blender = baselines.automatic_weights(
        mesh.vertices, mesh.faces, skeleton, merge_distance=baselines.BLENDER_MERGE_DISTANCE
    )
    totals = blender.weights.sum(axis=1, keepdims=True)
    weights = np.divide(blender.weights, totals, out=np.zeros_like(blender.weights), where=totals > 0)
    return metrics.skinning_metrics(weights, target)["l1"]


def main(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_character_arguments(parser)
    parser.add_argument("--importers-only", action="store_true", help="only .glb, .gltf and .fbx characters")
    parser.add_argument(
        "--repaired-only", action="store_true",
        help="only characters whose importer's tails Skin repairs (with --subset all: every such file of the "
        "shared folder; bone heat learns nothing, so the training characters measure it as well)",
    )
    args = parser.parse_args(argv)
    characters, _ = split_characters(args.cache, args.split, args.subset)
    if args.importers_only:
        characters = [c for c in characters if c[0].endswith(IMPORTED_BY_BLENDER)]
    columns = (
        "ours, child rule", "AW, child rule", "ours, importer's", "AW, importer's", "ours, as Skin runs"
    )
    print("| character | " + " | ".join(columns) + " |")
    print("|---|" + "---|" * len(columns))
    table = {name: [] for name in columns}
    for relative_path, cache_file in characters:
        character = load_character(cache_file)
        derived, target = artist_target(character)
        imported, _ = character.skeleton(deform_only=True, tails="imported")
        # what Skin does with the importer's tails: keeps them, or repairs them when they are not the chains
        as_skin_runs, repaired = repair_tails(imported)
        if args.repaired_only and not repaired:
            continue
        mesh = make_variant(character, "clean", variant_rng(relative_path, "clean", 0))
        target = target[mesh.source_vertex]

        row = [
            ours_l1(mesh, derived, target), blender_l1(mesh, derived, target),
            ours_l1(mesh, imported, target), blender_l1(mesh, imported, target),
        ]
        row.append(ours_l1(mesh, as_skin_runs, target) if repaired else row[2])
        for name, value in zip(columns, row, strict=True):
            table[name].append(value)
        print(f"| {relative_path} | " + " | ".join(f"{v:.3f}" for v in row) + " |", flush=True)
    measured = len(table[columns[0]])
    means = [float(np.mean(table[name])) for name in columns]
    print(f"| mean of {measured} | " + " | ".join(f"**{m:.3f}**" for m in means) + " |")
    for ours, blender in (("ours, child rule", "AW, child rule"), ("ours, importer's", "AW, importer's"),
                          ("ours, as Skin runs", "AW, importer's")):
        lower = sum(a < b for a, b in zip(table[ours], table[blender], strict=True))
        print(f"{ours} lower than {blender} on {lower} of {measured}")


if __name__ == "__main__":
    main()
