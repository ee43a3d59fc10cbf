"""Skeleton: validation of every failure mode (with its message), hierarchy depth, segment geometry."""

import numpy as np
import pytest

from cagenet_engine.mesh import normalise_unit_box
from cagenet_engine.skeleton import Skeleton, chain_tails, repair_tails

NAMES = ["hips", "spine", "head", "arm.L", "arm.R"]
HEADS = np.array([[0, 0, 0], [0, 0, 1], [0, 0, 2], [0, 0, 1.5], [0, 0, 1.5]], dtype=float)
TAILS = np.array([[0, 0, 1], [0, 0, 2], [0, 0, 2.5], [1, 0, 1.5], [-1, 0, 1.5]], dtype=float)
PARENTS = np.array([-1, 0, 1, 1, 1])


def make(**changes):
    arguments = {"names": NAMES, "heads": HEADS, "tails": TAILS, "parents": PARENTS} | changes
    return Skeleton(**arguments)


def test_valid_skeleton_attributes():
    skeleton = make()
    assert skeleton.n_bones == len(skeleton) == 5
    assert skeleton.names == tuple(NAMES)
    assert skeleton.heads.dtype == np.float64 and skeleton.heads.shape == (5, 3)
    assert skeleton.parents.dtype == np.int64
    np.testing.assert_allclose(skeleton.lengths, [1, 1, 0.5, 1, 1])
    with pytest.raises(ValueError):
        skeleton.heads[0, 0] = 5.0  # read-only: a validated skeleton cannot be changed behind its back


def test_depths_and_children():
    skeleton = make()
    np.testing.assert_array_equal(skeleton.depths(), [0, 1, 2, 2, 2])
    np.testing.assert_array_equal(skeleton.children(1), [2, 3, 4])
    # Parents listed after their children and several roots.
    shuffled = Skeleton(["c", "b", "a", "r2"], HEADS[:4], TAILS[:4], [1, 2, -1, -1])
    np.testing.assert_array_equal(shuffled.depths(), [2, 1, 0, 0])


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"names": [], "heads": np.zeros((0, 3)), "tails": np.zeros((0, 3)), "parents": []}, "no bones"),
        ({"names": ["a", "b", "a", "c", "d"]}, "'a' is used by bones 0 and 2"),
        ({"names": ["a", "", "c", "d", "e"]}, "non-empty str"),
        ({"names": "hips"}, "single string"),
        ({"heads": HEADS[:4]}, "shape (B, 3) = (5, 3)"),
        ({"tails": np.where(np.arange(15).reshape(5, 3) == 4, np.nan, TAILS)}, "NaN or infinite"),
        ({"heads": np.where(np.arange(15).reshape(5, 3) == 0, np.inf, HEADS)}, "NaN or infinite"),
        ({"parents": [-1, 0, 1, 7, 1]}, "parent index 7"),
        ({"parents": [-1, 0, 1, -2, 1]}, "parent index -2"),
        ({"parents": [-1, 1, 1, 1, 1]}, "'spine' is its own parent"),
        ({"parents": [-1, 2, 3, 1, 1]}, "cycle through bones 'spine' -> 'head' -> 'arm.L' -> 'spine'"),
        ({"parents": [-1, 0, 1, 1]}, "shape (B,) = (5,)"),
        ({"parents": [-1, 0.5, 1, 1, 1]}, "integer bone indices"),
        ({"tails": np.vstack([TAILS[:2], HEADS[2:3], TAILS[3:]])}, "zero length ('head')"),
    ],
)
def test_bad_skeletons_are_refused_with_a_clear_message(changes, message):
    with pytest.raises(ValueError) as error:
        make(**changes)
    assert message in str(error.value)


def test_zero_length_is_relative_to_the_rig_size():
    # A 1e-7 bone is fine in a rig 1e-3 units big, but float noise in a rig 1000 units big.
    small = Skeleton(["a", "b"], [[0, 0, 0], [0, 0, 1e-3]], [[0, 0, 1e-3], [0, 0, 1e-3 + 1e-7]], [-1, 0])
    assert small.n_bones == 2
    with pytest.raises(ValueError, match="zero length"):
        Skeleton(["a", "b"], [[0, 0, 0], [0, 0, 1e3]], [[0, 0, 1e3], [0, 0, 1e3 + 1e-7]], [-1, 0])


def test_closest_points_and_distances_match_brute_force():
    rng = np.random.default_rng(3)
    skeleton = make()
    points = rng.normal(size=(200, 3)) * 2
    closest, t = skeleton.closest_points(points)
    assert closest.shape == (200, 5, 3) and t.shape == (200, 5)
    assert (t >= 0).all() and (t <= 1).all()
    # Brute force: dense samples along each segment.
    s = np.linspace(0, 1, 20001)
    for bone in range(5):
        samples = HEADS[bone] + s[:, None] * (TAILS[bone] - HEADS[bone])
        brute = np.sqrt(((points[:, None, :] - samples[None]) ** 2).sum(-1)).min(axis=1)
        np.testing.assert_allclose(skeleton.distances(points)[:, bone], brute, atol=1e-4)
        np.testing.assert_allclose(np.linalg.norm(points - closest[:, bone], axis=1), brute, atol=1e-4)


