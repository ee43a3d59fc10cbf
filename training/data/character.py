"""One rigged character as plain arrays, and its cache file (.npz, no pickle). Needs numpy only.

The bpy loader (`training.data.loader`) writes these files; training and evaluation read them with
`load_character(path)` and never need bpy.

Schema of a character .npz (format version `SCHEMA_VERSION`; every array loads with allow_pickle=False)
------------------------------------------------------------------------------------------------------
All positions are in the character's UNIT BOX: the imported world-space rest pose mapped by
`world_to_unit` (longest bounding-box side 1, box centred at the origin). This normalises files that
import at centimetre scale. n imported vertices, m triangles, B bones (all armature bones), P parts,
K sampled animation frames, A actions.

===================  ==================  ===============================================================
key                  shape, dtype        meaning
===================  ==================  ===============================================================
vertices             (n,3) float64       rest-pose vertices as imported (seams split, parts separate)
faces                (m,3) int64         triangles, outward (negative-scale binds are flipped back)
part_ids             (n,) int64          index into part_names of the object a vertex came from
part_names           (P,) unicode        Blender object names
part_rigid_bone      (P,) int64          bone a rigid part is parented to, -1 for skinned parts
weights              (n,B) float32       ground-truth skin weights, rows sum to 1 (renormalised)
unweighted           (n,) bool           vertex had no weight at all in the file; its row was copied
                                         from the nearest weighted vertex of the same part
bone_names           (B,) unicode        armature bone names
heads, tails         (B,3) float64       bone heads; tails derived by the child rule (see loader)
tails_imported       (B,3) float64       the importer's own tail guess
tail_derived         (B,) bool           tail came from the child rule, not the importer
parents              (B,) int64          parent bone index, -1 for a root
importer_deform      (B,) bool           Blender's use_deform flag (importers set it on every bone)
carries_weight       (B,) bool           some vertex has weight > 0 on this bone: the deform set
pose_matrices        (K,B,4,4) float64   skinning matrices (posed @ rest^-1), unit-box space:
                                         posed_vertex = sum_b w_b * (pose_matrices[k,b] @ [v,1])
pose_action          (K,) int64          index into action_names of each sampled frame
pose_frame           (K,) float64        scene frame number of each sampled frame
action_names         (A,) unicode        sampled actions (Blender action names)
world_to_unit        (4,4) float64       imported world space -> unit box
weld_index           (n,) int64          welded vertex of each imported vertex (identical positions)
meta_json            () unicode          JSON: source path, sha256, schema, counts, notes
===================  ==================  ===============================================================
"""

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

SCHEMA_VERSION = 1
# Bumped whenever the bpy loader's output changes, so stale cache files are rebuilt.
LOADER_VERSION = 1

_ARRAY_FIELDS = (
    "vertices", "faces", "part_ids", "part_rigid_bone", "weights", "unweighted",
    "heads", "tails", "tails_imported", "tail_derived", "parents", "importer_deform", "carries_weight",
    "pose_matrices", "pose_action", "pose_frame", "world_to_unit", "weld_index",
)
_STRING_FIELDS = ("part_names", "bone_names", "action_names")


