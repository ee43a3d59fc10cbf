"""The configuration of a training run: one typed object per task, and the command line that fills it.

`SkinConfig` and `SegConfig` share the options of `TrainConfig` (data, where the run writes, devices,
seeds, budgets) and add their own. Options whose value differs between the fast CPU run and the
paper's configuration default to None and are filled from the class's `CPU_PRESET`, or with
``paper=True`` (``--paper``) from its `PAPER_PRESET`; an explicit value always wins.

`parse` turns ``python -m training.train {skin,seg} [options]`` into the config; on the command line an
option not given takes the field's default, so the defaults live in one place (the fields).
`TrainConfig.as_dict` is the JSON form that goes into the resume file and the checkpoint metadata
("hyper_parameters"), with the same keys and values the scripts always wrote.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from pathlib import Path
from typing import ClassVar

from cagenet_engine.specification import SEG_INPUTS

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_WORK_DIR = REPO_ROOT / "out" / "training"
# Where `python -m training.data.build --cache out/characters` writes the character cache (out/ is
# ignored by git); $CAGENET_CHARACTER_CACHE or --data-dir point elsewhere.
DEFAULT_DATA_DIR = Path(os.environ.get("CAGENET_CHARACTER_CACHE", REPO_ROOT / "out" / "characters"))
DEFAULT_SPLIT = REPO_ROOT / "training" / "split.json"


@dataclasses.dataclass(kw_only=True)
class TrainConfig:
    """Options of both tasks (each field is the command-line option of the same name, ``_`` as ``-``).

    Attributes
    ----------
    data_dir : Path
        The character cache (`python -m training.data.build`).
    split : Path
        The train/validation/test split file (`training/split.json`).
    work_dir : Path
        Logs, curves, resume state and the exported checkpoint; None: out/training/<task>, with
        ``no_cage`` out/training/<task>_nocage.
    no_cage : bool
        The paper's baseline: DiffusionNet on the (wild) mesh itself, no cage and no MVC.
    cache_dir : Path
        The preprocessing cache (cages, operators, MVC rows); None: <work_dir>/../cache.
    paper : bool
        Fill the preset options from `PAPER_PRESET` instead of `CPU_PRESET`.
    resume : Path or None
        Resume file to continue from; "auto" is <work_dir>/last.pt.
    seed, train_seed : int, int or None
        `seed` seeds the preprocessing and, unless `train_seed` is given, the training itself.
    device : str
        "auto", "cpu", "cuda" or "cuda:i" (`training.device.choose_device`).
    threads, workers : int
        Torch CPU threads (0: torch's default); preprocessing processes.
    clip_grad_norm : float
        Gradient norm clipped to before each step (0: off).
    k : int
        Eigenpairs of the operators.
    limit : int
        Use only the first N training and N validation characters (0: all).
    validation_rows, validate_every : int
        Vertex cap of a validation mesh; epochs between validations.
    time_budget_min : float
        Stop after the epoch that passes this many minutes (0: no limit).
    source_weights : dict
        {source: share of an epoch's drawn training characters} (``--source-weights anny=0.3,0ad=0.3``);
        sources not named share the rest in proportion to their character counts. A character's source
        is its index entry's "source" ("shared" for the shared folder's entries, which carry none).
    max_generated_share : float or None
        Generated characters (index "generated": true) make at most this share of an epoch's draws.
    samples_per_epoch : int
        Training characters drawn per epoch (0: as many as there are; segmentation draws from the
        split's humanoids). With none of these three options
        the epoch is the old one: every training mesh once, in DistributedSampler's seeded order; with
        any of them the epoch is `training.dataset.draw_epoch` (every mesh variant of each drawn
        character, in a seeded order), and only the characters some epoch of the run draws are
        preprocessed.
    limit_per_source : int
        Keep only N training characters of each source, a choice seeded by `seed` that grows by
        inclusion with N (`training.dataset.per_source_subset`; 0: all); with ``preprocess_only`` it
        warms the cache source by source.
    preprocess_only, ship : bool
        Stop after filling the preprocessing cache; copy the checkpoint to cagenet_engine/checkpoints/.
    init_from : Path or None
        Start from the weights of this engine checkpoint ('NAME' of NAME.npz + NAME.json, e.g. the
        shipped cagenet_engine/checkpoints/skin) instead of a fresh initialisation: fine-tuning. Its
        kind and architecture must be the run's.
    lr, epochs, halve_every, cage_faces, max_cage_faces, max_rows, posed_variants
        The preset options of both tasks (learning rate, its halving period in epochs, cage face budget
        and its ceiling, stored rows per mesh, posed copies per character).
    """

    TASK: ClassVar[str]
    DESCRIPTION: ClassVar[str]
    CPU_PRESET: ClassVar[dict]
    PAPER_PRESET: ClassVar[dict]
    # AdamW decay of the weight matrices; a class constant (plain Adam) where the task has no option
    weight_decay: ClassVar[float] = 0.0

    data_dir: Path = DEFAULT_DATA_DIR
    split: Path = DEFAULT_SPLIT
    work_dir: Path | None = None
    no_cage: bool = False
    cache_dir: Path | None = None
    paper: bool = False
    resume: Path | None = None
    seed: int = 0
    train_seed: int | None = None
    device: str = "auto"
    threads: int = 0
    workers: int = 2
    clip_grad_norm: float = 1.0
    k: int = 128
    limit: int = 0
    validation_rows: int = 20000
    validate_every: int = 2
    time_budget_min: float = 0.0
    source_weights: dict[str, float] = dataclasses.field(default_factory=dict)
    max_generated_share: float | None = None
    samples_per_epoch: int = 0
    limit_per_source: int = 0
    preprocess_only: bool = False
    ship: bool = False
    init_from: Path | None = None
    lr: float | None = None
    epochs: int | None = None
    halve_every: int | None = None
    cage_faces: int | None = None
    max_cage_faces: int | None = None
    max_rows: int | None = None
    posed_variants: int | None = None

    def __post_init__(self):
        for name, value in (self.PAPER_PRESET if self.paper else self.CPU_PRESET).items():
            if getattr(self, name) is None:
                setattr(self, name, value)
        self.data_dir, self.split = Path(self.data_dir), Path(self.split)
        if self.work_dir is None:
            self.work_dir = DEFAULT_WORK_DIR / (self.TASK + ("_nocage" if self.no_cage else ""))
        self.work_dir = Path(self.work_dir)
        self.cache_dir = self.work_dir.parent / "cache" if self.cache_dir is None else Path(self.cache_dir)
        if self.resume == "auto":
            self.resume = self.work_dir / "last.pt"
        elif self.resume is not None:
            self.resume = Path(self.resume)
        if isinstance(self.source_weights, str):
            self.source_weights = parse_source_weights(self.source_weights)
        self.source_weights = {str(k): float(v) for k, v in dict(self.source_weights).items()}
        if any(not 0.0 <= v <= 1.0 for v in self.source_weights.values()):
            raise ValueError(f"--source-weights shares must lie in [0, 1], got {self.source_weights}")
        if sum(self.source_weights.values()) > 1.0 + 1e-9:
            raise ValueError(
                f"--source-weights add up to {sum(self.source_weights.values()):g} > 1: they are shares of "
                "an epoch's draws"
            )
        if self.max_generated_share is not None and not 0.0 <= self.max_generated_share <= 1.0:
            raise ValueError(f"--max-generated-share must lie in [0, 1], got {self.max_generated_share}")
        if self.samples_per_epoch < 0 or self.limit_per_source < 0:
            raise ValueError("--samples-per-epoch and --limit-per-source must be >= 0 (0: all characters)")
        if self.no_cage and self.ship:
            raise ValueError(
                "--ship with --no-cage: the no-cage network is the evaluation's baseline and the engine runs "
                f"networks on cages; drop --ship (training/evaluate.py reads <work-dir>/{self.TASK}.npz)"
            )

    @property
    def samples_by_source(self) -> bool:
        """Whether an epoch is drawn by `training.dataset.draw_epoch` (any sampling option given) rather
        than being every training mesh once."""
        return bool(self.source_weights or self.max_generated_share is not None or self.samples_per_epoch)

    @property
    def task(self) -> str:
        """ "skin" or "seg"."""
        return self.TASK

    @property
    def training_seed(self) -> int:
        """The seed of the training itself (initial weights, sample order, draws): train_seed, else seed."""
        return self.seed if self.train_seed is None else int(self.train_seed)

    def as_dict(self) -> dict:
        """JSON-ready {option: value} with "task": paths as strings, tuples as lists."""

        def plain(value):
            if isinstance(value, Path):
                return str(value)
            return list(value) if isinstance(value, tuple) else value

        fields = {f.name: plain(getattr(self, f.name)) for f in dataclasses.fields(self)}
        return {"task": self.TASK, **fields}

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        """The command-line options of both tasks (their defaults are the fields')."""
        default = _field_defaults(cls)
        work = DEFAULT_WORK_DIR / cls.TASK
        parser.add_argument(
            "--data-dir",
            type=Path,
            help="character cache (python -m training.data.build_all); "
            f"default $CAGENET_CHARACTER_CACHE or {default['data_dir']}",
        )
        parser.add_argument(
            "--split", type=Path, help=f"train/validation/test split (default {default['split']})"
        )
        parser.add_argument(
            "--work-dir",
            type=Path,
            help=f"logs, curves, resume state and the exported checkpoint (default {work}, "
            f"with --no-cage {work}_nocage)",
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
            help="continue from a resume file (default <work-dir>/last.pt)",
        )
        parser.add_argument(
            "--seed",
            type=int,
            help="seeds the preprocessing (posed variants, row subsets: a new seed fills a new cache) and, "
            f"unless --train-seed is given, the training (default {default['seed']})",
        )
        parser.add_argument(
            "--train-seed",
            type=int,
            help="seed of the initial weights, the sample order, cage-offset draws and per-step subsets "
            "only (default: --seed); varies the training without new preprocessing",
        )
        parser.add_argument("--device", help="auto (CUDA when present; the default), cpu, cuda, cuda:i")
        parser.add_argument("--threads", type=int, help="torch CPU threads (default 0: torch's default)")
        parser.add_argument(
            "--workers",
            type=int,
            help=f"preprocessing processes, one per character (default {default['workers']})",
        )
        parser.add_argument(
            "--clip-grad-norm",
            type=float,
            help="clip the gradient norm before each Adam step "
            f"(default {default['clip_grad_norm']}; 0: off; not in the paper)",
        )
        parser.add_argument(
            "--k", type=int, help=f"eigenpairs of the cage operators (default and paper {default['k']})"
        )
        parser.add_argument(
            "--limit", type=int, help="use only the first N training and N validation characters (smoke runs)"
        )
        parser.add_argument(
            "--validation-rows",
            type=int,
            help="validation meshes keep at most this many vertices (all of them below it; "
            f"default {default['validation_rows']})",
        )
        parser.add_argument(
            "--validate-every",
            type=int,
            help=f"epochs between validations (default {default['validate_every']})",
        )
        parser.add_argument(
            "--time-budget-min",
            type=float,
            help="stop after the epoch that passes this many minutes of training (default 0: no limit)",
        )
        parser.add_argument(
            "--source-weights",
            type=_source_weights_argument,
            help="share of an epoch's drawn training characters per source, e.g. anny=0.3,0ad=0.3 (sources "
            "not named share the rest in proportion to their counts; 'shared' is the shared folder)",
        )
        parser.add_argument(
            "--max-generated-share",
            type=float,
            help='generated characters (index "generated": true) make at most this share of an epoch',
        )
        parser.add_argument(
            "--samples-per-epoch",
            type=int,
            help="training characters drawn per epoch, each with all its mesh variants (default 0: as many "
            "as there are; with no sampling option at all an epoch is every training mesh once)",
        )
        parser.add_argument(
            "--limit-per-source",
            type=int,
            help="keep only N training characters of each source, a seeded choice (a larger N keeps a "
            "superset; 0: all); with --preprocess-only it warms the cache source by source",
        )
        parser.add_argument(
            "--preprocess-only",
            action="store_true",
            help="fill the preprocessing cache for the characters the run would draw, then stop",
        )
        parser.add_argument(
            "--ship", action="store_true", help="copy the exported checkpoint to cagenet_engine/checkpoints/"
        )
        parser.add_argument(
            "--init-from",
            type=Path,
            help="start from the weights of an engine checkpoint NAME (NAME.npz + NAME.json) of the same "
            "kind and architecture, e.g. cagenet_engine/checkpoints/skin (fine-tuning; default: fresh)",
        )
        for name, value in cls.CPU_PRESET.items():
            parser.add_argument(
                "--" + name.replace("_", "-"),
                type=type(value),
                help=f"default {value}; --paper: {cls.PAPER_PRESET[name]}",
            )


@dataclasses.dataclass(kw_only=True)
class SkinConfig(TrainConfig):
    """Options of the skinning run (`training.tasks.skin`) besides `TrainConfig`'s.

    Attributes
    ----------
    eps : float
        Cage offset in unit-box units (paper 0.01).
    lp_weight : float
        Weight of the sparsity term L_p in the loss (preset).
    vertices_per_step : int
        Stored rows used per step (0: all; preset).
    bone_distance_resolution : int
        Voxel grid of the volumetric bone distance (preset).
    heat_prior : bool
        The net learns a correction to bone heat (`cagenet_engine.heat`): its head has the heat prior in
        place of the distance prior, and every sample keeps its rows' heat weights (docs/TRAINING.md).
    heat_floor : float
        With `heat_prior`, the floor added to heat's weights before their log.
    """

    TASK: ClassVar[str] = "skin"
    DESCRIPTION: ClassVar[str] = (
        "Train the skeleton-agnostic skinning network (SkinNet) on the character cache and export it."
    )
    PAPER_PRESET: ClassVar[dict] = {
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
    # The CPU preset departs from the paper where our runs said so (docs/TRAINING.md): lr 1e-3 diverged
    # at epoch 11; with L_p weighted 0.1 the softmax stayed diffuse (validation F1 0.50), 1.0 gave F1 0.69
    # at the same L1; a 40-epoch run had plateaued by epoch 10.
    CPU_PRESET: ClassVar[dict] = {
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

    eps: float = 0.01
    lp_weight: float | None = None
    vertices_per_step: int | None = None
    bone_distance_resolution: int | None = None
    heat_prior: bool = False
    heat_floor: float = 1e-3

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        super().add_arguments(parser)
        eps = _field_defaults(cls)["eps"]
        parser.add_argument(
            "--eps", type=float, help=f"cage offset, unit-box units (default and paper {eps})"
        )
        parser.add_argument(
            "--heat-prior",
            action="store_true",
            help="learn a correction to bone heat: log(heat) joins the logits in place of the distance prior",
        )
        parser.add_argument(
            "--heat-floor",
            type=float,
            help="with --heat-prior, added to heat's weights before their log "
            f"(default {_field_defaults(cls)['heat_floor']})",
        )


@dataclasses.dataclass(kw_only=True)
class SegConfig(TrainConfig):
    """Options of the segmentation run (`training.tasks.seg`) besides `TrainConfig`'s.

    Attributes
    ----------
    train_eps : tuple of float
        Cage offsets of the cage-offset augmentation (one drawn per mesh per epoch).
    test_eps : float
        The validation cage offset.
    weight_decay : float
        AdamW decoupled weight decay of the weight matrices (0: plain Adam; not in the paper).
    label_smoothing : float
        Cross-entropy label smoothing in [0, 1) (0: off; not in the paper).
    width : int
        SegNet's trunk width (0: the architecture's default, 64).
    faces_per_step : int
        Stored faces used per step (0: all; preset).
    seg_input : str
        The net's input (`cagenet_engine.specification.SEG_INPUTS`): "hks" (HKS alone, the shipped net)
        "xyz_hks" (the cage in the upright frame, `network.upright_positions`, then HKS) or
        "xyz_aligned_hks" (`network.aligned_positions`, then HKS).
    stylised_variants : int
        Rest-pose copies per training humanoid with stylised proportions (`augment.stylise_character`).
    stylise_bulk : bool
        The stylised copies also get a reshaped torso and scaled hands and feet (`bulk=True`).
    primitive_variants : int
        Copies per training humanoid built of primitives around its skeleton (`training.data.primitives`).
    xyz_scale_jitter : float
        With "xyz_hks", each step rotates the upright positions about +Z by a uniform random angle and
        scales them by a uniform factor in [1 - jitter, 1 + jitter] (0: rotation only); with
        "xyz_aligned_hks" the same scale, random signs of x and y and a turn of at most ALIGNED_TURN.
    hks_dropout : float
        With positions among the inputs, the probability that a training step sees every HKS column
        replaced by its mean over the cage (`training.tasks.seg.flatten_hks`), so that the net must
        label such steps from the positions alone (0: off; validation never).
    xyz_dropout : float
        The same for the positions: the probability that a step sees the three position columns replaced
        by their means (`training.tasks.seg.flatten_positions`) and must label from the HKS alone. One
        draw per step decides both dropouts, so hks_dropout + xyz_dropout must stay below 1.
    """

    TASK: ClassVar[str] = "seg"
    DESCRIPTION: ClassVar[str] = (
        "Train the segmentation network (SegNet, 8 humanoid labels) on the character cache and export it."
    )
    PAPER_PRESET: ClassVar[dict] = {
        "lr": 5e-4,
        "epochs": 200,
        "halve_every": 50,
        "cage_faces": 12000,
        "max_cage_faces": 24000,
        "max_rows": 2048,  # x 4 cage offsets x 3 meshes per character: about 30 GB of P rows on disk
        "faces_per_step": 0,
        "posed_variants": 2,
    }
    CPU_PRESET: ClassVar[dict] = {
        "lr": 5e-4,
        "epochs": 100,
        "halve_every": 25,
        "cage_faces": 3000,
        "max_cage_faces": 6000,
        "max_rows": 3072,
        "faces_per_step": 2048,
        "posed_variants": 1,
    }

    train_eps: tuple[float, ...] = (0.005, 0.01, 0.015, 0.02)
    test_eps: float = 0.005
    weight_decay: float = 0.0
    label_smoothing: float = 0.0
    width: int = 0
    faces_per_step: int | None = None
    seg_input: str = "hks"
    xyz_scale_jitter: float = 0.1
    stylised_variants: int = 0
    stylise_bulk: bool = False
    primitive_variants: int = 0
    hks_dropout: float = 0.0
    xyz_dropout: float = 0.0

    def __post_init__(self):
        super().__post_init__()
        self.train_eps = tuple(self.train_eps)
        if self.stylised_variants < 0:
            raise ValueError(f"--stylised-variants must be >= 0, got {self.stylised_variants}")
        if self.primitive_variants < 0:
            raise ValueError(f"--primitive-variants must be >= 0, got {self.primitive_variants}")
        if self.stylise_bulk and not self.stylised_variants:
            raise ValueError(
                "--stylise-bulk reshapes the stylised copies: pass --stylised-variants 1 or more"
            )
        if self.seg_input not in SEG_INPUTS:
            raise ValueError(f"--seg-input must be one of {', '.join(SEG_INPUTS)}, got {self.seg_input!r}")
        if not 0.0 <= self.xyz_scale_jitter < 1.0:
            raise ValueError(f"--xyz-scale-jitter must lie in [0, 1) (0: off), got {self.xyz_scale_jitter}")
        for option, share, effect in (
            ("--hks-dropout", self.hks_dropout, "leaves a step only the positions"),
            ("--xyz-dropout", self.xyz_dropout,
             "flattens the positions, which --seg-input hks does not have"),
        ):
            if not 0.0 <= share < 1.0:
                raise ValueError(f"{option} must lie in [0, 1) (0: off), got {share}")
            if share and self.seg_input == "hks":
                raise ValueError(f"{option} {effect}: pass --seg-input xyz_hks or xyz_aligned_hks")
        if self.hks_dropout + self.xyz_dropout >= 1.0:
            raise ValueError(
                f"--hks-dropout + --xyz-dropout must stay below 1 (one draw per step picks at most one), "
                f"got {self.hks_dropout} + {self.xyz_dropout}"
            )
        if self.width < 0:
            raise ValueError(f"--width must be >= 1 (or 0 for the default), got {self.width}")
        if not 0.0 <= self.label_smoothing < 1.0:
            raise ValueError(f"--label-smoothing must lie in [0, 1) (0: off), got {self.label_smoothing}")
        if self.weight_decay < 0:
            raise ValueError(f"--weight-decay must be >= 0 (0: off), got {self.weight_decay}")

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        super().add_arguments(parser)
        default = _field_defaults(cls)
        parser.add_argument(
            "--train-eps",
            type=float,
            nargs="+",
            help=f"cage offsets of the cage-offset augmentation (paper: {list(default['train_eps'])})",
        )
        parser.add_argument(
            "--test-eps", type=float, help=f"validation cage offset (paper {default['test_eps']})"
        )
        parser.add_argument(
            "--weight-decay",
            type=float,
            help="AdamW decoupled weight decay of the weight matrices (0: plain Adam, as shipped; not paper)",
        )
        parser.add_argument(
            "--stylised-variants",
            type=int,
            help="rest-pose copies per training humanoid with stylised proportions (a bigger head, shorter "
            "arms and legs: training.data.augment.stylise_character), wild-augmented (default 0)",
        )
        parser.add_argument(
            "--stylise-bulk",
            action="store_true",
            help="the stylised copies also get a wider, longer or shorter torso and bigger or smaller hands "
            "and feet (stylise_character's bulk=True; not what the shipped nets trained on)",
        )
        parser.add_argument(
            "--primitive-variants",
            type=int,
            help="copies per training humanoid built of primitives around its skeleton (a box, rounded "
            "box, ellipsoid or cylinder per labelled part: the toy and robot characters the sources "
            "lack; training.data.primitives), wild-augmented (default 0)",
        )
        parser.add_argument(
            "--label-smoothing",
            type=float,
            help="cross-entropy label smoothing in [0, 1) (0: off, as shipped; not in the paper)",
        )
        parser.add_argument(
            "--width",
            type=int,
            help="trunk width of SegNet (0: the architecture's default, 64; the paper's)",
        )
        parser.add_argument(
            "--seg-input",
            choices=tuple(SEG_INPUTS),
            help="the net's input: hks (HKS alone), xyz_hks (the cage's positions in the upright frame, "
            "z up, unit height, then HKS; rotated about z each step) or xyz_aligned_hks (the same "
            "positions turned so that the widest horizontal spread lies along x; each step draws the "
            "signs of x and y and turns them by at most 15 degrees)",
        )
        parser.add_argument(
            "--xyz-scale-jitter",
            type=float,
            help=f"with xyz_hks, scale the positions by a random factor in [1 - J, 1 + J] each step "
            f"(default {default['xyz_scale_jitter']}; 0: rotation only)",
        )
        parser.add_argument(
            "--hks-dropout",
            type=float,
            help="with positions among the inputs, the probability that a training step replaces every "
            "HKS column by its mean over the cage, so that the net learns to label from the positions "
            "too (default 0: off)",
        )
        parser.add_argument(
            "--xyz-dropout",
            type=float,
            help="with positions among the inputs, the probability that a training step replaces the "
            "positions by their mean over the cage, so that the net learns to label from the HKS too "
            "(default 0: off; with --hks-dropout, the two shares must add up to less than 1)",
        )


CONFIGS = {config.TASK: config for config in (SkinConfig, SegConfig)}


def parse_source_weights(text: str) -> dict[str, float]:
    """``"anny=0.3,0ad=0.3"`` -> {"anny": 0.3, "0ad": 0.3} (``--source-weights``); ValueError if malformed."""
    weights = {}
    for part in filter(None, (p.strip() for p in str(text).split(","))):
        source, equals, value = part.partition("=")
        try:
            share = float(value)
        except ValueError:
            share = None
        if not equals or not source.strip() or share is None:
            raise ValueError(f"--source-weights wants source=share pairs like anny=0.3,0ad=0.3, got {part!r}")
        if source.strip() in weights:
            raise ValueError(f"--source-weights names {source.strip()!r} twice")
        weights[source.strip()] = share
    return weights


def _source_weights_argument(text: str) -> dict[str, float]:
    try:
        return parse_source_weights(text)
    except ValueError as error:  # argparse prints an ArgumentTypeError's own message
        raise argparse.ArgumentTypeError(str(error)) from error


def _field_defaults(cls) -> dict:
    return {f.name: f.default for f in dataclasses.fields(cls)}


def build_parser() -> argparse.ArgumentParser:
    """``python -m training.train {skin,seg} [options]``: one sub-command per task."""
    parser = argparse.ArgumentParser(
        prog="python -m training.train",
        description="Train a Cage Skin network on the character cache and export it (docs/TRAINING.md).",
    )
    tasks = parser.add_subparsers(dest="task", required=True, metavar="{skin,seg}")
    for task, config in CONFIGS.items():
        sub = tasks.add_parser(
            task,
            help=config.DESCRIPTION,
            description=config.DESCRIPTION,
            formatter_class=argparse.RawTextHelpFormatter,
            argument_default=argparse.SUPPRESS,  # an option not given keeps the field's default
        )
        config.add_arguments(sub)
    return parser


def parse(argv) -> TrainConfig:
    """The config of ``[task, options...]`` (`argv` as sys.argv[1:]); ValueError for inconsistent options."""
    options = vars(build_parser().parse_args(argv))
    return CONFIGS[options.pop("task")](**options)
