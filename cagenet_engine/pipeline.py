"""The public skinning and segmentation pipelines: mesh (+ skeleton) in, weights or labels out.

Skinning has two methods (`skin_weights(method=...)`). The default, "heat", is bone heat on the mesh
itself, welded and re-oriented so that soups and flipped faces work (`heat.bone_heat_weights`): on the
characters no network was trained on it is closer to the artists' weights than the network (docs/RESULTS.md
"Bone heat on the mesh"). "network", and segmentation, run CageNet end to end on a (wild) mesh given as
one vertex/face array, every part together:

    validate -> unit box -> cage (build_cage) -> MVC binding (CageBinding) -> DiffusionNet operators on
    the cage (CageOperators, cached in `cache_dir`) -> features (HKS; volumetric bone distances and
    bone-relative pair features) -> network on the cage (c, B) or (c, 8) logits -> mesh vertices through
    the mean value coordinates -> softmax over bones (skinning) / argmax (segmentation).

Networks come from checkpoint files (`cagenet_engine/checkpoints/skin` and `seg` by default, see
`cagenet_engine.checkpoint`); when none ships, the call fails with `CheckpointError` saying so, never
running on random weights. A checkpoint whose metadata labels it untrained (`training.untrained`) runs
with an `UntrainedCheckpointWarning`: its output is meaningless except for timing and API tests.
"""

import json
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .cage import build_cage
from .checkpoint import CheckpointError, checkpoint_paths
from .features import DEFAULT_RESOLUTION, volumetric_bone_distance
from .heat import bone_heat_weights
from .humanoid import humanoid_labels
from .mesh import normalise_unit_box, validate_mesh
from .mvc import CageBinding
from .network import (
    SEG_SMOOTHING_TIME,
    FixedSkinNet,
    SegNet,
    SkinNet,
    check_smoothing_time,
    fixed_skin_features,
    load_network,
    segmentation_features,
    skin_features,
    smooth_cage_logits,
)
from .operators import CageOperators
from .rigid import rigid_part_weights
from .skeleton import Skeleton
from .specification import SEGMENT_LABELS
from .weld import weld_for_heat

CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"
DEFAULT_SKIN_CHECKPOINT = CHECKPOINT_DIR / "skin"
DEFAULT_SEG_CHECKPOINT = CHECKPOINT_DIR / "seg"
# Cage face budget when neither the caller nor the checkpoint's training record gives one (the paper's).
DEFAULT_CAGE_FACES = 12000
# What the add-on and batch apply to the raw weights unless told otherwise (the API applies nothing):
# at most 8 bones per vertex, weights below 0.01 cleaned away as a rigger would (Blender's own bone heat
# also drops its weights below a few hundredths). 8, not 4: the artists' own weights use more than 4
# bones on 12% of the test characters' vertices (35% of the Pineapple's), and a cap of 4 costs L1 on
# both held-out sets (validation 0.5735 -> 0.5746, test 0.189 -> 0.200, with Rigid Parts; 6, 8 and no cap
# give 0.5735 on validation); Unreal keeps 8, and Blender's glTF exporter and Unity's importer cut to 4
# themselves where an engine needs it (docs/RESULTS.md "How many bones per vertex").
RIGGING_MAX_INFLUENCES = 8
RIGGING_PRUNE_THRESHOLD = 0.01

# A bone lying entirely outside the mesh's bounding box grown by this much on every side (unit-box units,
# i.e. 10% of the mesh's longest side) cannot take weight and is refused (`bones_outside_mesh` finds such
# bones so a caller can leave them out). When most bones, or the chain the mesh hangs on, lie outside,
# the rig is in another frame or scale than the mesh (unapplied object transforms): refused as such.
BONE_BOX_PADDING = 0.1

# Share of the whole call each stage takes (benchmarks/bench_skin.py: 21K vertices, 52 bones, 6K-vertex
# cage; segmentation's finer 0.005 cage makes its cage stage the larger share); the progress callback
# reports the running sum at the start of every stage.
_SKIN_STAGES = (
    ("validate", 0.01), ("cage", 0.15), ("operators", 0.25), ("features", 0.04), ("network", 0.07),
    ("mapping", 0.46), ("postprocess", 0.02),
)
_HEAT_STAGES = (("validate", 0.02), ("heat", 0.93), ("postprocess", 0.05))
# skin_weights' methods: bone heat on the welded mesh (`heat.bone_heat_weights`), or the network on the cage
SKIN_METHODS = ("heat", "network")
DEFAULT_SKIN_METHOD = "heat"
_ARMATURE_STAGES = (("validate", 0.02), ("heat", 0.90), ("labels", 0.08))
_SEGMENT_STAGES = (
    ("validate", 0.01), ("cage", 0.45), ("operators", 0.20), ("features", 0.01), ("network", 0.03),
    ("mapping", 0.28), ("postprocess", 0.02),
)


