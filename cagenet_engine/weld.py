"""Welding a mesh for bone heat, drifted soups included: `weld_for_heat`.

Bone heat flows along the surface, so a mesh whose faces do not share their vertices (a triangle soup,
seams split, an export that gave every face its own corners) must be welded first. Vertices closer than
WELD_FRACTION of the mesh's longest side become one vertex (never across two parts). When that leaves more
than LONE_FACE_SHARE of the faces on their own, the soup's copies of a vertex have drifted apart (the
evaluation's jittered soups: noise of 0.002 of the size on every copy), and it is welded again:

- faces are joined along matching edges first (`_matching_edge_joins`: two edges whose ends lie within
  SOUP_EDGE_FRACTION of each other, either way round, each the other's best match), so that the copies
  of one vertex are joined before copies of different ones;
- then copies up to SOUP_WELD_FRACTION apart, nearest first, only where one of the two still lies on an
  open edge (a vertex whose fan the matching edges closed is complete), and never two corners of one
  face (`_join_keeping_faces`).

Such a weld also joins pieces that only touch (a helmet on a head). `soup_pieces` gives them back: faces
joined across edges of exactly two faces (what bone heat's visibility tests against) or across every
shared edge (Rigid Parts' pieces), crumbs joined to a neighbour. The measurements behind each constant are
beside it and in docs/RESULTS.md "Bone heat on the mesh".
"""

from __future__ import annotations

import numpy as np
import scipy.sparse
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

# Vertices closer than this fraction of the mesh's longest side are one vertex (Blender's Merge by
# Distance default, 1e-4 m, is 5e-5 of a 2 m character).
WELD_FRACTION = 1e-5
# When more than this share of the faces shares no vertex after that weld, the mesh is a soup whose
# copies of a vertex have drifted apart, and they are joined up to SOUP_WELD_FRACTION apart. That distance
# was chosen on the 34 validation characters' jittered soups: L1 0.724 / 0.674 / 0.629 / 0.601 / 0.603 /
# 0.611 / 0.625 at 0.002 / 0.003 / 0.004 / 0.005 / 0.0075 / 0.01 / 0.015, against 0.597 clean; a larger
# distance collapses dense meshes (mannequiny's 41K vertices: 0.199 clean, 0.54 at 0.005, 0.78 at 0.01).
LONE_FACE_SHARE = 0.5
SOUP_WELD_FRACTION = 5e-3
# Before those vertex joins, a soup's faces are joined along matching edges: two edges whose ends lie
# within SOUP_EDGE_FRACTION of each other (either way round), each the other's best match, so that the
# copies of one vertex are joined before copies of different ones. Validation's jittered soups, L1: 0.601
# with vertex joins alone; with matching edges first at 0.005 / 0.0075 / 0.01, 0.608 / 0.592 / 0.591
# (every edge's best match, mutual or not: 0.598 at 0.0075); matching edges alone at 0.01, 0.629. The
# vertex joins still merge pieces that touch (the Alien's helmet and head); keeping them to vertices that
# matching edges left alone did not help (0.591). Rechecked once visibility kept such pieces apart
# (`soup_pieces`): 0.5851 / 0.5823 / 0.5806 / 0.5804 at 0.0075 / 0.01 / 0.0125 / 0.015 (vertex joins
# up to 0.004 / 0.006 with edges at 0.01: 0.5821 / 0.5871).
SOUP_EDGE_FRACTION = 1.25e-2
# On a soup welded again from drifted copies, the copies' joins also fuse pieces that merely touch (a
# helmet onto the head under it), so there a piece is what stays joined across edges of exactly two
# faces, and pieces with fewer than this share of the faces (the crumbs of a rough weld) join the piece
# they share most vertices with. Validation's jittered soups, L1: 0.5875 with the welded pieces, 0.5832
# with no crumbs joined, 0.5837 / 0.5831 joining those under 32 / 128 faces, 0.5823 / 0.5825 under 1% /
# 3% of the faces.
SOUP_PIECE_SHARE = 0.01
# Nearest edges (by midpoint) every edge of a drifted soup is first compared with (`_matching_edge_joins`).
_EDGE_NEIGHBOURS = 8


