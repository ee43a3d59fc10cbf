"""Mean value coordinates: identities, degenerate cases, continuity, the two implementations, validation."""

import numpy as np
import pytest

from cagenet_engine import mvc
from cagenet_engine.mvc import CageBinding, mean_value_coordinates

BACKENDS = ["numpy"] + (["numba"] if mvc.numba is not None else [])
needs_numba = pytest.mark.skipif(mvc.numba is None, reason="numba is not installed")


# ---------------------------------------------------------------------------------------------------
# Cages built here: closed, welded, outward


def cube_cage(size=2.0):
    """Axis-aligned cube [-size/2, size/2]^3, 8 vertices, 12 outward triangles."""
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
    faces = np.array(
        [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
         [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]],
    )
    return corners * size / 2, faces


def icosphere(level=2):
    """Unit icosphere by midpoint subdivision: 20 * 4^level outward faces."""
    t = (1.0 + 5**0.5) / 2.0
    V = [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
         [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]]
    F = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
         [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9],
         [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]]
    V = [np.array(v, dtype=float) / np.linalg.norm(v) for v in V]
    for _ in range(level):

        def middle(a, b, midpoint={}):  # noqa: B006 - one cache per subdivision level, made here
            key = (min(a, b), max(a, b))
            if key not in midpoint:
                m = V[a] + V[b]
                V.append(m / np.linalg.norm(m))
                midpoint[key] = len(V) - 1
            return midpoint[key]

        F = [
            face
            for a, b, c in F
            for face in ([a, middle(a, b), middle(c, a)], [b, middle(b, c), middle(a, b)],
                         [c, middle(c, a), middle(b, c)],
                         [middle(a, b), middle(b, c), middle(c, a)])
        ]
    return np.array(V), np.array(F)


def voxel_cage(cells):
    """Closed outward surface of a union of unit voxels (integer (i, j, k) cells), quads split in two.

    Non-convex for an L shape, and full of coplanar faces (every flat side is several triangles).
    """
    cells = {tuple(c) for c in cells}
    index, faces = {}, []

    def vertex(p):
        return index.setdefault(p, len(index))

    for cell in cells:
        for axis in range(3):
            for side in (0, 1):
                neighbour = list(cell)
                neighbour[axis] += 1 if side else -1
                if tuple(neighbour) in cells:
                    continue
                u, v = (axis + 1) % 3, (axis + 2) % 3
                quad = []
                for du, dv in ((0, 0), (1, 0), (1, 1), (0, 1)):
                    p = list(cell)
                    p[axis] += side
                    p[u] += du
                    p[v] += dv
                    quad.append(vertex(tuple(p)))
                if not side:  # (u, v, axis) is right-handed: counter-clockwise seen from +axis
                    quad = quad[::-1]
                faces += [[quad[0], quad[1], quad[2]], [quad[0], quad[2], quad[3]]]
    V = np.zeros((len(index), 3))
    for p, i in index.items():
        V[i] = p
    return V, np.array(faces)


L_CELLS = [(0, 0, 0), (1, 0, 0), (0, 1, 0)]


def inside_voxels(points, cells, margin=0.05):
    cell = np.floor(points).astype(int)
    frac = points - cell
    occupied = np.array([tuple(c) in set(map(tuple, cells)) for c in cell])
    return occupied & (frac > margin).all(axis=1) & (frac < 1 - margin).all(axis=1)


CAGES = {"cube": cube_cage, "icosphere": icosphere, "L": lambda: voxel_cage(L_CELLS)}


def random_points(cage_name, rng, n=60):
    """(inside (n,3), outside (m,3)) points for a named cage."""
    V, _ = CAGES[cage_name]()
    lo, hi = V.min(axis=0), V.max(axis=0)
    points = rng.uniform(lo - 0.5 * (hi - lo), hi + 0.5 * (hi - lo), size=(40 * n, 3))
    if cage_name == "cube":
        inside = (np.abs(points) < 0.95).all(axis=1)
        outside = (np.abs(points) > 1.05).any(axis=1)
    elif cage_name == "icosphere":
        radius = np.linalg.norm(points, axis=1)
        inside, outside = radius < 0.9, radius > 1.05
    else:
        inside = inside_voxels(points, L_CELLS)
        box = points - np.clip(points, lo, hi)
        outside = np.linalg.norm(box, axis=1) > 0.05
    return points[inside][:n], points[outside][:n]


