"""Rigid parts: a separate piece that mostly follows one bone follows that bone alone.

Artists weight a sword, a helmet, a shield or a robot's plate to a single bone; smooth predicted weights
bend such a piece where it crosses a joint. `rigid_part_weights` finds the pieces of a mesh (connected
components after welding vertices that share a position, so a triangle soup or split seams give back the
pieces a modeller made; a soup whose copies of a vertex have drifted apart is welded as bone heat welds
it, `weld.weld_for_heat`), judges a piece rigid when its predicted weight mass is concentrated on one
bone, and gives every vertex of a rigid piece that bone alone.

How a piece is judged: it is rigid when the bone that carries most of its predicted weight carries at
least RIGID_SHARE of it (`dominant_share`, area-weighted: a robot's forearm plate, a sheath, a spear), or
when it is small (its bounding box's longest side at most RIGID_EXTENT of the mesh's: a helmet, a buckle,
a short haircut) and its dominant bone carries at least RIGID_SMALL_SHARE, or when it
is tiny (at most RIGID_TINY_EXTENT: an eye, a tooth) whatever its share. A hand of one piece is small
but holds the finger joints: bone heat spreads it over them (a share near 1/3 on Red Eclipse's drone),
and made rigid on one finger bone it cost the drone L1 0.534 -> 0.762; a small piece needs a share of
0.4 since 2026-12-25 (docs/RESULTS.md "Rigid parts"). A body, a shirt, trousers or long hair are
large and share their weight between the bones of the joints they span. Two guards: pieces of fewer than
RIGID_MIN_FACES faces are left as they are (stray fragments, none of them a part a modeller made), and so
is a piece covering more than RIGID_MAX_AREA of the surface (a body, even one mostly on its root bone).

On a drifted soup (the evaluation's jittered soups) the pieces were at first the lone triangles, so
nothing was ever rigid. Such a soup is welded as bone heat welds it, and its pieces are the faces joined
across every edge the welded faces share (`_drifted_soup_pieces`): the weld also joins copies where two
pieces only touch (a helmet on a head), and those part again at the vertices they share; pieces under 1%
of the faces join a neighbour. The 34 validation characters' jittered soups, L1 with Rigid Parts (and
the add-on's clean-up): 0.581 with the lone triangles, 0.566 with the weld's connected pieces, 0.565 with
these (test: 0.2332, 0.2329, 0.228); 0.564 (test 0.227) once bone heat's weld
kept the copies' joins to open edges. Joining only across edges of exactly two faces (bone heat's
visibility pieces) splits bodies into stiff fragments (0.570, test 0.234: the Llama 0.082 to 0.123).

The rule and its thresholds come from the pieces of 8 or more faces of two sets no network was trained
on (`scripts/rigid_parts_sweep.py`, docs/RESULTS.md "Rigid parts"): the 34 validation characters (0 A.D.
units with shields, helmets and spears, Quaternius' robot and skeleton, SuperTuxKart) and 12 generated
anny humans dressed in MakeHuman clothes, shoes and hair. A share threshold of 0.5 alone helped the
first set and stiffened the second (shoes and a ponytail spread over two bones); size or share >= 0.7
helped both.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .mesh import validate_mesh
from .weld import LONE_FACE_SHARE, checked_weld, lone_face_share, soup_pieces, weld_for_heat, welded_faces
from .weld import WELD_FRACTION as EXACT_WELD_FRACTION

# A piece whose dominant bone carries at least this share of its (area-weighted) weight is rigid.
RIGID_SHARE = 0.7
# A piece whose bounding box's longest side is at most this share of the mesh's is small (a helmet, a
# buckle, a short haircut) and rigid when its dominant bone carries at least RIGID_SMALL_SHARE.
RIGID_EXTENT = 0.15
# The dominant share a small piece needs: a one-piece hand is small but spread over its finger joints.
RIGID_SMALL_SHARE = 0.4
# A piece at most this share of the mesh's longest side is tiny (an eye, a tooth): rigid whatever its share.
RIGID_TINY_EXTENT = 0.05
# Pieces with fewer faces are never made rigid (unwelded soup triangles, stray fragments).
RIGID_MIN_FACES = 8
# A piece covering more than this share of the mesh's surface is a body, never a rigid part.
RIGID_MAX_AREA = 0.3
# Vertices closer than this fraction of the mesh's longest side are one vertex when finding pieces
# (Blender's Merge by Distance default is 1e-4 m, about 5e-5 of a 2 m character).
WELD_FRACTION = 1e-5


def mesh_pieces(vertices, faces, *, part_ids=None, weld=None) -> np.ndarray:
    """(n,) int64 piece of every vertex: connected components of the faces after welding positions.

    Vertices within WELD_FRACTION of each other are one; when that leaves more than the weld's
    LONE_FACE_SHARE of the faces sharing no vertex (a soup whose copies of a vertex drifted apart), the
    mesh is welded as bone heat welds it instead (`weld.weld_for_heat`).

    Parameters
    ----------
    vertices : (n,3) float; faces : (m,3) int.
    part_ids : (n,) int, optional
        Vertices of different parts (objects) are never welded together, even where they touch.
    weld : tuple, optional
        What `weld_for_heat(vertices, faces, part_ids=part_ids)` returned, to reuse a weld already made
        (`skin_weights` gives Rigid Parts the weld bone heat made); by default the mesh is welded here.

    Returns
    -------
    (n,) int64, pieces numbered 0..p-1 in order of their first vertex. A vertex in no face is a piece.
    """
    V, F = validate_mesh(vertices, faces, name="mesh")
    n = len(V)
    if n == 0:
        return np.zeros(0, np.int64)
    extent = float(np.ptp(V, axis=0).max()) if n > 1 else 0.0
    cell = max(extent * WELD_FRACTION, np.finfo(np.float64).tiny)
    keys = np.round((V - V.min(axis=0)) / cell).astype(np.int64)
    if part_ids is not None:
        ids = np.asarray(part_ids)
        if ids.shape != (n,) or not np.issubdtype(ids.dtype, np.integer):
            raise ValueError(f"part_ids must be an (n,) = ({n},) integer array, got {ids.dtype} {ids.shape}")
        keys = np.column_stack([ids.astype(np.int64), keys])
    if weld is not None:
        representative, _, fraction = checked_weld(weld, n)
        if fraction > EXACT_WELD_FRACTION:  # welded again from drifted copies
            return _drifted_soup_pieces(F, representative)
    _, welded = np.unique(keys, axis=0, return_inverse=True)
    welded = welded.reshape(-1)
    if weld is None and len(F) and lone_face_share(welded_faces(F, welded), n) > LONE_FACE_SHARE:
        return _drifted_soup_pieces(F, weld_for_heat(V, F, part_ids=part_ids)[0])
    # Graph over vertices: face edges plus an edge from every vertex to its weld representative.
    rows = np.concatenate([F[:, 0], F[:, 1], F[:, 2], np.arange(n)])
    cols = np.concatenate([F[:, 1], F[:, 2], F[:, 0], n + welded])
    size = n + int(welded.max()) + 1
    graph = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(size, size))
    _, labels = connected_components(graph, directed=False)
    return _numbered_by_first_vertex(labels[:n])


def _numbered_by_first_vertex(labels: np.ndarray) -> np.ndarray:
    """(n,) int64: the pieces `labels` gives, renumbered 0..p-1 in order of their first vertex."""
    _, first, pieces = np.unique(labels, return_index=True, return_inverse=True)
    rank = np.empty(len(first), np.int64)
    rank[np.argsort(first)] = np.arange(len(first))
    return rank[pieces.reshape(-1)]


def _drifted_soup_pieces(F: np.ndarray, representative: np.ndarray) -> np.ndarray:
    """`mesh_pieces` of a soup welded again from drifted copies (`representative`: the vertex every vertex
    is welded to): faces joined across every edge two or more welded faces share, so that pieces the weld
    fused where they only touch part again at the shared vertices; pieces under the weld's SOUP_PIECE_SHARE
    of the faces join the neighbour they share most vertices with (`weld.soup_pieces`). A vertex in no
    face that survives the weld is a piece of its own."""
    n = len(representative)
    welded = welded_faces(F, representative)
    used = np.unique(welded)
    local = np.full(n, -1, np.int64)
    local[used] = np.arange(len(used))
    vertex_piece, _ = soup_pieces(local[welded], len(used), across_every_shared_edge=True)
    mine = local[representative]
    keys = np.where(mine >= 0, vertex_piece[np.maximum(mine, 0)], -1)
    alone = np.flatnonzero(keys < 0)
    keys[alone] = (keys.max() + 1 if len(keys) else 0) + np.arange(len(alone))
    return _numbered_by_first_vertex(keys)


def vertex_areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(n,) float64: a third of the area of every face around each vertex."""
    areas = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    return np.bincount(F.reshape(-1), np.repeat(areas / 3.0, 3), minlength=len(V))


