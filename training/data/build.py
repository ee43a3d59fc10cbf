"""Build the character cache: every .fbx/.glb/.gltf under a data folder -> one .npz per character.

    python -m training.data.build --data /path/to/characters --cache /path/to/cache

Each file is loaded by a fresh bpy process (`--one`), so a crash or a hang in an importer costs one
file, not the run. Cache files are named `<stem>-<sha256[:16]>-v<loader version>.npz`: a file whose
bytes (and, for .gltf, buffers) did not change is not loaded again. `index.json` in the cache folder
lists every source file (relative to the data folder) with its status (`ok` / `failed`), cache file,
reason of failure and summary counts; training reads that index.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from training.data.character import LOADER_VERSION, source_hash

SUFFIXES = (".fbx", ".glb", ".gltf")
INDEX_NAME = "index.json"
DATA_ENV = "CAGENET_DATA"


# where this workplace keeps the shared folder, for a clone that does not sit beside it (CI clones anywhere)
WORKPLACE_DATA_DIR = Path("/work/shared/data/characters")


def default_data_dir():
    """The shared character folder: $CAGENET_DATA, else ../shared/data/characters beside the repo, else
    the workplace's /work/shared/data/characters; the folder beside the repo when none exists."""
    if os.environ.get(DATA_ENV):
        return Path(os.environ[DATA_ENV])
    beside = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "characters"
    return next((path for path in (beside, WORKPLACE_DATA_DIR) if path.is_dir()), beside)


class Progress:
    """A one-line text progress bar on stderr: `[#####.....] 12/40 anny anny/mixamo/0011 (ETA 3 min)`."""

    def __init__(self, label, total, stream=None, width=30):
        self.label, self.total, self.width = label, max(int(total), 1), width
        self.stream = stream or sys.stderr
        self.done = 0
        self.started = time.perf_counter()

    def step(self, message=""):
        self.done += 1
        elapsed = time.perf_counter() - self.started
        filled = int(self.width * min(self.done, self.total) / self.total)
        eta = elapsed / self.done * (self.total - self.done)
        bar = "#" * filled + "." * (self.width - filled)
        self.stream.write(
            f"\r[{bar}] {self.done}/{self.total} {self.label} {message[:60]:<60} (ETA {eta / 60:.0f} min)"
        )
        if self.done >= self.total:
            self.stream.write("\n")
        self.stream.flush()


def find_character_files(data_dir):
    """Sorted relative paths (str, '/' separated) of the character files under `data_dir`."""
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise ValueError(f"--data {data_dir} is not a folder; pass the folder that holds the characters")
    files = (p for p in data_dir.rglob("*") if p.suffix.lower() in SUFFIXES)
    return sorted(p.relative_to(data_dir).as_posix() for p in files)


def cache_file_name(relative_path, sha256, loader_version):
    stem = Path(relative_path).stem.replace(" ", "_")
    return f"{stem}-{sha256[:16]}-v{loader_version}.npz"


def load_index(cache_dir):
    """The cache's index.json as a dict {relative path: entry}; empty when there is none yet."""
    path = Path(cache_dir) / INDEX_NAME
    return json.loads(path.read_text()) if path.is_file() else {}


def summary(character):
    return {
        "n_vertices": character.n_vertices,
        "n_faces": int(len(character.faces)),
        "n_welded": int(character.weld_index.max()) + 1,
        "n_bones": character.n_bones,
        "n_deform": int(character.carries_weight.sum()),
        "n_parts": len(character.part_names),
        "n_rigid_parts": int((character.part_rigid_bone >= 0).sum()),
        "n_actions": len(character.action_names),
        "n_frames": character.n_frames,
        "n_unweighted": int(character.unweighted.sum()),
        "n_tails_derived": int(character.tail_derived.sum()),
        "load_seconds": character.meta["load_seconds"],
        "notes": character.meta["notes"],
    }


def _load_one(data_dir, relative_path, output, max_actions, frames_per_action):
    """Worker: load one file with bpy, write `output`, print a JSON summary as the last stdout line."""
    home = Path(tempfile.gettempdir()) / "cagenet-data-blender"
    os.environ.setdefault("BLENDER_USER_RESOURCES", str(home / "resources"))
    os.environ.setdefault("XDG_CACHE_HOME", str(home / "cache"))
    from training.data.character import save_character
    from training.data.loader import CharacterLoadError, load_file

    try:
        character = load_file(
            Path(data_dir) / relative_path, relative_path=relative_path,
            max_actions=max_actions, frames_per_action=frames_per_action,
        )
    except CharacterLoadError as error:
        print(json.dumps({"status": "failed", "reason": str(error)}))
        return
    save_character(character, output)
    print(json.dumps({"status": "ok", **summary(character)}))


