"""Diffusion operators on the cage: mass, cotangent Laplacian, eigenpairs, tangent frames, gradients.

Everything DiffusionNet needs on one triangle mesh (the cage), computed once and cached on disk.
The cage is first normalised the DiffusionNet way: centred at the mean of its vertices and scaled so
the farthest vertex lies on the unit sphere (`unit_sphere_normalisation`). All operators describe the
normalised cage, so they (and the heat kernel signature) are invariant to translation, rotation and
uniform scale of the input; `center` and `scale` are stored to map points into that frame.

Conventions (Sharp et al. 2022, "DiffusionNet"):
- `laplacian` L is the cotangent Laplacian, positive semi-definite: L[i,j] = -(cot a + cot b) / 2 on
  edges, rows sum to zero.
- `mass` M is lumped (a third of the area of every incident triangle); it sums to the surface area.
- `evals`, `evecs` solve L phi = lambda M phi, smallest first, M-orthonormal (phi^T M phi = I).
- `grad_x`, `grad_y`: (c,c) sparse; (grad_x @ f)[i], (grad_y @ f)[i] are the components, in the
  tangent frame of vertex i, of the least-squares gradient of f fitted to the one-ring edges of i.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
import zipfile
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse
import scipy.sparse.csgraph
import scipy.sparse.linalg

# Bump when anything that changes the cached arrays changes.
CACHE_VERSION = 1
DEFAULT_K = 128
HKS_TIMES = np.logspace(-2.0, 0.0, 16)

# Shift-invert eigsh solves about sigma = -shift (L + shift M is positive definite); the shift grows
# tenfold on each failure, like the regularisation of DiffusionNet's reference.
_EIGSH_SHIFT = 1e-8
_EIGSH_MAX_RETRIES = 4
# Tikhonov term of the per-vertex gradient least squares (relative to the unit-sphere frame).
_GRADIENT_REGULARISATION = 1e-5


def unit_sphere_normalisation(vertices):
    """(c,3) float -> (center (3,) float64, scale float): the DiffusionNet frame of a point set.

    ``(vertices - center) / scale`` is centred at the vertex mean with the farthest vertex at distance 1.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    center = vertices.mean(axis=0)
    scale = float(np.linalg.norm(vertices - center, axis=1).max())
    if not scale > 0.0:
        raise ValueError("vertices: all points coincide; a cage needs a nonzero extent")
    return center, scale


def _validate_cage(vertices, faces):
    vertices = np.asarray(vertices)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or vertices.shape[0] < 4:
        raise ValueError(f"vertices: expected a (c,3) float array with c >= 4, got shape {vertices.shape}")
    if not np.issubdtype(vertices.dtype, np.floating) and not np.issubdtype(vertices.dtype, np.integer):
        raise ValueError(f"vertices: expected a float array, got dtype {vertices.dtype}")
    if not np.all(np.isfinite(vertices)):
        raise ValueError("vertices: contains NaN or inf; clean the cage before computing operators")
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.shape[0] == 0:
        raise ValueError(f"faces: expected a non-empty (f,3) int array, got shape {faces.shape}")
    if not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"faces: expected an integer array, got dtype {faces.dtype}")
    c = vertices.shape[0]
    if faces.min() < 0 or faces.max() >= c:
        raise ValueError(f"faces: indices must lie in [0, {c}), got range [{faces.min()}, {faces.max()}]")
    used = np.zeros(c, dtype=bool)
    used[faces.ravel()] = True
    if not used.all():
        raise ValueError(
            f"vertices: {int((~used).sum())} vertices belong to no face; remove unreferenced vertices first"
        )
    return vertices, faces


