"""Numpy network vs its torch twin (parity on one checkpoint), input features, memory-sane skin head."""

import numpy as np
import pytest
from test_operators import perturbed_sphere

from cagenet_engine.network import (
    FixedSkinNet,
    SegNet,
    SkinNet,
    bone_frames,
    fixed_skin_features,
    load_network,
    segmentation_features,
    skin_features,
)
from cagenet_engine.operators import CageOperators
from cagenet_engine.skeleton import Skeleton
from cagenet_engine.specification import PAIR_FEATURE_NAMES, VERTEX_FEATURE_NAMES, default_architecture

torch = pytest.importorskip("torch")
model = pytest.importorskip("training.model")

K = 48  # eigenpairs of the test cages (the shipped nets use 128)
PARITY_TOLERANCE = 1e-5  # float64 in both implementations; the observed gap is ~1e-15


def chain_skeleton(n_bones, seed):
    """A random tree of B bones inside the unit ball (bone b hangs off a random earlier bone)."""
    rng = np.random.default_rng(seed)
    parents = np.array([-1] + [int(rng.integers(0, b)) for b in range(1, n_bones)])
    heads = np.zeros((n_bones, 3))
    tails = np.zeros((n_bones, 3))
    for bone in range(n_bones):
        heads[bone] = rng.uniform(-0.5, 0.5, 3) if parents[bone] < 0 else tails[parents[bone]]
        step = rng.normal(size=3)
        tails[bone] = np.clip(heads[bone] + 0.25 * step / np.linalg.norm(step), -0.8, 0.8)
        if np.linalg.norm(tails[bone] - heads[bone]) < 1e-3:
            tails[bone] = heads[bone] + [0.0, 0.1, 0.0]
    return Skeleton([f"bone{b}" for b in range(n_bones)], heads, tails, parents)


def euclidean_distance(vertices, skeleton):
    """Stand-in for volumetric_bone_distance: the features only need a (c,B) distance >= 0."""
    return skeleton.distances(vertices) / np.ptp(vertices, axis=0).max()


@pytest.fixture(scope="module")
def cages():
    """Two random cages (perturbed spheres of a few hundred vertices) with their operators."""
    result = []
    for seed, size in ((11, 240), (12, 410)):
        vertices, faces = perturbed_sphere(size, seed=seed)
        vertices = vertices * 2.5 + [1.0, -3.0, 0.5]  # not in the unit frame: features must normalise
        result.append((vertices, faces, CageOperators.compute(vertices, faces, k=K)))
    return result


def randomised(net, seed):
    """A torch model in float64 with seeded random weights, diffusion times spread over [0, 0.3]."""
    torch.manual_seed(seed)
    net = net.double()
    with torch.no_grad():
        for name, parameter in net.named_parameters():
            if name.endswith("diffusion_time"):
                parameter.uniform_(0.0, 0.3)
            elif name.endswith("bias"):
                parameter.normal_(0.0, 0.1)
            elif parameter.shape[0] == 1:  # the skin head's one-logit layer: outputs of order 1
                parameter.normal_(0.0, 1.0)
    return net.eval()


def test_seg_net_matches_torch(cages, tmp_path):
    torch_net = randomised(model.SegNet(k=K), seed=0)
    model.export_checkpoint(torch_net, tmp_path / "seg", {"training": {"note": "random weights, test"}})
    numpy_net = load_network(tmp_path / "seg")
    assert isinstance(numpy_net, SegNet) and numpy_net.k == K
    for _, _, operators in cages:
        hks = segmentation_features(operators)
        expected = torch_net(model.TorchOperators.from_numpy(operators, dtype=torch.float64),
                             model.to_tensor(hks, dtype=torch.float64)).detach().numpy()
        got = numpy_net(operators)
        assert got.shape == (operators.n_vertices, 8)
        assert np.abs(expected).max() > 0.1  # a non-trivial output
        np.testing.assert_allclose(got, expected, rtol=0, atol=PARITY_TOLERANCE)


