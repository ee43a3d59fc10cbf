"""The end of a run: the engine checkpoint of the best validation epoch and the record of how it was made.

`export_run` writes ``<work-dir>/<task>.npz`` + ``.json`` (`training.model.export_checkpoint`) with
metadata "training" (`training_record`: data, sources, hyper-parameters, timings, hardware, curve) and
"metrics" (the held-out validation metrics and the torch/numpy parity of the exported file), and with
``ship`` copies it to cagenet_engine/checkpoints/.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from training.config import REPO_ROOT, TrainConfig
from training.dataset import Split
from training.device import DistributedContext

SHIPPED_DIR = REPO_ROOT / "cagenet_engine" / "checkpoints"


def training_sources(characters, sources: dict[str, str]) -> dict[str, int]:
    """{source: number of `characters`} (sorted by source), `sources` mapping a character to its training
    source (``Split.sources``: `training.data.split.character_source` of its index entry)."""
    return dict(sorted(Counter(sources[character] for character in characters).items()))


def training_licences(characters, ids: dict[str, str], split_file) -> dict[str, dict]:
    """{data folder: {"licence", "characters"}} of the `characters` a network learned from.

    The credit a checkpoint carries: the folder of each character's split id (`data_folder`) with the
    licence the split file records for it under "sources" (CC-BY and CC-BY-SA data are credited wherever
    something made from them is redistributed; README "Licences and attribution" names the authors).
    A folder the split file does not list gets licence "unknown".
    """
    from training.data.split import data_folder

    try:
        listed = json.loads(Path(split_file).read_text()).get("sources", {})
    except (OSError, ValueError):
        listed = {}
    counts = Counter(data_folder(ids[character]) for character in characters if character in ids)
    return {
        folder: {"licence": str(listed.get(folder, {}).get("licence", "unknown")), "characters": n}
        for folder, n in sorted(counts.items())
    }


def hardware_description(context: DistributedContext) -> dict:
    """Where a run ran: host CPU, torch version, device(s) and process count, for checkpoint metadata."""
    description = {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "torch": torch.__version__,
        "device": str(context.device),
        "world_size": context.world_size,
        "torch_threads": torch.get_num_threads(),
    }
    if context.device.type == "cuda":
        description["gpu"] = torch.cuda.get_device_name(context.device)
    return description


def training_record(
    *,
    config: TrainConfig,
    context: DistributedContext,
    split: Split,
    records: tuple[list[dict], list[dict], list[dict]],
    n_train_meshes: int,
    n_validation_meshes: int,
    result: dict,
    rows: list[dict],
    preprocess_seconds: float,
) -> dict:
    """The checkpoint's metadata["training"]: how the exported network was trained.

    Parameters
    ----------
    records : tuple
        (training, validation, skipped) preprocess records of the run.
    n_train_meshes, n_validation_meshes : int
        Items of the training and validation datasets (a training mesh is one group of cage offsets).
    result : dict
        `training.loop.run_epochs`' summary.
    rows : list of dict
        The loss log's rows (per-epoch seconds, preprocessing seconds and training loss).
    preprocess_seconds : float
        Seconds of preprocessing before the first epoch (the validation characters, and the training
        characters of a run that does not draw its epochs); the epochs' own (the rows'
        ``preprocess_seconds``, the characters an epoch drew first) are added to it.

    Returns
    -------
    dict
        ``epochs_done``, ``stopped_by_time``, ``task``, ``trained_at``, ``data`` (folders, characters,
        sample and mesh counts, skipped characters, row subsampling, mean cage size),
        ``training_sources`` ({source: training characters}, `training_sources`), ``licences`` (training
        characters and licence per data folder, `training_licences`), ``n_train_samples``,
        ``epochs`` (epochs trained, the same as ``epochs_done``), ``hyper_parameters``,
        ``preprocess_seconds``, ``train_seconds``, ``best_epoch``, ``hardware``, ``curve``.
    """
    train_records, val_records, skipped = records
    train_characters = sorted({r["character"] for r in train_records})
    return {
        "epochs_done": result["epochs_done"],
        "stopped_by_time": result["stopped_by_time"],
        "task": config.task,
        "trained_at": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
        "data": {
            "data_dir": str(config.data_dir),
            "split_file": str(config.split),
            "train_characters": train_characters,
            "validation_characters": sorted({r["character"] for r in val_records}),
            "train_samples": len(train_records),
            "train_meshes": n_train_meshes,
            "validation_meshes": n_validation_meshes,
            "skipped": skipped,
            "train_rows_subsampled": sum(not r["all_rows"] for r in train_records),
            "validation_rows_subsampled": sum(not r["all_rows"] for r in val_records),
            "mean_cage_vertices": float(np.mean([r["cage_vertices"] for r in train_records])),
        },
        "training_sources": training_sources(train_characters, split.sources),
        "licences": training_licences(train_characters, split.ids, config.split),
        "n_train_samples": len(train_records),
        "epochs": result["epochs_done"],
        "hyper_parameters": {k: v for k, v in config.as_dict().items() if k not in ("resume", "ship")},
        "preprocess_seconds": round(
            preprocess_seconds + sum(row.get("preprocess_seconds", 0.0) for row in rows), 1
        ),
        "train_seconds": round(sum(row.get("seconds", 0.0) for row in rows), 1),
        "best_epoch": result["best"]["epoch"],
        "hardware": hardware_description(context),
        "curve": {
            "epoch": [int(row["epoch"]) for row in rows],
            # None where an epoch's logged loss was not finite (the NaN of a bad target row, since fixed)
            "train_loss": [
                round(row["train_loss"], 6) if np.isfinite(row["train_loss"]) else None for row in rows
            ],
        },
    }


def export_run(
    model: torch.nn.Module,
    *,
    config: TrainConfig,
    training: dict,
    validation: dict,
    parity: Callable[[torch.nn.Module, Path], dict],
    incumbent: dict | None = None,
    best_key: str = "",
) -> dict:
    """Export `model` with its record, measure numpy parity on the written file, ship if asked and better.

    Parameters
    ----------
    model : torch.nn.Module
        The trained network (eval mode).
    training : dict
        `training_record`; it is returned with "metrics" added.
    validation : dict
        The best epoch's validation metrics.
    parity : callable
        ``parity(model, checkpoint path) -> dict`` comparing torch with the engine's numpy network.
    incumbent : dict, optional
        The shipped checkpoint's metrics on the same validation set (`train.shipped_validation`); with
        ``config.ship`` the run replaces it only when ``validation[best_key]`` is lower (better) than
        ``incumbent[best_key]``. None: nothing shipped yet, the run ships.
    best_key : str
        The validation entry the best epoch minimises (the task's BEST_KEY).

    Returns
    -------
    dict
        `training` with "metrics", and "shipped" (True, False, or None when ``config.ship`` was not given)
        with "shipped_validation" (the incumbent's metrics) when there was one.
    """
    from training.model import export_checkpoint

    metadata = {
        "training": training,
        "metrics": {"validation": validation, "note": "held-out validation split, clean rest pose"},
    }
    checkpoint = config.work_dir / config.task
    export_checkpoint(model, checkpoint, metadata)
    metadata["metrics"]["numpy_parity"] = parity(model, checkpoint)
    export_checkpoint(model, checkpoint, metadata)
    summary = dict(training, metrics=metadata["metrics"])
    print(json.dumps({"exported": str(checkpoint), "metrics": metadata["metrics"]}, default=str), flush=True)
    summary["shipped"] = None
    if config.ship:
        if incumbent is not None:
            summary["shipped_validation"] = incumbent
        if incumbent is not None and not validation[best_key] < incumbent[best_key]:
            summary["shipped"] = False
            print(
                f"not shipped: validation {best_key} {validation[best_key]:.4f} is not better than the "
                f"shipped checkpoint's {incumbent[best_key]:.4f} on the same validation set; {checkpoint} "
                "has the run's checkpoint",
                flush=True,
            )
            return summary
        SHIPPED_DIR.mkdir(parents=True, exist_ok=True)
        for suffix in (".npz", ".json"):
            shutil.copyfile(checkpoint.with_suffix(suffix), SHIPPED_DIR / f"{config.task}{suffix}")
        summary["shipped"] = True
        print(f"shipped to {SHIPPED_DIR}", flush=True)
    return summary