class UntrainedCheckpointWarning(UserWarning):
    """The checkpoint's metadata says its weights were never trained: results are not skinning."""


class _Stages:
    """Times the stages of one call and reports their start to the progress callback."""

    def __init__(self, plan, progress: Callable[[str, float], object] | None):
        if progress is not None and not callable(progress):
            raise ValueError(f"progress must be a callable (stage: str, fraction: float), got {progress!r}")
        self.share = dict(plan)
        self.order = [name for name, _ in plan]
        self.progress = progress
        self.seconds: dict[str, float] = {}
        self.done = 0.0
        self._current = None
        self._started = 0.0

    def start(self, stage: str) -> None:
        self._finish_current()
        self._current = stage
        if self.progress is not None:
            self.progress(stage, min(self.done, 1.0))
        self._started = time.perf_counter()

    def _finish_current(self) -> None:
        if self._current is not None:
            self.seconds[self._current] = time.perf_counter() - self._started
            self.done += self.share[self._current]
            self._current = None

    def finish(self) -> None:
        self._finish_current()
        self.seconds["total"] = sum(self.seconds.values())
        if self.progress is not None:
            self.progress("done", 1.0)


def _resolve_checkpoint(checkpoint, default: Path, what: str, trainer: str) -> Path:
    if checkpoint is None:
        npz_path, json_path = checkpoint_paths(default)
        if not (npz_path.is_file() and json_path.is_file()):
            raise CheckpointError(
                f"no trained {what} checkpoint ships with this copy of Cage Skin (looked for {npz_path} and "
                f"{json_path.name}); train one with {trainer} and pass checkpoint='path/to/NAME' (the "
                f"NAME.npz + NAME.json pair), or copy it to {default}.npz/.json"
            )
        return default
    return Path(checkpoint)


def _load(path: Path, allowed: tuple, what: str):
    # float32, the precision the torch twin trains in: half the time of float64 for the same logits to
    # about 1e-6 relative.
    network = load_network(path, dtype=np.float32)
    if not isinstance(network, allowed):
        raise CheckpointError(
            f"checkpoint {path} holds a {network.kind!r} network; {what} needs "
            + " or ".join(repr(cls.kind) for cls in allowed)
        )
    training = network.metadata.get("training") or {}
    if trained_option(network.metadata, "no_cage", False):
        raise CheckpointError(
            f"checkpoint {path} was trained without a cage (training/train_*.py --no-cage: DiffusionNet "
            f"on the mesh itself, the evaluation's baseline); {what} runs networks on cages: pass a "
            "checkpoint trained without --no-cage"
        )
    if isinstance(training, dict) and training.get("untrained"):
        warnings.warn(
            f"checkpoint {path} is labelled untrained: its weights were never fitted, so the {what} "
            "results are meaningless (only shapes and timings are)",
            UntrainedCheckpointWarning,
            stacklevel=3,
        )
    return network


def trained_option(metadata: dict, name: str, fallback):
    """The value of training option `name` that a checkpoint's metadata records, else `fallback`.

    The cage budget and the bone-distance grid change the cages and features a network sees; running it
    with the ones it was trained with keeps inference inside its training distribution.
    """
    training = metadata.get("training") or {}
    hyper = training.get("hyper_parameters") if isinstance(training, dict) else None
    value = hyper.get(name) if isinstance(hyper, dict) else None
    return fallback if value is None else type(fallback)(value)


def trained_cage_faces(checkpoint=None) -> int:
    """The cage face budget `skin_weights` uses by default with this skinning checkpoint.

    Parameters
    ----------
    checkpoint : path, optional
        'NAME' of a NAME.npz + NAME.json skinning checkpoint; default the shipped one. A checkpoint that
        is missing or records no budget gives DEFAULT_CAGE_FACES.
    """
    _, json_path = checkpoint_paths(DEFAULT_SKIN_CHECKPOINT if checkpoint is None else checkpoint)
    try:
        metadata = json.loads(json_path.read_text())
    except (OSError, ValueError):
        return DEFAULT_CAGE_FACES
    return trained_option(metadata, "cage_faces", DEFAULT_CAGE_FACES)


