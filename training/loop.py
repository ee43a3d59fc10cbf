"""The optimisation: Adam and its schedule, the epoch loop, the resume file and the loss log.

`train` runs one task's optimisation as its config says: it wraps the model for DDP, builds the
optimiser, resumes from ``last.pt`` when asked (refusing a different configuration), runs `run_epochs`
(batch 1: one optimiser step per sample, validation every few epochs, the best validation epoch kept
in ``best.pt``) and hands back the model with the best epoch's weights. Files in the work folder:
``log.csv`` + ``curves.png`` (`LossLog`), ``last.pt`` (`save_training_state`), ``best.pt``.
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import Dataset, DistributedSampler

from training.config import TrainConfig
from training.dataset import epoch_sampler
from training.device import (
    DistributedContext,
    all_reduce_mean,
    any_rank,
    unwrap_model,
    wrap_model,
)


def make_optimizer(
    parameters: Iterable[torch.nn.Parameter], lr: float, halve_every: int, weight_decay: float = 0.0
) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.StepLR]:
    """Adam at `lr`, halved every `halve_every` epochs (the paper's schedule; scheduler steps per epoch).

    With ``weight_decay > 0`` the optimiser is AdamW (decoupled decay: each step also multiplies a
    weight by ``1 - lr * weight_decay``), applied to the weight matrices only (parameters with two or
    more dimensions); biases and the 1-D learned diffusion times are not decayed. ``weight_decay = 0``
    is plain Adam, exactly as before the option existed.
    """
    if lr <= 0 or not math.isfinite(lr):
        raise ValueError(f"learning rate must be a positive number, got {lr}")
    if halve_every < 1:
        raise ValueError(f"halve_every must be >= 1 epoch, got {halve_every}")
    if weight_decay < 0 or not math.isfinite(weight_decay):
        raise ValueError(f"weight decay must be a finite number >= 0 (0: off), got {weight_decay}")
    if weight_decay == 0:
        optimizer = torch.optim.Adam(parameters, lr=lr)
    else:
        parameters = list(parameters)
        groups = [
            {"params": [p for p in parameters if p.ndim >= 2], "weight_decay": weight_decay},
            {"params": [p for p in parameters if p.ndim < 2], "weight_decay": 0.0},
        ]
        optimizer = torch.optim.AdamW([g for g in groups if g["params"]], lr=lr)
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=halve_every, gamma=0.5)
    return optimizer, scheduler


# Options added after runs were saved, with the value that reproduces the behaviour from before they
# existed: a configuration (saved or current) that lacks one of them is compared as having this value.
NEUTRAL_OPTION_VALUES = {
    "weight_decay": 0.0,
    "label_smoothing": 0.0,
    "width": 0,
    "train_seed": None,
    "source_weights": {},
    "max_generated_share": None,
    "samples_per_epoch": 0,
    "limit_per_source": 0,
    "seg_input": "hks",
    "xyz_scale_jitter": 0.1,  # the default; it acts only with seg_input xyz_hks, which such states lack
    "init_from": None,
    "stylised_variants": 0,
    "stylise_bulk": False,
    "primitive_variants": 0,
    "hks_dropout": 0.0,
    "xyz_dropout": 0.0,
}


def save_training_state(
    path: Path,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    epoch: int,
    config: dict,
    best: dict | None = None,
) -> None:
    """Write everything needed to resume after `epoch` (1-based, completed) to `path` atomically.

    This is the resume file (torch tensors and plain containers, loaded with ``weights_only=True``);
    the shipped model is exported separately to the engine's npz + json format. `config` is the run's
    `training.config.TrainConfig.as_dict`, which `load_training_state` compares with the resuming run's.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {
        "model": unwrap_model(model).state_dict(),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "epoch": int(epoch),
        "config_json": json.dumps(config, sort_keys=True),
        "best_json": json.dumps(best or {}),
        "torch_rng": torch.get_rng_state(),
    }
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_training_state(
    path: Path,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler: torch.optim.lr_scheduler.LRScheduler | None = None,
    config: dict | None = None,
) -> tuple[int, dict]:
    """Restore a state written by `save_training_state`; returns (completed epochs, best-so-far record).

    Raises
    ------
    ValueError
        If `path` does not exist, or its configuration differs from `config` in a key that changes the
        model or the data (a resumed run must continue the same experiment).
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"resume file {path} does not exist; drop --resume or point it at last.pt")
    state = torch.load(path, map_location="cpu", weights_only=True)
    saved_config = json.loads(state["config_json"])
    if config is not None:
        ignored = {  # options that change how long or where a run goes, not what it computes
            "epochs",
            "resume",
            "work_dir",
            "device",
            "workers",
            "data_dir",
            "cache_dir",
            "threads",
            "time_budget_min",
            "validate_every",
            "ship",
            "preprocess_only",
        }
        # a state saved before an option existed ran with the option's neutral value
        saved, current = {**NEUTRAL_OPTION_VALUES, **saved_config}, {**NEUTRAL_OPTION_VALUES, **config}
        differing = sorted(
            key
            for key in set(saved) | set(current)
            if key not in ignored and saved.get(key) != current.get(key)
        )
        if differing:
            raise ValueError(
                f"cannot resume from {path}: its configuration differs in {differing}; "
                "rerun with the same options (or start a new --work-dir)"
            )
    unwrap_model(model).load_state_dict(state["model"])
    if optimizer is not None:
        optimizer.load_state_dict(state["optimizer"])
    if scheduler is not None:
        scheduler.load_state_dict(state["scheduler"])
    torch.set_rng_state(state["torch_rng"])
    return int(state["epoch"]), json.loads(state["best_json"])


class LossLog:
    """Per-epoch training log: appends rows to a CSV and redraws a PNG of the curves.

    Parameters
    ----------
    csv_path : Path
        The CSV (created with a header on first write; appended to on resume).
    png_path : Path
        The figure: one panel per column group (losses, validation metrics), x = epoch.
    """

    def __init__(self, csv_path: Path, png_path: Path):
        self.csv_path = Path(csv_path)
        self.png_path = Path(png_path)
        self.csv_path.parent.mkdir(parents=True, exist_ok=True)

    def rows(self) -> list[dict]:
        """Every row logged so far (values as floats)."""
        if not self.csv_path.is_file():
            return []
        with self.csv_path.open(newline="") as handle:
            return [{k: float(v) for k, v in row.items() if v != ""} for row in csv.DictReader(handle)]

    def _header(self) -> list[str]:
        if not self.csv_path.is_file():
            return []
        with self.csv_path.open(newline="") as handle:
            return next(csv.reader(handle), [])

    def append(self, row: dict) -> None:
        """Add one epoch's row; a column seen for the first time (validation runs every few epochs) widens
        the header, earlier rows keeping it empty."""
        fields = self._header()
        fields += [k for k in row if k not in fields]
        self._write(fields, self.rows() + [row])

    def _write(self, fields: list[str], rows: list[dict]) -> None:
        temporary = self.csv_path.with_suffix(".csv.tmp")
        with temporary.open("w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=fields)
            writer.writeheader()
            for row in rows:
                writer.writerow({k: row.get(k, "") for k in fields})
        os.replace(temporary, self.csv_path)

    def truncate_after(self, epoch: int) -> None:
        """Drop rows past `epoch` (a resumed run rewrites the epochs it repeats)."""
        if self.csv_path.is_file():
            self._write(self._header(), [row for row in self.rows() if row.get("epoch", 0) <= epoch])

    def plot(self, title: str) -> None:
        """Redraw the PNG: training losses on the left, validation columns (``val_*``) on the right."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        rows = self.rows()
        if not rows:
            return
        epochs = [row["epoch"] for row in rows]
        columns = self._header()
        loss_keys = [k for k in columns if k.startswith("train_") and k in ("train_loss", "train_kl")]
        loss_keys = loss_keys or [k for k in columns if k.startswith("train_")]
        val_keys = [k for k in columns if k.startswith("val_")]
        figure, axes = plt.subplots(1, 2, figsize=(11, 4))
        for key in loss_keys:
            axes[0].plot(epochs, [row.get(key, np.nan) for row in rows], label=key)
        axes[0].set_xlabel("epoch")
        axes[0].set_ylabel("training loss (epoch mean)")
        axes[0].legend()
        for key in val_keys:
            points = [(row["epoch"], row[key]) for row in rows if key in row]
            if points:
                axes[1].plot(*zip(*points, strict=True), marker="o", label=key)
        axes[1].set_xlabel("epoch")
        axes[1].set_ylabel("validation")
        if val_keys:
            axes[1].legend()
        figure.suptitle(title)
        figure.tight_layout()
        figure.savefig(self.png_path, dpi=110)
        plt.close(figure)