def build_cache(data_dir, cache_dir, *, max_actions=16, frames_per_action=8, timeout=600, limit=None,
                log=print, progress=True):
    """Load every character under `data_dir` into `cache_dir` (see module docstring). Returns the index.

    `limit` loads at most that many files (a smoke run); `progress` draws a bar on stderr.
    """
    cache_dir = Path(cache_dir)
    cache_dir.mkdir(parents=True, exist_ok=True)
    index = load_index(cache_dir)
    files = find_character_files(data_dir)[:limit]
    bar = Progress("shared", len(files)) if progress else None
    for number, relative_path in enumerate(files, 1):
        if bar is not None:
            bar.step(relative_path)
        sha256 = source_hash(Path(data_dir) / relative_path)
        name = cache_file_name(relative_path, sha256, LOADER_VERSION)
        previous = index.get(relative_path, {})
        up_to_date = previous.get("cache_file") == name and previous.get("status") == "ok"
        if up_to_date and (cache_dir / name).is_file():
            log(f"[{number}] {relative_path}: cached")
            continue
        started = time.perf_counter()
        command = [
            sys.executable, "-m", "training.data.build", "--one", relative_path, "--data", str(data_dir),
            "--output", str(cache_dir / name), "--max-actions", str(max_actions),
            "--frames-per-action", str(frames_per_action),
        ]
        try:
            result = subprocess.run(command, capture_output=True, text=True, timeout=timeout)
            lines = [line for line in result.stdout.splitlines() if line.startswith("{")]
            if result.returncode == 0 and lines:
                entry = json.loads(lines[-1])
            else:
                tail = (result.stderr or result.stdout).strip().splitlines()[-3:]
                reason = f"loader exited with {result.returncode}: {' | '.join(tail)}"
                entry = {"status": "failed", "reason": reason}
        except subprocess.TimeoutExpired:
            entry = {"status": "failed", "reason": f"loader took longer than {timeout} s"}
        entry.update(sha256=sha256, cache_file=name if entry["status"] == "ok" else None,
                     wall_seconds=round(time.perf_counter() - started, 2))
        index[relative_path] = entry
        (cache_dir / INDEX_NAME).write_text(json.dumps(index, indent=1, sort_keys=True))
        reason = entry.get("reason", "")
        log(f"[{number}] {relative_path}: {entry['status']} {reason} ({entry['wall_seconds']} s)")
    return index


def main(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", required=True, help="folder holding the character files")
    parser.add_argument("--cache", help="output folder for the .npz files and index.json")
    parser.add_argument("--max-actions", type=int, default=16)
    parser.add_argument("--frames-per-action", type=int, default=8)
    parser.add_argument("--timeout", type=float, default=600, help="seconds allowed per file")
    parser.add_argument("--one", help=argparse.SUPPRESS)
    parser.add_argument("--output", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.one:
        _load_one(args.data, args.one, args.output, args.max_actions, args.frames_per_action)
        return
    if not args.cache:
        parser.error("--cache is required")
    index = build_cache(args.data, args.cache, max_actions=args.max_actions,
                        frames_per_action=args.frames_per_action, timeout=args.timeout,
                        log=lambda message: print(message, flush=True))
    n_ok = sum(entry["status"] == "ok" for entry in index.values())
    print(f"{n_ok} of {len(index)} characters loaded into {args.cache}", flush=True)


def failed_entry(entry, reason):
    """The index entry (`training.data.sources`) of a character that could not be built: `entry` with
    status "failed", no cache file or family, not humanoid, and `reason`."""
    return {**entry, "status": "failed", "cache_file": None, "family": None, "humanoid": False,
            "reason": reason}


def unique_names(names):
    """Names made unique by appending .001, .002 to repeats (Blender's rule)."""
    seen, result = {}, []
    for name in names:
        count = seen.get(name, 0)
        seen[name] = count + 1
        result.append(name if count == 0 else f"{name}.{count:03d}")
    return result


def normalised_weights(vertices, raw, *, empty_message):
    """(weights (n,B) rows summing to 1, had_weight (n,) bool, notes list of str) from raw per-vertex
    weights (n,B) as a file stores them: negative weights dropped, rows renormalised, a vertex without
    any weight copies the row of the nearest weighted vertex. ValueError(`empty_message`) when no vertex
    has weight."""
    from scipy.spatial import cKDTree

    raw = np.asarray(raw, dtype=np.float64)
    notes = []
    if (raw < 0).any():
        notes.append(f"{int((raw < 0).sum())} negative weights dropped")
        raw = np.maximum(raw, 0.0)
    sums = raw.sum(axis=1)
    had_weight = sums > 0
    if not had_weight.any():
        raise ValueError(empty_message)
    off = had_weight & (np.abs(sums - 1) > 1e-3)
    if off.any():
        notes.append(f"raw weight sums {sums[had_weight].min():.3g}-{sums.max():.3g} "
                     f"({off.mean():.1%} of vertices off 1), renormalised")
    weights = raw.copy()
    missing = np.flatnonzero(~had_weight)
    if len(missing):
        donors = np.flatnonzero(had_weight)
        _, nearest = cKDTree(np.asarray(vertices)[donors]).query(np.asarray(vertices)[missing])
        weights[missing] = raw[donors[nearest]]
    weights /= weights.sum(axis=1, keepdims=True)
    return weights, had_weight, notes


if __name__ == "__main__":
    main()
