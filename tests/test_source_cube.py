"""The IQM and MD5 readers and the Cube-engine source: a tiny .iqm and a tiny .md5mesh/.md5anim this test
writes, and the five real characters when the extracted packages are present (skipped otherwise)."""

import struct
from pathlib import Path

import numpy as np
import pytest

from training.data import iqm
from training.data.character import load_character, signed_volume, transform_points
from training.data.iqm import IQMFormatError, global_matrices, local_matrices, read_iqm
from training.data.md5 import MD5FormatError, quaternion_w, read_md5anim, read_md5mesh
from training.data.seglabels import character_labels
from training.data.sources import cube
from training.data.split import HARD_SURFACE

S = float(np.sqrt(0.5))  # sin and cos of 45 degrees: quaternions of quarter turns
ROOT_CHANNELS = (0, 0, 0, 0, 0, 0, 1, 1, 1, 1)
CHILD_CHANNELS = (0, 0, 1, 0, 0, S, S, 1, 1, 1)  # up 1, a quarter turn about z
RZ90 = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
RX90 = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])


def _rigid(rotation, translation):
    matrix = np.eye(4)
    matrix[:3, :3], matrix[:3, 3] = rotation, translation
    return matrix


# ---------------------------------------------------------------------------------------------- IQM


def _text(*names):
    """NUL-separated text starting with an empty name (offset 0), padded to 4 bytes; {name: offset}."""
    blob, offsets = b"\0", {}
    for name in names:
        offsets[name] = len(blob)
        blob += name.encode() + b"\0"
    return blob + b"\0" * (-len(blob) % 4), offsets


def _iqm(*, text=b"", meshes=(), arrays=(), num_vertexes=0, triangles=(), joints=(), poses=(), anims=(),
         frames=None, version=2, magic=iqm.MAGIC):
    """IQM bytes: the header then each array in turn. arrays: (type, format, size, values);
    joints: (name, parent, channels); poses: (parent, mask, offset, scale); anims: (name, first, count,
    rate); frames: (F,C) uint16."""
    header_size = 16 + 27 * 4
    body = bytearray()

    def place(blob):
        offset = header_size + len(body)
        body.extend(blob)
        return offset if blob else 0

    ofs_text = place(text)
    ofs_meshes = place(b"".join(struct.pack("<6I", *m) for m in meshes))
    table = b""
    for kind, fmt, size, values in arrays:
        blob = np.asarray(values, dtype=iqm._FORMATS[fmt]).tobytes()
        blob += b"\0" * (-len(blob) % 4)
        table += struct.pack("<5I", kind, 0, fmt, size, place(blob))
    ofs_arrays = place(table)
    ofs_triangles = place(np.asarray(triangles, dtype="<u4").tobytes())
    ofs_joints = place(b"".join(struct.pack("<Ii10f", n, p, *c) for n, p, c in joints))
    ofs_poses = place(b"".join(struct.pack("<iI20f", p, m, *o, *s) for p, m, o, s in poses))
    ofs_anims = place(b"".join(struct.pack("<3IfI", n, f, c, r, 0) for n, f, c, r in anims))
    frames = np.zeros((0, 0), dtype="<u2") if frames is None else np.asarray(frames, dtype="<u2")
    ofs_frames = place(frames.tobytes())
    counts = (len(text), ofs_text, len(meshes), ofs_meshes, len(arrays), num_vertexes, ofs_arrays,
              len(triangles), ofs_triangles, 0, len(joints), ofs_joints, len(poses), ofs_poses,
              len(anims), ofs_anims, frames.shape[0], frames.shape[1], ofs_frames, 0, 0, 0, 0, 0)
    return struct.pack("<16s27I", magic, version, header_size + len(body), 0, *counts) + bytes(body)


# Two tetrahedra, "body" (vertices 0-3) and "head" (4-7, 1.5 above it), outward as listed.
POSITIONS = np.array([(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1),
                      (0, 0, 1.5), (1, 0, 1.5), (0, 1, 1.5), (0, 0, 2.5)], dtype=np.float64)