def _check_part_ids(part_ids, n_vertices: int) -> np.ndarray | None:
    if part_ids is None:
        return None
    ids = np.asarray(part_ids)
    if ids.shape != (n_vertices,) or not np.issubdtype(ids.dtype, np.integer) or ids.dtype == np.bool_:
        raise ValueError(
            f"part_ids must be an (n,) = ({n_vertices},) integer array (the part of every vertex, as "
            f"merge_parts returns it), got dtype {ids.dtype} and shape {ids.shape}"
        )
    return ids.astype(np.int64)


def _check_cage_options(cage_faces, eps) -> None:
    if isinstance(cage_faces, bool) or not isinstance(cage_faces, (int, np.integer)) or cage_faces < 100:
        raise ValueError(f"cage_faces must be an int >= 100 (the paper uses 12000), got {cage_faces!r}")
    if isinstance(eps, bool) or not isinstance(eps, (int, float)) or not np.isfinite(eps) or eps <= 0:
        raise ValueError(
            f"eps must be a positive number in unit-box units (the paper uses 0.01), got {eps!r}"
        )


def _segments_outside_box(heads: np.ndarray, tails: np.ndarray, low: np.ndarray, high: np.ndarray):
    """(B,) bool: True where the segment head -> tail has no point inside the box [low, high]."""
    t_enter = np.zeros(len(heads))
    t_leave = np.ones(len(heads))
    direction = tails - heads
    for axis in range(3):
        d = direction[:, axis]
        moving = np.abs(d) > 0
        safe = np.where(moving, d, 1.0)
        t_low = (low[axis] - heads[:, axis]) / safe
        t_high = (high[axis] - heads[:, axis]) / safe
        t_enter = np.where(moving, np.maximum(t_enter, np.minimum(t_low, t_high)), t_enter)
        t_leave = np.where(moving, np.minimum(t_leave, np.maximum(t_low, t_high)), t_leave)
        outside_slab = ~moving & ((heads[:, axis] < low[axis]) | (heads[:, axis] > high[axis]))
        t_leave = np.where(outside_slab, -1.0, t_leave)
    return t_enter > t_leave


def _bones_outside(unit_skeleton: Skeleton, V_unit: np.ndarray) -> np.ndarray:
    """(B,) bool: bones with no point inside the unit-box mesh's bounding box grown by BONE_BOX_PADDING."""
    low = V_unit.min(axis=0) - BONE_BOX_PADDING
    high = V_unit.max(axis=0) + BONE_BOX_PADDING
    return _segments_outside_box(unit_skeleton.heads, unit_skeleton.tails, low, high)


def _listed(skeleton: Skeleton, bones) -> str:
    names = [skeleton.names[b] for b in bones]
    return ", ".join(repr(name) for name in names[:5]) + (" ..." if len(names) > 5 else "")


def _refuse_other_frame(skeleton: Skeleton, outside: np.ndarray) -> None:
    """Raise ValueError when the bones outside the mesh say the skeleton is in another frame than the mesh.

    That is when most bones lie outside, or when a bone outside has a parent and carries bones that lie
    inside (the chain the mesh hangs on leaves the mesh). A few outside bones that are leaves of that
    chain (IK pole targets, controls, props) or roots (a root bone at the origin below the feet) are not.
    """
    inside_below = np.zeros(skeleton.n_bones, dtype=bool)  # some descendant lies inside the box
    for bone in np.argsort(-skeleton.depths(), kind="stable"):
        parent = skeleton.parents[bone]
        if parent >= 0:
            inside_below[parent] |= inside_below[bone] | ~outside[bone]
    on_chain = np.flatnonzero(outside & inside_below & (skeleton.parents >= 0))
    n_outside = int(outside.sum())
    if 2 * n_outside <= skeleton.n_bones and len(on_chain) == 0:
        return
    reason = (
        f", and bones inside the mesh hang from {_listed(skeleton, on_chain)}"
        if 2 * n_outside <= skeleton.n_bones
        else ""
    )
    raise ValueError(
        f"{n_outside} of {skeleton.n_bones} bones lie entirely outside the mesh's bounding box grown by "
        f"{BONE_BOX_PADDING:.0%} of its size ({_listed(skeleton, np.flatnonzero(outside))}){reason}: the "
        "armature and the mesh are not in the same frame. Pass bone heads and tails in the mesh's "
        "coordinates (apply the object transforms), or remove bones that do not belong to this mesh"
    )