def _weld(V: np.ndarray, F: np.ndarray, radius: float, part_ids) -> np.ndarray:
    """(n,) int64 representative of every vertex: connected components of 'closer than radius'."""
    n = len(V)
    if radius <= 0 or n < 2:
        return np.arange(n)
    pairs = cKDTree(V).query_pairs(radius, output_type="ndarray")
    if part_ids is not None and len(pairs):
        pairs = pairs[part_ids[pairs[:, 0]] == part_ids[pairs[:, 1]]]
    graph = scipy.sparse.coo_matrix((np.ones(len(pairs), np.int8), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    # represent every component by its first vertex
    first = np.full(labels.max() + 1, n, np.int64)
    np.minimum.at(first, labels, np.arange(n))
    return first[labels]


def welded_faces(F: np.ndarray, representative: np.ndarray) -> np.ndarray:
    W = representative[F]
    keep = (W[:, 0] != W[:, 1]) & (W[:, 1] != W[:, 2]) & (W[:, 0] != W[:, 2])
    return W[keep]


def lone_face_share(F: np.ndarray, n: int) -> float:
    """Share of the faces that share no vertex with another face."""
    if len(F) == 0:
        return 0.0
    uses = np.bincount(F.reshape(-1), minlength=n)
    return float(np.mean((uses[F] == 1).all(axis=1)))


def _join_keeping_faces(joins, n, faces, face_start, vertex_faces):
    """Union-find over the vertex pairs `joins`, in order, refusing a join that would put two corners of
    one face into one set; (n,) int64 root of every vertex. Smaller sets join larger ones and only the
    smaller one's vertices are checked, so the work is O(n log n) checks (compiled with numba when it is
    installed; the same code runs as Python without it)."""
    parent = np.arange(n)
    size = np.ones(n, np.int64)
    head = np.arange(n)
    tail = np.arange(n)
    following = np.full(n, -1, np.int64)  # the members of a set, as a linked list from its head
    for j in range(joins.shape[0]):
        ra, rb = joins[j, 0], joins[j, 1]
        while parent[ra] != ra:
            parent[ra] = parent[parent[ra]]
            ra = parent[ra]
        while parent[rb] != rb:
            parent[rb] = parent[parent[rb]]
            rb = parent[rb]
        if ra == rb:
            continue
        small, large = (ra, rb) if size[ra] < size[rb] else (rb, ra)
        allowed = True
        v = head[small]
        while v != -1 and allowed:
            for k in range(face_start[v], face_start[v + 1]):
                face = vertex_faces[k]
                for corner in range(3):
                    u = faces[face, corner]
                    if u == v:
                        continue
                    while parent[u] != u:
                        u = parent[u]
                    if u == large:
                        allowed = False
            v = following[v]
        if allowed:
            parent[small] = large
            size[large] += size[small]
            following[tail[large]] = head[small]
            tail[large] = tail[small]
    for i in range(n):
        r = i
        while parent[r] != r:
            r = parent[r]
        parent[i] = r
    return parent


try:
    import numba

    _join_keeping_faces = numba.njit(cache=True)(_join_keeping_faces)
except ImportError:  # a Blender without numba: the same loop in Python, slower on large soups
    pass


def _edge_pair_costs(V: np.ndarray, edges: np.ndarray, first: np.ndarray, second: np.ndarray):
    """For edges[first[i]] against edges[second[i]]: (cost, swap, farther): the least sum of the two end
    distances, paired straight (a0-b0, a1-b1) or crossed (swap: a0-b1, a1-b0), and the larger of those
    two distances."""
    a, b = edges[first], edges[second]

    def gap(i, j):
        return np.linalg.norm(V[a[:, i]] - V[b[:, j]], axis=1)

    straight, crossed = (gap(0, 0), gap(1, 1)), (gap(0, 1), gap(1, 0))
    swap = crossed[0] + crossed[1] < straight[0] + straight[1]
    cost = np.where(swap, crossed[0] + crossed[1], straight[0] + straight[1])
    farther = np.where(swap, np.maximum(*crossed), np.maximum(*straight))
    return cost, swap, farther


def _matching_edge_joins(V: np.ndarray, F: np.ndarray, radius: float, part_ids) -> np.ndarray:
    """(k,2) vertex joins of a soup's matching edges, best matches first.

    Two face edges match when each end of one lies within `radius` of an end of the other (either way
    round) and each is the other's best match (least sum of the two end distances; equal sums: the edge
    listed first); a match joins the two pairs of ends.

    Every edge is offered its _EDGE_NEIGHBOURS nearest edges by midpoint first. A candidate's cost is at
    least twice its midpoint distance, so an edge whose best so far costs less than twice the farthest of
    those neighbours (or that has fewer neighbours within `radius`) is settled; only the others are
    offered every edge within `radius`, which gives the same matches as offering every pair (on a
    200K-face jittered soup, 11 s against 45 s)."""
    edges = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]).astype(np.int64)
    n_edges = len(edges)
    if n_edges < 2:
        return np.zeros((0, 2), np.int64)
    middles = 0.5 * (V[edges[:, 0]] + V[edges[:, 1]])
    tree = cKDTree(middles)
    k = min(_EDGE_NEIGHBOURS + 1, n_edges)  # + 1: an edge is its own nearest neighbour
    distance, neighbour = tree.query(middles, k=k, distance_upper_bound=radius)
    distance, neighbour = distance.reshape(n_edges, k), neighbour.reshape(n_edges, k)
    best_cost = np.full(n_edges, np.inf)
    best = np.full(n_edges, n_edges, np.int64)  # n_edges: no match

    def offer(edge, candidate):
        cost, _, farther = _edge_pair_costs(V, edges, edge, candidate)
        valid = farther < radius
        if part_ids is not None:
            valid &= part_ids[edges[edge, 0]] == part_ids[edges[candidate, 0]]
        edge, candidate, cost = edge[valid], candidate[valid], cost[valid]
        order = np.lexsort((candidate, cost, edge))  # per edge: the least cost, then the first listed
        edge, candidate, cost = edge[order], candidate[order], cost[order]
        first = np.ones(len(edge), bool)
        first[1:] = edge[1:] != edge[:-1]
        edge, candidate, cost = edge[first], candidate[first], cost[first]
        take = (cost < best_cost[edge]) | ((cost == best_cost[edge]) & (candidate < best[edge]))
        best_cost[edge[take]], best[edge[take]] = cost[take], candidate[take]

    edge = np.repeat(np.arange(n_edges), k)
    candidate = neighbour.reshape(-1)
    seen = (candidate < n_edges) & (candidate != edge)
    offer(edge[seen], candidate[seen])
    farthest = distance[:, -1]
    if k < _EDGE_NEIGHBOURS + 1:  # fewer edges than neighbours asked for: every edge was offered
        settled = np.ones(n_edges, bool)
    else:
        settled = np.where(best < n_edges, farthest > 0.5 * best_cost, ~np.isfinite(farthest))
    rest = np.flatnonzero(~settled)
    if rest.size:
        within = tree.query_ball_point(middles[rest], radius)
        counts = np.fromiter((len(found) for found in within), np.int64, len(within))
        edge = np.repeat(rest, counts)
        candidate = np.fromiter((c for found in within for c in found), np.int64, int(counts.sum()))
        offer(edge[candidate != edge], candidate[candidate != edge])
    matched = np.flatnonzero(best < n_edges)
    mutual = matched[(best[best[matched]] == matched) & (matched < best[matched])]
    partner = best[mutual]
    cost, swap, _ = _edge_pair_costs(V, edges, mutual, partner)
    a, b = edges[mutual], edges[partner]
    b = np.where(swap[:, None], b[:, ::-1], b)
    order = np.lexsort((mutual, cost))
    return np.stack([a[order], b[order]], axis=2).reshape(-1, 2)


