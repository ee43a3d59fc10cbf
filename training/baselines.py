"""Skinning baselines that a user would otherwise reach for, measured beside Cage Skin.

- `automatic_weights`: Blender's "With Automatic Weights" (bone heat) run through bpy, exactly the operator a
  rigger presses (`object.parent_set(type='ARMATURE_AUTO')`), optionally after Merge by Distance. Its
  "Bone Heat Weighting: failed to find solution for one or more bones" warning is captured, and so are the
  vertices it leaves with no weight at all (it returns FINISHED either way).
- `nearest_bone_weights`: weight 1 on the nearest bone segment (Euclidean point-to-segment distance).
- `bbw_weights`: bounded biharmonic weights (Jacobson et al. 2011) from libigl on a tetrahedral mesh built by
  TetGen (`igl.copyleft.tetgen.mesh_with_skeleton`); TetGen refuses most wild meshes (self-intersecting,
  open, multi-component), which is reported as a failure, never hidden.

Every baseline returns a `BaselineResult` whose weights may contain all-zero rows: those are the vertices the
method left unweighted, which the evaluation counts. bpy is imported lazily (only `automatic_weights` needs
it); a process that uses it must import bpy before pymeshlab (see the root conftest.py).
"""

from __future__ import annotations

import contextlib
import io
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

BONE_HEAT_FAILURE = "failed to find solution"
BLENDER_MERGE_DISTANCE = 1e-4  # Blender's default for Merge by Distance (mesh.remove_doubles)


@dataclass
class BaselineResult:
    """One baseline's weights for one mesh.

    Attributes
    ----------
    weights : (n, B) float64
        Rows sum to 1 where the method weighted the vertex, to 0 where it left it unweighted.
    seconds : float
        Time of the method itself (for bone heat: the operator call, without building the scene).
    failed : bool
        The method reported failure (bone heat's warning, TetGen's or BBW's error) or weighted nothing.
    messages : list of str
        What the method printed or raised.
    info : dict
        Method-specific facts (for example the welded vertex count).
    """

    weights: np.ndarray
    seconds: float
    failed: bool
    messages: list[str] = field(default_factory=list)
    info: dict = field(default_factory=dict)


def _bone_arrays(skeleton, deform_mask):
    heads = np.asarray(skeleton.heads, dtype=np.float64)
    tails = np.asarray(skeleton.tails, dtype=np.float64)
    if heads.ndim != 2 or heads.shape[1] != 3 or heads.shape != tails.shape or len(heads) == 0:
        raise ValueError(
            f"skeleton: heads and tails must both be (B, 3) with B >= 1, got {heads.shape} and {tails.shape}"
        )
    if deform_mask is None:
        deform_mask = np.ones(len(heads), dtype=bool)
    deform_mask = np.asarray(deform_mask, dtype=bool)
    if deform_mask.shape != (len(heads),) or not deform_mask.any():
        raise ValueError(
            f"deform_mask: expected (B,) = ({len(heads)},) booleans with at least one True, "
            f"got shape {deform_mask.shape} with {int(deform_mask.sum())} True; "
            "pass None to deform every bone"
        )
    return heads, tails, deform_mask


def _check_points(vertices, name="vertices"):
    vertices = np.asarray(vertices, dtype=np.float64)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) == 0:
        raise ValueError(f"{name}: expected (n, 3) float coordinates with n >= 1, got shape {vertices.shape}")
    if not np.isfinite(vertices).all():
        raise ValueError(f"{name}: contains NaN or infinite coordinates; clean the mesh first")
    return vertices


def _check_faces(faces, n_vertices):
    faces = np.asarray(faces)
    integral = np.issubdtype(faces.dtype, np.integer)
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0 or not integral:
        raise ValueError(
            f"faces: expected (m, 3) integer triangles with m >= 1, got shape {faces.shape} {faces.dtype}"
        )
    if faces.min() < 0 or faces.max() >= n_vertices:
        raise ValueError(f"faces: indices must lie in [0, {n_vertices}), got [{faces.min()}, {faces.max()}]")
    return faces.astype(np.int64)


