"""Two label post-processes for a seg ensemble, measured on a split's validation humanoids.

    .venv/bin/python scripts/seg_postprocess.py cagenet_engine/checkpoints/seg \
        cagenet_engine/checkpoints/seg.member1 ... cagenet_engine/checkpoints/seg.member5 \
        --split out/training/split_seg_humanoid_noyoung.json

Both work on the ensemble's cage logits (the mean of the nets', raw and smoothed as `segment` smooths
them) and both were tried to fix what the confusion of the shipped ensemble shows (printed first, as
fractions of all validation faces): most errors move a boundary between neighbouring parts, and about
a fifth put a label beside one that is not its neighbour in the body (a barrel torso called hand).

- "regions": a connected region of one label on the cage, none of whose neighbouring labels is next to
  it in the part tree (head-torso, torso-upper arm-lower arm-hand, torso-upper leg-lower leg-foot;
  "skip" also allows one part between them), takes the neighbouring label with the larger summed logit
  over the region (its two logit columns swapped there); smallest regions first, until none changes.
- "offsets": one logit offset per label, fitted by coordinate search to the mean face accuracy of the
  other validation characters and scored on the one left out (leave one character out), so that the
  number says what offsets fitted on validation would give on characters they were not fitted on.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

PART_TREE = (("head", "torso"), ("torso", "upper_arm"), ("upper_arm", "lower_arm"), ("lower_arm", "hand"),
             ("torso", "upper_leg"), ("upper_leg", "lower_leg"), ("lower_leg", "foot"))
OFFSET_GRID = np.linspace(-2.0, 2.0, 41)


def neighbours_in_tree(skip: bool) -> np.ndarray:
    """(8, 8) bool: label pairs that may touch (each label with itself, the part tree's edges, and with
    `skip` the pairs one part apart)."""
    from cagenet_engine import SEGMENT_LABELS

    allowed = np.eye(len(SEGMENT_LABELS), dtype=bool)
    for a, b in PART_TREE:
        i, j = SEGMENT_LABELS.index(a), SEGMENT_LABELS.index(b)
        allowed[i, j] = allowed[j, i] = True
    if skip:
        allowed |= (allowed.astype(int) @ allowed.astype(int)) > 0
    return allowed


def relabel_regions(logits: np.ndarray, cage_faces: np.ndarray, allowed: np.ndarray) -> np.ndarray:
    """(c, L) cage logits with the regions that touch no allowed label given a neighbour's (above)."""
    import scipy.sparse
    import scipy.sparse.csgraph

    x = np.array(logits, dtype=np.float64)
    n = len(x)
    edges = np.unique(np.sort(np.concatenate([cage_faces[:, [0, 1]], cage_faces[:, [1, 2]],
                                              cage_faces[:, [2, 0]]]), axis=1), axis=0)
    for _ in range(n):
        labels = x.argmax(axis=1)
        same = labels[edges[:, 0]] == labels[edges[:, 1]]
        inner, boundary = edges[same], edges[~same]
        graph = scipy.sparse.coo_matrix((np.ones(len(inner)), (inner[:, 0], inner[:, 1])), shape=(n, n))
        count, region = scipy.sparse.csgraph.connected_components(graph, directed=False)
        for k in np.argsort(np.bincount(region, minlength=count), kind="stable"):
            on_side = region[boundary] == k
            touching = on_side.any(axis=1)
            if not touching.any():
                continue
            members = np.flatnonzero(region == k)
            label = labels[members[0]]
            others = np.unique(np.where(on_side[touching, 0], labels[boundary[touching, 1]],
                                        labels[boundary[touching, 0]]))
            if allowed[label, others].any():
                continue
            new = others[x[np.ix_(members, others)].sum(axis=0).argmax()]
            x[np.ix_(members, [label, new])] = x[np.ix_(members, [new, label])]
            break
        else:
            return x
    return x


def mean_accuracy(face_logits, labels, offsets) -> float:
    """Mean over characters of the face accuracy of `face_logits` (each (m, L)) + `offsets` (L,)."""
    pairs = zip(face_logits, labels, strict=True)
    return float(np.mean([np.mean((f + offsets).argmax(axis=1) == y) for f, y in pairs]))


