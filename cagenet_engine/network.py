"""DiffusionNet on the cage, numpy inference: segmentation and any-skeleton skinning networks.

One specification (`cagenet_engine.specification`: kinds, feature names, architectures), implemented
twice: here in numpy (inference, no torch) and in `training/model.py` in torch (training). Both use the
parameter names and shapes of `specification.parameter_shapes`, which are the torch
`state_dict` names, so one checkpoint (`cagenet_engine.checkpoint`) loads into either.

The DiffusionNet trunk (Sharp et al. 2022), on per-vertex features x (c, C_in):

    x = x @ first_lin.weight.T + first_lin.bias                                   (c, W)
    for each of the n_blocks blocks (parameters blocks.{i}.*), with x_in = x:
        diffused = evecs @ (exp(-evals[:,None] * t[None,:]) * (evecs.T @ (mass[:,None] * x_in)))
            t = max(diffusion.diffusion_time, 1e-8), one learned time per channel  (c, W)
        gx, gy = grad_x @ diffused, grad_y @ diffused                               (c, W) each
        bx = gx @ A_re.T - gy @ A_im.T,  by = gy @ A_re.T + gx @ A_im.T   (complex-linear map A)
        gradient = tanh(gx * bx + gy * by)       (Re of conj(g) * A g: rotation-invariant)  (c, W)
        x = mlp(concat(x_in, diffused, gradient)) + x_in                             (c, W)
            mlp: Linear(3W, h1), ReLU, [dropout], Linear(h1, h2), ReLU, [dropout], Linear(h2, W)
    out = x @ last_lin.weight.T + last_lin.bias                                     (c, C_out)

Models (`kind` in the checkpoint metadata):
- "seg": trunk(HKS (c,16)) -> (c, 8) logits over SEGMENT_LABELS; width 64. With the "xyz_hks" input
  (metadata["input"]["vertex_features"] starts with UPRIGHT_FEATURE_NAMES) the trunk takes (c, 3 + 16):
  the cage in the upright frame (`upright_positions`), then HKS.
- "skin": skeleton-agnostic. trunk(vertex features (c, 22), see VERTEX_FEATURE_NAMES) -> embedding
  (c, E); then a head MLP shared by all (cage vertex, bone) pairs scores
  concat(embedding[i], pair_features[i, b]) (PAIR_FEATURE_NAMES) -> one logit: (c, B) logits for any B.
  With head["distance_prior"] (the default; checkpoints without the key have none) the logit is
  head(...) - exp(distance_log_scale) * distance[i, b], one learned scalar initialised to log(1/0.003):
  a sharp softmax of the volumetric distance that the head corrects. With head["heat_prior"] the
  pipeline adds exp(heat_log_scale) * log(heat + head["heat_floor"]) to the logits once they are mapped
  to the mesh, heat being the mesh's bone heat weights (`SkinNet.heat_prior_scale`, `heat_prior_floor`):
  the net corrects heat.
  The softmax over bones is taken by the pipeline after mapping logits to mesh vertices. Width 128.
- "skin_fixed": the paper's fixed-skeleton net: trunk(concat(unit-sphere positions (c,3), volumetric
  bone distances (c, B_fixed))) -> (c, B_fixed) logits, for reproduction on one skeleton.

Inputs are built by `segmentation_features`, `skin_features` and `fixed_skin_features`, shared by
training and inference. Numpy forward passes compute in float64 unless `dtype` says otherwise.
"""

from __future__ import annotations

import math

import numpy as np

from .checkpoint import load_checkpoint
from .operators import HKS_TIMES, CageOperators, heat_kernel_signature, perpendicular_axes
from .skeleton import Skeleton
from .specification import (
    DISTANCE_PRIOR_FEATURE,
    HEAT_PRIOR_FLOOR,
    MIN_DIFFUSION_TIME,
    CheckpointError,
    seg_input_names,
    seg_input_of,
)

_DISTANCE_FLOOR = 0.01
_HEAD_CHUNK_FLOATS = 2_000_000  # (c, bones per chunk, hidden) floats held at once by the skin head


# ----------------------------------------------------------------------------------------------------
# Input features (shared by training and inference)


