"""Fetch and build every training source into one character cache, then (optionally) the split.

    python -m training.data.build_all --cache out/characters [--limit N] [--seed 0] [--only anny,0ad]
                                      [--split training/split.json]

One command for the whole data set, from a fresh clone (after `bash scripts/setup.sh`):

1. the shared character folder (`--data`, default `$CAGENET_DATA` or `../shared/data/characters` beside
   the repo): every .fbx/.glb/.gltf through Blender's importers (`training.data.build`, one bpy process per
   file), and the Minetest .b3d files through the project's own reader;
2. every source in `training.data.sources`: generated dressed humans from the PyPI package `anny`,
   0 A.D. units and SuperTuxKart characters from their Debian packages (`apt-get download` into
   `--downloads`, default out/sources). `OPT_IN` sources (`anny_young`: young anny bodies, measured not
   to help the segmentation net; `cube`: five characters of Sauerbraten and Red Eclipse, two of them
   robots, measured not to help it either, docs/TRAINING.md) are built only when `--only` names them,
   so the default cache, and the split drawn from it, stay the ones the shipped checkpoints were
   trained on.

Everything is resumable: a character whose cache file exists is not rebuilt, and a download that is on
disk is not fetched again, so an interrupted run continues where it stopped. The same `--seed` gives the
same characters. `--limit N` builds at most N characters per source (a smoke run). The cache's
`index.json` maps every character id (the shared folder's relative paths, `anny/...`, `0ad/...`,
`stk/...`) to its entry: status, cache file, family, source, licence, generated, and summary counts.
With `--split PATH` the split is written afterwards (`training.data.split`).
"""

import argparse
import importlib
import json
import os
import time
from pathlib import Path

from training.data.build import DATA_ENV, INDEX_NAME, build_cache, default_data_dir, load_index

# module name under training.data.sources, in build order (cheapest first)
SOURCE_MODULES = ("minetest", "cube", "supertuxkart", "zero_ad", "anny", "anny_young")
OPT_IN = ("anny_young", "cube")  # built only when --only names them (module docstring)


def merge_entries(cache_dir, entries):
    """Add `entries` (dicts with an "id") to the cache's index.json, replacing entries of the same id."""
    index = load_index(cache_dir)
    for entry in entries:
        entry = dict(entry)
        index[entry.pop("id")] = entry
    path = Path(cache_dir) / INDEX_NAME
    temporary = path.with_suffix(".partial")
    temporary.write_text(json.dumps(index, indent=1, sort_keys=True))
    temporary.replace(path)
    return index


def build_all(cache_dir, *, data_dir=None, downloads="out/sources", seed=0, limit=None, only=None, log=print):
    """Build the shared folder and every source into `cache_dir`. Returns the merged index (dict)."""
    cache_dir, downloads = Path(cache_dir), Path(downloads)
    cache_dir.mkdir(parents=True, exist_ok=True)
    downloads.mkdir(parents=True, exist_ok=True)
    if data_dir:
        os.environ[DATA_ENV] = str(Path(data_dir).resolve())  # the Minetest source reads the same folder
    data_dir = default_data_dir()
    wanted = set(only) if only else None
    if wanted is None or "shared" in wanted:
        if data_dir.is_dir():
            log(f"shared folder {data_dir}: Blender-importable files")
            build_cache(data_dir, cache_dir, limit=limit, log=log)
        else:
            log(f"shared folder {data_dir} is missing: skipped (pass --data or set CAGENET_DATA)")
    for module_name in SOURCE_MODULES:
        source = importlib.import_module(f"training.data.sources.{module_name}")
        named = wanted is not None and (source.SOURCE in wanted or module_name in wanted)
        if not named and (wanted is not None or module_name in OPT_IN):
            continue
        if module_name == "minetest" and not data_dir.is_dir():
            continue  # its files are in the shared folder, reported missing above
        started = time.perf_counter()
        log(f"source {source.SOURCE}: fetching")
        root = source.fetch(downloads, log)
        log(f"source {source.SOURCE}: building from {root}")
        entries = source.build(root, cache_dir, seed=seed, limit=limit, log=log)
        merge_entries(cache_dir, entries)
        n_ok = sum(entry["status"] == "ok" for entry in entries)
        log(f"source {source.SOURCE}: {n_ok} of {len(entries)} characters ok "
            f"({time.perf_counter() - started:.0f} s)")
    return load_index(cache_dir)


def main(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--cache", default="out/characters", help="character cache folder (index.json, .npz)")
    parser.add_argument("--data", help="the shared character folder (default: $CAGENET_DATA or "
                                       "../shared/data/characters beside the repo)")
    parser.add_argument("--downloads", default="out/sources", help="where fetched packages are kept")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--limit", type=int, help="build at most this many characters per source")
    parser.add_argument(
        "--only", help="comma-separated sources to build: shared, minetest, cube, stk, 0ad, anny, anny_young"
    )
    parser.add_argument("--split", help="write the split to this path afterwards (training/split.json)")
    args = parser.parse_args(argv)
    only = [name.strip() for name in args.only.split(",")] if args.only else None
    index = build_all(args.cache, data_dir=args.data, downloads=args.downloads, seed=args.seed,
                      limit=args.limit, only=only, log=lambda message: print(message, flush=True))
    n_ok = sum(entry["status"] == "ok" for entry in index.values())
    print(f"{n_ok} of {len(index)} characters in {args.cache}", flush=True)
    if args.split:
        from training.data.split import write_split

        write_split(args.cache, args.split)


if __name__ == "__main__":
    main()
