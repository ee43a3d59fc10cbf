"""0 A.D. model (PMD) and skeletal animation (PSA) files: read and write with numpy. Needs numpy only.

PMD (little-endian; versions 3 and 4 are read, version 4 is written):

    "PSMD", u32 version, u32 data_size (file size - 12)
    u32 n_vertices, [v4: u32 n_uv_sets], n_vertices x (float position[3], float normal[3],
        float uv[n_uv_sets][2] (one pair before v4), u8 bones[4] (0xFF = none), float weights[4])
    u32 n_faces, n_faces x u16[3]
    u32 n_bones, n_bones x (float translation[3], float rotation[4] quaternion x, y, z, w)
    u32 n_prop_points, each: u32 name length, name (ASCII), float translation[3],
        float rotation[4], u8 bone (0xFF = attached to the model, not to a bone)

Vertices and bone rest states are in model space (the bind pose); a bone's transform is
translation * rotation; a prop point's is bone transform * translation * rotation. Versions 1 and 2
stored vertices relative to the bind pose and are refused (the game's own data has none).

PSA: "PSSA", u32 version (1), u32 data_size, u32 name length, name, float frame length,
u32 n_bones, u32 n_frames, n_frames x n_bones x (float translation[3], float rotation[4]), the bone
transforms in model space (not relative to the parent).
"""

import struct
from dataclasses import dataclass, field

import numpy as np

NO_BONE = 0xFF


@dataclass
class PropPoint:
    """A named attachment frame: translation (3,) float64, rotation (4,) float64 quaternion x, y, z, w,
    bone int (index into the model's bones, or `NO_BONE` for the model itself)."""

    name: str
    translation: np.ndarray
    rotation: np.ndarray
    bone: int = NO_BONE


@dataclass
class Model:
    """One PMD model.

    positions, normals : (n,3) float32, model space, bind pose
    uvs : (n,U,2) float32, U texture coordinate sets
    blend_bones : (n,4) uint8 bone indices, `NO_BONE` for unused slots
    blend_weights : (n,4) float32
    faces : (m,3) int64
    rest_translations : (B,3) float32; rest_rotations : (B,4) float32 quaternions x, y, z, w
    prop_points : list of `PropPoint`
    version : int
    """

    positions: np.ndarray
    normals: np.ndarray
    uvs: np.ndarray
    blend_bones: np.ndarray
    blend_weights: np.ndarray
    faces: np.ndarray
    rest_translations: np.ndarray
    rest_rotations: np.ndarray
    prop_points: list = field(default_factory=list)
    version: int = 4

    @property
    def n_bones(self):
        return int(len(self.rest_translations))

    def rest_matrices(self):
        """(B,4,4) float64: bone rest transforms (translation * rotation), model space."""
        return transform_matrices(self.rest_translations, self.rest_rotations)

    def prop_point(self, name):
        """The `PropPoint` called `name`, or None."""
        return next((p for p in self.prop_points if p.name == name), None)


@dataclass
class Animation:
    """One PSA animation. translations (F,B,3) float32, rotations (F,B,4) float32 quaternions x, y, z,
    w (model space), frame_length float (milliseconds per frame in the game's files), name str."""

    name: str
    frame_length: float
    translations: np.ndarray
    rotations: np.ndarray

    def matrices(self, frame):
        """(B,4,4) float64 bone transforms of frame `frame`."""
        return transform_matrices(self.translations[frame], self.rotations[frame])


class PMDError(ValueError):
    """A file that is not a valid PMD or PSA file (the message says what is wrong)."""


def quaternion_matrices(quaternions):
    """(k,4) quaternions x, y, z, w -> (k,3,3) float64 rotation matrices (normalised first)."""
    q = np.asarray(quaternions, dtype=np.float64).reshape(-1, 4)
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    q = np.where(norm > 0, q / np.where(norm > 0, norm, 1), np.array([0.0, 0.0, 0.0, 1.0]))
    x, y, z, w = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=1),
    ], axis=1)


def transform_matrices(translations, rotations):
    """translations (k,3), rotations (k,4) x, y, z, w -> (k,4,4) float64 matrices translation * rotation."""
    translations = np.asarray(translations, dtype=np.float64).reshape(-1, 3)
    matrices = np.zeros((len(translations), 4, 4))
    matrices[:, :3, :3] = quaternion_matrices(rotations)
    matrices[:, :3, 3] = translations
    matrices[:, 3, 3] = 1.0
    return matrices


class _Reader:
    def __init__(self, data, what):
        self.data, self.offset, self.what = data, 0, what

    def take(self, size):
        if self.offset + size > len(self.data):
            raise PMDError(f"{self.what}: file ends early (needs {self.offset + size} bytes, has "
                           f"{len(self.data)}); the file is truncated or not a PMD/PSA file")
        chunk = self.data[self.offset:self.offset + size]
        self.offset += size
        return chunk

    def u32(self):
        return struct.unpack("<I", self.take(4))[0]

    def array(self, dtype, count):
        dtype = np.dtype(dtype)
        return np.frombuffer(self.take(dtype.itemsize * count), dtype=dtype, count=count).copy()

    def string(self):
        return self.take(self.u32()).decode("ascii", errors="replace")