def upright_positions(cage_vertices, mass) -> np.ndarray:
    """(c,3) float cage vertices, (c,) float vertex areas -> (c,3) float64 positions in the upright frame.

    The frame the seg net's "xyz_hks" input sees, the same whatever translation, uniform scale and
    rotation about +Z the input had (characters stand along +Z, as in Blender's world space):

        h = max z - min z                        (the cage's height)
        upright_z = (z - (max z + min z) / 2) / h       in [-0.5, 0.5]: the feet at -0.5, the top at 0.5
        upright_x, upright_y = (x - x_c) / h, (y - y_c) / h

    with (x_c, y_c) the area-weighted mean of the cage's x and y (`mass`, e.g. `CageOperators.mass`:
    only its proportions matter). A rotation of the input about +Z rotates (upright_x, upright_y) by
    the same angle, which is what the training's rotation augmentation draws.

    Raises ValueError when the shapes disagree, the areas are not positive, or the cage is flat along z.
    """
    vertices = np.asarray(cage_vertices, dtype=np.float64)
    mass = np.asarray(mass, dtype=np.float64)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or mass.shape != (len(vertices),):
        raise ValueError(
            f"cage_vertices (c,3) and mass (c,): got shapes {vertices.shape} and {mass.shape}"
        )
    if not (np.all(np.isfinite(vertices)) and np.all(mass >= 0) and mass.sum() > 0):
        raise ValueError("cage_vertices must be finite and mass non-negative with a positive sum")
    low, high = vertices[:, 2].min(), vertices[:, 2].max()
    height = high - low
    if not height > 1e-9 * max(1.0, float(np.abs(vertices).max())):
        raise ValueError(
            "cage_vertices: the cage is flat along z; segmentation with positions needs a character "
            "standing along +Z (Blender's up axis)"
        )
    centre = np.array([*(mass @ vertices[:, :2]) / mass.sum(), 0.5 * (low + high)])
    return (vertices - centre) / height


def aligned_positions(cage_vertices, mass) -> np.ndarray:
    """(c,3) float cage vertices, (c,) float vertex areas -> (c,3) float64 `upright_positions` turned about
    +Z so that the area-weighted spread of (x, y) is widest along x (its principal axis), each horizontal
    axis's sign chosen so that the area-weighted third moment along it is >= 0.

    The same whatever rotation about +Z the input had, except that a character symmetric along an axis
    (left and right of a humanoid) has no preferred sign there, and one as wide as it is deep no preferred
    axis: training draws both signs (`training.tasks.seg`); the labels have no left and right.
    """
    upright = upright_positions(cage_vertices, mass)
    weights = np.asarray(mass, dtype=np.float64) / float(np.sum(mass))
    horizontal = upright[:, :2]
    covariance = (horizontal * weights[:, None]).T @ horizontal
    _, axes = np.linalg.eigh(covariance)  # ascending eigenvalues: the widest axis last
    turned = horizontal @ axes[:, ::-1]
    signs = np.where(weights @ turned**3 < 0, -1.0, 1.0)
    return np.concatenate([turned * signs, upright[:, 2:]], axis=1)


def segmentation_features(
    operators: CageOperators, cage_vertices=None, *, seg_input: str = "hks"
) -> np.ndarray:
    """The seg net's input, in the order of `specification.SEG_INPUTS[seg_input]`.

    Parameters
    ----------
    operators : CageOperators of the cage
    cage_vertices : (c,3) float, the cage in any frame that differs from world space (z up) by a
        translation and a uniform scale (the unit box, the world); needed by "xyz_hks" only
    seg_input : "hks", "xyz_hks" or "xyz_aligned_hks" (`specification.SEG_INPUTS`)

    Returns
    -------
    (c,16) float64 HKS at HKS_TIMES, or (c,19) float64 `upright_positions` (`aligned_positions` for
    "xyz_aligned_hks") then HKS.
    """
    seg_input_names(seg_input)  # validates the name
    hks = heat_kernel_signature(operators.evals, operators.evecs, HKS_TIMES)
    if seg_input == "hks":
        return hks
    if cage_vertices is None:
        raise ValueError(f"cage_vertices: seg input {seg_input!r} needs the cage's vertices (c,3)")
    vertices = np.asarray(cage_vertices, dtype=np.float64)
    if vertices.shape != (operators.n_vertices, 3):
        raise ValueError(
            f"cage_vertices: expected shape ({operators.n_vertices}, 3) to match the operators, "
            f"got {vertices.shape}"
        )
    positions = aligned_positions if seg_input == "xyz_aligned_hks" else upright_positions
    return np.concatenate([positions(vertices, operators.mass), hks], axis=1)


