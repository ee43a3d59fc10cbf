"""Blitz3D .b3d reader (numpy only): node hierarchy, mesh, bone weights and key-framed animation.

Minetest (Luanti) mobs ship as .b3d, which Blender cannot import. The format (Blitz3D file format
specification v0.01, public domain) is a tree of little-endian chunks, each an 8-byte header
(4-byte tag, int32 length of the body) and a body of fixed-size data followed by sub-chunks:

    BB3D  int version; TEXS?; BRUS?; NODE
    NODE  char name[]; float position[3], scale[3], rotation[4] (quaternion w,x,y,z);
          MESH | BONE (optional); KEYS*; NODE*; ANIM (optional)
    MESH  int brush_id; VRTS; TRIS*
    VRTS  int flags (1: normals, 2: rgba colours), tex_coord_sets, tex_coord_set_size;
          {float x,y,z; [nx,ny,nz]; [r,g,b,a]; tex_coords[sets][size]}
    TRIS  int brush_id; {int vertex_id[3]}
    BONE  {int vertex_id; float weight}
    KEYS  int flags (1: position, 2: scale, 4: rotation);
          {int frame; [position[3]]; [scale[3]]; [rotation[4]]}
    ANIM  int flags; int frames; float fps

Chunks this reader does not use (TEXS, BRUS, and exporters' own such as SEQS, PIVO, XXXX) are skipped.
A node's local matrix is T(position) @ R(rotation) @ S(scale); a node with a BONE chunk is a bone,
and BONE vertex ids index the vertices of the file's mesh. Keys replace the keyed components of a
node's local transform at their frame; between keys, positions and scales are interpolated linearly
and rotations by slerp (what Irrlicht, Minetest's engine, does). Coordinates are returned as stored
(Blitz3D: left-handed, y up); converting them is the caller's business.
"""

import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


class B3DFormatError(ValueError):
    """The bytes are not a well-formed Blitz3D file (the message says where and what is wrong)."""


@dataclass
class B3DNode:
    """One NODE chunk.

    position (3,) float64; scale (3,) float64; rotation (4,) float64 quaternion (w,x,y,z).
    parent : int, index of the parent node in `B3DFile.nodes`, -1 for a root.
    is_bone : the node has a BONE chunk. bone_vertices (k,) int64 and bone_weights (k,) float64:
    its (vertex id, weight) pairs as stored (raw, not normalised).
    Key tracks: frames (K,) float64 with values (K,3) / (K,3) / (K,4), one track per component,
    sorted by frame; empty when the component is not keyed.
    """

    name: str
    parent: int
    position: np.ndarray
    scale: np.ndarray
    rotation: np.ndarray
    is_bone: bool = False
    bone_vertices: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    bone_weights: np.ndarray = field(default_factory=lambda: np.zeros(0))
    position_keys: tuple = (np.zeros(0), np.zeros((0, 3)))
    scale_keys: tuple = (np.zeros(0), np.zeros((0, 3)))
    rotation_keys: tuple = (np.zeros(0), np.zeros((0, 4)))


@dataclass
class B3DMesh:
    """One MESH chunk: vertices (n,3) float64 in its node's local space, triangles (m,3) int64,
    triangle_brush (m,) int64 (brush id of each triangle's TRIS chunk), node: index of its NODE."""

    node: int
    vertices: np.ndarray
    triangles: np.ndarray
    triangle_brush: np.ndarray


@dataclass
class B3DFile:
    """A parsed .b3d: version, nodes in file order (parents before children), meshes, and the ANIM
    chunk's (frames, fps) or None."""

    version: int
    nodes: list
    meshes: list
    animation: tuple | None

    def bones(self):
        """(B,) int64: indices of the nodes that are bones, in file order."""
        return np.array([i for i, node in enumerate(self.nodes) if node.is_bone], dtype=np.int64)

    def key_frame_range(self):
        """(first, last) keyed frame over all nodes, or None when nothing is keyed."""
        frames = [track[0] for node in self.nodes
                  for track in (node.position_keys, node.scale_keys, node.rotation_keys) if len(track[0])]
        if not frames:
            return None
        frames = np.concatenate(frames)
        return float(frames.min()), float(frames.max())

    def global_matrices(self, frame=None):
        """(N,4,4) float64 node-to-file-space matrices: the rest pose (frame None) or the pose at
        `frame` (keys interpolated; unkeyed components keep their rest values)."""
        matrices = np.empty((len(self.nodes), 4, 4))
        for index, node in enumerate(self.nodes):
            if frame is None:
                local = local_matrix(node.position, node.scale, node.rotation)
            else:
                local = local_matrix(
                    _sample_track(node.position_keys, frame, node.position),
                    _sample_track(node.scale_keys, frame, node.scale),
                    _sample_rotation(node.rotation_keys, frame, node.rotation),
                )
            matrices[index] = local if node.parent < 0 else matrices[node.parent] @ local
        return matrices


