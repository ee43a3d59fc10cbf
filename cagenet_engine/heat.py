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

- the mesh is welded first (`cagenet_engine.weld.weld_for_heat`): vertices closer than WELD_FRACTION are
  one vertex (never across two parts); when that leaves most faces on their own (a soup whose copies of a
  vertex have drifted apart), faces are joined along matching edges, then copies up to SOUP_WELD_FRACTION
  apart, nearest first, never two corners of one face, and only where one of the two still lies on an
  open edge (validation's jittered soups 0.5806 to 0.5797, test's 0.2332 to 0.2316);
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
  (`soup_pieces`): validation's jittered soups 0.587 to 0.582, test's 0.244 to 0.234 (0.581 and 0.233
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

from .mesh import validate_mesh
from .skeleton import Skeleton
from .weld import WELD_FRACTION, checked_weld, soup_pieces, weld_for_heat

HEAT_SCALE = 4.0
# Bumped whenever the weights this module computes change, so that stored heat weights (training's
# `.heat.npy` beside each sample) are recomputed: 2 = with the visibility rule, 3 = soups welded
# along matching edges first, 4 = one-sided visibility, 5 = a re-welded soup's pieces taken apart, 6 = a
# soup's copies joined only where one of them still lies on an open edge.
HEAT_VERSION = 6
# Blender's cut of small weights (WEIGHT_LIMIT_END, WEIGHT_LIMIT_START): dropped below the first, faded in
# up to the second.
WEIGHT_CUT = (0.025, 0.05)
_DISTANCE_FLOOR = 1e-4  # of the mesh's longest side: a vertex on a bone gets a large but finite heat
_CHUNK = 4096  # vertices per block of the (n, B, 3) distance computation
_BONE_BLOCK = 16  # bones per block of the solve
# Pieces with fewer faces never hide a bone from their vertices (a soup's lone triangles, small bits).
VISIBILITY_MIN_FACES = 8
# Faces a visibility ray may pass out through before it is taken as seeing its bone.
_MAX_CROSSINGS = 16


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
    representative, welded, fraction = checked_weld(weld, n)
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
        pieces = soup_pieces(Fu, len(Vu)) if fraction > WELD_FRACTION else None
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
