"""Train the skeleton-agnostic skinning network (SkinNet) on the character cache and export it.

    python training/train_skin.py                                 # the default CPU run (docs/TRAINING.md)
    python training/train_skin.py --paper                         # the paper's configuration, for a GPU
    torchrun --nproc_per_node=4 training/train_skin.py --paper    # DistributedDataParallel over 4 GPUs
    python training/train_skin.py --resume                        # continue <work-dir>/last.pt

Data: the character cache built by `python -m training.data.build` (``--data-dir``, default
$CAGENET_CHARACTER_CACHE or out/characters), split by `training/split.json`. Each training
character gives its rest pose plus `--posed-variants` posed and wild-augmented copies
(`training.preprocess`), each wrapped in a cage at eps 0.01 with `--cage-faces` faces.

Loss: KL(s || s_hat) + w * L_p(s_hat) on mesh vertices (`training.losses.skinning_loss`; w = 0.1 in the
paper, 1.0 in the CPU preset), the mesh
logits being the cage logits mapped with the rows of the MVC matrix P. Meshes with more than
`--max-rows` vertices keep a fixed random subset of rows, and every step uses `--vertices-per-step` of
the stored rows (the full P of a 25K-vertex mesh on a 12K-face cage is 6 K x 25 K floats).

Outputs in ``--work-dir``: ``log.csv`` + ``curves.png`` (loss per epoch, validation metrics), ``last.pt``
(resume), ``best.pt``, ``skin.npz`` + ``skin.json`` (the engine checkpoint of the best validation
epoch, with training data, hyper-parameters, timings and the held-out metrics in its metadata).
``--ship`` copies the checkpoint to cagenet_engine/checkpoints/.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # `python training/train_skin.py` from a fresh clone
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np
import torch

from training import common, preprocess
from training.losses import skinning_loss

PAPER = {
    "lr": 1e-3,
    "lp_weight": 0.1,
    "epochs": 200,
    "halve_every": 50,
    "cage_faces": 12000,
    "max_cage_faces": 24000,
    "max_rows": 4096,  # 4096 rows x ~6K cage vertices x 4 bytes = 100 MB of P per mesh on disk
    "vertices_per_step": 0,
    "posed_variants": 4,
    "bone_distance_resolution": 96,
}
# The CPU preset departs from the paper where our runs said so (docs/TRAINING.md): lr 1e-3 diverged at
# epoch 11; with L_p weighted 0.1 the softmax stayed diffuse (validation F1 0.50), 1.0 gave F1 0.69 at
# the same L1; a 40-epoch run had plateaued by epoch 10.
DEFAULTS = {
    "lr": 3e-4,
    "lp_weight": 1.0,
    "epochs": 12,
    "halve_every": 4,
    "cage_faces": 3000,
    "max_cage_faces": 6000,
    "max_rows": 3072,
    "vertices_per_step": 1024,
    "posed_variants": 2,
    "bone_distance_resolution": 64,
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter
    )
    common.add_common_arguments(parser, task="skin", defaults=DEFAULTS, paper=PAPER)
    parser.add_argument("--eps", type=float, default=0.01, help="cage offset, unit-box units (paper 0.01)")
    return parser


def step_loss_factory(config: dict, device: torch.device):
    """The per-sample training step: forward on the cage, map P rows, KL + lp_weight * L_p."""
    per_step = int(config["vertices_per_step"])

    def step_loss(model, sample, rng):
        tensors = sample["tensors"]
        n_rows = len(sample["arrays"]["rows"])
        mirror = sample["arrays"]["mirror_rows"]
        take = common.step_rows(n_rows, mirror, per_step, rng)
        position = np.full(n_rows, -1, dtype=np.int64)
        position[take] = np.arange(len(take))
        partner = mirror[take]
        step_mirror = np.where(partner >= 0, position[np.maximum(partner, 0)], -1)
        cage_logits = model(sample["operators"], tensors["vertex_features"], tensors["pair_features"])
        return skinning_loss(
            common.mesh_logits(sample, take, cage_logits),
            tensors["weights"][torch.as_tensor(take, device=device)],
            torch.as_tensor(step_mirror, device=device),
            tensors["bone_mirror"],
            lp_weight=config["lp_weight"],
        )

    return step_loss


@torch.no_grad()
def predict(model, sample) -> np.ndarray:
    """(r, B) float64 predicted weights on the sample's stored rows (eval mode, softmax over bones)."""
    model.eval()
    tensors = sample["tensors"]
    logits = model(sample["operators"], tensors["vertex_features"], tensors["pair_features"])
    mesh_logits = common.mesh_logits(sample, np.arange(len(sample["arrays"]["rows"])), logits)
    return torch.softmax(mesh_logits.double(), dim=1).cpu().numpy()


