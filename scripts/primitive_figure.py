"""docs/training/primitive_humanoids.png: four training humanoids as `--primitive-variants` rebuilds them.

    .venv/bin/python scripts/primitive_figure.py [--data out/characters] [--out FILE.png]

Each panel is `training.data.primitives.primitive_character` on one character of the cache (its rest
pose, or a sampled frame's pose as `preprocess.make_variants` uses for half of the copies), each face
coloured by its label.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

# (cache file, seed of the draws, posed)
PICKS = (
    ("Barbarian-cefc311a0e10c785-v1.npz", 3, False),
    ("CesiumMan-98132e97a052b51c-v1.npz", 1, False),
    ("Zombie-203d76f29b12c585-v1.npz", 5, True),
    ("Knight-60428e3abc09ba83-v1.npz", 8, True),
)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("out/characters"), help="the character cache")
    parser.add_argument("--out", type=Path, default=Path("docs/training/primitive_humanoids.png"))
    args = parser.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cagenet_engine.specification import SEGMENT_LABELS
    from training.data import augment, seglabels
    from training.data.character import load_character
    from training.data.primitives import primitive_character
    from training.evaluation.figures import draw_mesh

    figure, axes_row = plt.subplots(1, len(PICKS), figsize=(12, 3.6))
    colours = np.asarray(matplotlib.colormaps["tab10"].colors)[:, :3]  # as the results' segmentation figures
    for axes, (name, seed, posed) in zip(axes_row, PICKS, strict=True):
        character = load_character(args.data / name)
        labels = seglabels.character_labels(character)
        rng = np.random.default_rng(seed)
        body, heads, tails = character.vertices, character.heads, character.tails
        if posed and character.n_frames:
            body, heads, tails = augment.pose_character(character, int(rng.integers(character.n_frames)))
        V, F, _, face_labels, drawn = primitive_character(
            heads, tails, character.parents, labels.bone_labels, rng, bounds=(body.min(0), body.max(0))
        )
        draw_mesh(axes, V, F, colours[face_labels])
        pose = "posed" if posed else "rest"
        axes.set_title(f"{name.split('-')[0]} ({pose}): {drawn.split(',')[0]}", fontsize=9)
    handles = [plt.Rectangle((0, 0), 1, 1, color=colours[k]) for k in range(len(SEGMENT_LABELS))]
    figure.legend(handles, SEGMENT_LABELS, loc="lower center", ncol=len(SEGMENT_LABELS), fontsize=8,
                  frameon=False)
    plt.tight_layout(rect=(0, 0.07, 1, 1))
    plt.savefig(args.out, dpi=80)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
