"""Pieces shared by `train_skin.py` and `train_seg.py`: seeding, device choice, DDP, resume, loss logs.

Single process (``python training/train_skin.py``) and several processes (``torchrun --nproc_per_node=N
training/train_skin.py``) run the same code: `setup_distributed` reads the environment torchrun sets
(RANK, WORLD_SIZE, LOCAL_RANK), starts a process group only when WORLD_SIZE > 1 (NCCL on CUDA, gloo on
the CPU), and the loops always draw samples through a `torch.utils.data.DistributedSampler`, which with
one replica is a seeded shuffle. Gradients are averaged across processes by
`torch.nn.parallel.DistributedDataParallel`; nothing here reimplements collective communication.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
import platform
import random
import shutil
import time
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import Dataset, DistributedSampler

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_WORK_DIR = REPO_ROOT / "out" / "training"
# Where `python -m training.data.build --cache out/characters` writes the character cache (out/ is
# ignored by git); $CAGENET_CHARACTER_CACHE or --data-dir point elsewhere.
DEFAULT_DATA_DIR = Path(os.environ.get("CAGENET_CHARACTER_CACHE", REPO_ROOT / "out" / "characters"))


def seed_everything(seed: int) -> None:
    """Seed Python, numpy and torch (CPU and every CUDA device) with one integer.

    Parameters
    ----------
    seed : int
        The run's seed. Every rank seeds torch with the same value, so DDP replicas start from the same
        parameters; per-step vertex subsets use their own (seed, rank, epoch) generators (`run_epochs`).
    """
    random.seed(seed)
    np.random.seed(seed % (2**32))  # noqa: NPY002 (libraries that draw from the legacy global state)
    torch.manual_seed(seed)


def choose_device(requested: str = "auto", local_rank: int = 0) -> torch.device:
    """Device to train on: CUDA when present (one GPU per local rank), else the CPU.

    Parameters
    ----------
    requested : str
        "auto" (CUDA if available, else CPU), "cpu", "cuda" or an explicit "cuda:i".
    local_rank : int
        This process's index on its host (torchrun's LOCAL_RANK); picks the GPU under "auto"/"cuda".
    """
    if requested == "auto":
        requested = "cuda" if torch.cuda.is_available() else "cpu"
    if requested.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ValueError(
                f"device {requested!r} asked for but torch sees no CUDA device; use --device cpu"
            )
        if requested == "cuda":
            requested = f"cuda:{local_rank % torch.cuda.device_count()}"
        torch.cuda.set_device(torch.device(requested))
    elif requested != "cpu":
        raise ValueError(f"device must be 'auto', 'cpu', 'cuda' or 'cuda:i', got {requested!r}")
    return torch.device(requested)


@dataclasses.dataclass(frozen=True)
class DistributedContext:
    """Where this process sits in a (possibly one-process) run.

    Attributes
    ----------
    rank, world_size, local_rank : int
        torchrun's RANK, WORLD_SIZE, LOCAL_RANK (0, 1, 0 without torchrun).
    device : torch.device
        The device this process trains on.
    """

    rank: int
    world_size: int
    local_rank: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        """True on the one process that writes logs, curves and checkpoints."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def setup_distributed(device: str = "auto") -> DistributedContext:
    """Join torchrun's process group when WORLD_SIZE > 1; otherwise a one-process context.

    Parameters
    ----------
    device : str
        As for `choose_device`. The backend follows the device: NCCL for CUDA, gloo for the CPU.
    """
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    chosen = choose_device(device, local_rank)
    if world_size > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if chosen.type == "cuda" else "gloo")
    return DistributedContext(rank=rank, world_size=world_size, local_rank=local_rank, device=chosen)


