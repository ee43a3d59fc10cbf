"""Bone heat on the mesh (cagenet_engine.heat): weights where the bones are, and the same weights on the
wild forms of one mesh (soup, flipped faces, drifted copies, another scale)."""

import numpy as np
import pytest
from test_pipeline import BONES, make_skeleton
from wild_meshes import triangle_soup, uv_sphere

from cagenet_engine import DEFAULT_SKIN_METHOD, SKIN_METHODS, bone_heat_weights, skin_weights, weld
from cagenet_engine.heat import cut_small_weights, heat_distances
from cagenet_engine.skeleton import Skeleton
from cagenet_engine.weld import (
    SOUP_EDGE_FRACTION,
    SOUP_WELD_FRACTION,
    WELD_FRACTION,
    _matching_edge_joins,
    soup_pieces,
    weld_for_heat,
)


@pytest.fixture(scope="module")
def clean(mesh):
    V, F = mesh
    return bone_heat_weights(V, F, make_skeleton(), return_info=True)


def test_weights_contract_and_limbs_follow_their_bones(mesh, clean):
    V, _ = mesh
    weights, info = clean
    assert weights.shape == (len(V), len(BONES)) and weights.dtype == np.float32
    assert (weights >= 0).all()
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-5)
    assert info["weld_fraction"] == WELD_FRACTION and info["loose_vertices"] == 0
    names = list(BONES)
    hand = V[:, 0] > 0.6  # far along the left arm
    foot = (V[:, 2] < 0.3) & (V[:, 0] < -0.05)  # low on the right leg
    head = V[:, 2] > 1.6
    for where, bone in ((hand, "arm.L"), (foot, "leg.R"), (head, "head")):
        assert where.any()
        assert weights[where, names.index(bone)].min() > 0.9, bone
    # the small-weight cut leaves few bones per vertex: most follow one, joints and overlapping clothes more
    influences = (weights > 0).sum(axis=1)
    assert np.mean(influences == 1) > 0.6 and influences.mean() < 2


def test_a_flipped_soup_gets_the_welded_meshes_weights(mesh, clean):
    V, F = mesh
    soup_V, soup_F = triangle_soup(V, F, flip_fraction=0.5, seed=1)
    weights = bone_heat_weights(soup_V, soup_F, make_skeleton())
    np.testing.assert_allclose(weights, clean[0][F.ravel()], atol=1e-6)


def test_an_inside_out_mesh_gets_the_same_weights(mesh, clean):
    V, F = mesh
    np.testing.assert_allclose(bone_heat_weights(V, F[:, ::-1], make_skeleton()), clean[0], atol=1e-6)


def test_a_soup_whose_copies_drifted_apart_is_welded_again(mesh, clean):
    V, F = mesh
    soup_V, soup_F = triangle_soup(V, F, flip_fraction=0.0)
    extent = np.ptp(V, axis=0).max()
    drifted = soup_V + np.random.default_rng(3).normal(scale=5e-4 * extent, size=soup_V.shape)
    weights, info = bone_heat_weights(drifted, soup_F, make_skeleton(), return_info=True)
    assert info["weld_fraction"] == SOUP_WELD_FRACTION
    assert info["welded_faces"] == len(F)  # no face collapsed
    unwelded = np.abs(bone_heat_weights(drifted, soup_F, make_skeleton(), heat_scale=4.0) - weights).max()
    assert unwelded == 0.0  # deterministic
    assert np.abs(weights - clean[0][F.ravel()]).sum(axis=1).mean() < 0.05
    # a weld made beforehand (skin_weights makes one for heat and Rigid Parts) gives the same weights
    weld = weld_for_heat(drifted, soup_F)
    np.testing.assert_array_equal(bone_heat_weights(drifted, soup_F, make_skeleton(), weld=weld), weights)
    with pytest.raises(ValueError, match="weld does not belong to this mesh"):
        bone_heat_weights(V, F, make_skeleton(), weld=weld)
    with pytest.raises(ValueError, match="weld must be what weld_for_heat returned"):
        bone_heat_weights(drifted, soup_F, make_skeleton(), weld=weld[0])


def _two_touching_spheres():
    """A head and a helmet: two spheres, tessellated differently, whose surfaces lie closer than the
    soup weld distance all over (0.004 apart, on a mesh 2 wide): close vertices that are not copies of
    one vertex."""
    first_V, first_F = uv_sphere((0.0, 0.0, 0.0), 1.0)
    second_V, second_F = uv_sphere((0.0, 0.0, 0.0), 1.004, n_rings=11, n_segments=23)
    V = np.concatenate([first_V, second_V])
    F = np.concatenate([first_F, second_F + len(first_V)])
    return V, F


