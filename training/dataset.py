"""From the split file to what the loop iterates: the characters, their preprocessed samples, the dataset.

`load_split` resolves the split's characters in the character cache, `preprocess_split` turns them into
samples (`training.preprocess`, cached on disk), and `CageSampleDataset` serves the samples one mesh at
a time (with the cage-offset draw per epoch). `mesh_logits` maps a network's outputs on the cage (or,
without a cage, on the mesh itself) to the sample's stored mesh rows; `step_rows` draws the rows of one
step.
"""

from __future__ import annotations

import dataclasses
from collections import Counter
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
        {character name (`training.preprocess.character_name`, a preprocess record's "character"): split
        id (the character's path relative to its source, e.g. "kaykit/Knight.glb" or "anny/...")}, for
        every file above.
    sources, generated : dict
        {character name: its source (index entry "source"; "shared" for the shared folder's entries,
        which carry none)} and {character name: whether it is generated (index "generated")}.
    humanoid : frozenset or None
        Names of the characters the split file lists as humanoid (its "humanoid" list), None when it has
        no such list: a segmentation run draws its epochs from these (the others give no sample).
    """

    train: list[Path]
    validation: list[Path]
    test: list[Path]
    ids: dict[str, str]
    sources: dict[str, str] = dataclasses.field(default_factory=dict)
    generated: dict[str, bool] = dataclasses.field(default_factory=dict)
    humanoid: frozenset[str] | None = None

    def train_strata(self) -> tuple[list[str], list[str], list[bool]]:
        """(names, sources, generated) of the training characters, in split order."""
        from training.preprocess import character_name

        names = [character_name(path) for path in self.train]
        return names, [self.sources[n] for n in names], [self.generated[n] for n in names]


def load_split(config: TrainConfig) -> Split:
    """The characters of `config.split` in `config.data_dir`, checked to be there.

    The split (`training/split.json`, written by `training.data.split`) lists characters by their path
    relative to the source data folder; `training.data.split.cache_files` resolves them in the character
    cache and refuses a cache that lacks any of them. ``limit`` N keeps the first N of train and of
    validation (smoke runs); ``limit_per_source`` N keeps N training characters of each source
    (`per_source_subset`).
    """
    from training.data.build import load_index
    from training.data.split import cache_files
    from training.data.split import load_split as read_split_file
    from training.preprocess import character_name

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
    pairs = [
        (character_name(path), name)
        for part, paths in resolved.items()
        for name, path in zip(names[part], paths, strict=True)
    ]
    ids = dict(pairs)
    if len(ids) < len(pairs):
        twice = [n for n, count in Counter(n for n, _ in pairs).items() if count > 1]
        raise ValueError(f"{split_path}: characters {twice[:3]} appear under one name more than once")
    index = load_index(data_dir)
    sources = {name: character_source(index.get(split_id, {})) for name, split_id in ids.items()}
    generated = {name: bool(index.get(split_id, {}).get("generated")) for name, split_id in ids.items()}
    if config.limit_per_source:
        train_sources = [sources[character_name(path)] for path in resolved["train"]]
        keep = per_source_subset(train_sources, config.limit_per_source, config.seed)
        resolved["train"] = [path for path, kept in zip(resolved["train"], keep, strict=True) if kept]
    if config.limit:
        resolved["train"] = resolved["train"][: config.limit]
        resolved["validation"] = resolved["validation"][: config.limit]
    if not resolved["train"] or not resolved["validation"]:
        raise ValueError(f"{split_path} with {data_dir}: no training or validation characters")
    humanoid = None
    if "humanoid" in names:
        humanoid_ids = set(names["humanoid"])
        humanoid = frozenset(name for name, split_id in ids.items() if split_id in humanoid_ids)
    return Split(**resolved, ids=ids, sources=sources, generated=generated, humanoid=humanoid)


def per_source_subset(sources: list[str], limit: int, seed: int) -> np.ndarray:
    """(n,) bool: at most `limit` characters of each source, a seeded random choice (split order kept).

    Each source's characters are ranked by a permutation seeded by (seed, source) and the first `limit`
    ranks kept, so a larger limit keeps a superset (the cache warmed for N serves every run up to N)
    and the choice spreads over the source instead of taking its first families in split order.
    """
    sources = list(sources)
    keep = np.zeros(len(sources), dtype=bool)
    for source in sorted(set(sources)):
        members = np.flatnonzero(np.array([s == source for s in sources]))
        ranks = np.random.default_rng([int(seed), *source.encode()]).permutation(len(members))
        keep[members[ranks < limit]] = True
    return keep


def character_source(entry: dict) -> str:
    """The source of a character-cache index entry: its "source", or "shared" (the shared folder's entries
    were built before the field existed)."""
    return str(entry.get("source") or "shared")


SAMPLER_STREAM = 0x5A3D  # keeps the epoch draws' generator apart from the other (seed, ...) streams


def stratum_shares(
    sources: list[str],
    generated: list[bool],
    weights: dict[str, float],
    max_generated_share: float | None = None,
) -> dict[tuple[str, bool], float]:
    """{(source, generated): share of an epoch's draws} of the characters `sources` / `generated` (n,).

    Each source named in `weights` gets its weight; the sources not named share the rest in proportion
    to their character counts. Within a source the share splits in proportion to the counts of its
    generated and artist-made characters. With `max_generated_share` F, if the generated strata would
    get more than F in all, they are scaled down to F and the others scaled up to 1 - F. Strata of share
    0 are left out. The shares add up to 1.

    Raises
    ------
    ValueError
        A named source with no character, named weights that leave a share for no unnamed source (or add
        up to more than 1), or a cap that no artist-made character could fill.
    """
    counts = Counter(zip(sources, generated, strict=True))
    per_source = Counter(sources)
    if not per_source:
        raise ValueError("no training characters to draw from")
    unknown = sorted(set(weights) - set(per_source))
    if unknown:
        raise ValueError(
            f"--source-weights names {unknown}, which have no training character; the sources are "
            f"{sorted(per_source)}"
        )
    named = float(sum(weights.values()))
    if named > 1.0 + 1e-9:
        raise ValueError(f"--source-weights add up to {named:g} > 1")
    unnamed = {source: count for source, count in per_source.items() if source not in weights}
    if not unnamed and abs(named - 1.0) > 1e-6:
        raise ValueError(
            f"--source-weights name every source ({sorted(per_source)}) but add up to {named:g}, not 1"
        )
    rest = max(0.0, 1.0 - named)
    share_of_source = dict(weights)
    total_unnamed = sum(unnamed.values())
    share_of_source.update({s: rest * count / total_unnamed for s, count in unnamed.items()})
    shares = {
        (source, flag): share_of_source[source] * count / per_source[source]
        for (source, flag), count in counts.items()
    }
    if max_generated_share is not None:
        synthetic = sum(share for (_, flag), share in shares.items() if flag)
        if synthetic > max_generated_share:
            artist = 1.0 - synthetic
            if artist <= 0.0:
                raise ValueError(
                    f"--max-generated-share {max_generated_share:g}: every character that can be drawn is "
                    "generated; give a weight to a source of artist-made characters"
                )
            scale = {True: max_generated_share / synthetic, False: (1.0 - max_generated_share) / artist}
            shares = {(source, flag): share * scale[flag] for (source, flag), share in shares.items()}
    return {key: share for key, share in sorted(shares.items()) if share > 0.0}


def draw_epoch(
    sources: list[str],
    generated: list[bool],
    n_draws: int,
    seed: int,
    epoch: int,
    weights: dict[str, float] | None = None,
    max_generated_share: float | None = None,
) -> np.ndarray:
    """(n_draws,) int64 indices into the characters (n,) that epoch `epoch` trains on, in training order.

    Each stratum (source, generated) of `stratum_shares` gets its quota of the `n_draws` (largest
    remainders, so the counts match the shares to within one draw); a stratum's quota takes its
    characters in a seeded random order, without repetition until every one of them was taken. The
    draw depends only on the arguments (seed, epoch and the characters), so every DDP rank and a resumed
    run draw the same.
    """
    if n_draws < 1:
        raise ValueError(f"an epoch must draw at least one character, got {n_draws}")
    shares = stratum_shares(sources, generated, weights or {}, max_generated_share)
    keys = list(shares)
    exact = np.array([shares[key] for key in keys]) * n_draws
    quotas = np.floor(exact).astype(np.int64)
    remainders = np.argsort(-(exact - quotas), kind="stable")
    quotas[remainders[: n_draws - int(quotas.sum())]] += 1
    rng = np.random.default_rng([int(seed), SAMPLER_STREAM, int(epoch)])
    members = {key: [] for key in keys}
    for index, key in enumerate(zip(sources, generated, strict=True)):
        if key in members:
            members[key].append(index)
    drawn = []
    for key, quota in zip(keys, quotas, strict=True):
        if quota == 0:  # a share below one draw in n_draws
            continue
        stratum = np.asarray(members[key], dtype=np.int64)
        rounds = -(-int(quota) // len(stratum))
        drawn.append(np.concatenate([rng.permutation(stratum) for _ in range(rounds)])[:quota])
    order = np.concatenate(drawn) if drawn else np.zeros(0, np.int64)
    return rng.permutation(order).astype(np.int64)


def draw_pool(config: TrainConfig, split: Split) -> tuple[np.ndarray, list[str], list[bool]]:
    """(indices into ``split.train`` (p,) int64, their sources, their generated flags) that a run's
    epochs draw from: every training character, for segmentation only the split's humanoids (when the
    split lists them; the others give no segmentation sample)."""
    names, sources, generated = split.train_strata()
    pool = np.arange(len(names), dtype=np.int64)
    if config.task == "seg" and split.humanoid is not None:
        pool = pool[np.array([name in split.humanoid for name in names], dtype=bool)]
        if not len(pool):
            raise ValueError("no humanoid training character in the split: nothing to segment")
    return pool, [sources[i] for i in pool], [generated[i] for i in pool]


def run_draws(config: TrainConfig, split: Split) -> dict[int, np.ndarray]:
    """{epoch: `draw_epoch` indices into ``split.train``} of every epoch of the run (1 .. epochs), drawn
    from `draw_pool`; empty when the run does not sample by source (every mesh once per epoch, the old
    behaviour)."""
    if not config.samples_by_source:
        return {}
    pool, sources, generated = draw_pool(config, split)
    n_draws = config.samples_per_epoch or len(pool)
    return {
        epoch: pool[
            draw_epoch(
                sources,
                generated,
                n_draws,
                config.training_seed,
                epoch,
                config.source_weights,
                config.max_generated_share,
            )
        ]
        for epoch in range(1, config.epochs + 1)
    }


class DrawnCharacterSampler:
    """The indices of a `CageSampleDataset` that an epoch of `draw_epoch` visits, for one DDP rank.

    Parameters
    ----------
    group_characters : list of str
        The character name of each dataset item (a mesh variant group).
    names : list of str
        The training characters (n,) that `draws` index.
    draws : callable
        ``draws(epoch) -> (d,) int64`` indices into `names` (`draw_epoch`).
    seed : int
        Seeds the order of the items within an epoch (with the epoch).
    rank, world_size : int
        This rank's share: every world_size-th item, the list padded by its head to a multiple of
        world_size so that all ranks take the same number of steps (as DistributedSampler does).

    Each drawn character contributes all its mesh variants (a character drawn twice, twice); a drawn
    character without samples (a segmentation run on a non-humanoid, or one that failed preprocessing)
    contributes none.
    """

    def __init__(self, group_characters, names, draws, seed, rank=0, world_size=1):
        self.items_of = {}
        for item, character in enumerate(group_characters):
            self.items_of.setdefault(character, []).append(item)
        self.names = list(names)
        self.draws = draws
        self.seed = int(seed)
        self.rank, self.world_size = int(rank), int(world_size)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def epoch_items(self) -> np.ndarray:
        """(s,) int64 dataset items of this epoch, all ranks together."""
        items = [i for d in self.draws(self.epoch) for i in self.items_of.get(self.names[d], [])]
        rng = np.random.default_rng([self.seed, SAMPLER_STREAM + 1, self.epoch])
        return rng.permutation(np.asarray(items, dtype=np.int64))

    def __iter__(self):
        items = self.epoch_items()
        if len(items) % self.world_size:
            padding = self.world_size - len(items) % self.world_size
            items = np.concatenate([items, np.resize(items, padding)])
        return iter(items[self.rank :: self.world_size].tolist())

    def __len__(self) -> int:
        return -(-len(self.epoch_items()) // self.world_size)


def epoch_sampler(config: TrainConfig, context: DistributedContext, train_set: CageSampleDataset):
    """The sampler of the training loop: without a sampling option, DistributedSampler over every mesh
    (the old order); with one, `DrawnCharacterSampler` over `run_draws`' characters."""
    from training.device import make_sampler

    if not config.samples_by_source:
        return make_sampler(train_set, context, config.training_seed)
    split = load_split(config)
    draws = run_draws(config, split)
    names, _, _ = split.train_strata()
    if context.is_main:
        pool, sources, generated = draw_pool(config, split)
        shares = stratum_shares(sources, generated, config.source_weights, config.max_generated_share)
        described = {f"{s}{' (generated)' if g else ''}": round(v, 4) for (s, g), v in shares.items()}
        n_draws = config.samples_per_epoch or len(pool)
        print(f"each epoch draws {n_draws} training characters, by source: {described}", flush=True)
    return DrawnCharacterSampler(
        [group[0]["character"] for group in train_set.groups],
        names,
        draws.__getitem__,
        config.training_seed,
        rank=context.rank,
        world_size=context.world_size,
    )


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
    cache). Returns (train records, validation records, skipped: [{"character", "error"}]).

    A run that samples by source (`run_draws`) preprocesses only the training characters that one of its
    epochs draws. Samples already in ``config.cache_dir`` (from an earlier run or session, either task:
    cages and operators are keyed on content, `training.preprocess`) are read, not recomputed.
    """
    from training import preprocess

    draws = run_draws(config, split)
    if draws:  # only the characters some epoch of the run draws
        drawn = set(np.concatenate(list(draws.values())).tolist())
        split = dataclasses.replace(split, train=[p for i, p in enumerate(split.train) if i in drawn])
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