@dataclass
class Character:
    """A rigged character: rest mesh, skeleton, ground-truth weights and sampled animation frames.

    Shapes as in the module docstring: vertices (n,3) float64, faces (m,3) int64, weights (n,B)
    float32, heads/tails (B,3) float64, parents (B,) int64, pose_matrices (K,B,4,4) float64.
    String lists are Python lists; `meta` is a JSON-compatible dict.
    """

    vertices: np.ndarray
    faces: np.ndarray
    part_ids: np.ndarray
    part_names: list
    part_rigid_bone: np.ndarray
    weights: np.ndarray
    unweighted: np.ndarray
    bone_names: list
    heads: np.ndarray
    tails: np.ndarray
    tails_imported: np.ndarray
    tail_derived: np.ndarray
    parents: np.ndarray
    importer_deform: np.ndarray
    carries_weight: np.ndarray
    pose_matrices: np.ndarray
    pose_action: np.ndarray
    pose_frame: np.ndarray
    action_names: list
    world_to_unit: np.ndarray
    weld_index: np.ndarray
    meta: dict = field(default_factory=dict)

    @property
    def n_vertices(self):
        return int(self.vertices.shape[0])

    @property
    def n_bones(self):
        return len(self.bone_names)

    @property
    def n_frames(self):
        return int(self.pose_matrices.shape[0])

    def deform_bones(self):
        """(D,) int64: indices of the bones that carry weight (the ground-truth deform set)."""
        return np.flatnonzero(self.carries_weight).astype(np.int64)

    def skeleton(self, deform_only=False, tails="child"):
        """`cagenet_engine.Skeleton` of all bones, or of the deform set (parents re-linked to the
        nearest deform ancestor). Returns (skeleton, bone_indices (B',) int64).

        tails: "child", the child rule (`derive_tails`, what training and the tables use), or "imported",
        the importer's own tails (`tails_imported`: for a file Blender imports, what a user's armature
        has)."""
        from cagenet_engine import Skeleton

        if tails not in TAILS:
            raise ValueError(f"tails must be one of {TAILS}, got {tails!r}")
        keep = self.deform_bones() if deform_only else np.arange(self.n_bones, dtype=np.int64)
        parents = _relink_parents(self.parents, keep)
        ends = self.tails if tails == "child" else self.tails_imported
        skeleton = Skeleton([self.bone_names[i] for i in keep], self.heads[keep], ends[keep], parents)
        return skeleton, keep

    def welded(self):
        """Welded view: identical positions merged.

        Returns
        -------
        vertices : (n_w,3) float64
        faces : (m_w,3) int64, faces that became degenerate by welding are dropped
        weights : (n_w,B) float32, mean of the merged vertices' rows (renormalised)
        weld_index : (n,) int64, welded vertex of each imported vertex
        """
        n_welded = int(self.weld_index.max()) + 1 if self.n_vertices else 0
        counts = np.bincount(self.weld_index, minlength=n_welded).astype(np.float64)
        vertices = np.zeros((n_welded, 3))
        np.add.at(vertices, self.weld_index, self.vertices)
        vertices /= counts[:, None]
        weights = np.zeros((n_welded, self.weights.shape[1]), dtype=np.float64)
        np.add.at(weights, self.weld_index, self.weights)
        weights /= weights.sum(axis=1, keepdims=True)
        faces = self.weld_index[self.faces]
        keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
        return vertices, faces[keep], weights.astype(np.float32), self.weld_index

    def posed_vertices(self, frame):
        """(n,3) float64: the rest mesh deformed by linear blend skinning with sampled frame `frame`."""
        if not 0 <= frame < self.n_frames:
            raise ValueError(f"frame must be in [0, {self.n_frames}), got {frame}")
        return blend_points(self.vertices, self.weights, self.pose_matrices[frame])