def bone_frames(skeleton: Skeleton) -> np.ndarray:
    """Skeleton -> (B,3,3) float64 rows (x, y, z) of an orthonormal right-handed frame per bone.

    y runs along the bone (head -> tail, Blender's convention). Bones carry no roll here, so x is the
    world x axis projected off y (the world z axis when the bone is within ~25 degrees of world x) and
    z = x cross y. Mirror-symmetric bones (across the yz plane) get mirror-symmetric frames.
    """
    y_axis = skeleton.tails - skeleton.heads
    y_axis = y_axis / np.linalg.norm(y_axis, axis=1, keepdims=True)
    x_axis = perpendicular_axes(y_axis, fallback=(0.0, 0.0, 1.0))
    z_axis = np.cross(x_axis, y_axis)
    return np.stack([x_axis, y_axis, z_axis], axis=1)


def _check_bone_distance(bone_distance, c, n_bones):
    distance = np.asarray(bone_distance, dtype=np.float64)
    if distance.shape != (c, n_bones):
        raise ValueError(
            f"bone_distance: expected shape (c, B) = ({c}, {n_bones}) (features.volumetric_bone_distance), "
            f"got {distance.shape}"
        )
    if not np.all(np.isfinite(distance)) or distance.min() < 0:
        raise ValueError("bone_distance: must be finite and >= 0 (as volumetric_bone_distance returns)")
    return distance


def skin_features(operators: CageOperators, cage_vertices, skeleton: Skeleton, bone_distance):
    """Inputs of the skeleton-agnostic skinning net.

    Parameters
    ----------
    operators : CageOperators of the cage (its unit-sphere frame is used for positions and lengths)
    cage_vertices : (c,3) float, the cage in the input frame (the frame of `skeleton`)
    skeleton : Skeleton with B bones, in the input frame
    bone_distance : (c,B) float, `features.volumetric_bone_distance` of the cage and skeleton

    Returns
    -------
    vertex_features : (c, 22) float64, columns VERTEX_FEATURE_NAMES
    pair_features : (c, B, 14) float64, last axis PAIR_FEATURE_NAMES
    """
    if not isinstance(skeleton, Skeleton):
        raise ValueError(f"skeleton: expected a cagenet_engine.Skeleton, got {type(skeleton).__name__}")
    c, n_bones = operators.n_vertices, skeleton.n_bones
    unit = operators.normalise(cage_vertices)
    if unit.shape != (c, 3):
        raise ValueError(f"cage_vertices: expected shape ({c}, 3) to match the operators, got {unit.shape}")
    distance = _check_bone_distance(bone_distance, c, n_bones)
    hks = segmentation_features(operators)
    vertex_features = np.concatenate(
        [unit, hks, distance.min(axis=1, keepdims=True), distance.mean(axis=1, keepdims=True),
         distance.std(axis=1, keepdims=True)],
        axis=1,
    )

    heads, tails = operators.normalise(skeleton.heads), operators.normalise(skeleton.tails)
    unit_skeleton = Skeleton(skeleton.names, heads, tails, skeleton.parents)
    closest, _ = unit_skeleton.closest_points(unit)  # (c,B,3)
    frames = bone_frames(unit_skeleton)  # (B,3,3)
    offset = np.einsum("cbd,bkd->cbk", closest - unit[:, None, :], frames)
    axis = tails - heads
    lengths = np.linalg.norm(axis, axis=1)
    along = np.einsum("cbd,bd->cb", unit[:, None, :] - heads[None], axis) / lengths**2
    from_head = unit[:, None, :] - heads[None]
    radial_sq = np.einsum("cbd,cbd->cb", from_head, from_head) - (along * lengths) ** 2
    minimum = distance.min(axis=1, keepdims=True)
    rank = np.empty((c, n_bones), dtype=np.float64)
    rank[np.arange(c)[:, None], np.argsort(distance, axis=1, kind="stable")] = np.arange(n_bones)
    depths = skeleton.depths().astype(np.float64)
    has_children = np.zeros(n_bones, dtype=bool)
    has_children[skeleton.parents[skeleton.parents >= 0]] = True
    per_bone = np.stack(
        [lengths, depths / max(depths.max(), 1.0), (~has_children).astype(np.float64),
         (skeleton.parents < 0).astype(np.float64)],
        axis=1,
    )
    pair_features = np.concatenate(
        [
            np.stack(
                [distance, distance - minimum,
                 np.log((distance + _DISTANCE_FLOOR) / (minimum + _DISTANCE_FLOOR)),
                 1.0 / (1.0 + rank), np.linalg.norm(closest - unit[:, None, :], axis=2)],
                axis=2,
            ),
            offset,
            np.stack([np.clip(along, -1.0, 2.0), np.sqrt(np.maximum(radial_sq, 0.0))], axis=2),
            np.broadcast_to(per_bone[None], (c, n_bones, per_bone.shape[1])),
        ],
        axis=2,
    )
    return vertex_features, pair_features