def test_test_cages_are_closed_and_outward():
    for make in CAGES.values():
        V, F = make()
        mvc._require_closed_oriented(F)
        # divergence theorem: positive volume means outward
        volume = np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum() / 6
        assert volume > 0


# ---------------------------------------------------------------------------------------------------
# Identities


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("cage_name", list(CAGES))
def test_partition_of_unity_and_linear_precision(cage_name, backend):
    V, F = CAGES[cage_name]()
    inside, outside = random_points(cage_name, np.random.default_rng(1))
    for points in (inside, outside):
        C = mean_value_coordinates(points, V, F, backend=backend)
        assert C.shape == (len(points), len(V)) and C.dtype == np.float64
        np.testing.assert_allclose(C.sum(axis=1), 1.0, rtol=0, atol=1e-12)
        scale = np.abs(points).max()
        assert np.abs(C @ V - points).max() <= 1e-8 * scale


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("scale", [1e-4, 1e5])
def test_rows_do_not_depend_on_scale_or_offset(scale, backend):
    V, F = voxel_cage(L_CELLS)
    inside, outside = random_points("L", np.random.default_rng(15), n=20)
    on_edge = np.array([[1.0, 0.5, 1.0], [0.5, 1.0, 0.0], [2.0, 0.0, 0.0]])  # edge, edge, vertex
    points = np.concatenate([inside, outside, on_edge])
    offset = np.array([3.0, -7.0, 11.0])
    expected = mean_value_coordinates(points, V, F, backend=backend)
    scaled = mean_value_coordinates(points * scale + offset * scale, V * scale + offset * scale, F,
                                    backend=backend)
    np.testing.assert_allclose(scaled, expected, rtol=0, atol=1e-9)


@pytest.mark.parametrize("backend", BACKENDS)
def test_coordinates_are_positive_inside_a_convex_cage(backend):
    V, F = icosphere()
    inside, _ = random_points("icosphere", np.random.default_rng(2))
    C = mean_value_coordinates(inside, V, F, backend=backend)
    assert C.min() > 0.0


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("cage_name", list(CAGES))
def test_interpolation_at_cage_vertices(cage_name, backend):
    V, F = CAGES[cage_name]()
    C = mean_value_coordinates(V, V, F, backend=backend)
    np.testing.assert_array_equal(C, np.eye(len(V)))
    # within the snap distance too
    nudged = V + 1e-12 * np.random.default_rng(3).normal(size=V.shape)
    np.testing.assert_array_equal(mean_value_coordinates(nudged, V, F, backend=backend), np.eye(len(V)))


# ---------------------------------------------------------------------------------------------------
# Degenerate cases and continuity


def barycentric_row(V, face, point, n_vertices):
    a, b, c = V[face]
    areas = [np.linalg.norm(np.cross(b - point, c - point)), np.linalg.norm(np.cross(c - point, a - point)),
             np.linalg.norm(np.cross(a - point, b - point))]
    row = np.zeros(n_vertices)
    row[face] += np.array(areas) / sum(areas)
    return row


def face_normal(V, face):
    n = np.cross(V[face[1]] - V[face[0]], V[face[2]] - V[face[0]])
    return n / np.linalg.norm(n)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("cage_name", ["icosphere", "L"])
