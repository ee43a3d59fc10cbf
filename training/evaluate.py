"""Measure Cage Skin against what a user would otherwise use, on the held-out test characters.

    python training/evaluate.py                       # every method and variant; writes out/evaluation/
    python training/evaluate.py --methods bone_heat,bone_heat_merged,nearest_bone --variants clean,soup
    python training/evaluate.py --report              # only rebuild the tables from the rows already measured
    python training/evaluate.py --subset all --methods bone_heat,bone_heat_merged,nearest_bone \\
        --out out/evaluation_all                      # the baselines on every character (they learn nothing)
    python training/evaluate.py --report --figures    # also draw the pictures in docs/results/

Data: the character cache (`python -m training.data.build`, ``--cache``, default $CAGENET_CHARACTER_CACHE or
out/characters) and the test list of `training/split.json`. Every character is evaluated as
imported ("clean": seams split, parts separate, as a user has it) and in three wild variants made with
`training.data.augment` (seeded per character and variant): "soup" (every face its own vertices),
"soup_flipped" (soup with a random half of the faces reversed) and "soup_jitter" (soup with Gaussian vertex
noise, sigma 0.002 of the unit box). Ground truth follows every variant vertex to its source vertex.

Skinning methods (`SKIN_METHODS`): "ours" (`cagenet_engine.skin_weights` with the shipped checkpoint, raw
softmax weights); "ours_addon" (the same with the add-on's default clean-up: at most 4 bones per vertex,
weights below 0.01 dropped, `RIGGING_MAX_INFLUENCES` / `RIGGING_PRUNE_THRESHOLD`); "bone_heat" (Blender's
Automatic Weights on the mesh as given); "bone_heat_merged" (Merge by Distance at Blender's default 1e-4
first, what a user tries next); "nearest_bone"; "nocage" (the paper's baseline: DiffusionNet trained and run
on the mesh itself, no cage: `train_skin.py --no-cage`, `training.baselines.diffusionnet_nocage_weights`);
"bbw" (libigl, where TetGen can mesh the interior). Every method gets the deform bones only (the bones that
carry ground-truth weight).

Metrics per row (one character, one variant, one method), in unit-box units (the cache stores unit-box
coordinates): RigNet's L1, precision, recall and F1 of influential bones (> 1e-4)
(`cagenet_engine.metrics.skinning_metrics`), mean and max LBS vertex distance over the character's own
sampled animation frames (`cagenet_engine.metrics.deformation_distances`), the fraction of vertices left
with no weight, seconds, and whether the method failed (bone heat's "failed to find solution" warning,
TetGen refusing or crashing, an exception). A failed method's weights are scored as the user gets them:
unweighted vertices have L1 1 against their ground truth, and, as Blender's Armature modifier does, they stay
at their rest position in the LBS frames.

Segmentation (skipped with `--no-seg`): face accuracy of `cagenet_engine.segment` ("ours") and of the
no-cage DiffusionNet ("nocage", `train_seg.py --no-cage`) on the humanoid test characters, clean, souped,
and souped with half the faces flipped (the paper's "souped" set); faces are
labelled by CageNet's rule (mean of the three vertices' logits), ground-truth faces by the label two or
three of their corners share.

Outputs in ``--out`` (default out/evaluation): ``skinning.jsonl`` and ``segmentation.jsonl`` (one row per
measurement; a rerun skips rows already there, so an interrupted run resumes), ``tables.md`` (the tables of
docs/RESULTS.md) and ``weights/`` (clean-variant weights for the pictures).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import traceback
import zlib
from pathlib import Path

if __package__ in (None, ""):  # `python training/evaluate.py` from a fresh clone
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import tempfile  # noqa: E402

_blender_home = Path(tempfile.gettempdir()) / "cagenet-evaluate-blender"
os.environ.setdefault("BLENDER_USER_RESOURCES", str(_blender_home / "resources"))
os.environ.setdefault("XDG_CACHE_HOME", str(_blender_home / "cache"))
try:  # bpy must be imported before pymeshlab (both ship libembree4), so before the engine
    import bpy  # noqa: F401

    HAVE_BPY = True
except ImportError:
    HAVE_BPY = False

import numpy as np  # noqa: E402

from cagenet_engine import metrics  # noqa: E402
from training import baselines  # noqa: E402
from training.data import augment  # noqa: E402
from training.data.build import load_index  # noqa: E402
from training.data.character import load_character  # noqa: E402
from training.data.split import load_split  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parent.parent
# where `python -m training.data.build --cache out/characters` writes it, as training reads it
DEFAULT_CACHE = Path(os.environ.get("CAGENET_CHARACTER_CACHE", REPO_ROOT / "out" / "characters"))
DEFAULT_SPLIT = REPO_ROOT / "training" / "split.json"
DEFAULT_OUT = REPO_ROOT / "out" / "evaluation"
# the no-cage baselines' checkpoints (train_*.py --no-cage, copied here from out/training/*_nocage/)
DEFAULT_NOCAGE_SKIN = baselines.NOCAGE_CHECKPOINT_DIR / "nocage_skin"
DEFAULT_NOCAGE_SEG = baselines.NOCAGE_CHECKPOINT_DIR / "nocage_seg"
RESULTS_DIR = REPO_ROOT / "docs" / "results"

VARIANTS = ("clean", "soup", "soup_flipped", "soup_jitter")
SKIN_METHODS = ("ours", "ours_addon", "bone_heat", "bone_heat_merged", "nearest_bone", "nocage", "bbw")
SEG_METHODS = ("ours", "nocage")
SEG_VARIANTS = ("clean", "soup", "soup_flipped")  # the paper's souped test set flips half the faces
JITTER_SIGMA = 0.002  # unit-box units
METHOD_LABELS = {
    "ours": "Cage Skin (ours)",
    "ours_addon": "Cage Skin, add-on clean-up (4 bones, < 0.01 dropped)",
    "bone_heat": "Automatic Weights, as given",
    "bone_heat_merged": "Automatic Weights after Merge by Distance",
    "nearest_bone": "Nearest bone",
    "nocage": "DiffusionNet without cage",
    "bbw": "BBW (libigl + TetGen)",
}


class MethodUnavailable(RuntimeError):
    """A method cannot run in this environment at all (no bpy, no checkpoint): skipped, not a failure."""


# --------------------------------------------------------------------------------------------- inputs


def variant_rng(relative_path, variant, seed):
    """A generator seeded by the run seed, the character's path and the variant: every variant is the same
    whichever others are measured in the same run."""
    return np.random.default_rng([seed, zlib.crc32(f"{relative_path}:{variant}".encode())])


def make_variant(character, variant, rng):
    """`training.data.augment.WildMesh` of one variant of the character's imported rest mesh."""
    mesh = augment.WildMesh.from_character(character)
    if variant == "clean":
        return mesh
    mesh = augment.triangle_soup(mesh)
    if variant == "soup":
        return mesh
    if variant == "soup_flipped":
        return augment.flip_faces(mesh, rng, fraction=0.5)
    if variant == "soup_jitter":
        return augment.jitter_vertices(mesh, rng, sigma=JITTER_SIGMA)
    raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")


