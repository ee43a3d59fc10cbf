"""Doom 3 .md5mesh / .md5anim reader (numpy only): skinned meshes, joints and animations.

Red Eclipse ships some of its characters (the drone) as MD5 version 10 text files, which Blender cannot
import. What this reads, after stripping // comments:

    .md5mesh  numJoints N, numMeshes M,
              joints { "name" parent ( x y z ) ( qx qy qz ) }     bind pose in model space
              mesh { numverts K; vert i ( u v ) first_weight weight_count;
                     numtris T; tri i a b c;
                     numweights W; weight i joint bias ( x y z ) }  offsets in the joint's frame
    .md5anim  numFrames F, numJoints N, numAnimatedComponents C, frameRate r,
              hierarchy { "name" parent flags first_component }
              baseframe { ( x y z ) ( qx qy qz ) }                 local to the parent joint
              frame k { C floats }                                 flags bits 1,2,4 replace x,y,z and
                                                                   8,16,32 qx,qy,qz, in that order

Quaternions are unit with w = -sqrt(1 - x^2 - y^2 - z^2) (the format's convention). A vertex lies at
sum(bias * (joint position + joint rotation applied to the offset)) over its weights. Coordinates are
returned as stored (Red Eclipse is z up); converting them is the caller's business.
"""

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from training.data.pmd import quaternion_matrices, transform_matrices


class MD5FormatError(ValueError):
    """The text is not a well-formed MD5 version 10 file (the message says what is wrong)."""


@dataclass
class MD5Mesh:
    """One .md5mesh: positions (n,3) float64 in the bind pose; triangles (m,3) int64 as stored;
    vertex_mesh (n,) int64 mesh number of each vertex, mesh_names (the meshes' shaders); weights (n,J)
    float64 raw bias sums per joint; joint_names, joint_parents (J,) int64, bind (J,4,4) model-space
    joint matrices."""

    positions: np.ndarray
    triangles: np.ndarray
    vertex_mesh: np.ndarray
    mesh_names: list
    weights: np.ndarray
    joint_names: list
    joint_parents: np.ndarray
    bind: np.ndarray


@dataclass
class MD5Anim:
    """One .md5anim: joint_names, joint_parents (J,), framerate, and frames (F,J,4,4) model-space joint
    matrices."""

    joint_names: list
    joint_parents: np.ndarray
    framerate: float
    frames: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 4, 4)))


def quaternion_w(xyz):
    """(...,4) unit quaternions (x,y,z,w) from the stored (...,3) parts, w <= 0 (MD5's convention)."""
    xyz = np.asarray(xyz, dtype=np.float64)
    w = -np.sqrt(np.maximum(0.0, 1.0 - (xyz * xyz).sum(axis=-1, keepdims=True)))
    return np.concatenate([xyz, w], axis=-1)


def _matrices(positions, quaternions):
    """(...,4,4) rigid matrices from (...,3) positions and (...,4) quaternions (x,y,z,w)."""
    return transform_matrices(positions, quaternions).reshape(np.shape(positions)[:-1] + (4, 4))


def _tokens(path):
    text = Path(path).read_text(encoding="utf-8", errors="replace")
    text = re.sub(r"//[^\n]*", " ", text)
    return re.findall(r'"[^"]*"|[{}()]|[^\s{}()"]+', text)


class _Reader:
    def __init__(self, path):
        self.path, self.tokens, self.at = path, _tokens(path), 0

    def next(self):
        if self.at >= len(self.tokens):
            raise MD5FormatError(f"{self.path}: the file ends too early")
        self.at += 1
        return self.tokens[self.at - 1]

    def expect(self, token):
        got = self.next()
        if got != token:
            raise MD5FormatError(f"{self.path}: expected {token!r}, found {got!r} (token {self.at})")

    def number(self, kind=float):
        token = self.next()
        try:
            return kind(token)
        except ValueError:
            raise MD5FormatError(f"{self.path}: expected a number, found {token!r} "
                                 f"(token {self.at})") from None

    def vector(self, n):
        self.expect("(")
        values = [self.number() for _ in range(n)]
        self.expect(")")
        return values

    def string(self):
        token = self.next()
        if not (token.startswith('"') and token.endswith('"')):
            raise MD5FormatError(f"{self.path}: expected a quoted name, found {token!r}")
        return token[1:-1]

    def header(self):
        self.expect("MD5Version")
        version = self.number(int)
        if version != 10:
            raise MD5FormatError(f"{self.path}: MD5Version {version}; this reader reads version 10")


