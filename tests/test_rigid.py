"""Rigid parts: pieces found through welded positions, judged by their dominant bone's share."""

import numpy as np
import pytest
from wild_meshes import box, triangle_soup, uv_sphere

from cagenet_engine.rigid import (
    RIGID_MIN_FACES,
    dominant_share,
    mesh_pieces,
    rigid_part_weights,
)
from cagenet_engine.weld import SOUP_WELD_FRACTION, weld_for_heat


def _join(*parts):
    vertices, faces, offset = [], [], 0
    for V, F in parts:
        vertices.append(V)
        faces.append(F + offset)
        offset += len(V)
    return np.vstack(vertices), np.vstack(faces)


def body_and_prop():
    """A big sphere (the body, most of the area) and a small box beside it (the prop)."""
    body = uv_sphere(radius=1.0)
    prop = box(center=(1.5, 0.0, 0.0), size=(0.3, 0.3, 0.3))
    V, F = _join(body, prop)
    on_prop = np.arange(len(V)) >= len(body[0])
    return V, F, on_prop


def test_pieces_are_components_after_welding_positions():
    V, F, on_prop = body_and_prop()
    pieces = mesh_pieces(V, F)
    assert pieces.max() == 1
    assert (pieces == on_prop.astype(int)).all()
    # A triangle soup with flipped faces welds back into the same two pieces.
    soup_V, soup_F = triangle_soup(V, F, flip_fraction=0.5, seed=0)
    soup = mesh_pieces(soup_V, soup_F)
    assert soup.max() == 1
    assert (soup[soup_F.ravel()] == pieces[F.ravel()]).all()


def test_part_ids_keep_touching_objects_apart():
    first = box(center=(0.0, 0.0, 0.0), size=(1.0, 1.0, 1.0))
    second = box(center=(1.0, 0.0, 0.0), size=(1.0, 1.0, 1.0))  # shares a face's corners with the first
    V, F = _join(first, second)
    assert mesh_pieces(V, F).max() == 0  # welded at the shared corners: one piece
    ids = np.repeat([0, 1], [len(first[0]), len(second[0])])
    assert mesh_pieces(V, F, part_ids=ids).max() == 1


def test_dominant_share_is_area_weighted():
    weights = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 1.0]])
    bone, share = dominant_share(weights, np.array([3.0, 1.0, 1.0]), np.zeros(3, int))
    assert bone.tolist() == [0] and share[0] == pytest.approx(0.6)


def test_a_prop_mostly_on_one_bone_follows_it_alone_and_the_body_keeps_its_weights():
    V, F, on_prop = body_and_prop()
    rng = np.random.default_rng(0)
    W = rng.random((len(V), 3))
    W[on_prop] = [0.2, 0.7, 0.1]  # the prop: bone 1 carries 70%
    W[~on_prop, 2] += 5.0  # the body: concentrated on bone 2, but it is most of the area
    W /= W.sum(axis=1, keepdims=True)
    out, info = rigid_part_weights(V, F, W, return_pieces=True)
    assert out.dtype == np.float32
    assert (out[on_prop] == [0.0, 1.0, 0.0]).all()
    np.testing.assert_allclose(out[~on_prop], W[~on_prop], rtol=1e-6)
    assert info["rigid"].tolist() == [False, True]
    # Judged by share alone (extent 0), a prop spread over its bones stays smooth, and a share threshold
    # above 0.7 leaves the 70% prop alone too; judged by size, the small prop is rigid once its dominant
    # bone carries the small-piece share (0.45 here), not when its weight is spread evenly (a hand
    # holding its finger joints), unless the small-piece share is 0.
    spread = W.copy()
    spread[on_prop] = [0.45, 0.35, 0.2]
    np.testing.assert_allclose(rigid_part_weights(V, F, spread, extent=0.0), spread, rtol=1e-6)
    np.testing.assert_allclose(rigid_part_weights(V, F, W, share=0.8, extent=0.0), W, rtol=1e-6)
    _, info = rigid_part_weights(V, F, spread, return_pieces=True)
    assert info["extent"][1] == pytest.approx(0.3 / np.ptp(V, axis=0).max())
    assert 0.05 < info["extent"][1] < 0.15  # small, not tiny
    assert info["rigid"].tolist() == [False, True] and info["bone"][1] == 0
    even = W.copy()
    even[on_prop] = [0.34, 0.33, 0.33]
    np.testing.assert_allclose(rigid_part_weights(V, F, even), even, rtol=1e-6)
    for option in ({"small_share": 0.0}, {"tiny_extent": 0.15}, {"tiny_extent": 0.15, "extent": 0.0}):
        _, info = rigid_part_weights(V, F, even, return_pieces=True, **option)
        assert info["rigid"].tolist() == [False, True]
    # Allowing pieces of any size makes the concentrated body rigid as well.
    assert rigid_part_weights(V, F, W, max_area=1.0, return_pieces=True)[1]["rigid"].all()