SUBSETS = ("test", "validation", "train", "all")


def split_characters(cache_dir, split_path, subset="test", only=None):
    """[(relative path, cache file path)] of one subset of the split that loaded, optionally filtered.

    `subset` "all" takes train + validation + test: only meaningful for the baselines, which learn nothing.
    """
    split = load_split(split_path)
    if subset not in SUBSETS:
        raise ValueError(f"subset must be one of {SUBSETS}, got {subset!r}")
    names = split["train"] + split["validation"] + split["test"] if subset == "all" else split[subset]
    index = load_index(cache_dir)
    if not index:
        raise ValueError(f"{cache_dir} has no index.json; build the cache with python -m training.data.build")
    chosen = []
    for relative_path in names:
        entry = index.get(relative_path, {})
        if entry.get("status") != "ok":
            print(f"skipping {relative_path}: not in the cache ({entry.get('reason', 'missing')})")
            continue
        if only and not any(word in relative_path for word in only):
            continue
        chosen.append((relative_path, Path(cache_dir) / entry["cache_file"]))
    return chosen, split


# ------------------------------------------------------------------------------------------- methods


def _has_checkpoint(name) -> bool:
    """Whether the checkpoint 'NAME' (NAME.npz + NAME.json) has its weights file."""
    from cagenet_engine.checkpoint import checkpoint_paths

    return checkpoint_paths(name)[0].is_file()


def run_skin_method(method, mesh, skeleton, options):
    """One skinning method on one mesh -> `training.baselines.BaselineResult` ((n,B) weights)."""
    if method in ("bone_heat", "bone_heat_merged"):
        if not HAVE_BPY:
            raise MethodUnavailable("bpy is not installed")
        merge = baselines.BLENDER_MERGE_DISTANCE if method == "bone_heat_merged" else None
        return baselines.automatic_weights(mesh.vertices, mesh.faces, skeleton, merge_distance=merge)
    if method == "nearest_bone":
        return baselines.nearest_bone_weights(mesh.vertices, skeleton)
    if method == "bbw":
        return baselines.bbw_weights(mesh.vertices, mesh.faces, skeleton, timeout=options["bbw_timeout"])
    if method == "nocage":
        checkpoint = Path(str(options["nocage_skin_checkpoint"]))
        if not _has_checkpoint(checkpoint):
            raise MethodUnavailable(f"no no-cage checkpoint at {checkpoint}.npz (train_skin.py --no-cage)")
        return baselines.diffusionnet_nocage_weights(mesh.vertices, mesh.faces, skeleton, checkpoint)
    if method in ("ours", "ours_addon"):
        from cagenet_engine import CheckpointError, skin_weights
        from cagenet_engine.pipeline import RIGGING_MAX_INFLUENCES, RIGGING_PRUNE_THRESHOLD

        kwargs = {
            "part_ids": mesh.part_ids,
            "checkpoint": options["skin_checkpoint"],
            **options["skin_options"],
        }
        if method == "ours_addon":
            kwargs.update(max_influences=RIGGING_MAX_INFLUENCES, prune_threshold=RIGGING_PRUNE_THRESHOLD)
        start = time.perf_counter()
        try:
            weights = skin_weights(mesh.vertices, mesh.faces, skeleton, **kwargs)
        except CheckpointError as error:
            raise MethodUnavailable(str(error)) from error
        except (ValueError, RuntimeError, MemoryError) as error:
            empty = np.zeros((len(mesh.vertices), skeleton.n_bones))
            return baselines.BaselineResult(empty, time.perf_counter() - start, True, [repr(error)])
        return baselines.BaselineResult(weights.astype(np.float64), time.perf_counter() - start, False)
    raise ValueError(f"method must be one of {SKIN_METHODS}, got {method!r}")


def deformation_with_rest_for_unweighted(vertices, predicted, target, frames):
    """`metrics.deformation_distances`, where vertices with no predicted weight stay at rest.

    That is what Blender's Armature modifier does with an unweighted vertex; plain LBS would send it to the
    origin. An extra "rest" column (identity matrix in every frame) carries 1 - row sum of the prediction.
    """
    missing = np.clip(1.0 - predicted.sum(axis=1, keepdims=True), 0.0, None)
    predicted = np.hstack([predicted, missing])
    target = np.hstack([target, np.zeros((len(target), 1))])
    identity = np.broadcast_to(np.eye(4), (len(frames), 1, 4, 4))
    return metrics.deformation_distances(vertices, predicted, target, np.concatenate([frames, identity], 1))