TETRAHEDRON = [(0, 2, 1), (0, 1, 3), (0, 3, 2), (1, 2, 3)]
TRIANGLES = np.array(TETRAHEDRON + [tuple(i + 4 for i in t) for t in TETRAHEDRON])
# Four blend slots per vertex: vertex 3 splits between the joints, vertex 5 names the child twice
# (raw sum 200/255 on it), vertex 6 has 200/255 in all, vertex 7 no weight at all.
BLEND_INDEXES = [(0, 0, 0, 0), (0, 0, 0, 0), (0, 0, 0, 0), (0, 1, 0, 0),
                 (1, 0, 0, 0), (1, 1, 0, 0), (1, 0, 0, 0), (0, 0, 0, 0)]
BLEND_WEIGHTS = [(255, 0, 0, 0), (255, 0, 0, 0), (255, 0, 0, 0), (128, 127, 0, 0),
                 (255, 0, 0, 0), (100, 100, 55, 0), (200, 0, 0, 0), (0, 0, 0, 0)]
SKIN = np.array([(1, 0), (1, 0), (1, 0), (128 / 255, 127 / 255),
                 (0, 1), (55 / 255, 200 / 255), (0, 200 / 255), (0, 0)])
# The child's translate z (channel 2) and rotate z, w (channels 5, 6) are animated: frame 0 is the bind
# pose, frame 1 has it 2 up and unturned. Channels off the mask carry a scale that must go unused.
CHILD_MASK = (1 << 2) | (1 << 5) | (1 << 6)
CHILD_OFFSET = (0, 0, 1, 0, 0, 0, S, 1, 1, 1)
CHILD_SCALE = (5, 5, 1e-3, 5, 5, S / 1000, (1 - S) / 1000, 5, 5, 5)
FRAMES = [(0, 1000, 0), (1000, 0, 1000)]
POSES = [(-1, 0, ROOT_CHANNELS, (5,) * 10), (0, CHILD_MASK, CHILD_OFFSET, CHILD_SCALE)]


def _tiny_iqm(inward=False):
    """The model: both meshes, two joints and the animation 'walk' (2 frames)."""
    text, at = _text("body", "head", "root", "child", "walk")
    triangles = TRIANGLES[:, ::-1] if inward else TRIANGLES
    return _iqm(text=text, meshes=[(at["body"], 0, 0, 4, 0, 4), (at["head"], 0, 4, 4, 4, 4)],
                arrays=[(iqm.POSITION, 7, 3, POSITIONS), (iqm.BLENDINDEXES, 1, 4, BLEND_INDEXES),
                        (iqm.BLENDWEIGHTS, 1, 4, BLEND_WEIGHTS)],
                num_vertexes=8, triangles=triangles,
                joints=[(at["root"], -1, ROOT_CHANNELS), (at["child"], 0, CHILD_CHANNELS)],
                poses=POSES, anims=[(at["walk"], 0, 2, 10.0)], frames=FRAMES)


def _action_iqm(name="walk", poses=POSES):
    """An action file as the Cube engines keep them: the model's vertex count, meshes and triangles but
    no vertex arrays, no joints; poses, one animation and its frames."""
    text, at = _text("body", "head", name)
    return _iqm(text=text, meshes=[(at["body"], 0, 0, 4, 0, 4), (at["head"], 0, 4, 4, 4, 4)],
                num_vertexes=8, triangles=TRIANGLES, poses=poses, anims=[(at[name], 0, 2, 25.0)],
                frames=[row[:sum(bin(p[1]).count("1") for p in poses)] for row in FRAMES])


def _write(folder, name, data):
    path = Path(folder) / name
    path.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(data, str):
        path.write_text(data)
    else:
        path.write_bytes(data)
    return path


