"""Benchmark of one whole `skin_weights` call on a ~20K-vertex multi-part character with ~50 bones.

    .venv/bin/python benchmarks/bench_skin.py [--checkpoint NAME] [--repeats 2] [--methods heat,network]
                                              [--subdivide N]

Both methods run in the same process, side by side: "heat" (bone heat on the mesh, the default since
2026-12-18) and "network" (the cage, MVC and the network: the default before). `--subdivide N` splits
every triangle into four N times first (`igl.upsample`: N = 3 gives 1.3M vertices) to measure the heat's
time and peak memory on a film-sized mesh; 2026-12-18, heat alone, 1 thread: 56 s and 3.9 GiB peak RSS
(before the visibility rule; with it, N = 2, 660K faces: 10.4 s, 1.0 GiB). Counting only faces against
the ray (a ray that leaves through a face goes on, up to 16 times) costs a little: N = 2, the same process,
13.3 / 13.4 s against 10.6 / 12.0 s for the first hit alone (heat alone, 1 thread).

The character is generated (capsule body parts with five three-jointed fingers per hand, eyes inside the
head, open clothes tubes around the body: 59 parts, ~21K vertices) and rigged with 52 bones. Prints the
seconds of every pipeline stage, the split of the mapping stage into mean value coordinates and the
product with the logits, the process's peak resident memory, and the load average (the machine is
shared: CPU seconds per stage are given beside wall seconds). The target is <= 12 s end to end.

Without --checkpoint it writes a checkpoint of seeded random weights to a temporary folder and says so:
those weights are UNTRAINED, so only the timings are meaningful (the network costs the same whatever its
weights). The first call in a process also pays for compiling the MVC kernel (numba, cached on disk);
every repeat after it is reported separately.
"""

import argparse
import os
import resource
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from wild_meshes import capsule, open_tube, uv_sphere  # noqa: E402

from cagenet_engine.cage import build_cage  # noqa: E402
from cagenet_engine.checkpoint import save_checkpoint  # noqa: E402
from cagenet_engine.mesh import normalise_unit_box  # noqa: E402
from cagenet_engine.mvc import CageBinding  # noqa: E402
from cagenet_engine.pipeline import UntrainedCheckpointWarning, skin_weights  # noqa: E402
from cagenet_engine.skeleton import Skeleton  # noqa: E402
from cagenet_engine.specification import default_architecture, input_metadata, parameter_shapes  # noqa: E402

RINGS, SEGMENTS = 16, 20  # capsule resolution: 302 vertices per body part