def fit_offsets(face_logits, labels, sweeps: int = 2) -> np.ndarray:
    """(L,) logit offsets by coordinate search over OFFSET_GRID, maximising `mean_accuracy`."""
    offsets = np.zeros(face_logits[0].shape[1])
    best = mean_accuracy(face_logits, labels, offsets)
    for _ in range(sweeps):
        for label in range(len(offsets)):
            for value in OFFSET_GRID:
                trial = offsets.copy()
                trial[label] = value
                score = mean_accuracy(face_logits, labels, trial)
                if score > best + 1e-9:
                    best, offsets = score, trial
    return offsets - offsets.mean()


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+", help="the ensemble's seg checkpoints")
    parser.add_argument("--split", default="training/split.json")
    parser.add_argument("--smoothing", default="0,0.003", help="smoothing times of the cage logits")
    args, rest = parser.parse_known_args(argv)

    import torch
    from seg_validation import validation_set

    from cagenet_engine import SEGMENT_LABELS
    from cagenet_engine.network import smooth_cage_logits
    from training.model import load_model
    from training.tasks import seg

    split, val_set = validation_set(args.split, rest)
    nets = [load_model(path, kind="seg")[0] for path in args.checkpoints]
    times = [float(t) for t in args.smoothing.split(",")]
    post = {"none": None, "regions": neighbours_in_tree(False), "regions, skip": neighbours_in_tree(True)}
    names, labels, columns = [], [], {}
    face_logits = {t: [] for t in times}
    confusion = np.zeros((len(SEGMENT_LABELS),) * 2)
    with torch.no_grad():
        for index in range(len(val_set)):
            sample = val_set[index]
            raw = seg.ensemble_cage_logits(nets, sample).double().cpu().numpy()
            names.append(split.ids[sample["record"]["character"]])
            labels.append(sample["arrays"]["face_labels"])
            for time in times:
                smoothed = smooth_cage_logits(sample["cage_operators"], raw, time)
                for what, allowed in post.items():
                    cage = smoothed if allowed is None else relabel_regions(
                        smoothed, sample["arrays"]["cage_faces"], allowed)
                    per_face = seg.face_logits(sample, torch.as_tensor(cage, dtype=torch.float32)).numpy()
                    columns.setdefault(f"t {time:g}, {what}", []).append(
                        float(np.mean(per_face.argmax(axis=1) == labels[-1])))
                    if allowed is None:
                        face_logits[time].append(per_face)
                        if time == times[-1]:
                            np.add.at(confusion, (labels[-1], per_face.argmax(axis=1)), 1.0 / len(val_set)
                                      / len(labels[-1]))
    print("confusion at t", times[-1], "(rows: truth, columns: predicted; mean over characters)")
    print("| | " + " | ".join(SEGMENT_LABELS) + " |\n|" + "---|" * (len(SEGMENT_LABELS) + 1))
    for label, row in zip(SEGMENT_LABELS, confusion, strict=True):
        print(f"| {label} | " + " | ".join(f"{v:.3f}" for v in row) + " |")
    for time in times:
        left_out = []
        for i in range(len(names)):
            keep = [j for j in range(len(names)) if j != i]
            offsets = fit_offsets([face_logits[time][j] for j in keep], [labels[j] for j in keep])
            left_out.append(mean_accuracy([face_logits[time][i]], [labels[i]], offsets))
        columns[f"t {time:g}, offsets (left out)"] = left_out
    print("\n| validation humanoid | " + " | ".join(columns) + " |\n|" + "---|" * (len(columns) + 1))
    for i, name in enumerate(names):
        print(f"| {name} | " + " | ".join(f"{columns[c][i]:.3f}" for c in columns) + " |")
    means = " | ".join(f"**{np.mean(v):.4f}**" for v in columns.values())
    print(f"| **mean** ({len(names)}) | {means} |")
    return {"characters": names, "columns": columns, "confusion": confusion.tolist()}


if __name__ == "__main__":
    main()
