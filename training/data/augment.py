"""Wild augmentations with exact ground truth, and pose augmentation by linear blend skinning. numpy only.

Every augmentation takes and returns a `WildMesh`, whose `source_vertex` (n',) and `source_face` (m',)
point back into the ORIGINAL character: the ground truth of an output vertex is the ground truth of
its source vertex (`weights[mesh.source_vertex]`, `labels[mesh.source_vertex]`), and of an output face
that of its source face. Augmentations compose; the mapping composes with them.

    mesh = WildMesh.from_character(character)
    mesh = triangle_soup(flip_faces(mesh, rng))
    target = character.weights[mesh.source_vertex]

What each one makes, as artists' and generators' meshes have it:
`triangle_soup` (every face its own three vertices), `flip_faces` (a random subset reversed),
`jitter_vertices` (Gaussian noise), `split_patches` (random face patches become separate parts with
their own vertices), `duplicate_vertices` (coincident copies that some faces use), `internal_copies`
(a part copied slightly inside itself), `merge_parts` / parts kept (part ids), `random_wild` (a random
mix), and `pose_character` (the rest mesh and bones moved by one of the character's own frames).
"""

from dataclasses import dataclass, replace

import numpy as np


@dataclass(frozen=True)
class WildMesh:
    """A mesh with its correspondence to the source character.

    vertices : (n,3) float64; faces : (m,3) int64; part_ids : (n,) int64;
    source_vertex : (n,) int64 into the source's vertices; source_face : (m,) int64 into its faces.
    """

    vertices: np.ndarray
    faces: np.ndarray
    part_ids: np.ndarray
    source_vertex: np.ndarray
    source_face: np.ndarray

    @classmethod
    def from_arrays(cls, vertices, faces, part_ids=None):
        """Identity correspondence. vertices (n,3), faces (m,3) int, part_ids (n,) int or None."""
        vertices = np.asarray(vertices, dtype=np.float64)
        faces = np.asarray(faces, dtype=np.int64)
        if vertices.ndim != 2 or vertices.shape[1] != 3:
            raise ValueError(f"vertices must be (n,3), got {vertices.shape}")
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise ValueError(f"faces must be (m,3), got {faces.shape}")
        if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
            raise ValueError(f"faces index outside [0, {len(vertices)}); check the face array")
        part_ids = np.zeros(len(vertices), np.int64) if part_ids is None else np.asarray(part_ids, np.int64)
        if part_ids.shape != (len(vertices),):
            raise ValueError(f"part_ids must be ({len(vertices)},), got {part_ids.shape}")
        return cls(vertices, faces, part_ids, np.arange(len(vertices)), np.arange(len(faces)))

    @classmethod
    def from_character(cls, character):
        """The character's imported rest mesh (vertices, faces, part ids) with identity correspondence."""
        return cls.from_arrays(character.vertices, character.faces, character.part_ids)

    def _remap(self, new_to_old_vertex, faces, new_to_old_face, vertices=None, part_ids=None):
        """Build the next mesh: new vertices taken from old ones (`new_to_old_vertex`), faces given."""
        return WildMesh(
            vertices=self.vertices[new_to_old_vertex] if vertices is None else vertices,
            faces=np.asarray(faces, dtype=np.int64),
            part_ids=self.part_ids[new_to_old_vertex] if part_ids is None else part_ids,
            source_vertex=self.source_vertex[new_to_old_vertex],
            source_face=self.source_face[new_to_old_face],
        )


def triangle_soup(mesh):
    """Every face gets its own three vertices (3m vertices, no shared edges)."""
    corners = mesh.faces.reshape(-1)
    faces = np.arange(len(corners), dtype=np.int64).reshape(-1, 3)
    return mesh._remap(corners, faces, np.arange(len(mesh.faces)))


def flip_faces(mesh, rng, fraction=0.5):
    """Reverse the winding of a random `fraction` of the faces."""
    _check_fraction(fraction)
    flip = rng.random(len(mesh.faces)) < fraction
    faces = mesh.faces.copy()
    faces[flip] = faces[flip][:, ::-1]
    return replace(mesh, faces=faces)


