"""Network checkpoints: a `.npz` of named float arrays plus a `.json` metadata file beside it. No pickle.

A checkpoint `NAME` is the pair `NAME.npz` (parameters, the torch state_dict names of training/model.py,
loaded with allow_pickle=False) and `NAME.json`:

    {
      "format_version": 1,
      "kind": "seg" | "skin" | "skin_fixed",
      "architecture": {"trunk": {...}, "head": {...} | null},   (specification.default_architecture)
      "input": {"vertex_features": [...], "pair_features": [...], "k": 128, "hks_times": [...]},
      "training": {...},   (free-form: data, epochs, seed, git commit, "untrained"/"smoke" labels)
      "metrics": {...}     (free-form: validation figures)
    }

`load_checkpoint` refuses, with a `CheckpointError` naming the problem, any file that does not match
this code: unreadable files, another format version, an unknown kind or a kind other than the one
asked for, missing or extra arrays, wrong shapes, non-float or non-finite arrays, input features the
code no longer builds.
"""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from . import specification
from .specification import CheckpointError

FORMAT_VERSION = 1
REQUIRED_METADATA = ("format_version", "kind", "architecture", "input", "training", "metrics")


def checkpoint_paths(path) -> tuple[Path, Path]:
    """'NAME', 'NAME.npz' or 'NAME.json' -> (NAME.npz, NAME.json)."""
    path = Path(path)
    stem = path.with_suffix("") if path.suffix in (".npz", ".json") else path
    return stem.with_name(stem.name + ".npz"), stem.with_name(stem.name + ".json")


def validate_checkpoint(arrays: dict, metadata: dict, *, kind: str | None = None) -> None:
    """Raise CheckpointError unless (arrays, metadata) form a checkpoint this code can run.

    `kind`, when given, is the model kind the caller needs.
    """
    if not isinstance(metadata, dict):
        raise CheckpointError(f"metadata: expected a JSON object, got {type(metadata).__name__}")
    missing = [key for key in REQUIRED_METADATA if key not in metadata]
    if missing:
        raise CheckpointError(
            f"metadata: missing keys {missing}; a checkpoint needs {list(REQUIRED_METADATA)}"
        )
    if metadata["format_version"] != FORMAT_VERSION:
        raise CheckpointError(
            f"format_version {metadata['format_version']!r} is not supported (this code reads "
            f"{FORMAT_VERSION}); re-export the checkpoint with this version of training/model.py"
        )
    if metadata["kind"] not in specification.KINDS:
        raise CheckpointError(f"kind {metadata['kind']!r} is unknown; expected one of {specification.KINDS}")
    if kind is not None and metadata["kind"] != kind:
        raise CheckpointError(
            f"checkpoint kind is {metadata['kind']!r}, but a {kind!r} network was asked for"
        )
    expected = specification.parameter_shapes(metadata["kind"], metadata["architecture"])
    missing_arrays = sorted(set(expected) - set(arrays))
    extra_arrays = sorted(set(arrays) - set(expected))
    if missing_arrays or extra_arrays:
        raise CheckpointError(
            f"arrays do not match the {metadata['kind']!r} architecture: missing {missing_arrays[:5]}"
            f"{' ...' if len(missing_arrays) > 5 else ''}, extra {extra_arrays[:5]}"
            f"{' ...' if len(extra_arrays) > 5 else ''}"
        )
    for name, shape in expected.items():
        array = arrays[name]
        if array.shape != shape:
            raise CheckpointError(f"array {name!r}: shape {array.shape}, the architecture needs {shape}")
        if not np.issubdtype(array.dtype, np.floating):
            raise CheckpointError(f"array {name!r}: dtype {array.dtype}, expected float32 or float64")
        if not np.all(np.isfinite(array)):
            raise CheckpointError(f"array {name!r}: holds NaN or inf")
    specification.check_input_metadata(metadata["kind"], metadata)


def save_checkpoint(path, arrays: dict, metadata: dict) -> tuple[Path, Path]:
    """Write NAME.npz and NAME.json (`checkpoint_paths`) after validating them; returns both paths.

    `metadata` needs kind, architecture, input, training and metrics; format_version is set here.
    Both files are written to temporary names first, then moved into place.
    """
    arrays = {name: np.asarray(value) for name, value in arrays.items()}
    metadata = {"format_version": FORMAT_VERSION, **metadata}
    validate_checkpoint(arrays, metadata)
    try:
        text = json.dumps(metadata, indent=2, sort_keys=True, allow_nan=False)
    except (TypeError, ValueError) as error:
        raise CheckpointError(f"metadata: not JSON-serialisable ({error})") from None
    npz_path, json_path = checkpoint_paths(path)
    npz_path.parent.mkdir(parents=True, exist_ok=True)
    writers = ((npz_path, lambda f: np.savez(f, **arrays)), (json_path, lambda f: f.write(text.encode())))
    for target, write in writers:
        handle, temporary = tempfile.mkstemp(dir=target.parent, suffix=target.suffix)
        try:
            with os.fdopen(handle, "wb") as stream:
                write(stream)
            os.replace(temporary, target)
        except BaseException:
            if os.path.exists(temporary):
                os.remove(temporary)
            raise
    return npz_path, json_path


def load_checkpoint(path, *, kind: str | None = None) -> tuple[dict[str, np.ndarray], dict]:
    """'NAME[.npz|.json]' -> (arrays {name: float array}, metadata dict), validated (`validate_checkpoint`).

    Raises CheckpointError for a missing, unreadable or mismatching checkpoint, or one of another `kind`.
    """
    npz_path, json_path = checkpoint_paths(path)
    for required in (npz_path, json_path):
        if not required.is_file():
            raise CheckpointError(
                f"checkpoint file {required} does not exist (a checkpoint is NAME.npz + NAME.json)"
            )
    try:
        metadata = json.loads(json_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise CheckpointError(f"{json_path}: not readable JSON ({error})") from None
    try:
        with np.load(npz_path, allow_pickle=False) as stored:
            arrays = {name: stored[name] for name in stored.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as error:
        raise CheckpointError(f"{npz_path}: not a readable pickle-free .npz ({error})") from None
    validate_checkpoint(arrays, metadata, kind=kind)
    return arrays, metadata
