"""Benchmark of the training preprocessing (`training.preprocess`) per character source, and what it costs
for the whole data set.

    .venv/bin/python benchmarks/bench_preprocess.py [--per-source 3] [--data-dir out/characters]

Picks `--per-source` characters of each source of the character cache (the shared folder, 0ad, stk,
minetest, and anny when its files are there: seeded draw, humanoids first so both tasks are measured on
the same characters), preprocesses each for the skinning task and then the segmentation task with the
CPU presets of `training.config` into a fresh temporary cache (skin first, so segmentation reuses the
cages and operators of the variants both tasks share, as in a real run with one --cache-dir), one
process with one thread (a preprocessing worker's setting), and prints:

* one line per (character, task) as it finishes (wall seconds, samples, cache MB);
* the table: per source and task, mean seconds per character of each stage (load = reading, labels and
  variants; cage; operators; features = bone distances or HKS and row choice; MVC rows) and cache MB;
* the extrapolation to every character of each source (skin: all of them; segmentation: the humanoids),
  single-process hours, and how many characters of each source fit 45 minutes of two workers.

The machine may be shared: the load average at start and end is printed beside the numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

for _variable in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")  # one core, as a pool worker of preprocess_all has

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from training import preprocess  # noqa: E402
from training.config import SegConfig, SkinConfig  # noqa: E402
from training.tasks import seg, skin  # noqa: E402

STAGES = ("load", "cage", "operators", "features", "mvc")
BUDGET_MINUTES, WORKERS = 45, 2


def source_characters(data_dir: Path, split_path: Path) -> dict[str, list[tuple[Path, bool]]]:
    """{source: [(character file, humanoid)]} of the cache: index.json's entries ("source", or "shared"
    for the shared folder's, which carry none) and anny's files on disk (not yet in the index)."""
    index = json.loads((data_dir / "index.json").read_text())
    split_humanoids = set()
    if split_path.is_file():
        split_humanoids = set(json.loads(split_path.read_text()).get("humanoid", []))
    by_source: dict[str, list[tuple[Path, bool]]] = defaultdict(list)
    listed = set()
    for character_id, entry in sorted(index.items()):
        if entry.get("status") != "ok" or not entry.get("cache_file"):
            continue
        path = data_dir / entry["cache_file"]
        if not path.is_file():
            continue
        humanoid = bool(
            entry.get("seglabels_humanoid", entry.get("humanoid", character_id in split_humanoids))
        )
        by_source[entry.get("source") or "shared"].append((path, humanoid))
        listed.add(path.resolve())
    for path in sorted((data_dir / "anny").glob("*/*.npz")):
        if not path.name.endswith(".partial.npz") and path.resolve() not in listed:
            by_source["anny"].append((path, True))  # generated dressed humans: all humanoid
    return dict(by_source)


def pick(characters: list[tuple[Path, bool]], rng: np.random.Generator) -> list[Path]:
    """The characters in a seeded order, humanoids first (the caller takes the first that load)."""
    order = rng.permutation(len(characters))
    return [characters[i][0] for i in sorted(order, key=lambda i: not characters[i][1])]


def folder_megabytes(folder: Path) -> float:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file()) / 1e6


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--per-source", type=int, default=3, help="characters per source (default 3)")
    parser.add_argument("--data-dir", type=Path, default=SkinConfig().data_dir, help="character cache")
    parser.add_argument("--split", type=Path, default=SkinConfig().split, help="split (its humanoid list)")
    parser.add_argument("--seed", type=int, default=0, help="seeds the choice of characters")
    parser.add_argument("--sources", nargs="+", help="only these sources (default: all)")
    parser.add_argument("--json", type=Path, help="write the raw measurements here (after every row)")
    parser.add_argument(
        "--report",
        type=Path,
        nargs="+",
        help="print the table of earlier --json files (merged) instead of measuring",
    )
    args = parser.parse_args(argv)
    if args.per_source < 1:
        sys.exit("error: --per-source must be >= 1")
    if not (args.data_dir / "index.json").is_file():
        sys.exit(f"error: {args.data_dir} has no index.json; pass the character cache with --data-dir")

    by_source = source_characters(args.data_dir, args.split)
    if args.report:
        report([row for path in args.report for row in json.loads(path.read_text())], by_source)
        return
    if args.sources:
        unknown = sorted(set(args.sources) - set(by_source))
        if unknown:
            sys.exit(f"error: --sources {unknown} not in the cache; it has {sorted(by_source)}")
        by_source = {source: by_source[source] for source in args.sources}
    tasks = {
        "skin": skin.preprocess_options(SkinConfig())[0],
        "seg": seg.preprocess_options(SegConfig())[0],
    }
    print(f"load average at start: {os.getloadavg()}", flush=True)
    print("sources:", {source: len(items) for source, items in by_source.items()}, flush=True)
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_preprocess_") as temporary:
        cache_dir = Path(temporary)
        for source, characters in by_source.items():
            measured = 0
            # one generator per source: a source's characters do not depend on which others run
            for path in pick(characters, np.random.default_rng([args.seed, *source.encode()])):
                if measured == args.per_source:
                    break
                try:
                    source_rows = [
                        measure(path, source, task, options, cache_dir) for task, options in tasks.items()
                    ]
                except FileNotFoundError as error:  # a source being rebuilt while this runs (anny)
                    print(f"{source:8s} skipped {path}: {error}", flush=True)
                    continue
                measured += 1
                rows.extend(source_rows)
                if args.json:
                    args.json.write_text(json.dumps(rows, indent=1))
    report(rows, by_source)
    print(f"load average at end: {os.getloadavg()}", flush=True)


def measure(path: Path, source: str, task: str, options, cache_dir: Path) -> dict:
    """Preprocess one character for one task into `cache_dir`; its row of measurements (printed)."""
    before = folder_megabytes(cache_dir)
    started = time.perf_counter()
    records = preprocess.preprocess_character(path, options, cache_dir)
    wall = time.perf_counter() - started
    stages = {stage: 0.0 for stage in STAGES}
    for record in records:
        for stage, seconds in record["stage_seconds"].items():
            stages[stage] += seconds
    row = {
        "source": source,
        "character": preprocess.character_name(path),
        "task": task,
        "samples": len(records),
        "wall_s": wall,
        "cache_mb": folder_megabytes(cache_dir) - before,
        "stages_s": stages,
        # (variant, eps, cage seconds) per sample: 0 where the cage came from the other task's run
        "cage_s_by_sample": [(r["variant"], r["eps"], round(r["stage_seconds"]["cage"], 3)) for r in records],
        "mesh_vertices": records[0]["n_vertices"] if records else None,
    }
    print(
        f"{source:8s} {task:4s} {row['character'][:48]:48s} {len(records):2d} samples "
        f"{wall:7.1f} s {row['cache_mb']:7.1f} MB  " + " ".join(f"{s}={v:.1f}" for s, v in stages.items()),
        flush=True,
    )
    return row


def report(rows: list[dict], by_source: dict) -> None:
    """Print the per-source table and the extrapolation (markdown, for docs/TRAINING.md)."""
    print()
    header = "| source | task | chars | samples/char | " + " | ".join(f"{s} s" for s in STAGES)
    print(header + " | total s/char | cache MB/char |")
    print("|" + "---|" * (len(STAGES) + 6))
    totals = {}
    for source in by_source:
        for task in ("skin", "seg"):
            # a segmentation run skips non-humanoids: measure it on the characters that gave samples
            measured = [r for r in rows if r["source"] == source and r["task"] == task and r["samples"]]
            if not measured:
                continue
            stages = {s: float(np.mean([r["stages_s"][s] for r in measured])) for s in STAGES}
            total = float(np.mean([r["wall_s"] for r in measured]))
            megabytes = float(np.mean([r["cache_mb"] for r in measured]))
            samples = float(np.mean([r["samples"] for r in measured]))
            totals[source, task] = (total, megabytes)
            print(
                f"| {source} | {task} | {len(measured)} | {samples:.0f} | "
                + " | ".join(f"{stages[s]:.1f}" for s in STAGES)
                + f" | {total:.1f} | {megabytes:.0f} |"
            )
    print()
    print(
        "| source | characters (skin / seg) | skin h | seg h | cache GB | characters per 45 min, 2 workers |"
    )
    print("|---|---|---|---|---|---|")
    all_hours, all_gb = 0.0, 0.0
    for source, characters in by_source.items():
        n_skin = len(characters)
        n_seg = sum(humanoid for _, humanoid in characters)
        skin_s, skin_mb = totals.get((source, "skin"), (float("nan"), float("nan")))
        seg_s, seg_mb = totals.get((source, "seg"), (0.0, 0.0))
        hours_skin, hours_seg = n_skin * skin_s / 3600, n_seg * seg_s / 3600
        gigabytes = (n_skin * skin_mb + n_seg * seg_mb) / 1000
        # both tasks per character (a humanoid costs skin + seg, the others skin only)
        per_character = skin_s + seg_s * (n_seg / max(n_skin, 1))
        fit = BUDGET_MINUTES * 60 * WORKERS / per_character
        all_hours += hours_skin + hours_seg
        all_gb += gigabytes
        print(
            f"| {source} | {n_skin} / {n_seg} | {hours_skin:.1f} | {hours_seg:.1f} | {gigabytes:.1f} | "
            f"{fit:.0f} |"
        )
    print(
        f"| all | {sum(len(c) for c in by_source.values())} | | | {all_gb:.1f} | total {all_hours:.1f} "
        f"single-process hours = {all_hours / WORKERS:.1f} h on {WORKERS} workers |"
    )


if __name__ == "__main__":
    main()