def _header(reader, magic):
    found = reader.take(4)
    if found != magic:
        raise PMDError(f"{reader.what}: starts with {found!r}, expected {magic!r}")
    version, data_size = reader.u32(), reader.u32()
    if data_size != len(reader.data) - 12:
        raise PMDError(f"{reader.what}: header says {data_size} data bytes, the file has "
                       f"{len(reader.data) - 12}; the file is truncated")
    return version


def read_pmd(data, what="PMD"):
    """Parse PMD bytes (`data`: bytes) into a `Model`. `what` names the file in error messages."""
    reader = _Reader(bytes(data), what)
    version = _header(reader, b"PSMD")
    if version not in (3, 4):
        raise PMDError(f"{what}: PMD version {version}; only versions 3 and 4 (world-space vertices) "
                       "are supported")
    n_vertices = reader.u32()
    n_uv = reader.u32() if version >= 4 else 1
    vertex = np.dtype([("position", "<f4", 3), ("normal", "<f4", 3), ("uv", "<f4", (n_uv, 2)),
                       ("bones", "u1", 4), ("weights", "<f4", 4)])
    vertices = reader.array(vertex, n_vertices)
    faces = reader.array("<u2", 3 * reader.u32()).reshape(-1, 3).astype(np.int64)
    bone = np.dtype([("translation", "<f4", 3), ("rotation", "<f4", 4)])
    bones = reader.array(bone, reader.u32())
    props = []
    for _ in range(reader.u32()):
        name = reader.string()
        translation = reader.array("<f4", 3).astype(np.float64)
        rotation = reader.array("<f4", 4).astype(np.float64)
        props.append(PropPoint(name, translation, rotation, int(reader.array("u1", 1)[0])))
    if reader.offset != len(reader.data):
        raise PMDError(f"{what}: {len(reader.data) - reader.offset} bytes left after the prop points")
    if len(faces) and faces.max() >= n_vertices:
        raise PMDError(f"{what}: a face uses vertex {faces.max()}, the model has {n_vertices}")
    return Model(
        positions=vertices["position"], normals=vertices["normal"], uvs=vertices["uv"],
        blend_bones=vertices["bones"], blend_weights=vertices["weights"], faces=faces,
        rest_translations=bones["translation"], rest_rotations=bones["rotation"],
        prop_points=props, version=version,
    )


def write_pmd(model):
    """`Model` -> PMD version 4 bytes (`model.version` is ignored)."""
    n_vertices = len(model.positions)
    uvs = np.asarray(model.uvs, dtype="<f4").reshape(n_vertices, -1, 2)
    vertex = np.dtype([("position", "<f4", 3), ("normal", "<f4", 3), ("uv", "<f4", (uvs.shape[1], 2)),
                       ("bones", "u1", 4), ("weights", "<f4", 4)])
    vertices = np.zeros(n_vertices, dtype=vertex)
    vertices["position"], vertices["normal"], vertices["uv"] = model.positions, model.normals, uvs
    vertices["bones"], vertices["weights"] = model.blend_bones, model.blend_weights
    faces = np.asarray(model.faces)
    if len(faces) and (faces.min() < 0 or faces.max() >= min(n_vertices, 65536)):
        raise PMDError("faces must index the vertices with u16 indices (fewer than 65536 vertices)")
    bones = np.zeros(len(model.rest_translations), dtype=[("translation", "<f4", 3), ("rotation", "<f4", 4)])
    bones["translation"], bones["rotation"] = model.rest_translations, model.rest_rotations
    body = [struct.pack("<II", n_vertices, uvs.shape[1]), vertices.tobytes(),
            struct.pack("<I", len(faces)), faces.astype("<u2").tobytes(),
            struct.pack("<I", len(bones)), bones.tobytes(), struct.pack("<I", len(model.prop_points))]
    for prop in model.prop_points:
        name = prop.name.encode("ascii")
        body += [struct.pack("<I", len(name)), name, np.asarray(prop.translation, "<f4").tobytes(),
                 np.asarray(prop.rotation, "<f4").tobytes(), struct.pack("<B", prop.bone)]
    payload = b"".join(body)
    return b"PSMD" + struct.pack("<II", 4, len(payload)) + payload


def read_psa(data, what="PSA"):
    """Parse PSA bytes (`data`: bytes) into an `Animation`."""
    reader = _Reader(bytes(data), what)
    version = _header(reader, b"PSSA")
    if version != 1:
        raise PMDError(f"{what}: PSA version {version}; only version 1 is supported")
    name = reader.string()
    frame_length = struct.unpack("<f", reader.take(4))[0]
    n_bones, n_frames = reader.u32(), reader.u32()
    states = reader.array([("translation", "<f4", 3), ("rotation", "<f4", 4)], n_bones * n_frames)
    states = states.reshape(n_frames, n_bones)
    return Animation(name, float(frame_length), states["translation"], states["rotation"])


def write_psa(animation):
    """`Animation` -> PSA version 1 bytes."""
    n_frames, n_bones = animation.translations.shape[:2]
    states = np.zeros((n_frames, n_bones), dtype=[("translation", "<f4", 3), ("rotation", "<f4", 4)])
    states["translation"], states["rotation"] = animation.translations, animation.rotations
    name = animation.name.encode("ascii")
    payload = b"".join([struct.pack("<I", len(name)), name, struct.pack("<fII", animation.frame_length,
                        n_bones, n_frames), states.tobytes()])
    return b"PSSA" + struct.pack("<II", 1, len(payload)) + payload
