"""Bone heat on the mesh itself, made to survive wild input: `bone_heat_weights`.

Bone heat (Baran and Popovic, "Automatic Rigging and Animation of 3D Characters", 2007; Blender's
Automatic Weights) solves, for every bone b, (K + M H) w_b = M H p_b on the surface: K the cotangent
stiffness, M the lumped (Voronoi) vertex areas, H = HEAT_SCALE / d^2 with d the vertex's distance to its
nearest bone, p_b = 1 where b is that bone (ties share). Heat flows along the surface from where every
vertex touches its nearest bone, so a weight changes across a joint rather than at the plane between two
bones.

Blender's own bone heat fails on exactly what Cage Skin is for: a triangle soup has no surface for the
heat to flow along, a flipped face turns its distance upside down, and it reports failure or leaves
vertices unweighted. Here:

- vertices closer than WELD_FRACTION are one vertex (never across two parts); when that leaves most faces
  on their own (a soup whose copies of a vertex have drifted apart), faces are joined along matching edges,
  then copies up to SOUP_WELD_FRACTION apart, nearest first, never two corners of one face, and only
  where one of the two still lies on an open edge (validation's jittered soups 0.5806 to 0.5797, test's
  0.2332 to 0.2316);
- faces are oriented consistently over every welded piece, and each piece is turned so that its normals
  point away from the skeleton on average, whatever way the file had them: a flipped face reads like its
  neighbours, and a piece modelled inside out reads like the rest (on the validation characters this
  beats keeping the file's orientation, L1 0.597 against 0.613);
- the distance is Blender's: the Euclidean distance to the bone divided by (1 + cos) / 2 of the angle
  between the vertex normal and the direction from the bone, which keeps a bone from reaching through
  to the far side of a thin part;
- a vertex whose own piece stands between it and its nearest bone gets no heat source, as in Blender,
  whose bone heat casts that ray against the whole mesh and counts only faces whose normal is against
  the ray (the ray enters the surface there); against the whole mesh an armour shell or a shirt cannot
  see the bone through the body under it (test Alien 0.042 to 0.389), against the vertex's own piece the
  34 validation characters go from 0.597 to 0.587 (flipped soups 0.564 to 0.555, both sides counted);
  counting one side only leaves clean validation at 0.586 and takes it from 0.582 to 0.573 with Rigid
  Parts, jittered soups from 0.591 to 0.587 (test clean 0.207 to 0.193); on a soup welded again from
  drifted copies, whose joins fuse pieces that only touch (a helmet onto the head under it, which then
  hid the head bone from the helmet), a piece is what stays joined across edges of exactly two faces
  (`_soup_pieces`): validation's jittered soups 0.587 to 0.582, test's 0.244 to 0.234 (0.581 and 0.233
  with matching edges up to SOUP_EDGE_FRACTION = 0.0125 instead of 0.01);
- every vertex gets a weight: one in no usable face follows its nearest bone, and a row the small-weight
  cut would empty keeps its uncut heat.

HEAT_SCALE = 4 was chosen with a first version of this solver (file orientation, no visibility) on the 34
validation characters: L1 0.619 / 0.611 / 0.624 / 0.645 at 3 / 4 / 6 / 10 (docs/RESULTS.md "Bone heat
on the mesh"), and rechecked with this one: 0.604 / 0.597 / 0.603 / 0.610 at 3 / 4 / 5 / 6. The cut of
small weights is Blender's: below 0.025 a weight is dropped, from 0.025 to 0.05 it fades in, then each
row is normalised.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse
import scipy.sparse.linalg
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from .mesh import validate_mesh
from .skeleton import Skeleton

HEAT_SCALE = 4.0
# Bumped whenever the weights this module computes change, so that stored heat weights (training's
# `.heat.npy` beside each sample) are recomputed: 2 = with the visibility rule, 3 = soups welded
# along matching edges first, 4 = one-sided visibility, 5 = a re-welded soup's pieces taken apart, 6 = a
# soup's copies joined only where one of them still lies on an open edge.
HEAT_VERSION = 6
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
# (`_soup_pieces`): 0.5851 / 0.5823 / 0.5806 / 0.5804 at 0.0075 / 0.01 / 0.0125 / 0.015 (vertex joins
# up to 0.004 / 0.006 with edges at 0.01: 0.5821 / 0.5871).
SOUP_EDGE_FRACTION = 1.25e-2
# Blender's cut of small weights (WEIGHT_LIMIT_END, WEIGHT_LIMIT_START): dropped below the first, faded in
# up to the second.
WEIGHT_CUT = (0.025, 0.05)
_DISTANCE_FLOOR = 1e-4  # of the mesh's longest side: a vertex on a bone gets a large but finite heat
_CHUNK = 4096  # vertices per block of the (n, B, 3) distance computation
_BONE_BLOCK = 16  # bones per block of the solve
# Pieces with fewer faces never hide a bone from their vertices (a soup's lone triangles, small bits).
VISIBILITY_MIN_FACES = 8
# On a soup welded again from drifted copies, the copies' joins also fuse pieces that merely touch (a
# helmet onto the head under it), so there a piece is what stays joined across edges of exactly two
# faces, and pieces with fewer than this share of the faces (the crumbs of a rough weld) join the piece
# they share most vertices with. Validation's jittered soups, L1: 0.5875 with the welded pieces, 0.5832
# with no crumbs joined, 0.5837 / 0.5831 joining those under 32 / 128 faces, 0.5823 / 0.5825 under 1% /
# 3% of the faces.
SOUP_PIECE_SHARE = 0.01
# Faces a visibility ray may pass out through before it is taken as seeing its bone.
_MAX_CROSSINGS = 16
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


def _welded_faces(F: np.ndarray, representative: np.ndarray) -> np.ndarray:
    W = representative[F]
    keep = (W[:, 0] != W[:, 1]) & (W[:, 1] != W[:, 2]) & (W[:, 0] != W[:, 2])
    return W[keep]


def _lone_face_share(F: np.ndarray, n: int) -> float:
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
    welded = _welded_faces(F, representative)
    if _lone_face_share(welded, len(V)) <= LONE_FACE_SHARE or extent == 0:
        return representative, welded, WELD_FRACTION
    representative = _weld_keeping_faces(V, F, SOUP_WELD_FRACTION * extent, ids)
    return representative, _welded_faces(F, representative), SOUP_WELD_FRACTION


def _checked_weld(weld, n: int) -> tuple[np.ndarray, np.ndarray, float]:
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
            f"weld does not belong to this mesh of {n} vertices: weld it with weld_for_heat(vertices, faces)"
        )
    return representative.astype(np.int64, copy=False), welded.astype(np.int64, copy=False), fraction


def _orient(V: np.ndarray, F: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    """Faces oriented consistently over each welded piece (`igl.bfs_orient`), and each piece turned so
    that its normals point away from the nearest bones on average (area-weighted)."""
    import igl

    if len(F) == 0:
        return F
    oriented, component = igl.bfs_orient(np.ascontiguousarray(F, dtype=np.int64))
    normals = np.cross(V[oriented[:, 1]] - V[oriented[:, 0]], V[oriented[:, 2]] - V[oriented[:, 0]])
    centres = V[oriented].mean(axis=1)
    outward = np.empty(len(centres))
    for start in range(0, len(centres), _CHUNK):
        c = centres[start:start + _CHUNK]
        bone = skeleton.distances(c).argmin(axis=1)
        closest, _ = skeleton.closest_points(c)
        away = c - closest[np.arange(len(c)), bone]
        outward[start:start + _CHUNK] = np.einsum("ij,ij->i", normals[start:start + _CHUNK], away)
    flip = (np.bincount(component, outward, minlength=int(component.max()) + 1) < 0)[component]
    oriented[flip] = oriented[flip][:, ::-1]
    return oriented


def _vertex_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Unit vertex normals: the sum of the unit normals of the faces around (as Blender's bone heat)."""
    face_normals = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    length = np.linalg.norm(face_normals, axis=1, keepdims=True)
    face_normals = np.divide(face_normals, length, out=np.zeros_like(face_normals), where=length > 0)
    normals = np.zeros_like(V)
    for corner in range(3):
        np.add.at(normals, F[:, corner], face_normals)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)


