"""The public skin_weights / segment API: contract, options, progress and cancel, bad input, checkpoints.

UNTRAINED NETWORKS: the checkpoints these tests run on are written here by training/model.py straight
from torch's seeded initialisation, never trained, and labelled `training.untrained` in their metadata
(the pipeline warns about that label). They test shapes, dtypes, options and plumbing; the weights and
labels they produce mean nothing. Small cages (eps 0.02, 1000 faces, k = 32) keep each call near 1 s.
"""

import numpy as np
import pytest
from wild_meshes import triangle_soup

from cagenet_engine import pipeline
from cagenet_engine.checkpoint import CheckpointError
from cagenet_engine.pipeline import (
    SEGMENT_LABELS,
    UntrainedCheckpointWarning,
    face_labels,
    limit_influences,
    segment,
    skin_weights,
    softmax_rows,
)
from cagenet_engine.skeleton import Skeleton

torch = pytest.importorskip("torch")
model = pytest.importorskip("training.model")

FAST = {"eps": 0.02, "cage_faces": 1000}
NET = {**FAST, "method": "network"}  # skin_weights on the untrained network (the default is bone heat)
pytestmark = pytest.mark.filterwarnings("ignore::cagenet_engine.pipeline.UntrainedCheckpointWarning")

BONES = {  # name: (head, tail, parent) for wild_meshes.humanoid (about 1.8 units tall, feet at z = 0)
    "hips": ((0, 0, 0.9), (0, 0, 1.15), -1),
    "spine": ((0, 0, 1.15), (0, 0, 1.45), 0),
    "head": ((0, 0, 1.45), (0, 0, 1.75), 1),
    "arm.L": ((0.18, 0, 1.38), (0.75, 0, 1.3), 1),
    "arm.R": ((-0.18, 0, 1.38), (-0.75, 0, 1.3), 1),
    "leg.L": ((0.09, 0, 0.9), (0.1, 0, 0.06), 0),
    "leg.R": ((-0.09, 0, 0.9), (-0.1, 0, 0.06), 0),
}


def make_skeleton(order=None, **moved):
    names = list(BONES) if order is None else [list(BONES)[i] for i in order]
    heads = [moved.get(name, BONES[name])[0] for name in names]
    tails = [moved.get(name, BONES[name])[1] for name in names]
    parent_names = [None if BONES[name][2] < 0 else list(BONES)[BONES[name][2]] for name in names]
    parents = [-1 if parent is None else names.index(parent) for parent in parent_names]
    return Skeleton(names, heads, tails, parents)


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    """Untrained checkpoints (seeded torch initialisation, k = 32), labelled untrained."""
    folder = tmp_path_factory.mktemp("untrained_checkpoints")
    label = {"training": {"untrained": True, "note": "test only: initial weights, never trained"}}
    torch.manual_seed(0)
    paths = {}
    for name, network in (
        ("skin", model.SkinNet(k=32)),
        ("seg", model.SegNet(k=32)),
        ("fixed", model.FixedSkinNet(list(BONES), k=32)),
    ):
        model.export_checkpoint(network, folder / name, label)
        paths[name] = folder / name
    return paths


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("operator_cache")


@pytest.fixture(scope="module")
def first_run(mesh, checkpoints, cache_dir):
    calls = []
    V, F = mesh
    weights, info = skin_weights(
        V, F, make_skeleton(), checkpoint=checkpoints["skin"], cache_dir=cache_dir,
        progress=lambda stage, fraction: calls.append((stage, fraction)), return_info=True, **NET,
    )
    return weights, info, calls


def test_weights_contract(mesh, first_run):
    weights, info, _ = first_run
    assert weights.shape == (len(mesh[0]), len(BONES))
    assert weights.dtype == np.float32
    assert (weights >= 0).all()
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-5)
    assert set(info["seconds"]) == {
        "validate", "cage", "operators", "features", "network", "mapping", "postprocess", "total"
    }
    assert info["cage"]["faces"] <= 2 * FAST["cage_faces"] and info["cage"]["encloses"]
    assert info["operators_cache_hit"] is False


