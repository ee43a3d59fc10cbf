"""Convert a preprocessing cache's MVC rows to float16 in place: half the disk, the same training.

    .venv/bin/python scripts/mvc_float16.py out/training/cache

Preprocessing stores the MVC rows of every sample as `training.preprocess.MVC_DTYPE` (float16 since
2026-12-25; float32 before). A cache written before keeps its float32 ``.mvc.npy`` files, which the
training runs still read (every reader makes float32 of them); this turns each into float16, one file at
a time through a partial file and an atomic rename, so that an interrupted run leaves every file whole
and a rerun converts only what is left. It refuses a file whose values float16 cannot hold (none of the
cache's: |P| <= 0.93) and leaves it as it is. Sample keys do not change: a converted sample is the same
sample, read back to within float16's rounding (4e-4 of a row's absolute sum at worst on 60 samples).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from training.preprocess import MVC_DTYPE, stored_mvc_rows  # noqa: E402


def convert(path: Path) -> tuple[int, int, str]:
    """(bytes before, bytes after, what happened) for one ``.mvc.npy`` file: stored as preprocessing
    stores new rows (`stored_mvc_rows`), written only where that is MVC_DTYPE."""
    before = path.stat().st_size
    if np.load(path, mmap_mode="r").dtype == MVC_DTYPE:
        return before, before, "float16 already"
    stored = stored_mvc_rows(np.load(path))
    if stored.dtype != MVC_DTYPE:
        return before, before, "left as it is (values beyond float16's range)"
    partial = path.with_name(path.name + ".partial.npy")
    np.save(partial, stored)
    os.replace(partial, path)
    return before, path.stat().st_size, "converted"


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("cache", type=Path, help="a preprocessing cache (its samples/ folder holds the rows)")
    args = parser.parse_args(argv)
    folder = args.cache / "samples"
    if not folder.is_dir():
        parser.error(f"{folder} is not a folder: give the cache that holds samples/ (out/training/cache)")
    for stale in folder.glob("*.mvc.npy.partial.npy"):  # what an interrupted run left
        stale.unlink()
    files = sorted(folder.glob("*.mvc.npy"))
    total = {"files": len(files), "bytes_before": 0, "bytes_after": 0, "converted": 0, "left": 0}
    for index, path in enumerate(files, 1):
        before, after, what = convert(path)
        total["bytes_before"] += before
        total["bytes_after"] += after
        total["converted"] += what == "converted"
        if what.startswith("left"):
            total["left"] += 1
            print(f"{path.name}: {what}", flush=True)
        if index % 200 == 0 or index == len(files):
            print(f"{index} / {len(files)} files, {total['bytes_before'] / 1e9:.1f} GB -> "
                  f"{total['bytes_after'] / 1e9:.1f} GB", flush=True)
    print(f"converted {total['converted']} of {total['files']} files; {total['left']} left as they were")
    return total


if __name__ == "__main__":
    main()