@pytest.mark.parametrize("n_bones", [1, 3, 17, 40])
def test_skin_net_matches_torch_for_any_bone_count(cages, tmp_path, n_bones):
    torch_net = randomised(model.SkinNet(k=K), seed=n_bones)
    model.export_checkpoint(torch_net, tmp_path / "skin", {"training": {"note": "random weights, test"}})
    numpy_net = SkinNet.from_checkpoint(tmp_path / "skin")
    for index, (vertices, _, operators) in enumerate(cages):
        skeleton = chain_skeleton(n_bones, seed=100 * n_bones + index)
        vertex_features, pair_features = skin_features(
            operators, vertices, skeleton, euclidean_distance(vertices, skeleton)
        )
        expected = torch_net(
            model.TorchOperators.from_numpy(operators, dtype=torch.float64),
            model.to_tensor(vertex_features, dtype=torch.float64),
            model.to_tensor(pair_features, dtype=torch.float64),
        ).detach().numpy()
        got = numpy_net(operators, vertex_features, pair_features)
        assert got.shape == (operators.n_vertices, n_bones)
        assert np.abs(expected).max() > 0.1
        np.testing.assert_allclose(got, expected, rtol=0, atol=PARITY_TOLERANCE)


def test_skin_head_in_small_bone_chunks_equals_one_chunk(cages, tmp_path, monkeypatch):
    from cagenet_engine import network

    vertices, _, operators = cages[0]
    model.export_checkpoint(randomised(model.SkinNet(k=K), seed=5), tmp_path / "skin", {})
    numpy_net = SkinNet.from_checkpoint(tmp_path / "skin")
    skeleton = chain_skeleton(9, seed=3)
    inputs = skin_features(operators, vertices, skeleton, euclidean_distance(vertices, skeleton))
    whole = numpy_net(operators, *inputs)
    # a budget of one bone per chunk (c * hidden floats)
    monkeypatch.setattr(network, "_HEAD_CHUNK_FLOATS", operators.n_vertices * 64)
    np.testing.assert_allclose(numpy_net(operators, *inputs), whole, rtol=0, atol=1e-13)


def test_fixed_skeleton_net_matches_torch(cages, tmp_path):
    names = [f"joint{b}" for b in range(6)]
    torch_net = randomised(model.FixedSkinNet(names, k=K), seed=7)
    model.export_checkpoint(torch_net, tmp_path / "fixed", {"training": {"note": "random weights, test"}})
    numpy_net = load_network(tmp_path / "fixed")
    assert isinstance(numpy_net, FixedSkinNet) and numpy_net.bone_names == names
    vertices, _, operators = cages[1]
    skeleton = chain_skeleton(6, seed=1)
    features = fixed_skin_features(operators, vertices, euclidean_distance(vertices, skeleton))
    expected = torch_net(model.TorchOperators.from_numpy(operators, dtype=torch.float64),
                         model.to_tensor(features, dtype=torch.float64)).detach().numpy()
    np.testing.assert_allclose(numpy_net(operators, features), expected, rtol=0, atol=PARITY_TOLERANCE)


def test_float32_export_runs_in_float32_close_to_float64(cages, tmp_path):
    torch_net = randomised(model.SkinNet(k=K), seed=2).float()
    model.export_checkpoint(torch_net, tmp_path / "skin32", {})
    vertices, _, operators = cages[0]
    skeleton = chain_skeleton(5, seed=2)
    inputs = skin_features(operators, vertices, skeleton, euclidean_distance(vertices, skeleton))
    single = SkinNet.from_checkpoint(tmp_path / "skin32", dtype=np.float32)(operators, *inputs)
    double = SkinNet.from_checkpoint(tmp_path / "skin32")(operators, *inputs)
    assert single.dtype == np.float32 and double.dtype == np.float64
    np.testing.assert_allclose(single, double, atol=1e-3 * max(1.0, np.abs(double).max()))


def test_load_model_round_trips_for_resume(cages, tmp_path):
    torch_net = randomised(model.SkinNet(k=K), seed=4)
    model.export_checkpoint(torch_net, tmp_path / "skin", {"metrics": {"l1": 0.5}})
    loaded, metadata = model.load_model(tmp_path / "skin", dtype=torch.float64)
    assert metadata["metrics"] == {"l1": 0.5}
    for (name, a), (_, b) in zip(torch_net.state_dict().items(), loaded.state_dict().items(), strict=True):
        assert torch.equal(a, b), name
    with pytest.raises(ValueError, match="come from the model"):
        model.export_checkpoint(torch_net, tmp_path / "bad", {"kind": "seg"})