def read_md5mesh(path):
    """Parse one .md5mesh into an `MD5Mesh`. Raises `MD5FormatError` when malformed."""
    r = _Reader(path)
    r.header()
    counts, names, parents, positions, quaternions = {}, [], [], [], []
    meshes = []
    while r.at < len(r.tokens):
        key = r.next()
        if key == "commandline":
            r.next()
        elif key in ("numJoints", "numMeshes"):
            counts[key] = r.number(int)
        elif key == "joints":
            r.expect("{")
            for _ in range(counts.get("numJoints", 0)):
                names.append(r.string())
                parents.append(r.number(int))
                positions.append(r.vector(3))
                quaternions.append(r.vector(3))
            r.expect("}")
        elif key == "mesh":
            meshes.append(_read_mesh_block(r))
        else:
            raise MD5FormatError(f"{path}: unexpected {key!r} at token {r.at}")
    if len(names) != counts.get("numJoints", -1) or len(meshes) != counts.get("numMeshes", -1):
        raise MD5FormatError(f"{path}: {len(names)} joints and {len(meshes)} meshes, the header says "
                             f"{counts.get('numJoints')} and {counts.get('numMeshes')}")
    parents = np.array(parents, dtype=np.int64)
    if len(parents) and (parents >= np.arange(len(parents))).any():
        raise MD5FormatError(f"{path}: a joint's parent does not come before it")
    joint_q = quaternion_w(np.array(quaternions, dtype=np.float64).reshape(-1, 3))
    joint_p = np.array(positions, dtype=np.float64).reshape(-1, 3)
    rotations = quaternion_matrices(joint_q)
    all_positions, all_triangles, vertex_mesh, all_weights, offset = [], [], [], [], 0
    for number, (_shader, verts, tris, weights) in enumerate(meshes):
        n = len(verts)
        w = np.zeros((n, len(names)))
        p = np.zeros((n, 3))
        for i, (first, count) in enumerate(verts):
            if first < 0 or count < 0 or first + count > len(weights):
                raise MD5FormatError(f"{path}: mesh {number} vertex {i} uses weights {first} to "
                                     f"{first + count - 1}, the mesh has {len(weights)}")
            for joint, bias, local in weights[first:first + count]:
                if not 0 <= joint < len(names):
                    raise MD5FormatError(f"{path}: mesh {number} weight names joint {joint} of {len(names)}")
                p[i] += bias * (joint_p[joint] + rotations[joint] @ local)
                w[i, joint] += bias
        if len(tris) and (np.max(tris) >= n or np.min(tris) < 0):
            raise MD5FormatError(f"{path}: mesh {number} has a triangle outside its {n} vertices")
        all_positions.append(p)
        all_triangles.append(np.asarray(tris, dtype=np.int64).reshape(-1, 3) + offset)
        vertex_mesh.append(np.full(n, number, dtype=np.int64))
        all_weights.append(w)
        offset += n
    return MD5Mesh(
        positions=np.concatenate(all_positions) if meshes else np.zeros((0, 3)),
        triangles=np.concatenate(all_triangles) if meshes else np.zeros((0, 3), dtype=np.int64),
        vertex_mesh=np.concatenate(vertex_mesh) if meshes else np.zeros(0, dtype=np.int64),
        mesh_names=[m[0] for m in meshes],
        weights=np.concatenate(all_weights) if meshes else np.zeros((0, len(names))),
        joint_names=names, joint_parents=parents, bind=_matrices(joint_p, joint_q))


