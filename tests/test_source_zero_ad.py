"""0 A.D. source: PMD/PSA round trips, skeleton depth-first order, prop weights, the real package when
extracted under out/sources/0ad (skipped otherwise)."""

import shutil
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest

from training.data import pmd
from training.data.sources import zero_ad

REAL = Path(__file__).resolve().parents[1] / "out" / "sources" / "0ad" / "public"

SKELETON_XML = """<?xml version='1.0'?>
<skeletons>
  <standard_skeleton id="Tiny" title="Tiny">
    <bone name="hip">
      <bone name="spine"><bone name="head"><bone name="helmet"/></bone></bone>
      <bone name="leg_L"/>
    </bone>
    <bone name="loose"/>
  </standard_skeleton>
  <skeleton target="Tiny"><bone name="ignored"/></skeleton>
</skeletons>"""


def _quaternion_z(angle):
    return np.array([0.0, 0.0, np.sin(angle / 2), np.cos(angle / 2)])


def _tiny_model():
    """A 5-bone chain (hip, spine, head, helmet, leg_L, loose) body: a box around the chain, y up."""
    corners = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (0.0, 3.0) for z in (-0.3, 0.3)], np.float32)
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    bones = np.full((8, 4), pmd.NO_BONE, np.uint8)
    weights = np.zeros((8, 4), np.float32)
    bones[:, 0] = np.where(corners[:, 1] > 1.5, 2, 0)
    bones[:, 1] = 1
    weights[:, :2] = [0.75, 0.25]
    translations = np.array([[0, 1, 0], [0, 2, 0], [0, 2.8, 0], [0, 3.2, 0], [0.3, 1, 0], [0, 0, 0]],
                            np.float32)
    rotations = np.tile(np.array([0, 0, 0, 1], np.float32), (6, 1))
    rotations[2] = _quaternion_z(np.pi / 2)
    props = [pmd.PropPoint("root", np.zeros(3), np.array([0, 0, 0, 1.0]), pmd.NO_BONE),
             pmd.PropPoint("helmet", np.array([0.0, 0.1, 0.0]), np.array([0, 0, 0, 1.0]), 2)]
    return pmd.Model(corners, np.tile([0, 1, 0], (8, 1)).astype(np.float32),
                     np.zeros((8, 2, 2), np.float32), bones, weights, faces, translations, rotations, props)


def test_pmd_round_trip():
    model = _tiny_model()
    data = pmd.write_pmd(model)
    back = pmd.read_pmd(data)
    assert back.version == 4 and back.n_bones == 6 and back.uvs.shape == (8, 2, 2)
    np.testing.assert_array_equal(back.positions, model.positions)
    np.testing.assert_array_equal(back.faces, model.faces)
    np.testing.assert_array_equal(back.blend_bones, model.blend_bones)
    np.testing.assert_array_equal(back.rest_rotations, model.rest_rotations)
    assert [(p.name, p.bone) for p in back.prop_points] == [("root", 255), ("helmet", 2)]
    np.testing.assert_allclose(back.prop_point("helmet").translation, [0, 0.1, 0], atol=1e-7)
    with pytest.raises(pmd.PMDError, match="truncated"):
        pmd.read_pmd(data[:-5])
    with pytest.raises(pmd.PMDError, match="PSMD"):
        pmd.read_pmd(b"XXXX" + data[4:])