def test_fresh_skin_net_already_prefers_the_nearest_bone(cages):
    # The head MLP alone starts near logit 0 for every bone and never learned the slope of 30 to 300
    # per unit distance a softmax of -distance needs (trained net: validation L1 0.537, worse than the
    # parameter-free softmax(-P @ distance / 0.003) at 0.524). The distance prior starts there.
    torch.manual_seed(0)
    net = model.SkinNet(k=K).double().eval()
    vertices, _, operators = cages[1]
    skeleton = chain_skeleton(12, seed=5)
    distance = euclidean_distance(vertices, skeleton)
    vertex_features, pair_features = skin_features(operators, vertices, skeleton, distance)
    logits = net(
        model.TorchOperators.from_numpy(operators, dtype=torch.float64),
        model.to_tensor(vertex_features, dtype=torch.float64),
        model.to_tensor(pair_features, dtype=torch.float64),
    ).detach().numpy()
    assert np.mean(logits.argmax(axis=1) == distance.argmin(axis=1)) > 0.95
    assert np.corrcoef(logits.ravel(), -distance.ravel())[0, 1] > 0.99  # a softmax of -distance / T


def test_skin_checkpoint_without_distance_prior_still_loads_and_matches(cages, tmp_path):
    architecture = default_architecture("skin")
    del architecture["head"]["distance_prior"]  # the format of checkpoints before the prior
    torch_net = randomised(model.SkinNet(architecture, k=K), seed=7)
    assert "distance_log_scale" not in torch_net.state_dict()
    model.export_checkpoint(torch_net, tmp_path / "old", {})
    numpy_net = SkinNet.from_checkpoint(tmp_path / "old")
    vertices, _, operators = cages[0]
    skeleton = chain_skeleton(5, seed=3)
    vertex_features, pair_features = skin_features(
        operators, vertices, skeleton, euclidean_distance(vertices, skeleton)
    )
    expected = torch_net(
        model.TorchOperators.from_numpy(operators, dtype=torch.float64),
        model.to_tensor(vertex_features, dtype=torch.float64),
        model.to_tensor(pair_features, dtype=torch.float64),
    ).detach().numpy()
    got = numpy_net(operators, vertex_features, pair_features)
    np.testing.assert_allclose(got, expected, rtol=0, atol=PARITY_TOLERANCE)


def test_nets_refuse_operators_with_another_k(cages, tmp_path):
    torch_net = randomised(model.SegNet(), seed=0)
    model.export_checkpoint(torch_net, tmp_path / "seg", {})
    operators = cages[0][2]  # K = 48 eigenpairs, c = 240 > 128
    with pytest.raises(ValueError, match="k=128"):
        load_network(tmp_path / "seg")(operators)
    with pytest.raises(ValueError, match="k=128"):
        torch_net(model.TorchOperators.from_numpy(operators, dtype=torch.float64),
                  model.to_tensor(segmentation_features(operators), dtype=torch.float64))


def test_skin_features_shapes_and_meaning(cages):
    vertices, _, operators = cages[0]
    skeleton = chain_skeleton(7, seed=9)
    distance = euclidean_distance(vertices, skeleton)
    vertex_features, pair_features = skin_features(operators, vertices, skeleton, distance)
    c = operators.n_vertices
    assert vertex_features.shape == (c, len(VERTEX_FEATURE_NAMES)) == (c, 22)
    assert pair_features.shape == (c, 7, len(PAIR_FEATURE_NAMES)) == (c, 7, 14)
    column = {name: pair_features[..., index] for index, name in enumerate(PAIR_FEATURE_NAMES)}
    np.testing.assert_allclose(column["distance"], distance)
    assert np.all(column["distance_above_min"].min(axis=1) == 0)
    assert np.all(np.sort(column["inverse_rank"], axis=1)[:, -1] == 1.0)
    np.testing.assert_allclose(column["inverse_rank"][np.arange(c), distance.argmin(axis=1)], 1.0)
    # the bone-frame offset has the length of the Euclidean distance, in the unit-sphere frame
    offset = pair_features[..., 5:8]
    np.testing.assert_allclose(np.linalg.norm(offset, axis=2), column["euclidean"], atol=1e-12)
    euclidean = skeleton.distances(vertices) / operators.scale
    np.testing.assert_allclose(column["euclidean"], euclidean, atol=1e-12)
    np.testing.assert_allclose(column["bone_length"][0], skeleton.lengths / operators.scale)
    assert set(np.unique(column["is_root"])) <= {0.0, 1.0} and column["is_root"][0, 0] == 1.0
    np.testing.assert_allclose(vertex_features[:, :3], operators.normalise(vertices))
    np.testing.assert_allclose(vertex_features[:, 19], distance.min(axis=1))


