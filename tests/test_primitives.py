"""Primitive humanoids (training.data.primitives): closed, outward parts with their bones' labels."""

import numpy as np
import pytest

from training.data.primitives import primitive_character


def _skeleton():
    """A stick humanoid, +Z up: pelvis and chest (torso), head, two three-bone arms and legs, and an
    unlabelled prop bone on the hand; returns heads, tails, parents, labels (SEGMENT_LABELS indices)."""
    from cagenet_engine.specification import SEGMENT_LABELS

    label = SEGMENT_LABELS.index
    bones = [((0, 0, 0.0), (0, 0, 0.25), -1, "torso"), ((0, 0, 0.25), (0, 0, 0.45), 0, "torso"),
             ((0, 0, 0.45), (0, 0, 0.6), 1, "head")]
    for side in (1, -1):
        arm = len(bones)
        bones += [((0.1 * side, 0, 0.42), (0.3 * side, 0, 0.42), 1, "upper_arm"),
                  ((0.3 * side, 0, 0.42), (0.5 * side, 0, 0.42), arm, "lower_arm"),
                  ((0.5 * side, 0, 0.42), (0.58 * side, 0, 0.42), arm + 1, "hand")]
        leg = len(bones)
        bones += [((0.08 * side, 0, 0.0), (0.08 * side, 0, -0.22), 0, "upper_leg"),
                  ((0.08 * side, 0, -0.22), (0.08 * side, 0, -0.44), leg, "lower_leg"),
                  ((0.08 * side, 0, -0.44), (0.08 * side, 0.08, -0.46), leg + 1, "foot")]
    bones.append(((0.58, 0, 0.42), (0.58, 0, 0.9), arm + 2, None))  # a spear in the left hand
    heads = np.array([b[0] for b in bones], float)
    tails = np.array([b[1] for b in bones], float)
    parents = np.array([b[2] for b in bones])
    labels = np.array([-1 if b[3] is None else label(b[3]) for b in bones])
    return heads, tails, parents, labels


def test_every_part_is_a_closed_outward_primitive_labelled_as_its_bones():
    from cagenet_engine.specification import SEGMENT_LABELS

    heads, tails, parents, labels = _skeleton()
    styles = set()
    for seed in range(12):  # every style comes up among these draws
        vertices, faces, part_ids, face_labels, drawn = primitive_character(
            heads, tails, parents, labels, np.random.default_rng(seed)
        )
        styles.add(drawn.split(",")[0])
        # one part per chain of one label: torso, head, 2 x (upper arm, lower arm, hand, upper leg, ...)
        assert len(np.unique(part_ids)) == 14
        assert np.array_equal(np.bincount(face_labels, minlength=8) > 0, np.ones(8, bool))
        for part in np.unique(part_ids):
            own = faces[part_ids[faces[:, 0]] == part]
            assert (part_ids[own] == part).all()
            assert len(np.unique(face_labels[part_ids[faces[:, 0]] == part])) == 1
            # closed: every directed edge has its reverse exactly once; outward: positive volume
            edges = np.concatenate([own[:, [0, 1]], own[:, [1, 2]], own[:, [2, 0]]])
            forward = {tuple(e) for e in edges.tolist()}
            assert len(forward) == len(edges) and all((b, a) in forward for a, b in forward)
            a, b, c = vertices[own[:, 0]], vertices[own[:, 1]], vertices[own[:, 2]]
            assert np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0 > 0.0
        # the spear (unlabelled) makes nothing: no vertex reaches its tip
        assert vertices[:, 2].max() < 0.85
        # the head sits above the torso's middle, the feet below everything else
        head = vertices[part_ids == part_ids[faces[face_labels == SEGMENT_LABELS.index("head")][0, 0]]]
        assert head[:, 2].mean() > 0.4
        feet = face_labels == SEGMENT_LABELS.index("foot")
        assert vertices[faces[feet]][..., 2].mean() < vertices[faces[~feet]][..., 2].mean()
    assert styles == {"boxes", "round", "mixed"}
    again = primitive_character(heads, tails, parents, labels, np.random.default_rng(11))
    np.testing.assert_array_equal(again[0], vertices)


def test_a_skeleton_without_labels_is_refused():
    heads, tails, parents, labels = _skeleton()
    with pytest.raises(ValueError, match="no labelled bone"):
        primitive_character(heads, tails, parents, np.full_like(labels, -1), np.random.default_rng(0))
    with pytest.raises(ValueError, match="bone_labels and parents"):
        primitive_character(heads, tails, parents, labels[:3], np.random.default_rng(0))
