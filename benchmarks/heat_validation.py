"""Bone heat on the mesh (`skin_weights`' default) against the network, on one subset's clean meshes.

Scores L1 and F1 against the artists' weights for: the network's weights that `training/evaluate.py
... --out DIR` stored (DIR/weights/*-clean-ours.npz, from before heat became the default), and
`skin_weights` with method "heat" raw, with Rigid Parts, and with Rigid Parts and the add-on's clean-up.
docs/RESULTS.md "Bone heat on the mesh" quotes its validation table.

    .venv/bin/python benchmarks/heat_validation.py --eval out/eval_val34 --subset validation
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from cagenet_engine import RIGGING_MAX_INFLUENCES, RIGGING_PRUNE_THRESHOLD, metrics, skin_weights
from training.data.character import load_character
from training.evaluation.measure import (
    add_character_arguments,
    artist_target,
    print_mean_table,
    split_characters,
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
    args = parser.parse_args(argv)
    characters, _ = split_characters(args.cache, args.split, args.subset)
    table = {}
    for relative_path, cache_file in characters:
        character = load_character(cache_file)
        skeleton, target = artist_target(character)
        row = {}
        stem = weights_stem(relative_path)
        stored = {} if args.eval is None else stored_weights(args.eval, stem, "clean", ["ours"])
        if "ours" in stored:
            row["network (stored)"] = metrics.skinning_metrics(stored["ours"], target)
        for name, options in HEAT_RUNS.items():
            weights = skin_weights(character.vertices, character.faces, skeleton, **options)
            row[name] = metrics.skinning_metrics(weights.astype(np.float64), target)
        print(relative_path, " ".join(f"{name}: {m['l1']:.3f}" for name, m in row.items()), flush=True)
        for name, found in row.items():
            table.setdefault(name, []).append((found["l1"], found["f1"]))
    print_mean_table(args.subset, table)


if __name__ == "__main__":
    main()
