"""Wild and pose augmentations (training.data.augment) keep the ground-truth correspondence exactly."""

import numpy as np
import pytest
from synthetic_characters import box, two_bone_character

from training.data.augment import (
    WildMesh,
    duplicate_vertices,
    flip_faces,
    internal_copies,
    jitter_vertices,
    merge_parts,
    pose_character,
    random_wild,
    split_patches,
    stylise_character,
    triangle_soup,
)
from training.data.character import blend_points


def _assert_correspondence(original, mesh, position_tolerance=0.0):
    """Every output vertex sits where its source vertex is, and every output face spans the corners
    of its source face."""
    np.testing.assert_allclose(mesh.vertices, original.vertices[mesh.source_vertex], atol=position_tolerance)
    source_corners = np.sort(original.faces[mesh.source_face], axis=1)
    output_corners = np.sort(mesh.source_vertex[mesh.faces], axis=1)
    np.testing.assert_array_equal(output_corners, source_corners)
    assert mesh.part_ids.shape == (len(mesh.vertices),) and mesh.faces.max() < len(mesh.vertices)


@pytest.fixture
def mesh():
    return WildMesh.from_character(two_bone_character())


def test_triangle_soup_gives_every_face_its_own_vertices(mesh):
    soup = triangle_soup(mesh)
    assert len(soup.vertices) == 3 * len(mesh.faces)
    assert len(np.unique(soup.faces)) == soup.faces.size
    _assert_correspondence(mesh, soup)


def test_flip_faces_reverses_about_half(mesh):
    flipped = flip_faces(mesh, np.random.default_rng(0))
    reversed_rows = (flipped.faces != mesh.faces).any(axis=1)
    assert 0.3 < reversed_rows.mean() < 0.7
    np.testing.assert_array_equal(flipped.faces[reversed_rows], mesh.faces[reversed_rows][:, ::-1])
    _assert_correspondence(mesh, flipped)


def test_jitter_moves_vertices_by_about_sigma(mesh):
    jittered = jitter_vertices(mesh, np.random.default_rng(1), sigma=0.01)
    displacement = jittered.vertices - mesh.vertices
    assert 0.005 < displacement.std() < 0.015
    _assert_correspondence(mesh, jittered, position_tolerance=0.1)


def test_split_patches_cuts_into_separate_parts(mesh):
    patches = split_patches(mesh, np.random.default_rng(2), n_patches=6)
    assert len(np.unique(patches.part_ids)) == 6
    assert len(patches.vertices) > len(mesh.vertices)  # border vertices are duplicated
    for part in np.unique(patches.part_ids):  # no face uses vertices of two patches
        inside = patches.part_ids[patches.faces]
        assert ((inside == part).all(axis=1) | (inside != part).all(axis=1)).all()
    _assert_correspondence(mesh, patches)


def test_duplicate_vertices_adds_coincident_copies(mesh):
    duplicated = duplicate_vertices(mesh, np.random.default_rng(3), fraction=0.3)
    added = len(duplicated.vertices) - len(mesh.vertices)
    assert added > 0
    assert np.isin(np.arange(len(mesh.vertices), len(duplicated.vertices)), duplicated.faces).any()
    _assert_correspondence(mesh, duplicated)


def test_internal_copies_lie_inside_the_part(mesh):
    body_only = WildMesh.from_arrays(*box((-0.2, -0.1, -0.5), (0.2, 0.1, 0.5), subdivisions=1))
    copied = internal_copies(body_only, np.random.default_rng(4), n_copies=1, depth=0.01)
    inner = copied.vertices[len(body_only.vertices):]
    assert len(inner) == len(body_only.vertices)
    assert (np.abs(inner) < np.array([0.2, 0.1, 0.5]) - 1e-4).all()  # strictly inside the box
    moved = np.linalg.norm(inner - body_only.vertices, axis=1)
    np.testing.assert_allclose(moved, 0.01, atol=1e-12)
    _assert_correspondence(body_only, copied, position_tolerance=0.0125)
    assert len(np.unique(copied.part_ids)) == 2
    _assert_correspondence(mesh, internal_copies(mesh, np.random.default_rng(5), n_copies=2), 0.01)


def test_merge_parts_keeps_geometry(mesh):
    merged = merge_parts(mesh)
    assert (merged.part_ids == 0).all()
    _assert_correspondence(mesh, merged)


@pytest.mark.parametrize("seed", range(12))
def test_random_wild_compositions_keep_the_ground_truth(seed):
    character = two_bone_character()
    original = WildMesh.from_character(character)
    wild = random_wild(original, np.random.default_rng(seed), probability=0.6)
    _assert_correspondence(original, wild, position_tolerance=0.05)
    target = character.weights[wild.source_vertex]
    np.testing.assert_allclose(target.sum(axis=1), 1.0, atol=1e-6)


def test_pose_augmentation_moves_mesh_and_bones_together():
    character = two_bone_character()
    rest_vertices, rest_heads, rest_tails = pose_character(character, 0)
    np.testing.assert_allclose(rest_vertices, character.vertices, atol=1e-12)
    np.testing.assert_allclose(rest_heads, character.heads, atol=1e-12)
    vertices, heads, tails = pose_character(character, 1)
    bend = character.pose_matrices[1, 1]
    hat = character.part_ids == 1
    np.testing.assert_allclose(vertices[hat], character.vertices[hat] @ bend[:3, :3].T, atol=1e-12)
    np.testing.assert_allclose(tails[1], bend[:3, :3] @ character.tails[1], atol=1e-12)
    np.testing.assert_allclose(heads[0], character.heads[0], atol=1e-12)  # the lower bone did not move
    np.testing.assert_allclose(vertices, character.posed_vertices(1), atol=1e-12)
    with pytest.raises(ValueError, match="frame must be"):
        pose_character(character, 2)


