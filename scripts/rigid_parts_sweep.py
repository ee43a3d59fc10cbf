"""Choose the rigid-part share on stored weights: L1 and F1 with and without `rigid_part_weights`.

Reads the clean-variant weights an evaluation run kept (`training/evaluate.py ... --out DIR` writes
DIR/weights/<stem>-clean-<method>.npz) and the artist weights of the same characters from the cache, and
prints, per share threshold, the mean L1 / F1 over hard-surface and organic characters and how many
vertices changed. No network runs here: the sweep takes seconds.

    .venv/bin/python scripts/rigid_parts_sweep.py --eval out/eval_val34 --subset validation
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from cagenet_engine import metrics
from cagenet_engine.rigid import (
    RIGID_EXTENT,
    RIGID_MAX_AREA,
    RIGID_MIN_FACES,
    RIGID_SMALL_SHARE,
    RIGID_TINY_EXTENT,
    dominant_share,
    mesh_pieces,
    rigid_part_weights,
    vertex_areas,
)
from training.data.character import load_character
from training.evaluation.measure import add_character_arguments, artist_target, split_characters
from training.evaluation.store import stored_weights, weights_stem

ARTIST_RIGID = 0.95  # an artist's piece counts as weighted to one bone above this share


def main(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--eval", type=Path, required=True, help="an evaluate.py --out folder")
    add_character_arguments(parser)
    parser.add_argument("--method", default="ours")
    parser.add_argument("--shares", default="0.5,0.6,0.7,0.8,0.9")
    parser.add_argument(
        "--max-area", type=float, default=RIGID_MAX_AREA, help="largest area share made rigid"
    )
    parser.add_argument("--extent", type=float, default=RIGID_EXTENT,
                        help="pieces this small are rigid when their share reaches the small-piece share")
    parser.add_argument("--small-share", type=float, default=RIGID_SMALL_SHARE,
                        help="the share a small piece needs (0: any, the rule before 2026-12-25)")
    parser.add_argument("--tiny-extent", type=float, default=RIGID_TINY_EXTENT,
                        help="pieces this small are rigid whatever their share")
    args = parser.parse_args(argv)
    shares = [float(s) for s in args.shares.split(",")]
    characters, split = split_characters(args.cache, args.split, args.subset)
    hard = set(split.get("hard_surface", []))
    rows = []
    for relative_path, cache_file in characters:
        stored = stored_weights(args.eval, weights_stem(relative_path), "clean", [args.method])
        if args.method not in stored:
            continue
        character = load_character(cache_file)
        _, target = artist_target(character)
        predicted = stored[args.method]
        base = metrics.skinning_metrics(predicted, target)
        # How rigid the artist made the pieces: the artist's own dominant bone carries >= ARTIST_RIGID of
        # a piece of RIGID_MIN_FACES faces or more.
        pieces = mesh_pieces(character.vertices, character.faces, part_ids=character.part_ids)
        _, truth_share = dominant_share(target, vertex_areas(character.vertices, character.faces), pieces)
        faces_per_piece = np.bincount(pieces[character.faces[:, 0]], minlength=len(truth_share))
        counted = faces_per_piece >= RIGID_MIN_FACES
        row = {
            "name": relative_path,
            "hard": relative_path in hard,
            "base": base,
            "pieces": int(counted.sum()),
            "artist_rigid": int((counted & (truth_share >= ARTIST_RIGID)).sum()),
        }
        for share in shares:
            rigid, info = rigid_part_weights(
                character.vertices,
                character.faces,
                predicted,
                part_ids=character.part_ids,
                share=share,
                max_area=args.max_area,
                extent=args.extent,
                small_share=args.small_share,
                tiny_extent=args.tiny_extent,
                return_pieces=True,
            )
            m = metrics.skinning_metrics(rigid, target)
            changed = float(info["rigid"][info["pieces"]].mean())
            row[share] = (m["l1"], m["f1"], changed, int(info["rigid"].sum()))
        rows.append(row)
        print(
            f"{relative_path:70s} hard={row['hard']!s:5s} pieces={row['pieces']:4d} artist-rigid="
            f"{row['artist_rigid']:4d} L1 {base['l1']:.3f} -> "
            + " ".join(f"{s}:{row[s][0]:.3f}/{row[s][2]:.2f}" for s in shares),
            flush=True,
        )
    print(
        f"\npieces of {RIGID_MIN_FACES}+ faces: {sum(r['pieces'] for r in rows)}, the artists weighted "
        f"{sum(r['artist_rigid'] for r in rows)} to one bone ({ARTIST_RIGID:.0%} of their weight or more)\n"
    )
    print(
        "| characters | n | base L1 | base F1 | "
        + " | ".join(f"share {s}: L1 / F1 / rigid verts" for s in shares)
        + " |"
    )
    print("|---" * (4 + len(shares)) + "|")
    for label, keep in (("hard-surface", True), ("organic", False), ("all", None)):
        chosen = [r for r in rows if keep is None or r["hard"] == keep]
        if not chosen:
            continue
        cells = [
            f"{np.mean([r['base']['l1'] for r in chosen]):.3f}",
            f"{np.mean([r['base']['f1'] for r in chosen]):.3f}",
        ]
        for s in shares:
            cells.append(
                f"{np.mean([r[s][0] for r in chosen]):.3f} / {np.mean([r[s][1] for r in chosen]):.3f} / "
                f"{np.mean([r[s][2] for r in chosen]):.2f}"
            )
        print(f"| {label} | {len(chosen)} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