def teardown_distributed() -> None:
    """Leave the process group if one was started."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def wrap_model(model: torch.nn.Module, context: DistributedContext) -> torch.nn.Module:
    """Move `model` to the context's device and wrap it in DistributedDataParallel when distributed.

    ``find_unused_parameters`` stays off: every parameter of the nets takes part in every step.
    """
    model = model.to(context.device)
    if not context.distributed:
        return model
    device_ids = [context.device.index] if context.device.type == "cuda" else None
    return DistributedDataParallel(model, device_ids=device_ids)


def unwrap_model(model: torch.nn.Module) -> torch.nn.Module:
    """The plain module inside a DistributedDataParallel wrapper (or `model` itself)."""
    return model.module if isinstance(model, DistributedDataParallel) else model


def make_sampler(dataset: Dataset, context: DistributedContext, seed: int, shuffle: bool = True):
    """A DistributedSampler over `dataset`: each rank sees its own share, all ranks agree on the order."""
    return DistributedSampler(
        dataset,
        num_replicas=context.world_size,
        rank=context.rank,
        shuffle=shuffle,
        seed=seed,
        drop_last=False,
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
NEUTRAL_OPTION_VALUES = {"weight_decay": 0.0, "label_smoothing": 0.0, "width": 0, "train_seed": None}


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
    the shipped model is exported separately to the engine's npz + json format.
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
            "epochs", "resume", "work_dir", "device", "workers", "data_dir", "cache_dir", "threads",
            "time_budget_min", "validate_every", "ship", "preprocess_only",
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


def all_reduce_mean(values: dict[str, float], context: DistributedContext) -> dict[str, float]:
    """Average scalar logs (sums and counts handled by the caller) over ranks; identity without DDP."""
    if not context.distributed:
        return dict(values)
    keys = sorted(values)
    tensor = torch.tensor([values[k] for k in keys], dtype=torch.float64)
    dist.all_reduce(tensor, op=dist.ReduceOp.SUM)
    return {k: float(v) / context.world_size for k, v in zip(keys, tensor.tolist(), strict=True)}


def _any_rank(flag: bool, context: DistributedContext) -> bool:
    """True on every rank when `flag` is true on any (so all ranks stop after the same epoch)."""
    if not context.distributed:
        return flag
    tensor = torch.tensor([1.0 if flag else 0.0])
    dist.all_reduce(tensor, op=dist.ReduceOp.MAX)
    return bool(tensor.item() > 0)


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
    seed : int
        Seeds the per-epoch generator handed to `step_loss` (with the rank and the epoch).
    clip_grad_norm : float
        Clip the gradient norm to this before each step (0: no clipping). A step whose gradient is not
        finite is skipped (and counted in the log's ``skipped_steps``).
    time_budget_s : float or None
        Stop after the epoch during which this many seconds have passed (a guard for the fixed CPU run),
        recorded in the returned summary.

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
        sampler.set_epoch(epoch)
        if hasattr(dataset, "set_epoch"):
            dataset.set_epoch(epoch)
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
            "skipped_steps": all_reduce_mean({"skipped": float(skipped)}, context)["skipped"],
        }
        row.update({f"train_{name}": value for name, value in means.items()})
        out_of_time = _any_rank(time_budget_s is not None and time.time() - started > time_budget_s, context)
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


class CageSampleDataset(Dataset):
    """Preprocessed samples (records of `training.preprocess`) as a map-style dataset, one item per mesh.

    Parameters
    ----------
    groups : list of list of dict
        One group per mesh variant: its samples at each cage offset eps. Item i draws one member of group
        i per epoch (the cage-offset augmentation; a group of one is always that sample), seeded by
        (seed, epoch, i) so every DDP rank and a resumed run draw the same.
    seed : int
    device : torch.device
    operators_to_torch : callable
        ``CageOperators -> whatever the model takes as operators`` (from `training.model`).
    k : int
        Eigenpairs; the operators are re-read from the preprocessing cache (`cache_dir`/operators).
    cache_dir : Path
        The preprocessing cache root.

    Items are dicts: ``record`` (the preprocess record), ``arrays`` (the sample's numpy arrays, P rows
    excluded), ``tensors`` (float/int torch tensors of the arrays on `device`), ``operators`` and ``mvc``,
    a read-only memory map (r, c) float32 of P's rows, so a step reads only the rows it uses (None for a
    no-cage sample; `mesh_logits` handles both). Everything but ``mvc`` is kept in memory after first use.
    """

    def __init__(self, groups, *, seed, device, operators_to_torch, k, cache_dir):
        if not groups or any(not group for group in groups):
            raise ValueError("no training samples: every group needs at least one preprocessed sample")
        self.groups = [list(group) for group in groups]
        self.seed = int(seed)
        self.device = device
        self.operators_to_torch = operators_to_torch
        self.k = int(k)
        self.cache_dir = Path(cache_dir)
        self.epoch = 0
        self._loaded: dict[str, dict] = {}

    def __len__(self) -> int:
        return len(self.groups)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __getitem__(self, index: int) -> dict:
        group = self.groups[index]
        choice = int(np.random.default_rng([self.seed, self.epoch, index]).integers(len(group)))
        return self.load(group[choice])

    def load(self, record: dict) -> dict:
        """The item of one record (cached in memory except the P rows)."""
        from cagenet_engine import CageOperators

        cached = self._loaded.get(record["path"])
        if cached is None:
            with np.load(record["path"], allow_pickle=False) as archive:
                arrays = {name: archive[name] for name in archive.files if name != "record_json"}
            operators = CageOperators.compute(
                arrays["cage_vertices"],
                arrays["cage_faces"],
                k=self.k,
                cache_dir=self.cache_dir / "operators",
            )
            tensors = {
                name: torch.as_tensor(
                    value, dtype=torch.float32 if value.dtype.kind == "f" else torch.int64
                ).to(self.device)
                for name, value in arrays.items()
                if value.dtype.kind in "fiu"
            }
            cached = {
                "record": record,
                "arrays": arrays,
                "tensors": tensors,
                "cage_operators": operators,
                "operators": self.operators_to_torch(operators, self.device),
            }
            self._loaded[record["path"]] = cached
        mvc = np.load(record["mvc_path"], mmap_mode="r") if record.get("mvc_path") else None
        return dict(cached, mvc=mvc)


def mesh_logits(sample: dict, take: np.ndarray, cage_logits: torch.Tensor) -> torch.Tensor:
    """(len(take), C) logits at the sample's rows `take` (indices into its stored rows).

    A cage sample maps the cage logits with those rows of P; a no-cage sample (``mvc`` None, the
    network ran on the mesh itself) takes the logits of the row vertices.
    """
    if sample["mvc"] is None:
        arrays = sample["arrays"]
        vertices = arrays["surface_index"][arrays["rows"][take]]
        return cage_logits[torch.as_tensor(vertices, device=cage_logits.device)]
    return rows_to_tensor(sample["mvc"], take, cage_logits.device) @ cage_logits


def mesh_logits_numpy(sample: dict, cage_logits: np.ndarray) -> np.ndarray:
    """(r, C) float64 logits at all of the sample's stored rows (numpy twin of `mesh_logits`)."""
    cage_logits = np.asarray(cage_logits, dtype=np.float64)
    if sample["mvc"] is None:
        return cage_logits[sample["arrays"]["surface_index"][sample["arrays"]["rows"]]]
    return np.asarray(sample["mvc"], dtype=np.float64) @ cage_logits


