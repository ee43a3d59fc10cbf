"""Train the segmentation network (SegNet, 8 humanoid labels) on the character cache and export it.

    python training/train_seg.py                                  # the default CPU run (docs/TRAINING.md)
    python training/train_seg.py --paper                          # the paper's configuration, for a GPU
    torchrun --nproc_per_node=4 training/train_seg.py --paper     # DistributedDataParallel over 4 GPUs
    python training/train_seg.py --resume                         # continue <work-dir>/last.pt

Data: the humanoid characters of the character cache (those `training.data.seglabels` labels), split
by `training/split.json`. Input: HKS of the cage at 16 times log-spaced in [0.01, 1]. Cage-offset
augmentation: each training mesh has cages at eps 0.005, 0.01, 0.015 and 0.02 and one of them is drawn
per mesh per epoch; validation uses eps 0.005. Each training character gives its rest pose plus
`--posed-variants` posed and wild-augmented copies.

Loss: cross-entropy on faces (`training.losses.segmentation_loss`): cage logits mapped to mesh vertices
with the rows of P, averaged over each face's three vertices. Meshes whose faces use more than
`--max-rows` vertices keep a fixed random subset of faces, and each step uses `--faces-per-step` of them.

Outputs in ``--work-dir`` as for train_skin.py: log.csv, curves.png, last.pt, best.pt, seg.npz + seg.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from collections import defaultdict
from pathlib import Path

if __package__ in (None, ""):  # `python training/train_seg.py` from a fresh clone
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np
import torch

from training import common, preprocess
from training.losses import faces_from_vertex_logits, segmentation_loss

TRAIN_EPS = (0.005, 0.01, 0.015, 0.02)
TEST_EPS = 0.005

PAPER = {
    "lr": 5e-4,
    "epochs": 200,
    "halve_every": 50,
    "cage_faces": 12000,
    "max_cage_faces": 24000,
    "max_rows": 2048,  # x 4 cage offsets x 3 meshes per character: about 30 GB of P rows on disk
    "faces_per_step": 0,
    "posed_variants": 2,
}
DEFAULTS = {
    "lr": 5e-4,
    "epochs": 100,
    "halve_every": 25,
    "cage_faces": 3000,
    "max_cage_faces": 6000,
    "max_rows": 3072,
    "faces_per_step": 2048,
    "posed_variants": 1,
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter
    )
    common.add_common_arguments(parser, task="seg", defaults=DEFAULTS, paper=PAPER)
    parser.add_argument(
        "--train-eps",
        type=float,
        nargs="+",
        default=list(TRAIN_EPS),
        help="cage offsets of the cage-offset augmentation (paper: %(default)s)",
    )
    parser.add_argument(
        "--test-eps", type=float, default=TEST_EPS, help="validation cage offset (paper %(default)s)"
    )
    parser.add_argument(
        "--weight-decay",
        type=float,
        default=0.0,
        help="AdamW decoupled weight decay of the weight matrices (0: plain Adam, as shipped; not paper)",
    )
    parser.add_argument(
        "--label-smoothing",
        type=float,
        default=0.0,
        help="cross-entropy label smoothing in [0, 1) (0: off, as shipped; not in the paper)",
    )
    parser.add_argument(
        "--width",
        type=int,
        default=0,
        help="trunk width of SegNet (0: the architecture's default, 64; the paper's)",
    )
    return parser


def seg_architecture(width: int) -> dict:
    """SegNet's architecture dict: the default one, or with trunk width (and MLP hidden sizes) `width`."""
    from cagenet_engine.specification import default_architecture

    if width < 0:
        raise ValueError(f"--width must be >= 1 (or 0 for the default), got {width}")
    architecture = default_architecture("seg")
    if width:
        architecture["trunk"] = dict(architecture["trunk"], width=width, mlp_hidden=[width, width])
    return architecture


def _face_batch(face_rows: np.ndarray, chosen: np.ndarray):
    """Rows used by the faces `chosen` and those faces re-indexed into them: (rows (s,), faces (f,3))."""
    rows, inverse = np.unique(face_rows[chosen], return_inverse=True)
    return rows.astype(np.int64), inverse.reshape(-1, 3).astype(np.int64)


def step_loss_factory(config: dict, device: torch.device):
    """The per-sample training step: forward on the cage, P rows of the drawn faces, face cross-entropy."""
    per_step = int(config["faces_per_step"])
    label_smoothing = float(config.get("label_smoothing", 0.0))

    def step_loss(model, sample, rng):
        arrays, tensors = sample["arrays"], sample["tensors"]
        n_faces = len(arrays["face_rows"])
        chosen = (
            np.arange(n_faces)
            if per_step <= 0 or n_faces <= per_step
            else np.sort(rng.choice(n_faces, size=per_step, replace=False))
        )
        rows, faces = _face_batch(arrays["face_rows"], chosen)
        cage_logits = model(sample["operators"], tensors["hks"])
        return segmentation_loss(
            common.mesh_logits(sample, rows, cage_logits),
            torch.as_tensor(faces, device=device),
            tensors["face_labels"][torch.as_tensor(chosen, device=device)],
            label_smoothing=label_smoothing,
        )

    return step_loss


