"""What the evaluation measures: the characters, their wild variants, the methods, and one score per
(character, variant, method) row.

Variants (`VARIANTS`) of each character's imported rest mesh, made with `training.data.augment` and
seeded per character and variant: "clean" (as imported), "soup" (every face its own vertices),
"soup_flipped" (soup with a random half of the faces reversed), "soup_jitter" (soup with Gaussian vertex
noise, sigma `JITTER_SIGMA`). Ground truth follows every variant vertex to its source vertex.
Skinning methods are `SKIN_METHODS` (see `run_skin_method`), segmentation methods `SEG_METHODS`.
"""

from __future__ import annotations

import math
import time
import traceback
import zlib
from pathlib import Path

import numpy as np

from cagenet_engine import metrics
from training import baselines
from training.data import augment
from training.data.build import load_index
from training.data.character import TAILS, load_character
from training.data.split import load_split
from training.evaluation import HAVE_BPY, store

VARIANTS = ("clean", "soup", "soup_flipped", "soup_jitter")
SKIN_METHODS = (
    "ours",
    "ours_addon",
    "ours_rigid",
    "ours_addon_rigid",
    "network",
    "network_addon_rigid",
    "bone_heat",
    "bone_heat_merged",
    "nearest_bone",
    "nocage",
    "bbw",
)
SEG_METHODS = ("ours", "armature", "nocage")
SEG_VARIANTS = ("clean", "soup", "soup_flipped")  # the paper's souped test set flips half the faces
JITTER_SIGMA = 0.002  # unit-box units
METHOD_LABELS = {
    "ours": "Cage Skin (ours)",
    "ours_addon": "Cage Skin, add-on clean-up (8 bones, < 0.01 dropped)",
    "ours_rigid": "Cage Skin, rigid parts",
    "ours_addon_rigid": "Cage Skin, rigid parts and add-on clean-up",
    "network": "Cage Skin's network (CageNet on the cage)",
    "network_addon_rigid": "Cage Skin's network, rigid parts and add-on clean-up",
    "bone_heat": "Automatic Weights, as given",
    "bone_heat_merged": "Automatic Weights after Merge by Distance",
    "nearest_bone": "Nearest bone",
    "armature": "Cage Skin from the armature (bone heat, skeleton rules)",
    "nocage": "DiffusionNet without cage",
    "bbw": "BBW (libigl + TetGen)",
}


# Bone tails the methods get (`evaluate.py --tails`). "child": every method the cache's child-rule tails
# (`training.data.character.derive_tails`), what the tables have always used. "imported": what a user's
# armature has in Blender: the importer's tails for the files Blender imports (IMPORTED_BY_BLENDER; other
# sources' stored tails are their loaders' guesses, so they keep the child rule), with Cage Skin's own
# methods given them as Skin uses them, repaired by `cagenet_engine.repair_tails` where the importer made
# them up (glTF stores no tails).
IMPORTED_BY_BLENDER = (".glb", ".gltf", ".fbx")


def evaluation_skeletons(character, relative_path, tails="child"):
    """(skeleton for the baselines, skeleton for Cage Skin's methods, deform bone indices) of a cached
    character under the `tails` protocol (TAILS); both skeletons have the same bones, in the same order."""
    from cagenet_engine import repair_tails

    if tails not in TAILS:
        raise ValueError(f"tails must be one of {TAILS}, got {tails!r}")
    imported = tails == "imported" and relative_path.endswith(IMPORTED_BY_BLENDER)
    skeleton, deform = character.skeleton(deform_only=True, tails="imported" if imported else "child")
    ours = repair_tails(skeleton)[0] if imported else skeleton
    return skeleton, ours, deform


def check_tails(rows, tails, path):
    """SystemExit when stored `rows` were measured under another tails protocol than `tails`."""
    other = sorted({r.get("tails", "child") for r in rows} - {tails})
    if other:
        raise SystemExit(
            f"{path} holds rows measured with --tails {other[0]}; measure --tails {tails} into another --out"
        )