def bones_outside_mesh(vertices, skeleton: Skeleton) -> np.ndarray:
    """(B,) bool: the bones that lie entirely outside the mesh's bounding box grown by BONE_BOX_PADDING.

    Such bones cannot take weight; `skin_weights` refuses them, so a caller leaves them out (the add-on
    does, with a warning). IK pole targets, controls and prop helpers are the usual ones.

    Parameters
    ----------
    vertices : (n,3) array-like of float, the mesh (every part) in the skeleton's frame.
    skeleton : Skeleton with B bones.

    Raises
    ------
    ValueError
        The skeleton as a whole is in another frame than the mesh: most bones outside, or a bone outside
        that bones inside hang from (and that is not a root). Bad vertices or a non-Skeleton.
    """
    if not isinstance(skeleton, Skeleton):
        raise ValueError(
            f"skeleton must be a cagenet_engine.Skeleton(names, heads, tails, parents), got "
            f"{type(skeleton).__name__}"
        )
    V_unit, transform = normalise_unit_box(vertices)
    outside = _bones_outside(skeleton.transformed(transform), V_unit)
    _refuse_other_frame(skeleton, outside)
    return outside


def _refuse_bones_far_outside(skeleton: Skeleton, V_unit: np.ndarray) -> None:
    outside = _bones_outside(skeleton, V_unit)
    _refuse_other_frame(skeleton, outside)
    if outside.any():
        raise ValueError(
            f"{int(outside.sum())} of {skeleton.n_bones} bones lie entirely outside the mesh's bounding box "
            f"grown by {BONE_BOX_PADDING:.0%} of its size ({_listed(skeleton, np.flatnonzero(outside))}): "
            "they cannot take weight (IK pole targets, controls and helpers often lie outside the mesh); "
            "leave them out of the skeleton (`bones_outside_mesh` finds them)"
        )


def _prepare(vertices, faces, part_ids, cage_faces, eps, stages: _Stages):
    stages.start("validate")
    V, F = validate_mesh(vertices, faces, name="mesh")
    ids = _check_part_ids(part_ids, len(V))
    _check_cage_options(DEFAULT_CAGE_FACES if cage_faces is None else cage_faces, eps)
    V_unit, transform = normalise_unit_box(V)
    return V_unit, F, ids, transform


def _build_cage_and_operators(V_unit, F, cage_faces, eps, k, cache_dir, stages: _Stages):
    stages.start("cage")
    cage = build_cage(V_unit, F, eps=eps, target_faces=int(cage_faces), max_faces=2 * int(cage_faces))
    stages.start("operators")
    operators = CageOperators.compute(cage.vertices, cage.faces, k=k, cache_dir=cache_dir)
    return cage, operators


def _cage_info(cage, operators, ids) -> dict:
    return {
        "cage": {
            "vertices": int(len(cage.vertices)),
            "faces": int(len(cage.faces)),
            "eps": float(cage.eps),
            "encloses": bool(cage.encloses),
            "min_winding": float(cage.min_winding),
        },
        "operators_cache_hit": bool(operators.cache_hit),
        "n_parts": None if ids is None else int(len(np.unique(ids))),
    }


def _map_to_mesh(V_unit: np.ndarray, cage, cage_logits: np.ndarray) -> np.ndarray:
    """(c,L) cage values -> (n,L) float64 mesh values through the mean value coordinates.

    Coordinates are computed once per distinct position: meshes split at UV seams and triangle soups
    repeat positions (a soup three to six times), and equal positions have equal coordinates.
    """
    unique, inverse = np.unique(V_unit, axis=0, return_inverse=True)
    values = CageBinding(unique, cage.vertices, cage.faces).to_mesh(cage_logits)
    return values[inverse.reshape(-1)]


def softmax_rows(logits: np.ndarray) -> np.ndarray:
    """(n,B) float -> (n,B) float64 softmax of every row (stable: the row maximum is subtracted first)."""
    shifted = np.asarray(logits, dtype=np.float64) - np.max(logits, axis=1, keepdims=True)
    np.exp(shifted, out=shifted)
    shifted /= shifted.sum(axis=1, keepdims=True)
    return shifted


def _check_limit_options(max_influences, prune_threshold) -> None:
    integer = isinstance(max_influences, (int, np.integer)) and not isinstance(max_influences, bool)
    if max_influences is not None and not (integer and max_influences >= 1):
        raise ValueError(f"max_influences must be an int >= 1 or None, got {max_influences!r}")
    if isinstance(prune_threshold, bool) or not isinstance(prune_threshold, (int, float)) or not (
        0.0 <= prune_threshold < 1.0
    ):
        raise ValueError(f"prune_threshold must be a number in [0, 1), got {prune_threshold!r}")