def test_rest_matrix_is_translation_times_rotation():
    model = _tiny_model()
    rest = model.rest_matrices()
    np.testing.assert_allclose(rest[2][:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(rest[2][:3, 3], [0, 2.8, 0], atol=1e-6)


def test_psa_round_trip():
    translations = np.arange(2 * 3 * 3, dtype=np.float32).reshape(2, 3, 3)
    rotations = np.tile(np.array([0, 0, 0, 1], np.float32), (2, 3, 1))
    animation = pmd.Animation("walk", 40.0, translations, rotations)
    back = pmd.read_psa(pmd.write_psa(animation))
    assert back.name == "walk" and back.frame_length == 40.0
    np.testing.assert_array_equal(back.translations, translations)
    np.testing.assert_allclose(back.matrices(1)[2][:3, 3], translations[1, 2])


def test_skeleton_bones_are_depth_first():
    (skeleton,) = zero_ad.parse_skeletons(SKELETON_XML)
    assert skeleton.id == "Tiny"
    assert skeleton.bone_names == ["hip", "spine", "head", "helmet", "leg_L", "loose"]
    assert skeleton.parents.tolist() == [-1, 0, 1, 2, 0, -1]
    with pytest.raises(zero_ad.ZeroADError, match="not valid XML"):
        zero_ad.parse_skeletons("<skeletons><bone>", "broken.xml")


def test_match_skeleton_tie_breaks():
    chain = _tiny_model()
    chain.rest_translations = np.array([[0, y, 0] for y in range(6)], np.float32)
    chain.rest_rotations = np.tile(np.array([0, 0, 0, 1], np.float32), (6, 1))
    right = zero_ad.Skeleton("Chain", "chain.xml", list("abcdef"), np.array([-1, 0, 1, 2, 3, 4]))
    star = zero_ad.Skeleton("Star", "star.xml", list("abcdef"), np.array([-1, 0, 0, 0, 0, 0]))
    machine = zero_ad.Skeleton("Bow", "bow.xml", list("abcdef"), np.array([-1, 0, 1, 2, 3, 4]))
    # both lie along the bones' y axes: the shorter links win; a machine's skeleton only when alone
    assert zero_ad.match_skeleton(chain, [star, machine, right]) is right
    assert zero_ad.match_skeleton(chain, [machine]) is machine
    # a word shared by mesh and skeleton names decides first
    assert zero_ad.match_skeleton(chain, [right, star], name="skeletal/star_fish") is star
    assert zero_ad.match_skeleton(chain, [zero_ad.Skeleton("x", "x.xml", ["a"], np.array([-1]))]) is None


def _art_folder(tmp_path):
    """A tiny art/ tree: one body with a helmet prop actor (a cube) on its "helmet" prop point."""
    art = tmp_path / "art"
    (art / "skeletons").mkdir(parents=True)
    (art / "skeletons" / "tiny.xml").write_text(SKELETON_XML)
    (art / "meshes" / "skeletal").mkdir(parents=True)
    (art / "meshes" / "props").mkdir(parents=True)
    (art / "meshes" / "skeletal" / "tiny_body.dae.cached.pmd").write_bytes(pmd.write_pmd(_tiny_model()))
    cube = _tiny_model()
    cube.positions = cube.positions * 0.2
    cube.rest_translations = np.zeros((0, 3), np.float32)
    cube.rest_rotations = np.zeros((0, 4), np.float32)
    cube.blend_bones[:] = pmd.NO_BONE
    cube.prop_points = []
    (art / "meshes" / "props" / "cube.dae.cached.pmd").write_bytes(pmd.write_pmd(cube))
    cape = _tiny_model()  # skinned on the body's skeleton: keeps its weights
    cape.positions = cape.positions + np.float32([0, 0, -0.5])
    cape.blend_bones[:, 0], cape.blend_weights[:, :2] = 1, [0.5, 0.5]
    (art / "meshes" / "props" / "cape.dae.cached.pmd").write_bytes(pmd.write_pmd(cape))
    (art / "actors" / "props").mkdir(parents=True)
    (art / "actors" / "props" / "cape.xml").write_text(
        '<actor version="1"><group><variant><mesh>props/cape.dae</mesh></variant></group></actor>')
    (art / "actors" / "units").mkdir(parents=True)
    (art / "variants").mkdir(parents=True)
    (art / "actors" / "props" / "helmet.xml").write_text(
        '<actor version="1"><group><variant><mesh>props/cube.dae</mesh></variant></group></actor>')
    (art / "variants" / "plain.xml").write_text(
        '<variant frequency="1" name="plain"><animations>'
        '<animation file="tiny/walk.dae" name="Walk"/></animations></variant>')
    model = _tiny_model()
    translations = np.stack([model.rest_translations, model.rest_translations + np.float32([1, 0, 0])])
    walk = pmd.Animation("walk", 40.0, translations, np.stack([model.rest_rotations] * 2))
    (art / "animation" / "tiny").mkdir(parents=True)
    (art / "animation" / "tiny" / "walk.dae.cached.psa").write_bytes(pmd.write_psa(walk))
    (art / "actors" / "units" / "soldier.xml").write_text(
        '<actor version="1"><group><variant><mesh>skeletal/tiny_body.dae</mesh><props>'
        '<prop actor="props/helmet.xml" attachpoint="helmet"/>'
        '<prop actor="props/cape.xml" attachpoint="root"/>'
        '<prop actor="props/helmet.xml" attachpoint="nowhere"/></props></variant></group>'
        '<group><variant file="plain.xml"/><variant name="never" frequency="0">'
        '<props><prop actor="" attachpoint="helmet"/></props></variant></group></actor>')
    return tmp_path


def test_prop_is_weighted_one_on_its_prop_point_bone(tmp_path):
    root = _art_folder(tmp_path)
    chosen, models = zero_ad.select_units(root, seed=0, log=lambda message: None)
    assert [identifier for identifier, _, _ in chosen] == ["0ad/units/soldier"]
    _, unit, skeleton = chosen[0]
    character = zero_ad.build_character(unit, models, skeleton, relative_path="art/actors/units/soldier.xml")
    assert character.part_names == ["body:skeletal/tiny_body", "helmet:props/cube", "root:props/cape"]
    helmet, cape = character.part_ids == 1, character.part_ids == 2
    assert helmet.sum() == 8 and character.part_rigid_bone.tolist() == [-1, 2, -1]
    np.testing.assert_allclose(character.weights[helmet, 2], 1.0)
    np.testing.assert_allclose(character.weights[cape][:, 1], 1.0)  # 0.5 + 0.5 on bone 1
    np.testing.assert_allclose(character.weights.sum(axis=1), 1.0, atol=1e-6)
    assert any("no prop point 'nowhere'" in note for note in character.meta["notes"])
    # the helmet cube (centre (0, 0.3, 0)) hangs at head rest (90 degrees about z) * (0, 0.1, 0)
    cache = character.world_to_unit
    head_game = np.linalg.inv(cache) @ np.append(character.heads[2], 1.0)
    np.testing.assert_allclose(head_game[:3], [0, 2.8, 0], atol=1e-9)
    centre_game = (np.linalg.inv(cache) @ np.append(character.vertices[helmet].mean(axis=0), 1.0))[:3]
    np.testing.assert_allclose(centre_game, [-0.1 - 0.3, 2.8, 0.0], atol=1e-6)
    # y up in the file is z up in the cache; bone names and parents from the skeleton XML
    assert np.ptp(character.vertices[:, 2]) == pytest.approx(1.0)
    assert character.bone_names[4] == "leg_L" and character.parents.tolist() == [-1, 0, 1, 2, 0, -1]
    assert character.carries_weight.tolist() == [True, True, True, False, False, False]
    # frame 0 of the walk is the rest pose, frame 1 moves every bone by +1 along the file's x
    assert character.action_names == ["tiny/walk"] and character.pose_frame.tolist() == [0.0, 1.0]
    np.testing.assert_allclose(character.posed_vertices(0), character.vertices, atol=1e-9)
    shift = character.posed_vertices(1) - character.vertices
    np.testing.assert_allclose(shift, np.tile([cache[0, 0], 0, 0], (len(shift), 1)), atol=1e-9)
    entries = zero_ad.build(root, tmp_path / "cache", seed=0, limit=None, log=lambda message: None)
    assert entries[0]["status"] == "ok" and entries[0]["family"] == "0ad/skeletal/tiny_body"
    assert (tmp_path / "cache" / entries[0]["cache_file"]).is_file()


@pytest.mark.skipif(not (REAL / ".extracted").is_file(),
                    reason="0ad-data not extracted under out/sources/0ad")
def test_real_hoplite_assembles_with_shield_and_helmet():
    from training.data.seglabels import character_labels

    art = REAL / "art"
    skeletons = zero_ad.load_skeletons(art / "skeletons")
    models = zero_ad._Models(art)
    actor = "units/athenians/infantry_spearman_b.xml"
    unit = zero_ad.ActorLibrary(art).resolve(actor, np.random.default_rng(0))
    assert unit.mesh.startswith("skeletal/")
    skeleton = zero_ad.match_skeleton(models.model(unit.mesh), skeletons, unit.mesh)
    assert skeleton.id == "Biped" and len(skeleton.bone_names) == 46
    character = zero_ad.build_character(unit, models, skeleton, relative_path=actor)
    np.testing.assert_allclose(character.weights.sum(axis=1), 1.0, atol=1e-5)
    names = " ".join(character.part_names)
    assert "shield_arm:" in names and "helmet:" in names and "weapon_R:" in names
    shield_part = next(i for i, name in enumerate(character.part_names) if name.startswith("shield_arm:"))
    assert character.part_rigid_bone[shield_part] == character.bone_names.index("shield_arm")
    # facing -y with the left hand at +x; the body's triangles enclose positive volume
    foot = character.bone_names.index("foot_L")
    toes = character.vertices[character.weights[:, foot] > 0.5, 1] - character.heads[foot, 1]
    assert -toes.min() > toes.max() and character.heads[character.bone_names.index("hand_L"), 0] > 0
    assert not any("flipped" in note for note in character.meta["notes"])
    assert character_labels(character).humanoid
    # a sampled frame moves the rigid shield rigidly: its vertices keep their distances
    assert character.n_frames > 0
    shield = character.vertices[character.part_ids == shield_part]
    posed = character.posed_vertices(character.n_frames - 1)[character.part_ids == shield_part]
    np.testing.assert_allclose(np.linalg.norm(posed - posed[0], axis=1),
                               np.linalg.norm(shield - shield[0], axis=1), atol=1e-5)
    assert np.abs(posed - shield).max() > 1e-3


@pytest.mark.skipif(shutil.which("dpkg-deb") is None, reason="needs dpkg-deb to build a tiny package")
def test_fetch_extracts_a_tiny_package_once(tmp_path):
    tree = tmp_path / "tree"
    (tree / "DEBIAN").mkdir(parents=True)
    (tree / "DEBIAN" / "control").write_text(
        "Package: 0ad-data\nVersion: 0.0.1-1\nArchitecture: all\nMaintainer: test <t@t>\nDescription: t\n")
    doc = tree / "usr/share/doc/0ad-data"
    doc.mkdir(parents=True)
    (doc / "copyright").write_text("Files: *\nLicense: CC-BY-SA-3.0\n")
    public = tree / "usr/share/games/0ad/mods/public"
    public.mkdir(parents=True)
    with zipfile.ZipFile(public / "public.zip", "w") as archive:
        archive.writestr("art/LICENSE.txt", "Wildfire Games")
        archive.writestr("art/skeletons/tiny.xml", SKELETON_XML)
        archive.writestr("art/textures/skip.dds", "not needed")
    downloads = tmp_path / "downloads"
    downloads.mkdir()
    subprocess.run(["dpkg-deb", "--build", str(tree), str(downloads / "0ad-data_0.0.1-1_all.deb")],
                   check=True, capture_output=True)
    messages = []
    root = zero_ad.fetch(downloads, messages.append)
    assert (root / "art/skeletons/tiny.xml").read_text() == SKELETON_XML
    assert (root / "copyright").read_text().startswith("Files: *")
    assert not (root / "art/textures").exists() and not (downloads / "0ad" / "deb").exists()
    assert zero_ad.fetch(downloads, messages.append) == root
    assert messages[-1].endswith("already extracted")