def test_progress_reports_every_stage_with_increasing_fractions(first_run):
    _, _, calls = first_run
    stages = [stage for stage, _ in calls]
    assert stages == [
        "validate", "cage", "operators", "features", "network", "mapping", "postprocess", "done"
    ]
    fractions = [fraction for _, fraction in calls]
    assert fractions[0] == 0.0 and fractions[-1] == 1.0
    assert all(later > earlier for earlier, later in zip(fractions, fractions[1:], strict=False))


def test_bone_order_is_equivariant_and_operators_cache_hits(mesh, checkpoints, cache_dir, first_run):
    # Any-skeleton net: listing the bones in another order permutes the columns, nothing else.
    V, F = mesh
    order = [3, 0, 6, 1, 5, 2, 4]
    weights, info = skin_weights(
        V, F, make_skeleton(order), checkpoint=checkpoints["skin"], cache_dir=cache_dir,
        return_info=True, **NET,
    )
    assert info["operators_cache_hit"] is True
    np.testing.assert_allclose(weights, first_run[0][:, order], atol=1e-5)


def test_a_triangle_soup_with_flipped_faces_gets_the_welded_meshes_weights(mesh, checkpoints, first_run):
    # The cage depends on the surface only, not on how its triangles are connected or oriented.
    V, F = mesh
    soup_V, soup_F = triangle_soup(V, F, flip_fraction=0.5, seed=1)
    weights = skin_weights(soup_V, soup_F, make_skeleton(), checkpoint=checkpoints["skin"], **NET)
    np.testing.assert_allclose(weights, first_run[0][F.ravel()], atol=1e-5)


def test_fixed_skeleton_checkpoint_matches_bones_by_name(mesh, checkpoints):
    V, F = mesh
    order = [6, 5, 4, 3, 2, 1, 0]
    in_order = skin_weights(V, F, make_skeleton(), checkpoint=checkpoints["fixed"], **NET)
    reordered = skin_weights(V, F, make_skeleton(order), checkpoint=checkpoints["fixed"], **NET)
    np.testing.assert_allclose(reordered, in_order[:, order], atol=1e-5)
    other = Skeleton(["root"], [[0, 0, 0.5]], [[0, 0, 1.5]], [-1])
    with pytest.raises(ValueError, match=r"lacks \['arm.L'"):
        skin_weights(V, F, other, checkpoint=checkpoints["fixed"], **NET)


def test_max_influences_and_prune_threshold_are_honoured(mesh, checkpoints):
    # Also: a bone sticking out of the mesh (the left arm's tail past the hand tip at x = 0.8) is fine.
    V, F = mesh
    long_arm = make_skeleton(**{"arm.L": ((0.18, 0, 1.38), (0.95, 0, 1.3), 1)})
    weights = skin_weights(
        V, F, long_arm, checkpoint=checkpoints["skin"], max_influences=2, prune_threshold=0.3, **NET
    )
    assert ((weights > 0).sum(axis=1) <= 2).all()
    assert (weights[weights > 0] >= 0.3).all()
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-5)


def test_an_exception_in_progress_cancels(mesh, checkpoints):
    class Cancelled(Exception):
        pass

    seen = []

    def progress(stage, fraction):
        seen.append(stage)
        if stage == "operators":
            raise Cancelled

    V, F = mesh
    with pytest.raises(Cancelled):
        skin_weights(V, F, make_skeleton(), checkpoint=checkpoints["skin"], progress=progress, **NET)
    assert seen == ["validate", "cage", "operators"]


