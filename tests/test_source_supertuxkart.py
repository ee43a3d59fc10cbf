"""SuperTuxKart source: SP mesh reader on files this test writes, DEP-5 licences, the unweighted rule,
fetch/build on a tiny .deb, and the real package when it is extracted under out/ (skipped otherwise)."""

import json
import math
import shutil
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest

from training.data.character import load_character
from training.data.sources import supertuxkart as stk
from training.data.spm import SpmError, read_spm

REAL_ROOT = Path(__file__).resolve().parents[1] / "out" / "sources" / "stk"


# ------------------------------------------------------------------------------------------------
# a writer of SP meshes, following the layout in training.data.spm (Blender-space input)


def _swap(points):
    return np.asarray(points, dtype=np.float64)[..., [0, 2, 1]]


def _lrs(location, quaternion_wxyz=(1.0, 0.0, 0.0, 0.0), scale=(1.0, 1.0, 1.0)):
    """Blender loc/quat/scale -> the 10 floats the STK exporter writes."""
    w, x, y, z = quaternion_wxyz
    return [location[0], location[2], location[1], -x, -z, -y, w, scale[0], scale[2], scale[1]]


def _text(value):
    data = value.encode()
    return struct.pack("<B", len(data)) + data


def _pack_normal(vector):
    total = 0
    for i, v in enumerate(vector):
        v = min(1.0, max(-1.0, v))
        part = int(v * 511.0 + 0.5) if v > 0 else int(v * 512.0 - 0.5)
        total |= (part & 1023) << (10 * i)
    return struct.pack("<I", total)


def write_spm(path, buffers, materials, armatures=None, bind_frame=0, colours=False, tangents=False):
    """buffers: dicts with positions (v,3) Blender space, triangles (t,3) outward in Blender space,
    material, and for skinned files joints (v,4) / weights (v,4). armatures: dicts with names,
    parents, used, rest_inverse (J, lrs tuple args), frames {number: [lrs args per joint]}."""
    skinned = armatures is not None
    out = bytearray(b"SP")
    out += struct.pack("<B", 1 << 3 | (1 if skinned else 2))
    out += struct.pack("<B", 1 | (2 if colours else 0) | (4 if tangents else 0))
    out += struct.pack("<6f", *([0.0] * 6))
    out += struct.pack("<H", len(materials))
    for first, second in materials:
        out += _text(first) + _text(second)
    out += struct.pack("<HH", 1, len(buffers))
    for buffer in buffers:
        positions = _swap(buffer["positions"])
        triangles = np.asarray(buffer["triangles"])[:, ::-1]
        out += struct.pack("<IIH", len(positions), triangles.size, buffer["material"])
        uv_one, uv_two = (bool(t) for t in materials[buffer["material"]])
        for i, position in enumerate(positions):
            out += struct.pack("<3f", *position)
            out += _pack_normal((0.0, 1.0, 0.0))
            if colours:
                out += struct.pack("<B", 128) if i % 2 else struct.pack("<4B", 255, 10, 20, 30)
            if uv_one:
                out += struct.pack("<2e", 0.25, 0.5)
                if uv_two:
                    out += struct.pack("<2e", 0.5, 0.75)
                if tangents:
                    out += _pack_normal((1.0, 0.0, 0.0))
            if skinned:
                out += struct.pack("<4h", *buffer["joints"][i]) + struct.pack("<4e", *buffer["weights"][i])
        index_format = "<H" if len(positions) > 255 else "<B"
        for index in triangles.reshape(-1):
            out += struct.pack(index_format, int(index))
    if skinned:
        out += struct.pack("<BH", len(armatures), bind_frame)
        for armature in armatures:
            out += struct.pack("<HH", armature["used"], len(armature["names"]))
            for name in armature["names"]:
                out += _text(name)
            for args in armature["rest_inverse"]:
                out += struct.pack("<10f", *_lrs(*args))
            out += struct.pack(f"<{len(armature['parents'])}h", *armature["parents"])
            out += struct.pack("<H", len(armature["frames"]))
            for number in sorted(armature["frames"]):
                out += struct.pack("<H", number)
                for args in armature["frames"][number]:
                    out += struct.pack("<10f", *_lrs(*args))
    Path(path).write_bytes(bytes(out))