def limit_influences(
    weights, *, max_influences: int | None = None, prune_threshold: float = 0.0
) -> np.ndarray:
    """(n,B) non-negative rows -> (n,B) float64 rows summing to 1 with few, not-too-small influences.

    Parameters
    ----------
    weights : (n,B) float, rows >= 0 with a positive sum.
    max_influences : int >= 1, optional
        Keep only the largest `max_influences` weights of every row (ties: the lower bone index wins),
        then renormalise. 4 is what most game engines take.
    prune_threshold : float in [0, 1)
        After the cap, zero the weights below this, then renormalise. A row never ends up empty: if all
        its weights are below the threshold, its largest one is kept.

    Returns
    -------
    (n,B) float64, rows >= 0 summing to 1.
    """
    _check_limit_options(max_influences, prune_threshold)
    W = np.array(weights, dtype=np.float64)
    if W.ndim != 2 or W.shape[1] == 0:
        raise ValueError(f"weights must have shape (n, B) with B >= 1, got {W.shape}")
    if not np.isfinite(W).all() or (W < 0).any() or (W.sum(axis=1) <= 0).any():
        raise ValueError("weights must be finite and >= 0 with a positive sum in every row")
    if max_influences is not None and max_influences < W.shape[1]:
        # Stable sort of the negated weights: equal weights keep bone order, so ties go to lower index.
        ranked = np.argsort(-W, axis=1, kind="stable")
        np.put_along_axis(W, ranked[:, max_influences:], 0.0, axis=1)
    W /= W.sum(axis=1, keepdims=True)
    if prune_threshold > 0.0:
        largest = W.argmax(axis=1)
        keep = W >= prune_threshold
        keep[np.arange(len(W)), largest] = True
        W *= keep
        W /= W.sum(axis=1, keepdims=True)
    return W


