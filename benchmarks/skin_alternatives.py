"""Skinning alternatives that need no training, against the network's stored weights.

Three measurements of docs/TRAINING.md "What limits the skinning accuracy", each scored with L1 and
F1 against the artists' weights on the clean meshes of one subset:

- cage heat: bone heat solved on the cage, (K + M H) w = M H p, with K the cage's cotangent stiffness,
  M its lumped mass, H = c / d^2 from the volumetric distance d to the nearest bone and p that bone's
  one-hot (ties share it); clipped, renormalised, carried to the mesh by the mean value coordinates;
- blends of the network's weights O with cage heat H (c = 10): linear (1 - a) O + a H and geometric
  O^(1-a) H^a renormalised;
- a softmax temperature T on the network's weights: O^(1/T) renormalised.

The network's weights are the ones `training/evaluate.py ... --out DIR` kept (DIR/weights/*-clean-ours.npz).

    .venv/bin/python benchmarks/skin_alternatives.py --eval out/eval_val34 --subset validation
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import scipy.sparse
import scipy.sparse.linalg

from cagenet_engine import CageBinding, CageOperators, build_cage, metrics, volumetric_bone_distance
from training.data.character import load_character
from training.evaluation.measure import (
    add_character_arguments,
    artist_target,
    print_mean_table,
    split_characters,
)
from training.evaluation.store import stored_weights, weights_stem

HEAT_SCALES = (3.0, 10.0, 30.0)
BLEND_SCALE = 10.0
BLENDS = (0.0, 0.25, 0.5, 0.75, 1.0)
TEMPERATURES = (1.0, 0.8, 0.6, 0.5, 0.4, 0.3, 0.2)


def normalised(weights):
    """Rows clipped at 0 and scaled to sum 1 (uniform where nothing is left)."""
    weights = np.clip(weights, 0.0, None)
    totals = weights.sum(axis=1, keepdims=True)
    return np.where(totals > 1e-12, weights / np.maximum(totals, 1e-12), 1.0 / weights.shape[1])


def cage_heat(character, skeleton, scales, cage_faces=3000):
    """{c: (n,B) mesh weights} of bone heat solved on the character's cage (shipped cage options)."""
    cage = build_cage(
        character.vertices, character.faces, eps=0.01, target_faces=cage_faces, max_faces=2 * cage_faces
    )
    operators = CageOperators.compute(cage.vertices, cage.faces, k=8)
    stiffness = -operators.laplacian if operators.laplacian.diagonal().mean() < 0 else operators.laplacian
    distance = volumetric_bone_distance(cage.vertices, cage.faces, skeleton).astype(np.float64)
    nearest = distance.min(axis=1)
    source = (distance <= nearest[:, None] * 1.0001 + 1e-9).astype(np.float64)
    source /= source.sum(axis=1, keepdims=True)
    binding = CageBinding(character.vertices, cage.vertices, cage.faces)
    heat = {}
    for scale in scales:
        h = operators.mass * scale / np.maximum(nearest, 1e-3) ** 2
        solve = scipy.sparse.linalg.splu((stiffness + scipy.sparse.diags(h)).tocsc()).solve
        heat[scale] = normalised(binding.to_mesh(normalised(solve(h[:, None] * source))))
    return heat


def scores(weights, target):
    found = metrics.skinning_metrics(weights, target)
    return found["l1"], found["f1"]


def main(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--eval", type=Path, required=True, help="an evaluate.py --out folder")
    add_character_arguments(parser)
    args = parser.parse_args(argv)
    characters, _ = split_characters(args.cache, args.split, args.subset)
    table = {}
    for relative_path, cache_file in characters:
        stored = stored_weights(args.eval, weights_stem(relative_path), "clean", ["ours"])
        if "ours" not in stored:
            continue
        character = load_character(cache_file)
        skeleton, target = artist_target(character)
        ours = stored["ours"]
        heat = cage_heat(character, skeleton, HEAT_SCALES)
        row = {"network": scores(ours, target)}
        row.update({f"cage heat c={c:g}": scores(w, target) for c, w in heat.items()})
        blend = heat[BLEND_SCALE]
        for a in BLENDS[1:-1]:
            row[f"linear blend a={a:g}"] = scores((1 - a) * ours + a * blend, target)
            geometric = np.exp((1 - a) * np.log(ours + 1e-6) + a * np.log(blend + 1e-6))
            row[f"geometric blend a={a:g}"] = scores(normalised(geometric), target)
        for t in TEMPERATURES[1:]:
            row[f"temperature T={t:g}"] = scores(normalised(np.power(ours, 1.0 / t)), target)
        print(
            f"{relative_path}: network L1 {row['network'][0]:.3f}, cage heat c=10 "
            f"{row['cage heat c=10'][0]:.3f}",
            flush=True,
        )
        for name, value in row.items():
            table.setdefault(name, []).append(value)
    print_mean_table(args.subset, table)


if __name__ == "__main__":
    main()
