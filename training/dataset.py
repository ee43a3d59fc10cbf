"""From the split file to what the loop iterates: the characters, their preprocessed samples, the dataset.

`load_split` resolves the split's characters in the character cache; `training_set` builds the training
dataset: a `CageSampleDataset` of every training character, preprocessed before the first epoch, when
each epoch is every mesh once, or, when the run draws its epochs by source (`run_draws`), a
`LazyCharacterDataset` whose `set_epoch` preprocesses the characters an epoch draws first
(`preprocess_characters`, `training.preprocess`, cached on disk). Both serve the samples one mesh at a
time (with the cage-offset draw per epoch), read from the cache and kept in memory within a byte
budget. `mesh_logits` maps a network's outputs on the cage (or, without a cage, on the mesh itself) to
the sample's stored mesh rows; `step_rows` draws the rows of one step.
"""

from __future__ import annotations

import dataclasses
from collections import Counter, OrderedDict
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import Dataset

from training.config import TrainConfig
from training.device import DistributedContext

LOADED_BYTES_BUDGET = 3 * 2**30  # loaded samples a dataset keeps in memory, in bytes (the least recent go)


class CageSampleDataset(Dataset):
    """Preprocessed samples (records of `training.preprocess`) as a map-style dataset, one item per mesh.

    Parameters
    ----------
    groups : list of list of dict
        One group per mesh variant: its samples at each cage offset eps. Item i draws one member of group
        i per epoch (the cage-offset augmentation; a group of one is always that sample), seeded by
        (seed, epoch, keys[i]) so every DDP rank and a resumed run draw the same.
    seed : int
    device : torch.device
    operators_to_torch : callable
        ``CageOperators -> whatever the model takes as operators`` (from `training.model`).
    k : int
        Eigenpairs; the operators are re-read from the preprocessing cache (`cache_dir`/operators).
    cache_dir : Path
        The preprocessing cache root.
    keys : list of tuple of int, optional
        What seeds each group's draw besides (seed, epoch); default (i,) for group i.
    memory_budget : int
        Bytes of loaded items kept in memory (`LOADED_BYTES_BUDGET`): past it the least recently used
        items are dropped (the last one loaded always stays) and read again from the cache, the same
        bit for bit, when drawn again.

    Items are dicts: ``record`` (the preprocess record), ``arrays`` (the sample's numpy arrays, P rows
    excluded), ``tensors`` (float/int torch tensors of the arrays on `device`), ``operators`` and ``mvc``,
    a read-only memory map (r, c) float32 of P's rows, so a step reads only the rows it uses (None for a
    no-cage sample; `mesh_logits` handles both). ``skipped`` lists the characters whose preprocessing
    failed ({"character", "error"}).
    """

    def __init__(
        self,
        groups,
        *,
        seed,
        device,
        operators_to_torch,
        k,
        cache_dir,
        keys=None,
        memory_budget=LOADED_BYTES_BUDGET,
    ):
        if any(not group for group in groups):
            raise ValueError("every group of samples needs at least one preprocessed sample")
        self.groups = [list(group) for group in groups]
        self.keys = [(i,) for i in range(len(self.groups))] if keys is None else [tuple(k) for k in keys]
        if len(self.keys) != len(self.groups):
            raise ValueError(f"{len(self.keys)} keys for {len(self.groups)} groups of samples")
        self.seed = int(seed)
        self.device = device
        self.operators_to_torch = operators_to_torch
        self.k = int(k)
        self.cache_dir = Path(cache_dir)
        self.memory_budget = int(memory_budget)
        self.epoch = 0
        self.skipped: list[dict] = []
        self._loaded: OrderedDict[str, tuple[dict, int]] = OrderedDict()
        self._loaded_bytes = 0

    def __len__(self) -> int:
        return len(self.groups)

    @property
    def records(self) -> list[dict]:
        """Every sample record of the dataset, group by group."""
        return [record for group in self.groups for record in group]

    def description(self) -> str:
        """What the dataset holds, for the curves' title."""
        return f"{len(self)} meshes"

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def drawn_record(self, index: int) -> dict:
        """The record of group `index` that this epoch draws (its cage offset)."""
        group = self.groups[index]
        choice = int(np.random.default_rng([self.seed, self.epoch, *self.keys[index]]).integers(len(group)))
        return group[choice]

    def __getitem__(self, index: int) -> dict:
        return self.load(self.drawn_record(index))

    def load(self, record: dict) -> dict:
        """The item of one record (kept in memory, within `memory_budget`, except the P rows)."""
        path = record["path"]
        if path in self._loaded:
            self._loaded.move_to_end(path)
            cached = self._loaded[path][0]
        else:
            cached = self._read(record)
            size = loaded_bytes(cached)
            self._loaded[path] = (cached, size)
            self._loaded_bytes += size
            while self._loaded_bytes > self.memory_budget and len(self._loaded) > 1:
                _, (_, dropped) = self._loaded.popitem(last=False)
                self._loaded_bytes -= dropped
        mvc = np.load(record["mvc_path"], mmap_mode="r") if record.get("mvc_path") else None
        return dict(cached, mvc=mvc)

    def _read(self, record: dict) -> dict:
        from cagenet_engine import CageOperators

        with np.load(record["path"], allow_pickle=False) as archive:
            arrays = {name: archive[name] for name in archive.files if name != "record_json"}
        if record.get("heat_path"):  # the rows' bone heat weights (PreprocessOptions.heat_prior)
            arrays["heat"] = np.load(record["heat_path"])
        operators = CageOperators.compute(
            arrays["cage_vertices"],
            arrays["cage_faces"],
            k=self.k,
            cache_dir=self.cache_dir / "operators",
        )
        tensors = {
            name: torch.as_tensor(value, dtype=torch.float32 if value.dtype.kind == "f" else torch.int64).to(
                self.device
            )
            for name, value in arrays.items()
            if value.dtype.kind in "fiu"
        }
        return {
            "record": record,
            "arrays": arrays,
            "tensors": tensors,
            "cage_operators": operators,
            "operators": self.operators_to_torch(operators, self.device),
        }


