"""Inter-Quake Model (.iqm, version 2) reader (numpy only): meshes, skin weights, joints, animations.

The Cube engines (Sauerbraten's Cube 2, Red Eclipse) ship their skinned characters as IQM, which
Blender cannot import. The format (Lee Salzman's IQM developer kit, public domain) is one little-endian
header of 16 magic bytes "INTERQUAKEMODEL\\0" and 27 uint32 (version, filesize, flags, then count and
offset pairs), and arrays at those offsets:

    text        NUL-separated strings; every name below is a byte offset into it
    meshes      {uint name, material, first_vertex, num_vertexes, first_triangle, num_triangles}
    vertexarrays {uint type, flags, format, size, offset}: one array of num_vertexes * size values
                per type (0 position, 1 texcoord, 2 normal, 3 tangent, 4 blendindexes, 5 blendweights,
                6 colour), of one format (0 int8, 1 uint8, 2 int16, 3 uint16, 4 int32, 5 uint32,
                6 float16, 7 float32, 8 float64)
    triangles   {uint vertex[3]}
    joints      {uint name; int parent; float translate[3], rotate[4] (quaternion x,y,z,w), scale[3]}
    poses       {int parent; uint mask; float offset[10], scale[10]}: the animated joints
    anims       {uint name, first_frame, num_frames; float framerate; uint flags}
    frames      uint16 per frame and masked channel: channel c of pose j in a frame is
                offset[c] + (mask bit c set ? next uint16 * scale[c] : 0); channels are translate xyz,
                rotate xyzw, scale xyz

A joint's local matrix is T @ R @ S and its global one the product down from its root (parents come
before their children). Blend weights stored as uint8 are fractions of 255, blend indexes name joints.
A file may hold meshes, joints and animations, or animations alone (the Cube engines keep each action
in a file of its own; such a file may count vertices without an array of their positions: it is read
as holding no mesh). Coordinates are returned as stored (the Cube engines are z up); converting
them is the caller's business.
"""

import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from training.data.pmd import transform_matrices

MAGIC = b"INTERQUAKEMODEL\x00"
VERSION = 2
_HEADER = struct.Struct("<16s27I")
_FORMATS = {0: "<i1", 1: "<u1", 2: "<i2", 3: "<u2", 4: "<i4", 5: "<u4", 6: "<f2", 7: "<f4", 8: "<f8"}
POSITION, TEXCOORD, NORMAL, TANGENT, BLENDINDEXES, BLENDWEIGHTS, COLOR = range(7)


class IQMFormatError(ValueError):
    """The bytes are not a well-formed IQM version 2 file (the message says what is wrong)."""


@dataclass
class IQMAnimation:
    """One animation: `name`, `framerate` (frames per second) and `frames` (F,J,10) float64 local
    channels per frame and joint (translate xyz, rotate xyzw, scale xyz)."""

    name: str
    framerate: float
    frames: np.ndarray


@dataclass
class IQMFile:
    """What one .iqm holds.

    positions (n,3) float64; triangles (m,3) int64 (corner order as stored); mesh_names (one per mesh)
    with vertex_mesh (n,) int64, the mesh each vertex belongs to; blend_indexes (n,k) int64 and
    blend_weights (n,k) float64 (k = 4 in practice; zeros when the file has none).
    joint_names, joint_parents (J,) int64 (-1 for a root), joint_local (J,10) float64 bind channels.
    animations: list of `IQMAnimation` whose frames index the same J joints.
    """

    positions: np.ndarray
    triangles: np.ndarray
    mesh_names: list
    vertex_mesh: np.ndarray
    blend_indexes: np.ndarray
    blend_weights: np.ndarray
    joint_names: list
    joint_parents: np.ndarray
    joint_local: np.ndarray
    animations: list = field(default_factory=list)

    def bind_matrices(self):
        """(J,4,4) global bind matrices of the joints."""
        return global_matrices(self.joint_local, self.joint_parents)

    def skin_weights(self):
        """(n,J) float64 weights summed per vertex and joint from the blend arrays (raw sums).
        Raises IQMFormatError when the file has vertices but no joints to weight them to."""
        if len(self.positions) and not len(self.joint_names):
            raise IQMFormatError("the IQM file has a mesh but no joints: it is not a skinned model")
        weights = np.zeros((len(self.positions), len(self.joint_names)))
        rows = np.repeat(np.arange(len(self.positions)), self.blend_indexes.shape[1])
        np.add.at(weights, (rows, self.blend_indexes.ravel()), self.blend_weights.ravel())
        return weights