def _drifted_soup(V, F, sigma, seed=4):
    soup_V, soup_F = triangle_soup(V, F, flip_fraction=0.5)
    source = F.reshape(-1)  # triangle_soup gives every corner its own vertex, in face order
    noise = np.random.default_rng(seed).normal(scale=sigma * np.ptp(V, axis=0).max(), size=soup_V.shape)
    return soup_V + noise, soup_F, source


def test_matching_edges_join_copies_of_one_vertex_only():
    V, F = _two_touching_spheres()
    drifted, soup_F, source = _drifted_soup(V, F, 1e-3)
    extent = np.ptp(drifted, axis=0).max()
    joins = _matching_edge_joins(drifted, soup_F, SOUP_EDGE_FRACTION * extent, None)
    assert len(joins) > 0.9 * 3 * len(F)  # nearly every edge of a closed mesh matches its twin: 2 joins each
    assert (source[joins[:, 0]] == source[joins[:, 1]]).mean() > 0.999


def _every_pair_edge_joins(V, F, radius):
    """The matching-edge rule offered every pair of edges (a slow reference): each edge's best partner
    within radius at both ends, least sum of end distances, equal sums to the first listed; mutual
    best pairs, least sum first."""
    edges = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    ends = V[edges]  # (e, 2, 3)
    straight = np.linalg.norm(ends[:, None, :, :] - ends[None, :, :, :], axis=3)  # a_i - b_i
    crossed = np.linalg.norm(ends[:, None, :, :] - ends[None, :, ::-1, :], axis=3)  # a_i - b_(1-i)
    swap = crossed.sum(axis=2) < straight.sum(axis=2)
    cost = np.where(swap, crossed.sum(axis=2), straight.sum(axis=2))
    farther = np.where(swap, crossed.max(axis=2), straight.max(axis=2))
    cost[(farther >= radius) | np.eye(len(edges), dtype=bool)] = np.inf
    best = cost.argmin(axis=1)  # argmin takes the first of equal costs
    has = np.isfinite(cost.min(axis=1))
    joins = []
    for e in np.flatnonzero(has):
        partner = best[e]
        if e < partner and best[partner] == e:
            b = edges[partner][::-1] if swap[e, partner] else edges[partner]
            joins.append((cost[e, partner], e, [[edges[e][0], b[0]], [edges[e][1], b[1]]]))
    joins.sort(key=lambda join: (join[0], join[1]))
    return np.array([pair for join in joins for pair in join[2]], np.int64).reshape(-1, 2)


@pytest.mark.parametrize("neighbours", [1, 2, 8])
def test_matching_edges_are_those_of_every_pair(monkeypatch, neighbours):
    # The engine offers each edge its nearest few edges and only the unsettled ones every edge within the
    # radius; with 1, 2 or 8 neighbours first, the matches must be those of offering every pair.
    V, F = uv_sphere((0.0, 0.0, 0.0), 1.0, n_rings=6, n_segments=10)
    # noise large for this coarse sphere, so that an edge's nearest midpoints are often not its best match
    drifted, soup_F, _ = _drifted_soup(V, F, 2e-2, seed=7)
    radius = 0.2
    monkeypatch.setattr(weld, "_EDGE_NEIGHBOURS", neighbours)
    found = _matching_edge_joins(drifted, soup_F, radius, None)
    expected = _every_pair_edge_joins(drifted, soup_F, radius)
    assert len(expected) > 0.8 * 3 * len(soup_F)  # most edges do match
    np.testing.assert_array_equal(found, expected)


@pytest.mark.parametrize("radius", [0.1, 0.2, 0.3])
def test_copies_are_not_joined_to_vertices_whose_fans_matching_edges_closed(radius):
    # A closed sphere, souped, its copies barely moved: the matching edges close every vertex's fan, so
    # nearby vertices (the short edges near the poles are under 0.2 apart) must not be joined as well,
    # however large the copies' weld distance; each welded vertex is the copies of one source vertex.
    V, F = uv_sphere((0.0, 0.0, 0.0), 1.0)
    drifted, soup_F, source = _drifted_soup(V, F, 1e-4)
    representative = weld._weld_keeping_faces(drifted, soup_F, radius, None)
    assert len(np.unique(representative)) == len(V)
    assert (np.unique(np.stack([representative, source]), axis=1).shape[1]) == len(V)  # one source per set