def fixed_skin_features(operators: CageOperators, cage_vertices, bone_distance) -> np.ndarray:
    """(c,3) input-frame cage, (c,B_fixed) volumetric distances -> (c, 3 + B_fixed) float64 (the paper's)."""
    unit = operators.normalise(cage_vertices)
    if unit.shape != (operators.n_vertices, 3):
        raise ValueError(f"cage_vertices: expected shape ({operators.n_vertices}, 3), got {unit.shape}")
    distance = np.asarray(bone_distance, dtype=np.float64)
    if distance.ndim != 2 or distance.shape[0] != operators.n_vertices:
        raise ValueError(
            f"bone_distance: expected shape ({operators.n_vertices}, B_fixed), got {distance.shape}"
        )
    return np.concatenate([unit, _check_bone_distance(distance, *distance.shape)], axis=1)


# ----------------------------------------------------------------------------------------------------
# Numpy forward


def _linear(x, params, name):
    return x @ params[f"{name}.weight"].T + params[f"{name}.bias"]


def _mlp(x, params, prefix, n_layers):
    for layer in range(n_layers):
        x = _linear(x, params, f"{prefix}.layers.{layer}")
        if layer < n_layers - 1:
            x = np.maximum(x, 0.0)
    return x


class DiffusionNet:
    """Numpy DiffusionNet trunk (module docstring) from a dict of arrays named `{prefix}.*`.

    Parameters
    ----------
    params : dict name -> array, as `parameter_shapes` lists them (already cast to one float dtype)
    trunk : dict, metadata["architecture"]["trunk"]
    """

    def __init__(self, params: dict, trunk: dict, prefix: str = "trunk"):
        start = len(prefix) + 1
        self.params = {name[start:]: value for name, value in params.items() if name.startswith(prefix + ".")}
        self.n_blocks = int(trunk["n_blocks"])
        self.n_mlp_layers = len(trunk["mlp_hidden"]) + 1
        self.in_features = int(trunk["in_features"])

    def __call__(self, operators: CageOperators, features: np.ndarray) -> np.ndarray:
        """CageOperators, (c, C_in) -> (c, C_out) in the parameters' dtype."""
        p = self.params
        dtype = p["first_lin.weight"].dtype
        c = operators.n_vertices
        if features.shape != (c, self.in_features):
            raise ValueError(f"features: expected shape ({c}, {self.in_features}), got {features.shape}")
        mass = operators.mass.astype(dtype)
        evals, evecs = operators.evals.astype(dtype), operators.evecs.astype(dtype)
        grad_x, grad_y = operators.grad_x.astype(dtype), operators.grad_y.astype(dtype)
        x = _linear(features.astype(dtype), p, "first_lin")
        for block in range(self.n_blocks):
            b = f"blocks.{block}"
            time = np.maximum(p[f"{b}.diffusion.diffusion_time"], MIN_DIFFUSION_TIME)
            spectral = evecs.T @ (mass[:, None] * x)
            diffused = evecs @ (np.exp(-evals[:, None] * time[None, :]) * spectral)
            gx, gy = grad_x @ diffused, grad_y @ diffused
            a_re, a_im = p[f"{b}.gradient_features.A_re.weight"], p[f"{b}.gradient_features.A_im.weight"]
            bx = gx @ a_re.T - gy @ a_im.T
            by = gy @ a_re.T + gx @ a_im.T
            gradient = np.tanh(gx * bx + gy * by)
            x = _mlp(np.concatenate([x, diffused, gradient], axis=1), p, f"{b}.mlp", self.n_mlp_layers) + x
        return _linear(x, p, "last_lin")


