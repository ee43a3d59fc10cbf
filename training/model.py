"""Torch twin of `cagenet_engine.network`: the DiffusionNet models to train, export and fine-tune.

The specification (layers, parameter names, shapes, input features) is the one in the docstring of
`cagenet_engine/network.py`; this module implements it in torch, and the parity test
(tests/test_network.py) holds both implementations to 1e-5 on the same checkpoint.

Build, run and export
---------------------
Preprocess each cage once, in numpy (cached on disk by content hash)::

    from cagenet_engine.operators import CageOperators
    from cagenet_engine.features import volumetric_bone_distance
    from cagenet_engine.network import segmentation_features, skin_features
    ops = CageOperators.compute(cage.vertices, cage.faces, k=128, cache_dir="out/cache/operators")
    hks = segmentation_features(ops)                                    # (c, 16)
    distance = volumetric_bone_distance(cage.vertices, cage.faces, skeleton)  # (c, B)
    vertex_features, pair_features = skin_features(ops, cage.vertices, skeleton, distance)
    # (c, 22), (c, B, 14); the paper's fixed-skeleton input: fixed_skin_features(ops, cage.vertices, distance)

Move to the device and run (batch 1: one cage per step; any B per cage for the skin net)::

    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    t_ops = TorchOperators.from_numpy(ops, device=device)               # float32 by default
    seg = SegNet().to(device)                                           # width 64, 4 blocks, 8 classes
    seg_logits = seg(t_ops, to_tensor(hks, device))                     # (c, 8) cage logits
    skin = SkinNet().to(device)                                         # width 128, any skeleton
    skin_logits = skin(t_ops, to_tensor(vertex_features, device), to_tensor(pair_features, device))  # (c, B)
    fixed = FixedSkinNet(bone_names)                                    # the paper's B_fixed head
    # map cage logits to the mesh (CageBinding matrix P), then softmax over bones per mesh vertex
    # (skinning) or average to faces (segmentation) before the loss.

Export for the engine (numpy inference in Blender) and load back for resume / fine-tuning::

    export_checkpoint(skin, "out/skin", {"training": {...}, "metrics": {...}})  # out/skin.npz + .json
    skin, metadata = load_model("out/skin", device=device)

Dropout (0.5 in the trunk MLPs, as DiffusionNet) is active in `model.train()` only; call
`model.eval()` before evaluating or comparing with the numpy net. Diffusion times are clamped to
>= 1e-8 in place at every forward, as in DiffusionNet's reference implementation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional

from cagenet_engine.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from cagenet_engine.operators import CageOperators
from cagenet_engine.specification import (
    DISTANCE_PRIOR_FEATURE,
    DISTANCE_PRIOR_INITIAL_SCALE,
    HEAT_PRIOR_FLOOR,
    MIN_DIFFUSION_TIME,
    default_architecture,
    input_metadata,
    parameter_shapes,
    seg_input_names,
    seg_input_of,
)


def to_tensor(array, device=None, dtype=torch.float32) -> torch.Tensor:
    """numpy array -> torch tensor of `dtype` on `device`."""
    return torch.as_tensor(np.ascontiguousarray(array), dtype=dtype, device=device)


def _sparse(matrix, device, dtype) -> torch.Tensor:
    coo = matrix.tocoo()
    indices = torch.as_tensor(np.stack([coo.row, coo.col]).astype(np.int64))
    values = torch.as_tensor(coo.data, dtype=dtype)
    matrix = torch.sparse_coo_tensor(indices, values, coo.shape, device=device, check_invariants=True)
    return matrix.coalesce()


@dataclass
class TorchOperators:
    """The CageOperators the network uses, as tensors: mass (c,), evals (k,), evecs (c,k), grad_x, grad_y
    (c,c) sparse COO."""

    mass: torch.Tensor
    evals: torch.Tensor
    evecs: torch.Tensor
    grad_x: torch.Tensor
    grad_y: torch.Tensor

    @classmethod
    def from_numpy(cls, operators: CageOperators, device=None, dtype=torch.float32) -> TorchOperators:
        return cls(
            to_tensor(operators.mass, device, dtype),
            to_tensor(operators.evals, device, dtype),
            to_tensor(operators.evecs, device, dtype),
            _sparse(operators.grad_x, device, dtype),
            _sparse(operators.grad_y, device, dtype),
        )

    @property
    def n_vertices(self) -> int:
        return int(self.mass.shape[0])

    @property
    def k(self) -> int:
        return int(self.evals.shape[0])


def _check_k(model: nn.Module, ops: TorchOperators) -> None:
    if ops.k != min(model.k, ops.n_vertices):
        raise ValueError(
            f"ops: the model is built for k={model.k} eigenpairs, got {ops.k}; "
            f"compute CageOperators with k={model.k} (or build the model with k={ops.k})"
        )


class LearnedTimeDiffusion(nn.Module):
    """(c, W) -> (c, W): heat diffusion for a learned time per channel, in the truncated eigenbasis."""

    def __init__(self, width: int):
        super().__init__()
        self.diffusion_time = nn.Parameter(torch.zeros(width))

    def forward(self, x: torch.Tensor, ops: TorchOperators) -> torch.Tensor:
        with torch.no_grad():
            self.diffusion_time.clamp_(min=MIN_DIFFUSION_TIME)
        spectral = ops.evecs.T @ (ops.mass[:, None] * x)
        decay = torch.exp(-ops.evals[:, None] * self.diffusion_time[None, :])
        return ops.evecs @ (decay * spectral)


class SpatialGradientFeatures(nn.Module):
    """(c, W) x and y gradient components -> (c, W) tanh(Re(conj(g) * A g)), A complex-linear."""

    def __init__(self, width: int):
        super().__init__()
        self.A_re = nn.Linear(width, width, bias=False)
        self.A_im = nn.Linear(width, width, bias=False)

    def forward(self, gx: torch.Tensor, gy: torch.Tensor) -> torch.Tensor:
        bx = self.A_re(gx) - self.A_im(gy)
        by = self.A_re(gy) + self.A_im(gx)
        return torch.tanh(gx * bx + gy * by)


class MiniMLP(nn.Module):
    """Linear layers with ReLU between them; dropout (p) before every layer but the first."""

    def __init__(self, sizes: list[int], dropout: float = 0.0):
        super().__init__()
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(sizes[:-1], sizes[1:], strict=True))
        self.dropout = dropout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for index, layer in enumerate(self.layers):
            if index > 0 and self.dropout > 0:
                x = functional.dropout(x, self.dropout, self.training)
            x = layer(x)
            if index < len(self.layers) - 1:
                x = torch.relu(x)
        return x


class DiffusionNetBlock(nn.Module):
    """(c, W) -> (c, W): diffusion, spatial gradient features, per-vertex MLP, residual."""

    def __init__(self, width: int, mlp_hidden: list[int], dropout: float):
        super().__init__()
        self.diffusion = LearnedTimeDiffusion(width)
        self.gradient_features = SpatialGradientFeatures(width)
        self.mlp = MiniMLP([3 * width, *mlp_hidden, width], dropout)

    def forward(self, x: torch.Tensor, ops: TorchOperators) -> torch.Tensor:
        diffused = self.diffusion(x, ops)
        gx = torch.sparse.mm(ops.grad_x, diffused)
        gy = torch.sparse.mm(ops.grad_y, diffused)
        gradient = self.gradient_features(gx, gy)
        return self.mlp(torch.cat([x, diffused, gradient], dim=1)) + x


class DiffusionNet(nn.Module):
    """(c, C_in) -> (c, C_out): first linear layer, n_blocks DiffusionNet blocks, last linear layer."""

    def __init__(self, trunk: dict):
        super().__init__()
        width = int(trunk["width"])
        self.first_lin = nn.Linear(int(trunk["in_features"]), width)
        self.blocks = nn.ModuleList(
            DiffusionNetBlock(width, [int(h) for h in trunk["mlp_hidden"]], float(trunk["dropout"]))
            for _ in range(int(trunk["n_blocks"]))
        )
        self.last_lin = nn.Linear(width, int(trunk["out_features"]))

    def forward(self, ops: TorchOperators, x: torch.Tensor) -> torch.Tensor:
        x = self.first_lin(x)
        for block in self.blocks:
            x = block(x, ops)
        return self.last_lin(x)


class SegNet(nn.Module):
    """Segmentation: (TorchOperators, features (c, C_in)) -> (c, 8) cage logits.

    `seg_input` names the features (`specification.SEG_INPUTS`): "hks" (c,16), or "xyz_hks" (c,19),
    upright positions then HKS (`cagenet_engine.network.segmentation_features`).
    """

    kind = "seg"

    def __init__(self, architecture: dict | None = None, k: int = 128, seg_input: str = "hks"):
        super().__init__()
        self.k = int(k)
        self.seg_input = str(seg_input)
        self.architecture = architecture or default_architecture(self.kind, seg_input=self.seg_input)
        in_features = int(self.architecture["trunk"]["in_features"])
        if in_features != len(seg_input_names(self.seg_input)):
            raise ValueError(
                f"architecture: trunk in_features {in_features} does not match seg input "
                f"{self.seg_input!r} ({len(seg_input_names(self.seg_input))} features)"
            )
        self.trunk = DiffusionNet(self.architecture["trunk"])

    def input_metadata(self) -> dict:
        return input_metadata(self.kind, k=self.k, seg_input=self.seg_input)

    def forward(self, ops: TorchOperators, features: torch.Tensor) -> torch.Tensor:
        _check_k(self, ops)
        return self.trunk(ops, features)


class SkinNet(nn.Module):
    """Any-skeleton skinning: (TorchOperators, (c,22) vertex features, (c,B,14) pair features) -> (c,B).

    The head's first layer acts on concat(embedding[i], pair[i, b]); it is evaluated as an embedding
    term per vertex plus a pair term, which is the same function without the (c, B, E) concatenation.
    With the distance prior (architecture head["distance_prior"]) the logit also gets
    -exp(distance_log_scale) * distance[i, b] (network.py's docstring). With the heat prior
    (head["heat_prior"]) the net corrects bone heat: `with_heat_prior` adds exp(heat_log_scale) *
    log(heat + floor) to the mesh logits (floor: head["heat_floor"], default HEAT_PRIOR_FLOOR), the scale
    starts at 1 and the head's last layer at zero, so that the untrained net gives heat's weights.
    """

    kind = "skin"

    def __init__(self, architecture: dict | None = None, k: int = 128):
        super().__init__()
        self.k = int(k)
        self.architecture = architecture or default_architecture(self.kind)
        head = self.architecture["head"]
        embedding = int(self.architecture["trunk"]["out_features"])
        self.trunk = DiffusionNet(self.architecture["trunk"])
        self.head = MiniMLP([embedding + int(head["pair_features"]), *[int(h) for h in head["hidden"]], 1])
        self.distance_prior = bool(head.get("distance_prior", False))
        if self.distance_prior:
            initial = float(np.log(DISTANCE_PRIOR_INITIAL_SCALE))
            self.distance_log_scale = nn.Parameter(torch.full((1,), initial))
        self.heat_prior = bool(head.get("heat_prior", False))
        self.heat_floor = float(head.get("heat_floor", HEAT_PRIOR_FLOOR))
        if self.heat_prior:
            self.heat_log_scale = nn.Parameter(torch.zeros(1))
            nn.init.zeros_(self.head.layers[-1].weight)
            nn.init.zeros_(self.head.layers[-1].bias)

    def with_heat_prior(self, mesh_logits: torch.Tensor, heat: torch.Tensor) -> torch.Tensor:
        """Mesh logits plus the heat prior (heat: bone heat weights at the same rows); unchanged for a
        net without one."""
        if not self.heat_prior:
            return mesh_logits
        return mesh_logits + self.heat_log_scale.exp() * torch.log(heat + self.heat_floor)

    def input_metadata(self) -> dict:
        return input_metadata(self.kind, k=self.k)

    def forward(self, ops: TorchOperators, vertex_features: torch.Tensor, pair_features: torch.Tensor):
        _check_k(self, ops)
        embedding = self.trunk(ops, vertex_features)  # (c, E)
        first = self.head.layers[0]
        size = embedding.shape[1]
        vertex_term = embedding @ first.weight[:, :size].T + first.bias  # (c, H)
        hidden = vertex_term[:, None, :] + pair_features @ first.weight[:, size:].T  # (c, B, H)
        for layer in self.head.layers[1:]:
            hidden = layer(torch.relu(hidden))
        logits = hidden[..., 0]
        if self.distance_prior:
            logits = logits - self.distance_log_scale.exp() * pair_features[..., DISTANCE_PRIOR_FEATURE]
        return logits


class FixedSkinNet(nn.Module):
    """The paper's fixed-skeleton skinning: (TorchOperators, (c, 3 + B_fixed)) -> (c, B_fixed) logits."""

    kind = "skin_fixed"

    def __init__(self, bone_names: list[str], architecture: dict | None = None, k: int = 128):
        super().__init__()
        self.k = int(k)
        self.bone_names = list(bone_names)
        n_bones = len(self.bone_names)
        self.architecture = architecture or default_architecture(self.kind, n_fixed_bones=n_bones)
        if int(self.architecture["trunk"]["out_features"]) != len(self.bone_names):
            raise ValueError(
                f"bone_names: {len(self.bone_names)} names for a net with "
                f"{self.architecture['trunk']['out_features']} outputs"
            )
        self.trunk = DiffusionNet(self.architecture["trunk"])

    def input_metadata(self) -> dict:
        return input_metadata(self.kind, k=self.k, fixed_bone_names=self.bone_names)

    def forward(self, ops: TorchOperators, features: torch.Tensor) -> torch.Tensor:
        _check_k(self, ops)
        return self.trunk(ops, features)


def export_checkpoint(model: nn.Module, path, metadata: dict):
    """Write `model` as the engine's checkpoint NAME.npz + NAME.json; returns both paths.

    `metadata` holds "training" and "metrics" (free-form JSON); kind, architecture and input are taken
    from the model. Arrays keep the parameters' dtype (float32 normally).
    """
    clashes = sorted({"kind", "architecture", "input", "format_version"} & set(metadata))
    if clashes:
        raise ValueError(f"metadata: {clashes} come from the model; pass only training, metrics and notes")
    arrays = {name: tensor.detach().cpu().numpy() for name, tensor in model.state_dict().items()}
    full = {
        "training": {},
        "metrics": {},
        **metadata,
        "kind": model.kind,
        "architecture": model.architecture,
        "input": model.input_metadata(),
    }
    expected = parameter_shapes(model.kind, model.architecture)
    if set(arrays) != set(expected):
        raise CheckpointError(f"model parameters {sorted(set(arrays) ^ set(expected))} do not match the spec")
    return save_checkpoint(path, arrays, full)


def model_from_metadata(metadata: dict) -> nn.Module:
    """A freshly initialised model of the kind and architecture in checkpoint `metadata`."""
    kind, architecture, k = metadata["kind"], metadata["architecture"], metadata["input"]["k"]
    if kind == "seg":
        return SegNet(architecture, k=k, seg_input=seg_input_of(metadata))
    if kind == "skin":
        return SkinNet(architecture, k=k)
    return FixedSkinNet(metadata["input"]["fixed_bones"], architecture, k=k)


def load_model(path, *, kind: str | None = None, device=None, dtype=torch.float32):
    """NAME[.npz|.json] -> (model with the checkpoint's weights, metadata), for resume or fine-tuning."""
    arrays, metadata = load_checkpoint(path, kind=kind)
    model = model_from_metadata(metadata).to(device=device, dtype=dtype)
    model.load_state_dict({name: torch.as_tensor(value) for name, value in arrays.items()}, strict=True)
    return model, metadata
