"""Toy and robot humanoids built from primitives around a real character's skeleton (segmentation data).

The validation characters the segmentation nets get most wrong are not human-shaped: a robot of boxes, a
watermelon with limbs, a skeleton, a knight in plate (docs/TRAINING.md). The reachable sources have
few such characters, so `primitive_character` makes one from any training humanoid: the labelled bones
are grouped into parts (a connected run of bones with one label: the torso, the head, each upper arm,
each hand with its fingers, ...), and each part gets one closed primitive (a box, a rounded box, an
ellipsoid or a cylinder, fitted to the part's joints and drawn thicker or thinner), posed as the
skeleton is. Every face takes its part's label, so the ground truth is exact by construction. Needs
numpy only.
"""

from __future__ import annotations

import numpy as np

# Half-thickness of a part across its axis, as a fraction of the part's length along it, drawn per part
# kind and per character (limbs) or per part (torso, head, hands, feet); the torso's and the head's
# also have floors as fractions of the skeleton's height (a torso or head of one short bone).
LIMB_THICKNESS = (0.1, 0.32)
TORSO_WIDTH = (0.9, 1.6)  # times the spread of the torso's joints (clavicles, hips) across its axis
TORSO_DEPTH = (0.08, 0.22)  # of the height: the torso's half-depth floor
HEAD_RADIUS = (0.04, 0.12)  # of the height: the head's half-size floor
END_THICKNESS = (0.2, 0.55)  # hands and feet, of their length
ALONG_SCALE = (0.85, 1.15)  # a part's length along its axis, times its joints' extent (gaps or overlaps)
STYLES = ("boxes", "round", "mixed")


def _cube_grid(n: int):
    """Vertices (v,3) on the surface of [-1,1]^3, welded, and faces (f,3) outward: n x n quads a side."""
    t = np.linspace(-1.0, 1.0, n + 1)
    u, v = np.meshgrid(t, t, indexing="ij")
    u, v = u.reshape(-1), v.reshape(-1)
    quads = []
    for i in range(n):
        for j in range(n):
            a, b = i * (n + 1) + j, (i + 1) * (n + 1) + j
            quads.append((a, b, b + 1, a + 1))
    quads = np.asarray(quads, np.int64)
    points, faces = [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            p = np.zeros((len(u), 3))
            p[:, axis] = sign
            p[:, (axis + 1) % 3], p[:, (axis + 2) % 3] = u, v
            # (u, v) x axis order: u along axis+1, v along axis+2 gives +axis as normal for (a, b, b+1)
            q = quads if sign > 0 else quads[:, ::-1]
            offset = sum(len(x) for x in points)
            points.append(p)
            faces.append(np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]]) + offset)
    points, faces = np.concatenate(points), np.concatenate(faces)
    keys = np.round(points * 1e6).astype(np.int64)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    return points[first], inverse.reshape(-1)[faces]


def _shape(points: np.ndarray, kind: str, roundness: float) -> np.ndarray:
    """Cube-grid points mapped to a box, rounded box, ellipsoid or cylinder (axis 0), in [-1,1]^3."""
    if kind == "ellipsoid":
        return points / np.linalg.norm(points, axis=1, keepdims=True)
    if kind == "cylinder":
        out = points.copy()
        across = points[:, 1:]
        norm = np.linalg.norm(across, axis=1, keepdims=True)
        square = np.abs(across).max(axis=1, keepdims=True)
        out[:, 1:] = np.where(norm > 1e-12, across * square / np.maximum(norm, 1e-12), 0.0)
        return out
    sphere = points / np.linalg.norm(points, axis=1, keepdims=True)
    return (1.0 - roundness) * points + roundness * sphere if kind == "rounded" else points


def _parts(parents: np.ndarray, labels: np.ndarray) -> list[np.ndarray]:
    """Groups of bone indices: labelled bones joined to their parent when both carry the same label."""
    import scipy.sparse
    from scipy.sparse.csgraph import connected_components

    n = len(parents)
    child = np.flatnonzero((labels >= 0) & (parents >= 0))
    child = child[labels[parents[child]] == labels[child]]
    graph = scipy.sparse.coo_matrix((np.ones(len(child)), (child, parents[child])), shape=(n, n))
    _, component = connected_components(graph, directed=False)
    labelled = np.flatnonzero(labels >= 0)
    return [labelled[component[labelled] == c] for c in dict.fromkeys(component[labelled].tolist())]


