"""Bone heat on the mesh (`skin_weights`' default) against the network, on one subset's meshes.

Scores L1 and F1 against the artists' weights for: the network's weights that `training/evaluate.py
... --out DIR` stored (DIR/weights/*-clean-ours.npz, from before heat became the default; clean meshes
only), and `skin_weights` with method "heat" raw, with Rigid Parts, and with Rigid Parts and the add-on's
clean-up, on the clean meshes or on one wild variant of the evaluation (`--variant`, made as
`training/evaluate.py` makes it, seed 0). docs/RESULTS.md "Bone heat on the mesh" quotes its tables.

    .venv/bin/python benchmarks/heat_validation.py --eval out/eval_val34 --subset validation
    .venv/bin/python benchmarks/heat_validation.py --subset validation --variant soup_jitter
    .venv/bin/python benchmarks/heat_validation.py --subset validation --caps 4,6,8,0   # Max Influences
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from cagenet_engine import (
    RIGGING_MAX_INFLUENCES,
    RIGGING_PRUNE_THRESHOLD,
    limit_influences,
    metrics,
    skin_weights,
)
from training.data.character import load_character
from training.evaluation.measure import (
    VARIANTS,
    add_character_arguments,
    artist_target,
    make_variant,
    print_mean_table,
    split_characters,
    variant_rng,
)
from training.evaluation.store import stored_weights, weights_stem

CLEAN_UP = {"max_influences": RIGGING_MAX_INFLUENCES, "prune_threshold": RIGGING_PRUNE_THRESHOLD}
HEAT_RUNS = {
    "bone heat": {},
    "bone heat, rigid parts": {"rigid_parts": True},
    "bone heat, rigid parts and add-on clean-up": {"rigid_parts": True, **CLEAN_UP},
}


def main(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--eval", type=Path, help="an evaluate.py --out folder with the network's weights")
    add_character_arguments(parser)
    parser.add_argument("--variant", default="clean", choices=VARIANTS, help="the meshes scored")
    parser.add_argument("--seed", type=int, default=0, help="the variants' seed (evaluate.py's default)")
    parser.add_argument(
        "--caps", default="",
        help="also score Rigid Parts with the clean-up at these Max Influences (comma-separated, 0: no cap; "
        "weights under the add-on's Prune Below dropped), e.g. 4,6,8,0",
    )
    args = parser.parse_args(argv)
    caps = [int(c) for c in args.caps.split(",") if c.strip()]
    if any(c < 0 for c in caps):
        parser.error(f"--caps must be integers >= 0 (0: no cap), got {args.caps!r}")
    characters, _ = split_characters(args.cache, args.split, args.subset)
    table = {}
    for relative_path, cache_file in characters:
        character = load_character(cache_file)
        skeleton, target = artist_target(character)
        mesh = make_variant(character, args.variant, variant_rng(relative_path, args.variant, args.seed))
        target = target[mesh.source_vertex]
        row = {}
        stem = weights_stem(relative_path)
        stored = {} if args.eval is None else stored_weights(args.eval, stem, args.variant, ["ours"])
        if "ours" in stored:
            row["network (stored)"] = metrics.skinning_metrics(stored["ours"], target)
        for name, options in HEAT_RUNS.items():
            weights = skin_weights(mesh.vertices, mesh.faces, skeleton, part_ids=mesh.part_ids, **options)
            row[name] = metrics.skinning_metrics(weights.astype(np.float64), target)
            if options == {"rigid_parts": True}:
                rigid = weights
        for cap in caps:
            capped = limit_influences(
                rigid, max_influences=cap or None, prune_threshold=RIGGING_PRUNE_THRESHOLD
            )
            name = f"rigid parts, at most {cap or 'any number of'} bones, < {RIGGING_PRUNE_THRESHOLD} dropped"
            row[name] = metrics.skinning_metrics(capped, target)
        print(relative_path, " ".join(f"{name}: {m['l1']:.3f}" for name, m in row.items()), flush=True)
        for name, found in row.items():
            table.setdefault(name, []).append((found["l1"], found["f1"]))
    print_mean_table(f"{args.subset}, {args.variant}", table)


if __name__ == "__main__":
    main()