@pytest.mark.filterwarnings("default::cagenet_engine.pipeline.UntrainedCheckpointWarning")
def test_segment_contract_and_face_labels(mesh, checkpoints):
    V, F = mesh
    ids = (V[:, 2] > 1.0).astype(np.int64)  # any labelling: two parts, one cage
    with pytest.warns(UntrainedCheckpointWarning, match="labelled untrained"):
        labels, info = segment(V, F, part_ids=ids, checkpoint=checkpoints["seg"], return_info=True, **FAST)
    assert info["n_parts"] == 2
    assert labels.shape == (len(V),) and labels.dtype == np.int64
    assert labels.min() >= 0 and labels.max() < len(SEGMENT_LABELS) == 8
    logits = info["vertex_logits"]
    assert logits.shape == (len(V), 8)
    np.testing.assert_array_equal(labels, logits.argmax(axis=1))
    per_face = face_labels(F, logits)
    assert per_face.shape == (len(F),) and per_face.dtype == np.int64
    with pytest.raises(CheckpointError, match="holds a 'seg' network"):
        skin_weights(V, F, make_skeleton(), checkpoint=checkpoints["seg"], **NET)
    with pytest.raises(CheckpointError, match="holds a 'skin' network"):
        segment(V, F, checkpoint=checkpoints["skin"], **FAST)


def test_missing_shipped_checkpoint_is_a_clear_error(mesh, tmp_path, monkeypatch):
    monkeypatch.setattr(pipeline, "DEFAULT_SKIN_CHECKPOINT", tmp_path / "skin")
    monkeypatch.setattr(pipeline, "DEFAULT_SEG_CHECKPOINT", tmp_path / "seg")
    V, F = mesh
    with pytest.raises(CheckpointError, match=r"no trained skinning checkpoint ships.*checkpoint='path/to"):
        skin_weights(V, F, make_skeleton(), **NET)
    with pytest.raises(CheckpointError, match="no trained segmentation checkpoint ships"):
        segment(V, F, **FAST)
    with pytest.raises(CheckpointError, match="does not exist"):
        skin_weights(V, F, make_skeleton(), checkpoint=tmp_path / "nothing_here", **NET)


def test_bones_far_outside_the_mesh_are_refused_by_name(mesh, checkpoints):
    V, F = mesh
    # The mesh is 1.8 tall: 2.5 units to the side is far outside its box grown by 10%.
    stray = make_skeleton(**{"arm.L": ((2.5, 0, 1.4), (3.0, 0, 1.4), 1)})
    with pytest.raises(ValueError, match=r"1 of 7 bones lie entirely outside.*'arm.L'.*cannot take weight"):
        skin_weights(V, F, stray, checkpoint=checkpoints["skin"], **NET)
    # A skeleton in centimetres on a mesh in metres: every bone is far away.
    heads = np.array([BONES[name][0] for name in BONES]) * 100
    tails = np.array([BONES[name][1] for name in BONES]) * 100
    centimetres = Skeleton(list(BONES), heads, tails, [BONES[name][2] for name in BONES])
    with pytest.raises(ValueError, match="7 of 7 bones"):
        skin_weights(V, F, centimetres, checkpoint=checkpoints["skin"], **NET)


def test_pole_targets_and_a_root_below_the_feet_are_found_not_refused(mesh):
    V, _ = mesh
    base = make_skeleton()
    # The mesh is 0.4 deep and 1.75 tall: 0.6 in front of the knees and 0.4 below the feet are outside
    # its box grown by 10% of its height. The hips hang from the root, a root itself.
    names = [*base.names, "root", "pole.L", "pole.R"]
    heads = [*base.heads, (0, 0, -0.4), (0.1, -0.6, 0.5), (-0.1, -0.6, 0.5)]
    tails = [*base.tails, (0, 0.2, -0.4), (0.1, -0.7, 0.5), (-0.1, -0.7, 0.5)]
    parents = [7, *base.parents[1:], -1, 0, 0]
    outside = pipeline.bones_outside_mesh(V, Skeleton(names, heads, tails, parents))
    assert [names[b] for b in np.flatnonzero(outside)] == ["root", "pole.L", "pole.R"]
    np.testing.assert_array_equal(pipeline.bones_outside_mesh(V, base), np.zeros(7, dtype=bool))


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda h, t: (h + (2.5, 0, 0), t + (2.5, 0, 0)), r"7 of 7 bones lie entirely outside"),  # beside
        (lambda h, t: (h * 100, t * 100), r"7 of 7 bones"),  # centimetres on metres
        (lambda h, t: (h + (0, 0, 1.2), t + (0, 0, 1.2)), r"5 of 7 bones"),  # lifted: most bones above it
    ],
)
def test_an_armature_in_another_frame_is_refused(mesh, change, message):
    V, _ = mesh
    base = make_skeleton()
    heads, tails = change(base.heads, base.tails)
    moved = Skeleton(base.names, heads, tails, base.parents)
    with pytest.raises(ValueError, match=message + r".*not in the same frame.*apply the object transforms"):
        pipeline.bones_outside_mesh(V, moved)