def run_epochs(
    *,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    dataset: Dataset,
    sampler: DistributedSampler,
    step_loss: Callable[[torch.nn.Module, dict, np.random.Generator], dict[str, torch.Tensor]],
    validate: Callable[[torch.nn.Module], dict[str, float]] | None,
    context: DistributedContext,
    first_epoch: int,
    epochs: int,
    validate_every: int,
    work_dir: Path,
    config: dict,
    log: LossLog,
    title: str,
    best: dict,
    best_key: str,
    seed: int,
    time_budget_s: float | None = None,
    clip_grad_norm: float = 0.0,
    on_best: Callable[[torch.nn.Module, int, dict], None] | None = None,
) -> dict:
    """The training loop both scripts share (batch 1: one optimiser step per sample).

    Parameters
    ----------
    step_loss : callable
        ``step_loss(model, sample, rng) -> {"loss": scalar tensor, other named scalars...}``; the
        loop back-propagates ``"loss"`` and logs the epoch mean of every entry as ``train_<name>``.
    validate : callable or None
        ``validate(unwrapped model) -> {name: value}`` run on the main rank every `validate_every`
        epochs and after the last one; its scalar entries are logged as ``val_<name>``, and every entry
        (scalar or not, e.g. a per-character dict) is kept in the best-so-far record.
    first_epoch, epochs : int
        Epochs already completed (0 for a fresh run) and the total to reach.
    best_key : str
        Validation entry to minimise for the best-so-far record (e.g. "l1"; "error" for 1 - accuracy).
    config : dict
        The run's JSON-ready configuration, saved with every resume file (`save_training_state`).
    seed : int
        Seeds the per-epoch generator handed to `step_loss` (with the rank and the epoch).
    clip_grad_norm : float
        Clip the gradient norm to this before each step (0: no clipping). A step whose gradient is not
        finite is skipped (and counted in the log's ``skipped_steps``).
    time_budget_s : float or None
        Stop after the epoch during which this many seconds have passed (a guard for the fixed CPU run),
        recorded in the returned summary. The seconds count the epochs' preprocessing too (a dataset's
        ``set_epoch``, logged apart as ``preprocess_seconds``; ``seconds`` is the epoch's steps).

    Returns
    -------
    dict
        ``{"epochs_done", "seconds", "best", "stopped_by_time"}``.
    """
    started = time.time()
    epoch = first_epoch
    stopped_by_time = False
    last_val = None
    for epoch in range(first_epoch + 1, epochs + 1):
        preparing = time.time()
        if hasattr(dataset, "set_epoch"):  # first: a lazy dataset preprocesses the epoch's new characters
            dataset.set_epoch(epoch)
        sampler.set_epoch(epoch)
        preprocess_seconds = time.time() - preparing
        # per-(rank, epoch) generator: vertex subsets are reproducible and survive a resume exactly
        rng = np.random.default_rng([seed, context.rank, epoch])
        model.train()
        sums: dict[str, float] = {}
        count = skipped = 0
        epoch_start = time.time()
        for index in sampler:
            sample = dataset[index]
            optimizer.zero_grad(set_to_none=True)
            terms = step_loss(model, sample, rng)
            terms["loss"].backward()
            # the norm is computed from the all-reduced gradients, so every rank skips the same steps
            norm = torch.nn.utils.clip_grad_norm_(model.parameters(), clip_grad_norm or float("inf"))
            if not torch.isfinite(norm):
                skipped += 1
                continue
            optimizer.step()
            for name, value in terms.items():
                sums[name] = sums.get(name, 0.0) + float(value.detach())
            count += 1
        scheduler.step()
        means = all_reduce_mean({name: total / max(count, 1) for name, total in sums.items()}, context)
        row = {
            "epoch": epoch,
            "lr": optimizer.param_groups[0]["lr"],
            "seconds": time.time() - epoch_start,
            "preprocess_seconds": preprocess_seconds,
            "skipped_steps": all_reduce_mean({"skipped": float(skipped)}, context)["skipped"],
        }
        row.update({f"train_{name}": value for name, value in means.items()})
        out_of_time = any_rank(time_budget_s is not None and time.time() - started > time_budget_s, context)
        if (
            validate is not None
            and context.is_main
            and (epoch % validate_every == 0 or epoch == epochs or out_of_time)
        ):
            last_val = validate(unwrap_model(model))
            # scalars go to the log; other entries (e.g. per-character dicts) only to the best record
            row.update(
                {f"val_{name}": value for name, value in last_val.items() if isinstance(value, int | float)}
            )
            if not best or last_val[best_key] < best["value"]:
                best = {"epoch": epoch, "value": last_val[best_key], "metrics": last_val}
                if on_best is not None:
                    on_best(unwrap_model(model), epoch, last_val)
        if context.is_main:
            log.append(row)
            log.plot(title)
            save_training_state(work_dir / "last.pt", model, optimizer, scheduler, epoch, config, best)
            print(
                json.dumps({k: (round(v, 6) if isinstance(v, float) else v) for k, v in row.items()}),
                flush=True,
            )
        if context.distributed:
            dist.barrier()
        if out_of_time:
            stopped_by_time = True
            break
    return {
        "epochs_done": epoch,
        "seconds": time.time() - started,
        "best": best,
        "stopped_by_time": stopped_by_time,
    }