def rows_to_tensor(mvc: np.ndarray, rows: np.ndarray, device: torch.device) -> torch.Tensor:
    """(len(rows), c) float32 tensor of the P rows `rows` (read from the memory map) on `device`."""
    return torch.from_numpy(np.ascontiguousarray(mvc[rows], dtype=np.float32)).to(device)


def step_rows(
    n_rows: int, mirror_rows: np.ndarray | None, per_step: int, rng: np.random.Generator
) -> np.ndarray:
    """(s,) int64 rows for one step: all `n_rows` when `per_step` is 0 or large enough, else a random
    subset of about `per_step` rows that keeps the mirror partners of the rows it draws."""
    if per_step <= 0 or n_rows <= per_step:
        return np.arange(n_rows, dtype=np.int64)
    if mirror_rows is None:
        return np.sort(rng.choice(n_rows, size=per_step, replace=False)).astype(np.int64)
    drawn = rng.choice(n_rows, size=per_step // 2, replace=False)
    partners = mirror_rows[drawn]
    return np.union1d(drawn, partners[partners >= 0]).astype(np.int64)


def add_common_arguments(parser: argparse.ArgumentParser, *, task: str, defaults: dict, paper: dict):
    """The command-line options shared by train_skin.py and train_seg.py.

    Options whose value differs between the fast CPU default and ``--paper`` default to None here and are
    filled by `resolve_config` from `defaults` or `paper`; an explicit value always wins.
    """
    parser.add_argument(
        "--data-dir",
        type=Path,
        default=DEFAULT_DATA_DIR,
        help="character cache (python -m training.data.build); "
        "default $CAGENET_CHARACTER_CACHE or %(default)s",
    )
    parser.add_argument(
        "--split",
        type=Path,
        default=REPO_ROOT / "training" / "split.json",
        help="train/validation/test split (default %(default)s)",
    )
    parser.set_defaults(task=task)
    parser.add_argument(
        "--work-dir",
        type=Path,
        default=None,
        help=f"logs, curves, resume state and the exported checkpoint (default {DEFAULT_WORK_DIR / task}, "
        f"with --no-cage {DEFAULT_WORK_DIR / (task + '_nocage')})",
    )
    parser.add_argument(
        "--no-cage",
        action="store_true",
        help="the paper's baseline: DiffusionNet on the (wild) mesh itself, no cage and no MVC; its "
        "checkpoint is for training/evaluate.py (method nocage), not for the add-on",
    )
    parser.add_argument(
        "--cache-dir",
        type=Path,
        default=None,
        help="preprocessing cache: cages, operators, MVC rows (default <work-dir>/../cache)",
    )
    parser.add_argument(
        "--paper",
        action="store_true",
        help="the paper's configuration (200 epochs, lr halved every 50, 12K-face cages, "
        "all vertices): for a GPU",
    )
    parser.add_argument(
        "--resume",
        nargs="?",
        const="auto",
        default=None,
        help="continue from a resume file (default <work-dir>/last.pt)",
    )
    parser.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seeds the preprocessing (posed variants, row subsets: a new seed fills a new cache) and, "
        "unless --train-seed is given, the training",
    )
    parser.add_argument(
        "--train-seed",
        type=int,
        default=None,
        help="seed of the initial weights, the sample order, cage-offset draws and per-step subsets "
        "only (default: --seed); varies the training without new preprocessing",
    )
    parser.add_argument("--device", default="auto", help="auto (CUDA when present), cpu, cuda, cuda:i")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    parser.add_argument("--workers", type=int, default=2, help="preprocessing processes (one per character)")
    parser.add_argument("--clip-grad-norm", type=float, default=1.0,
                        help="clip the gradient norm before each Adam step (0: off; not in the paper)")
    parser.add_argument("--k", type=int, default=128, help="eigenpairs of the cage operators (paper 128)")
    parser.add_argument(
        "--limit",
        type=int,
        default=0,
        help="use only the first N training and N validation characters (smoke runs)",
    )
    parser.add_argument(
        "--validation-rows",
        type=int,
        default=20000,
        help="validation meshes keep at most this many vertices (all of them below it)",
    )
    parser.add_argument("--validate-every", type=int, default=2, help="epochs between validations")
    parser.add_argument(
        "--time-budget-min",
        type=float,
        default=0.0,
        help="stop after the epoch that passes this many minutes of training (0: no limit)",
    )
    parser.add_argument(
        "--preprocess-only",
        action="store_true",
        help="fill the preprocessing cache for the split's characters, then stop",
    )
    parser.add_argument(
        "--ship", action="store_true", help="copy the exported checkpoint to cagenet_engine/checkpoints/"
    )
    for name, value in defaults.items():
        flag = "--" + name.replace("_", "-")
        parser.add_argument(
            flag, type=type(value), default=None, help=f"default {value}; --paper: {paper[name]}"
        )


