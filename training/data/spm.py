"""Reader for SuperTuxKart's SP mesh files (.spm, STK 1.x), numpy only.

Layout (little endian), as STK's loader reads it and its Blender exporter writes it:

    "SP"                     2 bytes
    version << 3 | type      u8: version 1; type 1 = animated (skinned), 2 = static, 0 = space partitioned
    flags                    u8: bit 0 normals, bit 1 vertex colours, bit 2 tangents
    bounding box             6 x f32
    material count           u16, then per material two length-prefixed texture names (u8 length)
    section count            u16 (always 1), then per section:
      buffer count           u16, then per mesh buffer:
        vertex count u32, index count u32, material u16
        per vertex: position 3 x f32; normal u32 (2-10-10-10 packed) if normals; colour u8 (128 = white,
          else u8 r, g, b) if colours; if the material has a first texture: uv 2 x f16, a second
          texture: uv 2 x f16, tangents: u32; if skinned: 4 x i16 joints (-1 none), 4 x f16 weights
        indices: u16 if the buffer has more than 255 vertices, else u8 (triangles)
    if skinned: armature count u8, bind frame u16, then per armature:
      used joints u16, joints J u16, J names (u8 length), J inverse rest matrices as loc-rot-scale,
      J parents i16 (-1 root), frame count u16, per frame: frame number u16, J local pose matrices
      as loc-rot-scale (relative to the parent; a root's includes the armature's object transform)

A loc-rot-scale is 10 x f32: location xyz, quaternion xyzw, scale xyz, in STK's space. The exporter maps
Blender's z-up space to STK's y-up space by swapping y and z (a reflection, so it also reverses the
triangle winding) and writes Blender's quaternion (w, x, y, z) as (-x, -z, -y, w). This module undoes
both: every matrix and position it returns is in Blender's space (z up), triangles wind outward there.

Vertex joint indices count the used joints of all armatures in file order (armature 0's used joints,
then armature 1's, ...); each armature lists its used joints first. STK skins a vertex with
`world(frame) @ inverse(world(bind frame))`: the game replaces the file's inverse rest matrices by the
inverse of the bind frame's pose, so the mesh as stored is the mesh in the bind-frame pose.
"""

import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

SPM_VERSION = 1
TYPE_SPACE_PARTITIONED, TYPE_SKINNED, TYPE_STATIC = 0, 1, 2
# Blender (x, y, z) <-> STK (x, z, y); the permutation is its own inverse
AXIS_SWAP = np.array([[1.0, 0, 0, 0], [0, 0, 1, 0], [0, 1, 0, 0], [0, 0, 0, 1]])


class SpmError(ValueError):
    """The bytes are not a readable SP mesh (wrong header, version, or truncated)."""


@dataclass
class SpmBuffer:
    """One mesh buffer (one material's triangles).

    positions : (v,3) float64, Blender space; triangles : (t,3) int64, outward in Blender space;
    material : int index into `SpmFile.materials`; normals : (v,3) float64 or None;
    joints : (v,4) int64 global used-joint indices, -1 for none (None for static meshes);
    weights : (v,4) float64 half-float weights as stored (None for static meshes).
    """

    positions: np.ndarray
    triangles: np.ndarray
    material: int
    normals: np.ndarray = None
    joints: np.ndarray = None
    weights: np.ndarray = None


@dataclass
class SpmArmature:
    """One armature: J joints of which the first `n_used` are the ones vertices refer to.

    names : list of J str; parents : (J,) int64 (-1 root); inverse_rest : (J,4,4) float64 (Blender's
    inverse bone.matrix_local); frame_numbers : (F,) int64 ascending; frame_locals : (F,J,4,4) float64
    pose of each joint relative to its parent (roots: including the armature object's transform).
    """

    n_used: int
    names: list
    parents: np.ndarray
    inverse_rest: np.ndarray
    frame_numbers: np.ndarray
    frame_locals: np.ndarray
    frame_lrs: np.ndarray = field(repr=False, default=None)  # (F,J,10) Blender loc, quat wxyz, scale

    def world_matrices(self, frame):
        """(J,4,4) float64 joint world matrices at `frame`, interpolated like STK (lerp loc and scale,
        shortest-path slerp of rotations; frames outside the stored range clamp to the ends)."""
        numbers = self.frame_numbers
        if frame <= numbers[0] or len(numbers) == 1:
            local = self.frame_locals[0]
        elif frame >= numbers[-1]:
            local = self.frame_locals[-1]
        else:
            after = int(np.searchsorted(numbers, frame, side="right"))
            before = after - 1
            t = (frame - numbers[before]) / float(numbers[after] - numbers[before])
            if t == 0:
                local = self.frame_locals[before]
            else:
                a, b = self.frame_lrs[before], self.frame_lrs[after]
                location = (1 - t) * a[:, 0:3] + t * b[:, 0:3]
                scale = (1 - t) * a[:, 7:10] + t * b[:, 7:10]
                rotation = _slerp(a[:, 3:7], b[:, 3:7], t)
                local = compose(location, rotation, scale)
        world = np.empty_like(local)
        for joint in _parent_first_order(self.parents):
            parent = self.parents[joint]
            world[joint] = local[joint] if parent < 0 else world[parent] @ local[joint]
        return world


