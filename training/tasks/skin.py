"""The skinning task: the skeleton-agnostic SkinNet, its loss, its validation and its parity check.

Data: each training character gives its rest pose plus `posed_variants` posed and wild-augmented copies
(`training.preprocess`), each wrapped in a cage at `eps` with `cage_faces` faces.

Loss: KL(s || s_hat) + w * L_p(s_hat) on mesh vertices (`training.losses.skinning_loss`; w = 0.1 in the
paper, 1.0 in the CPU preset), the mesh logits being the cage logits mapped with the rows of the MVC
matrix P. Meshes with more than `max_rows` vertices keep a fixed random subset of rows, and every step
uses `vertices_per_step` of the stored rows (the full P of a 25K-vertex mesh on a 12K-face cage is
6 K x 25 K floats). The best epoch is the one of the lowest validation L1.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from training import dataset
from training.config import SkinConfig
from training.dataset import CageSampleDataset, mesh_logits, mesh_logits_numpy, step_rows
from training.losses import skinning_loss

BEST_KEY = "l1"


def preprocess_options(config: SkinConfig):
    """(training, validation) `training.preprocess.PreprocessOptions`: one cage offset, `eps`; with
    `heat_prior`, every sample keeps its bone heat rows."""
    return dataset.preprocess_options(
        config,
        train_eps=(config.eps,),
        validation_eps=(config.eps,),
        bone_distance_resolution=config.bone_distance_resolution,
        heat_prior=config.heat_prior,
    )


def training_groups(records: list[dict]) -> list[list[dict]]:
    """One group per sample: skinning has a single cage offset."""
    return [[r] for r in records]


def build_model(config: SkinConfig):
    """A freshly initialised SkinNet for `config.k` eigenpairs: the engine's default architecture, or
    with `heat_prior` the same with the heat prior in place of the distance prior."""
    from cagenet_engine.specification import default_architecture
    from training.model import SkinNet

    architecture = default_architecture("skin")
    if config.heat_prior:
        architecture["head"].update(distance_prior=False, heat_prior=True, heat_floor=config.heat_floor)
    return SkinNet(architecture, k=config.k)


def _mesh_logits(model, sample, take, cage_logits):
    """The net's logits at the sample's rows `take`, with its heat prior when it has one."""
    logits = mesh_logits(sample, take, cage_logits)
    net = getattr(model, "module", model)  # DistributedDataParallel wraps the net
    if not net.heat_prior:
        return logits
    index = torch.as_tensor(take, device=logits.device)
    return net.with_heat_prior(logits, sample["tensors"]["heat"][index])


def step_loss_factory(config: SkinConfig, device: torch.device):
    """The per-sample training step: forward on the cage, map P rows, KL + lp_weight * L_p."""
    per_step = int(config.vertices_per_step)

    def step_loss(model, sample, rng):
        tensors = sample["tensors"]
        n_rows = len(sample["arrays"]["rows"])
        mirror = sample["arrays"]["mirror_rows"]
        take = step_rows(n_rows, mirror, per_step, rng)
        position = np.full(n_rows, -1, dtype=np.int64)
        position[take] = np.arange(len(take))
        partner = mirror[take]
        step_mirror = np.where(partner >= 0, position[np.maximum(partner, 0)], -1)
        cage_logits = model(sample["operators"], tensors["vertex_features"], tensors["pair_features"])
        return skinning_loss(
            _mesh_logits(model, sample, take, cage_logits),
            tensors["weights"][torch.as_tensor(take, device=device)],
            torch.as_tensor(step_mirror, device=device),
            tensors["bone_mirror"],
            lp_weight=config.lp_weight,
        )

    return step_loss


@torch.no_grad()
def predict(model, sample) -> np.ndarray:
    """(r, B) float64 predicted weights on the sample's stored rows (eval mode, softmax over bones)."""
    model.eval()
    tensors = sample["tensors"]
    logits = model(sample["operators"], tensors["vertex_features"], tensors["pair_features"])
    vertex_logits = _mesh_logits(model, sample, np.arange(len(sample["arrays"]["rows"])), logits)
    return torch.softmax(vertex_logits.double(), dim=1).cpu().numpy()


def validation_metrics(model, val_set: CageSampleDataset) -> dict:
    """Mean over validation meshes of RigNet's metrics (`cagenet_engine.metrics.skinning_metrics`)."""
    from cagenet_engine.metrics import skinning_metrics

    per_mesh = []
    for index in range(len(val_set)):
        sample = val_set[index]
        predicted = predict(model, sample)
        per_mesh.append(skinning_metrics(predicted, sample["arrays"]["weights"].astype(np.float64)))
    keys = ("l1", "precision", "recall", "f1")
    return {k: float(np.mean([m[k] for m in per_mesh])) for k in keys}


def parity(model, checkpoint_path: Path, val_set: CageSampleDataset) -> dict:
    """Max |torch - numpy| of the cage logits and mapped weights on the first validation mesh."""
    from cagenet_engine.network import SkinNet as NumpySkinNet
    from cagenet_engine.pipeline import softmax_rows

    sample = val_set[0]
    model.eval()
    with torch.no_grad():
        tensors = sample["tensors"]
        torch_logits = model(
            sample["operators"], tensors["vertex_features"], tensors["pair_features"]
        ).double()
    numpy_net = NumpySkinNet.from_checkpoint(checkpoint_path)
    numpy_logits = numpy_net(
        sample["cage_operators"], sample["arrays"]["vertex_features"], sample["arrays"]["pair_features"]
    )
    prior = 0.0
    if numpy_net.heat_prior_scale is not None:  # the pipeline's heat term, on the sample's rows
        heat = sample["arrays"]["heat"].astype(np.float64)
        prior = numpy_net.heat_prior_scale * np.log(heat + numpy_net.heat_prior_floor)
    torch_weights = softmax_rows(mesh_logits_numpy(sample, torch_logits.cpu().numpy()) + prior)
    numpy_weights = softmax_rows(mesh_logits_numpy(sample, numpy_logits) + prior)
    return {
        "character": sample["record"]["character"],
        "max_abs_logit_difference": float(np.abs(torch_logits.cpu().numpy() - numpy_logits).max()),
        "max_abs_weight_difference": float(np.abs(torch_weights - numpy_weights).max()),
    }
