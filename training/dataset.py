"""From the split file to what the loop iterates: the characters, their preprocessed samples, the dataset.

`load_split` resolves the split's characters in the character cache, `preprocess_split` turns them into
samples (`training.preprocess`, cached on disk), and `CageSampleDataset` serves the samples one mesh at
a time (with the cage-offset draw per epoch). `mesh_logits` maps a network's outputs on the cage (or,
without a cage, on the mesh itself) to the sample's stored mesh rows; `step_rows` draws the rows of one
step.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import Dataset

from training.config import TrainConfig
from training.device import DistributedContext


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


def dataset_options(config: TrainConfig, context: DistributedContext) -> dict:
    """Keyword arguments of `CageSampleDataset` for this run: seed, device, torch operators, k, cache."""
    from training.model import TorchOperators

    def to_torch(operators, device):
        return TorchOperators.from_numpy(operators, device=device)

    return dict(
        seed=config.training_seed,
        device=context.device,
        operators_to_torch=to_torch,
        k=config.k,
        cache_dir=config.cache_dir,
    )


@dataclasses.dataclass(frozen=True)
class Split:
    """The characters of a run, as cache files.

    Attributes
    ----------
    train, validation, test : list of Path
        Character ``.npz`` files of each subset, in split order.
    ids : dict
        {cache file stem (a preprocess record's "character"): split id (the character's path relative
        to its source, e.g. "kaykit/Knight.glb" or "anny/..."), for every file above.
    """

    train: list[Path]
    validation: list[Path]
    test: list[Path]
    ids: dict[str, str]


def load_split(config: TrainConfig) -> Split:
    """The characters of `config.split` in `config.data_dir`, checked to be there.

    The split (`training/split.json`, written by `training.data.split`) lists characters by their path
    relative to the source data folder; `training.data.split.cache_files` resolves them in the character
    cache and refuses a cache that lacks any of them. ``limit`` N keeps the first N of train and of
    validation (smoke runs).
    """
    from training.data.split import cache_files
    from training.data.split import load_split as read_split_file

    split_path, data_dir = config.split, config.data_dir
    if not data_dir.is_dir():
        raise ValueError(
            f"--data-dir {data_dir} does not exist: build the character cache with "
            "`python -m training.data.build --data <characters folder> --cache <cache folder>` and pass it"
        )
    if not split_path.is_file():
        raise ValueError(f"--split {split_path} does not exist; pass the split file (training/split.json)")
    names = read_split_file(split_path)
    resolved = {part: cache_files(data_dir, part, split_path) for part in ("train", "validation", "test")}
    # cache_files keeps the split's order and refuses a missing character, so the lists pair up
    ids = {
        path.stem: name
        for part, paths in resolved.items()
        for name, path in zip(names[part], paths, strict=True)
    }
    if config.limit:
        resolved["train"] = resolved["train"][: config.limit]
        resolved["validation"] = resolved["validation"][: config.limit]
    if not resolved["train"] or not resolved["validation"]:
        raise ValueError(f"{split_path} with {data_dir}: no training or validation characters")
    return Split(**resolved, ids=ids)


def preprocess_options(config: TrainConfig, *, train_eps, validation_eps, **task_options):
    """(training, validation) `training.preprocess.PreprocessOptions` of a run.

    Training samples: cages at each of `train_eps` (one sample per mesh variant without a cage) around
    the rest pose and ``posed_variants`` posed wild copies, at most ``max_rows`` rows. Validation
    samples: the rest pose at `validation_eps`, at most ``validation_rows`` rows. `task_options` are
    the task's own fields of `PreprocessOptions`.
    """
    from training import preprocess

    options = preprocess.PreprocessOptions(
        task=config.task,
        eps_values=tuple(train_eps),
        cage_faces=config.cage_faces,
        max_cage_faces=config.max_cage_faces,
        k=config.k,
        max_rows=config.max_rows,
        posed_variants=config.posed_variants,
        seed=config.seed,
        surface="mesh" if config.no_cage else "cage",
        **task_options,
    )
    validation = dataclasses.replace(
        options, eps_values=tuple(validation_eps), posed_variants=0, max_rows=config.validation_rows
    )
    return options, validation


def preprocess_split(
    split: Split, options, validation_options, config: TrainConfig, context: DistributedContext
):
    """Preprocess the training and validation characters (main rank in a pool; the others then read the
    cache). Returns (train records, validation records, skipped: [{"character", "error"}])."""
    from training import preprocess

    cache_dir = config.cache_dir
    log = print if context.is_main else (lambda message: None)
    if context.is_main:
        preprocess.preprocess_all(split.train, options, cache_dir, workers=config.workers, log=log)
        preprocess.preprocess_all(
            split.validation, validation_options, cache_dir, workers=config.workers, log=log
        )
    if context.distributed:
        dist.barrier()
    train = preprocess.preprocess_all(split.train, options, cache_dir, workers=1, log=lambda m: None)
    val = preprocess.preprocess_all(
        split.validation, validation_options, cache_dir, workers=1, log=lambda m: None
    )
    skipped = [r for r in train + val if "error" in r]
    for record in skipped:
        log(f"skipped {record['character']}: {record['error']}")
    train = [r for r in train if "error" not in r]
    val = [r for r in val if "error" not in r]
    if not train or not val:
        raise ValueError(f"preprocessing left no training or validation samples; errors: {skipped[:3]}")
    return train, val, skipped
