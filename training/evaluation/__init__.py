"""The evaluation behind `training/evaluate.py` (the command line), split by what each part does.

- `training.evaluation.measure`: the test characters and their wild variants, the skinning and
  segmentation methods, and the scores of one method on one mesh (rows of skinning.jsonl and
  segmentation.jsonl).
- `training.evaluation.store`: where measurements live: the row files (a rerun skips rows already
  there), the clean-variant weights and labels kept for the pictures, the copies published to
  docs/results/.
- `training.evaluation.tables`: the Markdown tables of tables.md and docs/RESULTS.md from the rows.
- `training.evaluation.figures`: the pictures in docs/results/ from the stored weights and labels.

Importing this package imports bpy (when installed) before anything else: bpy and pymeshlab (which the
engine imports) both ship libembree4, and bpy must load it first. Blender's user folders point at a
temporary folder so an evaluation never writes into the user's Blender configuration.
"""

import os
import tempfile
from pathlib import Path

_blender_home = Path(tempfile.gettempdir()) / "cagenet-evaluate-blender"
os.environ.setdefault("BLENDER_USER_RESOURCES", str(_blender_home / "resources"))
os.environ.setdefault("XDG_CACHE_HOME", str(_blender_home / "cache"))
try:
    import bpy  # noqa: F401

    HAVE_BPY = True
except ImportError:
    HAVE_BPY = False