def resolve_config(args: argparse.Namespace, *, defaults: dict, paper: dict) -> dict:
    """All options as a plain dict: explicit values, else the --paper or the default preset."""
    if args.work_dir is None:
        args.work_dir = DEFAULT_WORK_DIR / (args.task + ("_nocage" if args.no_cage else ""))
    if args.no_cage and args.ship:
        raise ValueError(
            "--ship with --no-cage: the no-cage network is the evaluation's baseline and the engine runs "
            "networks on cages; drop --ship (training/evaluate.py reads <work-dir>/" + args.task + ".npz)"
        )
    config = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    preset = paper if args.paper else defaults
    for name, value in preset.items():
        if config.get(name) is None:
            config[name] = value
    config["cache_dir"] = str(args.cache_dir or Path(args.work_dir).parent / "cache")
    if config["resume"] == "auto":
        config["resume"] = str(Path(args.work_dir) / "last.pt")
    return config


def training_seed(config: dict) -> int:
    """The seed of the training itself (initial weights, sample order, draws): --train-seed, else --seed."""
    return config["seed"] if config.get("train_seed") is None else int(config["train_seed"])


def start_run(parser: argparse.ArgumentParser, argv, *, defaults: dict, paper: dict):
    """Parse `argv`, resolve the configuration, join DDP if launched under torchrun, seed, set threads.

    Returns (config: dict, context: DistributedContext).
    """
    config = resolve_config(parser.parse_args(argv), defaults=defaults, paper=paper)
    context = setup_distributed(config["device"])
    seed_everything(training_seed(config))
    if config["threads"]:
        torch.set_num_threads(config["threads"])
    return config, context


