"""The network specification: model kinds, input feature names, architectures and parameter shapes.

What a checkpoint must hold to run, independent of how it runs: `cagenet_engine.network` (numpy
inference), `cagenet_engine.checkpoint` (validation of the files) and `training/model.py` (the torch
twin) all read it here, so neither the checkpoint reader nor the networks import each other to know it.
A checkpoint that does not match raises `CheckpointError`.
"""

from __future__ import annotations

import numpy as np

from .operators import HKS_TIMES


class CheckpointError(ValueError):
    """A checkpoint file that is missing, unreadable, or does not match this version of the code."""


KINDS = ("seg", "skin", "skin_fixed")
# The seg net's 8 output classes, in order: the labels of the human segmentation benchmark.
SEGMENT_LABELS = ("head", "torso", "upper_arm", "lower_arm", "hand", "upper_leg", "lower_leg", "foot")
MIN_DIFFUSION_TIME = 1e-8

HKS_FEATURE_NAMES = tuple(f"hks_{i}" for i in range(len(HKS_TIMES)))  # HKS at the default 16 times
# cage vertex position in the upright frame (network.upright_positions): z up, unit height, centred
UPRIGHT_FEATURE_NAMES = ("upright_x", "upright_y", "upright_z")
# The seg net's inputs by name (metadata["input"]["vertex_features"] holds the names): HKS alone (the
# shipped net), or upright positions then HKS (DiffusionNet's xyz input, made canonical up to a
# rotation about +Z; training rotates about Z).
# "xyz_aligned_hks": the upright positions turned about +Z so that the cage's widest horizontal spread
# lies along x (`network.aligned_positions`): canonical up to the signs of x and y, which training draws.
ALIGNED_FEATURE_NAMES = ("aligned_x", "aligned_y", "upright_z")
SEG_INPUTS = {
    "hks": HKS_FEATURE_NAMES,
    "xyz_hks": UPRIGHT_FEATURE_NAMES + HKS_FEATURE_NAMES,
    "xyz_aligned_hks": ALIGNED_FEATURE_NAMES + HKS_FEATURE_NAMES,
}

VERTEX_FEATURE_NAMES = (
    ("x", "y", "z")  # cage vertex position in the operators' unit-sphere frame
    + HKS_FEATURE_NAMES
    + ("bone_distance_min", "bone_distance_mean", "bone_distance_std")  # volumetric distance over bones
)

PAIR_FEATURE_NAMES = (
    "distance",  # volumetric distance from the vertex to the bone (features.py units)
    "distance_above_min",  # distance - min over bones of the vertex's distance
    "log_distance_ratio",  # log((distance + 0.01) / (min distance + 0.01))
    "inverse_rank",  # 1 / (1 + rank of the bone by distance at this vertex), 1 for the closest bone
    "euclidean",  # Euclidean distance to the bone segment, unit-sphere frame
    "offset_x",  # vertex -> closest point on the bone, in the bone frame (see bone_frames)
    "offset_y",  # along the bone
    "offset_z",
    "axial",  # projection parameter of the vertex on the bone line, in bone lengths, clipped to [-1, 2]
    "radial",  # distance from the bone's infinite line, unit-sphere frame
    "bone_length",  # unit-sphere frame
    "relative_depth",  # depth in the hierarchy / max depth of the skeleton (0 when it is flat)
    "is_leaf",  # 1 when the bone has no children
    "is_root",  # 1 when the bone has no parent
)

DISTANCE_PRIOR_FEATURE = PAIR_FEATURE_NAMES.index("distance")
# Initial slope of the skin net's distance prior (logit -= exp(distance_log_scale) * distance). The
# parameter-free softmax(-P @ distance / T) reaches validation L1 0.524 at T = 0.003 (KL 4.5) and KL 0.70
# at T = 0.03 (L1 0.73); the head MLP alone never learned slopes of 30 to 300 per unit distance. Starting
# at the KL-friendly T = 0.03 trained best (docs/TRAINING.md); 0.003 and 0.01 did worse.
DISTANCE_PRIOR_INITIAL_SCALE = 1.0 / 0.03
# A skin net with head["heat_prior"] adds exp(heat_log_scale) * log(heat + floor) to its mesh logits, heat
# being `heat.bone_heat_weights` of the mesh: the net learns a correction to bone heat. The floor,
# head["heat_floor"] (default HEAT_PRIOR_FLOOR), keeps a bone that heat cut reachable (log 1e-3 = -6.9).
HEAT_PRIOR_FLOOR = 1e-3