class _Network:
    kind: str

    def __init__(self, arrays: dict, metadata: dict, *, dtype=np.float64):
        if metadata.get("kind") != self.kind:
            raise CheckpointError(
                f"checkpoint kind is {metadata.get('kind')!r}, {type(self).__name__} needs {self.kind!r}"
            )
        self.metadata = metadata
        self.architecture = metadata["architecture"]
        self.k = int(metadata["input"]["k"])
        self.params = {name: np.asarray(value, dtype=dtype) for name, value in arrays.items()}
        self.trunk = DiffusionNet(self.params, self.architecture["trunk"])

    @classmethod
    def from_checkpoint(cls, path, *, dtype=np.float64):
        """Load `path` (.npz + .json, see checkpoint.load_checkpoint), refusing any other kind."""
        arrays, metadata = load_checkpoint(path, kind=cls.kind)
        return cls._loaded(path, arrays, metadata, dtype)

    @classmethod
    def _loaded(cls, path, arrays: dict, metadata: dict, dtype):
        """The network of checkpoint `path`, already read as (arrays, metadata); only a seg checkpoint may
        be an ensemble (`SegNet` overrides this)."""
        if metadata.get("ensemble") is not None:
            raise CheckpointError(
                f"checkpoint {path}: only seg checkpoints can be ensembles ('ensemble' in its metadata)"
            )
        return cls(arrays, metadata, dtype=dtype)

    def _check_operators(self, operators):
        expected = min(self.k, operators.n_vertices)
        if operators.k != expected:
            raise ValueError(
                f"operators: the network was trained with k={self.k} eigenpairs, got {operators.k}; "
                f"compute CageOperators with k={self.k}"
            )


# The seg net's cage logits are smoothed by implicit diffusion over this time (unit-sphere frame) before
# they are mapped to the mesh (`smooth_cage_logits`). On the 15 validation humanoids, over six single
# nets: +0.003 face accuracy on average (the same at 0.005); for the three plain seeds +0.008 to +0.014
# on the stylised characters, -0.011 to +0.003 on the realistic ones; the shipped ensemble 0.813 ->
# 0.815. docs/TRAINING.md
# "Three seeds, one ensemble, and smoothing on the cage".
SEG_SMOOTHING_TIME = 0.003


def check_smoothing_time(time) -> float:
    """`time` as a float, or ValueError when it is not a finite number >= 0."""
    try:
        value = float(time)
    except (TypeError, ValueError):
        raise ValueError(f"smoothing time must be a number >= 0, got {time!r}") from None
    if not np.isfinite(value) or value < 0:
        raise ValueError(f"smoothing time must be a finite number >= 0, got {time!r}")
    return value


def smooth_cage_logits(operators: CageOperators, logits, time: float = SEG_SMOOTHING_TIME) -> np.ndarray:
    """(c, L) float64 logits after implicit heat diffusion for `time` on the cage: solves
    (M + time L) y = M x, with M the lumped mass and L the cotangent Laplacian of `operators`; time 0
    returns the logits unchanged. A soup's cage is one manifold surface, so this works where the mesh
    itself has no connectivity."""
    import scipy.sparse
    import scipy.sparse.linalg

    x = np.asarray(logits, dtype=np.float64)
    time = check_smoothing_time(time)
    if x.ndim != 2 or x.shape[0] != operators.n_vertices:
        raise ValueError(f"logits: expected ({operators.n_vertices}, L) to match the cage, got {x.shape}")
    if time == 0:
        return x.copy()
    system = scipy.sparse.diags(operators.mass) + time * operators.laplacian
    return scipy.sparse.linalg.splu(scipy.sparse.csc_matrix(system)).solve(operators.mass[:, None] * x)