def _box(low, high):
    """Closed box: 8 corners (Blender space) and 12 outward triangles."""
    (x0, y0, z0), (x1, y1, z1) = low, high
    corners = np.array([[x, y, z] for x in (x0, x1) for y in (y0, y1) for z in (z0, z1)], dtype=np.float64)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    triangles = [t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))]
    return corners, np.array(triangles, dtype=np.int64)


def _quarter_turn_z(fraction=1.0):
    angle = fraction * math.pi / 2
    return (math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2))


def _two_bone_file(path, colours=False):
    """A body box weighted to bones 'Hips' (root) and 'Arm' (child at (0,0,1)), a kart box with no
    weight, and a second armature 'Kart' (root that never moves). Arm turns 90 degrees about z from
    frame 0 to frame 10; Hips rises by 0.5 at frame 10."""
    body, body_triangles = _box((-0.5, -0.5, 0.0), (0.5, 0.5, 2.0))
    kart, kart_triangles = _box((-1.0, -1.0, -0.5), (1.0, 1.0, 0.0))
    upper = body[:, 2] > 1.0
    body_joints = np.where(upper[:, None], [[1, 0, -1, -1]], [[0, -1, -1, -1]])
    body_weights = np.where(upper[:, None], [[0.75, 0.25, 0, 0]], [[1.0, 0, 0, 0]])
    buffers = [
        {"positions": body, "triangles": body_triangles, "material": 0, "joints": body_joints,
         "weights": body_weights},
        {"positions": kart, "triangles": kart_triangles, "material": 1,
         "joints": np.full((8, 4), -1), "weights": np.zeros((8, 4))},
    ]
    driver = {
        "names": ["Hips", "Arm", "Spare"], "parents": [-1, 0, 1], "used": 2,
        "rest_inverse": [((0, 0, 0),), ((0, 0, -1),), ((0, 0, -1.5),)],
        "frames": {
            0: [((0, 0, 0),), ((0, 0, 1),), ((0, 0, 0.5),)],
            10: [((0, 0, 0.5),), ((0, 0, 1), _quarter_turn_z()), ((0, 0, 0.5),)],
        },
    }
    kart_armature = {"names": ["Kart"], "parents": [-1], "used": 1, "rest_inverse": [((0, 0, 0),)],
                     "frames": {0: [((0, 0, 0),)], 10: [((0, 0, 0),)]}}
    write_spm(path, buffers, [("body.png", ""), ("", "")], [driver, kart_armature], colours=colours)
    return body, kart


# ------------------------------------------------------------------------------------------------
# reader


@pytest.mark.parametrize("colours", [False, True])
def test_round_trip_geometry_weights_and_armature(tmp_path, colours):
    body, kart = _two_bone_file(tmp_path / "a.spm", colours=colours)
    spm = read_spm(tmp_path / "a.spm")
    assert spm.skinned and spm.has_normals and spm.has_colours == colours
    assert [b.material for b in spm.buffers] == [0, 1]
    np.testing.assert_allclose(spm.buffers[0].positions, body, atol=1e-6)
    np.testing.assert_allclose(spm.buffers[1].positions, kart, atol=1e-6)
    _, triangles = _box((0, 0, 0), (1, 1, 1))
    np.testing.assert_array_equal(spm.buffers[0].triangles, triangles)
    np.testing.assert_allclose(spm.buffers[0].normals, [[0, 0, 1]] * 8, atol=1e-3)  # STK's y is z
    assert spm.buffers[0].weights[body[:, 2] > 1][0].tolist() == [0.75, 0.25, 0, 0]
    assert spm.buffers[1].joints.max() == -1
    driver, kart_armature = spm.armatures
    assert driver.names == ["Hips", "Arm", "Spare"] and driver.parents.tolist() == [-1, 0, 1]
    assert driver.n_used == 2 and kart_armature.names == ["Kart"]
    assert driver.frame_numbers.tolist() == [0, 10]
    np.testing.assert_allclose(driver.inverse_rest[1][:3, 3], [0, 0, -1], atol=1e-6)