def quaternion_matrix(quaternion):
    """(3,3) float64 rotation of a quaternion (4,) given as (w,x,y,z); normalised first."""
    q = np.asarray(quaternion, dtype=np.float64)
    norm = float(np.linalg.norm(q))
    if not norm > 0:
        raise B3DFormatError("a rotation quaternion is all zeros; the file is corrupt")
    w, x, y, z = q / norm
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def local_matrix(position, scale, rotation):
    """(4,4) float64 T(position) @ R(rotation) @ S(scale); position, scale (3,), rotation (4,) w,x,y,z."""
    matrix = np.eye(4)
    matrix[:3, :3] = quaternion_matrix(rotation) * np.asarray(scale, dtype=np.float64)[None, :]
    matrix[:3, 3] = position
    return matrix


def read_b3d(source):
    """Parse a .b3d file (a path, or the file's bytes) -> `B3DFile`.

    Raises B3DFormatError when the file does not start with a BB3D chunk, a chunk runs past its
    parent, or a bone or triangle names a vertex the mesh does not have.
    """
    data = source if isinstance(source, (bytes, bytearray)) else Path(source).read_bytes()
    name = "the data" if isinstance(source, (bytes, bytearray)) else str(source)
    reader = _Reader(bytes(data), name)
    if len(data) < 12 or data[:4] != b"BB3D":
        raise B3DFormatError(f"{name} is not a Blitz3D file: it starts with {bytes(data[:4])!r}, not b'BB3D'")
    tag, start, end = reader.chunk_header(0, len(data))
    version = reader.int32(start)
    parsed = B3DFile(version=version, nodes=[], meshes=[], animation=None)
    for tag, body, body_end in reader.chunks(start + 4, end):
        if tag == b"NODE":
            reader.node(body, body_end, -1, parsed)
    if not parsed.nodes:
        raise B3DFormatError(f"{name} holds no NODE chunk: there is no scene in it")
    for mesh in parsed.meshes:
        if len(mesh.triangles) and (mesh.triangles.min() < 0 or mesh.triangles.max() >= len(mesh.vertices)):
            raise B3DFormatError(
                f"{name}: a triangle of node {parsed.nodes[mesh.node].name!r} names vertex "
                f"{int(mesh.triangles.max())} but the mesh has {len(mesh.vertices)}"
            )
    if parsed.meshes:
        limit = min(len(mesh.vertices) for mesh in parsed.meshes)
        for node in parsed.nodes:
            ids = node.bone_vertices
            if len(ids) and (ids.min() < 0 or ids.max() >= limit):
                raise B3DFormatError(
                    f"{name}: bone {node.name!r} weights vertex {int(ids.max())} but the "
                    f"mesh has {limit} vertices"
                )
    return parsed