def cotangent_laplacian_and_mass(vertices, faces):
    """(c,3) float64, (f,3) int64 -> (L (c,c) csr float64 PSD cotangent Laplacian, mass (c,) float64).

    Faces of zero area are skipped. The lumped mass gives each vertex a third of its triangles' area.
    """
    corners = vertices[faces]  # (f, 3 corners, 3)
    cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    double_area = np.linalg.norm(cross, axis=1)
    keep = double_area > 1e-14 * max(double_area.max(), 1e-300)
    faces, corners, double_area = faces[keep], corners[keep], double_area[keep]
    c = vertices.shape[0]
    rows, cols, vals = [], [], []
    for corner in range(3):
        i, j, o = corner, (corner + 1) % 3, (corner + 2) % 3
        # cotangent of the angle at corner o, opposite edge (i, j)
        u = corners[:, i] - corners[:, o]
        v = corners[:, j] - corners[:, o]
        cot = np.einsum("fd,fd->f", u, v) / double_area
        rows += [faces[:, i], faces[:, j]]
        cols += [faces[:, j], faces[:, i]]
        vals += [-0.5 * cot, -0.5 * cot]
    rows, cols, vals = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
    off_diagonal = scipy.sparse.coo_matrix((vals, (rows, cols)), shape=(c, c)).tocsr()
    diagonal = -np.asarray(off_diagonal.sum(axis=1)).ravel()
    laplacian = (off_diagonal + scipy.sparse.diags(diagonal)).tocsr()
    laplacian.sum_duplicates()
    laplacian.sort_indices()
    mass = np.bincount(faces.ravel(), weights=np.repeat(double_area / 6.0, 3), minlength=c)
    return laplacian, mass


def generalised_eigenpairs(laplacian, mass, k):
    """(c,c) csr PSD, (c,) positive, int -> (evals (k',) float64 ascending >= 0, evecs (c,k') float64).

    Solves L phi = lambda M phi for the k smallest eigenvalues, k' = min(k, c). A surface in several
    connected components (a cage is one; a wild mesh given to the no-cage baseline can be thousands) is
    solved component by component, since L and M are block diagonal over them: with at least k'
    components the k' smallest eigenvalues are all 0 and their vectors the normalised indicators of the
    k' components of largest mass (a zero eigenspace has no preferred basis; this one is deterministic);
    with fewer, each component's own smallest eigenpairs are merged. Lanczos on the whole matrix converges
    slowly on such a cluster of zero eigenvalues (70 to 160 s for a 6K to 8K-vertex character of many
    parts, measured on a loaded 2-core machine).
    """
    c = laplacian.shape[0]
    if k < 1:
        raise ValueError(f"k: expected a positive number of eigenpairs, got {k}")
    n_components, labels = scipy.sparse.csgraph.connected_components(laplacian, directed=False)
    if n_components == 1:
        return _connected_eigenpairs(laplacian, mass, k)
    k = min(k, c)
    component_mass = np.bincount(labels, weights=mass, minlength=n_components)
    by_mass = np.argsort(-component_mass, kind="stable")
    if n_components >= k:
        chosen = by_mass[:k]
        column = np.full(n_components, -1, dtype=np.int64)
        column[chosen] = np.arange(k)
        evecs = np.zeros((c, k))
        inside = column[labels] >= 0
        evecs[np.flatnonzero(inside), column[labels[inside]]] = 1.0 / np.sqrt(component_mass[labels[inside]])
        return np.zeros(k), evecs
    members = np.argsort(labels, kind="stable")
    starts = np.searchsorted(labels[members], np.arange(n_components + 1))
    found = []  # (eigenvalue, component rank, vertex ids, eigenvector)
    for rank, component in enumerate(by_mass):
        vertices = members[starts[component] : starts[component + 1]]
        block = laplacian[vertices][:, vertices].tocsr()
        evals, evecs = _connected_eigenpairs(block, mass[vertices], min(k, len(vertices)))
        found += [(evals[j], rank, vertices, evecs[:, j]) for j in range(len(evals))]
    found.sort(key=lambda item: (item[0], item[1]))
    evals = np.array([item[0] for item in found[:k]])
    evecs = np.zeros((c, k))
    for j, (_, _, vertices, vector) in enumerate(found[:k]):
        evecs[vertices, j] = vector
    return evals, evecs