def rigged_character():
    """(V (n,3), F (m,3), part_ids (n,), Skeleton with 52 bones): a T-posed figure about 1.8 tall."""
    bones = []  # (name, head, tail, parent name, part radius or None)

    def bone(name, head, tail, parent, radius):
        bones.append((name, np.array(head, float), np.array(tail, float), parent, radius))

    bone("hips", (0, 0, 0.95), (0, 0, 1.05), None, 0.15)
    bone("spine", (0, 0, 1.05), (0, 0, 1.18), "hips", 0.15)
    bone("chest", (0, 0, 1.18), (0, 0, 1.32), "spine", 0.16)
    bone("upper_chest", (0, 0, 1.32), (0, 0, 1.42), "chest", 0.15)
    bone("neck", (0, 0, 1.42), (0, 0, 1.52), "upper_chest", 0.05)
    bone("head", (0, 0, 1.52), (0, 0, 1.75), "neck", None)  # the head is a sphere, below
    for side, s in (("L", 1.0), ("R", -1.0)):
        bone(f"shoulder.{side}", (s * 0.04, 0, 1.4), (s * 0.17, 0, 1.4), "upper_chest", 0.05)
        bone(f"upper_arm.{side}", (s * 0.17, 0, 1.4), (s * 0.45, 0, 1.4), f"shoulder.{side}", 0.045)
        bone(f"forearm.{side}", (s * 0.45, 0, 1.4), (s * 0.7, 0, 1.4), f"upper_arm.{side}", 0.038)
        bone(f"hand.{side}", (s * 0.7, 0, 1.4), (s * 0.78, 0, 1.4), f"forearm.{side}", 0.03)
        finger_roots = ((-0.035, -0.02), (-0.02, 0.0), (0.0, 0.0), (0.02, 0.0), (0.035, 0.0))  # (y, z)
        for finger, (dy, dz) in enumerate(finger_roots):
            parent = f"hand.{side}"
            start = np.array([s * 0.78, dy, 1.4 + dz])
            for joint in range(3):
                end = start + np.array([s * 0.028, 0, 0])
                name = f"finger{finger}_{joint}.{side}"
                bone(name, start, end, parent, 0.008)
                parent, start = name, end
        bone(f"thigh.{side}", (s * 0.09, 0, 0.95), (s * 0.1, 0, 0.52), "hips", 0.07)
        bone(f"shin.{side}", (s * 0.1, 0, 0.52), (s * 0.1, 0, 0.1), f"thigh.{side}", 0.055)
        bone(f"foot.{side}", (s * 0.1, 0, 0.1), (s * 0.1, -0.13, 0.04), f"shin.{side}", 0.045)
        bone(f"toe.{side}", (s * 0.1, -0.13, 0.04), (s * 0.1, -0.2, 0.04), f"foot.{side}", 0.035)

    parts = [capsule(head, tail, radius, RINGS, SEGMENTS) for _, head, tail, _, radius in bones if radius]
    parts += [
        uv_sphere((0, 0, 1.63), 0.11, 40, 60),  # head
        uv_sphere((0.04, -0.085, 1.66), 0.02, 10, 16),  # eyes, inside the head
        uv_sphere((-0.04, -0.085, 1.66), 0.02, 10, 16),
        open_tube((0, 0, 0.9), (0, 0, 1.45), 0.19, 20, 64),  # shirt
        open_tube((0.1, 0, 0.5), (0.1, 0, 0.95), 0.09, 12, 40),  # trouser legs
        open_tube((-0.1, 0, 0.5), (-0.1, 0, 0.95), 0.09, 12, 40),
        open_tube((0.17, 0, 1.4), (0.4, 0, 1.4), 0.06, 8, 32),  # sleeves
        open_tube((-0.17, 0, 1.4), (-0.4, 0, 1.4), 0.06, 8, 32),
    ]
    vertices, faces, part_ids, offset = [], [], [], 0
    for index, (V, F) in enumerate(parts):
        vertices.append(V)
        faces.append(F + offset)
        part_ids.append(np.full(len(V), index))
        offset += len(V)
    names = [b[0] for b in bones]
    parents = [-1 if b[3] is None else names.index(b[3]) for b in bones]
    skeleton = Skeleton(names, [b[1] for b in bones], [b[2] for b in bones], parents)
    return np.concatenate(vertices), np.concatenate(faces), np.concatenate(part_ids), skeleton


