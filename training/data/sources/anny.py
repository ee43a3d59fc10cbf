"""Dressed human bodies generated with the PyPI package `anny`, as training characters.

    python -m training.data.sources.anny --cache out/characters --limit 5

Interface: `training.data.sources` (fetch, build, index entries). Each character is one random body of
`anny` (NAVER's parametric MakeHuman body: gender, age, muscle, weight, height, proportions and a few of
its local changes, not those that move a whole body part) on the full MakeHuman base mesh hm08
(`topology="makehuman-notongue"`), rigged with one of four MakeHuman rigs and the rig's own artist
weights from MPFB2 (`RIGS`: `game_engine` 53 bones, `mixamo` 52, `cmu_mb` 31, and MakeHuman's
163-bone rig with its original painting `weights.makehuman.json`, not anny's re-baked default),
dressed with CC0 MakeHuman assets (clothes, hair, eyebrows, eyelashes, teeth, tongue) and given
random poses:

- helper geometry (tights, skirt, hair and teeth helpers, joint cubes) stays in anny's vertex array
  without faces; only vertices that some face uses are kept. Parts: `body`, `eye.L`, `eye.R` (the
  base mesh's eye helpers, which anny keeps with faces) and one part per asset;
- an asset (`.mhclo`, MakeHuman's proxy format, fitting version 110) binds each of its vertices to
  three base-mesh vertices (helpers included): position = sum_i w_i * base[v_i] + S @ offset, with
  S = diag(|base[a_n, n] - base[b_n, n]| / d_n) from its `x_scale` / `y_scale` / `z_scale` lines
  `a b d`, all in MakeHuman's frame (y up, decimetres). Anny's frame is `MAKEHUMAN_TO_ANNY` of it
  (z up, metres), so bodies go back to MakeHuman's frame for the fit. A line with one index pins the
  vertex to that base vertex. The asset's weight rows are the same combination of the three body
  rows; barycentric weights may be negative (the binding extrapolates), so negative entries are
  clipped and the row renormalised (counted in meta["clipped_weight_rows"]). Faces come from the
  asset's .obj (polygons fanned into triangles);
- poses: `FRAMES` frames of random joint rotations about each bone's head in its own frame (anny's
  "local-bone-world" deltas: identity is the rest pose), a uniformly random axis and an angle up to
  `pose_limits` (larger at shoulders, elbows, hips and knees, small in the spine and face, none at
  the root); skinning matrices posed @ rest^-1 from anny's forward kinematics;
- mesh variation: seeded shares of bodies have their large parts decimated (`DECIMATE_SHARE`, to one
  of `DECIMATE_LEVELS`: pymeshlab's quadric edge collapse without optimal placement, so every kept
  vertex is an original vertex and keeps its weight row exactly) or remeshed (`REMESH_SHARE`,
  pymeshlab's isotropic explicit remeshing to one of `REMESH_LEVELS`; each new vertex is bound to
  its closest point on the original triangles, and its row is the barycentric combination of the
  triangle's rows). Both are computed once per part and level on the hm08 base mesh and kept as a
  binding (vertex triples, barycentric weights, new triangles) that any body shape reuses
  (`MeshVariants`), like an asset's .mhclo.

Ids `anny/<rig>/<number>`, family `anny/<rig>`, deterministic for a seed (each body draws from its own
generator seeded by (seed, rig, number)). The characters are generated, not painted one by one:
`GENERATED` is True, although the body weights are the MPFB2 artists' paintings.
"""

import argparse
import dataclasses
import importlib.metadata
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from training.data.build import summary
from training.data.character import (
    derive_tails,
    load_character,
    save_character,
    unit_box_character,
)
from training.data.seglabels import bone_side, character_labels, name_tokens

SOURCE = "anny"
SOURCE_FOLDER = "anny"
LICENCE = "CC0-1.0"  # MPFB2 base mesh, targets, rigs and weights in anny's wheel; MakeHuman assets
GENERATED = True
ATTRIBUTION = ""
# Bumped whenever this module's output changes, so stale cache files are rebuilt.
BUILDER_VERSION = 4
ANNY_VERSION = "0.6.2"
# anny's run-time requirements besides torch and numpy, without warp-lang (NVIDIA Warp: a GPU skinning
# kernel anny only imports when asked for skinning_method="warp_lbs"; this module asks for "lbs")
ANNY_REQUIREMENTS = ("roma>=1.7.1", "pyyaml", "pillow", "requests", "safetensors", "trimesh")
DEFAULT_ASSETS = Path(os.environ.get("CAGENET_MAKEHUMAN_ASSETS", "/work/shared/data/makehuman_assets"))

# rig -> number of bodies; weighted towards the small rigs
RIGS = {"game_engine": 220, "mixamo": 220, "cmu_mb": 220, "makehuman": 140}
ADULT_AGES = (0.3, 1.0)  # anny's age: 0 baby, 1/3 child, 2/3 young adult, 1 old
FRAMES = 8
# mesh variation: share of bodies whose large parts (>= VARY_MIN_FACES triangles) are decimated or
# remeshed, and the levels one is drawn from per part
DECIMATE_SHARE, REMESH_SHARE = 0.25, 0.2
DECIMATE_LEVELS = (0.2, 0.3, 0.45, 0.6)  # kept share of a decimated part's faces
REMESH_LEVELS = (1.0, 1.4, 2.0)  # target edge length / the part's mean edge length
VARY_MIN_FACES = 400
REMESH_MAX_DISTANCE = 0.02  # of the part's size: a remeshed part farther off its original is kept as is
LOCAL_CHANGES_LEFT_OUT = ("head-trans", "neck-trans", "torso-trans", "hip-trans", "hand-trans", "foot-trans")
TOPOLOGY = "makehuman-notongue"  # the tongue comes from the tongue01 asset when a body gets one
# MakeHuman's frame (y up, decimetres) -> anny's (z up, metres): 0.1 * rotation of +90 degrees about x
MAKEHUMAN_TO_ANNY = 0.1 * np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
BODY_PARTS = {"body": "body", "helper-l-eye": "eye.L", "helper-r-eye": "eye.R"}

# asset folders of the MakeHuman asset tree, by kind
SUIT, SHOES, HAT = "suit", "shoes", "hat"
ASSET_KINDS = ("clothes", "hair", "eyebrows", "eyelashes", "teeth", "tongue")


@dataclasses.dataclass
class Binding:
    """A MakeHuman .mhclo binding of g asset vertices to the base mesh (MakeHuman frame).

    vertices : (g,3) int64 base-mesh vertex triples; weights : (g,3) float64 barycentric weights
    (rows sum to 1, entries may be negative); offsets : (g,3) float64 offsets before scaling;
    scales : (3,3) float64 rows (vertex a, vertex b, distance d) of the x, y, z scale lines, or None
    (no scaling); obj_file : str, the asset's mesh next to the .mhclo; name : str.
    """

    vertices: np.ndarray
    weights: np.ndarray
    offsets: np.ndarray
    scales: np.ndarray | None
    obj_file: str
    name: str