def test_iqm_reads_mesh_weights_and_joints(tmp_path):
    parsed = read_iqm(_write(tmp_path, "tiny.iqm", _tiny_iqm()))
    np.testing.assert_array_equal(parsed.positions, POSITIONS)
    np.testing.assert_array_equal(parsed.triangles, TRIANGLES)
    assert parsed.mesh_names == ["body", "head"]
    np.testing.assert_array_equal(parsed.vertex_mesh, [0, 0, 0, 0, 1, 1, 1, 1])
    assert parsed.joint_names == ["root", "child"]
    np.testing.assert_array_equal(parsed.joint_parents, [-1, 0])
    weights = parsed.skin_weights()
    np.testing.assert_allclose(weights, SKIN, atol=1e-12)
    np.testing.assert_allclose(weights.sum(axis=1), [1, 1, 1, 1, 1, 1, 200 / 255, 0], atol=1e-12)
    bind = parsed.bind_matrices()
    np.testing.assert_allclose(bind[0], np.eye(4), atol=1e-7)
    np.testing.assert_allclose(bind[1], _rigid(RZ90, (0, 0, 1)), atol=1e-7)


def test_iqm_local_and_global_matrices_compose_down_the_chain():
    # T @ R @ S: the scale acts first, in the joint's own axes
    scaled = local_matrices((1, 2, 3, 0, 0, S, S, 2, 3, 4))
    np.testing.assert_allclose(scaled, _rigid(RZ90 @ np.diag([2, 3, 4]), (1, 2, 3)), atol=1e-12)
    # an unnormalised quaternion is normalised first
    np.testing.assert_allclose(local_matrices((0, 0, 0, 0, 0, 3, 3, 1, 1, 1))[:3, :3], RZ90, atol=1e-12)
    channels = np.array([(1, 0, 0, S, 0, 0, S, 1, 1, 1), CHILD_CHANNELS])
    result = global_matrices(channels, [-1, 0])
    root = _rigid(RX90, (1, 0, 0))
    np.testing.assert_allclose(result[0], root, atol=1e-12)
    np.testing.assert_allclose(result[1], root @ _rigid(np.eye(3), (0, 0, 1)) @ _rigid(RZ90, (0, 0, 0)),
                               atol=1e-12)
    np.testing.assert_allclose(result[1][:3, 3], (1, -1, 0), atol=1e-12)  # up 1 in the root is -y
    with pytest.raises(IQMFormatError, match="does not come before"):
        global_matrices(channels, [1, -1])


def test_iqm_decodes_animation_frames(tmp_path):
    parsed = read_iqm(_write(tmp_path, "tiny.iqm", _tiny_iqm()))
    [walk] = parsed.animations
    assert walk.name == "walk" and walk.framerate == 10.0
    assert walk.frames.shape == (2, 2, 10)
    np.testing.assert_allclose(walk.frames[:, 0], [ROOT_CHANNELS] * 2, atol=1e-7)  # mask 0: the offsets
    np.testing.assert_allclose(walk.frames[0, 1], CHILD_CHANNELS, atol=1e-6)  # frame 0 is the bind pose
    np.testing.assert_allclose(walk.frames[1, 1], (0, 0, 2, 0, 0, 0, 1, 1, 1, 1), atol=1e-6)
    unmasked = [c for c in range(10) if not CHILD_MASK & (1 << c)]
    np.testing.assert_allclose(walk.frames[:, 1, unmasked],
                               np.tile(np.array(CHILD_OFFSET, dtype=np.float32)[unmasked], (2, 1)), atol=0)
    # offset + value * scale, in float32's precision of the stored scale
    assert walk.frames[1, 1, 2] == float(np.float32(1)) + 1000 * float(np.float32(1e-3))
    posed = global_matrices(walk.frames, parsed.joint_parents)
    np.testing.assert_allclose(posed[0], parsed.bind_matrices(), atol=1e-6)
    np.testing.assert_allclose(posed[1, 1], _rigid(np.eye(3), (0, 0, 2)), atol=1e-6)