def skin_weights(
    vertices,
    faces,
    skeleton: Skeleton,
    *,
    part_ids=None,
    cage_faces: int | None = None,
    eps: float = 0.01,
    max_influences: int | None = None,
    prune_threshold: float = 0.0,
    progress: Callable[[str, float], object] | None = None,
    cache_dir=None,
    checkpoint=None,
    distance_resolution: int | None = None,
    rigid_parts: bool = False,
    method: str = DEFAULT_SKIN_METHOD,
    return_info: bool = False,
):
    """(n,B) float32 skinning weights of every mesh vertex to every bone, rows >= 0 summing to 1.

    Parameters
    ----------
    vertices : (n,3) array-like of float
        All parts of the character together, in one frame (see `mesh.merge_parts`).
    faces : (m,3) array-like of int
        Triangles; wild input (soups, flipped faces, internal and overlapping parts) is fine.
    skeleton : Skeleton with B bones, in the same frame as `vertices`.
    part_ids : (n,) array-like of int, optional
        The part of every vertex; all parts go into one cage. Validated and counted in the info.
    cage_faces : int, optional
        Face budget of the cage (paper: 12000); up to twice as many are tried when the cage does not
        enclose the mesh. Default: the budget the checkpoint was trained with (`trained_option`), else
        DEFAULT_CAGE_FACES.
    eps : float
        Cage offset in unit-box units (paper: 0.01).
    max_influences : int, optional
        Keep the largest this-many weights per vertex and renormalise (see `limit_influences`).
    prune_threshold : float
        Zero weights below this after the cap and renormalise; a row is never left empty.
    progress : callable(stage: str, fraction: float), optional
        Called at the start of each stage ("validate", "cage", "operators", "features", "network",
        "mapping", "postprocess") with the fraction of the work done so far, and with ("done", 1.0) at
        the end. An exception raised in it propagates out of this call: that is how to cancel.
    cache_dir : path, optional
        Directory for the cage operators' cache (a repeated call on the same mesh reuses them).
    checkpoint : path, optional
        'NAME' of a NAME.npz + NAME.json checkpoint of kind "skin" (any skeleton) or "skin_fixed" (the
        paper's net, bones matched by name). Default: the shipped `checkpoints/skin`.
    distance_resolution : int, optional
        Voxels along the cage's longest side for the volumetric bone distances. Default: the one the
        checkpoint was trained with, else features.DEFAULT_RESOLUTION.
    rigid_parts : bool
        Every separate piece whose weight is mostly on one bone follows that bone alone (a sword, a
        helmet, a robot's plate; see `rigid.rigid_part_weights`), before the cap and the pruning.
    method : str
        One of SKIN_METHODS. "heat" (the default): bone heat on the mesh, welded and re-oriented so that
        soups and flipped faces work (`heat.bone_heat_weights`); it needs no cage and no checkpoint, and
        the cage options, `checkpoint` and `distance_resolution` are not used. "network": the trained
        network on the cage (CageNet), carried to the mesh by mean value coordinates. On the validation
        characters heat is the closer to the artists' weights (docs/RESULTS.md "Bone heat on the mesh").
    return_info : bool
        Also return a dict: per-stage seconds under "seconds", the method, cage facts and cache hit
        (network), weld facts (heat), part count, and with `rigid_parts` the number of pieces and of rigid
        pieces ("pieces", "rigid_pieces").

    Returns
    -------
    weights : (n,B) float32, or (weights, info) when `return_info`.

    Raises
    ------
    ValueError
        Bad mesh, bad options, a skeleton that is not a Skeleton, bones entirely outside the mesh's
        padded bounding box (see BONE_BOX_PADDING), or a skin_fixed checkpoint whose bones differ.
    CheckpointError
        No checkpoint shipped and none given, or one that does not match this code.
    """
    if method not in SKIN_METHODS:
        raise ValueError(f"method must be one of {SKIN_METHODS}, got {method!r}")
    stages = _Stages(_HEAT_STAGES if method == "heat" else _SKIN_STAGES, progress)
    if not isinstance(skeleton, Skeleton):
        raise ValueError(
            f"skeleton must be a cagenet_engine.Skeleton(names, heads, tails, parents), got "
            f"{type(skeleton).__name__}"
        )
    V_unit, F, ids, transform = _prepare(vertices, faces, part_ids, cage_faces, eps, stages)
    _check_limit_options(max_influences, prune_threshold)
    if not isinstance(rigid_parts, (bool, np.bool_)):
        raise ValueError(f"rigid_parts must be True or False, got {rigid_parts!r}")
    unit_skeleton = skeleton.transformed(transform)
    _refuse_bones_far_outside(unit_skeleton, V_unit)
    weld = None
    if method == "heat":
        stages.start("heat")
        weld = weld_for_heat(V_unit, F, part_ids=ids)
        weights, method_info = bone_heat_weights(
            V_unit, F, unit_skeleton, part_ids=ids, weld=weld, return_info=True
        )
        method_info = {"heat": method_info, "n_parts": None if ids is None else int(len(np.unique(ids)))}
    else:
        weights, method_info = _network_weights(
            V_unit, F, ids, unit_skeleton, skeleton, cage_faces, eps, cache_dir, checkpoint,
            distance_resolution, stages,
        )
    stages.start("postprocess")
    rigid_info = {}
    if rigid_parts:
        # a drifted soup's pieces come from the weld bone heat made (Rigid Parts would make it again)
        weights, pieces = rigid_part_weights(V_unit, F, weights, part_ids=ids, weld=weld, return_pieces=True)
        rigid_info = {"pieces": int(pieces["rigid"].size), "rigid_pieces": int(pieces["rigid"].sum())}
    weights = limit_influences(
        weights, max_influences=max_influences, prune_threshold=prune_threshold
    ).astype(np.float32)
    stages.finish()
    if not return_info:
        return weights
    info = {"seconds": stages.seconds, "method": method, **method_info, **rigid_info}
    return weights, info


def _network_weights(
    V_unit, F, ids, unit_skeleton, skeleton, cage_faces, eps, cache_dir, checkpoint, distance_resolution,
    stages,
):
    """skin_weights' "network" method up to the mesh softmax: ((n,B) float64 weights, info)."""
    path = _resolve_checkpoint(checkpoint, DEFAULT_SKIN_CHECKPOINT, "skinning", "training/train_skin.py")
    network = _load(path, (SkinNet, FixedSkinNet), "skin_weights")
    order = _fixed_bone_order(network, skeleton) if isinstance(network, FixedSkinNet) else None
    if cage_faces is None:
        cage_faces = trained_option(network.metadata, "cage_faces", DEFAULT_CAGE_FACES)
    if distance_resolution is None:
        distance_resolution = trained_option(network.metadata, "bone_distance_resolution", DEFAULT_RESOLUTION)

    cage, operators = _build_cage_and_operators(V_unit, F, cage_faces, eps, network.k, cache_dir, stages)
    stages.start("features")
    distance = volumetric_bone_distance(
        cage.vertices, cage.faces, unit_skeleton, resolution=distance_resolution
    )
    if order is None:
        vertex_features, pair_features = skin_features(operators, cage.vertices, unit_skeleton, distance)
    else:
        inputs = fixed_skin_features(operators, cage.vertices, distance[:, order])
    stages.start("network")
    if order is None:
        cage_logits = network(operators, vertex_features, pair_features)
    else:
        fixed_logits = network(operators, inputs)  # columns in the checkpoint's bone order
        cage_logits = np.empty_like(fixed_logits)
        cage_logits[:, order] = fixed_logits
    stages.start("mapping")
    mesh_logits = _map_to_mesh(V_unit, cage, cage_logits)
    info = {"checkpoint": str(path), **_cage_info(cage, operators, ids)}
    scale = network.heat_prior_scale if isinstance(network, SkinNet) else None
    if scale is not None:  # the net corrects bone heat: its logits add to the log of heat's weights
        heat, info["heat"] = bone_heat_weights(V_unit, F, unit_skeleton, part_ids=ids, return_info=True)
        mesh_logits += scale * np.log(heat.astype(np.float64) + network.heat_prior_floor)
    return softmax_rows(mesh_logits), info


