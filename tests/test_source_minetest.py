"""The Blitz3D reader and the Minetest source: a tiny .b3d this test writes, and the 13 shared mobs
when the shared folder is present (skipped otherwise)."""

import struct

import numpy as np
import pytest

from training.data.b3d import B3DFormatError, read_b3d
from training.data.build import default_data_dir
from training.data.character import load_character
from training.data.seglabels import character_labels
from training.data.sources import minetest


def _chunk(tag, body):
    return tag + struct.pack("<i", len(body)) + body


def _node(name, position, rotation, *children, scale=(1.0, 1.0, 1.0)):
    head = name.encode() + b"\0" + struct.pack("<10f", *position, *scale, *rotation)
    return _chunk(b"NODE", head + b"".join(children))


def _bone(pairs):
    return _chunk(b"BONE", b"".join(struct.pack("<if", v, w) for v, w in pairs))


def _keys(flags, keys):
    body = struct.pack("<i", flags)
    for frame, *values in keys:
        body += struct.pack("<i", frame) + struct.pack(f"<{len(values)}f", *values)
    return _chunk(b"KEYS", body)


def _mesh(vertices, triangles):
    vrts = struct.pack("<3i", 0, 1, 2) + b"".join(struct.pack("<5f", *v, 0.0, 0.0) for v in vertices)
    tris = struct.pack("<i", -1) + b"".join(struct.pack("<3i", *t) for t in triangles)
    return _chunk(b"MESH", struct.pack("<i", -1) + _chunk(b"VRTS", vrts) + _chunk(b"TRIS", tris))


HALF_TURN = (np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4), 0.0)  # stored (w,x,y,z): 90 degrees about y


def _tiny_b3d():
    """A y-up column of two tetrahedra: vertices 0-3 on bone 'lower' (at the origin), 4-7 on 'upper'
    (at y=2; raw weights sum to 2, vertex 7 has none). 'upper' turns a quarter about y by frame 10."""
    vertices = [(0, 0, 0), (1, 0, 0), (0, 0, 1), (0, 1, 0), (0, 2, 0), (1, 2, 0), (0, 2, 1), (0, 3, 0.5)]
    tetrahedron = [(0, 1, 2), (0, 3, 1), (0, 2, 3), (1, 3, 2)]  # outward, as in the mobs
    triangles = tetrahedron + [tuple(i + 4 for i in t) for t in tetrahedron]
    upper = _node("upper", (0, 2, 0), (1, 0, 0, 0), _bone([(4, 2.0), (5, 2.0), (6, 2.0)]),
                  _keys(4, [(1, 1, 0, 0, 0), (10, *HALF_TURN)]))
    lower = _node("lower", (0, 0, 0), (1, 0, 0, 0), _bone([(0, 1.0), (1, 1.0), (2, 1.0), (3, 1.0)]),
                  _keys(1, [(1, 0, 0, 0), (10, 0, 0, 0)]), upper)
    root = _node("body", (0, 0, 0), (1, 0, 0, 0), _mesh(vertices, triangles),
                 _chunk(b"ANIM", struct.pack("<iif", 0, 10, 25.0)), lower)
    return _chunk(b"BB3D", struct.pack("<i", 1) + _chunk(b"XXXX", b"ignored!") + root)


def test_reader_parses_nodes_mesh_bones_and_keys():
    parsed = read_b3d(_tiny_b3d())
    assert [n.name for n in parsed.nodes] == ["body", "lower", "upper"]
    assert [n.parent for n in parsed.nodes] == [-1, 0, 1]
    assert list(parsed.bones()) == [1, 2]
    assert parsed.meshes[0].vertices.shape == (8, 3) and parsed.meshes[0].triangles.shape == (8, 3)
    assert parsed.animation == (10, 25.0)
    np.testing.assert_array_equal(parsed.nodes[2].bone_vertices, [4, 5, 6])
    np.testing.assert_array_equal(parsed.nodes[2].rotation_keys[0], [1.0, 10.0])
    assert parsed.key_frame_range() == (1.0, 10.0)
    np.testing.assert_allclose(parsed.global_matrices()[2][:3, 3], [0, 2, 0])


def test_reader_errors_say_what_is_wrong():
    with pytest.raises(B3DFormatError, match="not a Blitz3D file"):
        read_b3d(b"glTF" + bytes(20))
    data = _tiny_b3d()
    with pytest.raises(B3DFormatError, match="claims .* bytes"):
        read_b3d(data[:-40])
    bad_bone = _chunk(b"BB3D", struct.pack("<i", 1) + _node(
        "body", (0, 0, 0), (1, 0, 0, 0), _mesh([(0, 0, 0), (1, 0, 0), (0, 1, 0)], [(0, 1, 2)]),
        _node("b", (0, 0, 0), (1, 0, 0, 0), _bone([(7, 1.0)]))))
    with pytest.raises(B3DFormatError, match="weights vertex 7 but the mesh has 3"):
        read_b3d(bad_bone)