# ----------------------------------------------------------------------------------------------------
# Architecture: defaults and parameter shapes


def default_architecture(kind: str, *, n_fixed_bones: int | None = None, seg_input: str = "hks") -> dict:
    """The CageNet architecture of a model kind, as stored in checkpoint metadata["architecture"].

    seg: width 64, 4 blocks, 8 classes, inputs SEG_INPUTS[seg_input] (16 HKS, or 3 + 16 with xyz).
    skin: width 128, 4 blocks, 22 vertex features, embedding 64, head hidden (64, 64) over 14 pair
    features. skin_fixed: width 128, 4 blocks, 3 + B_fixed inputs, B_fixed outputs (`n_fixed_bones` required).
    """
    if kind == "seg":
        return {"trunk": _trunk(len(seg_input_names(seg_input)), 64, len(SEGMENT_LABELS)), "head": None}
    if kind == "skin":
        return {
            "trunk": _trunk(len(VERTEX_FEATURE_NAMES), 128, 64),
            "head": {"pair_features": len(PAIR_FEATURE_NAMES), "hidden": [64, 64], "distance_prior": True},
        }
    if kind == "skin_fixed":
        if not n_fixed_bones or n_fixed_bones < 1:
            raise ValueError("n_fixed_bones: the fixed-skeleton net needs the number of bones B_fixed >= 1")
        return {"trunk": _trunk(3 + n_fixed_bones, 128, n_fixed_bones), "head": None}
    raise ValueError(f"kind: expected one of {KINDS}, got {kind!r}")


def _trunk(in_features, width, out_features):
    return {
        "in_features": in_features,
        "width": width,
        "n_blocks": 4,
        "mlp_hidden": [width, width],
        "out_features": out_features,
        "dropout": 0.5,
    }


def parameter_shapes(kind: str, architecture: dict) -> dict[str, tuple[int, ...]]:
    """{parameter name: shape} of a model: the torch state_dict of training/model.py, the checkpoint arrays.

    Raises CheckpointError when `architecture` is malformed for `kind`.
    """
    if kind not in KINDS:
        raise CheckpointError(f"kind: expected one of {KINDS}, got {kind!r}")
    try:
        trunk = architecture["trunk"]
        c_in, width, n_blocks = int(trunk["in_features"]), int(trunk["width"]), int(trunk["n_blocks"])
        hidden, c_out = [int(h) for h in trunk["mlp_hidden"]], int(trunk["out_features"])
        head = architecture["head"]
        if (head is None) != (kind != "skin"):
            needs = "needs" if kind == "skin" else "has no"
            raise CheckpointError(f"architecture: kind {kind!r} {needs} a head")
        head_sizes = None if head is None else [int(head["pair_features"]), *map(int, head["hidden"])]
        distance_prior = head is not None and bool(head.get("distance_prior", False))
        heat_prior = head is not None and bool(head.get("heat_prior", False))
    except (KeyError, TypeError, ValueError) as error:
        raise CheckpointError(
            f"architecture: malformed ({error!r}); expected the form of default_architecture"
        ) from None
    if min([c_in, width, n_blocks, c_out] + hidden + (head_sizes or [1])) < 1:
        raise CheckpointError(f"architecture: sizes must be positive, got {architecture}")
    shapes = {"trunk.first_lin.weight": (width, c_in), "trunk.first_lin.bias": (width,)}
    for block in range(n_blocks):
        prefix = f"trunk.blocks.{block}"
        shapes[f"{prefix}.diffusion.diffusion_time"] = (width,)
        shapes[f"{prefix}.gradient_features.A_re.weight"] = (width, width)
        shapes[f"{prefix}.gradient_features.A_im.weight"] = (width, width)
        shapes.update(_mlp_shapes(f"{prefix}.mlp", [3 * width] + hidden + [width]))
    shapes["trunk.last_lin.weight"] = (c_out, width)
    shapes["trunk.last_lin.bias"] = (c_out,)
    if head_sizes is not None:
        shapes.update(_mlp_shapes("head", [c_out + head_sizes[0]] + head_sizes[1:] + [1]))
    if distance_prior:
        shapes["distance_log_scale"] = (1,)
    if heat_prior:
        shapes["heat_log_scale"] = (1,)
    return shapes