class MethodUnavailable(RuntimeError):
    """A method cannot run in this environment at all (no bpy, no checkpoint): skipped, not a failure."""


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


_REPO = Path(__file__).resolve().parents[2]


def add_character_arguments(parser, *, subset="validation"):
    """--subset, --cache and --split of a script that reads one subset of the cached characters
    (`split_characters`)."""
    parser.add_argument("--subset", default=subset)
    parser.add_argument("--cache", type=Path, default=_REPO / "out" / "characters")
    parser.add_argument("--split", type=Path, default=_REPO / "training" / "split.json")


def print_mean_table(title, table):
    """A markdown table of {name: [(L1, F1), ...]}: the characters, mean L1 and mean F1 % of each row."""
    print(f"\n| {title} | characters | L1 | F1 % |\n|---|---|---|---|")
    for name, values in table.items():
        l1, f1 = np.mean(values, axis=0)
        print(f"| {name} | {len(values)} | {l1:.3f} | {100 * f1:.1f} |")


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


def has_checkpoint(name) -> bool:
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
        if not has_checkpoint(checkpoint):
            raise MethodUnavailable(
                f"no no-cage checkpoint at {checkpoint}.npz (python -m training.train skin --no-cage)"
            )
        return baselines.diffusionnet_nocage_weights(mesh.vertices, mesh.faces, skeleton, checkpoint)
    if method in OURS_METHODS:
        return _ours(method, mesh, skeleton, options)
    raise ValueError(f"method must be one of {SKIN_METHODS}, got {method!r}")


# Our methods are one skin_weights run per engine method and mesh, and post-processings of it: ours
# (skin_weights' default method, bone heat, raw), ours_addon (the add-on's cap and pruning), ours_rigid
# (`rigid_part_weights`), ours_addon_rigid (rigid, then cap and pruning, the order of
# skin_weights(rigid_parts=True, max_influences=..., prune_threshold=...): the add-on's defaults); network
# and network_addon_rigid: the same with skin_weights(method="network").
OURS_METHODS = ("ours", "ours_addon", "ours_rigid", "ours_addon_rigid", "network", "network_addon_rigid")


def _ours(method, mesh, skeleton, options):
    """One of OURS_METHODS on one mesh; the raw weights of each engine method are computed once per mesh
    (kept in options["ours_raw"] for the next method on the same mesh object)."""
    from cagenet_engine import (
        RIGGING_MAX_INFLUENCES,
        RIGGING_PRUNE_THRESHOLD,
        CheckpointError,
        limit_influences,
        rigid_part_weights,
        skin_weights,
    )

    engine_method = "network" if method.startswith("network") else None
    memo = options.setdefault("ours_raw", {}).setdefault(engine_method, {})
    if memo.get("mesh") is not mesh:
        memo.clear()
        kwargs = {
            "part_ids": mesh.part_ids,
            "checkpoint": options["skin_checkpoint"],
            **options["skin_options"],
        }
        if engine_method is not None:
            kwargs["method"] = engine_method
        start = time.perf_counter()
        try:
            memo["weights"] = skin_weights(mesh.vertices, mesh.faces, skeleton, **kwargs).astype(np.float64)
            memo["error"] = None
        except CheckpointError as error:
            raise MethodUnavailable(str(error)) from error
        except (ValueError, RuntimeError, MemoryError) as error:
            memo["weights"], memo["error"] = None, error
        memo["mesh"], memo["seconds"] = mesh, time.perf_counter() - start
    if memo["error"] is not None:
        empty = np.zeros((len(mesh.vertices), skeleton.n_bones))
        return baselines.BaselineResult(empty, memo["seconds"], True, [repr(memo["error"])])
    start = time.perf_counter()
    weights = memo["weights"]
    if method in ("ours_rigid", "ours_addon_rigid", "network_addon_rigid"):
        weights = rigid_part_weights(mesh.vertices, mesh.faces, weights, part_ids=mesh.part_ids)
    if method in ("ours_addon", "ours_addon_rigid", "network_addon_rigid"):
        weights = limit_influences(
            weights, max_influences=RIGGING_MAX_INFLUENCES, prune_threshold=RIGGING_PRUNE_THRESHOLD
        )
    seconds = memo["seconds"] + time.perf_counter() - start
    return baselines.BaselineResult(np.asarray(weights, np.float64), seconds, False)