@contextlib.contextmanager
def _native_output_captured(lines):
    """Run in a scratch folder with file descriptors 1 and 2 redirected; append what C code printed.

    TetGen prints its progress from C and, when it fails, writes `tetgen-tmpfile*` into the working folder.
    """
    sys.stdout.flush()
    sys.stderr.flush()
    saved = {fd: os.dup(fd) for fd in (1, 2)}
    previous_folder = os.getcwd()
    with tempfile.TemporaryDirectory(prefix="cagenet-tetgen-") as scratch, tempfile.TemporaryFile() as sink:
        for fd in saved:
            os.dup2(sink.fileno(), fd)
        os.chdir(scratch)
        try:
            yield
        finally:
            os.chdir(previous_folder)
            for fd, copy in saved.items():
                os.dup2(copy, fd)
                os.close(copy)
            sink.seek(0)
            lines.extend(sink.read().decode(errors="replace").splitlines())


def weld_identical_positions(vertices, faces, *, decimals=9):
    """Merge vertices at the same position (rounded to `decimals`) and drop faces that collapse.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64

    Returns
    -------
    welded_vertices : (w, 3) float64
    welded_faces : (m', 3) int64
    welded_index : (n,) int64
        Welded vertex of every input vertex.
    """
    vertices = _check_points(vertices)
    faces = _check_faces(faces, len(vertices))
    _, first, welded_index = np.unique(
        np.round(vertices, decimals), axis=0, return_index=True, return_inverse=True
    )
    welded_index = welded_index.ravel().astype(np.int64)
    welded_faces = welded_index[faces]
    keep = (
        (welded_faces[:, 0] != welded_faces[:, 1])
        & (welded_faces[:, 1] != welded_faces[:, 2])
        & (welded_faces[:, 0] != welded_faces[:, 2])
    )
    return vertices[first], welded_faces[keep], welded_index


def nearest_bone_weights(vertices, skeleton, *, deform_mask=None):
    """Weight 1 on the nearest deforming bone segment.

    Parameters
    ----------
    vertices : (n, 3) float64
    skeleton : cagenet_engine.Skeleton
    deform_mask : (B,) bool, optional
        Bones that may receive weight (default all).

    Returns
    -------
    BaselineResult with one-hot (n, B) weights; it never fails.
    """
    vertices = _check_points(vertices)
    heads, tails, deform_mask = _bone_arrays(skeleton, deform_mask)
    start = time.perf_counter()
    deforming = np.flatnonzero(deform_mask)
    nearest = deforming[skeleton.distances(vertices)[:, deforming].argmin(axis=1)]
    weights = np.zeros((len(vertices), len(heads)))
    weights[np.arange(len(vertices)), nearest] = 1.0
    return BaselineResult(weights, time.perf_counter() - start, failed=False)


def _weld_in_blender(bm, distance):
    """Merge by Distance on a bmesh; returns, for every original vertex, the index of its welded vertex."""
    import bmesh

    bm.verts.ensure_lookup_table()
    original = bm.verts.layers.int.new("cagenet_original_index")
    for vertex in bm.verts:
        vertex[original] = vertex.index
    targetmap = bmesh.ops.find_doubles(bm, verts=list(bm.verts), dist=distance)["targetmap"]
    target = np.arange(len(bm.verts))
    for vertex, kept in targetmap.items():
        target[vertex.index] = kept.index
    # resolve chains (a -> b -> c) so every vertex points at a vertex that survives
    while True:
        moved = target[target]
        if np.array_equal(moved, target):
            break
        target = moved
    bmesh.ops.weld_verts(bm, targetmap=targetmap)
    bm.verts.index_update()
    new_index_of_original = np.full(len(target), -1, dtype=np.int64)
    for vertex in bm.verts:
        new_index_of_original[vertex[original]] = vertex.index
    welded_index = new_index_of_original[target]
    if (welded_index < 0).any():
        raise RuntimeError("Merge by Distance lost track of a vertex; this is a bug in _weld_in_blender")
    bm.verts.layers.int.remove(original)
    return welded_index