def test_points_on_faces_get_barycentric_coordinates(cage_name, backend):
    V, F = CAGES[cage_name]()
    rng = np.random.default_rng(4)
    chosen = rng.choice(len(F), size=12, replace=False)
    weights = rng.dirichlet(np.ones(3), size=len(chosen))
    points = np.einsum("fi,fik->fk", weights, V[F[chosen]])
    C = mean_value_coordinates(points, V, F, backend=backend)
    expected = np.array([barycentric_row(V, F[j], p, len(V)) for j, p in zip(chosen, points, strict=True)])
    np.testing.assert_allclose(C, expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("cage_name", ["cube", "icosphere", "L"])
def test_points_on_edges_interpolate_their_end_points_linearly(cage_name, backend):
    V, F = CAGES[cage_name]()
    edges = np.unique(np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1), axis=0)
    rng = np.random.default_rng(5)
    chosen = edges[rng.choice(len(edges), size=min(12, len(edges)), replace=False)]
    t = rng.uniform(0.05, 0.95, size=len(chosen))
    points = (1 - t)[:, None] * V[chosen[:, 0]] + t[:, None] * V[chosen[:, 1]]
    C = mean_value_coordinates(points, V, F, backend=backend)
    expected = np.zeros_like(C)
    expected[np.arange(len(t)), chosen[:, 0]] = 1 - t
    expected[np.arange(len(t)), chosen[:, 1]] = t
    np.testing.assert_allclose(C, expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("cage_name", ["icosphere", "L"])
def test_continuity_across_faces(cage_name, backend):
    """Points approaching a face from inside and outside converge to the on-face (barycentric) row."""
    V, F = CAGES[cage_name]()
    rng = np.random.default_rng(6)
    for j in rng.choice(len(F), size=4, replace=False):
        on_face = rng.dirichlet(np.ones(3)) @ V[F[j]]
        normal = face_normal(V, F[j])
        target = barycentric_row(V, F[j], on_face, len(V))
        previous = np.inf
        for delta in (1e-2, 1e-4, 1e-6, 1e-8, 1e-10, 1e-13):
            rows = mean_value_coordinates(
                np.array([on_face - delta * normal, on_face + delta * normal]), V, F, backend=backend
            )
            error = np.abs(rows - target).max()
            assert error <= 50 * delta + 1e-11, (j, delta, error)
            assert error <= previous + 1e-12
            previous = error


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("cage_name", ["cube", "icosphere", "L"])
def test_continuity_across_edges(cage_name, backend):
    """From any direction around an edge, rows converge to the linear interpolation on the edge."""
    V, F = CAGES[cage_name]()
    rng = np.random.default_rng(7)
    for j in rng.choice(len(F), size=4, replace=False):
        a, b = F[j, 0], F[j, 1]
        t = rng.uniform(0.2, 0.8)
        on_edge = (1 - t) * V[a] + t * V[b]
        target = np.zeros(len(V))
        target[a], target[b] = 1 - t, t
        direction = rng.normal(size=(6, 3))
        direction -= np.outer(direction @ (V[b] - V[a]), V[b] - V[a]) / np.sum((V[b] - V[a]) ** 2)
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        for delta in (1e-3, 1e-6, 1e-9, 1e-12):
            rows = mean_value_coordinates(on_edge + delta * direction, V, F, backend=backend)
            assert np.abs(rows - target).max() <= 100 * delta + 1e-10, (j, delta)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("cage_name", ["cube", "icosphere", "L"])
def test_continuity_at_vertices(cage_name, backend):
    """From any direction, rows converge to the vertex's indicator."""
    V, F = CAGES[cage_name]()
    rng = np.random.default_rng(14)
    direction = rng.normal(size=(8, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    for v in rng.choice(len(V), size=3, replace=False):
        for delta in (1e-3, 1e-6, 1e-9):
            rows = mean_value_coordinates(V[v] + delta * direction, V, F, backend=backend)
            indicator = np.zeros(len(V))
            indicator[v] = 1.0
            assert np.abs(rows - indicator).max() <= 100 * delta, (v, delta)


@pytest.mark.parametrize("backend", BACKENDS)
def test_points_coplanar_with_a_face_but_outside_it(backend):
    """The L cage's inner corner: planes of the notch faces run through the interior and the outside."""
    V, F = voxel_cage(L_CELLS)
    rng = np.random.default_rng(8)
    # inside the L, in the planes x = 1 and y = 1 of the notch walls (but not on the walls)
    inside = np.column_stack([np.full(6, 1.0), rng.uniform(0.1, 0.9, 6), rng.uniform(0.1, 0.9, 6)])
    inside = np.concatenate([inside, inside[:, [1, 0, 2]]])
    # outside, beyond the cage in the plane z = 1 of the top faces and in the notch walls' planes
    outside = np.column_stack([rng.uniform(2.5, 3.0, 6), rng.uniform(0.1, 1.9, 6), np.ones(6)])
    outside = np.concatenate([outside, [[1.0, 1.5, 0.5], [1.5, 1.0, 0.5], [1.0, 3.0, 0.5]]])
    for points in (inside, outside):
        C = mean_value_coordinates(points, V, F, backend=backend)
        np.testing.assert_allclose(C.sum(axis=1), 1.0, rtol=0, atol=1e-12)
        assert np.abs(C @ V - points).max() <= 1e-9
        # a coplanar face contributes nothing in the limit: rows just off the plane agree
        for delta in (1e-5, 1e-8):
            for offset in ([delta, delta, 0.0], [delta, -delta, delta]):
                shifted = mean_value_coordinates(points + offset, V, F, backend=backend)
                assert np.abs(shifted - C).max() <= 100 * delta


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_cage_vertex_in_no_face_gets_no_weight(backend):
    V = np.vstack([CUBE_V, [[0.25, 0.25, 0.25]]])
    points = np.array([[0.25, 0.25, 0.25], [0.1, -0.3, 0.2]])
    C = mean_value_coordinates(points, V, CUBE_F, backend=backend)
    np.testing.assert_array_equal(C[:, 8], 0.0)
    np.testing.assert_allclose(C[:, :8], mean_value_coordinates(points, CUBE_V, CUBE_F), rtol=0, atol=1e-14)


# ---------------------------------------------------------------------------------------------------
# The two implementations and an independent literal JSW evaluation


def jsw_literal(x, V, F):
    """Ju-Schaefer-Warren 2005's pseudocode, scalar and literal (c_i, s_i = sign(det) sqrt(1 - c_i^2))."""
    weights = np.zeros(len(V))
    d = np.linalg.norm(V - x, axis=1)
    u = (V - x) / d[:, None]
    for face in F:
        uu, dd = u[face], d[face]
        length = [np.linalg.norm(uu[(i + 1) % 3] - uu[(i + 2) % 3]) for i in range(3)]
        theta = [2 * np.arcsin(li / 2) for li in length]
        h = sum(theta) / 2
        sign = np.sign(np.linalg.det(uu))
        c = [2 * np.sin(h) * np.sin(h - theta[i]) / (np.sin(theta[(i + 1) % 3]) * np.sin(theta[(i + 2) % 3]))
             - 1 for i in range(3)]
        s = [sign * np.sqrt(max(0.0, 1 - ci**2)) for ci in c]
        for i in range(3):
            i1, i2 = (i + 1) % 3, (i + 2) % 3
            weights[face[i]] += (theta[i] - c[i1] * theta[i2] - c[i2] * theta[i1]) / (
                dd[i] * np.sin(theta[i1]) * s[i2]
            )
    return weights / weights.sum()


@pytest.mark.parametrize("backend", BACKENDS)
def test_agrees_with_the_literal_jsw_formula_at_generic_points(backend):
    V, F = icosphere(1)
    inside, outside = random_points("icosphere", np.random.default_rng(9), n=5)
    points = np.concatenate([inside, outside])
    C = mean_value_coordinates(points, V, F, backend=backend)
    expected = np.array([jsw_literal(p, V, F) for p in points])
    np.testing.assert_allclose(C, expected, rtol=0, atol=1e-9)


@needs_numba
@pytest.mark.parametrize("cage_name", list(CAGES))
def test_numba_kernel_matches_the_numpy_reference(cage_name):
    V, F = CAGES[cage_name]()
    inside, outside = random_points(cage_name, np.random.default_rng(10), n=100)
    # The kernel and the reference sum the same terms in another order, and whether the compiler fuses
    # multiply-adds depends on the processor, so they agree to rounding, not bit for bit. The error is
    # measured relative to each row's scale (the sum of its absolute coordinates: a mapped value is bounded
    # by it times the largest cage value). Inside, rows are convex combinations and agree to ~1e-15;
    # outside, rows with negative coordinates cancel and agree to ~1e-11 (seen up to 3.6e-11). Both bounds
    # are far below what the float32 weights the pipeline returns can resolve (6e-8).
    for points, tolerance in ((inside, 1e-12), (outside, 1e-8)):
        fast = mean_value_coordinates(points, V, F, backend="numba")
        reference = mean_value_coordinates(points, V, F, backend="numpy")
        row_scale = np.abs(reference).sum(axis=1)
        relative = np.abs(fast - reference).max(axis=1) / row_scale
        assert relative.max() <= tolerance, (cage_name, float(relative.max()))


def test_arc_ratio_polynomial_matches_numpy_arcsine():
    z = np.linspace(0.0, 0.5, 20001)
    h = np.polynomial.polynomial.polyval(4 * z - 1, mvc._ARC_RATIO_COEFFICIENTS)
    with np.errstate(invalid="ignore", divide="ignore"):
        reference = np.where(z > 0, np.arcsin(np.sqrt(z)) / np.sqrt(z * (1 - z)), 1.0)
    np.testing.assert_allclose(h, reference, rtol=4e-15, atol=0)


# ---------------------------------------------------------------------------------------------------
# CageBinding: chunked mapping, dense rows, sparse form


@pytest.fixture
def l_binding():
    V, F = voxel_cage(L_CELLS)
    inside, outside = random_points("L", np.random.default_rng(11), n=150)
    mesh = np.concatenate([inside, outside[:20]])
    return CageBinding(mesh, V, F), V


def test_to_mesh_equals_matrix_times_values_and_reproduces_positions(l_binding, monkeypatch):
    binding, V = l_binding
    values = np.random.default_rng(12).normal(size=(len(V), 5))
    full = binding.matrix()
    np.testing.assert_allclose(binding.to_mesh(values), full @ values, rtol=0, atol=1e-12)
    np.testing.assert_allclose(binding.to_mesh(values[:, 0]), full @ values[:, 0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(binding.to_mesh(V), binding.mesh_vertices, rtol=0, atol=1e-12)
    # many small chunks give the same numbers as one
    monkeypatch.setattr(mvc, "CHUNK_BYTES", 8 * len(V) * 16)
    assert binding._chunk_size() == 16
    np.testing.assert_array_equal(binding.to_mesh(values), full @ values)


def test_matrix_of_a_vertex_subset(l_binding):
    binding, _ = l_binding
    full = binding.matrix()
    rows = np.array([5, 0, 17, 5, -1])
    np.testing.assert_array_equal(binding.matrix(rows), full[rows])
    mask = np.zeros(binding.n_vertices, dtype=bool)
    mask[[3, 9]] = True
    np.testing.assert_array_equal(binding.matrix(mask), full[[3, 9]])


@pytest.mark.parametrize("tol", [0.0, 1e-3, 1e-2])
@pytest.mark.parametrize("cage_name", ["L", "icosphere"])
def test_sparse_error_bound_is_honest(cage_name, tol):
    V, F = CAGES[cage_name]()
    inside, outside = random_points(cage_name, np.random.default_rng(11), n=100)
    binding = CageBinding(np.concatenate([inside, outside[:10]]), V, F)
    full = binding.matrix()
    S, reported = binding.sparse(tol)
    assert S.shape == full.shape
    np.testing.assert_allclose(np.asarray(S.sum(axis=1)).ravel(), 1.0, rtol=0, atol=1e-12)
    dense = S.toarray()
    if tol > 0:  # exactly the entries with |C_ij| >= tol are kept
        np.testing.assert_array_equal(dense != 0, np.abs(full) >= tol)
    # the bound is attained by the sign pattern of the worst row; random values stay below it
    measured = np.abs(dense - full).sum(axis=1).max()
    assert measured <= reported + 1e-15
    rng = np.random.default_rng(13)
    for values in (rng.uniform(-1, 1, size=(len(V), 8)), np.sign(dense - full).T):
        assert np.abs(S @ values - full @ values).max() <= reported + 1e-12
    radius = np.linalg.norm(V - V.mean(axis=0), axis=1).max()
    assert np.abs(S @ V - binding.mesh_vertices).max() <= reported * radius + 1e-12
    if tol == 0.0:
        assert reported <= 1e-13  # rounding of the row rescaling only
    if tol >= 1e-2 and cage_name == "icosphere":  # 162 cage vertices: most weights are small
        assert S.nnz < full.size / 2


# ---------------------------------------------------------------------------------------------------
# Validation


CUBE_V, CUBE_F = cube_cage()


@pytest.mark.parametrize(
    "points, cage_vertices, cage_faces, message",
    [
        (np.zeros((2, 2)), CUBE_V, CUBE_F, r"mesh_vertices must have shape \(n, 3\)"),
        (np.zeros((0, 3)), CUBE_V, CUBE_F, "mesh_vertices is empty"),
        (np.array([[0.0, np.nan, 0.0]]), CUBE_V, CUBE_F, "NaN or infinite"),
        (np.array([["a", "b", "c"]]), CUBE_V, CUBE_F, "real numbers"),
        (np.zeros((1, 3)), CUBE_V[:, :2], CUBE_F, r"cage_vertices must have shape \(n, 3\)"),
        (np.zeros((1, 3)), np.where(np.eye(8, 3, dtype=bool), np.inf, CUBE_V), CUBE_F, "cage_vertices has"),
        (np.zeros((1, 3)), CUBE_V, CUBE_F[:, :2], r"cage_faces must have shape \(f, 3\)"),
        (np.zeros((1, 3)), CUBE_V, CUBE_F + 1, r"index range \[1, 8\] is outside \[0, 7\]"),
        (np.zeros((1, 3)), CUBE_V, CUBE_F - 1, r"index range \[-1, 6\]"),
        (np.zeros((1, 3)), CUBE_V, CUBE_F + 0.5, "integer vertex indices"),
        (np.zeros((1, 3)), CUBE_V, CUBE_F[:3], "at least 4"),
        (np.zeros((1, 3)), CUBE_V, CUBE_F[:-1], "not a closed, consistently oriented"),
        (np.zeros((1, 3)), CUBE_V, np.vstack([CUBE_F[:-1], CUBE_F[-1, ::-1]]), "orientation-flipped"),
        (np.zeros((1, 3)), CUBE_V, np.vstack([CUBE_F, [[0, 0, 1]]]), "repeat a vertex index"),
        (np.zeros((1, 3)), np.zeros((8, 3)), CUBE_F, "no extent"),
    ],
)
def test_bad_input_is_refused_with_a_message(points, cage_vertices, cage_faces, message):
    with pytest.raises(ValueError, match=message):
        CageBinding(points, cage_vertices, cage_faces)


def test_float_faces_holding_integers_are_accepted():
    points = np.array([[0.1, 0.2, 0.3]])
    C = mean_value_coordinates(points, CUBE_V, CUBE_F.astype(float))
    np.testing.assert_array_equal(C, mean_value_coordinates(points, CUBE_V, CUBE_F))


def test_bad_arguments_of_the_binding_methods_are_refused(monkeypatch):
    binding = CageBinding(np.zeros((3, 3)), CUBE_V, CUBE_F)
    with pytest.raises(ValueError, match=r"cage_values must have shape \(8, k\)"):
        binding.to_mesh(np.zeros((7, 2)))
    with pytest.raises(ValueError, match="NaN or infinite"):
        binding.to_mesh(np.full(8, np.nan))
    with pytest.raises(ValueError, match="real numbers"):
        binding.to_mesh(np.full(8, 1j))
    with pytest.raises(ValueError, match="outside the 3 mesh vertices"):
        binding.matrix([0, 3])
    with pytest.raises(ValueError, match=r"mask must have shape \(3,\)"):
        binding.matrix(np.ones(4, dtype=bool))
    with pytest.raises(ValueError, match="1-D integer array"):
        binding.matrix([0.5])
    with pytest.raises(ValueError, match="tol must be a finite number >= 0"):
        binding.sparse(-1.0)
    with pytest.raises(ValueError, match="keep no positive weight"):
        binding.sparse(0.5)
    with pytest.raises(ValueError, match="backend must be"):
        CageBinding(np.zeros((1, 3)), CUBE_V, CUBE_F, backend="cuda")
    monkeypatch.setattr(mvc, "MAX_DENSE_BYTES", 100)
    with pytest.raises(ValueError, match="use to_mesh"):
        binding.matrix()


def test_backend_without_numba_falls_back_to_numpy(monkeypatch):
    monkeypatch.setattr(mvc, "numba", None)
    assert CageBinding(np.zeros((1, 3)), CUBE_V, CUBE_F).backend == "numpy"
    with pytest.raises(ValueError, match="numba is not installed"):
        CageBinding(np.zeros((1, 3)), CUBE_V, CUBE_F, backend="numba")


@needs_numba
def test_the_compiled_kernel_is_cached_for_the_next_process():
    """Compiling takes seconds on first use; every later process must load it from numba's cache."""
    import subprocess
    import sys

    mean_value_coordinates(np.zeros((1, 3)), CUBE_V, CUBE_F, backend="numba")  # compiled or loaded here
    code = (
        "import numpy as np\n"
        "from cagenet_engine import mvc\n"
        "V = np.array([[x, y, z] for x in (-1., 1.) for y in (-1., 1.) for z in (-1., 1.)])\n"
        f"F = np.array({CUBE_F.tolist()})\n"
        "mvc.mean_value_coordinates(np.zeros((1, 3)), V, F, backend='numba')\n"
        "print(len(mvc._rows_numba.stats.cache_hits), len(mvc._rows_numba.stats.cache_misses))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    hits, misses = map(int, out.stdout.split())
    assert (hits, misses) == (1, 0), out.stdout