def _mlp_shapes(prefix, sizes):
    shapes = {}
    for layer, (size_in, size_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        shapes[f"{prefix}.layers.{layer}.weight"] = (size_out, size_in)
        shapes[f"{prefix}.layers.{layer}.bias"] = (size_out,)
    return shapes


def seg_input_names(seg_input: str) -> tuple[str, ...]:
    """The vertex feature names of a seg input ("hks", "xyz_hks" or "xyz_aligned_hks", `SEG_INPUTS`)."""
    if seg_input not in SEG_INPUTS:
        raise ValueError(f"seg_input: expected one of {tuple(SEG_INPUTS)}, got {seg_input!r}")
    return SEG_INPUTS[seg_input]


def seg_input_of(metadata: dict) -> str:
    """The seg input (a key of `SEG_INPUTS`) whose names metadata["input"]["vertex_features"] lists.

    Raises CheckpointError when the names are those of no seg input this code builds.
    """
    stored = list((metadata.get("input") or {}).get("vertex_features") or [])
    for name, names in SEG_INPUTS.items():
        if stored == list(names):
            return name
    raise CheckpointError(
        f"metadata input vertex_features: the checkpoint was trained on {stored}, this code builds "
        + " or ".join(str(list(names)) for names in SEG_INPUTS.values())
        + "; retrain or use a matching version of the engine"
    )


def input_metadata(
    kind: str, *, k: int = 128, fixed_bone_names=None, seg_input: str = "hks"
) -> dict:
    """metadata["input"] of a kind: the feature names, eigenpairs k and HKS times of its inputs.

    `seg_input` ("hks" or "xyz_hks") picks the seg net's vertex features; other kinds ignore it.
    """
    if kind == "seg":
        vertex, pair = list(seg_input_names(seg_input)), []
    elif kind == "skin":
        vertex, pair = list(VERTEX_FEATURE_NAMES), list(PAIR_FEATURE_NAMES)
    elif kind == "skin_fixed":
        if not fixed_bone_names:
            raise ValueError("fixed_bone_names: the fixed-skeleton net needs its bones' names, in order")
        vertex, pair = ["x", "y", "z"] + [f"distance:{name}" for name in fixed_bone_names], []
    else:
        raise ValueError(f"kind: expected one of {KINDS}, got {kind!r}")
    metadata = {
        "vertex_features": vertex, "pair_features": pair, "k": int(k), "hks_times": HKS_TIMES.tolist()
    }
    if kind == "skin_fixed":
        metadata["fixed_bones"] = list(fixed_bone_names)
    return metadata


def check_input_metadata(kind: str, metadata: dict) -> None:
    """Raise CheckpointError unless metadata["input"] describes inputs this code builds for `kind`."""
    stored = metadata.get("input")
    if not isinstance(stored, dict):
        raise CheckpointError("metadata: missing 'input' (feature names, k, hks_times)")
    fixed = stored.get("fixed_bones") if kind == "skin_fixed" else None
    if kind == "skin_fixed" and not fixed:
        raise CheckpointError("metadata input: a skin_fixed checkpoint needs 'fixed_bones' (bone names)")
    seg_input = seg_input_of(metadata) if kind == "seg" else "hks"
    expected = input_metadata(kind, fixed_bone_names=fixed, seg_input=seg_input)
    if kind == "seg":
        in_features = (metadata.get("architecture") or {}).get("trunk", {}).get("in_features")
        if in_features != len(expected["vertex_features"]):
            raise CheckpointError(
                f"architecture trunk in_features {in_features!r} does not match the "
                f"{len(expected['vertex_features'])} vertex_features of seg input {seg_input!r}"
            )
    for key in ("vertex_features", "pair_features"):
        if list(stored.get(key, [])) != expected[key]:
            raise CheckpointError(
                f"metadata input {key}: the checkpoint was trained on {stored.get(key)}, this code builds "
                f"{expected[key]}; retrain or use a matching version of the engine"
            )
    if not isinstance(stored.get("k"), int) or stored["k"] < 1:
        raise CheckpointError(f"metadata input k: expected a positive int, got {stored.get('k')!r}")
    if kind == "seg" or kind == "skin":
        times = np.asarray(stored.get("hks_times", []), dtype=np.float64)
        if times.shape != HKS_TIMES.shape or not np.allclose(times, HKS_TIMES, rtol=1e-9):
            raise CheckpointError(
                f"metadata input hks_times: expected {HKS_TIMES.tolist()}, got {times.tolist()}"
            )