def test_iqm_action_file_holds_no_mesh(tmp_path):
    parsed = read_iqm(_write(tmp_path, "walk.iqm", _action_iqm()))
    assert parsed.positions.shape == (0, 3) and parsed.triangles.shape == (0, 3)
    assert parsed.mesh_names == [] and len(parsed.vertex_mesh) == 0
    assert parsed.joint_names == [] and parsed.skin_weights().shape == (0, 0)
    np.testing.assert_array_equal(parsed.joint_parents, [-1, 0])  # from the poses
    [walk] = parsed.animations
    assert walk.name == "walk" and walk.framerate == 25.0
    np.testing.assert_allclose(walk.frames[1, 1], (0, 0, 2, 0, 0, 0, 1, 1, 1, 1), atol=1e-6)


def test_iqm_errors_say_what_is_wrong(tmp_path):
    data = _tiny_iqm()
    with pytest.raises(IQMFormatError, match="not an IQM file"):
        read_iqm(_write(tmp_path, "a.iqm", b"INTERQUAKEMODEX\0" + data[16:]))
    with pytest.raises(IQMFormatError, match="version 3"):
        read_iqm(_write(tmp_path, "b.iqm", _iqm(version=3)))
    with pytest.raises(IQMFormatError, match=f"says {len(data)} bytes, the file has {len(data) - 10}"):
        read_iqm(_write(tmp_path, "c.iqm", data[:-10]))
    with pytest.raises(IQMFormatError, match="shorter than the 124-byte header"):
        read_iqm(_write(tmp_path, "d.iqm", data[:100]))
    text, at = _text("m")
    past = _iqm(text=text, meshes=[(at["m"], 0, 0, 3, 0, 1)], num_vertexes=3,
                arrays=[(iqm.POSITION, 7, 3, POSITIONS[:3])], triangles=[(0, 1, 3)])
    with pytest.raises(IQMFormatError, match="triangle names vertex 3 of 3"):
        read_iqm(_write(tmp_path, "e.iqm", past))
    # an array whose offset points past the end of the file
    broken = bytearray(_tiny_iqm())
    struct.pack_into("<I", broken, 16 + 4 * 14, len(broken))  # ofs_joints
    with pytest.raises(IQMFormatError, match="joints .* lies outside"):
        read_iqm(_write(tmp_path, "f.iqm", bytes(broken)))
    # a blend index past the joints: refused where it carries weight, ignored in an unweighted slot
    text, at = _text("m", "root")

    def blended(indexes, weights):
        return _iqm(text=text, meshes=[(at["m"], 0, 0, 4, 0, 4)], num_vertexes=4, triangles=TETRAHEDRON,
                    arrays=[(iqm.POSITION, 7, 3, POSITIONS[:4]), (iqm.BLENDINDEXES, 1, 4, indexes),
                            (iqm.BLENDWEIGHTS, 1, 4, weights)],
                    joints=[(at["root"], -1, ROOT_CHANNELS)])

    stray = [(0, 9, 0, 0)] * 4
    assert read_iqm(_write(tmp_path, "g.iqm", blended(stray, [(255, 0, 0, 0)] * 4))).skin_weights().tolist() \
        == [[1.0]] * 4
    with pytest.raises(IQMFormatError, match="weighted blend index names joint 9 of 1"):
        read_iqm(_write(tmp_path, "h.iqm", blended(stray, [(200, 55, 0, 0)] * 4)))
    # a mesh with no joints is no skinned model
    bare = _iqm(text=text, meshes=[(at["m"], 0, 0, 4, 0, 4)], num_vertexes=4, triangles=TETRAHEDRON,
                arrays=[(iqm.POSITION, 7, 3, POSITIONS[:4])])
    with pytest.raises(IQMFormatError, match="no joints"):
        read_iqm(_write(tmp_path, "i.iqm", bare)).skin_weights()


