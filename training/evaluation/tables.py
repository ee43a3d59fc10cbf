"""The Markdown tables of tables.md (and docs/RESULTS.md), from the rows `training.evaluation.measure`
wrote: the targets, skinning (every character, where bone heat succeeds, wild against clean, per
character), organic against hard-surface characters, segmentation, and how the checkpoints were trained.

Means skip NaN (a metric a row does not define); "-" marks a cell with nothing measured.
"""

from __future__ import annotations

import math
from pathlib import Path

from training.evaluation.measure import (
    METHOD_LABELS,
    SEG_METHODS,
    SEG_VARIANTS,
    SKIN_METHODS,
    VARIANTS,
    has_checkpoint,
)

# Issue 12's targets: skinning L1 at most this on clean and every wild variant (F1 targets: 85 raw, 90
# with the add-on's clean-up).
L1_TARGET = 0.25


def report(skin_rows, seg_rows, unavailable, *, skin_checkpoint, seg_checkpoint, nocage_checkpoints) -> str:
    """tables.md: every section below, in the order of docs/RESULTS.md.

    The checkpoints are as for `training_table`; `unavailable` maps a skinning method that could not
    run to the reason.
    """
    sections = [
        tails_line(skin_rows + seg_rows),
        targets_section(skin_rows, seg_rows),
        skinning_tables(skin_rows, unavailable),
        group_table(skin_rows),
        segmentation_table(seg_rows),
        training_table(skin_checkpoint, seg_checkpoint, nocage_checkpoints),
    ]
    return "\n\n".join(sections) + "\n"


TAILS_TEXT = {
    "child": "every method the child rule (a bone ends at its child's head, a leaf continues its parent)",
    "imported": (
        "what a user's armature has: the importer's tails for the .glb, .gltf and .fbx files (the child "
        "rule for the other sources), given to Cage Skin's methods as Skin uses them, repaired where the "
        "importer made them up (`cagenet_engine.repair_tails`)"
    ),
}


def tails_line(rows) -> str:
    """One line saying which bone tails the rows were measured with (`evaluate.py --tails`)."""
    used = sorted({r.get("tails", "child") for r in rows}) or ["child"]
    return "Bone tails: " + "; ".join(f"{TAILS_TEXT.get(t, t)} (`--tails {t}`)" for t in used) + "."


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
    # the "below bone heat on at least 8 of the 15": on more than half of the characters
    ok = None if not (mine["n"] and heat["n"]) else 2 * wins > heat["n"]
    lines.append(
        "| L1 below Automatic Weights (after Merge by Distance) on more than half of the characters where "
        f"it succeeds | ours lower on {wins} of {heat['n']} (mean {_fmt(mine['l1'])} vs {_fmt(heat['l1'])}) "
        f"| {verdict(ok)} |"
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
    l1 = {v: summarise(skin_rows, "ours", v)["l1"] for v in VARIANTS}
    measured = {v: x for v, x in l1.items() if not math.isnan(x)}
    ok = None if not measured else all(x <= L1_TARGET for x in measured.values())
    lines.append(
        f"| L1 <= {L1_TARGET:g} on clean and every wild variant | "
        + ("; ".join(f"{v} {_fmt(x)}" for v, x in measured.items()) or "-")
        + f" | {verdict(ok)} |"
    )
    for method, what, target in (
        ("ours", "raw weights", 0.85),
        ("ours_addon", "with the add-on's clean-up", 0.90),
        ("ours_addon_rigid", "the add-on's defaults: rigid parts and clean-up", 0.90),
    ):
        f1 = {v: summarise(skin_rows, method, v)["f1"] for v in VARIANTS}
        measured = {v: x for v, x in f1.items() if not math.isnan(x)}
        if method != "ours" and not measured:
            continue
        ok = None if not measured else all(x >= target for x in measured.values())
        lines.append(
            f"| F1 >= {100 * target:.0f} ({what}) | "
            + ("; ".join(f"{v} {_fmt(x, percent=True)}" for v, x in measured.items()) or "-")
            + f" | {verdict(ok)} |"
        )
    for method, what in (("ours", "the network, no armature"), ("armature", "from the armature")):
        accuracy = {
            v: _mean([r["accuracy"] for r in seg_rows if r["variant"] == v and r["method"] == method])
            for v in SEG_VARIANTS
        }
        measured = {v: x for v, x in accuracy.items() if not math.isnan(x)}
        if method != "ours" and not measured:
            continue
        ok = None if not measured else all(x >= 0.90 for x in measured.values())
        lines.append(
            f"| segmentation accuracy >= 90% on clean and souped humanoids ({what}) | "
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
    present = [(n, c) for n, c in nocage_checkpoints if has_checkpoint(c)]
    queue = [
        ("skin", skin_checkpoint or DEFAULT_SKIN_CHECKPOINT),
        ("seg", seg_checkpoint or DEFAULT_SEG_CHECKPOINT),
        *present,
    ]
    while queue:
        name, checkpoint = queue.pop(0)
        try:
            _, metadata = load_checkpoint(checkpoint)
        except CheckpointError as error:
            lines.append(f"| {name} | not available ({error}) | | | | | | |")
            continue
        ensemble = metadata.get("ensemble")
        if isinstance(ensemble, dict) and ensemble.get("members"):
            # an ensemble: a row for it (its validation), then one per net, this checkpoint's first
            members = ensemble["members"]
            measured = (ensemble.get("validation") or {}).get("accuracy", {})
            together = [v for k, v in measured.items() if k.startswith("ensemble")]
            lines.append(
                f"| {name}: ensemble of {len(members) + 1} nets (the mean of their logits), the rows below | "
                "| | | | | | " + (f"accuracy {together[0]:.3f} |" if together else "|")
            )
            folder = Path(checkpoint).parent
            queue[:0] = [(f"{name}, member {i}", folder / m) for i, m in enumerate(members, start=1)]
            name = f"{name}, member 0"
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