def _piece_extents(V: np.ndarray, pieces: np.ndarray, n_pieces: int) -> np.ndarray:
    """(p,) float64: each piece's longest bounding-box side over the whole mesh's."""
    low = np.full((n_pieces, 3), np.inf)
    high = np.full((n_pieces, 3), -np.inf)
    np.minimum.at(low, pieces, V)
    np.maximum.at(high, pieces, V)
    whole = float(np.ptp(V, axis=0).max()) if len(V) else 0.0
    return (high - low).max(axis=1) / whole if whole > 0 else np.zeros(n_pieces)


def dominant_share(weights, vertex_areas, pieces) -> tuple[np.ndarray, np.ndarray]:
    """Per piece: its dominant bone and the share of its weight that bone carries.

    Parameters
    ----------
    weights : (n,B) float, rows >= 0 summing to 1.
    vertex_areas : (n,) float >= 0; a piece whose area is 0 is weighed by vertex count.
    pieces : (n,) int in 0..p-1.

    Returns
    -------
    bone : (p,) int64, the bone with the largest area-weighted weight sum over the piece.
    share : (p,) float64 in [0, 1], that sum over the piece's total.
    """
    W = np.asarray(weights, dtype=np.float64)
    pieces = np.asarray(pieces, dtype=np.int64)
    n_pieces = int(pieces.max()) + 1 if len(pieces) else 0
    area = np.asarray(vertex_areas, dtype=np.float64)
    piece_area = np.bincount(pieces, area, minlength=n_pieces)
    mass = np.where((piece_area > 0)[pieces], area, 1.0)
    sums = np.zeros((n_pieces, W.shape[1]))
    np.add.at(sums, pieces, W * mass[:, None])
    bone = sums.argmax(axis=1)
    total = sums.sum(axis=1)
    share = np.divide(sums[np.arange(n_pieces), bone], total, out=np.zeros(n_pieces), where=total > 0)
    return bone, share