def parse_mhclo(path):
    """Read a .mhclo / .proxy file (fitting version 110, MakeHuman's `loadTextProxy` rules) -> `Binding`.

    Keyword lines may appear anywhere; after `verts` a numeric line of 1 index, 6 numbers (3 indices,
    3 weights) or 9 (with an offset) binds the next asset vertex; `delete_verts` (base vertices the
    asset hides) ends the binding lines and is not used here (bodies stay whole under clothes).
    Raises ValueError naming the file and line for malformed lines, new-style fitting (version >= 120)
    or a missing obj_file.
    """
    path = Path(path)
    vertices, weights, offsets, scales = [], [], [], {}
    obj_file, name, section = None, path.stem, None
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        words = line.split()
        if not words or words[0].startswith("#"):
            continue
        key = words[0]
        if key[0].isalpha():
            if key == "verts":
                section = "verts"
            elif key == "delete_verts":
                section = "delete"
            elif key == "version" and int(words[1]) >= 120:
                raise ValueError(f"{path}: fitting version {words[1]} (quad deltas) is not supported, "
                                 "only 110")
            elif key in ("x_scale", "y_scale", "z_scale") and len(words) == 4:
                scales["xyz".index(key[0])] = (float(words[1]), float(words[2]), float(words[3]))
            elif key == "obj_file":
                obj_file = words[1]
            elif key == "name":
                name = " ".join(words[1:])
            continue
        if section != "verts":
            continue
        try:
            numbers = [float(word) for word in words]
        except ValueError:
            raise ValueError(f"{path}:{number}: not a binding line: {line!r}") from None
        if len(numbers) == 1:
            vertices.append([int(numbers[0])] * 3)
            weights.append([1.0, 0.0, 0.0])
            offsets.append([0.0, 0.0, 0.0])
        elif len(numbers) in (6, 9):
            vertices.append([int(v) for v in numbers[:3]])
            weights.append(numbers[3:6])
            offsets.append(numbers[6:9] if len(numbers) == 9 else [0.0, 0.0, 0.0])
        else:
            raise ValueError(f"{path}:{number}: a binding line has 1, 6 or 9 numbers, this one has "
                             f"{len(numbers)}")
    if obj_file is None:
        raise ValueError(f"{path}: no obj_file line: the asset's mesh is unknown")
    if not vertices:
        raise ValueError(f"{path}: no binding lines after 'verts'")
    if scales and len(scales) != 3:
        raise ValueError(f"{path}: has {sorted('xyz'[i] for i in scales)} scale lines; needs all of x, y, z")
    return Binding(
        vertices=np.array(vertices, dtype=np.int64),
        weights=np.array(weights, dtype=np.float64),
        offsets=np.array(offsets, dtype=np.float64),
        scales=np.array([scales[i] for i in range(3)]) if scales else None,
        obj_file=obj_file,
        name=name,
    )