def test_pieces_with_few_faces_are_left_alone():
    V, F, on_prop = body_and_prop()
    prop_faces = np.flatnonzero(on_prop[F[:, 0]])
    assert len(prop_faces) >= RIGID_MIN_FACES
    W = np.tile([0.1, 0.9], (len(V), 1))
    keep = np.concatenate([np.flatnonzero(~on_prop[F[:, 0]]), prop_faces[: RIGID_MIN_FACES - 1]])
    out = rigid_part_weights(V, F[keep], W, max_area=1.0)
    rigid_rows = (out == [0.0, 1.0]).all(axis=1)
    assert rigid_rows[~on_prop].all()  # the body (max_area 1.0) becomes rigid
    assert not rigid_rows[on_prop].any()  # the prop's 7 remaining faces do not


@pytest.mark.parametrize(
    ("option", "value"),
    [
        ("share", 0.0),
        ("share", 1.5),
        ("share", True),
        ("min_faces", 0),
        ("min_faces", 2.5),
        ("max_area", 0.0),
        ("extent", -0.1),
        ("small_share", 1.2),
        ("tiny_extent", -0.01),
    ],
)
def test_bad_options_are_refused(option, value):
    V, F, _ = body_and_prop()
    with pytest.raises(ValueError, match=option):
        rigid_part_weights(V, F, np.full((len(V), 2), 0.5), **{option: value})


def test_bad_weights_are_refused():
    V, F, _ = body_and_prop()
    with pytest.raises(ValueError, match="shape"):
        rigid_part_weights(V, F, np.ones((len(V) - 1, 2)))
    with pytest.raises(ValueError, match="finite"):
        rigid_part_weights(V, F, np.full((len(V), 2), np.nan))


def test_a_drifted_soup_welds_back_into_its_pieces_and_its_prop_goes_rigid():
    # Every corner its own vertex and jittered as the evaluation's soups are (sigma 0.002 of the size):
    # welding positions alone leaves every triangle a piece of its own, too small to be rigid.
    V, F, on_prop = body_and_prop()
    soup_V, soup_F = triangle_soup(V, F, flip_fraction=0.5, seed=0)
    sigma = 0.002 * np.ptp(V, axis=0).max()
    soup_V = soup_V + np.random.default_rng(1).normal(scale=sigma, size=soup_V.shape)
    prop_corner = on_prop[F.reshape(-1)]  # triangle_soup keeps the corners in face order
    pieces = mesh_pieces(soup_V, soup_F)
    assert pieces.max() == 1
    assert (pieces == prop_corner.astype(int)).all()
    W = np.where(prop_corner[:, None], [0.2, 0.7, 0.1], [0.3, 0.3, 0.4])
    out = rigid_part_weights(soup_V, soup_F, W)
    assert (out[prop_corner] == [0.0, 1.0, 0.0]).all()
    np.testing.assert_allclose(out[~prop_corner], W[~prop_corner], rtol=1e-6)
    # the weld bone heat made is taken as it is, and one that belongs to another mesh is refused
    weld = weld_for_heat(soup_V, soup_F)
    representative, welded, fraction = weld
    assert (mesh_pieces(soup_V, soup_F, weld=weld) == pieces).all()
    unwelded = np.arange(len(soup_V))
    assert mesh_pieces(soup_V, soup_F, weld=(unwelded, soup_F, fraction)).max() == len(soup_F) - 1
    with pytest.raises(ValueError, match="weld must be"):
        rigid_part_weights(soup_V, soup_F, W, weld=(representative[:-1], welded, fraction))
    with pytest.raises(ValueError, match="weld must be"):
        mesh_pieces(soup_V, soup_F, weld=(np.full(len(soup_V), len(soup_V)), welded, fraction))


def test_pieces_that_a_drifted_weld_fused_at_a_vertex_part_again():
    # Two boxes, souped: a weld that joins every vertex's copies and also one corner of the first box with
    # the nearest corner of the second (as the copies' joins of a drifted soup do where two pieces touch)
    # makes one connected piece; the pieces share no edge, so they part again at that vertex.
    first, second = box(center=(0.0, 0.0, 0.0)), box(center=(1.001, 0.0, 0.0))
    V, F = _join(first, second)
    soup_V, soup_F = triangle_soup(V, F, flip_fraction=0.0)
    source = F.reshape(-1)  # the source vertex of every soup vertex
    _, first_copy = np.unique(source, return_index=True)
    representative = first_copy[source]
    a = np.argmax(V[: len(first[0])] @ [1.0, 0.0, 0.0])  # a corner of the first box at +x
    b = len(first[0]) + np.argmin(np.linalg.norm(V[len(first[0]):] - V[a], axis=1))  # nearest of the second
    representative[source == b] = first_copy[a]
    on_second = source >= len(first[0])
    pieces = mesh_pieces(soup_V, soup_F, weld=(representative, representative[soup_F], SOUP_WELD_FRACTION))
    assert pieces.max() == 1
    apart = (source != a) & (source != b)
    assert (pieces[apart] == on_second[apart]).all()