def automatic_weights(vertices, faces, skeleton, *, deform_mask=None, merge_distance=None):
    """Blender's Automatic Weights (bone heat) through bpy, as a user runs it.

    Builds a fresh scene with one mesh object and one armature at the identity transform, optionally runs
    Merge by Distance on the mesh, selects mesh then armature and calls
    `bpy.ops.object.parent_set(type='ARMATURE_AUTO')`. Bones outside `deform_mask` get `use_deform = False`,
    so (as in Blender) they receive no weight.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    skeleton : cagenet_engine.Skeleton
    deform_mask : (B,) bool, optional
    merge_distance : float, optional
        If given, Merge by Distance at this distance first (Blender's default is `BLENDER_MERGE_DISTANCE`);
        the weights of welded vertices are copied back to every original vertex they absorbed.

    Returns
    -------
    BaselineResult
        `failed` is True when Blender printed its "failed to find solution" warning or weighted no vertex;
        `info` has `welded_vertices` and `warning` (bool).
    """
    import bmesh
    import bpy

    vertices = _check_points(vertices)
    faces = _check_faces(faces, len(vertices))
    heads, tails, deform_mask = _bone_arrays(skeleton, deform_mask)
    names = [str(name) for name in skeleton.names]
    parents = np.asarray(skeleton.parents, dtype=np.int64)

    bpy.ops.wm.read_factory_settings(use_empty=True)
    mesh = bpy.data.meshes.new("cagenet_baseline_mesh")
    mesh.vertices.add(len(vertices))
    mesh.vertices.foreach_set("co", vertices.astype(np.float32).ravel())
    mesh.loops.add(faces.size)
    mesh.loops.foreach_set("vertex_index", faces.astype(np.int32).ravel())
    mesh.polygons.add(len(faces))
    mesh.polygons.foreach_set("loop_start", np.arange(0, faces.size, 3, dtype=np.int32))
    mesh.update()
    mesh_object = bpy.data.objects.new("cagenet_baseline_mesh", mesh)
    bpy.context.scene.collection.objects.link(mesh_object)

    welded_index = np.arange(len(vertices))
    if merge_distance is not None:
        bm = bmesh.new()
        bm.from_mesh(mesh)
        welded_index = _weld_in_blender(bm, float(merge_distance))
        bm.to_mesh(mesh)
        bm.free()
        mesh.update()

    armature = bpy.data.armatures.new("cagenet_baseline_armature")
    armature_object = bpy.data.objects.new("cagenet_baseline_armature", armature)
    bpy.context.scene.collection.objects.link(armature_object)
    bpy.context.view_layer.objects.active = armature_object
    bpy.ops.object.mode_set(mode="EDIT")
    edit_bones = [armature.edit_bones.new(name) for name in names]
    for bone, head, tail, parent, deform in zip(edit_bones, heads, tails, parents, deform_mask, strict=True):
        bone.head, bone.tail = head.tolist(), tail.tolist()
        bone.use_deform = bool(deform)
        if parent >= 0:
            bone.parent = edit_bones[parent]
    bone_names = [bone.name for bone in edit_bones]  # Blender may rename (length limit, duplicates)
    bpy.ops.object.mode_set(mode="OBJECT")

    mesh_object.select_set(True)
    armature_object.select_set(True)
    bpy.context.view_layer.objects.active = armature_object
    printed = io.StringIO()
    start = time.perf_counter()
    with contextlib.redirect_stdout(printed):
        bpy.ops.object.parent_set(type="ARMATURE_AUTO")
    seconds = time.perf_counter() - start
    messages = [line for line in printed.getvalue().splitlines() if line.strip()]

    column_of_group = {}
    for group in mesh_object.vertex_groups:
        if group.name in bone_names:
            column_of_group[group.index] = bone_names.index(group.name)
    welded_weights = np.zeros((len(mesh.vertices), len(names)))
    for vertex in mesh.vertices:
        for element in vertex.groups:
            column = column_of_group.get(element.group)
            if column is not None:
                welded_weights[vertex.index, column] = element.weight
    totals = welded_weights.sum(axis=1, keepdims=True)
    welded_weights = np.divide(welded_weights, totals, out=np.zeros_like(welded_weights), where=totals > 0)
    weights = welded_weights[welded_index]

    warning = any(BONE_HEAT_FAILURE in line for line in messages)
    failed = warning or not (totals > 0).any()
    info = {"welded_vertices": int(len(mesh.vertices)), "warning": warning}
    bpy.ops.wm.read_factory_settings(use_empty=True)
    return BaselineResult(weights, seconds, failed, messages, info)