def _same_setting(a, b) -> bool:
    """Whether two checkpoint metadata values (JSON: dicts, lists, numbers, strings) are the same, floats
    to 1e-9 relative, as `check_input_metadata` holds HKS times: the shipped nets' times differ in the
    last bit from what `np.logspace` gives here (0.018478497974222907 against ...904)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same_setting(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same_setting(x, y) for x, y in zip(a, b, strict=True))
    numbers = all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in (a, b))
    if numbers and (isinstance(a, float) or isinstance(b, float)):
        return math.isclose(a, b, rel_tol=1e-9, abs_tol=0.0)
    return type(a) is type(b) and a == b


def check_ensemble_member(metadata: dict, member: dict, member_path, path) -> None:
    """CheckpointError unless the checkpoint `member` (its metadata, read from `member_path`) can join
    the ensemble of `metadata` (read from `path`): one architecture and input (floats to 1e-9
    relative), not an ensemble itself."""
    if member.get("ensemble") is not None:
        raise CheckpointError(f"ensemble member {member_path} is an ensemble itself")
    for key in ("architecture", "input"):
        if not _same_setting(member[key], metadata[key]):
            raise CheckpointError(
                f"ensemble member {member_path}: its {key} differs from {path}'s; the members of an "
                "ensemble share one architecture and input"
            )


class SegNet(_Network):
    """Segmentation: CageOperators -> (c, 8) logits over pipeline.SEGMENT_LABELS (before mapping to mesh).

    `seg_input` ("hks" or "xyz_hks") is read from the checkpoint's metadata["input"]["vertex_features"].

    An ensemble: a checkpoint whose metadata has "ensemble": {"members": ["NAME", ...], ...} names further
    seg checkpoints beside it (same folder, same architecture and input), trained on this checkpoint's
    training characters or a subset of them (other seeds, other augmentations), so that its credits
    cover them all.
    `from_checkpoint` loads them too, and the logits are the mean of all the nets' logits (`members`
    holds the trunks, this checkpoint's first).
    """

    kind = "seg"

    def __init__(self, arrays: dict, metadata: dict, *, dtype=np.float64):
        super().__init__(arrays, metadata, dtype=dtype)
        self.seg_input = seg_input_of(metadata)
        self.members = [self.trunk]

    @classmethod
    def _loaded(cls, path, arrays: dict, metadata: dict, dtype):
        """The net of checkpoint `path`, with the members it names when it is an ensemble."""
        network = cls(arrays, metadata, dtype=dtype)
        if metadata.get("ensemble") is not None:
            network._add_ensemble_members(path, dtype)
        return network

    def _add_ensemble_members(self, path, dtype) -> None:
        """Load the members that this net's metadata["ensemble"] names, from the folder of `path`."""
        from .checkpoint import checkpoint_paths

        ensemble = self.metadata["ensemble"]
        names = ensemble.get("members") if isinstance(ensemble, dict) else None
        if not isinstance(names, list) or not names or not all(isinstance(n, str) and n for n in names):
            raise CheckpointError(
                f"checkpoint {path}: metadata 'ensemble' must be "
                f"{{\"members\": [checkpoint names beside it]}}, got {ensemble!r}"
            )
        folder = checkpoint_paths(path)[0].parent
        for name in names:
            if "/" in name or "\\" in name or name.startswith("."):
                raise CheckpointError(
                    f"checkpoint {path}: ensemble member {name!r} must be a checkpoint name in its folder"
                )
            arrays, metadata = load_checkpoint(folder / name, kind=self.kind)
            check_ensemble_member(self.metadata, metadata, folder / name, path)
            params = {key: np.asarray(value, dtype=dtype) for key, value in arrays.items()}
            self.members.append(DiffusionNet(params, metadata["architecture"]["trunk"]))

    def features(self, operators: CageOperators, cage_vertices=None) -> np.ndarray:
        """`segmentation_features` of this net's input: (c,16), or (c,19) from the cage's vertices."""
        return segmentation_features(operators, cage_vertices, seg_input=self.seg_input)

    def __call__(self, operators: CageOperators, features: np.ndarray | None = None) -> np.ndarray:
        """CageOperators[, (c, C_in) `features` (default: HKS, for an "hks" net)] -> (c, n_classes) logits."""
        self._check_operators(operators)
        if features is None:
            if self.seg_input != "hks":
                raise ValueError(
                    f"features: a {self.seg_input!r} net needs segmentation_features(operators, "
                    "cage_vertices, ...) (see SegNet.features)"
                )
            features = self.features(operators)
        return sum(trunk(operators, features) for trunk in self.members) / len(self.members)