def dataset_options(config: dict, context: DistributedContext) -> dict:
    """Keyword arguments of `CageSampleDataset` for this run: seed, device, torch operators, k, cache."""
    from training.model import TorchOperators

    def to_torch(operators, device):
        return TorchOperators.from_numpy(operators, device=device)

    return dict(
        seed=training_seed(config),
        device=context.device,
        operators_to_torch=to_torch,
        k=config["k"],
        cache_dir=config["cache_dir"],
    )


def run_cli(main: Callable[[], dict]) -> None:
    """Run a training script's `main`: bad options or data end with a one-line error, not a traceback;
    the exported checkpoint's metrics are printed as JSON."""
    import sys

    try:
        result = main()
    except ValueError as error:
        sys.exit(f"error: {error}")
    print(json.dumps(result.get("metrics", {}), indent=1, default=str))


def load_split(config: dict) -> dict:
    """{"train": [character .npz paths], "validation": [...], "test": [...]} of the split file.

    The split (`training/split.json`, written by `training.data.split`) lists characters by their path
    relative to the source data folder; `training.data.split.cache_files` resolves them in the character
    cache and refuses a cache that lacks any of them. ``--limit N`` keeps the first N of train and of
    validation (smoke runs).
    """
    from training.data.split import cache_files

    split_path, data_dir = Path(config["split"]), Path(config["data_dir"])
    if not data_dir.is_dir():
        raise ValueError(
            f"--data-dir {data_dir} does not exist: build the character cache with "
            "`python -m training.data.build --data <characters folder> --cache <cache folder>` and pass it"
        )
    if not split_path.is_file():
        raise ValueError(f"--split {split_path} does not exist; pass the split file (training/split.json)")
    resolved = {part: cache_files(data_dir, part, split_path) for part in ("train", "validation", "test")}
    if config.get("limit"):
        resolved["train"] = resolved["train"][: config["limit"]]
        resolved["validation"] = resolved["validation"][: config["limit"]]
    if not resolved["train"] or not resolved["validation"]:
        raise ValueError(f"{split_path} with {data_dir}: no training or validation characters")
    return resolved


def preprocess_split(split: dict, options, validation_options, config: dict, context: DistributedContext):
    """Preprocess the training and validation characters (main rank in a pool; the others then read the
    cache). Returns (train records, validation records, skipped: [{"character", "error"}])."""
    from training import preprocess

    cache_dir = Path(config["cache_dir"])
    log = print if context.is_main else (lambda message: None)
    if context.is_main:
        preprocess.preprocess_all(split["train"], options, cache_dir, workers=config["workers"], log=log)
        preprocess.preprocess_all(
            split["validation"], validation_options, cache_dir, workers=config["workers"], log=log
        )
    if context.distributed:
        dist.barrier()
    train = preprocess.preprocess_all(split["train"], options, cache_dir, workers=1, log=lambda m: None)
    val = preprocess.preprocess_all(
        split["validation"], validation_options, cache_dir, workers=1, log=lambda m: None
    )
    skipped = [r for r in train + val if "error" in r]
    for record in skipped:
        log(f"skipped {record['character']}: {record['error']}")
    train = [r for r in train if "error" not in r]
    val = [r for r in val if "error" not in r]
    if not train or not val:
        raise ValueError(f"preprocessing left no training or validation samples; errors: {skipped[:3]}")
    return train, val, skipped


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