class LazyCharacterDataset(CageSampleDataset):
    """The training samples of a run that draws its epochs: a dataset over characters whose samples are
    preprocessed when an epoch first draws them.

    Parameters
    ----------
    characters : list of Path
        The training characters (n,) (``Split.train``) that `draws` index.
    draws : callable
        ``draws(epoch) -> (d,) int64`` indices into `characters` (`run_draws`).
    preprocess : callable
        ``preprocess(paths, collective) -> (records, skipped)`` (`preprocess_characters` with the run's
        options); `collective` True on every DDP rank at once.
    group_records : callable
        ``group_records(records of one character) -> list of groups`` (the task's `training_groups`).
    **options
        The `CageSampleDataset` options (seed, device, operators_to_torch, k, cache_dir, memory_budget).

    `set_epoch` preprocesses the drawn characters that this process has not added yet (`prepare`) and
    adds their groups. Group j of character i is keyed (i, j), so its cage-offset draw does not depend on
    the epoch a run started at: a resumed run draws what the uninterrupted one draws. Items are numbered
    in the order they were added; `DrawnCharacterSampler` reaches them through ``group_characters``.
    """

    def __init__(self, characters, draws, preprocess, group_records, **options):
        from training.preprocess import character_name

        super().__init__([], **options)
        self.characters = [Path(path) for path in characters]
        self.names = [character_name(path) for path in self.characters]
        self.draws = draws
        self.preprocess = preprocess
        self.group_records = group_records
        self.group_characters: list[str] = []
        self.added: set[int] = set()

    def description(self) -> str:
        return f"meshes of {len(self.characters)} characters drawn by epoch"

    def set_epoch(self, epoch: int) -> None:
        """Epoch `epoch`'s draw: preprocess its characters not added yet (collective), then its item draw.

        Raises
        ------
        ValueError
            If none of the epoch's drawn characters has a sample.
        """
        super().set_epoch(epoch)
        drawn = self.draws(self.epoch)
        self.prepare(drawn, collective=True)
        names = {self.names[i] for i in drawn}
        if not any(character in names for character in self.group_characters):
            raise ValueError(
                f"epoch {self.epoch} drew {len(names)} characters and none has a training sample; "
                f"errors: {self.skipped[:3]}"
            )

    def prepare_epochs(self, epochs, collective: bool = True) -> None:
        """`prepare` the characters that any of `epochs` draws (``--preprocess-only``; the record)."""
        self.prepare([int(i) for epoch in epochs for i in self.draws(epoch)], collective)

    def prepare(self, indices, collective: bool = True) -> None:
        """Preprocess (or read from the cache) the characters `indices` (into `characters`) not added yet,
        and add their groups. `collective`: every DDP rank calls it at once (the main rank preprocesses in
        the pool, the others then read); False: this process alone (the main rank's record at the end)."""
        new = [i for i in dict.fromkeys(int(i) for i in indices) if i not in self.added]
        if not new:
            return
        records, skipped = self.preprocess([self.characters[i] for i in new], collective)
        by_character: dict[str, list[dict]] = {}
        for record in records:
            by_character.setdefault(record["character"], []).append(record)
        for i in new:
            self.added.add(i)
            for j, group in enumerate(self.group_records(by_character.get(self.names[i], []))):
                self.groups.append(list(group))
                self.keys.append((i, j))
                self.group_characters.append(self.names[i])
        self.skipped.extend(skipped)