def test_a_chain_the_mesh_hangs_on_outside_the_mesh_is_refused(mesh):
    V, _ = mesh
    # Only the spine is outside, but the head and both arms hang from it: the rig does not fit the mesh.
    skeleton = make_skeleton(spine=((0, 1.5, 1.15), (0, 1.5, 1.45), 0))
    with pytest.raises(ValueError, match=r"1 of 7 bones .*bones inside the mesh hang from 'spine'"):
        pipeline.bones_outside_mesh(V, skeleton)
    with pytest.raises(ValueError, match="must be a cagenet_engine.Skeleton"):
        pipeline.bones_outside_mesh(V, {"names": ["a"]})


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        ({"skeleton": {"names": ["a"]}}, "must be a cagenet_engine.Skeleton"),
        ({"vertices": np.full((4, 3), np.nan)}, "NaN or infinite"),
        ({"faces": np.array([[0, 1, 99_999]])}, "index out of range"),
        ({"faces": np.zeros((0, 3), dtype=np.int64)}, "empty"),
        ({"part_ids": np.zeros(3, dtype=np.int64)}, "part_ids must be an"),
        ({"max_influences": 0}, "max_influences must be an int >= 1"),
        ({"prune_threshold": 1.5}, r"prune_threshold must be a number in \[0, 1\)"),
        ({"cage_faces": 10}, "cage_faces must be an int >= 100"),
        ({"eps": -1.0}, "eps must be a positive number"),
        ({"progress": "print"}, "progress must be a callable"),
        ({"method": "bone heat"}, "method must be one of"),
    ],
)
def test_bad_input_is_refused_before_any_work(mesh, arguments, message):
    V, F = mesh
    call = {"vertices": V, "faces": F, "skeleton": make_skeleton(), "checkpoint": "never_loaded"} | arguments
    with pytest.raises(ValueError, match=message):
        skin_weights(call.pop("vertices"), call.pop("faces"), call.pop("skeleton"), **call)


def test_softmax_rows_is_stable():
    logits = np.array([[1000.0, 1000.0, -1000.0], [0.0, np.log(3.0), -np.inf]])
    np.testing.assert_allclose(softmax_rows(logits), [[0.5, 0.5, 0.0], [0.25, 0.75, 0.0]], atol=1e-12)


def test_limit_influences_hand_made():
    weights = np.array([[0.4, 0.3, 0.2, 0.1], [0.25, 0.25, 0.25, 0.25], [0.7, 0.05, 0.05, 0.2]])
    capped = limit_influences(weights, max_influences=2)
    np.testing.assert_allclose(capped[0], [4 / 7, 3 / 7, 0, 0])
    np.testing.assert_allclose(capped[1], [0.5, 0.5, 0, 0])  # ties go to the lower bone index
    np.testing.assert_allclose(capped[2], [0.7 / 0.9, 0, 0, 0.2 / 0.9])
    pruned = limit_influences(weights, prune_threshold=0.26)
    np.testing.assert_allclose(pruned[0], [4 / 7, 3 / 7, 0, 0])
    np.testing.assert_allclose(pruned[1], [1, 0, 0, 0])  # never empty: the largest weight is kept
    np.testing.assert_allclose(pruned[2], [1, 0, 0, 0])
    np.testing.assert_allclose(limit_influences(weights, max_influences=10), weights)
    with pytest.raises(ValueError, match="positive sum"):
        limit_influences(np.zeros((1, 3)))