def train_and_export(
    *,
    task,
    model,
    config,
    context,
    train_set,
    val_set,
    step_loss,
    validate,
    best_key,
    work_dir,
    split,
    records,
    preprocess_seconds,
    parity,
) -> dict:
    """Optimise (resuming if asked), keep the best validation epoch, export it, check numpy parity.

    Returns the summary that also goes into the checkpoint metadata["training"].
    """
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    model = wrap_model(model, context)
    optimizer, scheduler = make_optimizer(
        model.parameters(), config["lr"], config["halve_every"], config.get("weight_decay", 0.0)
    )
    log = LossLog(work_dir / "log.csv", work_dir / "curves.png")
    first_epoch, best = 0, {}
    if config["resume"]:
        first_epoch, best = load_training_state(config["resume"], model, optimizer, scheduler, config)
        if context.is_main:
            log.truncate_after(first_epoch)
            print(f"resumed from {config['resume']} after epoch {first_epoch}", flush=True)
    elif context.is_main and log.csv_path.exists():
        log.csv_path.unlink()  # a fresh run starts a fresh log

    def on_best(plain_model, epoch, metrics):
        torch.save(
            {"model": plain_model.state_dict(), "epoch": epoch, "metrics_json": json.dumps(metrics)},
            work_dir / "best.pt",
        )

    sampler = make_sampler(train_set, context, training_seed(config))
    budget = config["time_budget_min"] * 60 if config["time_budget_min"] else None
    result = run_epochs(
        model=model,
        optimizer=optimizer,
        scheduler=scheduler,
        dataset=train_set,
        sampler=sampler,
        step_loss=step_loss,
        validate=validate,
        context=context,
        first_epoch=first_epoch,
        epochs=config["epochs"],
        validate_every=config["validate_every"],
        work_dir=work_dir,
        config=config,
        log=log,
        title=f"{task}: {len(train_set)} training meshes, {len(val_set)} validation meshes",
        best=best,
        best_key=best_key,
        seed=training_seed(config),
        time_budget_s=budget,
        clip_grad_norm=config["clip_grad_norm"],
        on_best=on_best,
    )
    summary = {"epochs_done": result["epochs_done"], "stopped_by_time": result["stopped_by_time"]}
    if not context.is_main:
        return summary
    plain = unwrap_model(model)
    best_state = torch.load(work_dir / "best.pt", map_location="cpu", weights_only=True)
    plain.load_state_dict(best_state["model"])
    plain.eval()
    train_records, val_records, skipped = records
    rows = log.rows()
    summary.update(
        {
            "task": task,
            "trained_at": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
            "data": {
                "data_dir": config["data_dir"],
                "split_file": config["split"],
                "train_characters": sorted({r["character"] for r in train_records}),
                "validation_characters": sorted({r["character"] for r in val_records}),
                "train_samples": len(train_records),
                "train_meshes": len(train_set),
                "validation_meshes": len(val_set),
                "skipped": skipped,
                "train_rows_subsampled": sum(not r["all_rows"] for r in train_records),
                "validation_rows_subsampled": sum(not r["all_rows"] for r in val_records),
                "mean_cage_vertices": float(np.mean([r["cage_vertices"] for r in train_records])),
            },
            "hyper_parameters": {k: v for k, v in config.items() if k not in ("resume", "ship")},
            "preprocess_seconds": round(preprocess_seconds, 1),
            "train_seconds": round(sum(row.get("seconds", 0.0) for row in rows), 1),
            "best_epoch": result["best"]["epoch"],
            "hardware": hardware_description(context),
            "curve": {
                "epoch": [int(row["epoch"]) for row in rows],
                "train_loss": [round(row["train_loss"], 6) for row in rows],
            },
        }
    )
    metadata = {
        "training": summary,
        "metrics": {
            "validation": result["best"]["metrics"],
            "note": "held-out validation split, clean rest pose",
        },
    }
    from training.model import export_checkpoint

    checkpoint = work_dir / task
    export_checkpoint(plain, checkpoint, metadata)
    metadata["metrics"]["numpy_parity"] = parity(plain, checkpoint)
    export_checkpoint(plain, checkpoint, metadata)
    summary["metrics"] = metadata["metrics"]
    print(json.dumps({"exported": str(checkpoint), "metrics": metadata["metrics"]}, default=str), flush=True)
    if config["ship"]:
        shipped = REPO_ROOT / "cagenet_engine" / "checkpoints"
        shipped.mkdir(parents=True, exist_ok=True)
        for suffix in (".npz", ".json"):
            shutil.copyfile(checkpoint.with_suffix(suffix), shipped / f"{task}{suffix}")
        print(f"shipped to {shipped}", flush=True)
    return summary
