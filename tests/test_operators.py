"""CageOperators: identities of the cotangent operators, eigenpairs, gradients, cache, HKS invariance."""

import numpy as np
import pytest
import scipy.linalg
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from cagenet_engine.operators import (
    HKS_TIMES,
    CageOperators,
    generalised_eigenpairs,
    heat_kernel_signature,
)


def perturbed_sphere(n_vertices, seed, bumpiness=0.15):
    """(c,3) float64, (f,3) int64: a closed star-shaped genus-0 surface with outward faces."""
    rng = np.random.default_rng(seed)
    directions = rng.normal(size=(n_vertices, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    faces = ConvexHull(directions).simplices.astype(np.int64)
    normals = np.cross(directions[faces[:, 1]] - directions[faces[:, 0]],
                       directions[faces[:, 2]] - directions[faces[:, 0]])
    inward = np.einsum("fd,fd->f", normals, directions[faces].mean(axis=1)) < 0
    faces[inward] = faces[inward][:, ::-1]
    radius = 1.0 + bumpiness * rng.random((n_vertices, 1))
    return directions * radius * np.array([1.3, 1.0, 0.8]), faces


def surface_area(vertices, faces):
    corners = vertices[faces]
    cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    return 0.5 * np.linalg.norm(cross, axis=1).sum()


@pytest.fixture(scope="module")
def cage():
    return perturbed_sphere(600, seed=1)


@pytest.fixture(scope="module")
def operators(cage):
    return CageOperators.compute(*cage, k=32)


def test_laplacian_is_symmetric_psd_with_constant_kernel(operators):
    laplacian = operators.laplacian
    assert abs(laplacian @ np.ones(operators.n_vertices)).max() < 1e-12
    assert abs(laplacian - laplacian.T).max() < 1e-14
    assert np.linalg.eigvalsh(laplacian.toarray()).min() > -1e-10


def test_mass_is_positive_and_sums_to_the_normalised_area(cage, operators):
    vertices, faces = cage
    assert np.all(operators.mass > 0)
    unit = operators.normalise(vertices)
    assert np.linalg.norm(unit, axis=1).max() == pytest.approx(1.0, abs=1e-12)
    assert operators.mass.sum() == pytest.approx(surface_area(unit, faces), rel=1e-12)


def test_eigenpairs_are_m_orthonormal_ascending_from_zero(operators):
    evecs, evals, mass = operators.evecs, operators.evals, operators.mass
    assert evecs.shape == (operators.n_vertices, 32) and evals.shape == (32,)
    assert abs(evecs.T @ (mass[:, None] * evecs) - np.eye(32)).max() < 1e-10
    assert abs(evals[0]) < 1e-10 and np.all(np.diff(evals) >= -1e-12) and evals[1] > 1e-3
    residual = operators.laplacian @ evecs - mass[:, None] * evecs * evals
    assert abs(residual).max() < 1e-8


def test_sparse_eigensolver_matches_the_dense_one(cage):
    from cagenet_engine.operators import cotangent_laplacian_and_mass

    laplacian, mass = cotangent_laplacian_and_mass(*cage)
    sparse_evals, sparse_evecs = generalised_eigenpairs(laplacian, mass, 20)  # c=600 > 400: eigsh
    dense_evals = np.linalg.eigvalsh(
        (laplacian.toarray() / np.sqrt(mass)[:, None]) / np.sqrt(mass)[None, :]
    )[:20]
    np.testing.assert_allclose(sparse_evals, np.clip(dense_evals, 0, None), rtol=1e-8, atol=1e-10)
    assert abs(sparse_evecs.T @ (mass[:, None] * sparse_evecs) - np.eye(20)).max() < 1e-10


def test_small_cage_gets_all_its_eigenpairs_densely():
    vertices, faces = perturbed_sphere(40, seed=2)
    operators = CageOperators.compute(vertices, faces, k=128)
    assert operators.k == 40 and operators.evecs.shape == (40, 40)
    assert abs(operators.evecs.T @ (operators.mass[:, None] * operators.evecs) - np.eye(40)).max() < 1e-10


def test_frames_are_orthonormal_right_handed_with_outward_normals(cage, operators):
    frames = operators.frames
    gram = np.einsum("cad,cbd->cab", frames, frames)
    assert abs(gram - np.eye(3)).max() < 1e-12
    assert np.allclose(np.linalg.det(frames), 1.0)
    outward = np.einsum("cd,cd->c", frames[:, 2], operators.normalise(cage[0]))
    assert np.all(outward > 0)


def test_gradient_of_a_linear_function_is_its_tangent_projection(cage, operators):
    unit = operators.normalise(cage[0])
    direction = np.array([0.3, -1.2, 0.7])
    values = unit @ direction
    expected_x = operators.frames[:, 0] @ direction
    expected_y = operators.frames[:, 1] @ direction
    # one-ring least squares on a curved surface: exact up to the curvature of the ring
    assert np.median(abs(operators.grad_x @ values - expected_x)) < 0.05
    assert np.median(abs(operators.grad_y @ values - expected_y)) < 0.05
    assert abs(operators.grad_x @ np.ones(len(unit))).max() < 1e-10


def test_cache_hits_on_the_second_call_for_float64_and_float32(cage, tmp_path):
    vertices, faces = cage
    for dtype in (np.float64, np.float32):
        cast = vertices.astype(dtype)
        first = CageOperators.compute(cast, faces, k=16, cache_dir=tmp_path)
        second = CageOperators.compute(cast, faces.astype(np.int32), k=16, cache_dir=tmp_path)
        assert not first.cache_hit and second.cache_hit, dtype
        np.testing.assert_array_equal(first.evecs, second.evecs)
        np.testing.assert_array_equal(first.grad_y.toarray(), second.grad_y.toarray())
        assert first.scale == second.scale
    # the float32 cage given as float64 is the same cage: same entry
    assert CageOperators.compute(vertices.astype(np.float32).astype(np.float64), faces, k=16,
                                 cache_dir=tmp_path).cache_hit
    assert len(list(tmp_path.glob("*.npz"))) == 2
    # another k is another entry
    assert not CageOperators.compute(vertices, faces, k=8, cache_dir=tmp_path).cache_hit


def test_corrupt_cache_file_is_recomputed(cage, tmp_path):
    vertices, faces = cage
    CageOperators.compute(vertices, faces, k=8, cache_dir=tmp_path)
    (path,) = tmp_path.glob("*.npz")
    path.write_bytes(b"not an npz")
    again = CageOperators.compute(vertices, faces, k=8, cache_dir=tmp_path)
    assert not again.cache_hit and again.evecs.shape == (len(vertices), 8)
    assert CageOperators.compute(vertices, faces, k=8, cache_dir=tmp_path).cache_hit


def test_hks_is_invariant_to_rigid_motion_and_scale():
    vertices, faces = perturbed_sphere(500, seed=3)  # c > 400: the sparse eigensolver path
    rotation = Rotation.from_euler("xyz", [0.4, -1.1, 2.0]).as_matrix()
    moved = 3.7 * vertices @ rotation.T + np.array([5.0, -2.0, 0.5])
    hks = [
        heat_kernel_signature(ops.evals, ops.evecs)
        for ops in (CageOperators.compute(v, faces, k=64) for v in (vertices, moved))
    ]
    assert hks[0].shape == (500, 16)
    np.testing.assert_allclose(hks[0], hks[1], rtol=1e-6, atol=1e-9)


def test_hks_matches_its_definition_and_default_times():
    assert HKS_TIMES.shape == (16,) and HKS_TIMES[0] == pytest.approx(0.01) and HKS_TIMES[-1] == 1.0
    rng = np.random.default_rng(0)
    evals, evecs = np.sort(rng.random(5)) * 10, rng.normal(size=(7, 5))
    hks = heat_kernel_signature(evals, evecs, times=[0.5])
    expected = sum(np.exp(-evals[j] * 0.5) * evecs[:, j] ** 2 for j in range(5))
    np.testing.assert_allclose(hks[:, 0], expected, rtol=1e-12)
    with pytest.raises(ValueError, match="times"):
        heat_kernel_signature(evals, evecs, times=[0.0])
    with pytest.raises(ValueError, match="evals, evecs"):
        heat_kernel_signature(evals, evecs.T)


@pytest.mark.parametrize(
    "vertices, faces, message",
    [
        (np.zeros((10, 2)), np.zeros((3, 3), int), "vertices"),
        (np.full((10, 3), np.nan), np.zeros((3, 3), int), "NaN"),
        (np.random.default_rng(0).random((10, 3)), np.array([[0, 1, 10]]), "indices"),
        (np.random.default_rng(0).random((10, 3)), np.array([[0.0, 1.0, 2.0]]), "integer"),
        (np.random.default_rng(0).random((10, 3)), np.array([[0, 1, 2], [0, 2, 3]]), "unreferenced"),
    ],
)
def test_bad_cages_are_refused(vertices, faces, message):
    with pytest.raises(ValueError, match=message):
        CageOperators.compute(vertices, faces)


def test_bad_k_is_refused(cage):
    with pytest.raises(ValueError, match="k"):
        CageOperators.compute(*cage, k=0)


def test_eigensolver_retries_with_a_larger_shift_then_gives_up(cage, monkeypatch):
    import scipy.sparse.linalg

    from cagenet_engine.operators import cotangent_laplacian_and_mass

    laplacian, mass = cotangent_laplacian_and_mass(*cage)
    real_eigsh = scipy.sparse.linalg.eigsh
    shifts = []

    def failing_twice(*args, sigma, **options):
        shifts.append(sigma)
        if len(shifts) <= 2:
            raise RuntimeError("Factor is exactly singular")
        return real_eigsh(*args, sigma=sigma, **options)

    monkeypatch.setattr(scipy.sparse.linalg, "eigsh", failing_twice)
    evals, evecs = generalised_eigenpairs(laplacian, mass, 10)
    assert len(shifts) == 3 and shifts[1] == pytest.approx(10 * shifts[0]) and shifts[0] < 0
    assert abs(evals[0]) < 1e-10 and abs(evecs.T @ (mass[:, None] * evecs) - np.eye(10)).max() < 1e-10

    def always_failing(*args, **options):
        raise scipy.sparse.linalg.ArpackNoConvergence("no convergence", np.zeros(0), np.zeros((0, 0)))

    monkeypatch.setattr(scipy.sparse.linalg, "eigsh", always_failing)
    with pytest.raises(RuntimeError, match="eigsh failed 5 times.*degenerate"):
        generalised_eigenpairs(laplacian, mass, 10)


def test_zero_area_faces_are_skipped():
    vertices, faces = perturbed_sphere(60, seed=4)
    # a sliver: vertex 60 at the midpoint of an edge, in a face of zero area, plus a proper face using it
    a, b, c = faces[0]
    vertices = np.vstack([vertices, 0.5 * (vertices[a] + vertices[b])])
    with_sliver = np.vstack([faces, [[a, b, 60], [a, 60, c]]])
    operators = CageOperators.compute(vertices, with_sliver, k=16)
    assert np.all(np.isfinite(operators.laplacian.data)) and np.all(operators.mass > 0)
    assert abs(operators.laplacian @ np.ones(61)).max() < 1e-12


def test_a_soup_with_slivers_gets_the_indicators_of_its_largest_triangles():
    # 600 separate triangles, a third of them slivers (cot weights of 1e6 beside masses of 1e-11: shift-
    # invert Lanczos on the whole matrix factors it as exactly singular): with more components than k,
    # the k smallest eigenvalues are all 0, one indicator per triangle, the k triangles of largest area.
    rng = np.random.default_rng(0)
    corners = rng.uniform(-1, 1, (600, 1, 3)) + 0.02 * rng.normal(size=(600, 3, 3))
    sliver = rng.random(600) < 0.3
    noise = 1e-7 * rng.normal(size=(sliver.sum(), 3))
    corners[sliver, 2] = 0.5 * (corners[sliver, 0] + corners[sliver, 1]) + noise
    vertices, faces = corners.reshape(-1, 3), np.arange(1800).reshape(-1, 3)
    from cagenet_engine.operators import cotangent_laplacian_and_mass

    laplacian, mass = cotangent_laplacian_and_mass(vertices, faces)
    evals, evecs = generalised_eigenpairs(laplacian, mass, 16)
    assert evals.shape == (16,) and np.abs(evals).max() == 0.0
    assert abs(evecs.T @ (mass[:, None] * evecs) - np.eye(16)).max() < 1e-12
    np.testing.assert_allclose(laplacian @ evecs, 0.0, atol=1e-9)
    area = mass[faces].sum(axis=1)
    largest = set(np.argsort(-area)[:16])
    assert {int(np.flatnonzero(evecs[:, j])[0]) // 3 for j in range(16)} == largest


def test_separate_components_are_solved_apart_and_merged_like_the_whole():
    from cagenet_engine.operators import cotangent_laplacian_and_mass

    first, first_faces = perturbed_sphere(300, seed=1)
    second, second_faces = perturbed_sphere(250, seed=2)
    vertices = np.vstack([first, 0.5 * second + 3.0])  # a smaller second sphere: distinct spectra
    faces = np.vstack([first_faces, second_faces + len(first)])
    laplacian, mass = cotangent_laplacian_and_mass(vertices, faces)
    evals, evecs = generalised_eigenpairs(laplacian, mass, 20)
    dense = scipy.linalg.eigh(laplacian.toarray(), np.diag(mass), eigvals_only=True)[:20]
    np.testing.assert_allclose(evals, np.clip(dense, 0, None), atol=1e-7)
    assert abs(evecs.T @ (mass[:, None] * evecs) - np.eye(20)).max() < 1e-8
    residual = laplacian @ evecs - (mass[:, None] * evecs) * evals
    assert np.abs(residual).max() < 1e-6
    assert (evals[:2] < 1e-10).all() and evals[2] > 1e-3  # one zero per sphere