def test_segments_outside_box_hand_made():
    cases = [  # (head, tail, entirely outside the unit cube [0, 1]^3)
        ((0.5, 0.5, 0.5), (0.6, 0.5, 0.5), False),  # inside
        ((-1, -1, 0.5), (2, 2, 0.5), False),  # through it diagonally, both ends outside
        ((2, 2, 2), (3, 3, 3), True),  # beyond a corner
        ((-1, 0.5, 0.5), (-0.5, 0.5, 0.5), True),  # short of a face
        ((-0.5, 2, 0.5), (2, -0.5, 0.5), False),  # cutting a corner off
        ((0.5, 2, 0.5), (2, 0.5, 0.5), True),  # passing a corner outside
        ((0.5, 0.5, 2), (0.5, 0.5, 3), True),  # straight up above it (zero x and y direction)
    ]
    heads, tails, expected = (np.array([case[i] for case in cases], dtype=float) for i in range(3))
    outside = pipeline._segments_outside_box(heads, tails, np.zeros(3), np.ones(3))
    np.testing.assert_array_equal(outside, expected.astype(bool))


def test_cage_budget_defaults_to_the_one_the_checkpoint_was_trained_with(mesh, tmp_path):
    torch.manual_seed(0)
    trained_with = 600
    label = {
        "training": {"untrained": True, "hyper_parameters": {"cage_faces": trained_with}},
    }
    model.export_checkpoint(model.SkinNet(k=32), tmp_path / "skin600", label)
    assert pipeline.trained_cage_faces(tmp_path / "skin600") == trained_with
    assert pipeline.trained_cage_faces(tmp_path / "missing") == pipeline.DEFAULT_CAGE_FACES
    V, F = mesh
    _, info = skin_weights(
        V, F, make_skeleton(), checkpoint=tmp_path / "skin600", eps=0.02, method="network", return_info=True
    )
    assert 0.5 * trained_with <= info["cage"]["faces"] <= 2 * trained_with


def test_rigid_parts_is_rigid_part_weights_of_the_raw_weights(mesh, checkpoints, cache_dir, first_run):
    from cagenet_engine.rigid import rigid_part_weights

    V, F = mesh
    weights, info = skin_weights(
        V, F, make_skeleton(), checkpoint=checkpoints["skin"], cache_dir=cache_dir, rigid_parts=True,
        return_info=True, **NET,
    )
    expected, pieces = rigid_part_weights(V, F, first_run[0], return_pieces=True)
    np.testing.assert_allclose(weights, expected, atol=1e-5)
    assert info["pieces"] == pieces["rigid"].size and info["rigid_pieces"] == pieces["rigid"].sum()
    with pytest.raises(ValueError, match="rigid_parts"):
        skin_weights(V, F, make_skeleton(), checkpoint=checkpoints["skin"], rigid_parts="yes", **NET)


def test_a_heat_prior_network_adds_the_log_of_bone_heat_to_its_mesh_logits(mesh, tmp_path):
    from cagenet_engine import bone_heat_weights
    from cagenet_engine.specification import HEAT_PRIOR_FLOOR, default_architecture

    architecture = default_architecture("skin")
    architecture["head"].update(distance_prior=False, heat_prior=True)
    torch.manual_seed(0)
    label = {"training": {"untrained": True, "note": "test only: the head's last layer starts at zero"}}
    model.export_checkpoint(model.SkinNet(architecture, k=32), tmp_path / "heat_skin", label)
    V, F = mesh
    weights, info = skin_weights(
        V, F, make_skeleton(), checkpoint=tmp_path / "heat_skin", return_info=True, **NET
    )
    heat = bone_heat_weights(V, F, make_skeleton())
    # untrained the correction is zero, so the weights are softmax(log(heat + floor)) = heat, floored
    expected = (heat + HEAT_PRIOR_FLOOR) / (1.0 + len(BONES) * HEAT_PRIOR_FLOOR)
    np.testing.assert_allclose(weights, expected, atol=1e-5)
    assert "heat" in info and "cage" in info