@dataclass
class SpmFile:
    """A parsed .spm: header flags, materials (pairs of texture names), buffers, armatures."""

    kind: int
    has_normals: bool
    has_colours: bool
    has_tangents: bool
    bounding_box: np.ndarray
    materials: list
    buffers: list
    bind_frame: int = 0
    armatures: list = field(default_factory=list)

    @property
    def skinned(self):
        return self.kind == TYPE_SKINNED

    def used_joints(self):
        """List of (armature index, joint index) for each global used-joint index."""
        return [(a, j) for a, arm in enumerate(self.armatures) for j in range(arm.n_used)]

    def skinning_matrices(self, frame):
        """(U,4,4) float64 STK's skinning matrix of every used joint at `frame` (Blender space):
        world(frame) @ inverse(world(bind frame))."""
        matrices = []
        for armature in self.armatures:
            now = armature.world_matrices(frame)[: armature.n_used]
            bind = armature.world_matrices(self.bind_frame)[: armature.n_used]
            matrices.append(now @ np.linalg.inv(bind))
        return np.concatenate(matrices) if matrices else np.zeros((0, 4, 4))


def compose(location, quaternion_wxyz, scale):
    """(J,4,4) float64 T @ R @ S from location (J,3), unit quaternion (J,4) w,x,y,z and scale (J,3)."""
    w, x, y, z = (quaternion_wxyz[:, i] for i in range(4))
    rotation = np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
    ], axis=1)
    matrices = np.zeros((len(location), 4, 4))
    matrices[:, :3, :3] = rotation * scale[:, None, :]
    matrices[:, :3, 3] = location
    matrices[:, 3, 3] = 1.0
    return matrices


def lrs_to_blender(lrs):
    """(...,10) float32 STK loc-rot-scale -> (...,10) float64 Blender location, quaternion w,x,y,z
    (normalised), scale."""
    lrs = np.asarray(lrs, dtype=np.float64)
    out = np.empty_like(lrs)
    out[..., 0:3] = lrs[..., [0, 2, 1]]
    quaternion = np.stack([lrs[..., 6], -lrs[..., 3], -lrs[..., 5], -lrs[..., 4]], axis=-1)
    norm = np.linalg.norm(quaternion, axis=-1, keepdims=True)
    if np.any(norm == 0):
        raise SpmError("a joint has a zero quaternion: the file is damaged")
    out[..., 3:7] = quaternion / norm
    out[..., 7:10] = lrs[..., [7, 9, 8]]
    return out


def _slerp(a, b, t):
    """(J,4) shortest-path spherical interpolation of unit quaternions a -> b at t in [0, 1]."""
    dot = np.einsum("ij,ij->i", a, b)
    b = np.where(dot[:, None] < 0, -b, b)
    dot = np.abs(dot)
    angle = np.arccos(np.clip(dot, -1.0, 1.0))
    sine = np.sin(angle)
    linear = sine < 1e-6
    safe = np.where(linear, 1.0, sine)
    wa = np.where(linear, 1 - t, np.sin((1 - t) * angle) / safe)
    wb = np.where(linear, t, np.sin(t * angle) / safe)
    q = wa[:, None] * a + wb[:, None] * b
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _parent_first_order(parents):
    order, placed = [], np.zeros(len(parents), dtype=bool)
    while len(order) < len(parents):
        progressed = False
        for joint, parent in enumerate(parents):
            if not placed[joint] and (parent < 0 or placed[parent]):
                order.append(joint)
                placed[joint] = True
                progressed = True
        if not progressed:
            raise SpmError("the armature's parent links form a cycle")
    return order