def test_skinning_matrices_turn_and_interpolate(tmp_path):
    _two_bone_file(tmp_path / "a.spm")
    spm = read_spm(tmp_path / "a.spm")
    np.testing.assert_allclose(spm.skinning_matrices(0), np.tile(np.eye(4), (3, 1, 1)), atol=1e-6)
    # at frame 10 Hips is lifted by 0.5 and Arm turned 90 degrees about z (Blender's up) about (0,0,1)
    arm = spm.skinning_matrices(10)[1]
    point = np.array([1.0, 0.0, 1.0, 1.0])
    np.testing.assert_allclose(arm @ point, [0.0, 1.0, 1.5, 1.0], atol=1e-6)
    # frame 5: halfway, 45 degrees (slerp) and 0.25 up (lerp)
    half = spm.skinning_matrices(5)[1] @ point
    np.testing.assert_allclose(half, [math.sqrt(0.5), math.sqrt(0.5), 1.25, 1.0], atol=1e-6)
    # frames past the end clamp
    np.testing.assert_allclose(spm.skinning_matrices(99), spm.skinning_matrices(10), atol=1e-12)


def test_reader_rejects_bad_files(tmp_path):
    with pytest.raises(SpmError, match="does not start with 'SP'"):
        read_spm(b"XX\x09\x01")
    _two_bone_file(tmp_path / "a.spm")
    data = (tmp_path / "a.spm").read_bytes()
    with pytest.raises(SpmError, match="truncated"):
        read_spm(data[:-7])
    with pytest.raises(SpmError, match="3 bytes left"):
        read_spm(data + b"\0\0\0")
    with pytest.raises(SpmError, match="version 2"):
        read_spm(data[:2] + bytes([2 << 3 | 1]) + data[3:])
    with pytest.raises(SpmError, match="space partitioned"):
        read_spm(data[:2] + bytes([1 << 3 | 0]) + data[3:])


# ------------------------------------------------------------------------------------------------
# one file -> Character, and the unweighted rule


def test_character_z_up_weights_and_unweighted_rule(tmp_path):
    _two_bone_file(tmp_path / "a.spm")
    character = stk.load_spm_character(tmp_path / "a.spm", relative_path="karts/a/a.spm")
    assert character.bone_names == ["Hips", "Arm", "Spare", "Kart"]
    assert character.parents.tolist() == [-1, 0, 1, -1]
    np.testing.assert_allclose(character.weights.sum(axis=1), 1.0, atol=1e-6)
    # the kart box (8 vertices, second part) had no weight: it goes to 'Kart', the root that never
    # moves, not to 'Hips', which rises at frame 10
    assert character.unweighted.tolist() == [False] * 8 + [True] * 8
    assert np.all(character.weights[8:, 3] == 1.0)
    assert character.carries_weight.tolist() == [True, True, False, True]
    assert character.importer_deform.tolist() == [True, True, False, True]
    # z is up: the body's top (z = 2) is the top of the unit box, and triangles stay outward
    top = character.vertices[:8][:, 2].max()
    assert top == pytest.approx(character.vertices[:, 2].max())
    assert character.meta["signed_volume"] > 0
    heads_world = (character.heads - character.world_to_unit[:3, 3]) / character.world_to_unit[0, 0]
    np.testing.assert_allclose(heads_world[:2], [[0, 0, 0], [0, 0, 1]], atol=1e-6)
    # sampled frames reproduce LBS with the file's own matrices
    frame = int(np.flatnonzero(character.pose_frame == 10)[0])
    posed = character.posed_vertices(frame)
    world = np.linalg.inv(character.world_to_unit)
    posed_world = posed @ world[:3, :3].T + world[:3, 3]
    body, _ = _box((-0.5, -0.5, 0.0), (0.5, 0.5, 2.0))
    lower = body[:, 2] < 1.0
    np.testing.assert_allclose(posed_world[:8][lower], body[lower] + [0, 0, 0.5], atol=1e-5)
    np.testing.assert_allclose(posed_world[8:], _box((-1, -1, -0.5), (1, 1, 0))[0], atol=1e-5)
    assert character.n_frames >= stk.MIN_FRAMES - 5  # whole frames of 0..10, deduplicated
    assert character.action_names == ["animation"]