def validation_metrics(model, dataset: common.CageSampleDataset) -> dict:
    """Mean over validation meshes of RigNet's metrics (`cagenet_engine.metrics.skinning_metrics`)."""
    from cagenet_engine.metrics import skinning_metrics

    per_mesh = []
    for index in range(len(dataset)):
        sample = dataset[index]
        predicted = predict(model, sample)
        per_mesh.append(skinning_metrics(predicted, sample["arrays"]["weights"].astype(np.float64)))
    keys = ("l1", "precision", "recall", "f1")
    return {k: float(np.mean([m[k] for m in per_mesh])) for k in keys}


def main(argv=None) -> dict:
    config, context = common.start_run(build_parser(), argv, defaults=DEFAULTS, paper=PAPER)
    from training.model import SkinNet

    work_dir = Path(config["work_dir"])
    split = common.load_split(config)
    options = preprocess.PreprocessOptions(
        task="skin",
        eps_values=(config["eps"],),
        cage_faces=config["cage_faces"],
        max_cage_faces=config["max_cage_faces"],
        k=config["k"],
        max_rows=config["max_rows"],
        posed_variants=config["posed_variants"],
        bone_distance_resolution=config["bone_distance_resolution"],
        seed=config["seed"],
        surface="mesh" if config["no_cage"] else "cage",
    )
    validation_options = dataclasses.replace(options, posed_variants=0, max_rows=config["validation_rows"])
    started = time.time()
    train_records, val_records, skipped = common.preprocess_split(
        split, options, validation_options, config, context
    )
    preprocess_seconds = time.time() - started
    if config["preprocess_only"]:
        return {
            "train_samples": len(train_records),
            "validation_samples": len(val_records),
            "skipped": skipped,
        }

    dataset_kwargs = common.dataset_options(config, context)
    train_set = common.CageSampleDataset([[r] for r in train_records], **dataset_kwargs)
    val_set = common.CageSampleDataset([[r] for r in val_records], **dataset_kwargs)
    model = SkinNet(k=config["k"])
    summary = common.train_and_export(
        task="skin",
        model=model,
        config=config,
        context=context,
        train_set=train_set,
        val_set=val_set,
        step_loss=step_loss_factory(config, context.device),
        validate=lambda m: validation_metrics(m, val_set),
        best_key="l1",
        work_dir=work_dir,
        split=split,
        records=(train_records, val_records, skipped),
        preprocess_seconds=preprocess_seconds,
        parity=lambda m, path: skin_parity(m, path, val_set),
    )
    common.teardown_distributed()
    return summary


def skin_parity(model, checkpoint_path: Path, val_set: common.CageSampleDataset) -> dict:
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
    torch_weights = softmax_rows(common.mesh_logits_numpy(sample, torch_logits.cpu().numpy()))
    numpy_weights = softmax_rows(common.mesh_logits_numpy(sample, numpy_logits))
    return {
        "character": sample["record"]["character"],
        "max_abs_logit_difference": float(np.abs(torch_logits.cpu().numpy() - numpy_logits).max()),
        "max_abs_weight_difference": float(np.abs(torch_weights - numpy_weights).max()),
    }


if __name__ == "__main__":
    common.run_cli(main)
