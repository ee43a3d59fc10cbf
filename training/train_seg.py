"""``python training/train_seg.py [options]`` is ``python -m training.train seg [options]``.

Kept for command lines that name the script (the engine's error messages, older notes, torchrun with a
script path); the training itself is `training.train` and `training.tasks.seg`.
"""

import sys
from pathlib import Path

if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from training.train import cli

    cli(["seg", *sys.argv[1:]])
