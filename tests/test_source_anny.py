"""training.data.sources.anny: .mhclo bindings, helper drop, poses, decimation, a built character.

The core tests write tiny files of their own and need neither anny nor the asset folder; the tests
marked `needs_anny` build real bodies and skip when anny (or its cached model data) is missing.
"""

import importlib.util
import os
from pathlib import Path

import numpy as np
import pytest

from training.data.character import blend_points, load_character, save_character
from training.data.sources import anny as source

MHCLO = """# a tiny test asset
name tiny
obj_file tiny.obj
x_scale 0 1 2.0
y_scale 0 2 1.0
z_scale 0 3 4.0
z_depth 50
verts 0
0 1 2 0.5 0.25 0.25 0.1 0.2 0.3
material tiny.mhmat
3
1 2 3 1.2 -0.1 -0.1 0.0 0.0 0.0
delete_verts
0 - 2
"""
TINY_OBJ = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1/1 2/2 3/3\n"


def write_asset(folder):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "tiny.mhclo").write_text(MHCLO)
    (folder / "tiny.obj").write_text(TINY_OBJ)
    return folder / "tiny.mhclo"


def test_parse_mhclo_reads_triples_singles_scales_and_skips_keywords_in_the_verts_section(tmp_path):
    binding = source.parse_mhclo(write_asset(tmp_path))
    assert binding.name == "tiny" and binding.obj_file == "tiny.obj"
    np.testing.assert_array_equal(binding.vertices, [[0, 1, 2], [3, 3, 3], [1, 2, 3]])
    np.testing.assert_allclose(binding.weights, [[0.5, 0.25, 0.25], [1, 0, 0], [1.2, -0.1, -0.1]])
    np.testing.assert_allclose(binding.offsets[0], [0.1, 0.2, 0.3])
    np.testing.assert_allclose(binding.offsets[1:], 0.0)
    np.testing.assert_allclose(binding.scales, [[0, 1, 2.0], [0, 2, 1.0], [0, 3, 4.0]])


def test_parse_mhclo_rejects_a_malformed_binding_line(tmp_path):
    path = tmp_path / "bad.mhclo"
    path.write_text("obj_file bad.obj\nverts 0\n1 2 3 0.5\n")
    with pytest.raises(ValueError, match="1, 6 or 9 numbers"):
        source.parse_mhclo(path)


def test_fit_binding_scales_the_offset_by_the_base_mesh_axis_distances(tmp_path):
    binding = source.parse_mhclo(write_asset(tmp_path))
    base = np.array([[0.0, 0, 0], [3.0, 0, 0], [0, 2.0, 0], [0, 0, 2.0]])
    fitted = source.fit_binding(binding, base)
    # scale: x |3-0|/2 = 1.5, y |2-0|/1 = 2, z |2-0|/4 = 0.5
    scaled_offset = np.array([0.1 * 1.5, 0.2 * 2, 0.3 * 0.5])
    expected_first = 0.5 * base[0] + 0.25 * base[1] + 0.25 * base[2] + scaled_offset
    np.testing.assert_allclose(fitted[0], expected_first)
    np.testing.assert_allclose(fitted[1], base[3])
    np.testing.assert_allclose(fitted[2], 1.2 * base[1] - 0.1 * base[2] - 0.1 * base[3])
    with pytest.raises(ValueError, match="full hm08 mesh"):
        source.fit_binding(binding, base[:3])


def test_carry_weights_is_the_barycentric_combination_clipped_only_where_negative(tmp_path):
    binding = source.parse_mhclo(write_asset(tmp_path))
    base_weights = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [0.2, 0.3, 0.5]])
    rows, clipped = source.carry_weights(binding, base_weights)
    np.testing.assert_allclose(rows[0], [0.5, 0.25, 0.25])  # exactly the combination
    np.testing.assert_allclose(rows[1], [0.2, 0.3, 0.5])  # a pinned vertex copies its base row
    raw = 1.2 * base_weights[1] - 0.1 * base_weights[2] - 0.1 * base_weights[3]
    assert (raw < 0).any() and clipped == 1
    np.testing.assert_allclose(rows[2], np.maximum(raw, 0) / np.maximum(raw, 0).sum())
    np.testing.assert_allclose(rows.sum(axis=1), 1.0)