def heat_distances(points, normals, skeleton: Skeleton) -> np.ndarray:
    """(n,B) float64: Blender's bone heat distance, |x - c| / ((1 + cos) / 2 + 0.0005), c the closest point
    of the bone and cos the cosine between the normal and x - c (a zero normal counts as cos = 0)."""
    P = np.asarray(points, np.float64)
    N = np.asarray(normals, np.float64)
    heads, tails = skeleton.heads.astype(np.float64), skeleton.tails.astype(np.float64)
    axis = tails - heads
    length2 = np.maximum((axis * axis).sum(axis=1), 1e-300)
    out = np.empty((len(P), skeleton.n_bones))
    for start in range(0, len(P), _CHUNK):
        p, nrm = P[start:start + _CHUNK], N[start:start + _CHUNK]
        t = np.clip(np.einsum("nbk,bk->nb", p[:, None, :] - heads[None], axis) / length2, 0.0, 1.0)
        offset = p[:, None, :] - (heads[None] + t[..., None] * axis[None])
        distance = np.linalg.norm(offset, axis=2)
        cosine = np.einsum("nbk,nk->nb", offset, nrm) / np.maximum(distance, 1e-300)
        out[start:start + _CHUNK] = distance / (0.5 * (cosine + 1.001))
    return out