class SkinNet(_Network):
    """Any-skeleton skinning: (operators, (c,22) vertex features, (c,B,14) pair features) -> (c,B) logits."""

    kind = "skin"

    @property
    def heat_prior_scale(self) -> float | None:
        """exp(heat_log_scale) of a net with a heat prior (the pipeline adds it times log heat to the
        mesh logits), None for a net without one."""
        if not self.architecture["head"].get("heat_prior", False):
            return None
        return float(np.exp(self.params["heat_log_scale"][0]))

    @property
    def heat_prior_floor(self) -> float:
        """The floor added to heat's weights before their log (head["heat_floor"], else HEAT_PRIOR_FLOOR)."""
        return float(self.architecture["head"].get("heat_floor", HEAT_PRIOR_FLOOR))

    def __call__(self, operators: CageOperators, vertex_features, pair_features) -> np.ndarray:
        """CageOperators, (c,22), (c,B,14) from `skin_features` -> (c,B) logits in the parameters' dtype.

        The head runs in chunks of bones so at most ~2M hidden activations (16 MB) are held at once.
        """
        self._check_operators(operators)
        c = operators.n_vertices
        n_pair = int(self.architecture["head"]["pair_features"])
        if pair_features.ndim != 3 or pair_features.shape[0] != c or pair_features.shape[2] != n_pair:
            raise ValueError(f"pair_features: expected shape ({c}, B, {n_pair}), got {pair_features.shape}")
        embedding = self.trunk(operators, vertex_features)  # (c, E)
        p = self.params
        n_layers = len(self.architecture["head"]["hidden"]) + 1
        first = p["head.layers.0.weight"]
        embedding_dim = embedding.shape[1]
        # Layer 0 on concat(embedding, pair) = embedding part (once per vertex) + pair part (per pair).
        vertex_term = embedding @ first[:, :embedding_dim].T + p["head.layers.0.bias"]  # (c, H)
        pair_weight = first[:, embedding_dim:]
        n_bones = pair_features.shape[1]
        logits = np.empty((c, n_bones), dtype=embedding.dtype)
        chunk = max(1, _HEAD_CHUNK_FLOATS // max(1, c * first.shape[0]))
        for start in range(0, n_bones, chunk):
            pairs = np.asarray(pair_features[:, start:start + chunk], dtype=embedding.dtype)
            hidden = pairs @ pair_weight.T
            hidden += vertex_term[:, None, :]
            for layer in range(1, n_layers):
                np.maximum(hidden, 0.0, out=hidden)
                hidden = hidden @ p[f"head.layers.{layer}.weight"].T
                hidden += p[f"head.layers.{layer}.bias"]
            logits[:, start:start + chunk] = hidden[..., 0]
        if self.architecture["head"].get("distance_prior", False):
            scale = np.exp(p["distance_log_scale"][0])
            logits -= scale * np.asarray(pair_features[..., DISTANCE_PRIOR_FEATURE], dtype=logits.dtype)
        return logits


class FixedSkinNet(_Network):
    """The paper's fixed-skeleton skinning: (operators, (c, 3 + B_fixed)) -> (c, B_fixed) logits."""

    kind = "skin_fixed"

    @property
    def bone_names(self) -> list[str]:
        return list(self.metadata["input"]["fixed_bones"])

    def __call__(self, operators: CageOperators, features) -> np.ndarray:
        """CageOperators, (c, 3 + B_fixed) from `fixed_skin_features` -> (c, B_fixed) logits."""
        self._check_operators(operators)
        return self.trunk(operators, features)


_NETWORKS = {"seg": SegNet, "skin": SkinNet, "skin_fixed": FixedSkinNet}


def load_network(path, *, dtype=np.float64):
    """Load a checkpoint into the numpy network of its kind: SegNet, SkinNet or FixedSkinNet."""
    arrays, metadata = load_checkpoint(path)
    return _NETWORKS[metadata["kind"]]._loaded(path, arrays, metadata, dtype)