def test_compact_mesh_drops_vertices_without_faces_and_refuses_used_ones():
    vertices = np.arange(18, dtype=float).reshape(6, 3)
    faces = np.array([[0, 2, 4], [2, 4, 5]])
    keep = source.used_vertices(len(vertices), faces)
    np.testing.assert_array_equal(keep, [True, False, True, False, True, True])
    kept_vertices, kept_faces, kept = source.compact_mesh(vertices, faces, keep)
    np.testing.assert_array_equal(kept, [0, 2, 4, 5])
    np.testing.assert_array_equal(kept_vertices[kept_faces], vertices[faces])
    with pytest.raises(ValueError, match="dropped vertex"):
        source.compact_mesh(vertices, faces, np.array([True, True, False, True, True, True]))


def test_pose_limits_share_a_segment_between_twist_bones_and_keep_the_root_still():
    names = ["root", "upperarm01.L", "upperarm02.L", "lowerarm01.L", "upperarm_r", "spine01", "finger1-1.L"]
    parents = np.array([-1, 0, 1, 2, 0, 0, 3])
    limits = np.degrees(source.pose_limits(names, parents))
    np.testing.assert_allclose(limits, [0.0, 22.5, 22.5, 50.0, 45.0, 30.0, 15.0])


def test_random_rotations_are_rotations_within_their_limits():
    rng = np.random.default_rng(3)
    limits = np.radians([0.0, 10.0, 60.0])
    matrices = source.random_rotations(limits, 5, rng)
    rotations = matrices[..., :3, :3]
    identity = np.broadcast_to(np.eye(3), rotations.shape)
    np.testing.assert_allclose(rotations @ np.swapaxes(rotations, -1, -2), identity, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(rotations), 1.0)
    angles = np.arccos(np.clip((np.trace(rotations, axis1=-2, axis2=-1) - 1) / 2, -1, 1))
    assert (angles <= limits[None] + 1e-9).all() and angles[:, 2].max() > 0
    np.testing.assert_allclose(matrices[..., :3, 3], 0.0)


def _sphere(subdivisions=3):
    import pymeshlab

    meshes = pymeshlab.MeshSet()
    meshes.create_sphere(subdiv=subdivisions)
    mesh = meshes.current_mesh()
    return np.asarray(mesh.vertex_matrix(), dtype=float), np.asarray(mesh.face_matrix(), dtype=np.int64)


