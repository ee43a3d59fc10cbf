"""Per-character training samples: cages, operators, MVC rows, features and targets, cached on disk.

One *sample* is one mesh variant of one character (the rest pose, or a posed and wild-augmented copy)
wrapped in one cage at one offset eps. Everything the training step needs that does not depend on the
network's parameters is computed here once, in a process pool over characters, and cached:

* the cage (`cagenet_engine.build_cage`), cached under ``cages/`` by a hash of the variant's mesh
  bytes and the cage options;
* its DiffusionNet operators (`cagenet_engine.CageOperators`, with its own content-hash cache under
  ``operators/``), from which the loaders take HKS (segmentation) or positions (skinning);
* the rows of the MVC matrix P for a subset of the variant's mesh vertices (`CageBinding.matrix(rows)`),
  stored as a float16 ``.npy`` beside the sample (`MVC_DTYPE`; read back as float32) so that a training
  step memory-maps only the rows it draws. The full n x c matrix is built only for meshes with at most
  `max_rows` vertices; larger meshes keep a seeded random subset (plus the mirror partners of its
  vertices), and each training step draws a further subset of those rows (``--vertices-per-step``);
* skinning: the volumetric bone distance of every cage vertex (`volumetric_bone_distance`), the skeleton
  in the variant's pose, ground-truth weight rows, mirror partners of the rows and the bone mirror map
  (for the loss's symmetry term, `training.losses`);
* segmentation: faces whose three vertices are among the rows (as row indices) and their labels.

With ``surface="mesh"`` (the paper's baseline, DiffusionNet run directly on the wild mesh without a
cage: ``--no-cage`` in the training scripts) the "cage" of a sample is the variant mesh itself: the
operators and features are those of the mesh, and no P is stored, because the mesh logits are the
network's outputs at the row vertices (``record["mvc_path"]`` is None).

Each sample is an ``.npz`` (allow_pickle=False) named by a hash of the character file's content hash,
the variant, eps, the options and `PREPROCESS_VERSION`; a rerun with the same options only reads.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

PREPROCESS_VERSION = 1
# The stored MVC rows' type. float16 halves the cache (its MVC rows were 55 of its 60 GB as float32) and
# changes nothing measurable: on 60 cached samples the worst row's error is 4e-4 of its absolute sum
# (|P| <= 0.93, far inside float16's range), and the shipped seg ensemble's validation accuracy is the same
# to five decimals (0.81861 raw, 0.82472 smoothed) from float16 rows as from float32 ones. Readers take
# either (`training.dataset.rows_to_tensor` makes float32); `scripts/mvc_float16.py` converts a cache.
MVC_DTYPE = np.float16
MIRROR_TOLERANCE = 1e-4  # unit-box units: vertices this close to each other's mirror image are a pair
BONE_MIRROR_TOLERANCE = 0.02  # unit-box units, on the mean of head and tail distances
SURFACES = ("cage", "mesh")
CONTENT_HASH_STEM = re.compile(r"-[0-9a-f]{16}-v[0-9]+$")


@dataclasses.dataclass(frozen=True)
class PreprocessOptions:
    """What a sample depends on (all of it goes into the cache key).

    Attributes
    ----------
    task : "skin" or "seg"
    eps_values : tuple of float
        Cage offsets; one sample per (variant, eps).
    cage_faces, max_cage_faces : int
        `build_cage`'s target_faces and max_faces (paper: 12000 and 24000).
    k : int
        Eigenpairs of the cage operators (paper: 128).
    max_rows : int
        Mesh vertices whose MVC rows are stored per sample (all of them for smaller meshes).
    posed_variants : int
        Posed, wild-augmented copies per character in addition to the clean rest pose (0: rest only).
    stylised_variants : int
        Segmentation only: rest-pose copies with stylised proportions (`augment.stylise_character`: a
        bigger head, shorter arms and legs), wild-augmented, after the posed ones (0: none). Not in the
        cache key as an option: the other samples do not depend on it, and each stylised sample's tag
        holds the factors it was drawn with.
    stylise_bulk : bool
        Stylised copies also get a wider, longer or shorter torso and bigger or smaller hands and feet
        (`augment.stylise_character(..., bulk=True)`). Not in the cache key, for the same reason: the tag
        of a bulk copy holds its seven factors.
    primitive_variants : int
        Segmentation only: copies made of primitives around the skeleton (`training.data.primitives`:
        a box, rounded box, ellipsoid or cylinder per labelled part; the toy and robot characters the
        sources lack), half of them around a sampled frame's pose, wild-augmented, after the stylised
        ones (0: none; none either for a rig that lacks one of the eight parts). Not in the cache key,
        for the same reason: the tag holds the draws and a hash of the primitive mesh.
    bone_distance_resolution : int
        Voxels along the cage's longest side for `volumetric_bone_distance`.
    seed : int
        Seeds pose choice, wild augmentation and row subsets.
    surface : "cage" or "mesh"
        What the network runs on: the cage (CageNet), or the mesh itself (the no-cage baseline; then
        `eps_values` must hold a single value, which is ignored, and `cage_faces` is unused).
    heat_prior : bool
        Skinning only: also keep the bone heat weights of the sample's rows (`cagenet_engine.
        bone_heat_weights` on the variant's mesh and skeleton) in a ``.heat<version>.npy`` beside it, for
        a net that learns a correction to heat. Not part of the cache key: the other arrays do not
        depend on it, so samples cached without it gain the file on the next run that asks.
    """

    task: str
    eps_values: tuple[float, ...] = (0.01,)
    cage_faces: int = 3000
    max_cage_faces: int = 6000
    k: int = 128
    max_rows: int = 4096
    posed_variants: int = 2
    stylised_variants: int = 0
    stylise_bulk: bool = False
    primitive_variants: int = 0
    bone_distance_resolution: int = 64
    seed: int = 0
    surface: str = "cage"
    heat_prior: bool = False

    def __post_init__(self):
        if self.task not in ("skin", "seg"):
            raise ValueError(f"task must be 'skin' or 'seg', got {self.task!r}")
        if self.surface not in SURFACES:
            raise ValueError(f"surface must be one of {SURFACES}, got {self.surface!r}")
        if self.surface == "mesh" and len(self.eps_values) != 1:
            raise ValueError("surface='mesh' has no cage offsets: pass a single eps value")
        if not self.eps_values or any(not 0 < e < 0.5 for e in self.eps_values):
            raise ValueError(f"eps_values must be offsets in (0, 0.5) unit-box units, got {self.eps_values}")
        if self.cage_faces < 100 or self.max_cage_faces < self.cage_faces:
            raise ValueError(
                f"need 100 <= cage_faces <= max_cage_faces, got {self.cage_faces} and {self.max_cage_faces}"
            )
        if self.max_rows < 16 or self.posed_variants < 0 or self.k < 1:
            raise ValueError("max_rows must be >= 16, posed_variants >= 0 and k >= 1")
        if self.stylised_variants < 0 or (self.stylised_variants and self.task != "seg"):
            raise ValueError("stylised_variants must be >= 0, and is for segmentation samples only")
        if self.primitive_variants < 0 or (self.primitive_variants and self.task != "seg"):
            raise ValueError("primitive_variants must be >= 0, and is for segmentation samples only")
        if self.heat_prior and (self.task != "skin" or self.surface != "cage"):
            raise ValueError("heat_prior is for skinning samples on a cage")


@dataclasses.dataclass(frozen=True)
class MeshVariant:
    """One mesh derived from a character, with what it takes to carry the ground truth over.

    Attributes
    ----------
    tag : str
        "rest", or "pose3+wild0" (sampled frame 3, then `augment.random_wild`), "rest+wild1", ...
    mesh : training.data.augment.WildMesh
        Vertices (n',3) float64, faces (m',3) int64 in unit-box coordinates, and `source_vertex` (n',) /
        `source_face` (m',) into the rest mesh (the ground truth copies through them).
    heads, tails : (B_all,3) float64
        Every bone of the character in the variant's pose.
    frame : int
        Sampled animation frame used for the pose, -1 for the rest pose.
    face_labels : (m_s,) int64 or None
        Labels of the faces `mesh.source_face` points into, for a mesh not made from the rest mesh (a
        primitive copy: `source_vertex` / `source_face` then index its own mesh); None: the rest mesh's.
    """

    tag: str
    mesh: object
    heads: np.ndarray
    tails: np.ndarray
    frame: int
    face_labels: np.ndarray | None = None


def mirror_pairs(vertices: np.ndarray, tolerance: float = MIRROR_TOLERANCE) -> np.ndarray:
    """(n,) int64: for each vertex the vertex at its mirror image across the yz plane (x -> -x), or -1.

    A vertex on the plane is its own partner. Coordinates are the unit box (centred at the origin), where
    a left-right symmetric character's plane of symmetry is x = 0.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    mirrored = vertices * np.array([-1.0, 1.0, 1.0])
    distance, nearest = cKDTree(vertices).query(mirrored, k=1)
    return np.where(distance <= tolerance, nearest, -1).astype(np.int64)


def bone_mirror_map(
    heads: np.ndarray, tails: np.ndarray, tolerance: float = BONE_MIRROR_TOLERANCE
) -> np.ndarray:
    """(B,) int64: the bone whose head and tail mirror bone b's across the yz plane (b itself if none)."""
    flip = np.array([-1.0, 1.0, 1.0])
    mirrored_heads, mirrored_tails = heads * flip, tails * flip
    distance = 0.5 * (
        np.linalg.norm(mirrored_heads[:, None] - heads[None], axis=2)
        + np.linalg.norm(mirrored_tails[:, None] - tails[None], axis=2)
    )
    best = distance.argmin(axis=1)
    found = distance[np.arange(len(heads)), best] <= tolerance
    return np.where(found, best, np.arange(len(heads))).astype(np.int64)


def make_variants(
    character, options: PreprocessOptions, rng: np.random.Generator, bone_labels=None
) -> list[MeshVariant]:
    """The rest mesh plus `options.posed_variants` posed copies, each with a random wild augmentation,
    then `options.stylised_variants` stylised rest-pose copies (`bone_labels`: the humanoid bone labels
    they need), wild-augmented too.

    Poses are distinct sampled animation frames of the character itself (`augment.pose_character`:
    LBS with its own weights keeps the ground truth exact); characters without animation get rest-pose
    wild copies instead. The wild mix is `augment.random_wild` (split patches, internal copies,
    duplicated vertices, soup, flipped faces, jitter, merged parts; each with probability 1/2).
    """
    from training.data import augment

    variants = [
        MeshVariant("rest", augment.WildMesh.from_character(character), character.heads, character.tails, -1)
    ]
    n_frames = character.n_frames
    frames = np.array([], np.int64)
    if options.posed_variants and n_frames:
        frames = rng.permutation(n_frames)[: options.posed_variants]
    for index in range(options.posed_variants):
        if index < len(frames):
            frame = int(frames[index])
            vertices, heads, tails = augment.pose_character(character, frame)
            tag = f"pose{frame}"
        else:
            frame, vertices, heads, tails, tag = (
                -1,
                character.vertices,
                character.heads,
                character.tails,
                "rest",
            )
        posed = augment.WildMesh.from_arrays(vertices, character.faces, character.part_ids)
        variants.append(
            MeshVariant(f"{tag}+wild{index}", augment.random_wild(posed, rng), heads, tails, frame)
        )
    if options.stylised_variants and bone_labels is None:
        raise ValueError("stylised variants need the character's humanoid bone labels")
    for index in range(options.stylised_variants):
        vertices, heads, tails, factors = augment.stylise_character(
            character, bone_labels, rng, bulk=options.stylise_bulk
        )
        stylised = augment.WildMesh.from_arrays(vertices, character.faces, character.part_ids)
        tag = f"stylised{index}(" + ",".join(f"{f:.3f}" for f in factors) + f")+wild{index}"
        variants.append(MeshVariant(tag, augment.random_wild(stylised, rng), heads, tails, -1))
    if options.primitive_variants:
        variants += _primitive_variants(character, options, rng, bone_labels)
    return variants


def _primitive_variants(character, options: PreprocessOptions, rng, bone_labels) -> list[MeshVariant]:
    """`options.primitive_variants` copies of the character built of primitives (`make_variants`)."""
    from cagenet_engine.specification import SEGMENT_LABELS
    from training.data import augment
    from training.data.primitives import primitive_character

    if bone_labels is None:
        raise ValueError("primitive variants need the character's humanoid bone labels")
    labelled = np.asarray(bone_labels, np.int64)
    if len(np.unique(labelled[labelled >= 0])) < len(SEGMENT_LABELS):
        return []  # a rig without every part (no lower arms, no head: a kart driver's) makes none
    variants = []
    n_frames = character.n_frames
    for index in range(options.primitive_variants):
        frame, body, heads, tails = -1, character.vertices, character.heads, character.tails
        if n_frames and rng.random() < 0.5:
            frame = int(rng.integers(n_frames))
            body, heads, tails = augment.pose_character(character, frame)
        vertices, faces, part_ids, face_labels, drawn = primitive_character(
            heads, tails, character.parents, bone_labels, rng, bounds=(body.min(axis=0), body.max(axis=0))
        )
        digest = hashlib.sha256(np.round(vertices, 9).tobytes() + faces.tobytes()).hexdigest()[:12]
        pose = "rest" if frame < 0 else f"pose{frame}"
        tag = f"primitives{index}({drawn},{pose},{digest})+wild{index}"
        mesh = augment.random_wild(augment.WildMesh.from_arrays(vertices, faces, part_ids), rng)
        variants.append(MeshVariant(tag, mesh, heads, tails, frame, face_labels=face_labels))
    return variants


def choose_rows(n: int, mirror: np.ndarray | None, max_rows: int, rng: np.random.Generator) -> np.ndarray:
    """(r,) int64 sorted vertex indices: all n if n <= max_rows, else a random subset closed under
    `mirror` (the partners of the drawn rows are added)."""
    if n <= max_rows:
        return np.arange(n, dtype=np.int64)
    budget = max_rows // 2 if mirror is not None else max_rows
    rows = rng.choice(n, size=budget, replace=False)
    if mirror is not None:
        partners = mirror[rows]
        rows = np.union1d(rows, partners[partners >= 0])
    return np.sort(rows).astype(np.int64)


def variant_mirror(variant: MeshVariant, rest_mirror: np.ndarray) -> np.ndarray:
    """(n',) int64 mirror partner of each variant vertex, through the rest mesh (-1: none)."""
    source = variant.mesh.source_vertex
    first_copy = np.full(len(rest_mirror), -1, dtype=np.int64)
    # the first variant vertex made from each rest vertex stands for it (assigning in reverse order)
    order = np.arange(len(source) - 1, -1, -1)
    first_copy[source[order]] = order
    partner_rest = rest_mirror[source]
    return np.where(partner_rest >= 0, first_copy[np.maximum(partner_rest, 0)], -1)


def _hash(*parts) -> str:
    digest = hashlib.sha256()
    for part in parts:
        if isinstance(part, np.ndarray):
            digest.update(str((part.dtype.str, part.shape)).encode())
            digest.update(np.ascontiguousarray(part).tobytes())
        else:
            digest.update(json.dumps(part, sort_keys=True, default=str).encode())
    return digest.hexdigest()[:24]


def cached_cage(vertices, faces, eps: float, options: PreprocessOptions, cache_dir: Path):
    """`build_cage(vertices, faces, eps=eps, ...)` through an npz cache keyed on the mesh and the options.

    Returns (cage vertices (c,3) float64, cage faces (f,3) int64, info dict with eps/encloses/seconds).
    """
    from cagenet_engine import build_cage

    vertices = np.ascontiguousarray(vertices, dtype=np.float64)
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    key = _hash(vertices, faces, eps, options.cage_faces, options.max_cage_faces, PREPROCESS_VERSION)
    path = Path(cache_dir) / "cages" / f"cage_{key}.npz"
    if path.is_file():
        with np.load(path, allow_pickle=False) as archive:
            return archive["vertices"], archive["faces"], json.loads(str(archive["info_json"]))
    started = time.perf_counter()
    cage = build_cage(
        vertices, faces, eps=eps, target_faces=options.cage_faces, max_faces=options.max_cage_faces
    )
    info = {
        "eps_requested": eps,
        "eps": float(cage.eps),
        "encloses": bool(cage.encloses),
        "min_winding": float(cage.min_winding),
        "seconds": time.perf_counter() - started,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(path.name + ".partial.npz")
    np.savez(temporary, vertices=cage.vertices, faces=cage.faces, info_json=np.array(json.dumps(info)))
    os.replace(temporary, path)
    return cage.vertices, cage.faces, info


def preprocess_character(character_path: Path, options: PreprocessOptions, cache_dir: Path) -> list[dict]:
    """Build (or find cached) every sample of one character; returns one record per sample.

    Parameters
    ----------
    character_path : Path
        A character ``.npz`` (`training.data.character.load_character`).
    options : PreprocessOptions
    cache_dir : Path
        Root of the preprocessing cache (``cages/``, ``operators/``, ``samples/`` below it).

    Returns
    -------
    list of dict
        ``{"character", "variant", "eps", "path", "mvc_path", "cage_vertices", "rows", "seconds", ...}``;
        an empty list for a segmentation run on a character without segmentation labels.
    """
    from cagenet_engine import CageBinding, CageOperators, network, volumetric_bone_distance
    from training.baselines import mesh_surface
    from training.data.character import load_character

    character_path = Path(character_path)
    cache_dir = Path(cache_dir)
    loading = time.perf_counter()
    character = load_character(character_path)
    name = character_name(character_path)
    rest_face_labels = bone_labels = None
    if options.task == "seg":
        from training.data import seglabels

        labelled = seglabels.character_labels(character)
        if not labelled.humanoid:
            return []
        rest_face_labels = seglabels.face_labels(labelled.vertex_labels, character.faces)
        bone_labels = labelled.bone_labels
    content = character.meta.get("sha256") or _hash(character.vertices, character.faces, character.weights)
    rng = np.random.default_rng([options.seed, int(_hash(name)[:8], 16)])
    bones = character.deform_bones()
    rest_mirror = mirror_pairs(character.vertices)
    bone_mirror = bone_mirror_map(character.heads[bones], character.tails[bones])
    variants = make_variants(character, options, rng, bone_labels=bone_labels)
    load_seconds = time.perf_counter() - loading
    records = []
    for variant in variants:
        # mirror partners are for skinning rows, through the rest mesh (a primitive copy has none)
        mirror = variant_mirror(variant, rest_mirror) if variant.face_labels is None else None
        row_rng = np.random.default_rng([options.seed, int(_hash(name, variant.tag)[:8], 16)])
        for eps in options.eps_values:
            key = _hash(
                content, variant.tag, eps, _key_options(options), _feature_spec(), PREPROCESS_VERSION
            )
            on_mesh = options.surface == "mesh"
            prefix = f"{options.task}_nocage" if on_mesh else options.task
            sample_path = cache_dir / "samples" / f"{prefix}_{name}_{key}.npz"
            mvc_path = None if on_mesh else sample_path.with_suffix(".mvc.npy")
            if sample_path.is_file() and (on_mesh or mvc_path.is_file()):
                with np.load(sample_path, allow_pickle=False) as archive:
                    record = json.loads(str(archive["record_json"]))
                    if options.heat_prior:
                        record["heat_path"] = _ensure_heat(
                            sample_path, variant, character, bones, archive["rows"]
                        )
                records.append(record)
                continue
            started = time.perf_counter()
            stage = _StageClock()
            mesh = variant.mesh
            if on_mesh:
                cage_vertices, cage_faces, surface_index = mesh_surface(
                    np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)
                )
                unreferenced = int(len(mesh.vertices) - len(cage_vertices))
                cage_info = {"surface": "mesh", "unreferenced_vertices": unreferenced}
            else:
                cage_vertices, cage_faces, cage_info = cached_cage(
                    mesh.vertices, mesh.faces, eps, options, cache_dir
                )
            stage.lap("cage")
            operators = CageOperators.compute(
                cage_vertices, cage_faces, k=options.k, cache_dir=cache_dir / "operators"
            )
            stage.lap("operators")
            arrays = {"cage_vertices": cage_vertices, "cage_faces": cage_faces}
            if on_mesh:  # the network's output vertex of every mesh vertex (`mesh_surface`)
                arrays["surface_index"] = surface_index
            if options.task == "skin":
                rows = choose_rows(len(mesh.vertices), mirror, options.max_rows, row_rng)
                heads, tails = variant.heads[bones], variant.tails[bones]
                skeleton = _skeleton(character, bones, heads, tails)
                bone_distance = volumetric_bone_distance(
                    cage_vertices, cage_faces, skeleton, resolution=options.bone_distance_resolution
                )
                vertex_features, pair_features = network.skin_features(
                    operators, cage_vertices, skeleton, bone_distance
                )
                arrays.update(
                    bone_distance=bone_distance,
                    vertex_features=vertex_features.astype(np.float32),
                    pair_features=pair_features.astype(np.float32),
                    heads=heads,
                    tails=tails,
                    parents=skeleton.parents,
                    weights=_renormalised(character.weights[mesh.source_vertex[rows]][:, bones]),
                    mirror_rows=_as_row_indices(mirror[rows], rows),
                    bone_mirror=bone_mirror,
                )
            else:
                source_labels = rest_face_labels if variant.face_labels is None else variant.face_labels
                face_labels = source_labels[mesh.source_face]
                rows, face_rows, keep = _face_subset(mesh.faces, options.max_rows, row_rng)
                arrays.update(
                    face_rows=face_rows,
                    face_labels=face_labels[keep].astype(np.int64),
                    hks=network.segmentation_features(operators).astype(np.float32),
                )
            arrays["rows"] = rows
            stage.lap("features")
            if not on_mesh:
                mvc = stored_mvc_rows(CageBinding(mesh.vertices, cage_vertices, cage_faces).matrix(rows))
            stage.lap("mvc")
            record = {
                "character": name,
                "variant": variant.tag,
                "eps": float(eps),
                "task": options.task,
                "surface": options.surface,
                "path": str(sample_path),
                "mvc_path": None if on_mesh else str(mvc_path),
                "n_vertices": int(len(mesh.vertices)),
                "n_faces": int(len(mesh.faces)),
                "rows": int(len(rows)),
                "all_rows": bool(len(rows) == len(mesh.vertices)),
                "cage_vertices": int(len(cage_vertices)),
                "cage_faces": int(len(cage_faces)),
                "cage": cage_info,
                "n_bones": int(len(bones)),
                "seconds": time.perf_counter() - started,
                # the character's loading, labels and variants, counted once (on its first new sample)
                "stage_seconds": {"load": load_seconds, **stage.seconds},
            }
            load_seconds = 0.0
            arrays["record_json"] = np.array(json.dumps(record))
            sample_path.parent.mkdir(parents=True, exist_ok=True)
            if not on_mesh:
                np.save(mvc_path.with_name(mvc_path.name + ".partial.npy"), mvc)
                os.replace(mvc_path.with_name(mvc_path.name + ".partial.npy"), mvc_path)
            np.savez(sample_path.with_name(sample_path.name + ".partial.npz"), **arrays)
            os.replace(sample_path.with_name(sample_path.name + ".partial.npz"), sample_path)
            if options.heat_prior:
                record = {**record, "heat_path": _ensure_heat(sample_path, variant, character, bones, rows)}
            records.append(record)
    return records


def stored_mvc_rows(rows: np.ndarray) -> np.ndarray:
    """(r, c) MVC rows as the cache stores them: `MVC_DTYPE`, or float32 where a value lies beyond its
    range (none of this machine's cache does: |P| <= 0.93; an inf would poison every step that drew it)."""
    if np.abs(rows).max(initial=0.0) <= np.finfo(MVC_DTYPE).max:
        return rows.astype(MVC_DTYPE)
    return rows.astype(np.float32)


class _StageClock:
    """Seconds per named stage of one sample (`lap` closes the stage that ran since the last lap)."""

    def __init__(self):
        self.seconds: dict[str, float] = {}
        self._last = time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.seconds[name] = self.seconds.get(name, 0.0) + now - self._last
        self._last = now


def character_name(character_path: Path) -> str:
    """The name of a character in sample records and file names: the cache file's stem, qualified by its
    folder when the stem does not carry a content hash (anny's rig folders each hold a ``0000-s0-v1``).

    Stems like ``Knight-84be7073be110bd4-v1`` (the builder's ``<name>-<sha256[:16]>-v<version>``) stay as
    they are, so the caches built before this rule keep their names.
    """
    path = Path(character_path)
    if CONTENT_HASH_STEM.search(path.stem):
        return path.stem
    return f"{path.parent.name}__{path.stem}"


def _key_options(options: PreprocessOptions) -> dict:
    """The options as they enter a sample's cache key (`surface` only when it is not the default, so
    the keys of cage samples stay those of the caches built before the option existed; `heat_prior`
    never, as it adds a file beside the sample and changes nothing in it; `stylised_variants` never, as
    a stylised sample's tag holds what it was made with and the other samples do not depend on it; nor
    `stylise_bulk`, whose copies' tags hold their seven factors)."""
    fields = dataclasses.asdict(options)
    if fields["surface"] == "cage":
        del fields["surface"]
    del fields["heat_prior"]
    del fields["stylised_variants"]
    del fields["stylise_bulk"]
    del fields["primitive_variants"]
    return fields


def _feature_spec() -> list:
    """What the stored input features are (a change in the engine's feature list invalidates samples)."""
    from cagenet_engine import specification
    from cagenet_engine.operators import HKS_TIMES

    names = specification.VERTEX_FEATURE_NAMES, specification.PAIR_FEATURE_NAMES
    return [list(names[0]), list(names[1]), HKS_TIMES.tolist()]


def heat_path_of(sample_path: Path) -> Path:
    """Where a skinning sample's bone heat rows are kept (`PreprocessOptions.heat_prior`), named by
    `cagenet_engine.heat.HEAT_VERSION` so that a change in the heat is recomputed, not reused."""
    from cagenet_engine.heat import HEAT_VERSION

    return Path(sample_path).with_suffix(f".heat{HEAT_VERSION}.npy")


def _ensure_heat(sample_path: Path, variant: MeshVariant, character, bones, rows) -> str:
    """The path of the sample's (r, B) float32 bone heat rows, computed and written when missing."""
    from cagenet_engine import bone_heat_weights

    path = heat_path_of(sample_path)
    if not path.is_file():
        mesh = variant.mesh
        skeleton = _skeleton(character, bones, variant.heads[bones], variant.tails[bones])
        heat = bone_heat_weights(mesh.vertices, mesh.faces, skeleton, part_ids=mesh.part_ids)
        partial = path.with_name(path.name + ".partial.npy")
        np.save(partial, np.ascontiguousarray(heat[np.asarray(rows)], dtype=np.float32))
        os.replace(partial, path)
    return str(path)


def _skeleton(character, bones, heads, tails):
    from cagenet_engine import Skeleton
    from training.data.character import _relink_parents

    return Skeleton(
        [character.bone_names[b] for b in bones], heads, tails, _relink_parents(character.parents, bones)
    )


def _renormalised(weights: np.ndarray) -> np.ndarray:
    """(r,D) float32 rows of the deform bones, renormalised (they already sum to 1 over all bones)."""
    weights = np.asarray(weights, dtype=np.float64)
    return (weights / weights.sum(axis=1, keepdims=True)).astype(np.float32)


def _as_row_indices(partner_vertices: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Map partner vertex ids to positions in `rows` (-1 where the partner is not a row)."""
    position = np.full(int(max(rows.max(), partner_vertices.max(initial=0))) + 1, -1, dtype=np.int64)
    position[rows] = np.arange(len(rows))
    return np.where(partner_vertices >= 0, position[np.maximum(partner_vertices, 0)], -1)


def _face_subset(faces: np.ndarray, max_rows: int, rng: np.random.Generator):
    """Faces whose vertices fit in `max_rows` rows.

    Returns rows (r,) int64 vertex ids, face_rows (m_s,3) int64 indices into rows, kept (m_s,) face ids.
    """
    order = rng.permutation(len(faces))
    used = np.unique(faces)
    if len(used) <= max_rows:
        keep = np.arange(len(faces))
    else:
        # add faces in random order while their new vertices still fit in the row budget
        seen = np.zeros(int(faces.max()) + 1, dtype=bool)
        kept = []
        count = 0
        for face in order:
            new = int((~seen[faces[face]]).sum())
            if count + new > max_rows:
                continue
            seen[faces[face]] = True
            count += new
            kept.append(face)
        keep = np.sort(np.array(kept, dtype=np.int64))
    rows = np.unique(faces[keep])
    position = np.full(int(faces.max()) + 1, -1, dtype=np.int64)
    position[rows] = np.arange(len(rows))
    return rows.astype(np.int64), position[faces[keep]], keep


def character_files(data_dir: Path, names: list[str] | None = None) -> list[Path]:
    """Character ``.npz`` files in `data_dir` (sorted), optionally only those whose stem is in `names`.

    Raises
    ------
    ValueError
        If `data_dir` does not exist, holds no character file, or a requested name is missing.
    """
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise ValueError(
            f"character cache {data_dir} does not exist; build it with `python -m training.data.build` "
            "and pass it with --data-dir"
        )
    files = sorted(p for p in data_dir.glob("*.npz") if not p.name.endswith(".partial.npz"))
    if not files:
        raise ValueError(f"{data_dir} holds no character .npz files; pass the cache folder with --data-dir")
    if names is None:
        return files
    by_stem = {p.stem: p for p in files}
    missing = sorted(set(names) - set(by_stem))
    if missing:
        raise ValueError(
            f"characters {missing[:5]} (of {len(missing)}) are not in {data_dir}; rebuild the cache"
        )
    return [by_stem[name] for name in names]


def preprocess_all(
    paths: list[Path], options: PreprocessOptions, cache_dir: Path, workers: int = 1, log=print
) -> list[dict]:
    """`preprocess_character` over `paths`, in a pool of `workers` processes (1: in this process).

    Workers start with OMP/MKL/OpenBLAS/numba threads set to 1 so that the pool uses one core each.
    A character that fails is reported through `log` and skipped (its error is in the record list as
    ``{"character", "error"}``); the caller decides whether that is acceptable.
    """
    cache_dir = Path(cache_dir)
    records: list[dict] = []
    started = time.perf_counter()
    if workers <= 1:
        results = (_safe_preprocess(p, options, cache_dir) for p in paths)
        for path, result in zip(paths, results, strict=True):
            records.extend(result)
            log(
                f"preprocess {options.task}: {character_name(path)} -> {len(result)} samples "
                f"({time.perf_counter() - started:.0f} s)"
            )
        return records
    saved = {k: os.environ.get(k) for k in _THREAD_VARIABLES}
    os.environ.update({k: "1" for k in _THREAD_VARIABLES})
    try:
        import multiprocessing

        with ProcessPoolExecutor(
            max_workers=workers, mp_context=multiprocessing.get_context("spawn")
        ) as pool:
            futures = [pool.submit(_safe_preprocess, p, options, cache_dir) for p in paths]
            for path, future in zip(paths, futures, strict=True):
                result = future.result()
                records.extend(result)
                log(
                    f"preprocess {options.task}: {character_name(path)} -> {len(result)} samples "
                    f"({time.perf_counter() - started:.0f} s)"
                )
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return records


_THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS")


def _safe_preprocess(path: Path, options: PreprocessOptions, cache_dir: Path) -> list[dict]:
    try:
        return preprocess_character(path, options, cache_dir)
    except Exception as error:  # one broken character must not lose the whole pool's work
        return [{"character": character_name(path), "error": f"{type(error).__name__}: {error}"}]