# ---------------------------------------------------------------------------------------------- MD5
# Root 0.5 up, a quarter turn about x; child 1 up in the root's frame (so 1.5 up in the model's) with a
# quarter turn about its own z. Stored quaternions have w <= 0: the child's (x,y,z,w) is
# (-0.5, 0.5, -0.5, -0.5), the same rotation as (0.5, -0.5, 0.5, 0.5) = qx(90) * qz(90).
CHILD_ROTATION = RX90 @ RZ90  # [[0,-1,0],[0,0,-1],[1,0,0]]
MD5MESH = f"""MD5Version 10 // a comment
commandline "tiny"
numJoints 2
numMeshes 1
joints {{
    "root" -1 ( 0 0 0.5 ) ( -{S!r} 0 0 )
    "child" 0 ( 0 0 1.5 ) ( -0.5 0.5 -0.5 )
}}
mesh {{
    shader "skin"
    numverts 4
    vert 0 ( 0 0 ) 0 1
    vert 1 ( 0 0 ) 1 1
    vert 2 ( 0 0 ) 2 1
    vert 3 ( 0 0 ) 3 2
    numtris 4
    tri 0 0 2 1
    tri 1 0 1 3
    tri 2 0 3 2
    tri 3 1 2 3
    numweights 5
    weight 0 0 1 ( 0 0 0 )
    weight 1 0 1 ( 1 0 0 )
    weight 2 1 1 ( 1 0 0 )
    weight 3 0 0.25 ( 0 0 -4 )
    weight 4 1 0.75 ( 0 0 2 )
}}
"""
# vertex 3: 0.25 * ((0,0,0.5) + Rx(0,0,-4)) + 0.75 * ((0,0,1.5) + C(0,0,2)) = (0,1,0.125) + (0,-1.5,1.125)
MD5_POSITIONS = np.array([(0, 0, 0.5), (1, 0, 0.5), (0, 0, 2.5), (0, -0.5, 1.25)])
MD5ANIM = f"""MD5Version 10
commandline "tiny"
numFrames 2
numJoints 2
frameRate 24
numAnimatedComponents 1
hierarchy {{
    "root" -1 0 0
    "child" 0 4 0
}}
bounds {{
    ( -1 -1 -1 ) ( 1 1 1 )
    ( -1 -1 -1 ) ( 1 1 1 )
}}
baseframe {{
    ( 0 0 0.5 ) ( -{S!r} 0 0 )
    ( 0 1 7 ) ( 0 0 -{S!r} )
}}
frame 0 {{
    0
}}
frame 1 {{
    1
}}
"""


def test_quaternion_w_is_not_positive():
    np.testing.assert_allclose(quaternion_w([0, 0, 0.6]), [0, 0, 0.6, -0.8])
    np.testing.assert_allclose(quaternion_w([[0, 0, 0], [0.5, 0.5, 0.5]]),
                               [[0, 0, 0, -1], [0.5, 0.5, 0.5, -0.5]])
    np.testing.assert_allclose(quaternion_w([1.0, 0.1, 0]), [1.0, 0.1, 0, 0])  # clamped, not NaN


def test_md5mesh_places_vertices_by_their_weights(tmp_path):
    mesh = read_md5mesh(_write(tmp_path, "tiny.md5mesh", MD5MESH))
    assert mesh.joint_names == ["root", "child"] and mesh.mesh_names == ["skin"]
    np.testing.assert_array_equal(mesh.joint_parents, [-1, 0])
    np.testing.assert_allclose(mesh.bind[0], _rigid(RX90, (0, 0, 0.5)), atol=1e-12)
    np.testing.assert_allclose(mesh.bind[1], _rigid(CHILD_ROTATION, (0, 0, 1.5)), atol=1e-12)
    np.testing.assert_allclose(mesh.positions, MD5_POSITIONS, atol=1e-12)
    np.testing.assert_allclose(mesh.weights, [(1, 0), (1, 0), (0, 1), (0.25, 0.75)])
    np.testing.assert_array_equal(mesh.triangles, TETRAHEDRON)
    np.testing.assert_array_equal(mesh.vertex_mesh, [0, 0, 0, 0])
    assert signed_volume(mesh.positions, mesh.triangles) > 0