def local_matrices(channels):
    """(...,4,4) T @ R @ S from (...,10) channels (translate xyz, unit-normalised quaternion xyzw, scale)."""
    channels = np.asarray(channels, dtype=np.float64)
    matrices = transform_matrices(channels[..., 0:3], channels[..., 3:7])
    matrices = matrices.reshape(channels.shape[:-1] + (4, 4))
    matrices[..., :3, :3] *= channels[..., None, 7:10]
    return matrices


def global_matrices(channels, parents):
    """(...,J,4,4) global matrices of joints from their (...,J,10) local channels; parents (J,)."""
    local = local_matrices(channels)
    result = np.empty_like(local)
    for joint, parent in enumerate(np.asarray(parents)):
        if parent < 0:
            result[..., joint, :, :] = local[..., joint, :, :]
        elif parent >= joint:
            raise IQMFormatError(f"joint {joint}'s parent {parent} does not come before it")
        else:
            result[..., joint, :, :] = result[..., parent, :, :] @ local[..., joint, :, :]
    return result


def read_iqm(path):
    """Parse one .iqm file (version 2) into an `IQMFile`. Raises `IQMFormatError` when malformed."""
    path = Path(path)
    data = path.read_bytes()
    if len(data) < _HEADER.size:
        raise IQMFormatError(f"{path}: {len(data)} bytes, shorter than the {_HEADER.size}-byte header")
    magic, version, filesize, _flags, *counts = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise IQMFormatError(f"{path}: magic {magic!r}, expected {MAGIC!r}: not an IQM file")
    if version != VERSION:
        raise IQMFormatError(f"{path}: IQM version {version}; this reader reads version {VERSION}")
    if filesize > len(data):
        raise IQMFormatError(f"{path}: the header says {filesize} bytes, the file has {len(data)}")
    (num_text, ofs_text, num_meshes, ofs_meshes, num_vertexarrays, num_vertexes, ofs_vertexarrays,
     num_triangles, ofs_triangles, _ofs_adjacency, num_joints, ofs_joints, num_poses, ofs_poses,
     num_anims, ofs_anims, num_frames, num_framechannels, ofs_frames, *_rest) = counts

    def array(offset, dtype, count, what):
        dtype = np.dtype(dtype)
        end = offset + dtype.itemsize * count
        if count and (offset < _HEADER.size or end > len(data)):
            raise IQMFormatError(f"{path}: {what} ({count} x {dtype.itemsize} bytes at {offset}) "
                                 f"lies outside the file's {len(data)} bytes")
        return np.frombuffer(data, dtype=dtype, count=count, offset=offset) if count else np.zeros(0, dtype)

    text = bytes(array(ofs_text, "u1", num_text, "text"))

    def name(offset):
        if offset >= max(len(text), 1):
            return ""
        end = text.find(b"\x00", offset)
        if end < 0:
            raise IQMFormatError(f"{path}: the name at text offset {offset} has no terminating NUL")
        return text[offset:end].decode("utf-8", "replace")

    meshes = array(ofs_meshes, "<u4", 6 * num_meshes, "meshes").reshape(-1, 6).astype(np.int64)
    triangles = array(ofs_triangles, "<u4", 3 * num_triangles, "triangles").reshape(-1, 3).astype(np.int64)
    if len(triangles) and triangles.max() >= num_vertexes:
        raise IQMFormatError(f"{path}: a triangle names vertex {triangles.max()} of {num_vertexes}")

    arrays = {}
    vertex_arrays = array(ofs_vertexarrays, "<u4", 5 * num_vertexarrays, "vertex arrays").reshape(-1, 5)
    for kind, fmt, size, offset in vertex_arrays[:, [0, 2, 3, 4]]:
        if fmt not in _FORMATS:
            raise IQMFormatError(f"{path}: vertex array {kind} has unknown format {fmt}")
        values = array(int(offset), _FORMATS[fmt], int(size) * num_vertexes, f"vertex array {kind}")
        arrays[int(kind)] = (values.reshape(num_vertexes, int(size)), int(fmt))
    if POSITION not in arrays:  # an action file may count the model's vertices yet hold none of them
        num_vertexes, arrays, meshes, triangles = 0, {}, meshes[:0], triangles[:0]
    positions = arrays[POSITION][0][:, :3].astype(np.float64) if POSITION in arrays else np.zeros((0, 3))
    if BLENDINDEXES in arrays and BLENDWEIGHTS in arrays:
        blend_indexes = arrays[BLENDINDEXES][0].astype(np.int64)
        weights, fmt = arrays[BLENDWEIGHTS]
        blend_weights = weights.astype(np.float64) / (255.0 if fmt == 1 else 1.0)
        named = blend_weights > 0
        if (blend_indexes[named] >= num_joints).any():
            raise IQMFormatError(f"{path}: a weighted blend index names joint "
                                 f"{blend_indexes[named].max()} of {num_joints}")
        blend_indexes = np.where(named, blend_indexes, 0)  # unweighted slots may hold anything
    else:
        blend_indexes = np.zeros((num_vertexes, 1), dtype=np.int64)
        blend_weights = np.zeros((num_vertexes, 1))

    vertex_mesh = np.full(num_vertexes, -1, dtype=np.int64)
    mesh_names = []
    for number, (mesh_name, _material, first, count, _ft, _nt) in enumerate(meshes):
        if first + count > num_vertexes:
            raise IQMFormatError(f"{path}: mesh {number} runs past the {num_vertexes} vertices")
        vertex_mesh[first:first + count] = number
        mesh_names.append(name(mesh_name))

    joint_dtype = np.dtype([("name", "<u4"), ("parent", "<i4"), ("channels", "<f4", 10)])
    joints = array(ofs_joints, joint_dtype, num_joints, "joints")
    joint_names = [name(int(j)) for j in joints["name"]]
    joint_parents = joints["parent"].astype(np.int64)
    joint_local = joints["channels"].astype(np.float64).reshape(-1, 10)

    pose_dtype = np.dtype([("parent", "<i4"), ("mask", "<u4"), ("offset", "<f4", 10), ("scale", "<f4", 10)])
    poses = array(ofs_poses, pose_dtype, num_poses, "poses")
    if num_anims and num_joints and num_poses != num_joints:
        raise IQMFormatError(f"{path}: {num_poses} poses for {num_joints} joints")
    raw = array(ofs_frames, "<u2", num_frames * num_framechannels, "frames").reshape(num_frames,
                                                                                 num_framechannels)
    all_frames = _decode_frames(raw, poses, path)
    animations = []
    anim_dtype = np.dtype([("name", "<u4"), ("first", "<u4"), ("count", "<u4"), ("rate", "<f4"),
                           ("flags", "<u4")])
    for anim in array(ofs_anims, anim_dtype, num_anims, "anims"):
        first, count = int(anim["first"]), int(anim["count"])
        if first + count > num_frames:
            raise IQMFormatError(f"{path}: animation {name(int(anim['name']))!r} runs past frame "
                                 f"{num_frames}")
        animations.append(IQMAnimation(name(int(anim["name"])), float(anim["rate"]),
                                       all_frames[first:first + count]))
    if not num_joints and num_poses:
        joint_parents = poses["parent"].astype(np.int64)
    return IQMFile(positions=positions, triangles=triangles, mesh_names=mesh_names, vertex_mesh=vertex_mesh,
                   blend_indexes=blend_indexes, blend_weights=blend_weights, joint_names=joint_names,
                   joint_parents=joint_parents, joint_local=joint_local, animations=animations)


def _decode_frames(raw, poses, path):
    """(F,P,10) float64 local channels of every frame from the (F,C) uint16 frame data."""
    frames = np.empty((len(raw), len(poses), 10))
    column = 0
    for number, pose in enumerate(poses):
        for channel in range(10):
            value = np.full(len(raw), float(pose["offset"][channel]))
            if pose["mask"] & (1 << channel):
                if column >= raw.shape[1]:
                    raise IQMFormatError(f"{path}: the poses' masks ask for more than "
                                         f"{raw.shape[1]} channels per frame")
                value = value + raw[:, column] * float(pose["scale"][channel])
                column += 1
            frames[:, number, channel] = value
    if len(raw) and column != raw.shape[1]:
        raise IQMFormatError(f"{path}: the poses' masks use {column} of {raw.shape[1]} channels per frame")
    return frames