def test_kart_actions_name_the_frame_ranges(tmp_path):
    (tmp_path / "kart.xml").write_text(
        '<kart name="T" model-file="t.spm"><animations left="0" straight="5" right="10" '
        'start-winning="-1"/></kart>'
    )
    expected = [("left", 0, 4), ("straight", 5, 9), ("right", 10, None)]
    assert stk.kart_actions(tmp_path / "kart.xml") == expected
    _two_bone_file(tmp_path / "t.spm")
    character = stk.load_spm_character(tmp_path / "t.spm", actions=stk.kart_actions(tmp_path / "kart.xml"),
                                       frames_per_action=2)
    assert character.action_names == ["left", "straight", "right"]
    assert character.pose_action.tolist() == sorted(character.pose_action.tolist())
    assert set(character.pose_action.tolist()) == {0, 1, 2}


def test_render_writes_a_png(tmp_path):
    _two_bone_file(tmp_path / "a.spm")
    character = stk.load_spm_character(tmp_path / "a.spm")
    stk.render([("rest", character, None), ("posed", character, character.n_frames - 1)],
               tmp_path / "a.png", columns=2)
    assert (tmp_path / "a.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# ------------------------------------------------------------------------------------------------
# licences

COPYRIGHT = """\
Format: https://www.debian.org/doc/packaging-manuals/copyright-format/1.0/
Upstream-Name: Tiny

Files: *
Copyright: 2006-2022 Team
License: GPL-3+

Files:
 data/karts/tux/*
 data/karts/t?x2/kart.spm
Copyright:
 2015 Artist One <one@example.org>
 2016 Artist Two
License: CC-BY-SA-3.0
Comment: remade in 2016

Files: data/karts/tux/tux_icon.png data/odd/a\\*b.spm
Copyright: 2010 Someone
License: GPL-2

License: GPL-2
 The full text
 .
 of the licence.
"""


def test_copyright_paragraphs_and_last_match_wins():
    paragraphs = stk.read_copyright(COPYRIGHT)
    assert [p["licence"] for p in paragraphs] == ["GPL-3+", "CC-BY-SA-3.0", "GPL-2"]
    assert paragraphs[1]["files"] == ["data/karts/tux/*", "data/karts/t?x2/kart.spm"]
    assert paragraphs[1]["copyright"] == "2015 Artist One <one@example.org>\n2016 Artist Two"
    assert stk.licence_of(paragraphs, "data/karts/tux/tux.spm")["licence"] == "CC-BY-SA-3.0"
    assert stk.licence_of(paragraphs, "data/karts/tux/sub/dir/x.spm")["licence"] == "CC-BY-SA-3.0"
    assert stk.licence_of(paragraphs, "data/karts/tux/tux_icon.png")["licence"] == "GPL-2"
    assert stk.licence_of(paragraphs, "data/karts/tax2/kart.spm")["licence"] == "CC-BY-SA-3.0"
    assert stk.licence_of(paragraphs, "data/karts/taax2/kart.spm")["licence"] == "GPL-3+"
    assert stk.licence_of(paragraphs, "data/odd/a*b.spm")["licence"] == "GPL-2"
    assert stk.licence_of(paragraphs, "data/odd/axb.spm")["licence"] == "GPL-3+"
    with pytest.raises(ValueError, match="no Files paragraph"):
        stk.licence_of(paragraphs[1:], "data/tracks/x.spm")


def test_copyright_errors_name_the_line():
    with pytest.raises(ValueError, match="no License"):
        stk.read_copyright("Files: a\nCopyright: x\n")
    with pytest.raises(ValueError, match="neither"):
        stk.read_copyright("Files: a\nthis line is broken\nLicense: MIT\n")


@pytest.mark.parametrize("licence, allowed", [
    ("CC-BY-SA-3.0", True), ("CC-BY-4.0", True), ("CC0", True), ("CC0-1.0", True), ("public-domain", True),
    ("CC-BY-SA", True), ("CC-BY-4.0 and CC-BY-3.0", True), ("GPL-2+ OR CC-BY-SA", True),
    ("CC-BY-SA-3.0 or GPL-3 or GPL-2", True), ("GPL", False), ("GPL-3+", False),
    ("GPL and CC-BY-SA", False), ("MIT", False), ("CC-BY-NC-3.0", False),
])
def test_redistributable(licence, allowed):
    assert stk.redistributable(licence) is allowed


# ------------------------------------------------------------------------------------------------
# which files, families, fetch + build on a tiny package


def _tiny_tree(base):
    data = base / stk.DATA_DIR
    (data / "karts" / "tux").mkdir(parents=True)
    (data / "library" / "stklib_tuxDance_a").mkdir(parents=True)
    (data / "karts" / "tux" / "kart.xml").write_text(
        '<kart name="Tux" model-file="tux.spm"><animations left="0" straight="5"/></kart>')
    _two_bone_file(data / "karts" / "tux" / "tux.spm")
    _two_bone_file(data / "karts" / "tux" / "tail.spm")
    _two_bone_file(data / "library" / "stklib_tuxDance_a" / "dance.spm")
    write_spm(data / "karts" / "tux" / "wheel.spm",
              [{"positions": _box((0, 0, 0), (1, 1, 1))[0], "triangles": _box((0, 0, 0), (1, 1, 1))[1],
                "material": 0}], [("", "")])
    copyright_file = base / stk.COPYRIGHT_FILE
    copyright_file.parent.mkdir(parents=True)
    copyright_file.write_text(COPYRIGHT.replace("data/odd/a\\*b.spm", "data/library/stklib_tuxDance_a/*"))
    return data


def test_character_files_and_families(tmp_path):
    data = _tiny_tree(tmp_path)
    assert stk.skinned_files(data) == ["karts/tux/tail.spm", "karts/tux/tux.spm",
                                       "library/stklib_tuxDance_a/dance.spm"]
    characters, skipped = stk.character_files(data)
    assert characters == ["karts/tux/tux.spm", "library/stklib_tuxDance_a/dance.spm"]
    assert "not the kart.xml model-file" in skipped["karts/tux/tail.spm"]
    assert stk.character_id("karts/tux/tux.spm") == "stk/tux/tux"
    karts = ["sara_the_racer", "sara_the_wizard", "tux", "wilber"]
    assert stk.family_key("karts/tux/tux.spm", karts) == "stk/tux"
    assert stk.family_key("tracks/endcutscene/EndingTux.spm", karts) == "stk/tux"
    assert stk.family_key("library/stklib_wilbertSecurity_a/x_main.spm", karts) == "stk/wilber"
    assert stk.family_key("karts/sara_the_wizard/sara.spm", karts) == "stk/sara"
    assert stk.family_key("tracks/ancient_colosseum_labyrinth/Sara.spm", karts) == "stk/sara"
    assert stk.family_key("library/stklib_redCrab_a/crab.spm", karts) == "stk/stklib_redCrab_a"


@pytest.mark.skipif(shutil.which("dpkg-deb") is None, reason="needs dpkg-deb")
def test_fetch_extracts_once_and_build_follows_licences(tmp_path):
    package = tmp_path / "package"
    _tiny_tree(package)
    (package / "DEBIAN").mkdir()
    (package / "DEBIAN" / "control").write_text(
        "Package: supertuxkart-data\nVersion: 1.0\nArchitecture: all\nMaintainer: t <t@t>\nDescription: t\n")
    downloads = tmp_path / "downloads"
    (downloads / "debs").mkdir(parents=True)
    deb = downloads / "debs" / "supertuxkart-data_1.0_all.deb"
    subprocess.run(["dpkg-deb", "-Zgzip", "--build", str(package), str(deb)], check=True, capture_output=True)
    messages = []
    root = stk.fetch(downloads, messages.append)
    assert (root / stk.DATA_DIR / "karts" / "tux" / "tux.spm").is_file()
    assert (root / stk.DATA_DIR / "karts" / "tux" / "kart.xml").is_file()
    assert not (root / stk.DATA_DIR / "karts" / "tux" / "wheel.png").exists()
    messages.clear()
    assert stk.fetch(downloads, messages.append) == root
    assert messages == [f"{deb.name}: already extracted in {root}"]

    cache = tmp_path / "cache"
    entries = stk.build(root, cache, seed=0, limit=None, log=messages.append)
    by_id = {e["id"]: e for e in entries}
    assert list(by_id) == ["stk/tux/tux", "stk/stklib_tuxDance_a/dance"]
    tux, dance = by_id["stk/tux/tux"], by_id["stk/stklib_tuxDance_a/dance"]
    assert tux["status"] == "ok" and tux["licence"] == "CC-BY-SA-3.0" and tux["family"] == "stk/tux"
    assert tux["copyright"].startswith("2015 Artist One")
    assert dance["status"] == "failed" and "GPL-2" in dance["reason"] and dance["cache_file"] is None
    character = load_character(cache / tux["cache_file"])
    assert character.meta["licence"] == "CC-BY-SA-3.0" and character.meta["source"] == "stk"
    assert character.action_names == ["left", "straight"]
    assert tux["n_unweighted"] == 8 and tux["n_bones"] == 4
    json.dumps(entries)  # index entries are plain JSON
    # resumable: the second build reads the cache file back
    messages.clear()
    again = stk.build(root, cache, seed=0, limit=1, log=messages.append)
    assert again[0]["cache_file"] == tux["cache_file"] and any(": cached in" in m for m in messages)


# ------------------------------------------------------------------------------------------------
# the real package (only when fetched and extracted under out/)

real = pytest.mark.skipif(not (REAL_ROOT / ".extracted").is_file(),
                          reason="supertuxkart-data not extracted under out/sources/stk")


@real
def test_real_package_files_and_tux():
    data = REAL_ROOT / stk.DATA_DIR
    assert len(stk.skinned_files(data)) == 59
    characters, skipped = stk.character_files(data)
    assert len(characters) + len(skipped) == 59 and "karts/tux/tux.spm" in characters
    paragraphs = stk.read_copyright((REAL_ROOT / stk.COPYRIGHT_FILE).read_text(encoding="utf-8"))
    assert stk.licence_of(paragraphs, "data/karts/tux/tux.spm")["licence"] == "CC-BY-SA-3.0"
    assert stk.licence_of(paragraphs, "data/karts/suzanne/suzanne.spm")["licence"] == "GPL"
    tux = stk.load_spm_character(data / "karts/tux/tux.spm",
                                 actions=stk.kart_actions(data / "karts/tux/kart.xml"))
    assert tux.n_vertices == 2962 and tux.n_bones == 16
    np.testing.assert_allclose(tux.weights.sum(axis=1), 1.0, atol=1e-6)
    assert tux.meta["signed_volume"] > 0
    # the driver sits above the kart: his head bone is above 90% of the vertices, the kart's root
    # bone near the floor, and he sits on the symmetry plane x = 0
    head, car = tux.heads[tux.bone_names.index("Head")], tux.heads[tux.bone_names.index("Car")]
    assert head[2] > np.quantile(tux.vertices[:, 2], 0.9) and car[2] < np.quantile(tux.vertices[:, 2], 0.1)
    assert abs(head[0]) < 1e-6
    assert tux.action_names[:3] == ["left", "straight", "right"]