def jitter_vertices(mesh, rng, sigma=0.002):
    """Add Gaussian noise of standard deviation `sigma` (mesh units; 0.002 of a unit box by default)."""
    if sigma < 0:
        raise ValueError(f"sigma must be >= 0, got {sigma}")
    return replace(mesh, vertices=mesh.vertices + rng.normal(scale=sigma, size=mesh.vertices.shape))


def split_patches(mesh, rng, n_patches=8):
    """Cut the faces into `n_patches` random patches (nearest random seed face by centroid); each patch
    becomes its own part with its own copies of the vertices on its border."""
    if n_patches < 1:
        raise ValueError(f"n_patches must be >= 1, got {n_patches}")
    if len(mesh.faces) == 0:
        return mesh
    centroids = mesh.vertices[mesh.faces].mean(axis=1)
    seeds = centroids[rng.choice(len(centroids), size=min(n_patches, len(centroids)), replace=False)]
    patch = np.empty(len(centroids), dtype=np.int64)
    for start in range(0, len(centroids), 4096):  # chunks keep the (faces x seeds) distances small
        block = centroids[start:start + 4096]
        patch[start:start + 4096] = ((block[:, None, :] - seeds[None]) ** 2).sum(axis=2).argmin(axis=1)
    # one new vertex per (patch, old vertex) pair used by that patch
    keys = np.repeat(patch, 3) * len(mesh.vertices) + mesh.faces.reshape(-1)
    unique_keys, corner_to_new = np.unique(keys, return_inverse=True)
    new_to_old = unique_keys % len(mesh.vertices)
    part_ids = unique_keys // len(mesh.vertices)
    faces = corner_to_new.reshape(-1, 3)
    return mesh._remap(new_to_old, faces, np.arange(len(mesh.faces)), part_ids=part_ids)


def duplicate_vertices(mesh, rng, fraction=0.1):
    """Copy a random `fraction` of the vertices to coincident new vertices; each face corner that used
    a copied vertex switches to the copy with probability 1/2 (seams that look closed but are not)."""
    _check_fraction(fraction)
    n = len(mesh.vertices)
    chosen = np.flatnonzero(rng.random(n) < fraction)
    copy_of = np.full(n, -1, dtype=np.int64)
    copy_of[chosen] = n + np.arange(len(chosen))
    faces = mesh.faces.copy()
    switch = (copy_of[faces] >= 0) & (rng.random(faces.shape) < 0.5)
    faces[switch] = copy_of[faces[switch]]
    new_to_old = np.concatenate([np.arange(n), chosen])
    return mesh._remap(new_to_old, faces, np.arange(len(mesh.faces)))


def internal_copies(mesh, rng, n_copies=1, depth=0.004):
    """Add `n_copies` copies of random parts, each moved `depth` inward along the vertex normals (of the
    welded surface, so seams do not tear): the hidden inner layers of clothes and armour."""
    if n_copies < 0 or depth < 0:
        raise ValueError(f"n_copies and depth must be >= 0, got {n_copies}, {depth}")
    normals = _welded_vertex_normals(mesh.vertices, mesh.faces)
    parts = np.unique(mesh.part_ids)
    current = mesh
    next_part = int(parts.max()) + 1 if len(parts) else 0
    for part in rng.choice(parts, size=min(n_copies, len(parts)), replace=False):
        vertex_rows = np.flatnonzero(mesh.part_ids == part)
        face_rows = np.flatnonzero(np.isin(mesh.faces, vertex_rows).all(axis=1))
        old_to_copy = np.full(len(mesh.vertices), -1, dtype=np.int64)
        old_to_copy[vertex_rows] = len(current.vertices) + np.arange(len(vertex_rows))
        copied = mesh.vertices[vertex_rows] - depth * normals[vertex_rows]
        current = WildMesh(
            vertices=np.vstack([current.vertices, copied]),
            faces=np.vstack([current.faces, old_to_copy[mesh.faces[face_rows]]]),
            part_ids=np.concatenate([current.part_ids, np.full(len(vertex_rows), next_part)]),
            source_vertex=np.concatenate([current.source_vertex, mesh.source_vertex[vertex_rows]]),
            source_face=np.concatenate([current.source_face, mesh.source_face[face_rows]]),
        )
        next_part += 1
    return current