def test_md5anim_composes_each_joint_with_its_parent(tmp_path):
    anim = read_md5anim(_write(tmp_path, "tiny.md5anim", MD5ANIM))
    assert anim.joint_names == ["root", "child"] and anim.framerate == 24.0
    assert anim.frames.shape == (2, 2, 4, 4)
    np.testing.assert_allclose(anim.frames[:, 0], [_rigid(RX90, (0, 0, 0.5))] * 2, atol=1e-12)
    # the child's local z is the animated component (0, then 1, replacing the baseframe's 7); 1 up its
    # parent's z is -y in the model
    np.testing.assert_allclose(anim.frames[0, 1], _rigid(CHILD_ROTATION, (0, 0, 1.5)), atol=1e-12)
    np.testing.assert_allclose(anim.frames[1, 1], _rigid(CHILD_ROTATION, (0, -1, 1.5)), atol=1e-12)
    # frame 0 is the mesh's bind pose
    mesh = read_md5mesh(_write(tmp_path, "tiny.md5mesh", MD5MESH))
    np.testing.assert_allclose(anim.frames[0], mesh.bind, atol=1e-12)


def test_md5_errors_say_what_is_wrong(tmp_path):
    with pytest.raises(MD5FormatError, match="MD5Version 11"):
        read_md5mesh(_write(tmp_path, "a.md5mesh", MD5MESH.replace("MD5Version 10", "MD5Version 11")))
    with pytest.raises(MD5FormatError, match="MD5Version 4"):
        read_md5anim(_write(tmp_path, "a.md5anim", MD5ANIM.replace("MD5Version 10", "MD5Version 4")))
    missing = MD5MESH.replace("weight 4 1 0.75", "weight 4 2 0.75")
    with pytest.raises(MD5FormatError, match="names joint 2 of 2"):
        read_md5mesh(_write(tmp_path, "b.md5mesh", missing))
    with pytest.raises(MD5FormatError, match="triangle outside its 4 vertices"):
        read_md5mesh(_write(tmp_path, "c.md5mesh", MD5MESH.replace("tri 3 1 2 3", "tri 3 1 2 4")))
    with pytest.raises(MD5FormatError, match="ends too early"):
        read_md5anim(_write(tmp_path, "d.md5anim", MD5ANIM[:MD5ANIM.index("frame 1")] + "frame 1 {"))
    with pytest.raises(MD5FormatError, match="'child' animates components from 1 on, past the 1"):
        read_md5anim(_write(tmp_path, "e.md5anim", MD5ANIM.replace('"child" 0 4 0', '"child" 0 4 1')))


# --------------------------------------------------------------------------------------- the source