def _connected_eigenpairs(laplacian, mass, k):
    """`generalised_eigenpairs` of one connected surface. Uses a dense solver
    when c <= max(k + 1, 400) (shift-invert Lanczos needs k < c and is slower than dense there);
    otherwise scipy's eigsh in shift-invert mode about a small negative shift, retried with a tenfold
    larger shift when the factorisation or the iteration fails (as DiffusionNet's reference grows its
    regularisation). The eigenvalues are those of L itself (no regularisation is added to L).
    """
    c = laplacian.shape[0]
    if c <= max(k + 1, 400):
        evals, evecs = scipy.linalg.eigh(laplacian.toarray(), np.diag(mass))
        evals, evecs = evals[:k], evecs[:, :k]
    else:
        mass_matrix = scipy.sparse.diags(mass).tocsc()
        operator = laplacian.tocsc()
        shift = _EIGSH_SHIFT
        for attempt in range(_EIGSH_MAX_RETRIES + 1):
            try:
                # L - sigma M with sigma < 0 is positive definite, so the factorisation exists
                evals, evecs = scipy.sparse.linalg.eigsh(operator, k=k, M=mass_matrix, sigma=-shift)
                if np.all(np.isfinite(evals)) and np.all(np.isfinite(evecs)):
                    break
                failure = "non-finite eigenpairs"
            except (RuntimeError, ArithmeticError) as error:
                failure = str(error)
            if attempt == _EIGSH_MAX_RETRIES:
                raise RuntimeError(
                    f"eigsh failed {attempt + 1} times (last: {failure}); the cage may be degenerate"
                )
            shift *= 10.0
        order = np.argsort(evals)
        evals, evecs = evals[order], evecs[:, order]
    return np.clip(evals, 0.0, None), np.ascontiguousarray(evecs)


def _unique_edges(faces):
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    edges = np.sort(edges, axis=1)
    return np.unique(edges, axis=0)


def perpendicular_axes(axes, *, fallback) -> np.ndarray:
    """(N,3) unit vectors -> (N,3) unit vectors perpendicular to them, deterministic.

    Each is the world x axis projected off its axis, or `fallback` (3,) projected off it where the axis
    lies within about 25 degrees of x (|axis_x| > 0.9), where projecting x would be ill-conditioned.
    """
    reference = np.tile([1.0, 0.0, 0.0], (len(axes), 1))
    reference[np.abs(axes[:, 0]) > 0.9] = fallback
    perpendicular = reference - np.einsum("nd,nd->n", reference, axes)[:, None] * axes
    return perpendicular / np.linalg.norm(perpendicular, axis=1, keepdims=True)


def tangent_frames(vertices, faces):
    """(c,3), (f,3) -> (c,3,3) float64: per vertex rows (x axis, y axis, normal), orthonormal, right-handed.

    The normal is the area-weighted mean of the incident face normals; the x axis is the first of the
    world axes (1,0,0), (0,1,0) that is not nearly parallel to the normal, projected to the tangent plane.
    """
    corners = vertices[faces]
    face_normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals = np.zeros_like(vertices)
    for corner in range(3):
        np.add.at(normals, faces[:, corner], face_normals)
    length = np.linalg.norm(normals, axis=1)
    flat = length < 1e-12
    normals[flat] = (0.0, 0.0, 1.0)
    normals[~flat] /= length[~flat, None]
    x_axis = perpendicular_axes(normals, fallback=(0.0, 1.0, 0.0))
    y_axis = np.cross(normals, x_axis)
    return np.stack([x_axis, y_axis, normals], axis=1)