def _fixed_bone_order(network: FixedSkinNet, skeleton: Skeleton) -> np.ndarray:
    """(B,) int64: for each fixed-net output, the index of the skeleton bone of the same name."""
    expected = network.bone_names
    missing = sorted(set(expected) - set(skeleton.names))
    extra = sorted(set(skeleton.names) - set(expected))
    if missing or extra:
        raise ValueError(
            f"this skin_fixed checkpoint was trained on one skeleton of {len(expected)} bones; the given "
            f"skeleton lacks {missing[:5]} and has extra {extra[:5]}. Use a 'skin' (any-skeleton) checkpoint"
        )
    position = {name: index for index, name in enumerate(skeleton.names)}
    return np.array([position[name] for name in expected], dtype=np.int64)


def face_labels(faces, vertex_logits) -> np.ndarray:
    """(m,) int64 label of every face: argmax of its three vertices' logits averaged (CageNet's rule).

    Parameters
    ----------
    faces : (m,3) int array into the rows of `vertex_logits`.
    vertex_logits : (n,L) float, per-vertex logits (info["vertex_logits"] of `segment`).
    """
    logits = np.asarray(vertex_logits, dtype=np.float64)
    F = np.asarray(faces)
    if logits.ndim != 2 or F.ndim != 2 or F.shape[1] != 3 or not np.issubdtype(F.dtype, np.integer):
        raise ValueError(
            f"faces must be (m,3) int and vertex_logits (n,L) float, got faces {F.shape} {F.dtype} and "
            f"vertex_logits {logits.shape}"
        )
    if F.size and (F.min() < 0 or F.max() >= len(logits)):
        raise ValueError(f"faces index vertices outside [0, {len(logits) - 1}] of vertex_logits")
    return logits[F].mean(axis=1).argmax(axis=1).astype(np.int64)