def test_character_from_tiny_b3d(tmp_path):
    path = tmp_path / "tiny.b3d"
    path.write_bytes(_tiny_b3d())
    character = minetest.load_b3d_character(path, relative_path="minetest_mobs/test/tiny.b3d")
    assert character.bone_names == ["lower", "upper"]
    np.testing.assert_array_equal(character.parents, [-1, 0])
    np.testing.assert_allclose(character.weights.sum(axis=1), 1.0, atol=1e-6)
    np.testing.assert_array_equal(character.unweighted, [False] * 7 + [True])
    np.testing.assert_allclose(character.weights[7], [0.0, 1.0])  # copied from its nearest vertex
    assert character.carries_weight.all()
    # y up -> z up: the upper bone's head sits above the lower one's; the box is the unit box
    assert character.heads[1, 2] - character.heads[0, 2] == pytest.approx(2 / 3)
    np.testing.assert_allclose(np.ptp(character.vertices, axis=0).max(), 1.0)
    assert character.meta["signed_volume"] > 0  # the reflection's reversed winding is undone
    # frame 10: 'upper' has turned a quarter about the vertical; file +x of its head goes to file +z
    # (Blitz3D rotates by the stored quaternion's conjugate), which is z-up +y
    last = int(np.flatnonzero(character.pose_frame == 10.0)[0])
    posed = character.posed_vertices(last)
    scale = character.world_to_unit[0, 0]
    np.testing.assert_allclose(posed[5] - posed[4], [0.0, scale, 0.0], atol=1e-6)
    np.testing.assert_allclose(posed[:4], character.vertices[:4], atol=1e-9)  # 'lower' does not move
    first = int(np.flatnonzero(character.pose_frame == 1.0)[0])
    np.testing.assert_allclose(character.posed_vertices(first), character.vertices, atol=1e-9)

    entries = minetest.build(tmp_path, tmp_path / "cache", seed=0, limit=None, log=lambda message: None)
    assert entries == []  # no minetest_mobs/ folder under tmp_path: nothing to build


def test_build_is_resumable_and_refuses_unlicensed_files(tmp_path, monkeypatch):
    pack = tmp_path / "minetest_mobs" / "test"
    pack.mkdir(parents=True)
    (pack / "tiny.b3d").write_bytes(_tiny_b3d())
    monkeypatch.setitem(minetest.FILES, "minetest_mobs/test/tiny.b3d", ("CC0-1.0", "a tester"))
    (pack / "unknown.b3d").write_bytes(_tiny_b3d())
    messages = []
    entries = minetest.build(tmp_path, tmp_path / "cache", seed=0, limit=None, log=messages.append)
    by_id = {e["id"]: e for e in entries}
    assert by_id["minetest_mobs/test/unknown.b3d"]["status"] == "failed"
    entry = by_id["minetest_mobs/test/tiny.b3d"]
    assert entry["status"] == "ok" and entry["licence"] == "CC0-1.0" and entry["generated"] is False
    assert entry["family"] == "minetest_mobs/test:lower,upper"
    assert load_character(tmp_path / "cache" / entry["cache_file"]).n_vertices == 8
    again = minetest.build(tmp_path, tmp_path / "cache", seed=0, limit=None, log=messages.append)
    assert again == entries and "tiny.b3d: cached" in messages[-2]


ROOT = default_data_dir()
REAL = pytest.mark.skipif(not (ROOT / minetest.PACK).is_dir(), reason=f"{ROOT / minetest.PACK} is not here")


@REAL
def test_the_files_and_the_licence_table_agree():
    assert minetest.find_files(ROOT) == sorted(minetest.FILES)
    for relative_path, (_, authors) in minetest.FILES.items():
        licence_text = (ROOT / relative_path).parent.joinpath("license.txt").read_text()
        name = relative_path.rsplit("/", 1)[1]
        assert name in licence_text
        assert authors.split(";")[0].split(" and ")[0] in licence_text


@REAL
@pytest.mark.parametrize("relative_path", sorted(minetest.FILES))
def test_real_mob_loads_and_poses_sensibly(relative_path):
    character = minetest.load_b3d_character(ROOT / relative_path, relative_path=relative_path)
    np.testing.assert_allclose(character.weights.sum(axis=1), 1.0, atol=1e-5)
    assert character.carries_weight.sum() >= 5 and character.n_frames >= 8
    assert character.meta["signed_volume"] > 0
    # weighted bones' heads lie near the vertices they dominate (the rotation convention's check)
    dominant = character.weights.argmax(axis=1)
    gaps = [np.linalg.norm(character.vertices[dominant == b] - character.heads[b], axis=1).min()
            for b in np.unique(dominant)]
    assert np.median(gaps) < 0.2
    # LBS of every sampled frame: the mesh keeps its size and its edges stay near their lengths
    edges = np.concatenate([character.faces[:, pair] for pair in ([0, 1], [1, 2], [2, 0])])
    rest = np.linalg.norm(np.subtract(*character.vertices[edges.T]), axis=1)
    edges, rest = edges[rest > 1e-4], rest[rest > 1e-4]
    for frame in range(character.n_frames):
        posed = character.posed_vertices(frame)
        assert 0.7 < np.ptp(posed, axis=0).max() < 1.5
        stretch = np.abs(np.linalg.norm(np.subtract(*posed[edges.T]), axis=1) / rest - 1)
        assert np.median(stretch) < 0.02 and np.percentile(stretch, 95) < 0.5
    assert character_labels(character).vertex_labels.shape == (character.n_vertices,)


@REAL
def test_z_up_conversion_is_not_a_mirror():
    """The cow faces +y (mouth ahead of the tail) with z up, so its left is up x forward = -x."""
    cow = minetest.load_b3d_character(ROOT / "minetest_mobs/mobs_animal/mobs_cow.b3d")
    head = dict(zip(cow.bone_names, cow.heads, strict=True))
    assert head["Mouth"][1] > head["Tail"][1] and head["Head"][2] > head["Front Left Leg"][2]
    assert head["Front Left Leg"][0] < 0 < head["Front Right Leg"][0]
    assert head["Rear Left Leg"][0] < 0 < head["Rear Right Leg"][0]