def _boundary_edge_count(faces):
    """Number of edges used by exactly one triangle (0 for a closed surface)."""
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return int((counts == 1).sum())


def _bbw_child_main(input_path, output_path):
    """Child-process half of `bbw_weights` (TetGen crashes with SIGSEGV on some wild meshes).

    Reads vertices, faces, joints, bone_edges, samples_per_bone, max_iter from `input_path` (.npz) and writes
    `solved` (surface rows) or `error`, plus TetGen's printed lines, to `output_path` (.npz).
    """
    import igl
    import igl.copyleft.tetgen as tetgen

    with np.load(input_path, allow_pickle=False) as arrays:
        vertices, faces = arrays["vertices"], arrays["faces"]
        joints, bone_edges = arrays["joints"], arrays["bone_edges"]
        samples_per_bone, max_iter = int(arrays["samples_per_bone"]), int(arrays["max_iter"])
    printed = []
    result = {}
    try:
        with _native_output_captured(printed):
            tet_vertices, tets, _ = tetgen.mesh_with_skeleton(
                vertices, faces, joints, BE=bone_edges, samples_per_bone=samples_per_bone
            )
            if len(tets) == 0 or len(tet_vertices) < len(vertices):
                raise RuntimeError("TetGen returned no tetrahedra or dropped surface vertices")
            if not np.allclose(tet_vertices[: len(vertices)], vertices, atol=1e-9):
                raise RuntimeError("TetGen moved or reordered the surface vertices")
            fixed, fixed_values = igl.boundary_conditions(tet_vertices, tets, joints, BE=bone_edges)
            solved = igl.bbw(
                tet_vertices, tets, fixed, fixed_values, partition_unity=False, max_iter=max_iter
            )
        result.update(solved=solved[: len(vertices)], tet_vertices=len(tet_vertices), tets=len(tets))
    except (RuntimeError, ValueError) as error:
        result["error"] = f"{type(error).__name__}: {error}"
    warnings = [line.strip() for line in printed if "Warning" in line]
    np.savez(output_path, warnings=np.array(warnings[:5] or [""], dtype=str), **result)


