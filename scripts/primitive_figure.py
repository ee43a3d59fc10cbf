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
LIGHT = np.array([0.3, -0.6, 0.75])


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("out/characters"), help="the character cache")
    parser.add_argument("--out", type=Path, default=Path("docs/training/primitive_humanoids.png"))
    args = parser.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from cagenet_engine.specification import SEGMENT_LABELS
    from training.data import augment, seglabels
    from training.data.character import load_character
    from training.data.primitives import primitive_character

    figure = plt.figure(figsize=(12, 3.6))
    colours = plt.get_cmap("tab10")
    for index, (name, seed, posed) in enumerate(PICKS):
        character = load_character(args.data / name)
        labels = seglabels.character_labels(character)
        rng = np.random.default_rng(seed)
        body, heads, tails = character.vertices, character.heads, character.tails
        if posed and character.n_frames:
            body, heads, tails = augment.pose_character(character, int(rng.integers(character.n_frames)))
        V, F, _, face_labels, drawn = primitive_character(
            heads, tails, character.parents, labels.bone_labels, rng, bounds=(body.min(0), body.max(0))
        )
        axes = figure.add_subplot(1, len(PICKS), index + 1, projection="3d")
        normal = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
        normal /= np.linalg.norm(normal, axis=1, keepdims=True) + 1e-12
        shade = 0.55 + 0.45 * np.clip(normal @ LIGHT, 0.0, 1.0)
        rgb = colours(face_labels % 10)[:, :3] * shade[:, None]
        axes.add_collection3d(Poly3DCollection(V[F], facecolors=rgb, edgecolor="none"))
        centre, radius = (V.min(0) + V.max(0)) / 2, np.ptp(V, axis=0).max() / 2
        axes.set_xlim(centre[0] - radius, centre[0] + radius)
        axes.set_ylim(centre[1] - radius, centre[1] + radius)
        axes.set_zlim(centre[2] - radius, centre[2] + radius)
        axes.view_init(12, -70)
        axes.set_axis_off()
        pose = "posed" if posed else "rest"
        axes.set_title(f"{name.split('-')[0]} ({pose}): {drawn.split(',')[0]}", fontsize=9)
    handles = [plt.Rectangle((0, 0), 1, 1, color=colours(k)) for k in range(len(SEGMENT_LABELS))]
    figure.legend(handles, SEGMENT_LABELS, loc="lower center", ncol=len(SEGMENT_LABELS), fontsize=8,
                  frameon=False)
    plt.tight_layout(rect=(0, 0.07, 1, 1))
    plt.savefig(args.out, dpi=80)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