def _nearest_bones(points, normals, skeleton: Skeleton) -> tuple[np.ndarray, np.ndarray]:
    """(nearest heat distance (n,) float64, ties (n,B) bool: the bones within 1e-4 of it), `heat_distances`
    block by block so that no (n,B) float64 array is held."""
    n = len(points)
    nearest = np.empty(n)
    ties = np.empty((n, skeleton.n_bones), bool)
    for start in range(0, n, _CHUNK):
        block = slice(start, start + _CHUNK)
        distance = heat_distances(points[block], normals[block], skeleton)
        nearest[block] = distance.min(axis=1)
        ties[block] = distance <= nearest[block, None] * (1.0 + 1e-4)
    return nearest, ties


def _soup_pieces(F: np.ndarray, n: int, *, across_every_shared_edge=False) -> tuple[np.ndarray, np.ndarray]:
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


def _hidden_from_nearest_bone(
    V: np.ndarray, F: np.ndarray, skeleton: Skeleton, ties: np.ndarray, pieces=None
) -> np.ndarray:
    """(n,) bool: vertices whose segment to the closest point of their nearest bone enters their own
    piece through a face that looks at them (pieces of at least VISIBILITY_MIN_FACES faces; other pieces
    never hide). As Blender's bone heat, which counts only faces whose normal is against the ray, but
    tested against the vertex's own piece only: a shell over a body (armour, clothes) still sees the bone
    through the body under it. The pieces are oriented (`_orient`) before this. `pieces`: (piece of every
    vertex, piece of every face); by default the connected pieces of the welded mesh."""
    import igl

    n = len(V)
    hidden = np.zeros(n, bool)
    if pieces is None:
        graph = scipy.sparse.coo_matrix(
            (np.ones(F.size, np.int8), (F.reshape(-1), np.roll(F, 1, axis=1).reshape(-1))), shape=(n, n)
        )
        _, piece = connected_components(graph, directed=False)
        face_piece = piece[F[:, 0]]
    else:
        piece, face_piece = pieces
    bone = ties.argmax(axis=1)  # the nearest bone (the first of tied ones)
    heads, tails = skeleton.heads[bone], skeleton.tails[bone]
    axis = tails - heads
    along = np.einsum("ij,ij->i", V - heads, axis)
    t = np.clip(along / np.maximum(np.einsum("ij,ij->i", axis, axis), 1e-300), 0.0, 1.0)
    target = heads + t[:, None] * axis
    # the faces and vertices of each piece, grouped once (a mesh may have thousands of pieces)
    ids = np.arange(max(int(piece.max()), int(face_piece.max())) + 2)
    face_order = np.argsort(face_piece, kind="stable")
    face_bounds = np.searchsorted(face_piece[face_order], ids)
    vertex_order = np.argsort(piece, kind="stable")
    vertex_bounds = np.searchsorted(piece[vertex_order], ids)
    for p in np.flatnonzero(np.diff(face_bounds) >= VISIBILITY_MIN_FACES):
        faces = np.ascontiguousarray(F[face_order[face_bounds[p]:face_bounds[p + 1]]])
        vertices = vertex_order[vertex_bounds[p]:vertex_bounds[p + 1]]
        ray = target[vertices] - V[vertices]
        start = V[vertices] + 1e-5 * ray  # off the vertex's own faces, as Blender
        length = np.linalg.norm(ray, axis=1) * (1.0 - 2e-5)
        direction = ray / np.maximum(length, 1e-300)[:, None]
        tree = igl.AABB()
        tree.init(V, faces)
        hidden[vertices] = _meets_a_facing_face(tree, V, faces, start, direction, length)
    return hidden