def test_skin_features_are_invariant_to_moving_and_scaling_cage_and_skeleton_together(cages):
    vertices, faces, operators = cages[0]
    skeleton = chain_skeleton(4, seed=1)
    distance = euclidean_distance(vertices, skeleton)
    moved_vertices = vertices * 0.3 + [2.0, 0.0, -1.0]
    moved = Skeleton(skeleton.names, skeleton.heads * 0.3 + [2.0, 0.0, -1.0],
                     skeleton.tails * 0.3 + [2.0, 0.0, -1.0], skeleton.parents)
    moved_operators = CageOperators.compute(moved_vertices, faces, k=K)
    for a, b in zip(skin_features(operators, vertices, skeleton, distance),
                    skin_features(moved_operators, moved_vertices, moved, distance), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-9)


def test_bone_frames_are_orthonormal_with_y_along_the_bone():
    skeleton = chain_skeleton(12, seed=4)
    frames = bone_frames(skeleton)
    assert np.allclose(np.einsum("bid,bjd->bij", frames, frames), np.eye(3))
    assert np.allclose(np.linalg.det(frames), 1.0)
    direction = (skeleton.tails - skeleton.heads) / skeleton.lengths[:, None]
    np.testing.assert_allclose(frames[:, 1], direction)
    along_x = Skeleton(["a"], [[0.0, 0.0, 0.0]], [[1.0, 0.0, 0.0]], [-1])
    assert np.allclose(bone_frames(along_x)[0], [[0, 0, 1], [1, 0, 0], [0, 1, 0]])


def test_skin_features_refuse_bad_distances(cages):
    vertices, _, operators = cages[0]
    skeleton = chain_skeleton(3, seed=0)
    with pytest.raises(ValueError, match="bone_distance"):
        skin_features(operators, vertices, skeleton, np.zeros((operators.n_vertices, 4)))
    with pytest.raises(ValueError, match="finite"):
        skin_features(operators, vertices, skeleton, np.full((operators.n_vertices, 3), np.nan))
    with pytest.raises(ValueError, match="cage_vertices"):
        skin_features(operators, vertices[:10], skeleton, np.zeros((operators.n_vertices, 3)))


def test_numpy_skin_head_holds_a_6000_vertex_60_bone_cage_in_chunks(tmp_path):
    """Memory: the (c, B, hidden) activations are never materialised for all bones at once."""
    import tracemalloc

    from cagenet_engine import network

    c, n_bones = 6000, 60
    rng = np.random.default_rng(0)
    torch_net = randomised(model.SkinNet(k=K), seed=1)
    model.export_checkpoint(torch_net, tmp_path / "skin", {})
    numpy_net = SkinNet.from_checkpoint(tmp_path / "skin")
    # Only the head is under test: a stand-in trunk output, the real chunked head.
    numpy_net.trunk = lambda operators, features: features
    numpy_net._check_operators = lambda operators: None
    operators = type("Ops", (), {"n_vertices": c})()
    embedding = rng.normal(size=(c, 64))
    pairs = rng.normal(size=(c, n_bones, 14))
    tracemalloc.start()
    logits = numpy_net(operators, embedding, pairs)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert logits.shape == (c, n_bones)
    full_hidden = c * n_bones * 64 * 8
    assert peak < 0.5 * full_hidden, (peak, full_hidden)
    assert peak < 4 * network._HEAD_CHUNK_FLOATS * 8
