"""Segmentation ground truth of the character cache: `cagenet_engine.humanoid_labels` (the rules, in the
engine's `humanoid` module) on a character's artist weights, and per-face labels. numpy only."""

import numpy as np

from cagenet_engine import SEGMENT_LABELS, HumanoidLabels, bone_side, humanoid_labels, name_tokens

__all__ = ["SEGMENT_LABELS", "HumanoidLabels", "bone_side", "character_labels", "face_labels",
           "humanoid_labels", "name_tokens"]


def face_labels(vertex_labels, faces):
    """(m,) int64 face labels: the label two or three corners share, else the first corner's."""
    corners = np.asarray(vertex_labels)[np.asarray(faces)]
    labels = corners[:, 0].copy()
    second_third = corners[:, 1] == corners[:, 2]
    labels[second_third] = corners[second_third, 1]
    return labels.astype(np.int64)


def character_labels(character):
    """`humanoid_labels` of a `training.data.character.Character`; its rigid props (weapons, shields,
    parts parented to one bone) do not count as body when telling legs from arms."""
    body = character.part_rigid_bone[character.part_ids] < 0
    return humanoid_labels(character.bone_names, character.heads, character.parents,
                           character.vertices, character.weights, body=body if body.any() else None)