def _meets_a_facing_face(tree, V, faces, start, direction, length) -> np.ndarray:
    """(k,) bool: whether each ray (unit `direction`) meets, before `length`, a face whose normal is against
    it (Blender's `bvh_callback`: dot(n, ray) < -1e-5); faces the ray leaves through do not stop it.

    The first hit of every ray is found, and rays whose hit does not count go on from just past it."""
    unit = np.cross(V[faces[:, 1]] - V[faces[:, 0]], V[faces[:, 2]] - V[faces[:, 0]])
    unit /= np.maximum(np.linalg.norm(unit, axis=1), 1e-300)[:, None]
    met = np.zeros(len(start), bool)
    active = np.arange(len(start))
    origin = np.array(start, np.float64)
    remaining = np.array(length, np.float64)
    nudge = 1e-7 * max(float(np.ptp(V, axis=0).max()), 1e-300)
    for _ in range(_MAX_CROSSINGS):
        if not active.size:
            break
        hit, distance, _ = tree.intersect_ray_first(
            V, faces, np.ascontiguousarray(origin[active]), np.ascontiguousarray(direction[active]),
            float(remaining[active].max()) + 1.0,
        )
        within = (hit >= 0) & (distance < remaining[active])
        against = np.zeros(len(active), bool)
        against[within] = np.einsum("ij,ij->i", unit[hit[within]], direction[active[within]]) < -1e-5
        met[active[against]] = True
        onward = within & ~against
        step = distance[onward] + nudge
        moved = active[onward]
        origin[moved] += step[:, None] * direction[moved]
        remaining[moved] -= step
        active = moved
    return met


def cut_small_weights(weights) -> np.ndarray:
    """Blender's cut (WEIGHT_CUT) of an (n,B) heat solution, rows normalised, in the input's float type;
    a row the cut would empty keeps its uncut positive part, and a row with nothing positive is returned
    as zeros."""
    W = np.asarray(weights)
    W = np.clip(W if np.issubdtype(W.dtype, np.floating) else W.astype(np.float64), 0.0, None)
    low, high = WEIGHT_CUT
    cut = np.where(W >= high, W, 0.0).astype(W.dtype)
    fading = (W > low) & (W < high)
    cut[fading] = (W[fading] - low) / (high - low) * high
    totals = cut.sum(axis=1, keepdims=True)
    empty = totals[:, 0] <= 0
    cut[empty] = W[empty]
    totals = cut.sum(axis=1, keepdims=True)
    return np.divide(cut, totals, out=np.zeros_like(cut), where=totals > 0)