def gradient_operators(vertices, faces, frames):
    """(c,3), (f,3), (c,3,3) -> (grad_x, grad_y) (c,c) csr float64: least-squares tangent gradients.

    For vertex i with one-ring neighbours j, e_ij = (V_j - V_i) expressed in i's (x, y) tangent axes.
    The gradient g_i minimises sum_j (e_ij . g_i - (f_j - f_i))^2 + lambda |g_i|^2, i.e.
    g_i = (E^T E + lambda I)^-1 E^T (f_j - f_i): a linear map of f, stored as two sparse matrices.
    """
    c = vertices.shape[0]
    edges = _unique_edges(faces)
    source = np.concatenate([edges[:, 0], edges[:, 1]])
    target = np.concatenate([edges[:, 1], edges[:, 0]])
    offset = vertices[target] - vertices[source]
    ex = np.einsum("ed,ed->e", offset, frames[source, 0])
    ey = np.einsum("ed,ed->e", offset, frames[source, 1])
    # per-vertex normal matrix [[a, b], [b, d]] = E^T E + lambda I, inverted in closed form
    a = np.bincount(source, weights=ex * ex, minlength=c) + _GRADIENT_REGULARISATION
    b = np.bincount(source, weights=ex * ey, minlength=c)
    d = np.bincount(source, weights=ey * ey, minlength=c) + _GRADIENT_REGULARISATION
    determinant = a * d - b * b
    inv_a, inv_b, inv_d = d / determinant, -b / determinant, a / determinant
    coef_x = inv_a[source] * ex + inv_b[source] * ey
    coef_y = inv_b[source] * ex + inv_d[source] * ey

    def assemble(coef):
        # (f_j - f_i) weighting: +coef on (i, j), -coef summed on (i, i)
        rows = np.concatenate([source, source])
        cols = np.concatenate([target, source])
        vals = np.concatenate([coef, -coef])
        matrix = scipy.sparse.coo_matrix((vals, (rows, cols)), shape=(c, c)).tocsr()
        matrix.sum_duplicates()
        matrix.sort_indices()
        return matrix

    return assemble(coef_x), assemble(coef_y)


def heat_kernel_signature(evals, evecs, times=HKS_TIMES):
    """(k,) float, (c,k) float, (T,) float -> (c,T) float64 heat kernel signature.

    hks[i, t] = sum_j exp(-evals[j] * times[t]) * evecs[i, j]^2 with M-orthonormal evecs. With the
    operators of `CageOperators` (unit-sphere frame) it is invariant to rigid motion and uniform scale
    of the cage. Default times: 16 log-spaced in [0.01, 1] (CageNet's segmentation input).
    """
    evals = np.asarray(evals, dtype=np.float64)
    evecs = np.asarray(evecs, dtype=np.float64)
    times = np.asarray(times, dtype=np.float64)
    if evals.ndim != 1 or evecs.ndim != 2 or evecs.shape[1] != evals.shape[0]:
        raise ValueError(
            f"evals, evecs: expected shapes (k,) and (c,k), got {evals.shape} and {evecs.shape}"
        )
    if times.ndim != 1 or times.size == 0 or np.any(times <= 0):
        raise ValueError(f"times: expected a non-empty 1D array of positive times, got {times!r}")
    return (evecs * evecs) @ np.exp(-np.outer(evals, times))


_ARRAY_FIELDS = ("mass", "evals", "evecs", "frames", "center")
_SPARSE_FIELDS = ("laplacian", "grad_x", "grad_y")


