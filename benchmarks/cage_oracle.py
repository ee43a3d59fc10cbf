"""What a cage can represent: the artists' weights fitted through the cage, per cage budget.

Skinning predicts a function on the cage and carries it to the mesh with mean value coordinates (P).
This prints, per character and cage budget, the L1 of the best such function for the artists' own
weights: an upper bound on what any network on that cage can reach. Two fits, both by ridge least
squares on up to 4,000 weighted mesh vertices (`--rows`), then scored on every weighted vertex:

- linear: cage weights W minimising |P W - T|^2, mesh weights clip(P W, 0) renormalised (the cage-heat
  and blending experiments' pathway);
- logit: cage logits Z minimising |P Z - log(T + 1e-3)|^2, mesh weights softmax(P Z) (the networks'
  pathway: `cagenet_engine.skin_weights` maps cage logits with P, then takes the softmax).

    .venv/bin/python benchmarks/cage_oracle.py --subset test --budgets 3000,12000
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from cagenet_engine import CageBinding, build_cage, metrics
from training.data.character import load_character
from training.evaluation.measure import add_character_arguments, artist_target, split_characters

RIDGE = 1e-3
LOG_FLOOR = 1e-3


def fitted_weights(vertices, faces, target, fit_rows, budget, eps):
    """(linear (n,B), logit (n,B), cage faces) of the two fits of `target` through one cage."""
    cage = build_cage(vertices, faces, eps=eps, target_faces=budget, max_faces=2 * budget)
    n_cage = len(cage.vertices)
    P_fit = CageBinding(vertices[fit_rows], cage.vertices, cage.faces).to_mesh(np.eye(n_cage))
    normal = P_fit.T @ P_fit + RIDGE * np.eye(n_cage)
    everywhere = CageBinding(vertices, cage.vertices, cage.faces)
    cage_weights = np.linalg.solve(normal, P_fit.T @ target[fit_rows])
    linear = np.clip(everywhere.to_mesh(cage_weights), 0.0, None)
    totals = linear.sum(axis=1, keepdims=True)
    linear = np.where(totals > 1e-9, linear / np.maximum(totals, 1e-12), 1.0 / linear.shape[1])
    cage_logits = np.linalg.solve(normal, P_fit.T @ np.log(target[fit_rows] + LOG_FLOOR))
    logits = everywhere.to_mesh(cage_logits)
    logits -= logits.max(axis=1, keepdims=True)
    logit = np.exp(logits)
    logit /= logit.sum(axis=1, keepdims=True)
    return linear, logit, len(cage.faces)


def main(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--budgets", default="3000,12000", help="cage face budgets (target faces)")
    parser.add_argument("--eps", type=float, default=0.01)
    parser.add_argument("--rows", type=int, default=4000, help="mesh vertices the fit uses")
    add_character_arguments(parser, subset="test")
    args = parser.parse_args(argv)
    budgets = [int(b) for b in args.budgets.split(",")]
    characters, _ = split_characters(args.cache, args.split, args.subset)
    rng = np.random.default_rng(0)
    scores = {budget: [] for budget in budgets}
    for relative_path, cache_file in characters:
        character = load_character(cache_file)
        _, target = artist_target(character)
        weighted = np.flatnonzero(target.sum(axis=1) > 0)
        fit_rows = rng.choice(weighted, size=min(args.rows, len(weighted)), replace=False)
        cells = []
        for budget in budgets:
            start = time.perf_counter()
            linear, logit, n_faces = fitted_weights(
                character.vertices, character.faces, target, fit_rows, budget, args.eps
            )
            l1 = [metrics.skinning_metrics(w[weighted], target[weighted])["l1"] for w in (linear, logit)]
            scores[budget].append(l1)
            cells.append(
                f"{budget}: {n_faces} faces, linear {l1[0]:.3f}, logit {l1[1]:.3f} "
                f"({time.perf_counter() - start:.0f} s)"
            )
        print(f"{relative_path}: " + " | ".join(cells), flush=True)
    print()
    print("| cage budget | characters | linear fit L1 | logit fit L1 |")
    print("|---|---|---|---|")
    for budget in budgets:
        mean = np.mean(scores[budget], axis=0)
        print(f"| {budget} | {len(scores[budget])} | {mean[0]:.3f} | {mean[1]:.3f} |")


if __name__ == "__main__":
    main()
