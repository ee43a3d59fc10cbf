"""DistributedDataParallel as the training uses it, on two CPU processes with the gloo backend.

Two processes join a process group through `training.device.setup_distributed` (the environment
torchrun sets), wrap SkinNet with `device.wrap_model`, draw their samples with `device.make_sampler`
and take one step of the real skinning loss (`training.tasks.skin.step_loss_factory`). DDP must give
every rank the gradient of the mean of the two samples' losses, which is what one process computes on
both samples, and after one Adam step the same parameters on every rank and in the single process.
A lazy run's first epoch on two ranks: rank 0 preprocesses the drawn characters while rank 1 waits, and
both add the same items and step through disjoint shares of the epoch.
"""

import socket

import numpy as np
import pytest

torch = pytest.importorskip("torch")
import torch.distributed as dist  # noqa: E402
import torch.multiprocessing as mp  # noqa: E402
import wild_meshes  # noqa: E402

from cagenet_engine import Skeleton  # noqa: E402
from cagenet_engine.network import skin_features  # noqa: E402
from cagenet_engine.operators import CageOperators  # noqa: E402
from cagenet_engine.specification import default_architecture  # noqa: E402
from training import device, loop  # noqa: E402
from training.config import SkinConfig  # noqa: E402

K = 16
CONFIG = SkinConfig(vertices_per_step=0, lp_weight=0.1)


def _architecture():
    architecture = default_architecture("skin")
    architecture["trunk"].update(width=16, mlp_hidden=[16, 16], dropout=0.0)  # no dropout: deterministic
    architecture["trunk"]["out_features"] = 8
    architecture["head"]["hidden"] = [8]
    return architecture


def _samples():
    """Two small cages (ellipsoids) with skeletons, P rows and target weights, as the dataset yields them."""
    from training.model import TorchOperators

    samples = []
    for index, radius in enumerate(((1.0, 0.6, 0.5), (0.8, 0.8, 1.2))):
        vertices, faces = wild_meshes.uv_sphere(radius=radius, n_rings=6, n_segments=10)
        operators = CageOperators.compute(vertices, faces, k=K)
        n_bones = 3 + index
        heads = np.stack([np.linspace(-0.5, 0.5, n_bones), np.zeros(n_bones), np.zeros(n_bones)], axis=1)
        tails = heads + np.array([0.0, 0.0, 0.3])
        skeleton = Skeleton([f"b{i}" for i in range(n_bones)], heads, tails, np.arange(-1, n_bones - 1))
        distance = skeleton.distances(vertices).astype(np.float32)
        vertex_features, pair_features = skin_features(operators, vertices, skeleton, distance)
        rng = np.random.default_rng(index)
        mvc = rng.random((40, len(vertices))).astype(np.float32)
        mvc /= mvc.sum(axis=1, keepdims=True)
        weights = rng.dirichlet(np.ones(n_bones), size=40).astype(np.float32)
        arrays = {
            "rows": np.arange(40),
            "mirror_rows": np.where(np.arange(40) < 20, np.arange(40) + 20, np.arange(40) - 20),
            "bone_mirror": np.arange(n_bones)[::-1].copy(),
            "vertex_features": vertex_features.astype(np.float32),
            "pair_features": pair_features.astype(np.float32),
            "weights": weights,
        }
        tensors = {
            name: torch.as_tensor(value, dtype=torch.float32 if value.dtype.kind == "f" else torch.int64)
            for name, value in arrays.items()
        }
        samples.append(
            {
                "arrays": arrays,
                "tensors": tensors,
                "mvc": mvc,
                "operators": TorchOperators.from_numpy(operators),
            }
        )
    return samples


def _one_step(model, samples, indices):
    """Gradients (flat, after backward of the mean loss over `indices`) and parameters after one Adam step."""
    from training.tasks.skin import step_loss_factory

    step_loss = step_loss_factory(CONFIG, torch.device("cpu"))
    optimizer, _ = loop.make_optimizer(model.parameters(), 1e-3, 50)
    optimizer.zero_grad()
    rng = np.random.default_rng(0)
    loss = sum(step_loss(model, samples[i], rng)["loss"] for i in indices) / len(indices)
    loss.backward()
    gradients = torch.cat([p.grad.flatten() for p in model.parameters()]).clone()
    optimizer.step()
    parameters = torch.cat([p.detach().flatten() for p in model.parameters()]).clone()
    return gradients, parameters


def _join_as(rank, world_size, port):
    """Set the environment torchrun would give process `rank` of `world_size`, one torch thread."""
    import os

    os.environ.update(
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
        RANK=str(rank),
        WORLD_SIZE=str(world_size),
        LOCAL_RANK=str(rank),
    )
    torch.set_num_threads(1)


