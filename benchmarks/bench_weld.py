"""Benchmark of welding a drifted soup for bone heat: the matching edges, against offering every pair.

    .venv/bin/python benchmarks/bench_weld.py [--faces 40000,200000] [--sigma 0.002]

A sphere of random points (its convex hull: F faces) becomes a soup, every corner its own vertex, and
every corner moves by Gaussian noise of `--sigma` of the mesh's size (the evaluation's jittered soups:
0.002). Side by side in one process: `weld._matching_edge_joins` (every edge offered its nearest few edges
by midpoint first, every edge within the radius only where those cannot settle it) and the rule it
replaced, every pair of edges within the radius offered at once (`every_pair_edge_joins` below, the
engine's code before 2026-12-18's evening). Both must give the same joins; the script says whether they
do, then times the whole `weld_for_heat`.

2026-12-18, this 2-core machine, shared: 200K faces at sigma 0.002, 10.6 s against 53.9 s (the whole weld
16.4 s, about 55 s before); 40K faces, 0.83 s against 1.27 s; at sigma 0.0005 and 200K faces, 6.9 s
against 47.5 s. The jittered soups of the 49 validation and test characters give the same joins too.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.spatial import ConvexHull, cKDTree

from cagenet_engine import weld


def every_pair_edge_joins(V, F, radius, part_ids=None):
    """The matching-edge joins with every pair of edges whose midpoints lie within radius offered."""
    edges = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]).astype(np.int64)
    middles = 0.5 * (V[edges[:, 0]] + V[edges[:, 1]])
    pairs = cKDTree(middles).query_pairs(radius, output_type="ndarray").astype(np.int64).reshape(-1, 2)
    cost, swap, farther = weld._edge_pair_costs(V, edges, pairs[:, 0], pairs[:, 1])
    keep = farther < radius
    if part_ids is not None:
        keep &= part_ids[edges[pairs[:, 0], 0]] == part_ids[edges[pairs[:, 1], 0]]
    pairs, swap, cost = pairs[keep], swap[keep], cost[keep]
    both = np.concatenate([pairs, pairs[:, ::-1]])
    both_cost = np.concatenate([cost, cost])
    order = np.lexsort((both[:, 1], both_cost, both[:, 0]))  # least cost, then the first listed
    first = np.ones(len(order), bool)
    first[1:] = both[order[1:], 0] != both[order[:-1], 0]
    best = np.full(len(edges), -1, np.int64)
    best[both[order[first], 0]] = both[order[first], 1]
    mutual = (best[pairs[:, 0]] == pairs[:, 1]) & (best[pairs[:, 1]] == pairs[:, 0])
    pairs, swap, cost = pairs[mutual], swap[mutual], cost[mutual]
    a, b = edges[pairs[:, 0]], edges[pairs[:, 1]]
    b = np.where(swap[:, None], b[:, ::-1], b)
    order = np.lexsort((pairs[:, 0], cost))
    return np.stack([a[order], b[order]], axis=2).reshape(-1, 2)


def drifted_sphere_soup(n_faces, sigma, seed=0):
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(n_faces // 2 + 2, 3))
    points /= np.linalg.norm(points, axis=1, keepdims=True)
    faces = ConvexHull(points).simplices
    soup = points[faces].reshape(-1, 3)
    soup += rng.normal(scale=sigma * np.ptp(soup, axis=0).max(), size=soup.shape)
    return soup, np.arange(len(soup), dtype=np.int64).reshape(-1, 3)


def main(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--faces", default="40000,200000", help="comma-separated face counts")
    parser.add_argument("--sigma", type=float, default=0.002, help="noise, as a share of the mesh's size")
    args = parser.parse_args(argv)
    weld.weld_for_heat(*drifted_sphere_soup(200, args.sigma))  # compiles the numba join loop once
    print("| faces | every pair (s) | nearest first (s) | same joins | joins | weld_for_heat (s) |")
    print("|---|---|---|---|---|---|")
    for n_faces in (int(f) for f in args.faces.split(",")):
        V, F = drifted_sphere_soup(n_faces, args.sigma)
        radius = weld.SOUP_EDGE_FRACTION * np.ptp(V, axis=0).max()
        start = time.perf_counter()
        reference = every_pair_edge_joins(V, F, radius)
        every_pair = time.perf_counter() - start
        start = time.perf_counter()
        found = weld._matching_edge_joins(V, F, radius, None)
        nearest = time.perf_counter() - start
        same = found.shape == reference.shape and bool((found == reference).all())
        start = time.perf_counter()
        weld.weld_for_heat(V, F)
        weld_seconds = time.perf_counter() - start
        row = (len(F), f"{every_pair:.2f}", f"{nearest:.2f}", same, len(found) // 2, f"{weld_seconds:.2f}")
        print("| " + " | ".join(str(cell) for cell in row) + " |", flush=True)


if __name__ == "__main__":
    main()
