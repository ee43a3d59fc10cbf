"""The pictures of docs/results/: skin weights as colours (clean, and the soup with half the faces
flipped), segmentation labels, and LBS error maps, drawn with matplotlib from the weights and labels
`training.evaluation.store` kept.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cagenet_engine import metrics
from training.data.character import load_character
from training.evaluation import store
from training.evaluation.measure import METHOD_LABELS, make_variant, variant_rng

FIGURE_METHODS = ("ours", "bone_heat_merged", "nearest_bone", "nocage")


VIEWS = {"front": (0, 2, 1, 1.0), "side": (1, 2, 0, -1.0)}  # screen x, screen y, depth axis, depth sign


def draw_mesh(axes, vertices, faces, face_colours, view="front"):
    """A mesh with flat-shaded face colours seen from the front (Blender's -Y) or the side (+X).

    vertices (n,3) float64, faces (m,3) int64, face_colours (m,3) float in [0, 1]. Far faces are drawn
    first (painter's algorithm); wild faces may point either way, so both sides are lit.
    """
    from matplotlib.collections import PolyCollection

    across, up, depth_axis, depth_sign = VIEWS[view]
    corners = vertices[faces]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    shade = 0.55 + 0.45 * np.abs(normals[:, depth_axis])
    order = np.argsort(-depth_sign * corners[:, :, depth_axis].mean(axis=1))
    polygons = corners[order][:, :, [across, up]]
    colours = np.clip(face_colours[order] * shade[order, None], 0.0, 1.0)
    axes.add_collection(PolyCollection(polygons, facecolors=colours, edgecolors="none", antialiased=False))
    low, high = vertices[:, [across, up]].min(axis=0), vertices[:, [across, up]].max(axis=0)
    pad = 0.03 * (high - low).max()
    axes.set_xlim(low[0] - pad, high[0] + pad)
    axes.set_ylim(low[1] - pad, high[1] + pad)
    axes.set_aspect("equal")
    axes.set_axis_off()


def bone_palette(n_bones):
    """(B,3) distinct colours (tab20 then tab20b, cycled)."""
    from matplotlib import colormaps

    base = np.concatenate([colormaps["tab20"].colors, colormaps["tab20b"].colors])[:, :3]
    return base[np.arange(n_bones) % len(base)]


def weight_face_colours(weights, faces, palette):
    """(m,3): every vertex coloured by its weights blended over the bone palette (black if unweighted)."""
    return (weights @ palette)[faces].mean(axis=1)


WILD_FIGURE_VARIANT = "soup_flipped"
WILD_FIGURE_METHODS = ("ours", "bone_heat", "bone_heat_merged", "nocage")


def _weights_figure(plt, vertices, faces, target, predicted, title, path):
    """Ground truth and each method's weights as colours, front and side, with each method's L1."""
    palette = bone_palette(target.shape[1])
    panels = [("ground truth", target)] + [(METHOD_LABELS[m], w) for m, w in predicted.items()]
    figure, axes = plt.subplots(2, len(panels), figsize=(3.2 * len(panels), 7.0), squeeze=False)
    for column, (name, weights) in enumerate(panels):
        colours = weight_face_colours(weights, faces, palette)
        for row, view in enumerate(VIEWS):
            draw_mesh(axes[row, column], vertices, faces, colours, view)
        l1 = "" if weights is target else f"\nL1 {metrics.skinning_metrics(weights, target)['l1']:.3f}"
        axes[0, column].set_title(name + l1, fontsize=9)
    figure.suptitle(title, fontsize=10)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


def draw_figures(characters, out, results_dir, names, seed=0):
    """Pictures for the characters matching `names`: weights as colours (clean, and the soup with half the
    faces flipped), segmentation labels, and LBS error maps of the clean variant."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    results_dir.mkdir(parents=True, exist_ok=True)
    drawn = []
    for relative_path, cache_file in characters:
        if not any(name in relative_path for name in names):
            continue
        stem = Path(relative_path).stem
        character = load_character(cache_file)
        _, deform = character.skeleton(deform_only=True)
        target = character.weights[:, deform].astype(np.float64)
        predicted = store.stored_weights(out, store.weights_stem(relative_path), "clean", FIGURE_METHODS)
        title = f"{stem}: skin weights as colours (one colour per bone; black = unweighted)"
        path = results_dir / f"weights_{stem}.png"
        drawn.append(
            _weights_figure(plt, character.vertices, character.faces, target, predicted, title, path)
        )
        wild = store.stored_weights(
            out, store.weights_stem(relative_path), WILD_FIGURE_VARIANT, WILD_FIGURE_METHODS
        )
        if wild:
            mesh = make_variant(
                character, WILD_FIGURE_VARIANT, variant_rng(relative_path, WILD_FIGURE_VARIANT, seed)
            )
            title = f"{stem} as a triangle soup with half the faces flipped: weights as colours"
            path = results_dir / f"wild_weights_{stem}.png"
            drawn.append(
                _weights_figure(plt, mesh.vertices, mesh.faces, target[mesh.source_vertex], wild, title, path)
            )

        stored_labels = store.stored_face_labels(out, store.weights_stem(relative_path))
        if stored_labels is not None:
            face_labels = {"ground truth": stored_labels[1], "Cage Skin (ours)": stored_labels[0]}
            accuracy = metrics.segmentation_accuracy(
                face_labels["Cage Skin (ours)"], face_labels["ground truth"]
            )
            label_colours = np.asarray(matplotlib.colormaps["tab10"].colors)[:, :3]
            figure, axes = plt.subplots(2, 2, figsize=(6.4, 7.0), squeeze=False)
            for column, (title, labels) in enumerate(face_labels.items()):
                for row, view in enumerate(VIEWS):
                    draw_mesh(
                        axes[row, column], character.vertices, character.faces, label_colours[labels], view
                    )
                axes[0, column].set_title(title, fontsize=9)
            from matplotlib.patches import Patch

            from cagenet_engine import SEGMENT_LABELS

            handles = [Patch(color=label_colours[i], label=name) for i, name in enumerate(SEGMENT_LABELS)]
            figure.legend(handles=handles, loc="lower center", ncol=4, fontsize=8, frameon=False)
            figure.suptitle(f"{stem}: segmentation (face accuracy {100 * accuracy:.1f}%)", fontsize=10)
            figure.tight_layout(rect=(0, 0.06, 1, 1))
            figure.savefig(results_dir / f"segmentation_{stem}.png", dpi=110)
            plt.close(figure)
            drawn.append(results_dir / f"segmentation_{stem}.png")

        frames = character.pose_matrices[:, deform]
        if not len(frames) or not predicted:
            continue
        from cagenet_engine.lbs import linear_blend_skinning

        posed = [linear_blend_skinning(character.vertices, target, m) for m in frames]
        frame = int(np.argmax([np.linalg.norm(p - character.vertices, axis=1).mean() for p in posed]))
        colour_map = matplotlib.colormaps["magma_r"]
        limit = 0.05  # unit-box units; larger errors saturate
        figure, axes = plt.subplots(2, len(predicted), figsize=(3.4 * len(predicted), 7.2), squeeze=False)
        for column, (method, weights) in enumerate(predicted.items()):
            missing = np.clip(1.0 - weights.sum(axis=1, keepdims=True), 0.0, None)
            moved = (
                linear_blend_skinning(character.vertices, weights, frames[frame])
                + missing * character.vertices
            )
            error = np.linalg.norm(moved - posed[frame], axis=1)
            face_error = error[character.faces].mean(axis=1)
            colours = colour_map(np.clip(face_error / limit, 0, 1))[:, :3]
            for row, view in enumerate(VIEWS):
                draw_mesh(axes[row, column], posed[frame], character.faces, colours, view)
            axes[0, column].set_title(
                f"{METHOD_LABELS[method]}\nmean {error.mean():.4f}, max {error.max():.3f}", fontsize=9
            )
        figure.suptitle(
            f"{stem}: LBS vertex error on its most-moving frame (white 0, black >= {limit})", fontsize=10
        )
        figure.tight_layout()
        figure.savefig(results_dir / f"lbs_error_{stem}.png", dpi=110)
        plt.close(figure)
        drawn.append(results_dir / f"lbs_error_{stem}.png")
    for path in drawn:
        print(f"wrote {path}")
    return drawn