@pytest.mark.skipif(importlib.util.find_spec("pymeshlab") is None, reason="pymeshlab is not installed")
def test_decimation_keeps_vertices_on_original_vertices():
    vertices, faces = _sphere()
    new_vertices, new_faces, source_index, distance = source.decimate_part(vertices, faces, len(faces) // 4)
    assert len(new_faces) <= len(faces) // 4 + 2 and len(new_vertices) < len(vertices)
    assert distance < 1e-9
    np.testing.assert_allclose(vertices[source_index], new_vertices, atol=1e-9)


def test_closest_points_on_triangles_inside_on_an_edge_and_at_a_corner():
    vertices = np.array([[0.0, 0, 0], [1.0, 0, 0], [0.0, 1, 0], [5.0, 5, 5], [6.0, 5, 5], [5.0, 6, 5]])
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    points = np.array([[0.2, 0.3, 0.5], [0.5, -1.0, 0.0], [2.0, 0.0, 0.0]])
    triangle, barycentric, distance = source.closest_points_on_triangles(points, vertices, faces)
    np.testing.assert_array_equal(triangle, [0, 0, 0])
    np.testing.assert_allclose(barycentric, [[0.5, 0.2, 0.3], [0.5, 0.5, 0.0], [0.0, 1.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(distance, [0.5, 1.0, 1.0])


def _two_spheres():
    sphere_vertices, sphere_faces = _sphere()
    vertices = np.vstack([sphere_vertices, sphere_vertices + [3.0, 0, 0]])
    faces = np.vstack([sphere_faces, sphere_faces + len(sphere_vertices)])
    return vertices, faces, np.repeat([0, 1], len(sphere_vertices))


@pytest.mark.skipif(importlib.util.find_spec("pymeshlab") is None, reason="pymeshlab is not installed")
def test_decimations_made_on_a_reference_shape_carry_over_to_another_shape_with_exact_rows():
    vertices, faces, part_ids = _two_spheres()
    weights = np.column_stack([np.arange(len(vertices)), np.ones(len(vertices))]).astype(float)
    stretched = vertices * [1.0, 2.0, 0.5]  # the body being dressed; the reference is `vertices`
    variants = source.MeshVariants()
    out = source.vary_parts(stretched, faces, part_ids, ["a", "b"], weights, vertices, variants, "decimate",
                            np.random.default_rng(0))
    new_vertices, new_faces, new_parts, new_weights, levels = out
    assert set(levels) == {"a", "b"} and len(new_faces) < len(faces)
    rows = weights / weights.sum(axis=1, keepdims=True)
    original = np.round(new_weights[:, 0] / new_weights[:, 1]).astype(int)  # the row names its vertex
    np.testing.assert_array_equal(new_vertices, stretched[original])
    np.testing.assert_allclose(new_weights, rows[original], rtol=1e-12)
    np.testing.assert_array_equal(new_parts, part_ids[original])
    assert (new_parts[new_faces] == new_parts[new_faces[:, :1]]).all()  # no face straddles two parts
    assert len(variants.cache) == 2


@pytest.mark.skipif(importlib.util.find_spec("pymeshlab") is None, reason="pymeshlab is not installed")
def test_remeshed_parts_follow_another_shape_and_interpolate_the_rows():
    vertices, faces, part_ids = _two_spheres()
    # rows linear in the position: interpolation on the (flat) triangles reproduces them exactly
    first = (vertices[:, 0] + 1.5) / 6.0
    weights = np.column_stack([first, 1 - first])
    stretched = vertices * [1.0, 2.0, 0.5]
    variants = source.MeshVariants()
    out = source.vary_parts(stretched, faces, part_ids, ["a", "b"], weights, vertices, variants, "remesh",
                            np.random.default_rng(1))
    new_vertices, new_faces, new_parts, new_weights, levels = out
    assert set(levels) == {"a", "b"} and len(new_faces) != len(faces)
    np.testing.assert_allclose(new_weights.sum(axis=1), 1.0)
    # the new vertices on the stretched shape are the stretched reference points they were bound to
    on_reference = new_vertices / [1.0, 2.0, 0.5]
    np.testing.assert_allclose(new_weights[:, 0], (on_reference[:, 0] + 1.5) / 6.0, atol=1e-9)
    radius = np.linalg.norm(on_reference - np.where(new_parts[:, None] == 1, [3.0, 0, 0], 0.0), axis=1)
    assert np.abs(radius - 1.0).max() < 0.05  # still on the unit spheres (up to the facets)
    assert (new_parts[new_faces] == new_parts[new_faces[:, :1]]).all()


class TinyRig:
    """A stand-in for `source.RigModel`: a box body of 8 vertices plus 2 helper vertices, two bones."""

    rig = "tiny"
    bone_names = ["root", "upper"]
    parents = np.array([-1, 0])
    part_names = ["body"]
    local_change_labels = []

    def __init__(self):
        corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 2)], dtype=float)
        self.rest = np.vstack([corners, [[5.0, 5, 5], [6.0, 6, 6]]])  # the last two are helpers
        self.faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                               [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
        upper = self.rest[:, 2] / 2
        self.weights = np.column_stack([1 - upper, upper])
        self.weights[8:] = [0.3, 0.7]
        self.parts = np.array([0] * 8 + [-1, -1])
        self.reference_rest = self.rest
        self.variants = source.MeshVariants()

    def body(self, phenotype, local_changes, deltas):
        heads = np.array([[0.5, 0.5, 0.0], [0.5, 0.5, 1.0]])
        tails = np.array([[0.5, 0.5, 1.0], [0.5, 0.5, 2.0]])
        transforms = deltas.copy()
        transforms[:, :, :3, 3] = heads[None] - np.einsum("kbij,bj->kbi", deltas[:, :, :3, :3], heads)
        return self.rest.copy(), heads, tails, transforms


def test_a_built_character_round_trips_with_rows_summing_to_one(tmp_path, monkeypatch):
    asset_folder = tmp_path / "base" / "clothes" / "tiny"
    binding = source.parse_mhclo(write_asset(asset_folder))
    faces = np.array([[0, 1, 2]])
    asset = source.Asset("clothes", source.SUIT, "clothes/tiny", binding, faces)
    monkeypatch.setattr(source, "choose_assets", lambda assets, rng: [asset])
    monkeypatch.setattr(source, "MAKEHUMAN_TO_ANNY", np.eye(3))
    rig = TinyRig()
    character = source.make_character(rig, {}, np.random.default_rng(0), frames=3, identifier="anny/tiny/0")
    path = tmp_path / "tiny.npz"
    save_character(character, path)
    loaded = load_character(path)
    assert loaded.n_vertices == 8 + 3  # helpers dropped, asset added
    assert loaded.part_names == ["body", "clothes/tiny"]
    np.testing.assert_array_equal(loaded.part_ids, [0] * 8 + [1] * 3)
    np.testing.assert_allclose(loaded.weights.sum(axis=1), 1.0, atol=1e-6)
    # the asset's first vertex: the barycentric combination of body rows 0, 1, 2
    np.testing.assert_allclose(loaded.weights[8], 0.5 * rig.weights[0] + 0.25 * rig.weights[1]
                               + 0.25 * rig.weights[2], atol=1e-6)
    np.testing.assert_allclose(loaded.weights[9], rig.weights[3], atol=1e-6)  # pinned to body vertex 3
    assert loaded.pose_matrices.shape == (3, 2, 4, 4) and loaded.meta["assets"] == ["clothes/tiny"]
    assert max(np.ptp(loaded.vertices, axis=0)) == pytest.approx(1.0)
    # in the unit box, the "upper" bone still turns about its own head: its vertices keep their distance
    head = loaded.heads[1]
    upper_only = np.flatnonzero(loaded.weights[:8, 1] == 1.0)
    for frame in range(loaded.n_frames):
        posed = loaded.posed_vertices(frame)
        np.testing.assert_allclose(np.linalg.norm(posed[upper_only] - head, axis=1),
                                   np.linalg.norm(loaded.vertices[upper_only] - head, axis=1), atol=1e-9)
        assert np.abs(posed[upper_only] - loaded.vertices[upper_only]).max() > 1e-3
    np.testing.assert_allclose(loaded.faces[-1], [8, 9, 10])


def test_body_list_is_deterministic_and_a_limit_spreads_over_the_rigs():
    full = source.body_list(0)
    assert len(full) == sum(source.RIGS.values()) and full == source.body_list(0)
    smoke = source.body_list(0, limit=5)
    assert {rig for rig, _ in smoke} == set(source.RIGS) and len(smoke) == 5


def _anny_ready():
    """anny importable and its model data for the game_engine rig already built (no multi-minute build)."""
    if importlib.util.find_spec("anny") is None:
        return False
    cache = Path(os.environ.get("CAGENET_ANNY_CACHE", "out/sources/anny/anny_cache"))
    return any(cache.glob("v*/*.safetensors"))


needs_anny = pytest.mark.skipif(not _anny_ready(), reason="anny or its built model cache is missing")
ASSETS = source.DEFAULT_ASSETS


@pytest.fixture(scope="module")
def game_engine():
    cache = Path(os.environ.get("CAGENET_ANNY_CACHE", "out/sources/anny/anny_cache"))
    return source.RigModel("game_engine", cache)


@needs_anny
def test_anny_skinning_matrices_reproduce_annys_posed_body(game_engine):
    rng = np.random.default_rng(1)
    deltas = source.random_rotations(source.pose_limits(game_engine.bone_names, game_engine.parents), 2, rng)
    phenotype = source.sample_phenotype(rng)
    rest, heads, tails, transforms = game_engine.body(phenotype, {}, deltas)
    posed = game_engine.posed_by_anny(phenotype, {}, deltas)
    ours = blend_points(rest, game_engine.weights, transforms[1])
    size = np.ptp(rest, axis=0).max()
    assert np.abs(ours - posed[1]).max() < 1e-6 * size
    np.testing.assert_allclose(game_engine.weights.sum(axis=1), 1.0)


@needs_anny
@pytest.mark.skipif(not (ASSETS / "base" / "clothes").is_dir(), reason="MakeHuman assets are missing")
def test_anny_dressed_body_wears_its_garments_on_the_body(game_engine):
    from scipy.spatial import cKDTree

    suit = source.load_asset(ASSETS / "base/clothes/male_casualsuit01/male_casualsuit01.mhclo", "clothes")
    hair = source.load_asset(ASSETS / "base/hair/bob01/bob01.mhclo", "hair")
    rest, _, _, _ = game_engine.body(source.sample_phenotype(np.random.default_rng(2)), {},
                                     np.tile(np.eye(4), (1, len(game_engine.bone_names), 1, 1)))
    vertices, faces, part_ids, part_names, weights, _ = source.dress_body(
        rest, game_engine.weights, game_engine.faces, game_engine.parts, game_engine.part_names, [suit, hair])
    body = vertices[part_ids == 0]
    height = np.ptp(body[:, 2])
    for part in (part_names.index("clothes/male_casualsuit01"), part_names.index("hair/bob01")):
        distance, _ = cKDTree(body).query(vertices[part_ids == part])
        assert np.median(distance) < 0.02 * height, part_names[part]
    np.testing.assert_allclose(weights.sum(axis=1), 1.0)


def test_fetch_links_the_assets_and_installs_anny_only_when_missing(tmp_path, monkeypatch):
    write_asset(tmp_path / "assets" / "base" / "clothes" / "tiny")
    monkeypatch.setattr(source, "DEFAULT_ASSETS", tmp_path / "assets")
    commands = []

    def run(command, **kwargs):
        commands.append(command)
        return type("Finished", (), {"returncode": 0})()

    monkeypatch.setattr(source.subprocess, "run", run)
    monkeypatch.setattr(source, "anny_installed", lambda: True)
    root = source.fetch(tmp_path / "downloads", log=lambda message: None)
    assert root == tmp_path / "downloads" / "anny" and (root / "anny_cache").is_dir()
    assert (root / "makehuman_assets" / "base" / "clothes").is_dir() and commands == []
    monkeypatch.setattr(source, "anny_installed", lambda: False)
    assert source.fetch(tmp_path / "downloads", log=lambda message: None) == root
    assert [c[-1] for c in commands][0] == f"anny=={source.ANNY_VERSION}" and "--no-deps" in commands[0]
    assert all("--constraint" in c for c in commands) and "warp-lang" not in " ".join(commands[1])
    pins = (root / "constraints.txt").read_text().split()
    assert [p.split("==")[0] for p in pins] == ["torch", "numpy"]


def test_phenotype_ages_come_from_the_range_asked_for():
    rng = np.random.default_rng(3)
    adult = [source.sample_phenotype(rng)["age"] for _ in range(200)]
    assert min(adult) >= source.ADULT_AGES[0] and max(adult) <= source.ADULT_AGES[1]
    young = [source.sample_phenotype(rng, (0.0, 0.25))["age"] for _ in range(200)]
    assert min(young) >= 0.0 and max(young) <= 0.25 and np.ptp(young) > 0.2
    for bad in ((0.5, 0.2), (-0.1, 0.3), (0.2, 1.5)):
        with pytest.raises(ValueError, match="ages"):
            source.sample_phenotype(rng, bad)


def test_young_bodies_are_a_source_of_their_own_on_the_adults_rigs():
    from training.data.sources import anny_young

    bodies = source.body_list(0, rigs=anny_young.RIGS)
    assert len(bodies) == sum(anny_young.RIGS.values()) == 96
    assert {rig for rig, _ in source.body_list(0, limit=4, rigs=anny_young.RIGS)} == set(source.RIGS)
    band = anny_young.BAND
    assert (band.source, band.folder, band.ages) == ("anny_young", "anny_young", anny_young.AGES)
    assert band.stream != source.Band().stream  # its draws differ from the adult body of the same number
    assert band.tag and not source.Band().tag  # and so do its file names, which name characters in training
    assert source.Band().rigs == source.RIGS and source.Band().ages == source.ADULT_AGES


@needs_anny
@pytest.mark.skipif(not (ASSETS / "base" / "clothes").is_dir(), reason="MakeHuman assets are missing")
def test_a_young_body_has_a_larger_head_for_its_height(game_engine):
    from cagenet_engine import SEGMENT_LABELS
    from training.data.seglabels import character_labels

    assets = source.load_assets(ASSETS)
    shares = {}
    for ages in ((0.0, 0.0), (0.8, 0.8)):
        character = source.make_character(game_engine, assets, np.random.default_rng(5), ages=ages, frames=1)
        assert character.meta["phenotype"]["age"] == ages[0]
        labels = character_labels(character)
        assert labels.humanoid
        z = character.vertices[:, 2]
        head = z[labels.vertex_labels == SEGMENT_LABELS.index("head")]
        shares[ages[0]] = np.ptp(head) / np.ptp(z)
    assert shares[0.0] > 1.4 * shares[0.8]  # a toddler's head is about a quarter of its height