def merge_parts(mesh):
    """One object: every vertex gets part id 0 (the geometry is unchanged)."""
    return replace(mesh, part_ids=np.zeros(len(mesh.vertices), dtype=np.int64))


def random_wild(mesh, rng, probability=0.5):
    """A random mix: each augmentation applied with `probability`, in an order that keeps each one
    meaningful (patches and copies before soup; flips and jitter last)."""
    steps = (
        lambda m: split_patches(m, rng, n_patches=int(rng.integers(2, 16))),
        lambda m: internal_copies(m, rng, n_copies=int(rng.integers(1, 3))),
        lambda m: duplicate_vertices(m, rng, fraction=float(rng.uniform(0.02, 0.2))),
        triangle_soup,
        lambda m: flip_faces(m, rng),
        lambda m: jitter_vertices(m, rng, sigma=float(rng.uniform(0.0005, 0.003))),
        merge_parts,
    )
    for step in steps:
        if rng.random() < probability:
            mesh = step(mesh)
    return mesh


def pose_character(character, frame):
    """Deform the character's rest mesh and skeleton by one of its sampled animation frames.

    Returns posed vertices (n,3) float64 (linear blend skinning with the ground-truth weights, which
    stay the ground truth), posed heads (B,3) and tails (B,3): each bone moved by its own matrix.
    """
    if not 0 <= frame < character.n_frames:
        raise ValueError(f"frame must be in [0, {character.n_frames}) for {character.meta.get('source')}")
    return _skinned(character, character.pose_matrices[frame])


def _skinned(character, matrices):
    """(vertices, heads, tails) of the character's rest mesh and skeleton moved by per-bone (B,4,4)
    `matrices`: the mesh by linear blend skinning with its ground-truth weights, each bone by its own."""
    from training.data.character import blend_points

    vertices = blend_points(character.vertices, character.weights, matrices)
    heads = np.einsum("bij,bj->bi", matrices[:, :3, :3], character.heads) + matrices[:, :3, 3]
    tails = np.einsum("bij,bj->bi", matrices[:, :3, :3], character.tails) + matrices[:, :3, 3]
    return vertices, heads, tails


# `stylise_character`'s draws: the head chain scaled up uniformly about its first joint; the arm and leg
# chains shortened along their first bone's axis about the shoulder and hip (the big-headed, short-limbed
# proportions of the stylised characters that realistic bodies lack).
STYLISED_HEAD_SCALE = (1.3, 1.9)
STYLISED_ARM_LENGTH = (0.65, 1.0)
STYLISED_LEG_LENGTH = (0.5, 0.85)
# With `bulk=True`, drawn after those three: the torso widened across its first bone's axis and
# stretched along it about that bone's head, the limbs and head that hang from it carried along at their
# own size; hands and feet scaled uniformly about their first joint (the barrel bodies, mitten hands and
# boots of game characters: the validation Robot's and Watermelon's torsos are what the nets call hand).
STYLISED_TORSO_WIDTH = (1.0, 1.8)
STYLISED_TORSO_LENGTH = (0.8, 1.3)
STYLISED_HAND_SCALE = (0.8, 1.8)
STYLISED_FOOT_SCALE = (0.8, 1.6)