def primitive_character(heads, tails, parents, bone_labels, rng: np.random.Generator, bounds=None):
    """A humanoid of one primitive per labelled part of the skeleton, drawn from `rng`.

    heads, tails : (B,3) float bone joints (any pose); parents : (B,) int, -1 for roots;
    bone_labels : (B,) int label of every bone (index into SEGMENT_LABELS, -1 unlabelled: no primitive).
    bounds : (low (3,), high (3,)), optional: the character's mesh box; joints outside it are moved onto
        it (a labelled bone whose tail points far from the body, as some rigs' root or prop bones do).
    The style is drawn per character: "boxes" (every part a box, a robot), "round" (ellipsoids and
    cylinders, a toy), "mixed" (each part its own kind); thicknesses and lengths per part kind as in the
    module constants. Returns vertices (n,3) float64, faces (m,3) int64 (outward, one closed primitive
    per part, parts overlapping or apart where they meet), part_ids (n,) int64 (one per primitive),
    face_labels (m,) int64 and a short description of the draws for the sample's tag.
    """
    from cagenet_engine.specification import SEGMENT_LABELS

    heads, tails = np.asarray(heads, np.float64), np.asarray(tails, np.float64)
    labels = np.asarray(bone_labels, np.int64)
    parents = np.asarray(parents, np.int64)
    if heads.shape != tails.shape or heads.ndim != 2 or heads.shape[1] != 3:
        raise ValueError(f"heads and tails must both be (B,3), got {heads.shape} and {tails.shape}")
    if labels.shape != (len(heads),) or parents.shape != (len(heads),):
        raise ValueError(
            f"bone_labels and parents must be ({len(heads)},), got {labels.shape}, {parents.shape}"
        )
    name = {label: SEGMENT_LABELS.index(label) for label in SEGMENT_LABELS}
    if bounds is not None:
        low, high = (np.asarray(b, np.float64).reshape(3) for b in bounds)
        heads, tails = np.clip(heads, low, high), np.clip(tails, low, high)
    joints = np.concatenate([heads[labels >= 0], tails[labels >= 0]])
    if not len(joints):
        raise ValueError("no labelled bone: a primitive humanoid needs the character's humanoid bone labels")
    height = float(np.ptp(joints[:, 2])) or float(np.ptp(joints, axis=0).max()) or 1.0
    style = STYLES[int(rng.integers(len(STYLES)))]
    limb_thickness = rng.uniform(*LIMB_THICKNESS)
    resolution = int(rng.choice([3, 4, 5]))
    grid, grid_faces = _cube_grid(resolution)
    vertices, faces, part_ids, face_labels = [], [], [], []
    count = 0
    parts = _parts(parents, labels)
    # each part's root: its bone whose parent lies outside it (the shoulder, hip, wrist, neck, pelvis)
    roots = [bones[~np.isin(parents[bones], bones)][0] for bones in parts]
    neck = [heads[root] for root, bones in zip(roots, parts, strict=True) if labels[bones[0]] == name["head"]]
    for index, (bones, root) in enumerate(zip(parts, roots, strict=True)):
        label = int(labels[bones[0]])
        # the part's joints: its bones' heads, the heads of the labelled bones that hang from it (where
        # the next part starts) and the tails of its bones with no child in the part (a fingertip, the
        # knee's bone ending at the ankle); not the other tails, which may point anywhere (a root's)
        attached = np.flatnonzero(np.isin(parents, bones) & (labels >= 0) & (labels != label))
        ends = bones[~np.isin(bones, parents[bones])]
        points = np.concatenate([heads[bones], heads[attached], tails[ends]])
        centre = points.mean(axis=0)
        # the part's axis: from its root's head to the neck for the torso, else to the joint of the part
        # farthest from it (the wrist, a fingertip)
        root_head = heads[root]
        if label == name["torso"] and neck and np.linalg.norm(neck[0] - root_head) > 1e-6:
            axis = neck[0] - root_head
        else:
            axis = points[np.argmax(np.linalg.norm(points - root_head, axis=1))] - root_head
        if np.linalg.norm(axis) < 1e-9:
            axis = np.array([0.0, 0.0, 1.0])
        axis = axis / np.linalg.norm(axis)
        spread = points - centre
        across = spread - np.outer(spread @ axis, axis)
        _, _, vt = np.linalg.svd(across)  # a part has a head and an end's tail: two points at least
        second = vt[0] - (vt[0] @ axis) * axis
        if np.linalg.norm(second) < 1e-9:
            second = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
        second /= np.linalg.norm(second)
        frame = np.stack([axis, second, np.cross(axis, second)], axis=1)  # columns, det +1
        local = spread @ frame
        low, high = local.min(axis=0), local.max(axis=0)
        middle = (low + high) / 2.0
        half = (high - low) / 2.0
        length = max(2.0 * half[0], 1e-3 * height)
        half[0] = max(half[0], 0.5 * length) * rng.uniform(*ALONG_SCALE)
        if label == name["torso"]:
            width = rng.uniform(*TORSO_WIDTH)
            floor = rng.uniform(*TORSO_DEPTH) * height
            half[1:] = np.maximum(half[1:] * width, floor)
        elif label == name["head"]:
            radius = rng.uniform(*HEAD_RADIUS) * height
            half = np.maximum(half, radius)
        elif label in (name["hand"], name["foot"]):
            half[1:] = np.maximum(half[1:] * rng.uniform(0.8, 1.3), rng.uniform(*END_THICKNESS) * length)
        else:
            half[1:] = np.maximum(half[1:], limb_thickness * length * rng.uniform(0.8, 1.25))
        if style == "boxes":
            kind = "box" if rng.random() < 0.75 else "rounded"
        elif style == "round":
            kind = "ellipsoid" if label in (name["torso"], name["head"], name["hand"], name["foot"]) \
                else ("cylinder" if rng.random() < 0.6 else "ellipsoid")
        else:
            kind = ("box", "rounded", "ellipsoid", "cylinder")[int(rng.integers(4))]
        shaped = _shape(grid, kind, float(rng.uniform(0.3, 0.8)))
        placed = centre + (middle + shaped * half) @ frame.T
        vertices.append(placed)
        faces.append(grid_faces + count)
        part_ids.append(np.full(len(placed), index, np.int64))
        face_labels.append(np.full(len(grid_faces), label, np.int64))
        count += len(placed)
    description = f"{style},{resolution},{limb_thickness:.3f}"
    return (np.concatenate(vertices), np.concatenate(faces), np.concatenate(part_ids),
            np.concatenate(face_labels), description)