def train(
    *,
    model: torch.nn.Module,
    config: TrainConfig,
    context: DistributedContext,
    dataset: Dataset,
    step_loss: Callable[[torch.nn.Module, dict, np.random.Generator], dict[str, torch.Tensor]],
    validate: Callable[[torch.nn.Module], dict[str, float]],
    best_key: str,
    title: str,
) -> tuple[torch.nn.Module, dict, LossLog]:
    """Optimise `model` on `dataset` as `config` says (resuming if asked), keeping the best validation epoch.

    Returns
    -------
    model : torch.nn.Module
        The plain (unwrapped) model; on the main rank with the best validation epoch's weights, in eval
        mode.
    result : dict
        `run_epochs`' summary.
    log : LossLog
        The run's log.
    """
    work_dir = config.work_dir
    work_dir.mkdir(parents=True, exist_ok=True)
    model = wrap_model(model, context)
    optimizer, scheduler = make_optimizer(
        model.parameters(), config.lr, config.halve_every, config.weight_decay
    )
    log = LossLog(work_dir / "log.csv", work_dir / "curves.png")
    first_epoch, best = 0, {}
    if config.resume:
        first_epoch, best = load_training_state(config.resume, model, optimizer, scheduler, config.as_dict())
        if context.is_main:
            log.truncate_after(first_epoch)
            print(f"resumed from {config.resume} after epoch {first_epoch}", flush=True)
    elif context.is_main and log.csv_path.exists():
        log.csv_path.unlink()  # a fresh run starts a fresh log

    def on_best(plain_model, epoch, metrics):
        torch.save(
            {"model": plain_model.state_dict(), "epoch": epoch, "metrics_json": json.dumps(metrics)},
            work_dir / "best.pt",
        )

    result = run_epochs(
        model=model,
        optimizer=optimizer,
        scheduler=scheduler,
        dataset=dataset,
        sampler=epoch_sampler(config, context, dataset),
        step_loss=step_loss,
        validate=validate,
        context=context,
        first_epoch=first_epoch,
        epochs=config.epochs,
        validate_every=config.validate_every,
        work_dir=work_dir,
        config=config.as_dict(),
        log=log,
        title=title,
        best=best,
        best_key=best_key,
        seed=config.training_seed,
        time_budget_s=config.time_budget_min * 60 if config.time_budget_min else None,
        clip_grad_norm=config.clip_grad_norm,
        on_best=on_best,
    )
    plain = unwrap_model(model)
    if context.is_main:
        best_state = torch.load(work_dir / "best.pt", map_location="cpu", weights_only=True)
        plain.load_state_dict(best_state["model"])
        plain.eval()
    return plain, result, log