def blend_points(points, weights, matrices):
    """Linear blend skinning. points (n,3) float64, weights (n,B), matrices (B,4,4) -> (n,3) float64."""
    points = np.asarray(points, dtype=np.float64)
    weights = np.asarray(weights, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (n,3), got {points.shape}")
    if weights.shape != (points.shape[0], matrices.shape[0]) or matrices.shape[1:] != (4, 4):
        raise ValueError(
            f"weights must be (n,B) and matrices (B,4,4); got {weights.shape} and {matrices.shape} "
            f"for n={len(points)}"
        )
    blended = np.einsum("nb,bij->nij", weights, matrices[:, :3, :])  # (n,3,4)
    return np.einsum("nij,nj->ni", blended[:, :, :3], points) + blended[:, :, 3]


def source_hash(path):
    """sha256 hex of a character file and, for .gltf, the external buffers and images it references."""
    path = Path(path)
    digest = hashlib.sha256(path.read_bytes())
    if path.suffix.lower() == ".gltf":
        document = json.loads(path.read_text(encoding="utf-8"))
        for entry in document.get("buffers", []) + document.get("images", []):
            uri = entry.get("uri", "")
            if uri and not uri.startswith("data:") and (path.parent / uri).is_file():
                digest.update((path.parent / uri).read_bytes())
    return digest.hexdigest()


def weld_positions(vertices, tolerance=1e-7):
    """(n,) int64 welded index of each vertex: positions equal after rounding to `tolerance` merge."""
    keys = np.round(np.asarray(vertices, dtype=np.float64) / tolerance).astype(np.int64)
    _, weld_index = np.unique(keys, axis=0, return_inverse=True)
    return weld_index.reshape(-1).astype(np.int64)


def unit_box_matrix(vertices):
    """(4,4) float64 mapping points so their bounding box has longest side 1 and is centred at 0."""
    low, high = vertices.min(axis=0), vertices.max(axis=0)
    longest = float((high - low).max())
    if not longest > 0:
        raise ValueError("the character's vertices all lie at one point: nothing to normalise")
    matrix = np.eye(4)
    matrix[:3, :3] /= longest
    matrix[:3, 3] = -(low + high) / (2 * longest)
    return matrix


def transform_points(matrix, points):
    """Apply a (4,4) affine matrix to points (n,3) -> (n,3) float64."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return points @ matrix[:3, :3].T + matrix[:3, 3]


def signed_volume(vertices, faces):
    """Signed volume enclosed by the triangles (positive when faces point outward on closed parts)."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


# The bone tails a cached character gives (`Character.skeleton`): the child rule, or the importer's own.
TAILS = ("child", "imported")


def y_axis_tails(frames, parents, vertices):
    """(B,3) float64 tails as Blender's importers guess them for formats that store none: from each
    bone frame's (B,4,4) head along its unit y axis, as long as the median distance between a bone's
    head and its parent's (5% of the mesh's longest side when no bone lies apart from its parent)."""
    frames = np.asarray(frames, dtype=np.float64)
    heads, axes = frames[:, :3, 3], frames[:, :3, 1]
    axes = axes / np.maximum(np.linalg.norm(axes, axis=1, keepdims=True), 1e-12)
    linked = np.asarray(parents) >= 0
    distances = np.linalg.norm(heads[linked] - heads[np.asarray(parents)[linked]], axis=1)
    distances = distances[distances > 0]
    length = float(np.median(distances)) if len(distances) else 0.05 * float(np.ptp(vertices, axis=0).max())
    return heads + axes * length


def derive_tails(heads, tails_imported, parents, min_length=1e-6):
    """Bone tails by the child rule: the engine's `chain_tails` (one child: its head; several: the head
    plus the mean offset of theirs; a leaf continues its parent). Returns tails (B,3) float64 and derived
    (B,) bool."""
    from cagenet_engine import chain_tails

    return chain_tails(heads, tails_imported, parents, min_length=min_length)


def _relink_parents(parents, keep):
    """Parents of the bones `keep` as indices into `keep`, skipping bones that are not kept."""
    position = {int(b): i for i, b in enumerate(keep)}
    relinked = np.full(len(keep), -1, dtype=np.int64)
    for i, bone in enumerate(keep):
        parent = int(parents[bone])
        while parent >= 0 and parent not in position:
            parent = int(parents[parent])
        relinked[i] = position.get(parent, -1)
    return relinked


def unit_box_character(*, vertices, faces, heads, tails, tails_imported, weights, pose_matrices, meta,
                       **fields):
    """A `Character` from world-space arrays, mapped into the unit box of its vertices.

    vertices (n,3) float64 and faces (m,3) int64 in world space; heads, tails, tails_imported (B,3)
    float64 world space; weights (n,B) rows summing to 1 (stored as float32); pose_matrices (K,B,4,4)
    world-space skinning matrices (posed @ rest^-1; K may be 0); meta a dict. Every other `Character`
    field passes through `fields`. Derived here, the same way for every loader: world_to_unit
    (`unit_box_matrix`), the unit-space positions and skinning matrices, carries_weight (bones some
    vertex weighs on), weld_index, and meta["world_longest_side"] and meta["signed_volume"].
    """
    world_to_unit = unit_box_matrix(vertices)
    vertices_unit = transform_points(world_to_unit, vertices)
    pose_matrices = np.asarray(pose_matrices, dtype=np.float64)
    if len(pose_matrices):
        pose_matrices = world_to_unit @ pose_matrices @ np.linalg.inv(world_to_unit)
    return Character(
        vertices=vertices_unit,
        faces=faces,
        heads=transform_points(world_to_unit, heads),
        tails=transform_points(world_to_unit, tails),
        tails_imported=transform_points(world_to_unit, tails_imported),
        weights=weights.astype(np.float32),
        carries_weight=(weights > 0).any(axis=0),
        pose_matrices=pose_matrices,
        world_to_unit=world_to_unit,
        weld_index=weld_positions(vertices_unit),
        meta={
            **meta,
            "world_longest_side": float(1.0 / world_to_unit[0, 0]),
            "signed_volume": signed_volume(vertices_unit, faces),
        },
        **fields,
    )


def save_character(character, path):
    """Write `character` to `path` (.npz, compressed, no pickle)."""
    arrays = {name: np.asarray(getattr(character, name)) for name in _ARRAY_FIELDS}
    for name in _STRING_FIELDS:
        values = list(getattr(character, name))
        arrays[name] = np.array(values, dtype=str) if values else np.zeros(0, dtype="<U1")
    meta = dict(character.meta, schema_version=SCHEMA_VERSION)
    arrays["meta_json"] = np.array(json.dumps(meta, sort_keys=True))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(path.name + ".partial.npz")
    np.savez_compressed(temporary, **arrays)
    temporary.replace(path)


def load_character(path):
    """Read a character .npz written by `save_character` -> `Character`. Needs numpy only.

    Raises ValueError when the file lacks a key or has another schema version (rebuild the cache).
    """
    with np.load(path, allow_pickle=False) as archive:
        missing = [k for k in (*_ARRAY_FIELDS, *_STRING_FIELDS, "meta_json") if k not in archive.files]
        if missing:
            raise ValueError(f"{path}: not a character cache file (missing {missing}); rebuild the cache")
        meta = json.loads(str(archive["meta_json"]))
        if meta.get("schema_version") != SCHEMA_VERSION:
            raise ValueError(
                f"{path}: schema version {meta.get('schema_version')}, this code reads {SCHEMA_VERSION}; "
                "rebuild the cache with python -m training.data.build"
            )
        values = {name: archive[name] for name in _ARRAY_FIELDS}
        values.update({name: [str(s) for s in archive[name]] for name in _STRING_FIELDS})
    return Character(**values, meta=meta)