def loaded_bytes(value) -> int:
    """Bytes of the numpy arrays, scipy sparse matrices and torch tensors in `value` (dicts, lists and
    dataclasses searched; views counted as their own)."""
    import scipy.sparse

    if isinstance(value, np.ndarray):
        return int(value.nbytes)
    if isinstance(value, torch.Tensor):
        if value.layout != torch.strided:
            return loaded_bytes(value._values()) + loaded_bytes(value._indices())
        return int(value.element_size() * value.nelement())
    if scipy.sparse.issparse(value):
        parts = ("data", "indices", "indptr", "row", "col")
        return sum(int(getattr(value, name).nbytes) for name in parts if hasattr(value, name))
    if isinstance(value, dict):
        return sum(loaded_bytes(v) for v in value.values())
    if isinstance(value, list | tuple):
        return sum(loaded_bytes(v) for v in value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return sum(loaded_bytes(getattr(value, field.name)) for field in dataclasses.fields(value))
    return 0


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
        {character name: its training source (`training.data.split.character_source` of its index
        entry: "anny", "0ad", "stk", "minetest", or "shared" for the shared folder)} and {character name:
        whether it is generated (index "generated")}.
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
    from training.data.split import cache_files, character_source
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
        The character name of each dataset item (a mesh variant group); read at every epoch, so it may
        grow between epochs (`LazyCharacterDataset.group_characters`).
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
        self.group_characters = group_characters
        self.names = list(names)
        self.draws = draws
        self.seed = int(seed)
        self.rank, self.world_size = int(rank), int(world_size)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def epoch_items(self) -> np.ndarray:
        """(s,) int64 dataset items of this epoch, all ranks together (the order depends on the draw, not on
        the items' numbers)."""
        items_of: dict[str, list[int]] = {}
        for item, character in enumerate(self.group_characters):
            items_of.setdefault(character, []).append(item)
        items = [i for d in self.draws(self.epoch) for i in items_of.get(self.names[d], [])]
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


def epoch_sampler(config: TrainConfig, context: DistributedContext, train_set):
    """The sampler of the training loop: without a sampling option, DistributedSampler over every mesh
    (the old order); with one, `DrawnCharacterSampler` over the draws of `train_set`, a
    `LazyCharacterDataset` (`training_set`)."""
    from training.device import make_sampler

    if not config.samples_by_source:
        return make_sampler(train_set, context, config.training_seed)
    if not isinstance(train_set, LazyCharacterDataset):
        raise TypeError("a run that draws its epochs needs the LazyCharacterDataset of training_set")
    return DrawnCharacterSampler(
        train_set.group_characters,
        train_set.names,
        train_set.draws,
        config.training_seed,
        rank=context.rank,
        world_size=context.world_size,
    )


def preprocess_options(config: TrainConfig, *, train_eps, validation_eps, **task_options):
    """(training, validation) `training.preprocess.PreprocessOptions` of a run.

    Training samples: cages at each of `train_eps` (one sample per mesh variant without a cage) around
    the rest pose and ``posed_variants`` posed wild copies, at most ``max_rows`` rows. Validation
    samples: the rest pose alone at `validation_eps`, at most ``validation_rows`` rows. `task_options` are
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
        options, eps_values=tuple(validation_eps), posed_variants=0, stylised_variants=0,
        primitive_variants=0, max_rows=config.validation_rows,
    )
    return options, validation


def preprocess_characters(
    paths: list[Path], options, config: TrainConfig, context: DistributedContext, collective: bool = True
) -> tuple[list[dict], list[dict]]:
    """Preprocess the characters `paths` (or read their samples from ``config.cache_dir``): (records,
    skipped: [{"character", "error"}]).

    `collective`: every DDP rank calls at once; the main rank preprocesses in the pool (``--workers``),
    the others wait and then read the cache. False: this process alone, in the pool. Samples already in
    the cache (from an earlier run or session, either task: cages and operators are keyed on content,
    `training.preprocess`) are read, not recomputed.
    """
    from training import preprocess

    log = print if context.is_main else (lambda message: None)
    log(f"preprocess {options.task}: {len(paths)} characters (samples in the cache are read)")
    if context.is_main or not collective:
        records = preprocess.preprocess_all(paths, options, config.cache_dir, workers=config.workers, log=log)
    if collective and context.distributed:
        dist.barrier()
    if collective and not context.is_main:
        records = preprocess.preprocess_all(paths, options, config.cache_dir, workers=1, log=lambda m: None)
    skipped = [r for r in records if "error" in r]
    for record in skipped:
        log(f"skipped {record['character']}: {record['error']}")
    return [r for r in records if "error" not in r], skipped


def training_set(
    config: TrainConfig, split: Split, options, group_records, context: DistributedContext
) -> CageSampleDataset:
    """The training dataset of a run, built from the split.

    Without a sampling option every epoch is every training mesh, so every training character is
    preprocessed now and the dataset is a `CageSampleDataset` of ``group_records(records)`` (the old
    order). With one (`run_draws`), a `LazyCharacterDataset`: nothing is preprocessed yet, each epoch
    preprocesses the characters it draws first (``--preprocess-only``:
    `LazyCharacterDataset.prepare_epochs` of every epoch). `options` is the training
    `training.preprocess.PreprocessOptions`.

    Raises
    ------
    ValueError
        Preprocessing left no training sample (without a sampling option).
    """
    kwargs = dataset_options(config, context)

    def preprocess(paths, collective=True):
        return preprocess_characters(paths, options, config, context, collective=collective)

    if not config.samples_by_source:
        records, skipped = preprocess(split.train)
        if not records:
            raise ValueError(f"preprocessing left no training samples; errors: {skipped[:3]}")
        train_set = CageSampleDataset(group_records(records), **kwargs)
        train_set.skipped = skipped
        return train_set
    draws = run_draws(config, split)
    if context.is_main:
        pool, sources, generated = draw_pool(config, split)
        shares = stratum_shares(sources, generated, config.source_weights, config.max_generated_share)
        described = {f"{s}{' (generated)' if g else ''}": round(v, 4) for (s, g), v in shares.items()}
        n_draws = config.samples_per_epoch or len(pool)
        print(f"each epoch draws {n_draws} training characters, by source: {described}", flush=True)
    return LazyCharacterDataset(split.train, draws.__getitem__, preprocess, group_records, **kwargs)