def test_character_from_tiny_iqm(tmp_path):
    model_path = _write(tmp_path, "tiny.iqm", _tiny_iqm(inward=True))
    anims = [_write(tmp_path, "tiny_walk.iqm", _action_iqm("walk")),
             _write(tmp_path, "tiny_hop.iqm", _action_iqm("hop")),
             model_path]  # the model itself matches the glob of its actions: not an action
    model, notes = cube.read_model(model_path, anims)
    assert notes == [] and [name for name, _ in model.actions] == ["walk", "hop"]
    character = cube.model_character(model, source="x", sha256="0" * 64, notes=notes)
    assert character.bone_names == ["root", "child"] and character.part_names == ["body", "head"]
    np.testing.assert_array_equal(character.part_ids, [0, 0, 0, 0, 1, 1, 1, 1])
    assert character.action_names == ["hop", "walk"]  # sorted
    assert character.pose_matrices.shape == (4, 2, 4, 4)
    np.testing.assert_array_equal(character.pose_action, [0, 0, 1, 1])
    np.testing.assert_array_equal(character.pose_frame, [0, 1, 0, 1])
    # the unit box, and the file's inward winding turned outward
    np.testing.assert_allclose(character.vertices.min(axis=0), -np.ptp(POSITIONS, axis=0) / 2.5 / 2)
    assert np.ptp(character.vertices, axis=0).max() == pytest.approx(1.0)
    np.testing.assert_array_equal(character.faces, TRIANGLES)
    assert character.meta["signed_volume"] > 0 and character.meta["flipped_parts"] == ["body", "head"]
    # weights: rows renormalised, vertex 7 copies its nearest weighted vertex (4, on the child)
    np.testing.assert_allclose(character.weights.sum(axis=1), 1.0, atol=1e-6)
    expected = SKIN / np.maximum(SKIN.sum(axis=1, keepdims=True), 1e-12)
    expected[7] = (0, 1)
    np.testing.assert_allclose(character.weights, expected, atol=1e-6)
    np.testing.assert_array_equal(character.unweighted, [False] * 7 + [True])
    assert character.meta["n_unweighted"] == 1 and "renormalised" in character.meta["notes"][0]
    np.testing.assert_allclose(character.heads, transform_points(character.world_to_unit,
                                                                 [(0, 0, 0), (0, 0, 1)]), atol=1e-7)
    # frame 0 of each action is the bind pose: skinning leaves the rest mesh where it is
    for k in (0, 2):
        np.testing.assert_allclose(character.pose_matrices[k], np.tile(np.eye(4), (2, 1, 1)), atol=1e-6)
        np.testing.assert_allclose(character.posed_vertices(k), character.vertices, atol=1e-6)
    # frame 1: the child 2 up and unturned, so a child-only vertex p goes to Rz(-90) (p - (0,0,1)) + (0,0,2)
    posed = character.posed_vertices(1)
    for vertex in (4, 6, 7):
        world = RZ90.T @ (POSITIONS[vertex] - (0, 0, 1)) + (0, 0, 2)
        np.testing.assert_allclose(posed[vertex], transform_points(character.world_to_unit, world)[0],
                                   atol=1e-6)
    np.testing.assert_allclose(posed[:3], character.vertices[:3], atol=1e-6)  # the root does not move


def test_action_with_other_joints_is_skipped(tmp_path):
    model_path = _write(tmp_path, "tiny.iqm", _tiny_iqm())
    three = [*POSES, (1, 0, CHILD_OFFSET, (0,) * 10)]
    other = _write(tmp_path, "tiny_other.iqm", _action_iqm("wave", poses=three))
    walk = _write(tmp_path, "tiny_walk.iqm", _action_iqm("walk"))
    model, notes = cube.read_model(model_path, [other, walk])
    assert notes == ["tiny_other.iqm: wave does not animate the model's joints, skipped"]
    character = cube.model_character(model, source="x", sha256="0" * 64, notes=notes)
    assert character.action_names == ["walk"] and character.n_frames == 2
    assert notes[0] in character.meta["notes"]


def test_character_from_tiny_md5(tmp_path):
    mesh_path = _write(tmp_path, "tiny.md5mesh", MD5MESH)
    walk = _write(tmp_path, "walk.md5anim", MD5ANIM)
    renamed = _write(tmp_path, "other.md5anim", MD5ANIM.replace('"child"', '"hand"'))
    model, notes = cube.read_model(mesh_path, [renamed, walk])
    assert len(notes) == 1 and notes[0].startswith("other.md5anim: its joints are not the model's")
    character = cube.model_character(model, source="x", sha256="0" * 64, notes=notes)
    assert character.action_names == ["walk"] and character.pose_matrices.shape == (2, 2, 4, 4)
    assert character.meta["signed_volume"] > 0 and character.meta["flipped_parts"] == []
    np.testing.assert_allclose(character.weights, [(1, 0), (1, 0), (0, 1), (0.25, 0.75)], atol=1e-7)
    np.testing.assert_allclose(character.posed_vertices(0), character.vertices, atol=1e-9)
    # frame 1: the child moves 1 along -y in the model; vertex 3 by three quarters of that
    scale = character.world_to_unit[0, 0]
    moved = character.posed_vertices(1) - character.vertices
    np.testing.assert_allclose(moved, [(0, 0, 0), (0, 0, 0), (0, -scale, 0), (0, -0.75 * scale, 0)],
                               atol=1e-9)


