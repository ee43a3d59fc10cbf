"""Make an ensemble seg checkpoint: nets trained on the same characters, run as the mean of their logits.

    .venv/bin/python scripts/seg_ensemble.py out/training/seg48_xyz/seg out/training/seg48_seed1/seg \
        out/training/seg48_seed2/seg --split out/training/split_seg_humanoid.json \
        --out cagenet_engine/checkpoints/seg

The first checkpoint becomes OUT (its arrays and metadata), the others OUT.member1, OUT.member2, ...
beside it, each a whole checkpoint with its own training metadata. OUT's metadata gains
"ensemble": {"members": [...], "validation": ...}: the members' names (what `SegNet.from_checkpoint`
loads), and the validation face accuracy of every net alone and of the ensemble, measured here on the
split's validation humanoids by `scripts/seg_validation.py --ensemble` (raw logits: the measure the
training runs select their best epoch by). The nets must share architecture and input, and the first
must have been trained on every character the others were trained on (other seeds and augmentations of
the same data, or nets trained on a subset of it), so that the licences and credits of OUT cover them
all.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def check_training_characters(metadata: dict, member: dict, member_path, path) -> None:
    """CheckpointError unless every training character of `member` is one of `metadata`'s (the first
    net's), so that the first net's licences and credits cover the whole ensemble."""
    from cagenet_engine.specification import CheckpointError

    first = set(metadata["training"]["data"]["train_characters"])
    extra = sorted(set(member["training"]["data"]["train_characters"]) - first)
    if extra:
        raise CheckpointError(
            f"{member_path}: trained on {len(extra)} characters that {path} was not trained on (first "
            f"{extra[0]}); put the net trained on the most characters first, and give only nets whose "
            "training characters are among its own"
        )


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+", help="seg checkpoints (NAME of NAME.npz + .json), 2+")
    parser.add_argument("--out", required=True, type=Path, help="NAME of the ensemble checkpoint to write")
    parser.add_argument("--split", default="training/split.json")
    args = parser.parse_args(argv)

    from cagenet_engine.checkpoint import checkpoint_paths, load_checkpoint, save_checkpoint
    from cagenet_engine.network import SegNet, check_ensemble_member

    if len(args.checkpoints) < 2:
        parser.error("an ensemble needs two checkpoints or more")
    loaded = [load_checkpoint(path, kind="seg") for path in args.checkpoints]
    arrays, metadata = loaded[0]
    for path, (_, other) in zip(args.checkpoints[1:], loaded[1:], strict=True):
        check_ensemble_member(metadata, other, path, args.checkpoints[0])  # what SegNet checks on loading
        check_training_characters(metadata, other, path, args.checkpoints[0])

    import seg_validation

    summary = seg_validation.main([*map(str, args.checkpoints), "--ensemble", "--split", args.split])
    validation = {
        column: float(np.mean(list(result["per_character"].values())))
        for column, result in summary["checkpoints"].items()
    }
    out_npz, _ = checkpoint_paths(args.out)
    members = []
    for index, path in enumerate(args.checkpoints[1:], start=1):
        name = f"{out_npz.stem}.member{index}"
        targets = checkpoint_paths(out_npz.parent / name)
        for source, target in zip(checkpoint_paths(path), targets, strict=True):
            shutil.copyfile(source, target)
        members.append(name)
    ensemble = {
        "members": members,
        "seeds": [m["training"]["hyper_parameters"].get("train_seed") for _, m in loaded],
        "sources": [str(path) for path in args.checkpoints],
        "validation": {
            "measure": "face accuracy on the split's validation humanoids, raw logits (seg_validation.py)",
            "accuracy": validation,
        },
    }
    metadata = {key: value for key, value in metadata.items() if key != "format_version"}
    save_checkpoint(args.out, arrays, {**metadata, "ensemble": ensemble})
    net = SegNet.from_checkpoint(args.out)  # loads back, members included
    assert len(net.members) == len(args.checkpoints)
    print(f"wrote {out_npz} with {len(members)} members; validation: {validation}")
    return ensemble


if __name__ == "__main__":
    main()