def _worker(rank, world_size, port, results):
    _join_as(rank, world_size, port)
    from training.model import SkinNet

    context = device.setup_distributed("cpu")
    assert context.distributed and dist.get_backend() == "gloo"
    device.seed_everything(rank + 100)  # different on purpose: DDP must broadcast rank 0's parameters
    if rank == 0:
        device.seed_everything(0)
    model = device.wrap_model(SkinNet(_architecture(), k=K), context)
    samples = _samples()
    indices = list(device.make_sampler(samples, context, seed=0))
    gradients, parameters = _one_step(model, samples, indices)
    mean = device.all_reduce_mean({"value": float(rank)}, context)
    results[rank] = {"indices": indices, "gradients": gradients, "parameters": parameters, "mean": mean}
    device.teardown_distributed()


def _free_port():
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def test_ddp_on_two_gloo_processes_matches_one_process_on_both_samples():
    from training.model import SkinNet

    manager = mp.Manager()
    results = manager.dict()
    mp.spawn(_worker, args=(2, _free_port(), results), nprocs=2, join=True)
    results = dict(results)

    assert sorted(results[0]["indices"] + results[1]["indices"]) == [0, 1]  # disjoint shares, all covered
    assert results[0]["mean"]["value"] == results[1]["mean"]["value"] == 0.5

    device.seed_everything(0)
    single = SkinNet(_architecture(), k=K)
    gradients, parameters = _one_step(single, _samples(), [0, 1])
    for rank in (0, 1):
        torch.testing.assert_close(results[rank]["gradients"], gradients, rtol=1e-4, atol=1e-6)
        torch.testing.assert_close(results[rank]["parameters"], parameters, rtol=1e-5, atol=1e-6)
    assert not torch.allclose(gradients, torch.zeros_like(gradients))


def test_one_process_context_without_torchrun(monkeypatch):
    for name in ("WORLD_SIZE", "RANK", "LOCAL_RANK"):
        monkeypatch.delenv(name, raising=False)
    context = device.setup_distributed("cpu")
    assert (context.rank, context.world_size, context.is_main, context.distributed) == (0, 1, True, False)
    model = torch.nn.Linear(2, 2)
    assert device.wrap_model(model, context) is model
    with pytest.raises(ValueError, match="device"):
        device.choose_device("tpu")


def _lazy_worker(rank, world_size, port, arguments, results):
    _join_as(rank, world_size, port)
    from training import config, dataset
    from training.tasks import skin

    context = device.setup_distributed("cpu")
    run = config.parse(["skin", *arguments])
    split = dataset.load_split(run)
    options, _ = skin.preprocess_options(run)
    train_set = dataset.training_set(run, split, options, skin.training_groups, context)
    sampler = dataset.epoch_sampler(run, context, train_set)
    train_set.set_epoch(1)  # collective: rank 0 preprocesses, rank 1 waits and reads the cache
    sampler.set_epoch(1)
    results[rank] = {
        "groups": list(train_set.group_characters),
        "steps": [train_set.drawn_record(index)["path"] for index in sampler],
        "drawn": sorted({train_set.names[i] for i in train_set.draws(1)}),
    }
    device.teardown_distributed()


def test_ddp_ranks_of_a_lazy_run_add_the_same_characters_and_share_the_epoch(tmp_path, monkeypatch):
    from test_training import TINY, write_cache

    monkeypatch.setenv("CAGENET_MVC_BACKEND", "numpy")  # inherited by the spawned ranks
    data_dir, split = write_cache(tmp_path / "characters", seeds=(0, 1, 2, 3))
    arguments = [
        "--data-dir", str(data_dir), "--split", str(split), "--cache-dir", str(tmp_path / "pre"),
        "--work-dir", str(tmp_path / "w"), "--posed-variants", "0", "--samples-per-epoch", "2", *TINY,
    ]  # fmt: skip
    manager = mp.Manager()
    results = manager.dict()
    mp.spawn(_lazy_worker, args=(2, _free_port(), arguments, results), nprocs=2, join=True)
    results = dict(results)
    assert results[0]["groups"] == results[1]["groups"]  # the same items in the same order
    assert sorted(results[0]["groups"]) == results[0]["drawn"]  # one rest pose of each drawn character
    assert len(results[0]["steps"]) == len(results[1]["steps"]) == 1
    assert sorted(results[0]["steps"] + results[1]["steps"]) == sorted(
        str(path)
        for path in (tmp_path / "pre" / "samples").glob("skin_*.npz")
        if "synthetic_3" not in path.name
    )