class _Reader:
    def __init__(self, data, name):
        self.data, self.offset, self.name = memoryview(data), 0, name

    def take(self, size):
        if self.offset + size > len(self.data):
            raise SpmError(f"{self.name}: file ends at byte {len(self.data)}, needed {self.offset + size} "
                           "(truncated or not an SP mesh of version 1)")
        chunk = self.data[self.offset:self.offset + size]
        self.offset += size
        return chunk

    def unpack(self, fmt):
        return struct.unpack("<" + fmt, self.take(struct.calcsize("<" + fmt)))

    def string(self):
        (length,) = self.unpack("B")
        return bytes(self.take(length)).decode("utf-8", errors="replace")

    def array(self, dtype, count):
        dtype = np.dtype(dtype).newbyteorder("<")
        return np.frombuffer(self.take(dtype.itemsize * count), dtype=dtype).copy()


def unpack_normals(packed):
    """(v,) uint32 2-10-10-10 signed packed vectors -> (v,3) float64 unit vectors."""
    parts = np.stack([(packed >> shift) & 1023 for shift in (0, 10, 20)], axis=1).astype(np.int64)
    values = np.where(parts & 512, (parts - 1024) / 512.0, parts / 511.0)
    norm = np.linalg.norm(values, axis=1, keepdims=True)
    return values / np.where(norm > 0, norm, 1.0)


def read_spm(source):
    """Parse an SP mesh file (path or bytes) -> `SpmFile`, everything converted to Blender space.

    Raises SpmError naming the file and what is wrong when it is not an SP mesh version 1, is space
    partitioned (track geometry, not supported), or ends early.
    """
    if isinstance(source, (str, Path)):
        name, data = str(source), Path(source).read_bytes()
    else:
        name, data = "<bytes>", bytes(source)
    reader = _Reader(data, name)
    if bytes(reader.take(2)) != b"SP":
        raise SpmError(f"{name}: does not start with 'SP', not a SuperTuxKart mesh")
    (byte,) = reader.unpack("B")
    version, kind = byte >> 3, byte & 0x07
    if version != SPM_VERSION:
        raise SpmError(f"{name}: SP mesh version {version}, this reader knows version {SPM_VERSION}")
    if kind == TYPE_SPACE_PARTITIONED or kind not in (TYPE_SKINNED, TYPE_STATIC):
        raise SpmError(f"{name}: mesh type {kind} (space partitioned or unknown) is not supported")
    (flags,) = reader.unpack("B")
    has_normals, has_colours, has_tangents = bool(flags & 1), bool(flags & 2), bool(flags & 4)
    bounding_box = np.array(reader.unpack("6f"))
    (n_materials,) = reader.unpack("H")
    materials = [(reader.string(), reader.string()) for _ in range(n_materials)]
    skinned = kind == TYPE_SKINNED
    buffers = []
    (n_sections,) = reader.unpack("H")
    for _ in range(n_sections):
        (n_buffers,) = reader.unpack("H")
        for _ in range(n_buffers):
            n_vertices, n_indices, material = reader.unpack("IIH")
            if material >= n_materials:
                raise SpmError(f"{name}: a mesh buffer uses material {material} of {n_materials}")
            if n_indices % 3:
                raise SpmError(f"{name}: index count {n_indices} is not a multiple of 3 (not triangles)")
            buffers.append(_read_buffer(reader, n_vertices, n_indices, material, materials[material],
                                        has_normals, has_colours, has_tangents, skinned))
    spm = SpmFile(kind, has_normals, has_colours, has_tangents, bounding_box, materials, buffers)
    if skinned:
        n_armatures, spm.bind_frame = reader.unpack("BH")
        spm.armatures = [_read_armature(reader) for _ in range(n_armatures)]
        n_used = sum(a.n_used for a in spm.armatures)
        for buffer in buffers:
            if len(buffer.joints) and buffer.joints.max() >= n_used:
                raise SpmError(f"{name}: a vertex refers to joint {buffer.joints.max()}, the armatures "
                               f"have {n_used} used joints")
    if reader.offset != len(reader.data):
        raise SpmError(f"{name}: {len(reader.data) - reader.offset} bytes left after the last section "
                       "(a layout this reader does not know)")
    return spm


