"""Training side of Cage Skin (torch): data, the torch twin of the network, training and evaluation.

The engine (`cagenet_engine`) never imports this package. Where things live:

- `training.train`: the entry point, ``python -m training.train {skin,seg} [options]``, and the steps of
  a run (`training/train_skin.py` and `train_seg.py` are the same command lines as scripts).
- `training.config`: `SkinConfig` / `SegConfig`, every option with its default and presets, and the
  command line that fills them.
- `training.device`: seeds, the device, DistributedDataParallel.
- `training.dataset`: the split in the character cache, preprocessing it, the dataset of samples.
- `training.preprocess`: one character -> cached samples (cages, operators, MVC rows, targets).
- `training.loop`: optimiser, epoch loop, resume file, loss log.
- `training.export`: the checkpoint of the best epoch and its record (metadata "training").
- `training.tasks.skin`, `training.tasks.seg`: model, loss, validation and parity check of each task.
- `training.model`: the torch DiffusionNet models and the export to the engine's checkpoint format;
  `training.losses`: the losses.
- `training.evaluate` (the command line) and `training.evaluation`: the test-set evaluation;
  `training.baselines`: the methods it compares against.
- `training.data`: the character cache and its sources, the split.
"""