def test_build_caches_and_resumes(tmp_path, monkeypatch):
    monkeypatch.setitem(cube.PACKAGE_DATA, "tiny-data", "share/models")
    spec = cube.CubeCharacter("tiny-data", "tiny/tiny.iqm", "tiny/tiny_*.iqm", "cube/tiny", "CC0-1.0", "me")
    gone = cube.CubeCharacter("tiny-data", "gone/gone.iqm", "gone/*.iqm", "cube/gone", "CC0-1.0", "me")
    monkeypatch.setattr(cube, "CHARACTERS", {"cube/tiny": spec, "cube/gone": gone})
    folder = tmp_path / "tiny-data" / "share" / "models" / "tiny"
    _write(folder, "tiny.iqm", _tiny_iqm())
    _write(folder, "tiny_walk.iqm", _action_iqm())
    messages = []
    entries = cube.build(tmp_path, tmp_path / "cache", seed=0, log=messages.append)
    tiny, missing = entries
    assert missing["status"] == "failed" and "run fetch first" in missing["reason"]
    assert tiny["status"] == "ok" and tiny["licence"] == "CC0-1.0" and tiny["generated"] is False
    assert tiny["family"] == "cube/tiny" and tiny["n_vertices"] == 8 and tiny["n_frames"] == 2
    assert tiny["cache_file"] == f"cube/tiny-{tiny['sha256'][:16]}-v{cube.BUILDER_VERSION}.npz"
    assert load_character(tmp_path / "cache" / tiny["cache_file"]).action_names == ["walk"]
    again = cube.build(tmp_path, tmp_path / "cache", seed=0, log=messages.append)
    assert again == entries and "cube/tiny: cached" in messages[-2]


def test_fetch_skips_packages_already_extracted(tmp_path):
    messages = []
    for package in cube.PACKAGE_DATA:
        deb = _write(tmp_path / "debs", f"{package}_1.0_all.deb", b"not really a deb")
        _write(tmp_path / "cube" / package, ".extracted", f"{deb.name} {deb.stat().st_size}\n")
    assert cube.fetch(tmp_path, log=messages.append) == tmp_path / "cube"
    assert len(messages) == 2 and all("already extracted" in m for m in messages)


def test_character_table_is_consistent():
    assert len(cube.CHARACTERS) == 5
    licences = cube.LICENCE.split(" AND ")
    for character_id, spec in cube.CHARACTERS.items():
        assert character_id.startswith("cube/") and spec.package in cube.PACKAGE_DATA
        assert spec.licence in licences
        assert spec.attribution in cube.ATTRIBUTION.split("; ")
        assert Path(spec.anims).suffix in (".iqm", ".md5anim")
    assert {"cube/snoutx10k", "cube/redeclipse_drone"} <= set(HARD_SURFACE)
    assert {s.licence for s in cube.CHARACTERS.values()} == set(licences)


REAL_ROOT = Path(__file__).resolve().parents[1] / "out" / "sources" / "cube"
REAL = pytest.mark.skipif(not REAL_ROOT.is_dir(), reason=f"{REAL_ROOT} is not here")


@REAL
@pytest.mark.parametrize("character_id", sorted(cube.CHARACTERS))
def test_real_character_is_a_humanoid_that_poses_consistently(character_id):
    character = cube.load_cube_character(REAL_ROOT, character_id)
    assert character_labels(character).humanoid
    assert character.n_frames >= 1
    assert character.meta["signed_volume"] > 0
    np.testing.assert_allclose(character.weights.sum(axis=1), 1.0, atol=1e-5)
    edges = np.concatenate([character.faces[:, pair] for pair in ([0, 1], [1, 2], [2, 0])])
    rest = np.linalg.norm(np.subtract(*character.vertices[edges.T]), axis=1)
    edges, rest = edges[rest > 1e-6], rest[rest > 1e-6]
    for frame in range(character.n_frames):
        posed = character.posed_vertices(frame)
        ratio = np.linalg.norm(np.subtract(*posed[edges.T]), axis=1) / rest
        assert abs(np.median(ratio) - 1) < 0.02, f"frame {frame}"
