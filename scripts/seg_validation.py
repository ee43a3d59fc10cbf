"""Face accuracy of seg checkpoints on a split's validation humanoids, per character, source and style.

    .venv/bin/python scripts/seg_validation.py cagenet_engine/checkpoints/seg out/training/seg_hks/seg \
        out/training/seg_xyz/seg --split out/training/split_seg_humanoid.json --json out/seg_compare.json
    .venv/bin/python scripts/seg_validation.py cagenet_engine/checkpoints/seg \
        --split out/training/split_seg_humanoid.json --smoothing 0,0.001,0.003,0.005
    .venv/bin/python scripts/seg_validation.py cagenet_engine/checkpoints/seg out/training/seg48_seed1/seg \
        out/training/seg48_seed2/seg --ensemble --split out/training/split_seg_humanoid.json

Every checkpoint runs on the same validation samples (the training runs' own: the rest pose at the
validation offset, read from the preprocessing cache, built there if missing) through
`training.tasks.seg.validation_metrics`, the measure the training runs select their best epoch by.
Characters are grouped by source (`training.dataset.character_source`: 0ad, anny, stk, shared) and
by style: "realistic" (0 A.D. units, CesiumMan, RiggedFigure, mannequiny: human proportions) or
"stylised" (everything else: Quaternius' big-headed characters, robots, fruit).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

REALISTIC = ("0ad/", "khronos_gltf_samples/CesiumMan", "khronos_gltf_samples/RiggedFigure",
             "godot_demo_projects/ragdoll_physics/mannequiny")


def style(split_id: str) -> str:
    """ "realistic" or "stylised" (module docstring)."""
    return "realistic" if split_id.startswith(REALISTIC) else "stylised"


def validation_set(split_path, rest=()):
    """(split, dataset) of the split's validation samples, as the seg training runs measure them: read
    from the preprocessing cache, built there if missing. `rest`: further `training.train seg` options."""
    import torch

    from training import config as config_module
    from training import dataset, preprocess
    from training.device import setup_distributed
    from training.tasks import seg

    torch.set_num_threads(1)
    options = ["--split", str(split_path), "--threads", "1", "--workers", "1", *rest]
    config = config_module.parse(["seg", *options])
    context = setup_distributed(config.device)
    split = dataset.load_split(config)
    _, validation_options = seg.preprocess_options(config)
    records = preprocess.preprocess_all(split.validation, validation_options, config.cache_dir, workers=1)
    records = [r for r in records if "error" not in r]
    samples = dataset.CageSampleDataset([[r] for r in records], **dataset.dataset_options(config, context))
    return split, samples


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+", help="seg checkpoints, NAME of NAME.npz + NAME.json")
    parser.add_argument("--split", default="training/split.json")
    parser.add_argument("--json", type=Path, help="write the table's numbers here as well")
    parser.add_argument(
        "--rotations", default="0", help="degrees about +Z to turn every character by, comma-separated: "
        "one column per checkpoint and angle (an HKS net's input does not change)"
    )
    parser.add_argument(
        "--smoothing", default="0", help="smoothing times of the cage logits (`segment`'s smoothing; 0: raw, "
        "as the training runs select their best epoch), comma-separated: one column per checkpoint and time"
    )
    parser.add_argument(
        "--ensemble", action="store_true", help="also score all the checkpoints given as one ensemble (the "
        "mean of their logits, as an ensemble checkpoint runs in `segment`): a column per angle and time"
    )
    args, rest = parser.parse_known_args(argv)

    from training.model import load_model
    from training.tasks import seg

    split, val_set = validation_set(args.split, rest)
    ids = split.ids
    results = {}
    angles = [float(a) for a in args.rotations.split(",")]
    times = [float(t) for t in args.smoothing.split(",")]
    nets = {str(path): load_model(path, kind="seg")[0] for path in args.checkpoints}
    if args.ensemble:
        nets[f"ensemble of {len(args.checkpoints)}"] = list(nets.values())
    for path, model in nets.items():
        seg_input = model[0].seg_input if isinstance(model, list) else model.seg_input
        for angle in angles:
            for time in times:
                metrics = seg.validation_metrics(model, val_set, rotation=np.radians(angle), smoothing=time)
                column = str(path) + (f" @{angle:g}deg" if angle else "")
                column += f" smoothed {time:g}" if time else ""
                results[column] = {"seg_input": seg_input, "per_character": metrics["per_character"]}
    characters = sorted(next(iter(results.values()))["per_character"], key=lambda n: ids[n])
    sources = split.sources
    header = "| validation humanoid | source | style | " + " | ".join(results) + " |"
    lines = [header, "|" + "---|" * (3 + len(results))]
    for name in characters:
        split_id = ids[name]
        row = [results[p]["per_character"][name] for p in results]
        lines.append(f"| {split_id} | {sources[name]} | {style(split_id)} | "
                     + " | ".join(f"{a:.3f}" for a in row) + " |")
    groups = {}
    for name in characters:
        split_id = ids[name]
        for group in (f"source {sources[name]}", f"style {style(split_id)}", "all"):
            groups.setdefault(group, []).append(name)
    for group, names in sorted(groups.items()):
        means = [np.mean([results[p]["per_character"][n] for n in names]) for p in results]
        lines.append(f"| **mean, {group}** ({len(names)}) | | | "
                     + " | ".join(f"**{m:.3f}**" for m in means) + " |")
    print("\n".join(lines))
    summary = {"checkpoints": results, "split_ids": {n: ids[n] for n in characters},
               "groups": {g: names for g, names in groups.items()}}
    if args.json:
        args.json.write_text(json.dumps(summary, indent=1))
    return summary


if __name__ == "__main__":
    main()