def _check_fraction(name: str, value, *, zero_allowed: bool) -> None:
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not (number and (value >= 0.0 if zero_allowed else value > 0.0) and value <= 1.0):
        interval = "[0, 1]" if zero_allowed else "(0, 1]"
        raise ValueError(f"{name} must be a number in {interval}, got {value!r}")


def rigid_part_weights(
    vertices,
    faces,
    weights,
    *,
    part_ids=None,
    share: float = RIGID_SHARE,
    min_faces: int = RIGID_MIN_FACES,
    max_area: float = RIGID_MAX_AREA,
    extent: float = RIGID_EXTENT,
    small_share: float = RIGID_SMALL_SHARE,
    tiny_extent: float = RIGID_TINY_EXTENT,
    weld=None,
    return_pieces: bool = False,
):
    """(n,B) weights where every rigid piece follows its dominant bone alone.

    Parameters
    ----------
    vertices : (n,3) float; faces : (m,3) int: the mesh the weights belong to.
    weights : (n,B) float, rows >= 0 summing to 1 (e.g. `skin_weights`' output).
    part_ids : (n,) int, optional: the object of every vertex (see `mesh_pieces`).
    share : float in (0, 1]
        A piece is rigid when its dominant bone carries at least this share of its weight.
    min_faces : int >= 1
        Pieces with fewer faces are left as they are.
    max_area : float in (0, 1]
        Pieces covering more than this share of the mesh's surface area are left as they are.
    extent : float in [0, 1]
        Pieces whose bounding box's longest side is at most this share of the mesh's are rigid when their
        dominant share is at least `small_share` (0: only the share decides).
    small_share : float in [0, 1]
        The dominant share a small piece needs (0: every small piece is rigid).
    tiny_extent : float in [0, 1]
        Pieces at most this share of the mesh's size are rigid whatever their share (0: none).
    weld : tuple, optional
        What `weld_for_heat` returned for this mesh, to reuse a weld already made (see `mesh_pieces`).
    return_pieces : bool
        Also return a dict: "pieces" (n,) piece of every vertex, "rigid" (p,) bool, "bone" (p,) int,
        "share" (p,) float, "extent" (p,) float.

    Returns
    -------
    (n,B) float32 rows summing to 1 (one-hot on rigid pieces, unchanged elsewhere), or (weights, info).
    """
    _check_fraction("share", share, zero_allowed=False)
    _check_fraction("max_area", max_area, zero_allowed=False)
    _check_fraction("extent", extent, zero_allowed=True)
    _check_fraction("small_share", small_share, zero_allowed=True)
    _check_fraction("tiny_extent", tiny_extent, zero_allowed=True)
    if isinstance(min_faces, bool) or not isinstance(min_faces, (int, np.integer)) or min_faces < 1:
        raise ValueError(f"min_faces must be an int >= 1, got {min_faces!r}")
    V, F = validate_mesh(vertices, faces, name="mesh")
    W = np.asarray(weights, dtype=np.float64)
    if W.ndim != 2 or W.shape[0] != len(V) or W.shape[1] == 0:
        raise ValueError(f"weights must have shape (n, B) = ({len(V)}, B >= 1), got {W.shape}")
    if not np.isfinite(W).all() or (W < 0).any():
        raise ValueError("weights must be finite and >= 0")
    pieces = mesh_pieces(V, F, part_ids=part_ids, weld=weld)
    n_pieces = int(pieces.max()) + 1 if len(pieces) else 0
    areas = vertex_areas(V, F)
    bone, piece_share = dominant_share(W, areas, pieces)
    piece_area = np.bincount(pieces, areas, minlength=n_pieces)
    area_share = piece_area / piece_area.sum() if piece_area.sum() > 0 else np.ones(n_pieces)
    face_count = np.bincount(pieces[F[:, 0]], minlength=n_pieces) if len(F) else np.zeros(n_pieces, int)
    extents = _piece_extents(V, pieces, n_pieces)
    eligible = (face_count >= min_faces) & (area_share <= max_area)
    small = ((extents <= extent) & (piece_share >= small_share)) | (extents <= tiny_extent)
    rigid = eligible & ((piece_share >= share) | small)
    out = W.astype(np.float32)
    on_rigid = rigid[pieces]
    out[on_rigid] = 0.0
    out[np.flatnonzero(on_rigid), bone[pieces[on_rigid]]] = 1.0
    if not return_pieces:
        return out
    return out, {"pieces": pieces, "rigid": rigid, "bone": bone, "share": piece_share, "extent": extents}