@dataclass
class CageOperators:
    """DiffusionNet operators of one cage, in its unit-sphere frame (see module docstring).

    Fields: mass (c,) float64; laplacian, grad_x, grad_y (c,c) csr float64; evals (k,) float64;
    evecs (c,k) float64; frames (c,3,3) float64 rows (x axis, y axis, normal); center (3,) float64 and
    scale float (normalised = (vertices - center) / scale); k the number of eigenpairs actually
    computed (min(k requested, c)); cache_hit True when the arrays were loaded from `cache_dir`.
    """

    mass: np.ndarray
    laplacian: scipy.sparse.csr_matrix
    evals: np.ndarray
    evecs: np.ndarray
    grad_x: scipy.sparse.csr_matrix
    grad_y: scipy.sparse.csr_matrix
    frames: np.ndarray
    center: np.ndarray
    scale: float
    cache_hit: bool = False

    @property
    def k(self) -> int:
        return int(self.evals.shape[0])

    @property
    def n_vertices(self) -> int:
        return int(self.mass.shape[0])

    def normalise(self, points):
        """(p,3) float in the input frame -> (p,3) float64 in the operators' unit-sphere frame."""
        return (np.asarray(points, dtype=np.float64) - self.center) / self.scale

    @classmethod
    def compute(cls, vertices, faces, *, k=DEFAULT_K, cache_dir=None) -> CageOperators:
        """(c,3) float, (f,3) int -> CageOperators, loaded from `cache_dir` when cached there.

        The cache key hashes the vertices cast to float64 and the faces cast to int64 (so the same
        cage given as float32 or float64 hits its own entry), their shapes, k and CACHE_VERSION.
        `cache_dir=None` disables caching. A corrupt or mismatching cache file is recomputed.
        """
        vertices, faces = _validate_cage(vertices, faces)
        vertices = np.ascontiguousarray(vertices, dtype=np.float64)
        faces = np.ascontiguousarray(faces, dtype=np.int64)
        k = int(k)
        if k < 1:
            raise ValueError(f"k: expected a positive number of eigenpairs, got {k}")
        cache_path = None
        if cache_dir is not None:
            cache_path = os.path.join(os.fspath(cache_dir), f"operators_{_cache_key(vertices, faces, k)}.npz")
            cached = _load_cached(cache_path, vertices.shape[0], min(k, vertices.shape[0]))
            if cached is not None:
                return cached
        center, scale = unit_sphere_normalisation(vertices)
        unit = (vertices - center) / scale
        laplacian, mass = cotangent_laplacian_and_mass(unit, faces)
        if np.any(mass <= 0):
            raise ValueError("faces: some vertices touch only zero-area faces; clean the cage first")
        evals, evecs = generalised_eigenpairs(laplacian, mass, k)
        frames = tangent_frames(unit, faces)
        grad_x, grad_y = gradient_operators(unit, faces, frames)
        operators = cls(mass, laplacian, evals, evecs, grad_x, grad_y, frames, center, scale)
        if cache_path is not None:
            _save_cached(cache_path, operators)
        return operators


def _cache_key(vertices, faces, k):
    digest = hashlib.sha256()
    digest.update(f"cage-operators-v{CACHE_VERSION}-k{k}-{vertices.shape}-{faces.shape}".encode())
    digest.update(vertices.tobytes())
    digest.update(faces.tobytes())
    return digest.hexdigest()[:32]


def _save_cached(path, operators):
    arrays = {name: getattr(operators, name) for name in _ARRAY_FIELDS}
    arrays["scale"] = np.array(operators.scale)
    arrays["cache_version"] = np.array(CACHE_VERSION)
    for name in _SPARSE_FIELDS:
        matrix = getattr(operators, name)
        arrays[f"{name}_data"] = matrix.data
        arrays[f"{name}_indices"] = matrix.indices
        arrays[f"{name}_indptr"] = matrix.indptr
    directory = os.path.dirname(path) or "."
    os.makedirs(directory, exist_ok=True)
    handle, temporary = tempfile.mkstemp(suffix=".npz", dir=directory)
    try:
        with os.fdopen(handle, "wb") as stream:
            np.savez(stream, **arrays)
        os.replace(temporary, path)
    except BaseException:
        if os.path.exists(temporary):
            os.remove(temporary)
        raise


def _load_cached(path, c, k):
    if not os.path.exists(path):
        return None
    try:
        with np.load(path, allow_pickle=False) as stored:
            if int(stored["cache_version"]) != CACHE_VERSION:
                return None
            fields = {name: stored[name] for name in _ARRAY_FIELDS}
            for name in _SPARSE_FIELDS:
                fields[name] = scipy.sparse.csr_matrix(
                    (stored[f"{name}_data"], stored[f"{name}_indices"], stored[f"{name}_indptr"]),
                    shape=(c, c),
                )
            scale = float(stored["scale"])
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):
        return None
    if fields["mass"].shape != (c,) or fields["evecs"].shape != (c, k) or fields["evals"].shape != (k,):
        return None
    return CageOperators(scale=scale, cache_hit=True, **fields)