def test_soup_pieces_part_at_a_shared_vertex_and_take_in_crumbs():
    # two spheres glued at one vertex (A's top pole is B's bottom pole), and a one-face crumb hung on an
    # edge of A (that edge then has three faces)
    a_V, a_F = uv_sphere((0.0, 0.0, 0.0), 1.0)
    b_V, b_F = uv_sphere((0.0, 0.0, 2.0), 1.0)
    a_top, b_bottom = int(np.argmax(a_V[:, 2])), int(np.argmin(b_V[:, 2]))
    b_index = np.arange(len(b_V)) + len(a_V)
    b_index[b_bottom] = a_top
    V = np.concatenate([a_V, b_V, [[2.0, 0.0, 0.0]]])
    crumb = [a_F[0, 0], a_F[0, 1], len(V) - 1]
    F = np.concatenate([a_F, b_index[b_F], [crumb]])
    vertex_piece, face_piece = soup_pieces(F, len(V))
    on_a, on_b = face_piece[: len(a_F)], face_piece[len(a_F): len(a_F) + len(b_F)]
    assert len(set(on_a)) == 1 and len(set(on_b)) == 1 and on_a[0] != on_b[0]
    assert face_piece[-1] == on_a[0]  # the crumb joined the piece it hangs on
    assert set(vertex_piece[b_index[b_index != a_top]]) == {on_b[0]}
    assert vertex_piece[a_top] in (on_a[0], on_b[0])


def test_a_shell_fused_to_the_body_by_a_drifted_weld_still_sees_its_bone(monkeypatch):
    """A helmet 0.004 over a head: welding the drifted soup (copies moved by 0.002 of the size) joins copies
    across the two, and against that fused piece the head would hide its bone from the helmet; the soup's
    own pieces keep them apart."""
    import cagenet_engine.heat as heat

    V, F = _two_touching_spheres()
    drifted, soup_F, _ = _drifted_soup(V, F, 2e-3)
    heads, tails = [[0.0, 0.0, -0.3], [0.0, 0.0, 6.0]], [[0.0, 0.0, 0.3], [0.0, 0.0, 7.0]]
    skeleton = Skeleton(["head", "far"], heads, tails, [-1, -1])
    _, info = bone_heat_weights(drifted, soup_F, skeleton, return_info=True)
    assert info["weld_fraction"] == SOUP_WELD_FRACTION
    assert info["hidden_vertices"] < 0.05 * info["welded_vertices"]
    monkeypatch.setattr(heat, "soup_pieces", lambda F, n: None)  # the welded mesh's connected pieces
    _, fused = bone_heat_weights(drifted, soup_F, skeleton, return_info=True)
    assert fused["hidden_vertices"] > 0.2 * fused["welded_vertices"]


def test_the_heat_does_not_depend_on_the_scale(mesh, clean):
    V, F = mesh
    skeleton = make_skeleton()
    big = Skeleton(skeleton.names, skeleton.heads * 100.0, skeleton.tails * 100.0, skeleton.parents)
    np.testing.assert_allclose(bone_heat_weights(V * 100.0, F, big), clean[0], atol=1e-5)


def test_parts_are_never_welded_together():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 0], [1, 0, 0], [0, -1, 0]], float)
    F = np.array([[0, 1, 2], [3, 5, 4]])
    representative, welded, _ = weld_for_heat(V, F)
    assert representative.tolist() == [0, 1, 2, 0, 1, 5]
    representative, _, _ = weld_for_heat(V, F, part_ids=[0, 0, 0, 1, 1, 1])
    assert representative.tolist() == list(range(6))


def test_loose_vertices_follow_their_nearest_bone():
    skeleton = Skeleton(["a", "b"], [[0, 0, 0], [0, 0, 1]], [[0, 0, 1], [0, 0, 2]], [-1, 0])
    V = np.array([[0.1, 0, 0.2], [0.2, 0, 0.3], [0.1, 0.2, 0.4], [0.3, 0, 1.8]])
    weights, info = bone_heat_weights(V, np.array([[0, 1, 2]]), skeleton, return_info=True)
    assert info["loose_vertices"] == 1
    assert weights[3].tolist() == [0.0, 1.0]
    assert weights[:3, 0].min() > 0.9