def segment(
    vertices,
    faces,
    *,
    skeleton: Skeleton | None = None,
    part_ids=None,
    cage_faces: int | None = None,
    eps: float = 0.005,
    progress: Callable[[str, float], object] | None = None,
    cache_dir=None,
    checkpoint=None,
    smoothing: float = SEG_SMOOTHING_TIME,
    return_info: bool = False,
):
    """(n,) int64 part label of every mesh vertex, an index into SEGMENT_LABELS.

    Parameters
    ----------
    vertices, faces, part_ids, cage_faces, progress, cache_dir, return_info : as in `skin_weights`.
        A checkpoint with positions among its inputs (seg input "xyz_hks") takes +Z of `vertices` as
        up: pass world space with the character standing along +Z (Blender's convention).
    skeleton : Skeleton, optional
        The character's armature, in the frame of `vertices` (+Z up). When given and humanoid, the
        labels come from it and no network runs: every vertex takes the label of the bone that dominates
        its bone heat weights (`skin_weights`' default, Rigid Parts on), and every bone its label by its
        place in the skeleton (`humanoid_labels`: sides, limb chains, levels, head). A skeleton that is
        not humanoid (no two arms, two legs and a head above them) falls back on the network, and
        info["armature"] says why.
    eps : float
        Cage offset in unit-box units; the paper tests segmentation at 0.005.
    checkpoint : path, optional
        'NAME' of a "seg" checkpoint; default the shipped `checkpoints/seg`.
    smoothing : float
        Diffusion time by which the network's cage logits are smoothed before they are mapped to the mesh
        (`network.smooth_cage_logits`; 0 maps them as the network gives them). Not used with a skeleton.

    Returns
    -------
    labels : (n,) int64 in [0, len(SEGMENT_LABELS)), or (labels, info) when `return_info`; info has
    "method" ("armature" or "network"), per-stage "seconds" and "vertex_logits" (n, 8) float32 (pass
    them to `face_labels` for per-face labels; one-hot labels from the armature), cage facts from the
    network, and "armature" (the reason a skeleton given was not used) when it fell back.
    """
    armature_reason = None
    smoothing = check_smoothing_time(smoothing)
    if skeleton is not None:
        labels, info = _armature_segment(vertices, faces, skeleton, part_ids, progress)
        if labels is not None:
            return (labels, info) if return_info else labels
        armature_reason = info["armature"]
    stages = _Stages(_SEGMENT_STAGES, progress)
    V_unit, F, ids, _ = _prepare(vertices, faces, part_ids, cage_faces, eps, stages)
    path = _resolve_checkpoint(checkpoint, DEFAULT_SEG_CHECKPOINT, "segmentation", "training/train_seg.py")
    network = _load(path, (SegNet,), "segment")
    n_classes = int(network.architecture["trunk"]["out_features"])
    if n_classes != len(SEGMENT_LABELS):
        raise CheckpointError(
            f"checkpoint {path} predicts {n_classes} classes; segment needs {len(SEGMENT_LABELS)} "
            f"({', '.join(SEGMENT_LABELS)})"
        )
    if cage_faces is None:
        cage_faces = trained_option(network.metadata, "cage_faces", DEFAULT_CAGE_FACES)
    cage, operators = _build_cage_and_operators(V_unit, F, cage_faces, eps, network.k, cache_dir, stages)
    stages.start("features")
    # "xyz_hks" nets read the cage in the upright frame: up is +Z of the vertices given (world space)
    features = segmentation_features(operators, cage.vertices, seg_input=network.seg_input)
    stages.start("network")
    cage_logits = smooth_cage_logits(operators, network(operators, features), smoothing)
    stages.start("mapping")
    mesh_logits = _map_to_mesh(V_unit, cage, cage_logits)
    stages.start("postprocess")
    labels = mesh_logits.argmax(axis=1).astype(np.int64)
    stages.finish()
    if not return_info:
        return labels
    info = {
        "seconds": stages.seconds,
        "checkpoint": str(path),
        "method": "network",
        "vertex_logits": mesh_logits.astype(np.float32),
        **_cage_info(cage, operators, ids),
    }
    if armature_reason is not None:
        info["armature"] = armature_reason
    return labels, info


def _armature_segment(vertices, faces, skeleton, part_ids, progress):
    """(labels, info) from a humanoid skeleton (see `segment`), or (None, {"armature": reason})."""
    stages = _Stages(_ARMATURE_STAGES, progress)
    stages.start("validate")
    V, F = validate_mesh(vertices, faces, name="mesh")
    ids = _check_part_ids(part_ids, len(V))
    if not isinstance(skeleton, Skeleton):
        raise ValueError(
            f"skeleton must be a cagenet_engine.Skeleton(names, heads, tails, parents) or None, got "
            f"{type(skeleton).__name__}"
        )
    stages.start("heat")
    # Rigid Parts on, every vertex counting as body when telling legs from arms: on the 15 validation
    # humanoids 81.5% of faces right, against 80.5% with rigid pieces left out of the body, 81.5% without
    # Rigid Parts (the same on flipped soups); 82.1% since a small piece needs a share of 0.4 to be rigid
    weld = weld_for_heat(V, F, part_ids=ids)
    weights = bone_heat_weights(V, F, skeleton, part_ids=ids, weld=weld)
    weights = rigid_part_weights(V, F, weights, part_ids=ids, weld=weld)
    stages.start("labels")
    labelled = humanoid_labels(skeleton.names, skeleton.heads, skeleton.parents, V, weights)
    if not labelled.humanoid:
        return None, {"armature": f"the armature is not humanoid: {labelled.reason}"}
    labels = labelled.vertex_labels.astype(np.int64)
    stages.finish()
    one_hot = np.zeros((len(V), len(SEGMENT_LABELS)), np.float32)
    one_hot[np.arange(len(V)), labels] = 1.0
    info = {"method": "armature", "seconds": stages.seconds, "vertex_logits": one_hot,
            "bone_labels": labelled.bone_labels, "n_parts": None if ids is None else int(len(np.unique(ids)))}
    return labels, info
