"""The seg net's inputs: HKS alone (the shipped net) or upright positions + HKS ("xyz_hks").

The upright frame's invariants (translation, uniform scale, rotation about +Z), the feature function
that training and inference share, checkpoints that name their input, the shipped HKS net unchanged
(a regression array computed before the option existed), and a small xyz training run.
"""

import json
from pathlib import Path

import numpy as np
import pytest
from test_operators import perturbed_sphere

from cagenet_engine import checkpoint as checkpoint_io
from cagenet_engine import pipeline
from cagenet_engine.network import SegNet, aligned_positions, segmentation_features, upright_positions
from cagenet_engine.operators import HKS_TIMES, CageOperators, heat_kernel_signature
from cagenet_engine.specification import (
    SEG_INPUTS,
    CheckpointError,
    default_architecture,
    input_metadata,
    seg_input_of,
)

K = 32


def tall_sphere(seed=7, n=400):
    """(c,3), (f,3): a bumpy closed surface taller along z than wide, off the origin."""
    vertices, faces = perturbed_sphere(n, seed=seed)
    return vertices * np.array([0.3, 0.3, 1.0]) + np.array([2.0, -1.0, 5.0]), faces


def rotation_about_z(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_upright_positions_span_unit_height_and_follow_rotations_about_z_only():
    vertices, faces = tall_sphere()
    mass = CageOperators.compute(vertices, faces, k=K).mass
    upright = upright_positions(vertices, mass)
    assert upright[:, 2].min() == pytest.approx(-0.5, abs=1e-12)
    assert upright[:, 2].max() == pytest.approx(0.5, abs=1e-12)
    assert mass @ upright[:, :2] == pytest.approx(np.zeros(2), abs=1e-12)  # area-weighted centre
    # translation and uniform scale change nothing (the unit box and world space give the same input)
    moved = upright_positions(3.5 * vertices + np.array([-4.0, 9.0, 0.25]), 2.0 * mass)
    np.testing.assert_allclose(moved, upright, atol=1e-12)
    # a rotation about +Z rotates x and y by the same angle (what the training augmentation draws)
    rotation = rotation_about_z(0.7)
    turned = upright_positions(vertices @ rotation.T, mass)
    np.testing.assert_allclose(turned, upright @ rotation.T, atol=1e-12)
    # a rotation about x (another up) does not: the frame is not rotation-invariant
    tipped = upright_positions(vertices[:, [0, 2, 1]], mass)
    assert np.abs(tipped - upright).max() > 0.1


def test_aligned_positions_are_the_same_whatever_the_turn_and_put_the_widest_spread_along_x():
    vertices, _ = tall_sphere()
    rng = np.random.default_rng(3)
    mass = rng.uniform(0.5, 1.5, len(vertices))
    # wider along y than x, with more of it on one side (an arm raised): a preferred axis and signs
    vertices = vertices * np.array([1.0, 2.5, 1.0])
    vertices[vertices[:, 1] > vertices[:, 1].mean() + 0.3, 1] += 0.4
    aligned = aligned_positions(vertices, mass)
    np.testing.assert_allclose(aligned[:, 2], upright_positions(vertices, mass)[:, 2], atol=1e-12)
    spread = np.cov(aligned[:, :2].T, aweights=mass)
    assert spread[0, 0] > 2.0 * spread[1, 1] and abs(spread[0, 1]) < 1e-9
    weights = mass / mass.sum()
    assert np.all(weights @ aligned[:, :2] ** 3 >= 0)
    for angle in (0.4, 2.1, 4.0):
        moved = 1.7 * vertices @ rotation_about_z(angle).T + np.array([3.0, -2.0, 1.0])
        np.testing.assert_allclose(aligned_positions(moved, 3.0 * mass), aligned, atol=1e-9)
    # not invariant to anything else: tipped over, the character is another input
    assert not np.allclose(aligned_positions(vertices[:, [0, 2, 1]], mass), aligned, atol=1e-3)


def sphere_features(seg_input):
    """(c, C_in) torch features of `tall_sphere` as the seg net reads them (`seg_input` with positions)."""
    torch = pytest.importorskip("torch")
    vertices, faces = tall_sphere()
    operators = CageOperators.compute(vertices, faces, k=K)
    return torch.as_tensor(segmentation_features(operators, vertices, seg_input=seg_input))


def tiny_xyz_seg_run(tmp_path, monkeypatch, name, *options, epochs=1):
    """The metadata of a tiny "xyz_hks" seg run on test_training's synthetic cache, with `options` added."""
    pytest.importorskip("torch")
    from test_training import TINY, data_arguments, write_cache

    from training import train

    monkeypatch.setenv("CAGENET_MVC_BACKEND", "numpy")  # as test_training's cache fixture
    data_dir, split = write_cache(tmp_path / "characters")
    cache = {"data": data_dir, "split": split, "pre": tmp_path / "preprocess"}
    work = tmp_path / name
    train.main(
        ["seg", *data_arguments(cache), "--work-dir", str(work), "--seg-input", "xyz_hks", *options,
         "--train-eps", "0.02", "--test-eps", "0.02", "--posed-variants", "0", "--faces-per-step", "512",
         "--epochs", str(epochs), "--width", "16", *TINY]
    )
    return work, json.loads((work / "seg.json").read_text())


def test_aligned_training_steps_draw_the_signs_and_turn_little():
    seg_task = pytest.importorskip("training.tasks.seg")
    features = sphere_features("xyz_aligned_hks")
    mirrored = seg_task.rotate_upright(features, 0.0, signs=(-1.0, 1.0)).numpy()
    np.testing.assert_allclose(mirrored[:, 0], -features[:, 0].numpy())
    np.testing.assert_allclose(mirrored[:, 1:], features[:, 1:].numpy())
    assert seg_task.ALIGNED_TURN <= np.radians(30)


@pytest.mark.parametrize(
    "name, own, other",
    [("flatten_hks", slice(3, None), slice(0, 3)), ("flatten_positions", slice(0, 3), slice(3, None))],
)
def test_a_flattened_input_keeps_the_other_columns_and_only_the_mean_of_its_own(name, own, other):
    seg_task = pytest.importorskip("training.tasks.seg")
    features = sphere_features("xyz_hks")
    flat = getattr(seg_task, name)(features).numpy()
    features = features.numpy()
    np.testing.assert_array_equal(flat[:, other], features[:, other])
    means = features[:, own].mean(axis=0)
    np.testing.assert_allclose(flat[:, own], np.broadcast_to(means, flat[:, own].shape))
    assert np.ptp(features[:, own], axis=0).min() > 0  # those columns did tell vertices apart


def recorded_flattenings(monkeypatch):
    """Per training step, the names of the flattenings it made (filled as `training.tasks.seg` steps run)."""
    from training.tasks import seg as seg_task

    steps = []
    for name in ("flatten_hks", "flatten_positions"):
        flatten = getattr(seg_task, name)
        monkeypatch.setattr(
            seg_task, name, lambda features, f=flatten, n=name: steps[-1].append(n) or f(features)
        )
    step_loss_factory = seg_task.step_loss_factory

    def recording_factory(*args, **kwargs):
        step = step_loss_factory(*args, **kwargs)
        return lambda *a, **k: steps.append([]) or step(*a, **k)

    monkeypatch.setattr(seg_task, "step_loss_factory", recording_factory)
    return steps


@pytest.mark.parametrize(
    "options, message",
    [
        (["--seg-input", "xyz_hks", "--hks-dropout", "1"], "--hks-dropout must lie in"),
        (["--hks-dropout", "0.5"], "only the positions: pass --seg-input xyz_hks"),
        (["--seg-input", "xyz_hks", "--xyz-dropout", "-0.1"], "--xyz-dropout must lie in"),
        (["--xyz-dropout", "0.5"], "--seg-input hks does not have"),
        (["--seg-input", "xyz_hks", "--hks-dropout", "0.5", "--xyz-dropout", "0.5"], "must stay below 1"),
    ],
)
def test_dropout_options_out_of_range_or_without_positions_are_refused(options, message):
    config = pytest.importorskip("training.config")
    with pytest.raises(ValueError, match=message):
        config.parse(["seg", *options])


def test_hks_dropout_flattens_about_its_share_of_the_training_steps(tmp_path, monkeypatch):
    pytest.importorskip("torch")
    steps = recorded_flattenings(monkeypatch)
    _, metadata = tiny_xyz_seg_run(tmp_path, monkeypatch, "seg_dropout", "--hks-dropout", "0.5", epochs=4)
    assert metadata["training"]["hyper_parameters"]["hks_dropout"] == 0.5
    made = [name for step in steps for name in step]
    # 8 steps, each flattened with probability 1/2 (seeded): some are, some are not
    assert len(steps) >= 8 and 0 < len(made) < len(steps) and set(made) == {"flatten_hks"}, steps


def test_xyz_dropout_and_hks_dropout_share_one_draw_per_step(tmp_path, monkeypatch):
    pytest.importorskip("torch")
    steps = recorded_flattenings(monkeypatch)
    _, metadata = tiny_xyz_seg_run(
        tmp_path, monkeypatch, "seg_both", "--hks-dropout", "0.4", "--xyz-dropout", "0.4", epochs=4
    )
    hyper = metadata["training"]["hyper_parameters"]
    assert (hyper["hks_dropout"], hyper["xyz_dropout"]) == (0.4, 0.4)
    assert len(steps) >= 8 and all(len(made) <= 1 for made in steps), steps
    made = [name for step in steps for name in step]
    # seeded: of 8 or more steps, some flatten the HKS, some the positions, some neither
    assert 0 < made.count("flatten_hks") and 0 < made.count("flatten_positions") and len(made) < len(steps)


def test_upright_positions_refuse_flat_cages_and_bad_shapes():
    vertices, faces = tall_sphere()
    mass = np.ones(len(vertices))
    flat = vertices.copy()
    flat[:, 2] = 1.0
    with pytest.raises(ValueError, match="flat along z"):
        upright_positions(flat, mass)
    with pytest.raises(ValueError, match=r"\(c,3\) and mass \(c,\)"):
        upright_positions(vertices, mass[:-1])
    with pytest.raises(ValueError, match="non-negative"):
        upright_positions(vertices, -mass)


def test_segmentation_features_by_input_name():
    vertices, faces = tall_sphere()
    operators = CageOperators.compute(vertices, faces, k=K)
    hks = heat_kernel_signature(operators.evals, operators.evecs, HKS_TIMES)
    np.testing.assert_array_equal(segmentation_features(operators), hks)
    both = segmentation_features(operators, vertices, seg_input="xyz_hks")
    assert both.shape == (len(vertices), len(SEG_INPUTS["xyz_hks"])) == (len(vertices), 19)
    np.testing.assert_array_equal(both[:, :3], upright_positions(vertices, operators.mass))
    np.testing.assert_array_equal(both[:, 3:], hks)
    with pytest.raises(ValueError, match="needs the cage's vertices"):
        segmentation_features(operators, seg_input="xyz_hks")
    with pytest.raises(ValueError, match=r"expected shape \(400, 3\)"):
        segmentation_features(operators, vertices[:-1], seg_input="xyz_hks")
    with pytest.raises(ValueError, match="seg_input: expected one of"):
        segmentation_features(operators, vertices, seg_input="xyz")


# The HKS-only seg net shipped until 2026-12-18 (kept as tests/fixtures/checkpoints/seg_hks_2026_12_13):
# its logits at five vertices of tall_sphere(), computed with k=128 by the engine before the xyz input
# existed (commit 23b34d4). An HKS checkpoint must keep giving them.
HKS_CHECKPOINT = Path(__file__).resolve().parent / "fixtures" / "checkpoints" / "seg_hks_2026_12_13"
SHIPPED_VERTICES = [0, 57, 123, 250, 399]
SHIPPED_LOGITS = np.array(
    [
        [9.209729, 0.687634, 1.904661, -2.269644, -4.193465, -1.325733, -2.32916, -2.932999],
        [7.942618, 1.388037, 2.490715, -1.337925, -3.933203, -0.769167, -2.667337, -4.068686],
        [10.057251, 0.553834, 0.875986, -4.177797, -3.677122, -1.666487, -2.533589, -1.285685],
        [9.374041, -0.193542, 1.15861, -2.745532, -3.529245, -1.681211, -1.681893, -1.489597],
        [10.315947, -0.060961, 2.097517, -1.788464, -4.44871, -1.648168, -2.133251, -2.87663],
    ]
)


def test_the_hks_net_shipped_before_loads_as_hks_and_gives_the_logits_it_gave():
    net = SegNet.from_checkpoint(HKS_CHECKPOINT)
    assert net.seg_input == "hks" and seg_input_of(net.metadata) == "hks"
    vertices, faces = perturbed_sphere(400, seed=7)
    vertices = vertices * np.array([0.3, 0.3, 1.0])  # the cage the regression array was computed on
    operators = CageOperators.compute(vertices, faces, k=net.k)
    logits = net(operators)
    np.testing.assert_allclose(logits[SHIPPED_VERTICES], SHIPPED_LOGITS, atol=1e-4)
    np.testing.assert_array_equal(net(operators, net.features(operators, vertices)), logits)


def _metadata(seg_input, **changes):
    metadata = {
        "format_version": checkpoint_io.FORMAT_VERSION,
        "kind": "seg",
        "architecture": default_architecture("seg", seg_input=seg_input),
        "input": input_metadata("seg", k=K, seg_input=seg_input),
        "training": {},
        "metrics": {},
    }
    metadata.update(changes)
    return metadata


def test_checkpoints_name_their_seg_input_and_mismatches_are_refused():
    torch = pytest.importorskip("torch")
    model = pytest.importorskip("training.model")
    assert default_architecture("seg", seg_input="xyz_hks")["trunk"]["in_features"] == 19
    assert input_metadata("seg", seg_input="xyz_hks")["vertex_features"][:3] == [
        "upright_x", "upright_y", "upright_z"
    ]
    arrays = {
        name: tensor.numpy()
        for name, tensor in model.SegNet(k=K, seg_input="xyz_hks").state_dict().items()
    }
    checkpoint_io.validate_checkpoint(arrays, _metadata("xyz_hks"))
    hks_inputs = _metadata("xyz_hks", input=input_metadata("seg", k=K))  # names of 16, trunk of 19
    with pytest.raises(CheckpointError, match="in_features 19 does not match the 16"):
        checkpoint_io.validate_checkpoint(arrays, hks_inputs)
    unknown = _metadata("xyz_hks")
    unknown["input"]["vertex_features"] = ["x", "y", "z"] + unknown["input"]["vertex_features"][3:]
    with pytest.raises(CheckpointError, match="trained on .*'x', 'y', 'z'"):
        checkpoint_io.validate_checkpoint(arrays, unknown)
    with pytest.raises(ValueError, match="does not match seg input 'hks'"):
        model.SegNet(default_architecture("seg", seg_input="xyz_hks"), k=K, seg_input="hks")
    del torch


def test_an_xyz_checkpoint_runs_in_numpy_like_torch_and_segment_reads_world_up(tmp_path, monkeypatch):
    monkeypatch.setenv("CAGENET_MVC_BACKEND", "numpy")  # no numba compilation in a unit test
    torch = pytest.importorskip("torch")
    model = pytest.importorskip("training.model")
    torch.manual_seed(0)
    net = model.SegNet(k=K, seg_input="xyz_hks").double().eval()
    path = tmp_path / "seg_xyz"
    model.export_checkpoint(net.float(), path, {"training": {"smoke": True}})
    numpy_net = SegNet.from_checkpoint(path)
    assert numpy_net.seg_input == "xyz_hks"
    vertices, faces = tall_sphere()
    operators = CageOperators.compute(vertices, faces, k=K)
    features = numpy_net.features(operators, vertices)
    with torch.no_grad():
        torch_logits = net.double()(
            model.TorchOperators.from_numpy(operators, dtype=torch.float64),
            torch.as_tensor(features, dtype=torch.float64),
        ).numpy()
    np.testing.assert_allclose(numpy_net(operators, features), torch_logits, atol=1e-5)
    with pytest.raises(ValueError, match="'xyz_hks' net needs segmentation_features"):
        numpy_net(operators)
    # the pipeline hands the cage (unit box of the given vertices, z kept up) to the feature function:
    # the mesh lying on its side (x and z swapped, a mirror of the same cage) gets other logits
    mesh_vertices, mesh_faces = perturbed_sphere(200, seed=2)
    mesh_vertices = mesh_vertices * np.array([0.3, 0.3, 1.0])
    options = {"cage_faces": 200, "eps": 0.02, "checkpoint": path, "return_info": True}
    _, upright = pipeline.segment(mesh_vertices, mesh_faces, **options)
    _, lying = pipeline.segment(mesh_vertices[:, [2, 1, 0]], mesh_faces[:, ::-1], **options)
    assert np.abs(lying["vertex_logits"] - upright["vertex_logits"]).max() > 1e-3


def test_rotating_the_features_equals_the_features_of_the_rotated_cage():
    torch = pytest.importorskip("torch")
    seg_task = pytest.importorskip("training.tasks.seg")
    vertices, faces = tall_sphere()
    operators = CageOperators.compute(vertices, faces, k=K)
    features = segmentation_features(operators, vertices, seg_input="xyz_hks")
    rotation = rotation_about_z(2.1)
    turned = seg_task.rotate_upright(torch.as_tensor(features), 2.1, scale=0.9).numpy()
    expected = segmentation_features(operators, vertices @ rotation.T, seg_input="xyz_hks")
    expected[:, :3] *= 0.9
    np.testing.assert_allclose(turned, expected, atol=1e-12)


def test_an_xyz_segmentation_run_records_its_input_and_matches_numpy(tmp_path, monkeypatch):
    pytest.importorskip("torch")
    from training import config

    with pytest.raises(ValueError, match="--xyz-scale-jitter must lie in"):
        config.parse(["seg", "--seg-input", "xyz_hks", "--xyz-scale-jitter", "1.5"])
    with pytest.raises(SystemExit):
        config.parse(["seg", "--seg-input", "xyz"])
    work, metadata = tiny_xyz_seg_run(tmp_path, monkeypatch, "seg_xyz")
    assert metadata["input"]["vertex_features"] == list(SEG_INPUTS["xyz_hks"])
    assert metadata["architecture"]["trunk"]["in_features"] == 19
    assert metadata["training"]["hyper_parameters"]["seg_input"] == "xyz_hks"
    assert metadata["metrics"]["numpy_parity"]["max_abs_logit_difference"] < 1e-4
    assert SegNet.from_checkpoint(work / "seg").seg_input == "xyz_hks"


def test_the_shipped_seg_net_reads_positions_and_credits_its_data():
    net = SegNet.from_checkpoint(pipeline.DEFAULT_SEG_CHECKPOINT)
    assert net.seg_input == "xyz_hks"
    licences = net.metadata["training"]["licences"]
    assert licences["0ad"]["licence"] == "CC-BY-SA-3.0" and licences["0ad"]["characters"] > 0
    # an ensemble: every member saw only characters the first net saw, so the first's credits cover them
    members = net.metadata.get("ensemble", {}).get("members", [])
    assert len(net.members) == len(members) + 1
    folder = pipeline.DEFAULT_SEG_CHECKPOINT.parent
    first = set(net.metadata["training"]["data"]["train_characters"])
    for member in members:
        _, metadata = checkpoint_io.load_checkpoint(folder / member, kind="seg")
        assert set(metadata["training"]["data"]["train_characters"]) <= first
        for source, count in metadata["training"]["training_sources"].items():
            assert count <= net.metadata["training"]["training_sources"][source]
        for source, credit in metadata["training"]["licences"].items():
            assert credit["licence"] == licences[source]["licence"]
            assert credit["characters"] <= licences[source]["characters"]


def test_smoothing_the_cage_logits_keeps_constants_tends_to_the_mean_and_checks_its_time():
    from cagenet_engine.network import SEG_SMOOTHING_TIME, smooth_cage_logits

    vertices, faces = tall_sphere()
    operators = CageOperators.compute(vertices, faces, k=K)
    c = operators.n_vertices
    rng = np.random.default_rng(3)
    logits = rng.normal(size=(c, 8))
    np.testing.assert_array_equal(smooth_cage_logits(operators, logits, 0.0), logits)
    # diffusion keeps a constant field and the mass-weighted mean of any field
    constant = np.tile(np.arange(8.0), (c, 1))
    np.testing.assert_allclose(smooth_cage_logits(operators, constant, 0.05), constant, atol=1e-9)
    smoothed = smooth_cage_logits(operators, logits)  # the shipped time
    np.testing.assert_allclose(operators.mass @ smoothed, operators.mass @ logits, rtol=1e-9, atol=1e-9)
    # it smooths: the Dirichlet energy falls, more for a longer time, and a very long one leaves the mean
    def energy(x):
        return float(np.einsum("ij,ij->", x, operators.laplacian @ x))
    longer = smooth_cage_logits(operators, logits, 10 * SEG_SMOOTHING_TIME)
    assert energy(longer) < energy(smoothed) < energy(logits)
    mean = operators.mass @ logits / operators.mass.sum()
    np.testing.assert_allclose(smooth_cage_logits(operators, logits, 1e6), np.tile(mean, (c, 1)), atol=1e-4)
    for bad in (-0.1, float("nan"), float("inf"), "soft", None):
        with pytest.raises(ValueError, match="smoothing time must be"):
            smooth_cage_logits(operators, logits, bad)
    with pytest.raises(ValueError, match=rf"logits: expected \({c}, L\)"):
        smooth_cage_logits(operators, logits[:-1])


def test_segment_smooths_the_network_logits_and_refuses_a_bad_time_before_any_work(tmp_path, monkeypatch):
    monkeypatch.setenv("CAGENET_MVC_BACKEND", "numpy")
    torch = pytest.importorskip("torch")
    model = pytest.importorskip("training.model")
    torch.manual_seed(0)
    path = tmp_path / "seg_xyz"
    net = model.SegNet(k=K, seg_input="xyz_hks").float()
    model.export_checkpoint(net, path, {"training": {"smoke": True}})
    mesh_vertices, mesh_faces = perturbed_sphere(200, seed=2)
    mesh_vertices = mesh_vertices * np.array([0.3, 0.3, 1.0])
    options = {"cage_faces": 200, "eps": 0.02, "checkpoint": path, "return_info": True}
    _, raw = pipeline.segment(mesh_vertices, mesh_faces, smoothing=0.0, **options)
    _, smoothed = pipeline.segment(mesh_vertices, mesh_faces, **options)
    _, stronger = pipeline.segment(mesh_vertices, mesh_faces, smoothing=0.5, **options)
    spread = [float(np.ptp(info["vertex_logits"], axis=0).max()) for info in (raw, smoothed, stronger)]
    assert spread[0] > spread[1] > spread[2]
    seen = []
    with pytest.raises(ValueError, match="smoothing time must be a finite number >= 0"):
        pipeline.segment(mesh_vertices, mesh_faces, smoothing=-1.0, progress=lambda s, f: seen.append(s),
                         **options)
    assert seen == []


def _seg_checkpoints(tmp_path, count, seg_input="xyz_hks"):
    """`count` smoke seg checkpoints of one configuration at other seeds: [(path, torch net)]."""
    torch = pytest.importorskip("torch")
    model = pytest.importorskip("training.model")
    made = []
    for seed in range(count):
        torch.manual_seed(seed)
        net = model.SegNet(k=K, seg_input=seg_input).float()
        path = tmp_path / f"seg_{seed}"
        model.export_checkpoint(net, path, {"training": {"smoke": True, "train_seed": seed}})
        made.append((path, net))
    return made


def _make_ensemble(main, members, **ensemble):
    """Rewrite checkpoint `main` with metadata "ensemble": {"members": members, **ensemble}."""
    arrays, metadata = checkpoint_io.load_checkpoint(main)
    metadata = {key: value for key, value in metadata.items() if key != "format_version"}
    checkpoint_io.save_checkpoint(main, arrays, {**metadata, "ensemble": {"members": members, **ensemble}})


def test_an_ensemble_checkpoint_runs_the_mean_of_its_members_logits(tmp_path, monkeypatch):
    monkeypatch.setenv("CAGENET_MVC_BACKEND", "numpy")
    made = _seg_checkpoints(tmp_path, 3)
    vertices, faces = tall_sphere()
    operators = CageOperators.compute(vertices, faces, k=K)
    singles = [SegNet.from_checkpoint(path) for path, _ in made]
    features = singles[0].features(operators, vertices)
    logits = [net(operators, features) for net in singles]
    assert np.abs(logits[0] - logits[1]).max() > 1e-3  # other seeds, other nets
    _make_ensemble(made[0][0], ["seg_1", "seg_2"])
    ensemble = SegNet.from_checkpoint(made[0][0])
    assert len(ensemble.members) == 3
    np.testing.assert_allclose(ensemble(operators, features), np.mean(logits, axis=0), atol=1e-10)
    from cagenet_engine.network import load_network

    assert len(load_network(made[0][0]).members) == 3  # the pipeline's loader reads the members too
    # segment runs the ensemble: its vertex logits are those of the mean, not of the first net alone
    mesh_vertices, mesh_faces = perturbed_sphere(200, seed=2)
    mesh_vertices = mesh_vertices * np.array([0.3, 0.3, 1.0])
    options = {"cage_faces": 200, "eps": 0.02, "return_info": True, "smoothing": 0.0}
    _, together = pipeline.segment(mesh_vertices, mesh_faces, checkpoint=made[0][0], **options)
    _, alone = pipeline.segment(mesh_vertices, mesh_faces, checkpoint=made[1][0], **options)
    assert np.abs(together["vertex_logits"] - alone["vertex_logits"]).max() > 1e-4
    # the training side's validation scores a list of nets as the same mean (a sample whose rows of P
    # are the cage's own vertices)
    torch = pytest.importorskip("torch")
    model = pytest.importorskip("training.model")
    seg_task = pytest.importorskip("training.tasks.seg")
    c = operators.n_vertices
    sample = {
        "operators": model.TorchOperators.from_numpy(operators, dtype=torch.float32),
        "cage_operators": operators,
        "tensors": {"hks": torch.zeros((c, 1), dtype=torch.float32)},
        "arrays": {"cage_vertices": vertices, "rows": np.arange(c), "face_rows": faces},
        "mvc": np.eye(c),
    }
    nets = [net.float() for _, net in made]
    expected = np.mean(logits, axis=0)[faces].mean(axis=1).argmax(axis=1)
    predicted = seg_task.predict_faces(nets, sample)
    assert np.mean(predicted == expected) > 0.99  # float32 against float64: near-ties may differ
    assert np.mean(seg_task.predict_faces(nets[1], sample) == expected) < np.mean(predicted == expected)


def test_bad_ensembles_are_refused_by_name(tmp_path):
    made = _seg_checkpoints(tmp_path, 2)
    main = made[0][0]
    for members, message in (
        (["seg_9"], "does not exist"),
        (["../seg_1"], "must be a checkpoint name in its folder"),
        ([], "metadata 'ensemble' must be"),
        ("seg_1", "metadata 'ensemble' must be"),
    ):
        _make_ensemble(main, members)
        with pytest.raises(CheckpointError, match=message):
            SegNet.from_checkpoint(main)
    # another input is another configuration
    (other, _), = _seg_checkpoints(tmp_path / "hks", 1, seg_input="hks")
    for suffix in (".npz", ".json"):
        (tmp_path / f"seg_hks{suffix}").write_bytes(other.with_name(other.name + suffix).read_bytes())
    _make_ensemble(main, ["seg_hks"])
    with pytest.raises(CheckpointError, match="its architecture differs"):
        SegNet.from_checkpoint(main)
    # a member that is an ensemble itself
    _make_ensemble(made[1][0], ["seg_0"])
    _make_ensemble(main, ["seg_1"])
    with pytest.raises(CheckpointError, match="is an ensemble itself"):
        SegNet.from_checkpoint(main)


def test_an_ensemble_member_whose_hks_times_differ_in_the_last_bit_is_the_same_input():
    from cagenet_engine.network import check_ensemble_member

    times = [0.01, 0.0184784979742229]
    head = {"architecture": {"width": 128, "dropout": False}, "input": {"hks_times": times}}
    last_bit = {**head, "input": {"hks_times": [0.01, float(np.nextafter(0.0184784979742229, 1.0))]}}
    check_ensemble_member(head, last_bit, "b", "a")  # another machine's np.logspace: accepted
    for other, what in (
        ({**head, "input": {"hks_times": [0.01, 0.0185]}}, "input"),
        ({**head, "architecture": {"width": 128, "dropout": 0}}, "architecture"),
        ({**head, "architecture": {"width": 128.5, "dropout": False}}, "architecture"),
    ):
        with pytest.raises(CheckpointError, match=f"its {what} differs"):
            check_ensemble_member(head, other, "b", "a")


def test_the_training_table_lists_an_ensemble_and_each_of_its_nets(tmp_path):
    tables = pytest.importorskip("training.evaluation.tables")
    made = _seg_checkpoints(tmp_path, 3)
    _make_ensemble(made[0][0], ["seg_1", "seg_2"], validation={"accuracy": {"ensemble of 3": 0.8125}})
    table = tables.training_table(seg_checkpoint=made[0][0])
    assert "| seg: ensemble of 3 nets" in table and "accuracy 0.812 |" in table
    assert all(f"| seg, member {i} |" in table for i in range(3))
    assert "| seg, member 3 |" not in table


def test_only_seg_checkpoints_can_be_ensembles(tmp_path):
    torch = pytest.importorskip("torch")
    model = pytest.importorskip("training.model")
    from cagenet_engine.network import SkinNet, load_network

    torch.manual_seed(0)
    path = tmp_path / "skin"
    model.export_checkpoint(model.SkinNet(k=K).float(), path, {"training": {"smoke": True}})
    _make_ensemble(path, ["skin"])
    for load in (SkinNet.from_checkpoint, load_network):  # both ways in refuse it
        with pytest.raises(CheckpointError, match="only seg checkpoints can be ensembles"):
            load(path)


def test_an_ensemble_member_may_have_seen_only_characters_the_first_net_saw(monkeypatch):
    import importlib

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parent.parent / "scripts"))
    seg_ensemble = importlib.import_module("seg_ensemble")

    def trained_on(*names):
        return {"training": {"data": {"train_characters": list(names)}}}

    first = trained_on("a", "b", "c")
    seg_ensemble.check_training_characters(first, trained_on("a", "c"), "member", "first")
    seg_ensemble.check_training_characters(first, trained_on("c", "b", "a"), "member", "first")
    with pytest.raises(CheckpointError, match="1 characters that first was not trained on .first d"):
        seg_ensemble.check_training_characters(first, trained_on("a", "d"), "member", "first")
