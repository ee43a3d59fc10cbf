"""Where a training process runs: seeding, the device, and DistributedDataParallel.

Single process (``python -m training.train skin``) and several processes (``torchrun --nproc_per_node=N
-m training.train skin``) run the same code: `setup_distributed` reads the environment torchrun sets
(RANK, WORLD_SIZE, LOCAL_RANK), starts a process group only when WORLD_SIZE > 1 (NCCL on CUDA, gloo on
the CPU), and the loop always draws samples through a `torch.utils.data.DistributedSampler` (`make_sampler`),
which with one replica is a seeded shuffle. Gradients are averaged across processes by
`torch.nn.parallel.DistributedDataParallel`; nothing here reimplements collective communication.
"""

from __future__ import annotations

import dataclasses
import datetime
import os
import random

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import Dataset, DistributedSampler

# The other ranks wait at a barrier while the main rank preprocesses (before the first epoch, and in a
# run that draws its epochs at every epoch that draws new characters): NCCL's default of 10 minutes
# would end a run whose epoch preprocesses more than that.
COLLECTIVE_TIMEOUT = datetime.timedelta(hours=3)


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
        dist.init_process_group(
            backend="nccl" if chosen.type == "cuda" else "gloo", timeout=COLLECTIVE_TIMEOUT
        )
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


def all_reduce_mean(values: dict[str, float], context: DistributedContext) -> dict[str, float]:
    """Average scalar logs (sums and counts handled by the caller) over ranks; identity without DDP."""
    if not context.distributed:
        return dict(values)
    keys = sorted(values)
    tensor = torch.tensor([values[k] for k in keys], dtype=torch.float64)
    dist.all_reduce(tensor, op=dist.ReduceOp.SUM)
    return {k: float(v) / context.world_size for k, v in zip(keys, tensor.tolist(), strict=True)}


def any_rank(flag: bool, context: DistributedContext) -> bool:
    """True on every rank when `flag` is true on any (so all ranks stop after the same epoch)."""
    if not context.distributed:
        return flag
    tensor = torch.tensor([1.0 if flag else 0.0])
    dist.all_reduce(tensor, op=dist.ReduceOp.MAX)
    return bool(tensor.item() > 0)