def score_skinning(result, mesh, target, frames):
    """Metrics of one method's weights on one variant mesh (dict of floats; NaN where undefined)."""
    weights = result.weights
    totals = weights.sum(axis=1)
    row = {
        "failed": bool(result.failed),
        "seconds": float(result.seconds),
        "unweighted_fraction": float((totals <= 1e-12).mean()),
        **{
            k: v
            for k, v in metrics.skinning_metrics(weights, target).items()
            if k in ("l1", "precision", "recall", "f1")
        },
    }
    if len(frames):
        distances = deformation_with_rest_for_unweighted(mesh.vertices, weights, target, frames)
        row.update(lbs_mean=distances["mean_distance"], lbs_max=distances["max_distance"])
    else:
        row.update(lbs_mean=math.nan, lbs_max=math.nan)
    row["messages"] = [str(m)[:300] for m in result.messages[:3]]
    row.update({k: v for k, v in result.info.items() if isinstance(v, int | float | bool | str)})
    return row


# ----------------------------------------------------------------------------------------- the run


def _read_rows(path):
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _append_row(path, row):
    with open(path, "a") as handle:
        handle.write(json.dumps(row, sort_keys=True, allow_nan=True) + "\n")


def evaluate_skinning(characters, split, args):
    """Measure every (character, variant, method) not yet in skinning.jsonl; returns all rows."""
    path = args.out / "skinning.jsonl"
    done = {(r["character"], r["variant"], r["method"]) for r in _read_rows(path)}
    unavailable = {}
    hard_surface = set(split.get("hard_surface", []))
    options = {
        "skin_checkpoint": args.skin_checkpoint,
        "skin_options": args.skin_options,
        "bbw_timeout": args.bbw_timeout,
        "nocage_skin_checkpoint": args.nocage_skin_checkpoint,
    }
    for relative_path, cache_file in characters:
        character = load_character(cache_file)
        skeleton, deform = character.skeleton(deform_only=True)
        weights = character.weights[:, deform].astype(np.float64)
        frames = character.pose_matrices[:, deform]
        for variant in args.variants:
            mesh = make_variant(character, variant, variant_rng(relative_path, variant, args.seed))
            target = weights[mesh.source_vertex]
            for method in args.methods:
                key = (relative_path, variant, method)
                if key in done or method in unavailable:
                    continue
                try:
                    result = run_skin_method(method, mesh, skeleton, options)
                except MethodUnavailable as error:
                    unavailable[method] = str(error)
                    print(f"{method}: not run ({error})")
                    continue
                except Exception as error:  # one method crashing on one mesh is a result
                    traceback.print_exc()
                    empty = np.zeros((len(mesh.vertices), skeleton.n_bones))
                    result = baselines.BaselineResult(empty, math.nan, True, [repr(error)])
                row = {
                    "character": relative_path,
                    "variant": variant,
                    "method": method,
                    "n_vertices": int(len(mesh.vertices)),
                    "n_faces": int(len(mesh.faces)),
                    "n_bones": int(skeleton.n_bones),
                    "n_frames": int(len(frames)),
                    "hard_surface": relative_path in hard_surface,
                    **score_skinning(result, mesh, target, frames),
                }
                _append_row(path, row)
                (args.out / "weights").mkdir(exist_ok=True)
                np.savez_compressed(
                    args.out / "weights" / f"{Path(relative_path).stem}-{variant}-{method}.npz",
                    weights=result.weights.astype(np.float32),
                )
                print(
                    f"{relative_path} {variant:13s} {method:17s} failed={row['failed']!s:5s} "
                    f"L1={row['l1']:.3f} F1={row['f1']:.3f} unweighted={row['unweighted_fraction']:.3f} "
                    f"lbs={row['lbs_mean']:.4f}/{row['lbs_max']:.3f} {row['seconds']:.2f}s",
                    flush=True,
                )
    return _read_rows(path), unavailable


def evaluate_segmentation(characters, split, args):
    """Face accuracy of `cagenet_engine.segment` and of the no-cage baseline on humanoid test characters,
    clean and souped."""
    from cagenet_engine import CheckpointError, segment
    from cagenet_engine.pipeline import face_labels as predicted_face_labels
    from training.data.seglabels import character_labels
    from training.data.seglabels import face_labels as target_face_labels

    path = args.out / "segmentation.jsonl"
    done = {(r["character"], r["variant"], r["method"]) for r in _read_rows(path)}
    humanoids = set(split.get("humanoid", []))
    methods = list(args.seg_methods)
    nocage_checkpoint = Path(str(args.nocage_seg_checkpoint))
    if "nocage" in methods and not _has_checkpoint(nocage_checkpoint):
        print(f"segmentation (nocage): not run (no {nocage_checkpoint}.npz; train_seg.py --no-cage)")
        methods.remove("nocage")
    for relative_path, cache_file in characters:
        if relative_path not in humanoids:
            continue
        character = load_character(cache_file)
        labels = character_labels(character)
        if not labels.humanoid:
            print(f"{relative_path}: split lists it as humanoid but the labeller says {labels.reason!r}")
            continue
        target = target_face_labels(labels.vertex_labels, character.faces)
        for variant in SEG_VARIANTS:
            mesh = make_variant(character, variant, variant_rng(relative_path, variant, args.seed))
            for method in list(methods):  # a copy: a method without a checkpoint leaves `methods`
                if (relative_path, variant, method) in done:
                    continue
                start = time.perf_counter()
                row = {
                    "character": relative_path,
                    "variant": variant,
                    "method": method,
                    "n_faces": int(len(mesh.faces)),
                }
                try:
                    if method == "ours":
                        _, info = segment(
                            mesh.vertices,
                            mesh.faces,
                            part_ids=mesh.part_ids,
                            checkpoint=args.seg_checkpoint,
                            return_info=True,
                            **args.seg_options,
                        )
                        faces = predicted_face_labels(mesh.faces, info["vertex_logits"])
                    else:
                        faces = baselines.diffusionnet_nocage_face_labels(
                            mesh.vertices, mesh.faces, nocage_checkpoint
                        )
                    row.update(
                        failed=False, accuracy=metrics.segmentation_accuracy(faces, target[mesh.source_face])
                    )
                    if variant == "clean" and method == "ours":
                        (args.out / "weights").mkdir(exist_ok=True)
                        labels_path = args.out / "weights" / f"{Path(relative_path).stem}-seg.npz"
                        np.savez_compressed(labels_path, predicted=faces, target=target)
                except CheckpointError as error:
                    print(f"segmentation ({method}): not run ({error})")
                    methods.remove(method)
                    continue
                except (ValueError, RuntimeError, MemoryError, ArithmeticError) as error:
                    row.update(failed=True, accuracy=0.0, messages=[repr(error)[:300]])
                row["seconds"] = time.perf_counter() - start
                _append_row(path, row)
                print(
                    f"{relative_path} {variant} segmentation {method} accuracy {row['accuracy']:.3f} "
                    f"({row['seconds']:.1f}s)",
                    flush=True,
                )
    return _read_rows(path)