def read_obj(path):
    """Vertices (n,3) float64 and triangles (m,3) int64 of a Wavefront .obj (polygons fanned)."""
    vertices, faces = [], []
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        if line.startswith("v "):
            vertices.append([float(x) for x in line.split()[1:4]])
        elif line.startswith("f "):
            corners = [int(word.split("/")[0]) for word in line.split()[1:]]
            corners = [c - 1 if c > 0 else len(vertices) + c for c in corners]
            faces.extend([corners[0], corners[i], corners[i + 1]] for i in range(1, len(corners) - 1))
    vertices = np.array(vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.array(faces, dtype=np.int64).reshape(-1, 3)
    if len(faces) and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ValueError(f"{path}: a face refers to a vertex the file does not have")
    return vertices, faces


def fit_binding(binding, base_vertices):
    """(g,3) float64 asset vertices on a base mesh `base_vertices` (N,3), MakeHuman frame."""
    base_vertices = np.asarray(base_vertices, dtype=np.float64)
    if binding.vertices.max() >= len(base_vertices):
        raise ValueError(
            f"{binding.name} binds base vertex {binding.vertices.max()}, the base mesh has "
            f"{len(base_vertices)}: use the full hm08 mesh with its helpers (anny topology 'makehuman')"
        )
    fitted = np.einsum("gk,gkd->gd", binding.weights, base_vertices[binding.vertices])
    if binding.scales is None:
        return fitted + binding.offsets
    first, second = binding.scales[:, 0].astype(np.int64), binding.scales[:, 1].astype(np.int64)
    axes = np.arange(3)
    scale = np.abs(base_vertices[first, axes] - base_vertices[second, axes]) / binding.scales[:, 2]
    return fitted + binding.offsets * scale


def carry_weights(binding, base_weights):
    """Asset weights from the base mesh's: (g,B) float64 rows sum to 1, and the number of clipped rows.

    Each row is the binding's barycentric combination of its three base rows; negative entries (from
    negative barycentric weights) are set to 0 and the row renormalised.
    """
    base_rows = np.asarray(base_weights, dtype=np.float64)[binding.vertices]
    rows = np.einsum("gk,gkb->gb", binding.weights, base_rows)
    negative = (rows < 0).any(axis=1)
    rows = np.maximum(rows, 0.0)
    sums = rows.sum(axis=1, keepdims=True)
    if (sums <= 0).any():
        raise ValueError(f"{binding.name}: a vertex gets no positive weight from its three base vertices")
    return rows / sums, int(negative.sum())


def used_vertices(n_vertices, faces):
    """(n,) bool: vertices some face refers to. Helper geometry of the hm08 mesh has none in anny."""
    used = np.zeros(n_vertices, dtype=bool)
    used[np.asarray(faces).reshape(-1)] = True
    return used


def compact_mesh(vertices, faces, keep):
    """Drop vertices where `keep` (n,) bool is False: (kept vertices, re-indexed faces, kept indices).

    Raises ValueError when a face uses a dropped vertex."""
    kept = np.flatnonzero(keep)
    new_index = np.full(len(vertices), -1, dtype=np.int64)
    new_index[kept] = np.arange(len(kept))
    faces = new_index[np.asarray(faces)]
    if (faces < 0).any():
        raise ValueError("a face uses a dropped vertex: only vertices without faces may be dropped")
    return np.asarray(vertices)[kept], faces, kept


def base_mesh_groups(obj_path):
    """{group name: (k,) int64 vertex indices of its faces} of the hm08 base.obj (MakeHuman's groups)."""
    groups, current = {}, None
    for line in Path(obj_path).read_text(encoding="utf-8").splitlines():
        if line.startswith("g "):
            current = line.split(maxsplit=1)[1].strip()
        elif line.startswith("f ") and current is not None:
            groups.setdefault(current, []).extend(int(w.split("/")[0]) - 1 for w in line.split()[1:])
    return {name: np.unique(np.array(indices, dtype=np.int64)) for name, indices in groups.items()}


# ---------------------------------------------------------------------------------------------------
# assets


@dataclasses.dataclass
class Asset:
    """One MakeHuman asset: kind (clothes, hair, ...), garment class (suit, shoes, hat; '' otherwise),
    part name (`<kind>/<folder>`), binding and its own mesh's triangles (m,3) int64."""

    kind: str
    garment: str
    part_name: str
    binding: Binding
    faces: np.ndarray


def load_assets(assets_dir):
    """{kind: sorted list of `Asset`} of every .mhclo under assets_dir/base/<kind>/<folder>/.

    Raises FileNotFoundError when the folder lacks base/clothes, ValueError when an asset's .obj and
    .mhclo disagree on the vertex count."""
    base = Path(assets_dir) / "base"
    if not (base / "clothes").is_dir():
        raise FileNotFoundError(
            f"{base / 'clothes'} does not exist: point CAGENET_MAKEHUMAN_ASSETS at the MakeHuman asset "
            "folder (makehuman_assets/ with base/clothes, base/hair, ...)"
        )
    return {kind: [load_asset(path, kind) for path in sorted((base / kind).glob("*/*.mhclo"))]
            for kind in ASSET_KINDS}


def load_asset(path, kind):
    """`Asset` of one .mhclo file of kind `kind` (its .obj beside it). Raises ValueError when the .obj
    and the .mhclo disagree on the vertex count."""
    path = Path(path)
    binding = parse_mhclo(path)
    vertices, faces = read_obj(path.parent / binding.obj_file)
    if len(vertices) != len(binding.vertices):
        raise ValueError(
            f"{path}: {len(binding.vertices)} binding lines but {len(vertices)} vertices in "
            f"{binding.obj_file}"
        )
    garment = ""
    if kind == "clothes":
        garment = SHOES if "shoes" in path.stem else HAT if "fedora" in path.stem else SUIT
    return Asset(kind, garment, f"{kind}/{path.stem}", binding, faces)


def choose_assets(assets, rng):
    """A random outfit: list of `Asset`. 0-4 clothes (a suit, shoes, a hat, a second layered suit, in
    that order of preference, each kind at most as often as there are), hair (70%), eyebrows (60%),
    eyelashes (50%), teeth (40%), tongue (30%)."""
    chosen = []
    clothes = assets["clothes"]
    n_clothes = int(rng.integers(0, 5))
    for garment in (SUIT, SHOES, HAT, SUIT)[:n_clothes]:
        options = [a for a in clothes if a.garment == garment and a not in chosen]
        if options:
            chosen.append(options[int(rng.integers(len(options)))])
    for kind, probability in (("hair", 0.7), ("eyebrows", 0.6), ("eyelashes", 0.5), ("teeth", 0.4),
                              ("tongue", 0.3)):
        if assets[kind] and rng.random() < probability:
            chosen.append(assets[kind][int(rng.integers(len(assets[kind])))])
    return chosen


# ---------------------------------------------------------------------------------------------------
# poses

# (substrings of the joined lower-case name, max angle in degrees, divided among the bones of one
# side that share the class); first match wins
_POSE_CLASSES = (
    (("oris", "levator", "special", "orbicularis", "oculi", "risorius", "temporalis", "jaw", "tongue",
      "eye"), 4.0, False),
    (("toe", "ball"), 10.0, False),
    (("finger", "thumb", "index", "middle", "ring", "pinky", "metacarpal"), 15.0, False),
    (("hand", "wrist"), 25.0, False),
    (("foot", "ankle"), 20.0, False),
    (("forearm", "lowerarm"), 50.0, True),
    (("upperarm", "arm"), 45.0, True),
    (("calf", "shin", "lowerleg"), 40.0, True),
    (("thigh", "upleg", "upperleg"), 35.0, True),
    (("leg",), 40.0, True),  # Mixamo / CMU "LeftLeg": the shin
    (("clavicle", "shoulder", "collar"), 10.0, True),
    (("neck",), 25.0, True),
    (("head",), 15.0, False),
    (("spine", "chest", "back", "abdomen"), 30.0, True),
)
_OTHER_BONE_DEGREES = 5.0


def pose_limits(bone_names, parents):
    """(B,) float64 largest rotation angle (radians) of each bone in a random pose: `_POSE_CLASSES`,
    0 for roots. A class total is shared among the bones of one side of that class (MakeHuman's
    upperarm01/upperarm02 twist bones each get half)."""
    classes, degrees = [], []
    for name in bone_names:
        joined = "".join(name_tokens(name))
        for number, (words, angle, shared) in enumerate(_POSE_CLASSES):
            if any(word in joined for word in words):
                classes.append((number, bone_side(name)) if shared else None)
                degrees.append(angle)
                break
        else:
            classes.append(None)
            degrees.append(_OTHER_BONE_DEGREES)
    counts = {}
    for key in classes:
        if key is not None:
            counts[key] = counts.get(key, 0) + 1
    shares = [counts[k] if k is not None else 1 for k in classes]
    limits = np.array(degrees) / np.array(shares)
    limits[np.asarray(parents) < 0] = 0.0
    return np.radians(limits)


def random_rotations(limits, frames, rng):
    """(frames,B,4,4) float64 rotations about uniformly random axes by angles uniform in [0, limit]."""
    n_bones = len(limits)
    axes = rng.normal(size=(frames, n_bones, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    angles = rng.random((frames, n_bones)) * np.asarray(limits)[None]
    cross = np.zeros((frames, n_bones, 3, 3))
    cross[..., 0, 1], cross[..., 0, 2], cross[..., 1, 2] = -axes[..., 2], axes[..., 1], -axes[..., 0]
    cross -= np.swapaxes(cross, -1, -2)
    sine, cosine = np.sin(angles)[..., None, None], np.cos(angles)[..., None, None]
    matrices = np.tile(np.eye(4), (frames, n_bones, 1, 1))
    matrices[..., :3, :3] = np.eye(3) + sine * cross + (1 - cosine) * (cross @ cross)
    return matrices


def edge_stretch(vertices, weights, pose_matrices, faces):
    """(K,2) float64 99th percentile and largest posed / rest edge length ratio of each frame.

    vertices (n,3) rest pose, weights (n,B), pose_matrices (K,B,4,4) skinning matrices, faces (m,3):
    1 where nothing stretches; a pose that explodes shows ratios far above the few units that linear
    blend skinning gives at a bent joint."""
    n_frames, n_bones = pose_matrices.shape[:2]
    # all frames in one product: (n,B) @ (B, K*12) -> each vertex's blended 3x4 matrix per frame
    columns = pose_matrices[:, :, :3, :].transpose(1, 0, 2, 3).reshape(n_bones, n_frames * 12)
    blended = np.asarray(weights, dtype=np.float64) @ columns
    blended = blended.reshape(len(vertices), n_frames, 3, 4)
    posed = np.einsum("nkij,nj->kni", blended[..., :3], vertices) + blended[..., 3].transpose(1, 0, 2)
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    rest_vectors = vertices[edges[:, 0]] - vertices[edges[:, 1]]
    rest_length = np.sqrt(np.einsum("ei,ei->e", rest_vectors, rest_vectors))
    valid = rest_length > 1e-9 * max(float(rest_length.max()), 1e-12)
    posed_vectors = posed[:, edges[valid, 0]] - posed[:, edges[valid, 1]]
    ratio = np.sqrt(np.einsum("kei,kei->ke", posed_vectors, posed_vectors)) / rest_length[valid]
    return np.column_stack([np.percentile(ratio, 99, axis=1), ratio.max(axis=1)])


# ---------------------------------------------------------------------------------------------------
# decimation


def decimate_part(vertices, faces, target_faces):
    """Quadric edge collapse of one part without optimal placement (pymeshlab).

    vertices (n,3) float64, faces (m,3) int64 -> (vertices (n',3), faces (m',3), source (n',) int64
    index of the original vertex each kept vertex sits on, distance (float) of the farthest one).
    """
    import pymeshlab

    meshes = pymeshlab.MeshSet()
    meshes.add_mesh(pymeshlab.Mesh(vertex_matrix=vertices, face_matrix=faces.astype(np.int32)))
    meshes.meshing_decimation_quadric_edge_collapse(
        targetfacenum=int(target_faces), optimalplacement=False, preserveboundary=True,
        preservenormal=True, autoclean=True,
    )
    mesh = meshes.current_mesh()
    new_vertices = np.asarray(mesh.vertex_matrix(), dtype=np.float64)
    new_faces = np.asarray(mesh.face_matrix(), dtype=np.int64)
    distance, source = cKDTree(vertices).query(new_vertices)
    return new_vertices, new_faces, source.astype(np.int64), float(distance.max()) if len(distance) else 0.0


def remesh_part(vertices, faces, edge_length):
    """Isotropic explicit remeshing of one part (pymeshlab, reprojected onto the part).

    vertices (n,3) float64, faces (m,3) int64, edge_length : target edge length (absolute)
    -> new vertices (n',3) float64, faces (m',3) int64."""
    import pymeshlab

    meshes = pymeshlab.MeshSet()
    meshes.add_mesh(pymeshlab.Mesh(vertex_matrix=vertices, face_matrix=faces.astype(np.int32)))
    meshes.meshing_isotropic_explicit_remeshing(
        iterations=4, targetlen=pymeshlab.PureValue(float(edge_length)), reprojectflag=True,
    )
    mesh = meshes.current_mesh()
    return np.asarray(mesh.vertex_matrix(), dtype=np.float64), np.asarray(mesh.face_matrix(), dtype=np.int64)


def closest_points_on_triangles(points, vertices, faces, candidates=16):
    """Closest point of each point on a triangle mesh, searched among the `candidates` triangles with
    the nearest centroids.

    points (p,3), vertices (n,3) float64, faces (m,3) int64 -> triangle (p,) int64, barycentric
    (p,3) float64 (non-negative, rows sum to 1), distance (p,) float64.
    """
    points, vertices = np.asarray(points, dtype=np.float64), np.asarray(vertices, dtype=np.float64)
    corners = vertices[faces]  # (m,3,3)
    count = min(candidates, len(faces))
    _, near = cKDTree(corners.mean(axis=1)).query(points, k=count)
    near = near.reshape(len(points), count)
    a, b, c = (corners[near, i] for i in range(3))  # (p,C,3)
    p = points[:, None, :]
    options = []  # (barycentric (p,C,3), squared distance (p,C))
    ab, ac, ap = b - a, c - a, p - a
    d00, d01, d11 = (ab * ab).sum(-1), (ab * ac).sum(-1), (ac * ac).sum(-1)
    d20, d21 = (ap * ab).sum(-1), (ap * ac).sum(-1)
    denominator = d00 * d11 - d01 * d01
    safe = np.where(np.abs(denominator) > 1e-30, denominator, 1.0)
    v, w = (d11 * d20 - d01 * d21) / safe, (d00 * d21 - d01 * d20) / safe
    inside = (np.abs(denominator) > 1e-30) & (v >= 0) & (w >= 0) & (v + w <= 1)
    plane = np.stack([1 - v - w, v, w], axis=-1)
    gap = a + v[..., None] * ab + w[..., None] * ac - p
    options.append((plane, np.where(inside, (gap * gap).sum(-1), np.inf)))
    for first, second, start, end in ((0, 1, a, b), (1, 2, b, c), (0, 2, a, c)):
        edge = end - start
        t = np.clip(((p - start) * edge).sum(-1) / np.maximum((edge * edge).sum(-1), 1e-300), 0.0, 1.0)
        barycentric = np.zeros(plane.shape)
        barycentric[..., first], barycentric[..., second] = 1 - t, t
        gap = start + t[..., None] * edge - p
        options.append((barycentric, (gap * gap).sum(-1)))
    distances = np.stack([d for _, d in options])  # (4,p,C)
    flat = distances.transpose(1, 0, 2).reshape(len(points), -1).argmin(axis=1)  # options x candidates
    option, candidate = np.unravel_index(flat, (len(options), count))
    rows = np.arange(len(points))
    barycentric = np.stack([b for b, _ in options])[option, rows, candidate]
    return (near[rows, candidate].astype(np.int64), barycentric,
            np.sqrt(distances[option, rows, candidate]))


# ---------------------------------------------------------------------------------------------------
# anny


class RigModel:
    """One anny model on the hm08 mesh with one rig; bodies as numpy arrays in anny's frame (z up, m).

    Attributes: rig (str); bone_names (B,) list; parents (B,) int64; weights (N,B) float64 dense rows
    of all N=19158 hm08 vertices (helpers included, rows sum to 1); faces (F,3) int64 triangles of the
    kept topology; parts (N,) int64 index into part_names (-1: helper without faces); part_names;
    reference_rest (N,3) the hm08 base mesh; variants (`MeshVariants`, may be shared between rigs).
    """

    def __init__(self, rig, anny_cache, variants=None):
        import anny
        import torch
        from anny.models.model_data import RigConfig
        from anny.paths import get_anny_root_dir, set_anny_cache_path

        torch.set_num_threads(1)
        set_anny_cache_path(Path(anny_cache))
        config = RigConfig.from_string(rig)
        root = Path(get_anny_root_dir())
        if rig == "makehuman":
            config = dataclasses.replace(
                config, weights_filename=root / "data/mpfb2/rigs/standard/weights.makehuman.json"
            )
        self.rig = rig
        self.torch = torch
        self.model = anny.Anny(
            rig=config, topology=TOPOLOGY, local_changes="default", skinning_method="lbs",
            pose_parameterization="local-bone-world",
        )
        model = self.model
        template = model.template_vertices.detach().cpu().numpy().astype(np.float64)
        base_obj = root / "data/mpfb2/3dobjs/base.obj"
        self.check_frame(template, base_obj)
        self.bone_names = list(model.bone_labels)
        self.parents = np.asarray(model.bone_parents, dtype=np.int64).reshape(-1)
        self.parents[self.parents < 0] = -1
        n_vertices, n_bones = len(template), len(self.bone_names)
        weights = np.zeros((n_vertices, n_bones))
        indices = model.vertex_bone_indices.detach().cpu().numpy()
        values = model.vertex_bone_weights.detach().cpu().numpy().astype(np.float64)
        np.add.at(weights, (np.repeat(np.arange(n_vertices), indices.shape[1]), indices.reshape(-1)),
                  values.reshape(-1))
        self.weights = weights / weights.sum(axis=1, keepdims=True)
        self.faces = model.get_triangular_faces().detach().cpu().numpy().astype(np.int64)
        groups = base_mesh_groups(base_obj)
        self.part_names = list(BODY_PARTS.values())
        self.parts = np.full(n_vertices, -1, dtype=np.int64)
        used = used_vertices(n_vertices, self.faces)
        for number, group in enumerate(BODY_PARTS):
            self.parts[groups[group][used[groups[group]]]] = number
        if (self.parts[used] < 0).any():
            raise ValueError(f"anny rig {rig}: {int((self.parts[used] < 0).sum())} vertices with faces lie "
                             f"outside the groups {list(BODY_PARTS)} of base.obj")
        self.local_change_labels = list(model.local_change_labels)
        # the hm08 base mesh itself, on which part variants are computed: the same numbers for every rig
        # (anny's compacted blendshapes differ between rigs by round-off, enough to change a remeshing)
        self.reference_rest = read_obj(base_obj)[0] @ MAKEHUMAN_TO_ANNY.T
        self.variants = variants if variants is not None else MeshVariants()

    @staticmethod
    def check_frame(template, base_obj):
        """Raise ValueError unless anny's template is MAKEHUMAN_TO_ANNY of hm08's base.obj, vertex by
        vertex."""
        base, _ = read_obj(base_obj)
        if base.shape != template.shape:
            raise ValueError(f"anny's template has {len(template)} vertices, {base_obj} {len(base)}: "
                             f"topology {TOPOLOGY!r} is not the full hm08 mesh")
        error = float(np.abs(base @ MAKEHUMAN_TO_ANNY.T - template).max())
        if error > 1e-5:
            raise ValueError(f"anny's template is not MAKEHUMAN_TO_ANNY of base.obj (off by {error:.3g} m): "
                             "anny changed its world transformation; fix MAKEHUMAN_TO_ANNY")

    def body(self, phenotype, local_changes, deltas):
        """Rest body and skinning matrices.

        phenotype : dict of anny phenotype values; local_changes : dict label -> value;
        deltas : (K,B,4,4) float64 bone rotations ('local-bone-world').
        Returns rest vertices (N,3), heads (B,3), tails (B,3), transforms (K,B,4,4) float64.
        """
        torch = self.torch
        model = self.model
        with torch.no_grad():
            coefficients = model.get_phenotype_blendshape_coefficients(
                **phenotype, local_changes=local_changes
            )
            rest = model.get_rest_model(coefficients)
            pose = torch.as_tensor(deltas, dtype=model.dtype)
            transforms, _ = model.get_bone_transforms(pose, rest["rest_bone_poses"])
        as_numpy = lambda tensor: tensor.detach().cpu().numpy().astype(np.float64)  # noqa: E731
        return (as_numpy(rest["rest_vertices"][0]), as_numpy(rest["rest_bone_heads"][0]),
                as_numpy(rest["rest_bone_tails"][0]), as_numpy(transforms))

    def posed_by_anny(self, phenotype, local_changes, deltas):
        """(K,N,3) float64 vertices posed by anny's own skinning (for checks)."""
        torch = self.torch
        with torch.no_grad():
            output = self.model(pose_parameters=torch.as_tensor(deltas, dtype=self.model.dtype),
                                phenotype_kwargs=phenotype, local_changes_kwargs=local_changes)
        return output["vertices"].detach().cpu().numpy().astype(np.float64)


def sample_phenotype(rng, ages=ADULT_AGES):
    """Random anny phenotype (its default set): gender, age (0 baby, 1/3 child, 2/3 young adult, 1 old;
    drawn uniformly in `ages`, [0.3, 1] by default), muscle, weight, height, proportions (uniform in
    [0, 1])."""
    low, high = (float(a) for a in ages)
    if not 0.0 <= low <= high <= 1.0:
        raise ValueError(f"ages must be a range within [0, 1], got {ages}")
    return {
        "gender": float(rng.random()), "age": float(rng.uniform(low, high)),
        "muscle": float(rng.random()), "weight": float(rng.random()), "height": float(rng.random()),
        "proportions": float(rng.random()),
    }


def sample_local_changes(labels, rng):
    """{label: value}: none (40%) or 1-12 of anny's local changes with values in [-0.8, 0.8], leaving
    out those that move a whole body part (`LOCAL_CHANGES_LEFT_OUT`: `torso-trans-out` shifts the torso
    sideways off the legs, which made a body's spine bones stand off its symmetry plane)."""
    labels = [label for label in labels if not any(word in label for word in LOCAL_CHANGES_LEFT_OUT)]
    if not labels or rng.random() < 0.4:
        return {}
    count = int(rng.integers(1, 13))
    chosen = rng.choice(len(labels), size=min(count, len(labels)), replace=False)
    return {labels[int(i)]: float(rng.uniform(-0.8, 0.8)) for i in sorted(chosen)}


def dress_body(rest, weights, body_faces, body_parts, body_part_names, outfit):
    """Body plus assets as one multi-part mesh (anny frame).

    rest (N,3) float64 full hm08 vertices; weights (N,B); body_faces (F,3); body_parts (N,) int64
    (-1 helpers); outfit : list of `Asset`. Returns vertices (n,3), faces (m,3), part_ids (n,),
    part_names, weights (n,B) float64, clipped rows (int).
    """
    keep = body_parts >= 0
    vertices, faces, kept = compact_mesh(rest, body_faces, keep)
    chunks_v, chunks_f, chunks_p, chunks_w = [vertices], [faces], [body_parts[kept]], [weights[kept]]
    part_names = list(body_part_names)
    makehuman = rest @ np.linalg.inv(MAKEHUMAN_TO_ANNY).T
    offset, clipped = len(vertices), 0
    for asset in outfit:
        fitted = fit_binding(asset.binding, makehuman) @ MAKEHUMAN_TO_ANNY.T
        rows, n_clipped = carry_weights(asset.binding, weights)
        chunks_v.append(fitted)
        chunks_f.append(asset.faces + offset)
        chunks_p.append(np.full(len(fitted), len(part_names), dtype=np.int64))
        chunks_w.append(rows)
        part_names.append(asset.part_name)
        offset += len(fitted)
        clipped += n_clipped
    return (np.concatenate(chunks_v), np.concatenate(chunks_f), np.concatenate(chunks_p), part_names,
            np.concatenate(chunks_w), clipped)


def split_parts(vertices, faces, part_ids):
    """[(part, member vertex indices (k,) int64, the part's faces (f,3) in local indices)] per part."""
    face_parts = part_ids[faces[:, 0]]
    local = np.empty(len(vertices), dtype=np.int64)
    pieces = []
    for part in range(int(part_ids.max()) + 1):
        members = np.flatnonzero(part_ids == part)
        local[members] = np.arange(len(members))
        pieces.append((part, members, local[faces[face_parts == part]]))
    return pieces


class MeshVariants:
    """Decimated and remeshed versions of each part, computed once per (method, part name, level) on a
    reference body and reused on every body as a binding: new vertex k sits at
    sum_i weights[k,i] * part_vertex[triples[k,i]] and takes the same combination of weight rows.
    (Quadric edge collapse and remeshing take seconds on the 27k-triangle body; this makes them free
    after the first time, and the result does not depend on which body asked first.)"""

    def __init__(self):
        self.cache = {}

    def get(self, method, name, reference_vertices, faces, level):
        """(triples (k',3) int64 into the part's vertices, weights (k',3) float64, faces (f',3) int64),
        or None when a remeshed vertex lies farther than REMESH_MAX_DISTANCE of the part's size from
        the original part (the part is then left as it is)."""
        key = (method, name, level)
        if key not in self.cache:
            size = float(np.ptp(reference_vertices, axis=0).max())
            if method == "decimate":
                target = max(4, int(len(faces) * DECIMATE_LEVELS[level]))
                _, new_faces, source, distance = decimate_part(reference_vertices, faces, target)
                if distance > 1e-9 * size:
                    raise ValueError(f"decimating {name}: a kept vertex lies {distance:.3g} from every "
                                     "original vertex (pymeshlab moved vertices, optimalplacement=False)")
                triples = np.repeat(source[:, None], 3, axis=1)
                weights = np.tile([1.0, 0.0, 0.0], (len(source), 1))
            elif method == "remesh":
                edges = reference_vertices[faces] - reference_vertices[np.roll(faces, 1, axis=1)]
                mean_edge = float(np.linalg.norm(edges, axis=-1).mean())
                target = REMESH_LEVELS[level] * mean_edge
                new_vertices, new_faces = remesh_part(reference_vertices, faces, target)
                triangle, weights, distance = closest_points_on_triangles(new_vertices, reference_vertices,
                                                                          faces)
                if distance.max() > REMESH_MAX_DISTANCE * size:
                    self.cache[key] = None  # left the surface (the afro's crossing cards): keep the part
                    return None
                triples = faces[triangle]
            else:
                raise ValueError(f"unknown mesh variation {method!r}: 'decimate' or 'remesh'")
            self.cache[key] = (triples, weights, new_faces)
        return self.cache[key]


def vary_parts(vertices, faces, part_ids, part_names, weights, reference, variants, method, rng):
    """Decimate or remesh (`method`) every part with at least VARY_MIN_FACES triangles to a random level
    (DECIMATE_LEVELS or REMESH_LEVELS), with `MeshVariants` made on `reference` (n,3), the same parts on
    the reference body. New vertices and weight rows are the variant's combinations of the old ones.

    Returns vertices, faces, part_ids, weights (rows sum to 1), and {part name: level}."""
    chunks_v, chunks_f, chunks_p, chunks_w, offset, levels = [], [], [], [], 0, {}
    n_levels = len(DECIMATE_LEVELS if method == "decimate" else REMESH_LEVELS)
    for part, members, part_faces in split_parts(vertices, faces, part_ids):
        part_vertices, part_weights = vertices[members], weights[members]
        if len(part_faces) >= VARY_MIN_FACES:
            level = int(rng.integers(n_levels))
            variant = variants.get(method, part_names[part], reference[members], part_faces, level)
            if variant is not None:
                triples, combination, part_faces = variant
                part_vertices = np.einsum("kt,ktd->kd", combination, part_vertices[triples])
                part_weights = np.einsum("kt,ktb->kb", combination, part_weights[triples])
                levels[part_names[part]] = (DECIMATE_LEVELS if method == "decimate" else REMESH_LEVELS)[level]
        chunks_v.append(part_vertices)
        chunks_f.append(part_faces + offset)
        chunks_p.append(np.full(len(part_vertices), part, dtype=np.int64))
        chunks_w.append(part_weights)
        offset += len(part_vertices)
    weights = np.concatenate(chunks_w)
    return (np.concatenate(chunks_v), np.concatenate(chunks_f), np.concatenate(chunks_p),
            weights / weights.sum(axis=1, keepdims=True), levels)


def make_character(rig_model, assets, rng, *, frames=FRAMES, identifier="", ages=ADULT_AGES):
    """One random dressed, posed body of `rig_model` -> `Character` (unit box; see module docstring);
    `ages`: the range its anny age is drawn from (`sample_phenotype`)."""
    started = time.perf_counter()
    phenotype = sample_phenotype(rng, ages)
    local_changes = sample_local_changes(rig_model.local_change_labels, rng)
    outfit = choose_assets(assets, rng)
    limits = pose_limits(rig_model.bone_names, rig_model.parents)
    deltas = random_rotations(limits, frames, rng)
    rest, heads, tails_imported, transforms = rig_model.body(phenotype, local_changes, deltas)
    vertices, faces, part_ids, part_names, weights, clipped = dress_body(
        rest, rig_model.weights, rig_model.faces, rig_model.parts, rig_model.part_names, outfit
    )
    draw = rng.random()
    method = "decimate" if draw < DECIMATE_SHARE else "remesh" if draw < DECIMATE_SHARE + REMESH_SHARE else ""
    levels = {}
    if method:
        reference = dress_body(rig_model.reference_rest, rig_model.weights, rig_model.faces,
                               rig_model.parts, rig_model.part_names, outfit)[0]
        vertices, faces, part_ids, weights, levels = vary_parts(
            vertices, faces, part_ids, part_names, weights, reference, rig_model.variants, method, rng
        )
    weights = weights / weights.sum(axis=1, keepdims=True)
    tails, tail_derived = derive_tails(heads, tails_imported, rig_model.parents)

    n_bones = len(rig_model.bone_names)
    character = unit_box_character(
        vertices=vertices,
        faces=faces.astype(np.int64),
        part_ids=part_ids.astype(np.int64),
        part_names=part_names,
        part_rigid_bone=np.full(len(part_names), -1, dtype=np.int64),
        weights=weights,
        unweighted=np.zeros(len(vertices), dtype=bool),
        bone_names=list(rig_model.bone_names),
        heads=heads,
        tails=tails,
        tails_imported=tails_imported,
        tail_derived=tail_derived,
        parents=rig_model.parents.copy(),
        importer_deform=np.ones(n_bones, dtype=bool),
        pose_matrices=transforms,
        pose_action=np.zeros(frames, dtype=np.int64),
        pose_frame=np.arange(frames, dtype=np.float64),
        action_names=["random_pose"] if frames else [],
        meta={
            "source": identifier,
            "importer": "training.data.sources.anny",
            "builder_version": BUILDER_VERSION,
            "anny_version": anny_version(),
            "rig": rig_model.rig,
            "topology": TOPOLOGY,
            "phenotype": phenotype,
            "local_changes": local_changes,
            "assets": [asset.part_name for asset in outfit],
            "mesh_variation": method or "none",
            "mesh_variation_levels": levels,
            "clipped_weight_rows": clipped,
            "load_seconds": round(time.perf_counter() - started, 3),
            "notes": [f"generated by anny (rig {rig_model.rig}), dressed with {len(outfit)} MakeHuman assets"
                      + {"decimate": ", decimated", "remesh": ", remeshed", "": ""}[method]],
        },
    )
    stretch = edge_stretch(character.vertices, weights, character.pose_matrices, faces)
    character.meta["pose_edge_stretch_p99"] = [round(float(s), 4) for s in stretch[:, 0]]
    character.meta["pose_edge_stretch_max"] = [round(float(s), 4) for s in stretch[:, 1]]
    return character


# ---------------------------------------------------------------------------------------------------
# interface


def anny_installed():
    """Whether `import anny` would work in this interpreter (without importing it)."""
    import importlib.util

    return importlib.util.find_spec("anny") is not None


def anny_version():
    """The installed anny's version string, or None when anny is not installed."""
    try:
        return importlib.metadata.version("anny")
    except importlib.metadata.PackageNotFoundError:
        return None


def fetch(downloads, log=print):
    """Install anny (pinned `ANNY_VERSION`) into this interpreter's environment when it is missing, with
    torch and numpy held at their installed versions, and prepare `downloads/anny/`:
    `makehuman_assets` (a link to the MakeHuman asset folder, `CAGENET_MAKEHUMAN_ASSETS`) and
    `anny_cache` (anny's one-off model build, a few minutes and ~1 GB per rig, made by `build`).
    Idempotent. Returns downloads/anny, the folder `build` reads.
    """
    root = Path(downloads) / SOURCE_FOLDER
    root.mkdir(parents=True, exist_ok=True)
    (root / "anny_cache").mkdir(exist_ok=True)
    assets = root / "makehuman_assets"
    if not assets.exists():
        if not (DEFAULT_ASSETS / "base" / "clothes").is_dir():
            raise FileNotFoundError(
                f"{DEFAULT_ASSETS}/base/clothes does not exist: point CAGENET_MAKEHUMAN_ASSETS at the "
                "folder of CC0 MakeHuman assets (makehuman_assets/)"
            )
        assets.symlink_to(DEFAULT_ASSETS.resolve(), target_is_directory=True)
    if anny_installed():
        log(f"anny: {anny_version()} already installed")
        return root
    pins = [f"{name}=={importlib.metadata.version(name)}" for name in ("torch", "numpy")]
    constraints = root / "constraints.txt"
    constraints.write_text("\n".join(pins) + "\n")
    log(f"anny: pip install anny=={ANNY_VERSION} (torch and numpy held: {', '.join(pins)})")
    pip = [sys.executable, "-m", "pip", "install", "--constraint", str(constraints)]
    for command in (pip + ["--no-deps", f"anny=={ANNY_VERSION}"], pip + list(ANNY_REQUIREMENTS)):
        result = subprocess.run(command, capture_output=True, text=True)
        if result.returncode != 0:
            raise RuntimeError(f"{' '.join(command)} failed:\n{result.stderr.strip()[-2000:]}")
    for name, pin in zip(("torch", "numpy"), pins, strict=True):
        if f"{name}=={importlib.metadata.version(name)}" != pin:
            raise RuntimeError(f"installing anny changed {name} ({pin} before): restore it")
    return root


def body_list(seed, limit=None, rigs=None):
    """[(rig, number)] of the bodies to build, rig by rig in `rigs` order (default `RIGS`: {rig: count}),
    cut at `limit` bodies taken round-robin over the rigs (so a smoke run sees every rig)."""
    rigs = RIGS if rigs is None else rigs
    interleaved = []
    for number in range(max(rigs.values())):
        interleaved.extend((rig, number) for rig, count in rigs.items() if number < count)
    chosen = set(interleaved[:limit] if limit is not None else interleaved)
    return [(rig, number) for rig in rigs for number in range(rigs[rig]) if (rig, number) in chosen]


@dataclasses.dataclass(frozen=True)
class Band:
    """Which bodies a build makes: their source name (ids `<source>/<rig>/<number>`, files under
    `<folder>/<rig>/<number><tag>-s<seed>-v<version>.npz`: the tag keeps the file names, which name the
    characters in training, apart from the adults'), how many per rig, and the range of anny ages. The
    family stays `anny/<rig>` for every band (one rig), and `stream` keeps each band's random draws
    apart from the others'."""

    source: str = SOURCE
    folder: str = SOURCE_FOLDER
    rigs: dict = dataclasses.field(default_factory=lambda: dict(RIGS))
    ages: tuple = ADULT_AGES
    stream: tuple = ()
    tag: str = ""


def build(root, cache_dir, *, seed=0, limit=None, log=print, band=None):
    """Build the bodies of `body_list(seed, limit)` into cache_dir/anny/<rig>/ (or the `band`'s folder
    and rigs: `Band`); index entries sorted by id (see `training.data.sources`). Resumable: an existing
    cache file is read back, not rebuilt."""
    band = Band() if band is None else band
    root, cache_dir = Path(root), Path(cache_dir)
    assets = load_assets(root / "makehuman_assets")
    entries = []
    bodies = body_list(seed, limit, band.rigs)
    rig_model, variants = None, MeshVariants()
    for position, (rig, number) in enumerate(bodies, 1):
        identifier = f"{band.source}/{rig}/{number:04d}"
        cache_file = f"{band.folder}/{rig}/{number:04d}{band.tag}-s{seed}-v{BUILDER_VERSION}.npz"
        entry = {"id": identifier, "source": band.source, "licence": LICENCE, "generated": GENERATED,
                 "family": f"{SOURCE}/{rig}"}
        started = time.perf_counter()
        try:
            if (cache_dir / cache_file).is_file():
                character, state = load_character(cache_dir / cache_file), "cached"
            else:
                if rig_model is None or rig_model.rig != rig:
                    rig_model = None
                    log(f"anny: loading rig {rig} (the first time builds anny's cache, minutes)")
                    model_started = time.perf_counter()
                    rig_model = RigModel(rig, root / "anny_cache", variants)
                    log(f"anny: rig {rig} ready in {time.perf_counter() - model_started:.1f} s")
                rng = np.random.default_rng([seed, list(RIGS).index(rig), number, *band.stream])
                character = make_character(rig_model, assets, rng, identifier=identifier, ages=band.ages)
                save_character(character, cache_dir / cache_file)
                state = "built"
        except (ValueError, RuntimeError) as error:
            entries.append({**entry, "status": "failed", "reason": str(error), "cache_file": None,
                            "humanoid": False})
            log(f"[{position}/{len(bodies)}] {identifier}: failed: {error}")
            continue
        labels = character_labels(character)
        entries.append({**entry, "status": "ok", "cache_file": cache_file, "humanoid": bool(labels.humanoid),
                        **summary(character)})
        size = (cache_dir / cache_file).stat().st_size / 1e6
        log(f"[{position}/{len(bodies)}] {identifier}: {state} in {time.perf_counter() - started:.2f} s "
            f"({character.n_vertices} vertices, {len(character.part_names)} parts, {size:.1f} MB, "
            f"humanoid={labels.humanoid})")
    return sorted(entries, key=lambda e: e["id"])


def render_characters(characters, path, *, frame=0, posed=True, edges=False, heights=(0.0, 1.0)):
    """Write a PNG of each character at rest and (`posed`) in sampled pose `frame`, seen from the front
    (-y), parts in their own colours, triangles drawn back to front and shaded by their normals
    (matplotlib). characters : list of `Character`; path : output .png; edges : draw triangle edges;
    heights : the band of the height (fractions, bottom to top) shown."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    views = (False, True) if posed else (False,)
    panels = []  # (title, points, faces, part of each face, x limits, z limits)
    for character in characters:
        for pose in views:
            points = character.posed_vertices(frame) if pose and character.n_frames else character.vertices
            low, high = points[:, 2].min(), points[:, 2].max()
            shown = points[(points[:, 2] >= low + heights[0] * (high - low))
                           & (points[:, 2] <= low + heights[1] * (high - low))]
            title = f"pose {frame}" if pose else character.meta.get("source", "")
            panels.append((title, points, character.faces, character.part_ids[character.faces[:, 0]],
                           (shown[:, 0].min(), shown[:, 0].max()), (shown[:, 2].min(), shown[:, 2].max())))
    height = 4.4 if posed else 3.0
    widths = [(x[1] - x[0]) / (z[1] - z[0]) for *_, x, z in panels]
    figure, axes = plt.subplots(1, len(panels), squeeze=False, figsize=(height * sum(widths) + 0.2, height),
                                gridspec_kw={"width_ratios": widths})
    colours = plt.get_cmap("tab10")
    for axis, (title, points, faces, face_parts, x_limits, z_limits) in zip(axes[0], panels, strict=True):
        triangles = points[faces]
        normals = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
        facing = -normals[:, 1] / np.maximum(np.linalg.norm(normals, axis=1), 1e-12)  # towards -y
        order = np.argsort(-triangles[:, :, 1].mean(axis=1))  # far (large y) first
        base = np.array([colours(p % 10)[:3] for p in face_parts[order]])
        shade = (0.35 + 0.65 * np.abs(facing[order]))[:, None]
        axis.add_collection(PolyCollection(triangles[order][:, :, [0, 2]], facecolors=base * shade,
                                           edgecolors=(0, 0, 0, 0.5) if edges else "none",
                                           linewidths=0.15 if edges else 0.0))
        axis.set_xlim(*x_limits)
        axis.set_ylim(*z_limits)
        axis.set_aspect("equal")
        axis.axis("off")
        axis.set_title(title, fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=110 if not edges else 220)
    plt.close(figure)
    from PIL import Image

    with Image.open(path) as image:  # 256 colours: a third of the size, no visible change here
        palette = image.convert("RGB").quantize(256)
    palette.save(path, optimize=True)


def main(argv=None, band=None, description=__doc__):
    """The command line of this module, and of `anny_young` with its `band` (`Band`) and docstring."""
    band = Band() if band is None else band
    parser = argparse.ArgumentParser(
        description=description, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--cache", required=True, help=f"character cache (bodies: <cache>/{band.folder}/)")
    parser.add_argument("--downloads", default="out/sources", help="fetch prepares <downloads>/anny/ here")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--limit", type=int, help="build at most this many bodies (smoke run)")
    parser.add_argument("--entries", help="write the index entries to this JSON file")
    parser.add_argument("--picture", help="render the first built bodies (at most 4) to this PNG")
    args = parser.parse_args(argv)
    say = lambda message: print(message, flush=True)  # noqa: E731
    started = time.perf_counter()
    root = fetch(args.downloads, log=say)
    entries = build(root, args.cache, seed=args.seed, limit=args.limit, log=say, band=band)
    if args.entries:
        Path(args.entries).write_text(json.dumps(entries, indent=1))
    if args.picture:
        shown = [load_character(Path(args.cache) / e["cache_file"]) for e in entries if e["status"] == "ok"]
        render_characters(shown[:4], args.picture)
    n_ok = sum(entry["status"] == "ok" for entry in entries)
    say(f"{band.source}: {n_ok} of {len(entries)} bodies in {args.cache}/{band.folder} "
        f"({time.perf_counter() - started:.0f} s)")


if __name__ == "__main__":
    main()