def bbw_weights(
    vertices, faces, skeleton, *, deform_mask=None, samples_per_bone=10, max_iter=30, timeout=120
):
    """Bounded biharmonic weights from libigl on a TetGen tetrahedralisation of the surface.

    Coincident vertices are welded first (TetGen would merge them anyway); the skeleton's deforming bones
    become bone edges (heads and tails welded where they coincide); `igl.copyleft.tetgen.mesh_with_skeleton`
    meshes the interior with samples along the bones, `igl.boundary_conditions` fixes weight 1 on each bone's
    samples, and `igl.bbw` solves with partition of unity off (rows are normalised afterwards, as libigl's
    own tutorial does). A surface that is still open after welding is refused at once (TetGen cannot mesh
    its inside); the rest runs in a child Python process, because TetGen segfaults on some wild meshes. A
    crash or a timeout counts as a failure.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
        Should be a closed surface without self-intersections: TetGen refuses anything else.
    skeleton : cagenet_engine.Skeleton
    deform_mask : (B,) bool, optional
    samples_per_bone : int
    max_iter : int
        Active-set iterations of `igl.bbw`.
    timeout : float
        Seconds before the child is stopped and the attempt counted as failed.

    Returns
    -------
    BaselineResult
        `failed` with the reason when TetGen, the boundary conditions or the solver refuse, crash or time out;
        `messages` also holds TetGen's first warnings.
    """
    welded_vertices, welded_faces, welded_index = weld_identical_positions(vertices, faces)
    heads, tails, deform_mask = _bone_arrays(skeleton, deform_mask)
    weights = np.zeros((len(welded_index), len(heads)))
    open_edges = _boundary_edge_count(welded_faces)
    if open_edges:
        reason = f"surface not closed ({open_edges} boundary edges after welding): TetGen cannot mesh inside"
        return BaselineResult(weights, 0.0, True, [reason])
    deforming = np.flatnonzero(deform_mask)
    ends = np.concatenate([heads[deforming], tails[deforming]])
    joints, inverse = np.unique(np.round(ends, 9), axis=0, return_inverse=True)
    inverse = inverse.ravel()
    bone_edges = np.stack([inverse[: len(deforming)], inverse[len(deforming) :]], axis=1).astype(np.int64)

    repository = Path(__file__).resolve().parent.parent
    with tempfile.TemporaryDirectory(prefix="cagenet-bbw-") as scratch:
        input_path, output_path = Path(scratch) / "input.npz", Path(scratch) / "output.npz"
        np.savez(
            input_path,
            vertices=welded_vertices,
            faces=welded_faces,
            joints=joints,
            bone_edges=bone_edges,
            samples_per_bone=samples_per_bone,
            max_iter=max_iter,
        )
        code = (
            f"from training.baselines import _bbw_child_main; _bbw_child_main({str(input_path)!r}, "
            f"{str(output_path)!r})"
        )
        environment = dict(
            os.environ, PYTHONPATH=os.pathsep.join([str(repository), os.environ.get("PYTHONPATH", "")])
        )
        start = time.perf_counter()
        try:
            child = subprocess.run(
                [sys.executable, "-c", code], env=environment, capture_output=True, text=True, timeout=timeout
            )
        except subprocess.TimeoutExpired:
            return BaselineResult(
                weights, time.perf_counter() - start, True, [f"timed out after {timeout} s"]
            )
        seconds = time.perf_counter() - start
        if child.returncode != 0 or not output_path.is_file():
            reason = f"TetGen/BBW child process died with exit code {child.returncode}"
            if child.returncode < 0:
                reason += f" (signal {-child.returncode})"
            return BaselineResult(weights, seconds, True, [reason])
        with np.load(output_path, allow_pickle=False) as output:
            warnings = [str(line) for line in output["warnings"] if str(line)]
            if "error" in output.files:
                return BaselineResult(weights, seconds, True, [str(output["error"]), *warnings])
            solved = output["solved"]
            info = {"tet_vertices": int(output["tet_vertices"]), "tets": int(output["tets"])}
    surface = np.clip(solved, 0.0, None)
    totals = surface.sum(axis=1, keepdims=True)
    normalised = np.divide(surface, totals, out=np.zeros_like(surface), where=totals > 0)
    weights[:, deforming] = normalised[welded_index]
    return BaselineResult(weights, seconds, not (totals > 0).any(), warnings, info)


# ------------------------------------------------------------------------ DiffusionNet without a cage

NOCAGE_CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"
# faces below this fraction of the largest face's area are dropped (the cotangent Laplacian skips them
# below 1e-14; the margin keeps a vertex from hanging on a sliver of almost no mass)
ZERO_AREA = 1e-12


def _nocage_network(checkpoint, kinds):
    """The numpy network of a ``--no-cage`` checkpoint (ValueError if it is missing or a cage one)."""
    from cagenet_engine.checkpoint import CheckpointError
    from cagenet_engine.network import load_network
    from cagenet_engine.pipeline import trained_option

    try:
        network = load_network(checkpoint)
    except (CheckpointError, OSError) as error:
        raise ValueError(
            f"no-cage checkpoint {checkpoint}: {error}; train it with python -m training.train skin "
            "--no-cage (or seg --no-cage) and pass <work-dir>/skin or <work-dir>/seg"
        ) from error
    if network.kind not in kinds or not trained_option(network.metadata, "no_cage", False):
        raise ValueError(
            f"checkpoint {checkpoint} is a {network.kind!r} network trained "
            f"{'without' if trained_option(network.metadata, 'no_cage', False) else 'with'} a cage; "
            f"this baseline needs a {' or '.join(kinds)} checkpoint from --no-cage"
        )
    return network


def mesh_surface(vertices, faces):
    """The surface a no-cage network runs on: the mesh without its zero-area faces and without the
    vertices that no remaining face uses (the Laplacian and the mass have nothing to say about them).

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64

    Returns
    -------
    surface_vertices : (s, 3) float64, the vertices some face of non-zero area uses
    surface_faces : (m', 3) int64 into surface_vertices, the faces of non-zero area
    surface_index : (n,) int64, for every mesh vertex the surface vertex whose output it takes: itself, or
        for a vertex left out the nearest surface vertex.
    """
    from scipy.spatial import cKDTree

    corners = vertices[faces]
    cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    double_area = np.linalg.norm(cross, axis=1)
    faces = faces[double_area > ZERO_AREA * max(double_area.max(), 1e-300)]
    if len(faces) == 0:
        raise ValueError("every face has zero area: there is no surface to run on")
    used = np.zeros(len(vertices), dtype=bool)
    used[faces.ravel()] = True
    used_ids = np.flatnonzero(used)
    compact = np.full(len(vertices), -1, dtype=np.int64)
    compact[used_ids] = np.arange(len(used_ids))
    surface_index = compact.copy()
    if not used.all():
        _, nearest = cKDTree(vertices[used_ids]).query(vertices[~used])
        surface_index[~used] = nearest
    return vertices[used_ids], compact[faces], surface_index


