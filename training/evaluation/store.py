"""Where the evaluation's measurements live, in the ``--out`` folder and in docs/results/.

- ``skinning.jsonl``, ``segmentation.jsonl``: one JSON row per measurement (character, variant, method);
  rows are appended as they are measured, so a rerun skips what is there and an interrupted run resumes.
- ``weights/<stem>-<variant>-<method>.npz``: each skinning method's (n,B) float32 weights ("weights").
- ``weights/<stem>-seg.npz``: the clean variant's (m,) face labels, ours ("predicted") and the ground
  truth ("target").
- docs/results/``<name>_tables.md`` and ``<name>_{skinning,segmentation}.jsonl``: published copies.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parent.parent.parent
RESULTS_DIR = REPO_ROOT / "docs" / "results"


def read_rows(path: Path) -> list[dict]:
    """Every row of a ``.jsonl`` file in order ([] when the file does not exist yet)."""
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def append_row(path: Path, row: dict) -> None:
    """Add one measurement to a ``.jsonl`` file (NaN kept as JSON's NaN extension)."""
    with open(path, "a") as handle:
        handle.write(json.dumps(row, sort_keys=True, allow_nan=True) + "\n")


def weights_stem(relative_path: str) -> str:
    """The file-name stem of one character's stored weights: its whole path, folders joined by "__".

    The file stem alone is not unique: every anny rig folder holds a 0000, 0001, ...
    """
    return "__".join(Path(relative_path).with_suffix("").parts)


def save_weights(out: Path, relative_path: str, variant: str, method: str, weights: np.ndarray) -> None:
    """Keep one method's (n,B) weights on one variant (float32) for the pictures and later sweeps."""
    (out / "weights").mkdir(exist_ok=True)
    np.savez_compressed(
        out / "weights" / f"{weights_stem(relative_path)}-{variant}-{method}.npz",
        weights=weights.astype(np.float32),
    )


def stored_weights(out: Path, stem: str, variant: str, methods) -> dict[str, np.ndarray]:
    """{method: (n,B) float64} of the weights `save_weights` kept for one character (`weights_stem`) and
    variant."""
    found = {}
    for method in methods:
        path = out / "weights" / f"{stem}-{variant}-{method}.npz"
        if path.is_file():
            with np.load(path) as stored:
                found[method] = stored["weights"].astype(np.float64)
    return found


def save_face_labels(out: Path, relative_path: str, predicted: np.ndarray, target: np.ndarray) -> None:
    """Keep the clean variant's (m,) int64 predicted and ground-truth face labels for the pictures."""
    (out / "weights").mkdir(exist_ok=True)
    np.savez_compressed(
        out / "weights" / f"{weights_stem(relative_path)}-seg.npz", predicted=predicted, target=target
    )


def stored_face_labels(out: Path, stem: str) -> tuple[np.ndarray, np.ndarray] | None:
    """((m,) predicted, (m,) ground truth) face labels `save_face_labels` kept, or None."""
    path = out / "weights" / f"{stem}-seg.npz"
    if not path.is_file():
        return None
    with np.load(path) as stored:
        return stored["predicted"], stored["target"]


def publish(name: str, tables: str, skin_rows: list[dict], seg_rows: list[dict]) -> None:
    """Copy the tables and the rows to docs/results/<name>_tables.md and <name>_*.jsonl."""
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    (RESULTS_DIR / f"{name}_tables.md").write_text(tables)
    for part, rows in (("skinning", skin_rows), ("segmentation", seg_rows)):
        if rows:
            text = "".join(json.dumps(r, sort_keys=True) + "\n" for r in rows)
            (RESULTS_DIR / f"{name}_{part}.jsonl").write_text(text)
    print(f"published tables and rows to {RESULTS_DIR}/{name}_*")