def artist_target(character):
    """(deform-only Skeleton, (n, D) float64 artists' weights of its bones, clipped at 0): what the
    skinning of a cached character is scored against."""
    skeleton, deform = character.skeleton(deform_only=True)
    return skeleton, np.clip(character.weights[:, deform].astype(np.float64), 0.0, None)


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


def evaluate_skinning(characters, split, args):
    """Measure every (character, variant, method) not yet in skinning.jsonl; returns all rows."""
    path = args.out / "skinning.jsonl"
    tails = args.tails
    stored = store.read_rows(path)
    check_tails(stored, tails, path)
    done = {(r["character"], r["variant"], r["method"]) for r in stored}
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
        skeleton, ours_skeleton, deform = evaluation_skeletons(character, relative_path, tails)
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
                    chosen = ours_skeleton if method in OURS_METHODS else skeleton
                    result = run_skin_method(method, mesh, chosen, options)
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
                    "tails": tails,
                    "hard_surface": relative_path in hard_surface,
                    **score_skinning(result, mesh, target, frames),
                }
                store.append_row(path, row)
                store.save_weights(args.out, relative_path, variant, method, result.weights)
                print(
                    f"{relative_path} {variant:13s} {method:17s} failed={row['failed']!s:5s} "
                    f"L1={row['l1']:.3f} F1={row['f1']:.3f} unweighted={row['unweighted_fraction']:.3f} "
                    f"lbs={row['lbs_mean']:.4f}/{row['lbs_max']:.3f} {row['seconds']:.2f}s",
                    flush=True,
                )
    return store.read_rows(path), unavailable


def evaluate_segmentation(characters, split, args):
    """Face accuracy of `cagenet_engine.segment` and of the no-cage baseline on humanoid test characters,
    clean and souped."""
    from cagenet_engine import CheckpointError, segment
    from cagenet_engine.pipeline import face_labels as predicted_face_labels
    from training.data.seglabels import character_labels
    from training.data.seglabels import face_labels as target_face_labels

    path = args.out / "segmentation.jsonl"
    tails = args.tails
    stored = store.read_rows(path)
    check_tails(stored, tails, path)
    done = {(r["character"], r["variant"], r["method"]) for r in stored}
    humanoids = set(split.get("humanoid", []))
    methods = list(args.seg_methods)
    nocage_checkpoint = Path(str(args.nocage_seg_checkpoint))
    if "nocage" in methods and not has_checkpoint(nocage_checkpoint):
        train = "python -m training.train seg --no-cage"
        print(f"segmentation (nocage): not run (no {nocage_checkpoint}.npz; {train})")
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
                    "tails": tails,
                }
                try:
                    if method == "armature":
                        _, skeleton, _ = evaluation_skeletons(character, relative_path, tails)
                        _, info = segment(
                            mesh.vertices, mesh.faces, skeleton=skeleton, part_ids=mesh.part_ids,
                            checkpoint=args.seg_checkpoint, return_info=True, **args.seg_options,
                        )
                        faces = predicted_face_labels(mesh.faces, info["vertex_logits"])
                        row["fell_back"] = info.get("armature")
                    elif method == "ours":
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
                        store.save_face_labels(args.out, relative_path, faces, target)
                except CheckpointError as error:
                    print(f"segmentation ({method}): not run ({error})")
                    methods.remove(method)
                    continue
                except (ValueError, RuntimeError, MemoryError, ArithmeticError) as error:
                    row.update(failed=True, accuracy=0.0, messages=[repr(error)[:300]])
                row["seconds"] = time.perf_counter() - start
                store.append_row(path, row)
                print(
                    f"{relative_path} {variant} segmentation {method} accuracy {row['accuracy']:.3f} "
                    f"({row['seconds']:.1f}s)",
                    flush=True,
                )
    return store.read_rows(path)
