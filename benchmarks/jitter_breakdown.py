"""Where bone heat loses on the evaluation's jittered soups: the weld, or the noise itself.

    .venv/bin/python benchmarks/jitter_breakdown.py --subset test
    .venv/bin/python benchmarks/jitter_breakdown.py --subset validation

For every character of the subset, L1 against the artists' weights of `bone_heat_weights` (Skin's default
method) on:

- the clean mesh, every vertex counted once, and counted as the soup counts it (once per face it is in:
  a soup's rows are its faces' corners, so the soup rows of the evaluation weigh a vertex by its faces);
- its jittered soup ("soup_jitter", made as `training/evaluate.py` makes it, seed 0), welded by
  `weld_for_heat` as Skin welds it;
- the same jittered soup welded by the truth: every copy joined with the other copies of its source
  vertex (the clean mesh's own weld), nothing else joined, each welded vertex at the mean of its copies.
  What is left between this row and the clean one is the noise itself (normals, distances, visibility);
  what lies between it and the row above is the weld's mistakes.

and how far `weld_for_heat` is from the truth: the matching-edge joins that pair copies of different
vertices (`weld._matching_edge_joins`, before the vertex joins), and after the whole weld the copies left
apart from their fellows (splits) and the different vertices joined into one (merges).

2026-12-25 (docs/RESULTS.md "Bone heat on the mesh"): mean L1, test: clean 0.193, clean per corner 0.196,
jittered 0.232, jittered with the true weld 0.210; validation: 0.587 / 0.555 / 0.580 / 0.562.
"""

from __future__ import annotations

import argparse

import numpy as np

from cagenet_engine import bone_heat_weights, metrics, weld
from training.data.character import load_character
from training.evaluation.measure import (
    add_character_arguments,
    artist_target,
    make_variant,
    split_characters,
    variant_rng,
)


def true_weld(character, mesh):
    """((representative, welded faces, fraction), truth) for `mesh`, a soup of `character`'s rest mesh: the
    weld joining exactly the copies of one welded source vertex (what `weld_for_heat` would return if it
    were right), and `truth`, the welded source vertex of every soup vertex."""
    source = np.asarray(character.vertices, np.float64)
    extent = float(np.ptp(source, axis=0).max())
    clean = weld._weld(source, np.asarray(character.faces), weld.WELD_FRACTION * extent,
                       np.asarray(character.part_ids))
    truth = clean[mesh.source_vertex]
    first = np.full(len(source), len(mesh.vertices), np.int64)
    np.minimum.at(first, truth, np.arange(len(mesh.vertices)))
    representative = first[truth]
    return (representative, weld.welded_faces(mesh.faces, representative), weld.SOUP_WELD_FRACTION), truth


def l1(weights, target):
    """RigNet's L1 of (n,B) weights against the artists' (n,B)."""
    return metrics.skinning_metrics(np.asarray(weights, np.float64), target)["l1"]


def weld_errors(truth, representative):
    """(splits, merges): copies of one vertex left in more than one welded vertex (extra groups), and
    welded vertices holding copies of more than one vertex (extra vertices)."""
    pairs = np.unique(np.stack([truth, representative], axis=1), axis=0)
    return len(pairs) - len(np.unique(truth)), len(pairs) - len(np.unique(representative))


def main(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_character_arguments(parser, subset="test")
    parser.add_argument("--seed", type=int, default=0, help="the variants' seed (evaluate.py's default)")
    args = parser.parse_args(argv)
    characters, _ = split_characters(args.cache, args.split, args.subset)
    print("| character | vertices | clean | clean, per corner | jittered | jittered, true weld | "
          "wrong edge joins | splits | merges |\n|---|---|---|---|---|---|---|---|---|")
    rows = []
    for relative_path, cache_file in characters:
        character = load_character(cache_file)
        skeleton, target = artist_target(character)
        clean = make_variant(character, "clean", variant_rng(relative_path, "clean", args.seed))
        mesh = make_variant(character, "soup_jitter", variant_rng(relative_path, "soup_jitter", args.seed))
        soup_target = target[mesh.source_vertex]

        clean_weights = bone_heat_weights(clean.vertices, clean.faces, skeleton, part_ids=clean.part_ids)
        clean_l1 = l1(clean_weights, target)
        corner_l1 = l1(clean_weights[mesh.source_vertex], soup_target)
        made = weld.weld_for_heat(mesh.vertices, mesh.faces, part_ids=mesh.part_ids)
        jitter_l1 = l1(bone_heat_weights(mesh.vertices, mesh.faces, skeleton, part_ids=mesh.part_ids,
                                         weld=made), soup_target)
        right, truth = true_weld(character, mesh)
        true_l1 = l1(bone_heat_weights(mesh.vertices, mesh.faces, skeleton, part_ids=mesh.part_ids,
                                       weld=right), soup_target)
        extent = float(np.ptp(mesh.vertices, axis=0).max())
        joins = weld._matching_edge_joins(mesh.vertices, mesh.faces, weld.SOUP_EDGE_FRACTION * extent,
                                          mesh.part_ids).reshape(-1, 2, 2)
        wrong = int((truth[joins[:, :, 0]] != truth[joins[:, :, 1]]).any(axis=1).sum())
        splits, merges = weld_errors(truth, made[0])
        rows.append((clean_l1, corner_l1, jitter_l1, true_l1))
        print(f"| {relative_path} | {len(np.unique(truth))} | {clean_l1:.3f} | {corner_l1:.3f} | "
              f"{jitter_l1:.3f} | {true_l1:.3f} | {wrong} of {len(joins)} | {splits} | {merges} |",
              flush=True)
    mean = np.mean(rows, axis=0)
    change = [f"{m:.3f} ({100 * (m / mean[0] - 1):+.1f}%)" for m in mean[1:]]
    print(f"| mean of {len(rows)} | | {mean[0]:.3f} | {' | '.join(change)} | | | |")


if __name__ == "__main__":
    main()