def _faces_by_vertex(F: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(face_start (n+1,), vertex_faces): vertex v's faces are vertex_faces[face_start[v]:face_start[v+1]]."""
    corners = F.reshape(-1)
    by_vertex = np.argsort(corners, kind="stable")
    face_start = np.zeros(n + 1, np.int64)
    np.cumsum(np.bincount(corners, minlength=n), out=face_start[1:])
    return face_start, (by_vertex // 3).astype(np.int64)


def _join(joins: np.ndarray, n: int, F: np.ndarray) -> np.ndarray:
    """`_join_keeping_faces` of the vertex pairs `joins` over the faces F: (n,) root of every vertex."""
    F = np.ascontiguousarray(F, np.int64)
    face_start, vertex_faces = _faces_by_vertex(F, n)
    joins = np.ascontiguousarray(joins, np.int64).reshape(-1, 2)
    return _join_keeping_faces(joins, n, F, face_start, vertex_faces)


def _with_open_edges(F: np.ndarray, n: int) -> np.ndarray:
    """(n,) bool: vertices on an edge of exactly one face of F."""
    edges = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    _, edge, uses = np.unique(edges, axis=0, return_inverse=True, return_counts=True)
    on_open = np.zeros(n, bool)
    on_open[edges[uses[edge.reshape(-1)] == 1].reshape(-1)] = True
    return on_open


def _weld_keeping_faces(V: np.ndarray, F: np.ndarray, radius: float, part_ids) -> np.ndarray:
    """(n,) int64 representative of every vertex of a soup whose copies of a vertex have drifted apart.

    Matching edges are joined first (`_matching_edge_joins`, up to SOUP_EDGE_FRACTION / SOUP_WELD_FRACTION
    times `radius`), then any two vertices closer than `radius`, nearest first, as long as one of the two
    still lies on an open edge (a vertex whose fan the matching edges closed takes no more copies; its
    near neighbours are other vertices); a join that would put two corners of one face into one vertex
    (collapsing the face) is skipped."""
    n = len(V)
    pairs = cKDTree(V).query_pairs(radius, output_type="ndarray")
    if part_ids is not None and len(pairs):
        pairs = pairs[part_ids[pairs[:, 0]] == part_ids[pairs[:, 1]]]
    order = np.argsort(np.linalg.norm(V[pairs[:, 0]] - V[pairs[:, 1]], axis=1), kind="stable")
    edge_joins = _matching_edge_joins(V, F, SOUP_EDGE_FRACTION / SOUP_WELD_FRACTION * radius, part_ids)
    roots = _join(edge_joins, n, F)
    joined_faces = roots[F]
    on_open = _with_open_edges(joined_faces, n)
    candidates = roots[pairs[order].reshape(-1, 2)]
    candidates = candidates[(candidates[:, 0] != candidates[:, 1]) & on_open[candidates].any(axis=1)]
    roots = _join(candidates, n, joined_faces)[roots]
    first = np.full(n, n, np.int64)
    np.minimum.at(first, roots, np.arange(n))
    return first[roots]


def weld_for_heat(vertices, faces, *, part_ids=None) -> tuple[np.ndarray, np.ndarray, float]:
    """Weld a mesh for bone heat: (representative (n,), welded faces (k,3), weld fraction used).

    First vertices closer than WELD_FRACTION of the mesh's longest side become one. If that leaves more
    than LONE_FACE_SHARE of the faces sharing no vertex (a soup whose copies of a vertex do not coincide,
    such as a jittered one), the faces are joined along matching edges, then the copies up to
    SOUP_WELD_FRACTION apart, nearest first, never two corners of one face together. Faces that collapse
    are dropped.
    """
    V, F = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    extent = float(np.ptp(V, axis=0).max()) if len(V) > 1 else 0.0
    ids = None if part_ids is None else np.asarray(part_ids)
    representative = _weld(V, F, WELD_FRACTION * extent, ids)
    welded = welded_faces(F, representative)
    if lone_face_share(welded, len(V)) <= LONE_FACE_SHARE or extent == 0:
        return representative, welded, WELD_FRACTION
    representative = _weld_keeping_faces(V, F, SOUP_WELD_FRACTION * extent, ids)
    return representative, welded_faces(F, representative), SOUP_WELD_FRACTION


def checked_weld(weld, n: int) -> tuple[np.ndarray, np.ndarray, float]:
    """`weld_for_heat`'s (representative, welded faces, fraction) for a mesh of n vertices, or ValueError."""
    try:
        representative, welded, fraction = weld
        representative = np.asarray(representative)
        welded = np.asarray(welded)
        fraction = float(fraction)
    except (TypeError, ValueError):
        raise ValueError(
            "weld must be what weld_for_heat returned: (representative, welded faces, fraction)"
        ) from None
    if (
        representative.shape != (n,)
        or not np.issubdtype(representative.dtype, np.integer)
        or (n and (representative.min() < 0 or representative.max() >= n))
        or welded.ndim != 2
        or welded.shape[1] != 3
        or not np.issubdtype(welded.dtype, np.integer)
        or (welded.size and (welded.min() < 0 or welded.max() >= n))
    ):
        raise ValueError(
            f"weld does not belong to this mesh of {n} vertices: weld must be what weld_for_heat(vertices, "
            "faces) returned for it"
        )
    return representative.astype(np.int64, copy=False), welded.astype(np.int64, copy=False), fraction


def soup_pieces(F: np.ndarray, n: int, *, across_every_shared_edge=False) -> tuple[np.ndarray, np.ndarray]:
    """(piece of every vertex (n,), piece of every face (m,)) of a soup welded from drifted copies: faces
    joined across edges that exactly two faces share (with `across_every_shared_edge`, across every edge
    two or more faces share: faces that meet only at a vertex stay apart); a piece with fewer than
    SOUP_PIECE_SHARE of the faces joins the piece of at least that size that it shares most vertices
    with. A vertex belongs to the largest piece among its faces'."""
    m = len(F)
    edges = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    _, edge, uses = np.unique(edges, axis=0, return_inverse=True, return_counts=True)
    edge = edge.reshape(-1)
    face = np.tile(np.arange(m), 3)
    joining = uses[edge] >= 2 if across_every_shared_edge else uses[edge] == 2
    order = np.argsort(edge[joining], kind="stable")
    by_edge, faces_by_edge = edge[joining][order], face[joining][order]
    chained = by_edge[1:] == by_edge[:-1]  # each face to the next one around the same edge
    pairs = np.stack([faces_by_edge[:-1][chained], faces_by_edge[1:][chained]], axis=1)
    graph = scipy.sparse.coo_matrix((np.ones(len(pairs), np.int8), (pairs[:, 0], pairs[:, 1])), shape=(m, m))
    _, face_piece = connected_components(graph, directed=False)
    size = np.bincount(face_piece)
    corner_vertex, corner_piece = F.reshape(-1), np.repeat(face_piece, 3)
    order = np.lexsort((-size[corner_piece], corner_vertex))
    first = np.ones(len(order), bool)
    first[1:] = corner_vertex[order[1:]] != corner_vertex[order[:-1]]
    vertex_piece = np.zeros(n, np.int64)
    vertex_piece[corner_vertex[order[first]]] = corner_piece[order[first]]
    small = size < SOUP_PIECE_SHARE * m
    crumbs = np.flatnonzero(small[face_piece])
    if crumbs.size:
        # each corner of a small piece's face votes for the piece its vertex belongs to, if that is large
        voter, vote = np.repeat(face_piece[crumbs], 3), vertex_piece[F[crumbs].reshape(-1)]
        voter, vote = voter[~small[vote]], vote[~small[vote]]
        key, count = np.unique(np.stack([voter, vote], axis=1), axis=0, return_counts=True)
        key = key[np.lexsort((-count, key[:, 0]))]
        winner = np.ones(len(key), bool)
        winner[1:] = key[1:, 0] != key[:-1, 0]
        joins = np.arange(len(size))
        joins[key[winner, 0]] = key[winner, 1]
        face_piece, vertex_piece = joins[face_piece], joins[vertex_piece]
    return vertex_piece, face_piece