def test_heat_distance_grows_behind_the_normal():
    skeleton = Skeleton(["a"], [[0, 0, 0]], [[0, 0, 1]], [-1])
    points = np.array([[1.0, 0, 0.5], [1.0, 0, 0.5], [1.0, 0, 0.5]])
    normals = np.array([[1.0, 0, 0], [0, 1.0, 0], [-1.0, 0, 0]])
    d = heat_distances(points, normals, skeleton)[:, 0]
    np.testing.assert_allclose(d, [1 / (0.5 * 2.001), 1 / (0.5 * 1.001), 1 / (0.5 * 0.001)])


def test_cut_small_weights_hand_made():
    raw = np.array([[0.9, 0.06, 0.04, 0.0], [0.01, 0.02, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    cut = cut_small_weights(raw)
    # 0.04 fades to (0.04 - 0.025) / 0.025 * 0.05 = 0.03; a row the cut empties keeps its raw weights
    np.testing.assert_allclose(cut[0], np.array([0.9, 0.06, 0.03, 0.0]) / 0.99)
    np.testing.assert_allclose(cut[1], [1 / 3, 2 / 3, 0, 0])
    assert cut[2].tolist() == [0.0] * 4


def test_skin_weights_runs_heat_by_default_without_a_checkpoint(mesh, clean, tmp_path):
    V, F = mesh
    assert DEFAULT_SKIN_METHOD == "heat" and SKIN_METHODS == ("heat", "network")
    stages = []
    weights, info = skin_weights(
        V, F, make_skeleton(), checkpoint=tmp_path / "nothing_here", return_info=True,
        progress=lambda stage, fraction: stages.append(stage),
    )
    assert weights.dtype == np.float32
    np.testing.assert_allclose(weights, clean[0], atol=1e-6)
    assert info["method"] == "heat" and "cage" not in info
    assert stages == ["validate", "heat", "postprocess", "done"]


@pytest.mark.parametrize("arguments, message", [
    ({"method": "bones"}, "method must be one of"),
    ({"heat_scale": 0.0}, "heat_scale must be a positive number"),
])
def test_bad_options_are_refused(mesh, arguments, message):
    V, F = mesh
    call = skin_weights if "method" in arguments else bone_heat_weights
    with pytest.raises(ValueError, match=message):
        call(V, F, make_skeleton(), **arguments)


def _torus(major=1.0, minor=0.25, n_around=48, n_tube=16):
    """A closed torus around +Z, outward normals: (V, F)."""
    u, v = np.meshgrid(np.arange(n_around) * 2 * np.pi / n_around, np.arange(n_tube) * 2 * np.pi / n_tube,
                       indexing="ij")
    V = np.stack([(major + minor * np.cos(v)) * np.cos(u), (major + minor * np.cos(v)) * np.sin(u),
                  minor * np.sin(v)], axis=-1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n_around), np.arange(n_tube), indexing="ij")
    a, b = i * n_tube + j, ((i + 1) % n_around) * n_tube + j
    c, d = ((i + 1) % n_around) * n_tube + (j + 1) % n_tube, i * n_tube + (j + 1) % n_tube
    F = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return V, F


def test_a_vertex_whose_own_piece_hides_its_nearest_bone_gets_no_heat_source():
    # a torus with a bone inside its tube at +x: the far side's vertices see that bone only by entering
    # the tube at +x from outside, so they get no heat source and take their weight from their neighbours
    V, F = _torus()
    heads, tails = [[1.0, -0.1, 0.0], [0.0, 0.0, 6.0]], [[1.0, 0.1, 0.0], [0.0, 0.0, 7.0]]
    skeleton = Skeleton(["tube", "far"], heads, tails, [-1, -1])
    weights, info = bone_heat_weights(V, F, skeleton, return_info=True)
    assert info["hidden_vertices"] > 0.2 * len(V)
    hidden_side = weights[V[:, 0] < -0.5]
    assert weights[:, 0].min() > 0.9 and hidden_side[:, 0].min() > 0.9  # all on the tube's bone still
    _, plain = bone_heat_weights(V, F, skeleton, visibility=False, return_info=True)
    assert plain["hidden_vertices"] == 0


def test_a_ray_that_only_leaves_its_piece_does_not_hide_the_bone():
    """Blender counts only faces whose normal is against the ray: the lower face of a plate sees a bone
    just above it through the plate (its ray leaves through the upper face)."""
    from wild_meshes import box

    V, F = box((0, 0, 0), (1.0, 1.0, 0.1))
    skeleton = Skeleton(["above", "far"], [[-0.4, 0, 0.2], [3, 0, -3]], [[0.4, 0, 0.2], [3, 0, -2]], [-1, -1])
    _, info = bone_heat_weights(V, F, skeleton, return_info=True)
    assert info["hidden_vertices"] == 0