# --------------------------------------------------------------------------------------------- tables


def _mean(values):
    values = [v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
    return sum(values) / len(values) if values else math.nan


def _fmt(value, digits=3, percent=False):
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{100 * value:.1f}" if percent else f"{value:.{digits}f}"


def summarise(rows, method, variant, characters=None):
    """Means over the rows of one method and variant (optionally only `characters`), failures counted."""
    chosen = [
        r
        for r in rows
        if r["method"] == method
        and r["variant"] == variant
        and (characters is None or r["character"] in characters)
    ]
    summary = {
        "n": len(chosen),
        "failures": sum(r["failed"] for r in chosen),
        "silent_gaps": sum(not r["failed"] and r["unweighted_fraction"] > 0 for r in chosen),
    }
    for name in ("l1", "precision", "recall", "f1", "lbs_mean", "lbs_max", "unweighted_fraction", "seconds"):
        summary[name] = _mean([r[name] for r in chosen])
    return summary


def skinning_tables(rows, unavailable):
    """Markdown: the main table, the paired comparison with bone heat, wild robustness, per character."""
    methods = [m for m in SKIN_METHODS if any(r["method"] == m for r in rows)]
    variants = [v for v in VARIANTS if any(r["variant"] == v for r in rows)]
    lines = [
        "### Skinning: every character measured, failures scored as the user gets them",
        "",
        "failed: the method reported failure (bone heat's warning, TetGen, an exception); silent gaps: "
        "no failure reported, yet some vertices left with no weight.",
        "",
        "| method | variant | chars | failed | silent gaps | L1 | precision % | recall % | F1 % | LBS avg "
        "| LBS max | unweighted % | s / char |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for method in methods:
        for variant in variants:
            s = summarise(rows, method, variant)
            if not s["n"]:
                continue
            lines.append(
                f"| {METHOD_LABELS[method]} | {variant} | {s['n']} | {s['failures']} | {s['silent_gaps']} | "
                f"{_fmt(s['l1'])} | "
                f"{_fmt(s['precision'], percent=True)} | {_fmt(s['recall'], percent=True)} | "
                f"{_fmt(s['f1'], percent=True)} | {_fmt(s['lbs_mean'], 4)} | {_fmt(s['lbs_max'])} | "
                f"{_fmt(s['unweighted_fraction'], percent=True)} | {_fmt(s['seconds'], 2)} |"
            )
    for method, reason in unavailable.items():
        lines.append(f"\n{METHOD_LABELS.get(method, method)}: not run ({reason}).")

    lines += ["", "### Where Automatic Weights succeeds (after Merge by Distance, clean meshes)", ""]
    succeeded = {
        r["character"]
        for r in rows
        if r["method"] == "bone_heat_merged" and r["variant"] == "clean" and not r["failed"]
    }
    lines.append(f"Characters where bone heat reported no failure: {len(succeeded)}.")
    lines += [
        "",
        "| method | chars | L1 | F1 % | LBS avg | LBS max | unweighted % |",
        "|---|---|---|---|---|---|---|",
    ]
    for method in methods:
        s = summarise(rows, method, "clean", succeeded)
        if s["n"]:
            lines.append(
                f"| {METHOD_LABELS[method]} | {s['n']} | {_fmt(s['l1'])} | {_fmt(s['f1'], percent=True)} "
                f"| {_fmt(s['lbs_mean'], 4)} | {_fmt(s['lbs_max'])} | "
                f"{_fmt(s['unweighted_fraction'], percent=True)} |"
            )

    lines += [
        "",
        "### Wild variants against the same method's clean L1",
        "",
        "Each cell: mean L1 on the variant, its change against the method's mean clean L1, and the largest "
        "increase of one character's L1 (absolute).",
        "",
        "| method | clean L1 | " + " | ".join(v for v in variants if v != "clean") + " |",
        "|---|---|" + "---|" * (len(variants) - 1),
    ]
    clean_l1 = {(r["character"], r["method"]): r["l1"] for r in rows if r["variant"] == "clean"}
    for method in methods:
        clean = summarise(rows, method, "clean")["l1"]
        cells = []
        for variant in variants[1:]:
            wild = summarise(rows, method, variant)["l1"]
            increases = [
                r["l1"] - clean_l1[(r["character"], method)]
                for r in rows
                if r["method"] == method and r["variant"] == variant and (r["character"], method) in clean_l1
            ]
            change = f"{100 * (wild / clean - 1):+.1f}%" if clean > 0 else "-"
            worst = f"{max(increases):+.3f}" if increases else "-"
            cells.append(f"{_fmt(wild)} ({change}; worst {worst})")
        lines.append(f"| {METHOD_LABELS[method]} | {_fmt(clean)} | " + " | ".join(cells) + " |")

    lines += ["", "### Per character (L1 / F1 %; `fail` = the method reported failure)", ""]
    for variant in variants:
        lines += [
            f"Variant **{variant}**:",
            "",
            "| character | verts | bones | frames | " + " | ".join(METHOD_LABELS[m] for m in methods) + " |",
            "|---|---|---|---|" + "---|" * len(methods),
        ]
        by_key = {(r["character"], r["method"]): r for r in rows if r["variant"] == variant}
        for character in sorted({r["character"] for r in rows if r["variant"] == variant}):
            first = next(r for (c, _), r in by_key.items() if c == character)
            cells = []
            for method in methods:
                r = by_key.get((character, method))
                if r is None:
                    cells.append("-")
                    continue
                cells.append(
                    f"{_fmt(r['l1'])} / {_fmt(r['f1'], percent=True)}" + (" fail" if r["failed"] else "")
                )
            tag = " (hard surface)" if first["hard_surface"] else ""
            lines.append(
                f"| {Path(character).stem}{tag} | {first['n_vertices']} | {first['n_bones']} | "
                f"{first['n_frames']} | " + " | ".join(cells) + " |"
            )
        lines.append("")
    return "\n".join(lines)


def group_table(rows):
    """Markdown: clean-variant means of every method for organic and hard-surface characters apart."""
    methods = [m for m in SKIN_METHODS if any(r["method"] == m for r in rows)]
    lines = [
        "### Organic and hard-surface characters apart (clean meshes)",
        "",
        "| method | group | chars | failed | L1 | F1 % | LBS avg | LBS max |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for method in methods:
        for group, hard in (("organic", False), ("hard surface", True)):
            members = {r["character"] for r in rows if r["hard_surface"] == hard}
            s = summarise(rows, method, "clean", members)
            if s["n"]:
                lines.append(
                    f"| {METHOD_LABELS[method]} | {group} | {s['n']} | {s['failures']} | {_fmt(s['l1'])} | "
                    f"{_fmt(s['f1'], percent=True)} | {_fmt(s['lbs_mean'], 4)} | {_fmt(s['lbs_max'])} |"
                )
    return "\n".join(lines)


def targets_section(skin_rows, seg_rows):
    """Markdown: each target of the issue, the numbers it is judged on, and whether they meet it."""

    def verdict(ok):
        return "not measured" if ok is None else ("met" if ok else "**missed**")

    ours = [r for r in skin_rows if r["method"] == "ours"]
    lines = ["### Targets", "", "| target | measured | verdict |", "|---|---|---|"]
    succeeded = {
        r["character"]
        for r in skin_rows
        if r["method"] == "bone_heat_merged" and r["variant"] == "clean" and not r["failed"]
    }
    mine = summarise(skin_rows, "ours", "clean", succeeded)
    heat = summarise(skin_rows, "bone_heat_merged", "clean", succeeded)
    ok = None if not (mine["n"] and heat["n"]) else mine["l1"] < heat["l1"]
    wins = sum(
        1
        for c in succeeded
        for r in ours
        for h in skin_rows
        if r["character"] == h["character"] == c
        and r["variant"] == h["variant"] == "clean"
        and h["method"] == "bone_heat_merged"
        and r["l1"] < h["l1"]
    )
    lines.append(
        "| L1 below Automatic Weights (after Merge by Distance) where it succeeds | "
        f"ours {_fmt(mine['l1'])} vs {_fmt(heat['l1'])} on {heat['n']} characters; "
        f"ours lower on {wins} | {verdict(ok)} |"
    )
    clean = summarise(skin_rows, "ours", "clean")
    cells, oks = [], []
    for variant in VARIANTS[1:]:
        s = summarise(skin_rows, "ours", variant)
        if s["n"] and clean["n"]:
            ratio = s["l1"] / clean["l1"] - 1.0
            oks.append(ratio <= 0.10)
            cells.append(f"{variant} {_fmt(s['l1'])} ({100 * ratio:+.1f}%)")
    ok = all(oks) if oks else None
    lines.append(
        f"| every wild variant within 10% of ours' clean L1 ({_fmt(clean['l1'])}), mean over characters | "
        f"{'; '.join(cells) or '-'} | {verdict(ok)} |"
    )
    worst = max((r["unweighted_fraction"] for r in ours), default=None)
    ok = None if worst is None else worst == 0.0
    lines.append(
        f"| ours leaves no vertex unweighted | largest unweighted fraction over {len(ours)} rows: "
        f"{_fmt(worst, 4)} | {verdict(ok)} |"
    )
    for method, what in (("ours", "raw weights"), ("ours_addon", "with the add-on's clean-up")):
        f1 = {v: summarise(skin_rows, method, v)["f1"] for v in VARIANTS}
        measured = {v: x for v, x in f1.items() if not math.isnan(x)}
        if method == "ours_addon" and not measured:
            continue
        ok = None if not measured else all(x >= 0.90 for x in measured.values())
        lines.append(
            f"| F1 >= 90 ({what}) | "
            + ("; ".join(f"{v} {_fmt(x, percent=True)}" for v, x in measured.items()) or "-")
            + f" | {verdict(ok)} |"
        )
    accuracy = {
        v: _mean([r["accuracy"] for r in seg_rows if r["variant"] == v and r["method"] == "ours"])
        for v in SEG_VARIANTS
    }
    measured = {v: x for v, x in accuracy.items() if not math.isnan(x)}
    ok = None if not measured else all(x >= 0.90 for x in measured.values())
    lines.append(
        "| segmentation accuracy >= 90% on clean and souped humanoids | "
        + ("; ".join(f"{v} {_fmt(x, percent=True)}%" for v, x in measured.items()) or "-")
        + f" | {verdict(ok)} |"
    )
    return "\n".join(lines)


def training_table(skin_checkpoint=None, seg_checkpoint=None, nocage_checkpoints=()):
    """Markdown: how the evaluated checkpoints were trained, from their own metadata ("training").

    `nocage_checkpoints`: (name, path) of the no-cage baselines, listed when their files exist.
    """
    from cagenet_engine import CheckpointError, load_checkpoint
    from cagenet_engine.pipeline import DEFAULT_SEG_CHECKPOINT, DEFAULT_SKIN_CHECKPOINT

    lines = [
        "### Training of the evaluated checkpoints",
        "",
        "| network | epochs (best) | training s | preprocessing s | cage faces "
        "| training characters / meshes | hardware | validation |",
        "|---|---|---|---|---|---|---|---|",
    ]
    present = [(n, c) for n, c in nocage_checkpoints if _has_checkpoint(c)]
    for name, checkpoint in (
        ("skin", skin_checkpoint or DEFAULT_SKIN_CHECKPOINT),
        ("seg", seg_checkpoint or DEFAULT_SEG_CHECKPOINT),
        *present,
    ):
        try:
            _, metadata = load_checkpoint(checkpoint)
        except CheckpointError as error:
            lines.append(f"| {name} | not available ({error}) | | | | | | |")
            continue
        training = metadata.get("training") or {}
        hyper = training.get("hyper_parameters", {})
        data = training.get("data", {})
        hardware = training.get("hardware", {})
        validation = (metadata.get("metrics") or {}).get("validation", {})
        device = hardware.get("gpu") or hardware.get("device", "?")
        threads = hardware.get("torch_threads", "?")
        where = f"{device}, {hardware.get('cpu_count', '?')} cores, {threads} torch thread(s)"
        measured = ", ".join(f"{k} {v:.3f}" for k, v in validation.items() if isinstance(v, float))
        characters = data.get("train_characters", "?")
        characters = len(characters) if isinstance(characters, list) else characters
        seconds = [training.get(k) for k in ("train_seconds", "preprocess_seconds")]
        seconds = [f"{v:.0f}" if isinstance(v, int | float) else "?" for v in seconds]
        cage = "none (the mesh)" if hyper.get("no_cage") else hyper.get("cage_faces", "?")
        lines.append(
            f"| {name} | {training.get('epochs_done', '?')} ({training.get('best_epoch', '?')}) | "
            f"{seconds[0]} | {seconds[1]} | {cage} | "
            f"{characters} / {data.get('train_meshes', '?')} | {where} | {measured} |"
        )
    return "\n".join(lines)


def segmentation_table(rows):
    if not rows:
        return "### Segmentation\n\nNot run (no segmentation checkpoint)."
    lines = [
        "### Segmentation: face accuracy on humanoid test characters",
        "",
        "| method | variant | chars | failed | accuracy % |",
        "|---|---|---|---|---|",
    ]
    methods = [m for m in SEG_METHODS if any(r["method"] == m for r in rows)]
    for method in methods:
        for variant in SEG_VARIANTS:
            chosen = [r for r in rows if r["variant"] == variant and r["method"] == method]
            if chosen:
                lines.append(
                    f"| {METHOD_LABELS[method]} | {variant} | {len(chosen)} | "
                    f"{sum(r['failed'] for r in chosen)} | "
                    f"{_fmt(_mean([r['accuracy'] for r in chosen]), percent=True)} |"
                )
    columns = [(m, v) for m in methods for v in SEG_VARIANTS]
    lines += [
        "",
        "| character | " + " | ".join(f"{METHOD_LABELS[m]}: {v}" for m, v in columns) + " |",
        "|---|" + "---|" * len(columns),
    ]
    accuracy = {(r["character"], r["method"], r["variant"]): r["accuracy"] for r in rows}
    for character in sorted({r["character"] for r in rows}):
        cells = [_fmt(accuracy.get((character, m, v)), percent=True) for m, v in columns]
        lines.append(f"| {Path(character).stem} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


# -------------------------------------------------------------------------------------------- figures

FIGURE_METHODS = ("ours", "bone_heat_merged", "nearest_bone", "nocage")


VIEWS = {"front": (0, 2, 1, 1.0), "side": (1, 2, 0, -1.0)}  # screen x, screen y, depth axis, depth sign


def draw_mesh(axes, vertices, faces, face_colours, view="front"):
    """A mesh with flat-shaded face colours seen from the front (Blender's -Y) or the side (+X).

    vertices (n,3) float64, faces (m,3) int64, face_colours (m,3) float in [0, 1]. Far faces are drawn
    first (painter's algorithm); wild faces may point either way, so both sides are lit.
    """
    from matplotlib.collections import PolyCollection

    across, up, depth_axis, depth_sign = VIEWS[view]
    corners = vertices[faces]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    shade = 0.55 + 0.45 * np.abs(normals[:, depth_axis])
    order = np.argsort(-depth_sign * corners[:, :, depth_axis].mean(axis=1))
    polygons = corners[order][:, :, [across, up]]
    colours = np.clip(face_colours[order] * shade[order, None], 0.0, 1.0)
    axes.add_collection(PolyCollection(polygons, facecolors=colours, edgecolors="none", antialiased=False))
    low, high = vertices[:, [across, up]].min(axis=0), vertices[:, [across, up]].max(axis=0)
    pad = 0.03 * (high - low).max()
    axes.set_xlim(low[0] - pad, high[0] + pad)
    axes.set_ylim(low[1] - pad, high[1] + pad)
    axes.set_aspect("equal")
    axes.set_axis_off()


def bone_palette(n_bones):
    """(B,3) distinct colours (tab20 then tab20b, cycled)."""
    from matplotlib import colormaps

    base = np.concatenate([colormaps["tab20"].colors, colormaps["tab20b"].colors])[:, :3]
    return base[np.arange(n_bones) % len(base)]


def weight_face_colours(weights, faces, palette):
    """(m,3): every vertex coloured by its weights blended over the bone palette (black if unweighted)."""
    return (weights @ palette)[faces].mean(axis=1)


WILD_FIGURE_VARIANT = "soup_flipped"
WILD_FIGURE_METHODS = ("ours", "bone_heat", "bone_heat_merged", "nocage")


def _stored_weights(out, stem, variant, methods):
    """{method: (n,B) float64} of the weights `evaluate_skinning` stored for one character and variant."""
    found = {}
    for method in methods:
        path = out / "weights" / f"{stem}-{variant}-{method}.npz"
        if path.is_file():
            with np.load(path) as stored:
                found[method] = stored["weights"].astype(np.float64)
    return found


def _weights_figure(plt, vertices, faces, target, predicted, title, path):
    """Ground truth and each method's weights as colours, front and side, with each method's L1."""
    palette = bone_palette(target.shape[1])
    panels = [("ground truth", target)] + [(METHOD_LABELS[m], w) for m, w in predicted.items()]
    figure, axes = plt.subplots(2, len(panels), figsize=(3.2 * len(panels), 7.0), squeeze=False)
    for column, (name, weights) in enumerate(panels):
        colours = weight_face_colours(weights, faces, palette)
        for row, view in enumerate(VIEWS):
            draw_mesh(axes[row, column], vertices, faces, colours, view)
        l1 = "" if weights is target else f"\nL1 {metrics.skinning_metrics(weights, target)['l1']:.3f}"
        axes[0, column].set_title(name + l1, fontsize=9)
    figure.suptitle(title, fontsize=10)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


def draw_figures(characters, out, results_dir, names, seed=0):
    """Pictures for the characters matching `names`: weights as colours (clean, and the soup with half the
    faces flipped), segmentation labels, and LBS error maps of the clean variant."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    results_dir.mkdir(parents=True, exist_ok=True)
    drawn = []
    for relative_path, cache_file in characters:
        if not any(name in relative_path for name in names):
            continue
        stem = Path(relative_path).stem
        character = load_character(cache_file)
        _, deform = character.skeleton(deform_only=True)
        target = character.weights[:, deform].astype(np.float64)
        predicted = _stored_weights(out, stem, "clean", FIGURE_METHODS)
        title = f"{stem}: skin weights as colours (one colour per bone; black = unweighted)"
        path = results_dir / f"weights_{stem}.png"
        drawn.append(
            _weights_figure(plt, character.vertices, character.faces, target, predicted, title, path)
        )
        wild = _stored_weights(out, stem, WILD_FIGURE_VARIANT, WILD_FIGURE_METHODS)
        if wild:
            mesh = make_variant(
                character, WILD_FIGURE_VARIANT, variant_rng(relative_path, WILD_FIGURE_VARIANT, seed)
            )
            title = f"{stem} as a triangle soup with half the faces flipped: weights as colours"
            path = results_dir / f"wild_weights_{stem}.png"
            drawn.append(
                _weights_figure(plt, mesh.vertices, mesh.faces, target[mesh.source_vertex], wild, title, path)
            )

        labels_path = out / "weights" / f"{stem}-seg.npz"
        if labels_path.is_file():
            with np.load(labels_path) as stored:
                face_labels = {"ground truth": stored["target"], "Cage Skin (ours)": stored["predicted"]}
            accuracy = metrics.segmentation_accuracy(
                face_labels["Cage Skin (ours)"], face_labels["ground truth"]
            )
            label_colours = np.asarray(matplotlib.colormaps["tab10"].colors)[:, :3]
            figure, axes = plt.subplots(2, 2, figsize=(6.4, 7.0), squeeze=False)
            for column, (title, labels) in enumerate(face_labels.items()):
                for row, view in enumerate(VIEWS):
                    draw_mesh(
                        axes[row, column], character.vertices, character.faces, label_colours[labels], view
                    )
                axes[0, column].set_title(title, fontsize=9)
            from matplotlib.patches import Patch

            from cagenet_engine import SEGMENT_LABELS

            handles = [Patch(color=label_colours[i], label=name) for i, name in enumerate(SEGMENT_LABELS)]
            figure.legend(handles=handles, loc="lower center", ncol=4, fontsize=8, frameon=False)
            figure.suptitle(f"{stem}: segmentation (face accuracy {100 * accuracy:.1f}%)", fontsize=10)
            figure.tight_layout(rect=(0, 0.06, 1, 1))
            figure.savefig(results_dir / f"segmentation_{stem}.png", dpi=110)
            plt.close(figure)
            drawn.append(results_dir / f"segmentation_{stem}.png")

        frames = character.pose_matrices[:, deform]
        if not len(frames) or not predicted:
            continue
        from cagenet_engine.lbs import linear_blend_skinning

        posed = [linear_blend_skinning(character.vertices, target, m) for m in frames]
        frame = int(np.argmax([np.linalg.norm(p - character.vertices, axis=1).mean() for p in posed]))
        colour_map = matplotlib.colormaps["magma_r"]
        limit = 0.05  # unit-box units; larger errors saturate
        figure, axes = plt.subplots(2, len(predicted), figsize=(3.4 * len(predicted), 7.2), squeeze=False)
        for column, (method, weights) in enumerate(predicted.items()):
            missing = np.clip(1.0 - weights.sum(axis=1, keepdims=True), 0.0, None)
            moved = (
                linear_blend_skinning(character.vertices, weights, frames[frame])
                + missing * character.vertices
            )
            error = np.linalg.norm(moved - posed[frame], axis=1)
            face_error = error[character.faces].mean(axis=1)
            colours = colour_map(np.clip(face_error / limit, 0, 1))[:, :3]
            for row, view in enumerate(VIEWS):
                draw_mesh(axes[row, column], posed[frame], character.faces, colours, view)
            axes[0, column].set_title(
                f"{METHOD_LABELS[method]}\nmean {error.mean():.4f}, max {error.max():.3f}", fontsize=9
            )
        figure.suptitle(
            f"{stem}: LBS vertex error on its most-moving frame (white 0, black >= {limit})", fontsize=10
        )
        figure.tight_layout()
        figure.savefig(results_dir / f"lbs_error_{stem}.png", dpi=110)
        plt.close(figure)
        drawn.append(results_dir / f"lbs_error_{stem}.png")
    for path in drawn:
        print(f"wrote {path}")
    return drawn


# ------------------------------------------------------------------------------------------------ CLI


def build_parser():
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__,
    )
    parser.add_argument("--cache", type=Path, default=DEFAULT_CACHE, help="character cache folder")
    parser.add_argument("--split", type=Path, default=DEFAULT_SPLIT, help="split.json (see --subset)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="where the rows and tables go")
    parser.add_argument("--methods", default=",".join(SKIN_METHODS), help="comma-separated skinning methods")
    parser.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated variants")
    parser.add_argument(
        "--subset",
        choices=SUBSETS,
        default="test",
        help="which characters of the split (all = every loaded character: for the baselines only)",
    )
    parser.add_argument("--characters", default="", help="comma-separated substrings of test paths to keep")
    parser.add_argument("--seed", type=int, default=0, help="seeds the wild variants")
    parser.add_argument("--skin-checkpoint", default=None, help="skin checkpoint NAME (default: shipped)")
    parser.add_argument("--seg-checkpoint", default=None, help="seg checkpoint NAME (default: shipped)")
    parser.add_argument(
        "--nocage-skin-checkpoint", default=DEFAULT_NOCAGE_SKIN, help="no-cage skin NAME (%(default)s)"
    )
    parser.add_argument(
        "--nocage-seg-checkpoint", default=DEFAULT_NOCAGE_SEG, help="no-cage seg NAME (%(default)s)"
    )
    parser.add_argument("--seg-methods", default=",".join(SEG_METHODS), help="comma-separated seg methods")
    parser.add_argument(
        "--cage-faces",
        type=int,
        default=0,
        help="cage face budget for ours (0: the budget each checkpoint was trained with)",
    )
    parser.add_argument("--bbw-timeout", type=float, default=120, help="seconds allowed per BBW solve")
    parser.add_argument("--no-seg", action="store_true", help="skip segmentation")
    parser.add_argument("--report", action="store_true", help="only rebuild tables.md from the stored rows")
    parser.add_argument("--figures", action="store_true", help="also draw docs/results/*.png")
    parser.add_argument(
        "--publish", default="", help="also copy the tables and rows to docs/results/PUBLISH_*.md/.jsonl"
    )
    parser.add_argument(
        "--figure-characters",
        default="Goblin,Llama,player_robot,Animated_Human",
        help="comma-separated substrings of the test characters to draw",
    )
    return parser


def main(argv=None):
    args = build_parser().parse_args(argv)
    args.methods = [m for m in args.methods.split(",") if m]
    args.variants = [v for v in args.variants.split(",") if v]
    args.seg_methods = [m for m in args.seg_methods.split(",") if m]
    for name, chosen, allowed in (
        ("method", args.methods, SKIN_METHODS),
        ("variant", args.variants, VARIANTS),
        ("segmentation method", args.seg_methods, SEG_METHODS),
    ):
        bad = [c for c in chosen if c not in allowed]
        if bad:
            raise SystemExit(f"unknown {name}(s) {bad}; choose from {', '.join(allowed)}")
    args.out.mkdir(parents=True, exist_ok=True)
    only = [w for w in args.characters.split(",") if w]
    characters, split = split_characters(args.cache, args.split, args.subset, only)
    unavailable = {}
    if args.report:
        skin_rows = _read_rows(args.out / "skinning.jsonl")
        seg_rows = _read_rows(args.out / "segmentation.jsonl")
    else:
        # the pipeline runs each network with the cage budget it was trained with unless told otherwise
        args.skin_options = args.seg_options = {"cage_faces": args.cage_faces} if args.cage_faces else {}
        skin_rows, unavailable = evaluate_skinning(characters, split, args)
        seg_rows = [] if args.no_seg else evaluate_segmentation(characters, split, args)
    in_split = {relative_path for relative_path, _ in characters}
    skin_rows = [r for r in skin_rows if r["character"] in in_split]
    seg_rows = [r for r in seg_rows if r["character"] in in_split]
    sections = [
        targets_section(skin_rows, seg_rows),
        skinning_tables(skin_rows, unavailable),
        group_table(skin_rows),
        segmentation_table(seg_rows),
        training_table(
            args.skin_checkpoint,
            args.seg_checkpoint,
            (("no-cage skin", args.nocage_skin_checkpoint), ("no-cage seg", args.nocage_seg_checkpoint)),
        ),
    ]
    tables = "\n\n".join(sections) + "\n"
    (args.out / "tables.md").write_text(tables)
    print(tables)
    if args.publish:
        RESULTS_DIR.mkdir(parents=True, exist_ok=True)
        (RESULTS_DIR / f"{args.publish}_tables.md").write_text(tables)
        for name, rows in (("skinning", skin_rows), ("segmentation", seg_rows)):
            if rows:
                text = "".join(json.dumps(r, sort_keys=True) + "\n" for r in rows)
                (RESULTS_DIR / f"{args.publish}_{name}.jsonl").write_text(text)
        print(f"published tables and rows to {RESULTS_DIR}/{args.publish}_*")
    if args.figures:
        names = [w for w in args.figure_characters.split(",") if w]
        draw_figures(characters, args.out, RESULTS_DIR, names, seed=args.seed)


if __name__ == "__main__":
    main()
