"""Train a network on the character cache and export it: ``python -m training.train {skin,seg} [options]``.

    python -m training.train skin                                # the default CPU run (docs/TRAINING.md)
    python -m training.train seg --paper                         # the paper's configuration, for a GPU
    torchrun --nproc_per_node=4 -m training.train skin --paper   # DistributedDataParallel over 4 GPUs
    python -m training.train skin --resume                       # continue <work-dir>/last.pt
    python -m training.train skin --help                         # every option of a task

The steps, the same for both tasks: read the configuration (`training.config`), join DDP when launched
under torchrun and seed (`training.device`), resolve the split in the character cache, preprocess the
validation characters and build the training set (`training.dataset`, `training.preprocess`: every
training character up front, or, when the epochs are drawn by source, each epoch's characters when it
first draws them), optimise (`training.loop`), export the best validation epoch with its record
(`training.export`). What differs between the tasks (model, loss, validation, parity check) is in
`training.tasks.skin` and `training.tasks.seg`.

Data: the character cache built by `python -m training.data.build` (``--data-dir``, default
$CAGENET_CHARACTER_CACHE or out/characters), split by `training/split.json`.

Outputs in ``--work-dir``: ``log.csv`` + ``curves.png`` (loss per epoch, validation metrics), ``last.pt``
(resume), ``best.pt``, ``<task>.npz`` + ``<task>.json`` (the engine checkpoint of the best validation
epoch, with training data, sources, hyper-parameters, timings and the held-out metrics in its
metadata). ``--ship`` copies the checkpoint to cagenet_engine/checkpoints/.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # `python training/train.py` from a fresh clone
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import torch  # noqa: E402

from training import dataset, export, loop  # noqa: E402
from training.config import TrainConfig, parse  # noqa: E402
from training.device import seed_everything, setup_distributed, teardown_distributed  # noqa: E402
from training.tasks import TASKS  # noqa: E402


def initial_model(task, config: TrainConfig) -> torch.nn.Module:
    """The task's fresh model, or with ``--init-from`` one holding that checkpoint's weights.

    Raises ValueError when the checkpoint's kind or architecture is not the one the run builds.
    """
    model = task.build_model(config)
    if config.init_from is None:
        return model
    from cagenet_engine.checkpoint import CheckpointError
    from training.model import load_model

    try:
        loaded, _ = load_model(config.init_from, kind=config.task)
    except CheckpointError as error:
        raise ValueError(f"--init-from {config.init_from}: {error}") from error
    own = {name: tuple(value.shape) for name, value in model.state_dict().items()}
    theirs = {name: tuple(value.shape) for name, value in loaded.state_dict().items()}
    if own != theirs:
        raise ValueError(
            f"--init-from {config.init_from}: its architecture differs from the run's "
            f"({sorted(set(own.items()) ^ set(theirs.items()))[:3]} ...); train with the options it was "
            "trained with"
        )
    model.load_state_dict(loaded.state_dict())
    return model


def shipped_validation(task, config: TrainConfig, val_set, device) -> dict | None:
    """The shipped checkpoint's metrics on this run's validation set, None when none is shipped.

    `--ship` replaces the shipped checkpoint only when the run's best epoch beats these on the same
    samples (`export.export_run`): validation sets change between splits, so the numbers stored in the
    shipped checkpoint's metadata are not comparable.
    """
    from training.model import load_model

    path = export.SHIPPED_DIR / config.task
    if not path.with_suffix(".npz").is_file():
        return None
    model, _ = load_model(path, kind=config.task, device=device)
    model.eval()
    return task.validation_metrics(model, val_set)


def run(config: TrainConfig) -> dict:
    """Preprocess, train and export one task as `config` says.

    Returns the checkpoint's metadata["training"] with "metrics" (on the main rank; the other ranks
    return epochs_done and stopped_by_time), or with ``preprocess_only`` the sample counts (every epoch's
    characters preprocessed).
    """
    task = TASKS[config.task]
    context = setup_distributed(config.device)
    seed_everything(config.training_seed)
    if config.threads:
        torch.set_num_threads(config.threads)
    split = dataset.load_split(config)
    options, validation_options = task.preprocess_options(config)
    started = time.time()
    val_records, val_skipped = dataset.preprocess_characters(
        split.validation, validation_options, config, context
    )
    if not val_records:
        raise ValueError(f"preprocessing left no validation samples; errors: {val_skipped[:3]}")
    train_set = dataset.training_set(config, split, options, task.training_groups, context)
    lazy = isinstance(train_set, dataset.LazyCharacterDataset)
    if config.preprocess_only:
        if lazy:
            train_set.prepare_epochs(range(1, config.epochs + 1))
        return {
            "train_samples": len(train_set.records),
            "validation_samples": len(val_records),
            "skipped": train_set.skipped + val_skipped,
        }
    preprocess_seconds = time.time() - started

    dataset_kwargs = dataset.dataset_options(config, context)
    val_set = dataset.CageSampleDataset([[r] for r in val_records], **dataset_kwargs)
    model, result, log = loop.train(
        model=initial_model(task, config),
        config=config,
        context=context,
        dataset=train_set,
        step_loss=task.step_loss_factory(config, context.device),
        validate=lambda m: task.validation_metrics(m, val_set),
        best_key=task.BEST_KEY,
        title=f"{config.task}: {train_set.description()}, {len(val_set)} validation meshes",
    )
    summary = {"epochs_done": result["epochs_done"], "stopped_by_time": result["stopped_by_time"]}
    if context.is_main:
        if lazy:  # a resumed run adds the characters that its earlier epochs drew (read from the cache)
            train_set.prepare_epochs(range(1, result["epochs_done"] + 1), collective=False)
        record = export.training_record(
            config=config,
            context=context,
            split=split,
            records=(train_set.records, val_records, train_set.skipped + val_skipped),
            n_train_meshes=len(train_set),
            n_validation_meshes=len(val_set),
            result=result,
            rows=log.rows(),
            preprocess_seconds=preprocess_seconds,
        )
        incumbent = shipped_validation(task, config, val_set, context.device) if config.ship else None
        summary = export.export_run(
            model,
            config=config,
            training=record,
            validation=result["best"]["metrics"],
            parity=lambda m, path: task.parity(m, path, val_set),
            incumbent=incumbent,
            best_key=task.BEST_KEY,
        )
    teardown_distributed()
    return summary


def main(argv=None) -> dict:
    """`run` of the configuration that ``[task, options...]`` (default sys.argv[1:]) describes."""
    return run(parse(sys.argv[1:] if argv is None else argv))


def cli(argv=None) -> None:
    """The command line: bad options or data end with a one-line error, not a traceback; the exported
    checkpoint's metrics are printed as JSON."""
    try:
        result = main(argv)
    except ValueError as error:
        sys.exit(f"error: {error}")
    print(json.dumps(result.get("metrics", {}), indent=1, default=str))


if __name__ == "__main__":
    cli()