@torch.no_grad()
def predict_faces(model, sample) -> np.ndarray:
    """(m_s,) int64 predicted label of each stored face (eval mode)."""
    model.eval()
    logits = model(sample["operators"], sample["tensors"]["hks"])
    vertex_logits = common.mesh_logits(sample, np.arange(len(sample["arrays"]["rows"])), logits)
    faces = torch.as_tensor(sample["arrays"]["face_rows"], device=logits.device)
    return faces_from_vertex_logits(vertex_logits, faces).argmax(dim=1).cpu().numpy()


def validation_metrics(model, dataset: common.CageSampleDataset) -> dict:
    """Face accuracy per validation mesh (eps 0.005 cages), averaged over meshes; error = 1 - accuracy.

    ``per_character`` maps each validation mesh's character to its accuracy (kept in the checkpoint
    metadata, not in log.csv).
    """
    per_character = {}
    for index in range(len(dataset)):
        sample = dataset[index]
        predicted = predict_faces(model, sample)
        per_character[sample["record"]["character"]] = float(
            np.mean(predicted == sample["arrays"]["face_labels"])
        )
    accuracies = list(per_character.values())
    accuracy = float(np.mean(accuracies))
    return {
        "accuracy": accuracy,
        "error": 1.0 - accuracy,
        "min_accuracy": float(np.min(accuracies)),
        "per_character": per_character,
    }


def seg_parity(model, checkpoint_path: Path, val_set: common.CageSampleDataset) -> dict:
    """Max |torch - numpy| of the cage logits on the first validation mesh, and label agreement."""
    from cagenet_engine.network import SegNet as NumpySegNet

    sample = val_set[0]
    model.eval()
    with torch.no_grad():
        torch_logits = model(sample["operators"], sample["tensors"]["hks"]).double().cpu().numpy()
    numpy_logits = NumpySegNet.from_checkpoint(checkpoint_path)(
        sample["cage_operators"], sample["arrays"]["hks"]
    )
    faces = sample["arrays"]["face_rows"]
    torch_faces = common.mesh_logits_numpy(sample, torch_logits)[faces].mean(axis=1).argmax(axis=1)
    numpy_faces = common.mesh_logits_numpy(sample, numpy_logits)[faces].mean(axis=1).argmax(axis=1)
    return {
        "character": sample["record"]["character"],
        "max_abs_logit_difference": float(np.abs(torch_logits - numpy_logits).max()),
        "face_label_agreement": float(np.mean(torch_faces == numpy_faces)),
    }


def main(argv=None) -> dict:
    config, context = common.start_run(build_parser(), argv, defaults=DEFAULTS, paper=PAPER)
    from training.model import SegNet

    architecture = seg_architecture(config["width"])  # bad options fail before the preprocessing
    if not 0.0 <= config["label_smoothing"] < 1.0:
        raise ValueError(f"--label-smoothing must lie in [0, 1) (0: off), got {config['label_smoothing']}")
    if config["weight_decay"] < 0:
        raise ValueError(f"--weight-decay must be >= 0 (0: off), got {config['weight_decay']}")

    split = common.load_split(config)
    options = preprocess.PreprocessOptions(
        task="seg",
        # without a cage there is no offset to augment: one sample per mesh variant
        eps_values=(config["test_eps"],) if config["no_cage"] else tuple(config["train_eps"]),
        cage_faces=config["cage_faces"],
        max_cage_faces=config["max_cage_faces"],
        k=config["k"],
        max_rows=config["max_rows"],
        posed_variants=config["posed_variants"],
        seed=config["seed"],
        surface="mesh" if config["no_cage"] else "cage",
    )
    validation_options = dataclasses.replace(
        options, eps_values=(config["test_eps"],), posed_variants=0, max_rows=config["validation_rows"]
    )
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
    groups = defaultdict(list)  # one group per mesh variant: its cages at the four offsets
    for record in train_records:
        groups[(record["character"], record["variant"])].append(record)

    dataset_kwargs = common.dataset_options(config, context)
    train_set = common.CageSampleDataset([groups[key] for key in sorted(groups)], **dataset_kwargs)
    val_set = common.CageSampleDataset([[r] for r in val_records], **dataset_kwargs)
    summary = common.train_and_export(
        task="seg",
        model=SegNet(architecture, k=config["k"]),
        config=config,
        context=context,
        train_set=train_set,
        val_set=val_set,
        step_loss=step_loss_factory(config, context.device),
        validate=lambda m: validation_metrics(m, val_set),
        best_key="error",
        work_dir=Path(config["work_dir"]),
        split=split,
        records=(train_records, val_records, skipped),
        preprocess_seconds=preprocess_seconds,
        parity=lambda m, path: seg_parity(m, path, val_set),
    )
    common.teardown_distributed()
    return summary


if __name__ == "__main__":
    common.run_cli(main)