def _read_buffer(reader, n_vertices, n_indices, material, textures, has_normals, has_colours,
                 has_tangents, skinned):
    uv_one, uv_two = bool(textures[0]), bool(textures[1])
    fields = [("position", "<f4", (3,))]
    if has_normals:
        fields.append(("normal", "<u4"))
    if has_colours:
        # variable length (1 or 4 bytes): read vertex by vertex below
        return _read_buffer_slow(reader, n_vertices, n_indices, material, uv_one, uv_two,
                                 has_normals, has_tangents, skinned)
    if uv_one:
        fields.append(("uv", "<f2", (2,)))
        if uv_two:
            fields.append(("uv2", "<f2", (2,)))
        if has_tangents:
            fields.append(("tangent", "<u4"))
    if skinned:
        fields += [("joints", "<i2", (4,)), ("weights", "<f2", (4,))]
    dtype = np.dtype(fields)
    records = np.frombuffer(reader.take(dtype.itemsize * n_vertices), dtype=dtype)
    return _finish_buffer(reader, records, n_vertices, n_indices, material, has_normals, skinned)


def _read_buffer_slow(reader, n_vertices, n_indices, material, uv_one, uv_two, has_normals,
                      has_tangents, skinned):
    fields = [("position", "<f4", (3,))]
    if has_normals:
        fields.append(("normal", "<u4"))
    if skinned:
        fields += [("joints", "<i2", (4,)), ("weights", "<f2", (4,))]
    records = np.zeros(n_vertices, dtype=np.dtype(fields))
    for i in range(n_vertices):
        records["position"][i] = reader.unpack("3f")
        if has_normals:
            records["normal"][i] = reader.unpack("I")[0]
        (colour,) = reader.unpack("B")
        if colour != 128:
            reader.take(3)
        if uv_one:
            reader.take(4 + 4 * uv_two + 4 * has_tangents)
        if skinned:
            records["joints"][i] = reader.unpack("4h")
            records["weights"][i] = np.frombuffer(reader.take(8), dtype="<f2")
    return _finish_buffer(reader, records, n_vertices, n_indices, material, has_normals, skinned)


def _finish_buffer(reader, records, n_vertices, n_indices, material, has_normals, skinned):
    index_type = "<u2" if n_vertices > 255 else "u1"
    indices = reader.array(index_type, n_indices).astype(np.int64)
    if n_indices and indices.max() >= n_vertices:
        raise SpmError(f"{reader.name}: a triangle refers to vertex {indices.max()} of {n_vertices}")
    positions = records["position"].astype(np.float64)[:, [0, 2, 1]]
    buffer = SpmBuffer(positions=positions, triangles=indices.reshape(-1, 3)[:, ::-1].copy(),
                       material=int(material))
    if has_normals:
        buffer.normals = unpack_normals(records["normal"].astype(np.uint32))[:, [0, 2, 1]]
    if skinned:
        buffer.joints = records["joints"].astype(np.int64)
        buffer.weights = records["weights"].astype(np.float64)
    return buffer


def _read_armature(reader):
    n_used, n_joints = reader.unpack("HH")
    if n_joints == 0 or n_used > n_joints:
        raise SpmError(f"{reader.name}: armature with {n_joints} joints of which {n_used} used")
    names = [reader.string() for _ in range(n_joints)]
    inverse_rest = lrs_to_blender(reader.array("<f4", 10 * n_joints).reshape(n_joints, 10))
    parents = reader.array("<i2", n_joints).astype(np.int64)
    if parents.max() >= n_joints or parents.min() < -1 or not (parents == -1).any():
        raise SpmError(f"{reader.name}: armature parents {parents.tolist()} are not a forest")
    (n_frames,) = reader.unpack("H")
    if n_frames == 0:
        raise SpmError(f"{reader.name}: an armature has no animation frame (STK needs one)")
    numbers = np.zeros(n_frames, dtype=np.int64)
    lrs = np.zeros((n_frames, n_joints, 10))
    for f in range(n_frames):
        (numbers[f],) = reader.unpack("H")
        lrs[f] = lrs_to_blender(reader.array("<f4", 10 * n_joints).reshape(n_joints, 10))
    if np.any(np.diff(numbers) <= 0):
        raise SpmError(f"{reader.name}: animation frame numbers are not increasing")
    locals_ = compose(lrs.reshape(-1, 10)[:, 0:3], lrs.reshape(-1, 10)[:, 3:7],
                      lrs.reshape(-1, 10)[:, 7:10]).reshape(n_frames, n_joints, 4, 4)
    rest = compose(inverse_rest[:, 0:3], inverse_rest[:, 3:7], inverse_rest[:, 7:10])
    return SpmArmature(n_used=int(n_used), names=names, parents=parents, inverse_rest=rest,
                       frame_numbers=numbers, frame_locals=locals_, frame_lrs=lrs)