def test_blend_points_validates_shapes():
    with pytest.raises(ValueError, match="weights must be"):
        blend_points(np.zeros((3, 3)), np.zeros((3, 2)), np.zeros((3, 4, 4)))


def test_bad_arguments_raise(mesh):
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="fraction"):
        flip_faces(mesh, rng, fraction=1.5)
    with pytest.raises(ValueError, match="sigma"):
        jitter_vertices(mesh, rng, sigma=-1)
    with pytest.raises(ValueError, match="n_patches"):
        split_patches(mesh, rng, n_patches=0)
    with pytest.raises(ValueError, match="faces index"):
        WildMesh.from_arrays(np.zeros((3, 3)), np.array([[0, 1, 3]]))


def test_stylised_proportions_shorten_the_leg_and_grow_the_head_with_the_skeleton():
    from cagenet_engine.specification import SEGMENT_LABELS
    from training.data import augment

    character = two_bone_character()
    # the lower bone as a leg chain's top (along +z from its head at z=-0.5), the upper as the head
    labels = np.array([SEGMENT_LABELS.index("upper_leg"), SEGMENT_LABELS.index("head")])
    vertices, heads, tails, (head, arm, leg) = stylise_character(character, labels, np.random.default_rng(4))
    assert augment.STYLISED_HEAD_SCALE[0] <= head <= augment.STYLISED_HEAD_SCALE[1]
    assert augment.STYLISED_LEG_LENGTH[0] <= leg <= augment.STYLISED_LEG_LENGTH[1]
    assert augment.STYLISED_ARM_LENGTH[0] <= arm <= augment.STYLISED_ARM_LENGTH[1]
    # the leg is shortened along its axis about its head, and the head bone rides on it, grown
    np.testing.assert_allclose(heads[0], character.heads[0])
    np.testing.assert_allclose(heads[1], [0.0, 0.0, -0.5 + 0.5 * leg], atol=1e-12)
    # (its children inherit the leg's map too: here the head grows and is shortened along z with the leg)
    np.testing.assert_allclose(tails[1] - heads[1], [0.0, 0.0, head * leg * 0.5], atol=1e-12)
    # a vertex on the lower bone alone only moves along the leg's axis; the hat (upper bone) grows
    on_lower = np.flatnonzero(character.weights[:, 0] == 1.0)[0]
    moved = vertices[on_lower] - character.vertices[on_lower]
    assert abs(moved[0]) < 1e-12 and abs(moved[1]) < 1e-12
    hat = character.part_ids == 1
    assert np.ptp(vertices[hat, 0]) == pytest.approx(head * np.ptp(character.vertices[hat, 0]))
    # the same draws give the same character; an unlabelled skeleton is not moved
    again = stylise_character(character, labels, np.random.default_rng(4))[0]
    np.testing.assert_array_equal(again, vertices)
    still = stylise_character(character, np.array([-1, -1]), np.random.default_rng(4))[0]
    np.testing.assert_allclose(still, character.vertices, atol=1e-12)
    with pytest.raises(ValueError, match="bone_labels must have shape"):
        stylise_character(character, labels[:1], np.random.default_rng(4))


def test_bulk_stylisation_reshapes_the_torso_and_carries_what_hangs_from_it_at_its_own_size():
    from cagenet_engine.specification import SEGMENT_LABELS
    from training.data import augment

    character = two_bone_character()
    # the lower bone as the torso (axis +z from z=-0.5), the upper as a hand hanging from it at z=0
    labels = np.array([SEGMENT_LABELS.index("torso"), SEGMENT_LABELS.index("hand")])
    plain = stylise_character(character, labels, np.random.default_rng(4))
    vertices, heads, tails, drawn = stylise_character(character, labels, np.random.default_rng(4), bulk=True)
    # the first three draws are those without bulk, then torso width, torso length, hand, foot
    assert drawn[:3] == plain[3] and len(drawn) == 7
    width, length, hand, foot = drawn[3:]
    limits_of = (augment.STYLISED_TORSO_WIDTH, augment.STYLISED_TORSO_LENGTH, augment.STYLISED_HAND_SCALE,
                 augment.STYLISED_FOOT_SCALE)
    for value, limits in zip(drawn[3:], limits_of, strict=True):
        assert limits[0] <= value <= limits[1]
    # the torso bone stretches along its axis about its head
    np.testing.assert_allclose(heads[0], character.heads[0])
    np.testing.assert_allclose(tails[0], [0.0, 0.0, -0.5 + 0.5 * length], atol=1e-12)
    # a vertex on the torso alone is widened across the axis and stretched along it
    on_lower = np.flatnonzero(character.weights[:, 0] == 1.0)[0]
    expected = character.vertices[on_lower] * [width, width, 1.0]
    expected[2] = -0.5 + length * (character.vertices[on_lower, 2] + 0.5)
    np.testing.assert_allclose(vertices[on_lower], expected, atol=1e-12)
    # the hand rides on its joint, scaled by its own factor only, not by the torso's width
    np.testing.assert_allclose(heads[1], [0.0, 0.0, -0.5 + 0.5 * length], atol=1e-12)
    np.testing.assert_allclose(tails[1] - heads[1], [0.0, 0.0, hand * 0.5], atol=1e-12)
    hat = character.part_ids == 1
    assert np.ptp(vertices[hat, 0]) == pytest.approx(hand * np.ptp(character.vertices[hat, 0]))
    # without a stylised copy to reshape, the option is refused
    from training import config

    with pytest.raises(ValueError, match="--stylised-variants"):
        config.parse(["seg", "--stylise-bulk"])