def test_distances_analytic():
    skeleton = Skeleton(["x"], [[0, 0, 0]], [[2, 0, 0]], [-1])
    points = np.array([[1, 3, 0], [-3, 0, 4], [5, 0, 0], [0.5, 0, 0]])
    np.testing.assert_allclose(skeleton.distances(points)[:, 0], [3, 5, 3, 0], atol=1e-12)
    _, t = skeleton.closest_points(points)
    np.testing.assert_allclose(t[:, 0], [0.5, 0, 1, 0.25])


def test_transformed_follows_the_unit_box_transform():
    vertices = np.array([[0, 0, 0], [10, 4, 2.0]])
    _, transform = normalise_unit_box(vertices)
    skeleton = make().transformed(transform)
    np.testing.assert_allclose(skeleton.heads, transform.apply(HEADS))
    np.testing.assert_allclose(skeleton.lengths, make().lengths * transform.scale)
    assert skeleton.names == tuple(NAMES)


def test_dict_round_trip():
    skeleton = make()
    again = Skeleton.from_dict(skeleton.to_dict())
    assert again.names == skeleton.names
    np.testing.assert_array_equal(again.tails, skeleton.tails)
    np.testing.assert_array_equal(again.parents, skeleton.parents)
    with pytest.raises(ValueError, match="missing keys"):
        Skeleton.from_dict({"names": ["a"]})


def _chain_skeleton(tails_across=False):
    """A root with a spine of three bones and two two-bone arms: tails at the child heads, or (as
    Blender's glTF importer makes them) all pointing +Y, across the chains."""
    heads = np.array([
        [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 2.0],  # spine
        [0.5, 0.0, 2.0], [1.0, 0.0, 2.0],  # left arm
        [-0.5, 0.0, 2.0], [-1.0, 0.0, 2.0],  # right arm
    ])
    parents = [-1, 0, 1, 2, 3, 2, 5]
    tails, _ = chain_tails(heads, heads + [0.0, 0.0, 0.5], parents)
    if tails_across:
        tails = heads + [0.0, 0.3, 0.0]
    names = ["hips", "spine", "chest", "arm.L", "hand.L", "arm.R", "hand.R"]
    return Skeleton(names, heads, tails, parents)


def test_chain_tails_point_at_the_child_and_leaves_continue_their_parent():
    skeleton = _chain_skeleton()
    np.testing.assert_allclose(skeleton.tails[0], [0.0, 0.0, 1.0])  # one child: its head
    # several children: the mean of their offsets, here zero (the arms go both ways), so the given tail stays
    np.testing.assert_allclose(skeleton.tails[2], [0.0, 0.0, 2.5])
    np.testing.assert_allclose(skeleton.tails[4], [1.5, 0.0, 2.0])  # a leaf: its parent's vector
    np.testing.assert_allclose(skeleton.tails[6], [-1.5, 0.0, 2.0])


def test_repair_tails_keeps_tails_on_the_chains_and_rebuilds_made_up_ones():
    on_chains = _chain_skeleton()
    same, repaired = repair_tails(on_chains)
    assert same is on_chains and not repaired
    across = _chain_skeleton(tails_across=True)
    fixed, repaired = repair_tails(across)
    assert repaired
    np.testing.assert_allclose(fixed.tails, chain_tails(across.heads, across.tails, across.parents)[0])
    rebuilt = [0, 1, 3, 4, 5, 6]  # the chest's children balance out: it keeps the tail it had
    np.testing.assert_allclose(fixed.tails[rebuilt], on_chains.tails[rebuilt])
    np.testing.assert_array_equal(fixed.heads, across.heads)
    assert fixed.names == across.names and (fixed.parents == across.parents).all()
    # half of the bones with one child ending at it is enough
    tails = np.array(across.tails)
    tails[[0, 1]] = on_chains.tails[[0, 1]]  # hips and spine end at their child; the arms' bones do not
    half = Skeleton(list(across.names), across.heads, tails, across.parents)
    assert repair_tails(half) == (half, False)
    # no bone with exactly one child: nothing to judge the tails by
    star = Skeleton(["a", "b", "c"], np.zeros((3, 3)) + [[0, 0, 0], [1, 0, 0], [-1, 0, 0]],
                    [[0, 0, 1], [1, 1, 0], [-1, 1, 0]], [-1, 0, 0])
    assert repair_tails(star) == (star, False)
    with pytest.raises(ValueError, match="cagenet_engine.Skeleton"):
        repair_tails({"names": []})