def stylise_character(character, bone_labels, rng, bulk=False):
    """The character's rest mesh and skeleton with stylised proportions, drawn from `rng`.

    bone_labels : (B,) int64 `humanoid_labels` bone labels (index into SEGMENT_LABELS, -1 unlabelled).
    Every bone whose label is head, upper_arm or upper_leg and whose parent's is not (the top of that
    chain) gets an affine map about its head: the head scaled by a factor drawn from
    STYLISED_HEAD_SCALE, an arm or leg shortened along its bone's axis by a factor from
    STYLISED_ARM_LENGTH / STYLISED_LEG_LENGTH (one draw per kind, both sides alike). With `bulk`, the
    torso's top bones are widened across their axis by a factor from STYLISED_TORSO_WIDTH and stretched
    along it by one from STYLISED_TORSO_LENGTH, a labelled bone that hangs from the torso is moved with
    its joint but keeps its size, and hand and foot tops are scaled uniformly by factors from
    STYLISED_HAND_SCALE / STYLISED_FOOT_SCALE (drawn after the first three, so that the draws without
    `bulk` stay those of before). Each bone moves with its ancestors' maps and its own, and the mesh
    follows by linear blend skinning with its ground-truth weights, so the weights and labels stay the
    ground truth. Returns vertices (n,3), heads (B,3), tails (B,3) float64 and the factors drawn:
    (head, arm, leg), then (torso width, torso length, hand, foot) with `bulk`.
    """
    from cagenet_engine.specification import SEGMENT_LABELS

    labels = np.asarray(bone_labels, dtype=np.int64)
    if labels.shape != (character.n_bones,):
        raise ValueError(f"bone_labels must have shape ({character.n_bones},), got {labels.shape}")
    label = {name: SEGMENT_LABELS.index(name) for name in SEGMENT_LABELS}
    head, arm, leg = label["head"], label["upper_arm"], label["upper_leg"]
    drawn = [rng.uniform(*limits) for limits in (STYLISED_HEAD_SCALE, STYLISED_ARM_LENGTH,
                                                 STYLISED_LEG_LENGTH)]
    factors = {head: drawn[0], arm: drawn[1], leg: drawn[2]}
    if bulk:
        drawn += [rng.uniform(*limits) for limits in (
            STYLISED_TORSO_WIDTH, STYLISED_TORSO_LENGTH, STYLISED_HAND_SCALE, STYLISED_FOOT_SCALE
        )]
        factors[label["hand"]], factors[label["foot"]] = drawn[5], drawn[6]
    torso = label["torso"]
    # the raw arrays, not `character.skeleton()`: a bone that deforms nothing may have zero length
    parents = np.asarray(character.parents, dtype=np.int64)
    heads, tails = np.asarray(character.heads, np.float64), np.asarray(character.tails, np.float64)
    matrices = np.tile(np.eye(4), (character.n_bones, 1, 1))
    done = np.zeros(character.n_bones, bool)

    def axis_of(b):
        axis = tails[b] - heads[b]
        return axis / max(np.linalg.norm(axis), 1e-12)

    def place(bone):  # parents first, without recursion (deep chains)
        chain = []
        while bone >= 0 and not done[bone]:
            chain.append(bone)
            bone = parents[bone]
        for b in reversed(chain):
            own = np.eye(4)
            parent_label = labels[parents[b]] if parents[b] >= 0 else -1
            linear = None
            if labels[b] in factors and parent_label != labels[b]:
                factor = factors[labels[b]]
                if labels[b] in (head, label["hand"], label["foot"]):
                    linear = factor * np.eye(3)
                else:
                    linear = np.eye(3) + (factor - 1.0) * np.outer(axis_of(b), axis_of(b))
            elif bulk and labels[b] == torso and parent_label != torso:
                along = np.outer(axis_of(b), axis_of(b))
                linear = drawn[3] * (np.eye(3) - along) + drawn[4] * along
            if linear is not None:
                own[:3, :3] = linear
                own[:3, 3] = heads[b] - linear @ heads[b]
            parent = matrices[parents[b]] if parents[b] >= 0 else np.eye(4)
            if bulk and parent_label == torso and labels[b] not in (torso, -1):
                # carried by its joint, at its own size: a translation, then its own map
                carried = np.eye(4)
                carried[:3, 3] = parent[:3, :3] @ heads[b] + parent[:3, 3] - heads[b]
                parent = carried
            matrices[b] = parent @ own
            done[b] = True

    for bone in range(character.n_bones):
        place(bone)
    return (*_skinned(character, matrices), tuple(drawn))


def _welded_vertex_normals(vertices, faces, tolerance=1e-7):
    """(n,3) unit area-weighted normals, accumulated over coincident vertices."""
    keys = np.round(vertices / tolerance).astype(np.int64)
    _, welded = np.unique(keys, axis=0, return_inverse=True)
    welded = welded.reshape(-1)
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    face_normals = np.cross(b - a, c - a)
    accumulated = np.zeros((welded.max() + 1 if len(welded) else 0, 3))
    for corner in range(3):
        np.add.at(accumulated, welded[faces[:, corner]], face_normals)
    normals = accumulated[welded]
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)


def _check_fraction(fraction):
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"fraction must be in [0, 1], got {fraction}")