def diffusionnet_nocage_weights(vertices, faces, skeleton, checkpoint):
    """Skinning weights of the paper's baseline: DiffusionNet run on the mesh itself, without a cage.

    The network (`python -m training.train skin --no-cage`) is the skeleton-agnostic SkinNet with the engine's
    own features (HKS, volumetric bone distance, bone-relative pair features), all computed on the given
    mesh: its Laplacian, its eigenbasis and its voxelised interior (`mesh_surface`: vertices no face uses
    take the output of the nearest used vertex). On a soup every triangle is its own
    component, so the first eigenpairs are all zero (one per component) and diffusion cannot cross a
    triangle: that is what the cage buys.

    Parameters
    ----------
    vertices : (n, 3) float64, in the unit box (the frame the network was trained in)
    faces : (m, 3) int
    skeleton : cagenet_engine.Skeleton, the bones to weight (all of them deform)
    checkpoint : path 'NAME' of NAME.npz + NAME.json from --no-cage

    Returns
    -------
    BaselineResult with (n, B) softmax weights; `failed` (zero weights) when the operators or the voxel
    interior cannot be built on this mesh, with the error in `messages`. `info` holds the number of zero
    eigenvalues (below 1e-6) of the mesh Laplacian.
    """
    from cagenet_engine import CageOperators, volumetric_bone_distance
    from cagenet_engine import network as engine_network
    from cagenet_engine.pipeline import softmax_rows, trained_option

    vertices = _check_points(vertices)
    faces = _check_faces(faces, len(vertices))
    net = _nocage_network(checkpoint, ("skin",))
    resolution = int(trained_option(net.metadata, "bone_distance_resolution", 64))
    start = time.perf_counter()
    try:
        surface_vertices, surface_faces, surface_index = mesh_surface(vertices, faces)
        operators = CageOperators.compute(surface_vertices, surface_faces, k=net.k)
        distance = volumetric_bone_distance(surface_vertices, surface_faces, skeleton, resolution=resolution)
        vertex_features, pair_features = engine_network.skin_features(
            operators, surface_vertices, skeleton, distance
        )
        weights = softmax_rows(net(operators, vertex_features, pair_features))[surface_index]
    except (ValueError, RuntimeError, MemoryError, ArithmeticError) as error:
        empty = np.zeros((len(vertices), skeleton.n_bones))
        return BaselineResult(empty, time.perf_counter() - start, True, [repr(error)])
    info = {"zero_eigenvalues": int((operators.evals < 1e-6).sum())}
    return BaselineResult(weights.astype(np.float64), time.perf_counter() - start, False, info=info)


def diffusionnet_nocage_face_labels(vertices, faces, checkpoint):
    """(m,) int64 face labels of the no-cage segmentation baseline (`python -m training.train seg --no-cage`).

    The net's input (HKS, or upright positions + HKS) on the mesh's own eigenpairs, SegNet on the mesh
    vertices, face logits = mean of its corners'.
    Raises ValueError (bad mesh or checkpoint) or the operators' error on a mesh they cannot handle.
    """
    from cagenet_engine import CageOperators

    vertices = _check_points(vertices)
    faces = _check_faces(faces, len(vertices))
    net = _nocage_network(checkpoint, ("seg",))
    surface_vertices, surface_faces, surface_index = mesh_surface(vertices, faces)
    operators = CageOperators.compute(surface_vertices, surface_faces, k=net.k)
    logits = net(operators, net.features(operators, surface_vertices))[surface_index]
    return logits[faces].mean(axis=1).argmax(axis=1).astype(np.int64)