class _Reader:
    """Bounds-checked little-endian reads from the file's bytes."""

    def __init__(self, data, name):
        self.data, self.name = data, name

    def fail(self, offset, what):
        raise B3DFormatError(f"{self.name}, byte {offset}: {what}; the file is truncated or corrupt")

    def int32(self, offset):
        if offset + 4 > len(self.data):
            self.fail(offset, "an int32 runs past the end of the file")
        return struct.unpack_from("<i", self.data, offset)[0]

    def floats(self, offset, count, end):
        if offset + 4 * count > end:
            self.fail(offset, f"{count} floats run past the end of their chunk")
        return np.frombuffer(self.data, dtype="<f4", count=count, offset=offset).astype(np.float64)

    def string(self, offset, end):
        stop = self.data.find(b"\0", offset, end)
        if stop < 0:
            self.fail(offset, "a name has no terminating zero byte inside its chunk")
        return self.data[offset:stop].decode("latin-1"), stop + 1

    def chunk_header(self, offset, end):
        if offset + 8 > end:
            self.fail(offset, "a chunk header runs past its parent chunk")
        tag = self.data[offset:offset + 4]
        length = struct.unpack_from("<i", self.data, offset + 4)[0]
        if length < 0 or offset + 8 + length > end:
            self.fail(offset, f"chunk {tag!r} claims {length} bytes but its parent ends at byte {end}")
        return tag, offset + 8, offset + 8 + length

    def chunks(self, offset, end):
        """Yield (tag, body start, body end) of the sub-chunks in [offset, end)."""
        while offset + 8 <= end:
            tag, body, body_end = self.chunk_header(offset, end)
            yield tag, body, body_end
            offset = body_end

    def node(self, offset, end, parent, parsed):
        name, offset = self.string(offset, end)
        values = self.floats(offset, 10, end)
        index = len(parsed.nodes)
        node = B3DNode(name=name, parent=parent, position=values[0:3], scale=values[3:6],
                       rotation=values[6:10])
        parsed.nodes.append(node)
        keys = {1: [], 2: [], 4: []}
        for tag, body, body_end in self.chunks(offset + 40, end):
            if tag == b"MESH":
                parsed.meshes.append(self.mesh(body, body_end, index))
            elif tag == b"BONE":
                if (body_end - body) % 8:
                    self.fail(body, f"BONE chunk of {name!r} is {body_end - body} bytes, not pairs of 8")
                pairs = np.frombuffer(self.data, dtype=[("v", "<i4"), ("w", "<f4")],
                                      count=(body_end - body) // 8, offset=body)
                node.is_bone = True
                node.bone_vertices = pairs["v"].astype(np.int64)
                node.bone_weights = pairs["w"].astype(np.float64)
            elif tag == b"KEYS":
                self.keys(body, body_end, name, keys)
            elif tag == b"NODE":
                self.node(body, body_end, index, parsed)
            elif tag == b"ANIM":
                self.int32(body)
                frames = self.int32(body + 4)
                fps = float(self.floats(body + 8, 1, body_end)[0])
                parsed.animation = (frames, fps)
        tracks = ((1, "position_keys", 3), (2, "scale_keys", 3), (4, "rotation_keys", 4))
        for flag, attribute, width in tracks:
            if keys[flag]:
                frames = np.concatenate([f for f, _ in keys[flag]])
                values = np.concatenate([v for _, v in keys[flag]]).reshape(-1, width)
                order = np.argsort(frames, kind="stable")
                setattr(node, attribute, (frames[order], values[order]))

    def keys(self, offset, end, name, keys):
        flags = self.int32(offset)
        widths = [(flag, width) for flag, width in ((1, 3), (2, 3), (4, 4)) if flags & flag]
        stride = 1 + sum(width for _, width in widths)
        size = end - offset - 4
        if size % (4 * stride):
            self.fail(offset, f"KEYS chunk of {name!r} (flags {flags}) is not a whole number of keys")
        count = size // (4 * stride)
        raw = np.frombuffer(self.data, dtype="<f4", count=count * stride, offset=offset + 4)
        raw = raw.reshape(count, stride)
        frames = raw[:, 0].copy().view("<i4").astype(np.float64)
        column = 1
        for flag, width in widths:
            keys[flag].append((frames, raw[:, column:column + width].astype(np.float64)))
            column += width

    def mesh(self, offset, end, node):
        self.int32(offset)
        vertices, triangles, brushes = None, [], []
        for tag, body, body_end in self.chunks(offset + 4, end):
            if tag == b"VRTS":
                flags, sets, set_size = self.int32(body), self.int32(body + 4), self.int32(body + 8)
                if sets < 0 or set_size < 0:
                    self.fail(body, f"VRTS has {sets} texture coordinate sets of size {set_size}")
                stride = 3 + (3 if flags & 1 else 0) + (4 if flags & 2 else 0) + sets * set_size
                size = body_end - body - 12
                if size % (4 * stride):
                    self.fail(body, f"VRTS (flags {flags}, {sets}x{set_size} uv) is not whole vertices")
                count = size // (4 * stride)
                raw = np.frombuffer(self.data, dtype="<f4", count=count * stride, offset=body + 12)
                vertices = raw.reshape(count, stride)[:, :3].astype(np.float64)
            elif tag == b"TRIS":
                brush = self.int32(body)
                size = body_end - body - 4
                if size % 12:
                    self.fail(body, "TRIS is not a whole number of triangles")
                ids = np.frombuffer(self.data, dtype="<i4", count=size // 4, offset=body + 4)
                triangles.append(ids.reshape(-1, 3).astype(np.int64))
                brushes.append(np.full(len(triangles[-1]), brush, dtype=np.int64))
        if vertices is None:
            self.fail(offset, "a MESH chunk has no VRTS chunk")
        return B3DMesh(
            node=node, vertices=vertices,
            triangles=np.concatenate(triangles) if triangles else np.zeros((0, 3), dtype=np.int64),
            triangle_brush=np.concatenate(brushes) if brushes else np.zeros(0, dtype=np.int64),
        )


def _sample_track(track, frame, default):
    """Linear interpolation of a (frames (K,), values (K,d)) track at `frame`; `default` when empty.
    Frames before the first key or after the last hold the end key."""
    frames, values = track
    if len(frames) == 0:
        return default
    return np.array([np.interp(frame, frames, values[:, d]) for d in range(values.shape[1])])


def _sample_rotation(track, frame, default):
    """Slerp of a rotation track (frames (K,), quaternions (K,4) w,x,y,z) at `frame`."""
    frames, values = track
    if len(frames) == 0:
        return default
    after = int(np.searchsorted(frames, frame, side="right"))
    if after == 0:
        return values[0]
    if after == len(frames):
        return values[-1]
    before = after - 1
    span = frames[after] - frames[before]
    t = 0.0 if span <= 0 else (frame - frames[before]) / span
    return slerp(values[before], values[after], t)


def slerp(a, b, t):
    """(4,) float64 spherical interpolation between unit quaternions a and b (4,) at t in [0,1]."""
    a = np.asarray(a, dtype=np.float64) / np.linalg.norm(a)
    b = np.asarray(b, dtype=np.float64) / np.linalg.norm(b)
    dot = float(a @ b)
    if dot < 0:
        b, dot = -b, -dot
    if dot > 0.9995:
        mixed = a + t * (b - a)
        return mixed / np.linalg.norm(mixed)
    angle = np.arccos(dot)
    return (np.sin((1 - t) * angle) * a + np.sin(t * angle) * b) / np.sin(angle)