def bone_heat_weights(
    vertices,
    faces,
    skeleton: Skeleton,
    *,
    part_ids=None,
    heat_scale: float = HEAT_SCALE,
    visibility: bool = True,
    weld=None,
    return_info=False,
):
    """(n,B) float32 bone heat weights of every vertex, rows >= 0 summing to 1 (see the module's notes).

    Parameters
    ----------
    vertices : (n,3) float; faces : (m,3) int. Any scale: the heat is scale-free.
    skeleton : Skeleton in the frame of the vertices.
    part_ids : (n,) int, optional
        Vertices of different parts are never welded together.
    heat_scale : float
        The constant of H = heat_scale / d^2: larger is closer to the nearest bone, smaller smoother.
    visibility : bool
        A vertex whose own piece hides its nearest bone gets no heat source (its weight diffuses from
        its neighbours): `_hidden_from_nearest_bone`.
    weld : tuple, optional
        What `weld_for_heat(vertices, faces, part_ids=part_ids)` returned for these same arguments, to
        reuse a weld already made (`skin_weights` gives the same weld to Rigid Parts); by default the
        mesh is welded here.
    return_info : bool
        Also return {"weld_fraction", "welded_vertices", "welded_faces", "loose_vertices",
        "hidden_vertices"}.
    """
    V, F = validate_mesh(vertices, faces, name="mesh")
    if not isinstance(skeleton, Skeleton):
        raise ValueError(f"skeleton must be a cagenet_engine.Skeleton, got {type(skeleton).__name__}")
    if not np.isfinite(heat_scale) or heat_scale <= 0:
        raise ValueError(f"heat_scale must be a positive number, got {heat_scale!r}")
    n = len(V)
    extent = float(np.ptp(V, axis=0).max()) if n > 1 else 1.0
    if weld is None:
        weld = weld_for_heat(V, F, part_ids=part_ids)
    representative, welded, fraction = _checked_weld(weld, n)
    used = np.unique(welded)  # welded vertices in at least one face
    local = np.full(n, -1, np.int64)
    local[used] = np.arange(len(used))
    # a welded vertex sits at the mean of the vertices it absorbed (a jittered soup's copies average out)
    counts = np.bincount(representative, minlength=n).astype(np.float64)
    means = np.stack([np.bincount(representative, V[:, k], minlength=n) for k in range(3)], axis=1)
    Vu = means[used] / counts[used, None]
    Fu = _orient(Vu, local[welded], skeleton)

    n_bones = skeleton.n_bones
    weights_used = np.zeros((len(used), n_bones), np.float32)
    hidden_count = 0
    if len(used):
        import igl

        stiffness = -igl.cotmatrix(Vu, Fu).tocsr()
        stiffness.data = np.nan_to_num(stiffness.data, nan=0.0, posinf=0.0, neginf=0.0)
        mass = np.nan_to_num(igl.massmatrix(Vu, Fu, igl.MASSMATRIX_TYPE_VORONOI).diagonal(), nan=0.0)
        mass = np.clip(mass, 0.0, None)
        nearest, ties = _nearest_bones(Vu, _vertex_normals(Vu, Fu), skeleton)
        heat = mass * heat_scale / np.maximum(nearest, _DISTANCE_FLOOR * extent) ** 2
        # on soups welded again from drifted copies too (validation's jittered soups 0.591 -> 0.587 once
        # only faces against the ray count; with both sides counted it had cost there), with their pieces
        # taken apart where the copies' joins fused them (0.5875 -> 0.5823)
        pieces = _soup_pieces(Fu, len(Vu)) if fraction > WELD_FRACTION else None
        hidden = np.zeros(len(Vu), bool)
        if visibility:
            hidden = _hidden_from_nearest_bone(Vu, Fu, skeleton, ties, pieces)
        heat[hidden] = 0.0  # no heat source where the piece itself stands between vertex and bone
        ridge = 1e-12 * max(float(heat.mean()), 1e-300)  # keeps rows of area-less vertices solvable
        solve = scipy.sparse.linalg.splu((stiffness + scipy.sparse.diags(heat + ridge)).tocsc()).solve
        share = heat / ties.sum(axis=1)  # the right-hand side M H p, p shared between tied bones
        raw = np.empty((len(used), n_bones), np.float32)
        for start in range(0, n_bones, _BONE_BLOCK):  # (n, B) float64 only a block of bones at a time
            block = slice(start, start + _BONE_BLOCK)
            raw[:, block] = np.clip(solve(share[:, None] * ties[:, block]), 0.0, None)
        weights_used = cut_small_weights(raw).astype(np.float32)
        del raw
        dead = weights_used.sum(axis=1) <= 0
        weights_used[dead] = ties[dead] / ties[dead].sum(axis=1, keepdims=True)
        hidden_count = int(hidden.sum())

    weights = np.empty((n, n_bones), np.float32)
    rep_local = local[representative]
    in_face = rep_local >= 0
    weights[in_face] = weights_used[rep_local[in_face]]
    loose = np.flatnonzero(~in_face)
    if loose.size:
        # a zero normal scales every distance alike: the nearest bone by the Euclidean distance
        _, ties = _nearest_bones(V[loose], np.zeros((loose.size, 3)), skeleton)
        weights[loose] = ties / ties.sum(axis=1, keepdims=True)
    if not return_info:
        return weights
    info = {
        "weld_fraction": float(fraction),
        "welded_vertices": int(len(np.unique(representative))),
        "welded_faces": int(len(welded)),
        "loose_vertices": int(loose.size),
        "hidden_vertices": hidden_count,
    }
    return weights, info