def write_untrained_checkpoint(path: Path, seed: int = 0) -> Path:
    """A "skin" checkpoint of seeded random weights (fan-in scaled), labelled untrained in its metadata."""
    rng = np.random.default_rng(seed)
    architecture = default_architecture("skin")
    arrays = {}
    for name, shape in parameter_shapes("skin", architecture).items():
        if name.endswith("diffusion_time"):
            arrays[name] = rng.uniform(0.0, 0.1, size=shape)
        elif name.endswith(".bias"):
            arrays[name] = np.zeros(shape)
        else:
            arrays[name] = rng.normal(0.0, 1.0 / np.sqrt(shape[-1]), size=shape)
    metadata = {
        "kind": "skin",
        "architecture": architecture,
        "input": input_metadata("skin", k=128),
        "training": {
            "untrained": True, "note": f"benchmarks/bench_skin.py: seeded random weights (seed {seed})"
        },
        "metrics": {},
    }
    save_checkpoint(path, {name: array.astype(np.float32) for name, array in arrays.items()}, metadata)
    return path


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # kilobytes on Linux


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", help="NAME of a skin checkpoint (NAME.npz + NAME.json)")
    parser.add_argument("--repeats", type=int, default=2, help="calls to time (the first compiles numba)")
    parser.add_argument("--methods", default="heat,network", help="comma-separated skin_weights methods")
    parser.add_argument("--subdivide", type=int, default=0, help="split every triangle into 4, N times")
    args = parser.parse_args()

    V, F, part_ids, skeleton = rigged_character()
    if args.subdivide:
        import igl

        faces_before = len(F)
        V, F = igl.upsample(V, F, number_of_subdivs=args.subdivide)
        part_ids = None  # upsample renumbers the vertices; the parts stay separate components
        print(f"subdivided {args.subdivide} times: {faces_before} -> {len(F)} faces")
    print(f"character: {len(V)} vertices, {len(F)} faces, {len(np.unique(part_ids))} parts, "
          f"{skeleton.n_bones} bones")
    folder = tempfile.TemporaryDirectory()
    checkpoint = args.checkpoint
    if checkpoint is None:
        checkpoint = write_untrained_checkpoint(Path(folder.name) / "skin")
        print("NOTE: no checkpoint given: running on SEEDED RANDOM, UNTRAINED weights. The weights this "
              "produces are meaningless; only the timings are.")
        warnings.simplefilter("ignore", UntrainedCheckpointWarning)
    print(f"peak RSS before the first call: {peak_rss_mib():.0f} MiB")

    for method, repeat in [(m, r) for m in args.methods.split(",") for r in range(args.repeats)]:
        cpu_at_start = {}  # stage -> process CPU seconds (all threads) when it began

        def record(stage, fraction, cpu_at_start=cpu_at_start):
            cpu_at_start[stage] = time.process_time()

        started = time.perf_counter()
        weights, info = skin_weights(
            V, F, skeleton, part_ids=part_ids, checkpoint=checkpoint, return_info=True, progress=record,
            method=method,
        )
        wall = time.perf_counter() - started
        stages = list(cpu_at_start)
        cpu = {
            stage: cpu_at_start[after] - cpu_at_start[stage]
            for stage, after in zip(stages[:-1], stages[1:], strict=True)
        }
        label = "first call (includes numba compile or cache load)" if repeat == 0 else f"repeat {repeat}"
        print(f"\n{method}, {label}: {wall:.2f} s end to end "
              f"({sum(cpu.values()):.2f} s CPU over all threads), peak RSS so far {peak_rss_mib():.0f} MiB, "
              f"load average {os.getloadavg()[0]:.1f}")
        print(f"  {'stage':<12} {'wall s':>7} {'CPU s':>7}")
        for stage, seconds in info["seconds"].items():
            print(f"  {stage:<12} {seconds:7.2f} {cpu.get(stage, sum(cpu.values())):7.2f}")
        print(f"  cage: {info['cage']}" if method == "network" else f"  weld: {info['heat']}")
        assert weights.shape == (len(V), skeleton.n_bones) and np.allclose(weights.sum(axis=1), 1, atol=1e-5)

    if "network" not in args.methods.split(","):
        print(f"peak RSS: {peak_rss_mib():.0f} MiB")
        return
    # The mapping stage computes MVC rows chunk by chunk and multiplies them by the (c,B) logits at once;
    # time the rows alone (one column) on the same cage to split it.
    V_unit, _ = normalise_unit_box(V)
    cage = build_cage(V_unit, F)
    binding = CageBinding(V_unit, cage.vertices, cage.faces)
    started = time.perf_counter()
    binding.to_mesh(np.zeros((len(cage.vertices), 1)))
    rows_only = time.perf_counter() - started
    started = time.perf_counter()
    binding.to_mesh(np.zeros((len(cage.vertices), skeleton.n_bones)))
    with_bones = time.perf_counter() - started
    print(f"\nmapping split: MVC rows {rows_only:.2f} s; with the {skeleton.n_bones}-column product "
          f"{with_bones:.2f} s (product ~{max(with_bones - rows_only, 0):.2f} s); "
          f"{len(V)} x {len(cage.vertices)} coordinates")
    print(f"peak RSS: {peak_rss_mib():.0f} MiB")


if __name__ == "__main__":
    main()