def _read_mesh_block(r):
    """(shader, verts [(first, count)], tris [(a,b,c)], weights [(joint, bias, (3,) offset)])."""
    r.expect("{")
    shader, verts, tris, weights, counts = "", [], [], [], {}
    while True:
        key = r.next()
        if key == "}":
            held = {"numverts": len(verts), "numtris": len(tris), "numweights": len(weights)}
            if any(counts.get(k, n) != n for k, n in held.items()):
                raise MD5FormatError(f"{r.path}: a mesh block holds {held}, its counts say {counts}")
            return shader, verts, tris, weights
        if key == "shader":
            shader = r.string()
        elif key in ("numverts", "numtris", "numweights"):
            counts[key] = r.number(int)
        elif key == "vert":
            r.number(int)
            r.vector(2)
            verts.append((r.number(int), r.number(int)))
        elif key == "tri":
            r.number(int)
            tris.append((r.number(int), r.number(int), r.number(int)))
        elif key == "weight":
            r.number(int)
            weights.append((r.number(int), r.number(), np.array(r.vector(3))))
        else:
            raise MD5FormatError(f"{r.path}: unexpected {key!r} in a mesh block (token {r.at})")


def read_md5anim(path):
    """Parse one .md5anim into an `MD5Anim` (model-space joint matrices per frame)."""
    r = _Reader(path)
    r.header()
    counts, hierarchy, base, frames = {}, [], [], {}
    while r.at < len(r.tokens):
        key = r.next()
        if key == "commandline":
            r.next()
        elif key in ("numFrames", "numJoints", "numAnimatedComponents"):
            counts[key] = r.number(int)
        elif key == "frameRate":
            counts[key] = r.number()
        elif key == "hierarchy":
            r.expect("{")
            for _ in range(counts.get("numJoints", 0)):
                hierarchy.append((r.string(), r.number(int), r.number(int), r.number(int)))
            r.expect("}")
        elif key == "bounds":
            r.expect("{")
            for _ in range(counts.get("numFrames", 0)):
                r.vector(3)
                r.vector(3)
            r.expect("}")
        elif key == "baseframe":
            r.expect("{")
            for _ in range(counts.get("numJoints", 0)):
                base.append(r.vector(3) + r.vector(3))
            r.expect("}")
        elif key == "frame":
            number = r.number(int)
            r.expect("{")
            frames[number] = [r.number() for _ in range(counts.get("numAnimatedComponents", 0))]
            r.expect("}")
        else:
            raise MD5FormatError(f"{path}: unexpected {key!r} at token {r.at}")
    n_joints, n_frames = counts.get("numJoints", 0), counts.get("numFrames", 0)
    if len(hierarchy) != n_joints or len(base) != n_joints or sorted(frames) != list(range(n_frames)):
        raise MD5FormatError(f"{path}: {len(hierarchy)} joints in the hierarchy, {len(base)} in the "
                             f"baseframe and frames {sorted(frames)[:3]}..., the header says "
                             f"{n_joints} joints and {n_frames} frames")
    parents = np.array([h[1] for h in hierarchy], dtype=np.int64)
    if len(parents) and (parents >= np.arange(len(parents))).any():
        raise MD5FormatError(f"{path}: a joint's parent does not come before it")
    local = np.tile(np.array(base, dtype=np.float64).reshape(1, n_joints, 6), (n_frames, 1, 1))
    n_components = counts.get("numAnimatedComponents", 0)
    for joint, (name, _parent, flags, first) in enumerate(hierarchy):
        column = first
        if first < 0 or first + bin(flags & 63).count("1") > n_components:
            raise MD5FormatError(f"{path}: joint {name!r} animates components from {first} on, past the "
                                 f"{n_components} each frame holds")
        for component in range(6):
            if flags & (1 << component):
                local[:, joint, component] = [frames[f][column] for f in range(n_frames)]
                column += 1
    matrices = _matrices(local[..., :3], quaternion_w(local[..., 3:]))
    world = np.empty_like(matrices)
    for joint, parent in enumerate(parents):
        world[:, joint] = matrices[:, joint] if parent < 0 else world[:, parent] @ matrices[:, joint]
    return MD5Anim(joint_names=[h[0] for h in hierarchy], joint_parents=parents,
                   framerate=float(counts.get("frameRate", 24.0)), frames=world)
