"""Load a rigged character (.fbx, .glb, .gltf) with bpy into a `Character` (schema: training.data.character).

Runs inside the bpy module: import bpy before anything that imports pymeshlab (both ship libembree4).
Each file is imported into an EMPTY scene. What is read:

- the armature (the one that deforms the most mesh vertices when a file holds several);
- every mesh it deforms (Armature modifier or armature parenting: skinned parts) and every mesh parented
  to one of its bones (rigid parts: ground truth one-hot on that bone);
- world-space rest-pose vertices (armature in REST position), loop triangles, part ids;
- bones: names, heads, parents, Blender's deform flag, and tails by the child rule (one child: point at
  it; several: head + mean child offset; leaf: continue the parent's direction and length), because
  glTF and FBX store no tails and the importers' guesses are poor;
- weights from the vertex groups of deform bones, renormalised per vertex (Blender's armature modifier
  divides by the weight sum too); vertices with no weight copy the row of the nearest weighted vertex;
- per action, skinning matrices A(t) @ pose_b(t) @ rest_b^-1 @ A_rest^-1 (A: armature world matrix) at
  evenly spaced frames, so numpy LBS reproduces Blender's deformation.
"""

import math
import time
from pathlib import Path

import bpy
import numpy as np
from bpy_extras import anim_utils
from mathutils import Matrix
from scipy.spatial import cKDTree

from training.data.character import (
    LOADER_VERSION,
    derive_tails,
    source_hash,
    transform_points,
    unit_box_character,
)

SUPPORTED_SUFFIXES = (".fbx", ".glb", ".gltf")


class CharacterLoadError(RuntimeError):
    """The file imported but holds no usable rigged character (the message says why)."""


def import_file(path):
    """Import `path` into a fresh empty scene. Returns the importer's name."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SUPPORTED_SUFFIXES:
        raise ValueError(f"{path}: unsupported format {suffix!r}; expected one of {SUPPORTED_SUFFIXES}")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    if suffix == ".fbx":
        _allow_fbx_lights()
        bpy.ops.import_scene.fbx(filepath=str(path))
        return "fbx"
    bpy.ops.import_scene.gltf(filepath=str(path))
    return "gltf"


def _allow_fbx_lights():
    """The bpy 5.0 FBX importer sets `light.cycles.cast_shadow`, which Cycles 5.0 no longer has, and
    aborts on every file holding a light. Give the settings class that property back (lights are
    irrelevant to us; the importer only needs the assignment to succeed)."""
    probe = bpy.data.lights.new("cagenet-probe", "POINT")
    settings_class = type(probe.cycles) if hasattr(probe, "cycles") else None
    bpy.data.lights.remove(probe)
    if settings_class is not None and "cast_shadow" not in settings_class.bl_rna.properties:
        settings_class.cast_shadow = bpy.props.BoolProperty(name="Cast Shadow", default=True)


def load_file(path, *, relative_path=None, max_actions=16, frames_per_action=8):
    """Import one character file and read it into a `Character` (unit-box coordinates).

    Parameters
    ----------
    path : str or Path, a .fbx, .glb or .gltf file
    relative_path : str stored in meta["source"] (defaults to the file name)
    max_actions : int, at most this many actions are sampled (evenly spread over the sorted names)
    frames_per_action : int, frames sampled evenly over each action's frame range

    Raises CharacterLoadError when there is no armature or no mesh it moves.
    """
    started = time.perf_counter()
    path = Path(path)
    importer = import_file(path)
    character = read_scene(max_actions=max_actions, frames_per_action=frames_per_action)
    character.meta.update(
        source=relative_path or path.name,
        sha256=source_hash(path),
        importer=importer,
        load_seconds=round(time.perf_counter() - started, 3),
    )
    return character


def read_scene(*, max_actions=16, frames_per_action=8):
    """Read the rigged character of the current scene into a `Character` (see `load_file`).

    The rest pose is read whatever pose or action the scene shows; afterwards the armature is left
    in REST position with no active action.
    """
    scene = bpy.context.scene
    armature, skinned, rigid, notes = _find_rig()

    armature.data.pose_position = "REST"
    _disable_animation(armature)
    bpy.context.view_layer.update()

    bones = list(armature.data.bones)
    bone_names = [b.name for b in bones]
    bone_index = {name: i for i, name in enumerate(bone_names)}
    armature_rest = np.array(armature.matrix_world)
    heads_world = transform_points(armature_rest, np.array([b.head_local for b in bones]))
    tails_world = transform_points(armature_rest, np.array([b.tail_local for b in bones]))
    parents = np.array([bone_index[b.parent.name] if b.parent else -1 for b in bones], dtype=np.int64)
    importer_deform = np.array([b.use_deform for b in bones], dtype=bool)

    parts = [(obj, None) for obj in skinned] + [(obj, bone_index[obj.parent_bone]) for obj in rigid]
    vertices, faces, part_ids, weights, had_weight, flipped = [], [], [], [], [], []
    offset = 0
    for part, (obj, rigid_bone) in enumerate(parts):
        v, f, flip = _read_mesh(obj)
        if rigid_bone is None:
            w, has = _read_weights(obj, bone_index, importer_deform)
        else:
            w = np.zeros((len(v), len(bones)), dtype=np.float64)
            w[:, rigid_bone] = 1.0
            has = np.ones(len(v), dtype=bool)
        vertices.append(v)
        faces.append(f + offset)
        part_ids.append(np.full(len(v), part, dtype=np.int64))
        weights.append(w)
        had_weight.append(has)
        if flip:
            flipped.append(obj.name)
        offset += len(v)
    vertices = np.concatenate(vertices)
    faces = np.concatenate(faces).astype(np.int64)
    part_ids = np.concatenate(part_ids)
    weights = np.concatenate(weights)
    had_weight = np.concatenate(had_weight)
    if not had_weight.any():
        raise CharacterLoadError("no vertex carries weight on any deform bone")
    weights = _fill_unweighted(vertices, part_ids, weights, had_weight)
    weights /= weights.sum(axis=1, keepdims=True)

    tails_derived_world, tail_derived = derive_tails(heads_world, tails_world, parents)
    action_names, pose_world, pose_action, pose_frame = _sample_actions(
        scene, armature, armature_rest, max_actions, frames_per_action
    )
    meta = {
        "loader_version": LOADER_VERSION,
        "blender_version": bpy.app.version_string,
        "armature": armature.name,
        "n_armatures": sum(o.type == "ARMATURE" for o in bpy.data.objects),
        "n_unweighted": int((~had_weight).sum()),
        "flipped_parts": flipped,
        "notes": notes,
    }
    return unit_box_character(
        vertices=vertices,
        faces=faces,
        part_ids=part_ids,
        part_names=[obj.name for obj, _ in parts],
        part_rigid_bone=np.array([-1 if b is None else b for _, b in parts], dtype=np.int64),
        weights=weights,
        unweighted=~had_weight,
        bone_names=bone_names,
        heads=heads_world,
        tails=tails_derived_world,
        tails_imported=tails_world,
        tail_derived=tail_derived,
        parents=parents,
        importer_deform=importer_deform,
        pose_matrices=pose_world,
        pose_action=pose_action,
        pose_frame=pose_frame,
        action_names=action_names,
        meta=meta,
    )


def _find_rig():
    """-> (armature object, skinned mesh objects, rigid mesh objects (parented to a bone), notes)."""
    armatures = [o for o in bpy.data.objects if o.type == "ARMATURE" and len(o.data.bones) > 0]
    if not armatures:
        raise CharacterLoadError("no armature with bones in the file (nothing to skin against)")
    candidates = []
    for armature in armatures:
        skinned, rigid = [], []
        for obj in bpy.data.objects:
            if obj.type != "MESH" or len(obj.data.vertices) == 0:
                continue
            uses_modifier = any(m.type == "ARMATURE" and m.object == armature for m in obj.modifiers)
            if uses_modifier or (obj.parent == armature and obj.parent_type == "ARMATURE"):
                skinned.append(obj)
            elif obj.parent == armature and obj.parent_type == "BONE":
                if obj.parent_bone in armature.data.bones:
                    rigid.append(obj)
        n_vertices = sum(len(o.data.vertices) for o in skinned + rigid)
        candidates.append((n_vertices, armature.name, armature, skinned, rigid))
    candidates.sort(key=lambda c: (-c[0], c[1]))
    n_vertices, _, armature, skinned, rigid = candidates[0]
    if n_vertices == 0:
        raise CharacterLoadError("no mesh is deformed by or parented to a bone of the armature")
    notes = []
    ignored = [
        o.name for o in bpy.data.objects
        if o.type == "MESH" and o not in skinned and o not in rigid and o.users_collection
        and not o.name.startswith("Icosphere")  # the glTF importer's bone display shape
    ]
    if ignored:
        notes.append(f"meshes not moved by the armature, ignored: {sorted(ignored)}")
    for obj in skinned:
        for modifier in obj.modifiers:
            if modifier.type == "ARMATURE" and modifier.use_deform_preserve_volume:
                notes.append(f"{obj.name}: preserve-volume armature (dual quaternions): LBS differs")
    return armature, sorted(skinned, key=lambda o: o.name), sorted(rigid, key=lambda o: o.name), notes


def _disable_animation(armature):
    """Detach the active action and mute NLA tracks so nothing but our own assignments poses the rig."""
    if armature.animation_data is None:
        armature.animation_data_create()
    data = armature.animation_data
    data.action = None
    for track in data.nla_tracks:
        track.mute = True


def _read_mesh(obj):
    """-> (world vertices (n,3) float64, triangles (m,3) int64, flipped: bool) of the base mesh."""
    mesh = obj.data
    n = len(mesh.vertices)
    local = np.empty(n * 3, dtype=np.float64)
    mesh.vertices.foreach_get("co", local)
    matrix = np.array(obj.matrix_world)
    world = transform_points(matrix, local.reshape(n, 3))
    mesh.calc_loop_triangles()
    triangles = np.empty(len(mesh.loop_triangles) * 3, dtype=np.int64)
    mesh.loop_triangles.foreach_get("vertices", triangles)
    triangles = triangles.reshape(-1, 3)
    flipped = bool(np.linalg.det(matrix[:3, :3]) < 0)
    if flipped:  # a negative-scale transform turns the winding inside out in world space
        triangles = triangles[:, ::-1].copy()
    return world, triangles, flipped


def _read_weights(obj, bone_index, importer_deform):
    """-> (weights (n,B) float64 raw, has_weight (n,) bool) from vertex groups named like deform bones."""
    n = len(obj.data.vertices)
    weights = np.zeros((n, len(bone_index)), dtype=np.float64)
    group_to_bone = {}
    for group in obj.vertex_groups:
        bone = bone_index.get(group.name)
        if bone is not None and importer_deform[bone]:
            group_to_bone[group.index] = bone
    for vertex in obj.data.vertices:
        for element in vertex.groups:
            bone = group_to_bone.get(element.group)
            if bone is not None and element.weight > 0:
                weights[vertex.index, bone] += element.weight
    return weights, weights.sum(axis=1) > 0


def _fill_unweighted(vertices, part_ids, weights, had_weight):
    """Rows of vertices without weight copy the nearest weighted vertex (same part when it has one)."""
    missing = np.flatnonzero(~had_weight)
    if len(missing) == 0:
        return weights
    weights = weights.copy()
    for part in np.unique(part_ids[missing]):
        rows = missing[part_ids[missing] == part]
        donors = np.flatnonzero(had_weight & (part_ids == part))
        if len(donors) == 0:
            donors = np.flatnonzero(had_weight)
        _, nearest = cKDTree(vertices[donors]).query(vertices[rows])
        weights[rows] = weights[donors[nearest]]
    return weights


def _armature_actions(armature):
    """-> sorted list of (action, slot) pairs that animate pose bones of this armature."""
    found = []
    for action in bpy.data.actions:
        object_slots = [s for s in action.slots if s.target_id_type == "OBJECT"]
        preferred = [s for s in object_slots if s.identifier == "OB" + armature.name]
        for slot in preferred + [s for s in object_slots if s not in preferred]:
            channelbag = anim_utils.action_get_channelbag_for_slot(action, slot)
            if channelbag and any(c.data_path.startswith("pose.bones") for c in channelbag.fcurves):
                found.append((action, slot))
                break
    return sorted(found, key=lambda pair: pair[0].name)


def _sample_actions(scene, armature, armature_rest, max_actions, frames_per_action):
    """-> (action names, world skinning matrices (K,B,4,4), action index (K,), frame (K,))."""
    pairs = _armature_actions(armature)
    if len(pairs) > max_actions:
        chosen = np.unique(np.linspace(0, len(pairs) - 1, max_actions).round().astype(int))
        pairs = [pairs[i] for i in chosen]
    n_bones = len(armature.data.bones)
    rest_inverse = [np.linalg.inv(np.array(b.matrix_local)) for b in armature.data.bones]
    armature_rest_inverse = np.linalg.inv(armature_rest)
    matrices, action_of_frame, frames = [], [], []
    armature.data.pose_position = "POSE"
    data = armature.animation_data
    for action_number, (action, slot) in enumerate(pairs):
        for pose_bone in armature.pose.bones:
            pose_bone.matrix_basis = Matrix.Identity(4)
        data.action = action
        data.action_slot = slot
        start, end = action.frame_range
        count = frames_per_action if end > start else 1
        for frame in np.unique(np.linspace(start, end, count).round(3)):
            whole = math.floor(frame)
            scene.frame_set(whole, subframe=float(frame - whole))
            armature_now = np.array(armature.matrix_world)
            frame_matrices = np.empty((n_bones, 4, 4))
            for b, pose_bone in enumerate(armature.pose.bones):
                posed = armature_now @ np.array(pose_bone.matrix)
                frame_matrices[b] = posed @ rest_inverse[b] @ armature_rest_inverse
            matrices.append(frame_matrices)
            action_of_frame.append(action_number)
            frames.append(float(frame))
    data.action = None
    armature.data.pose_position = "REST"
    bpy.context.view_layer.update()
    matrices = np.array(matrices) if matrices else np.zeros((0, n_bones, 4, 4))
    return [a.name for a, _ in pairs], matrices, np.array(action_of_frame, dtype=np.int64), np.array(frames)


def blender_posed_vertices(character, frame):
    """Blender's own evaluated deformation of the character's sampled frame `frame` -> (n,3) float64
    in the character's unit box. The character's file must be the one imported in the current scene.
    Used to check that numpy LBS with `pose_matrices` reproduces what Blender shows."""
    armature = bpy.data.objects[character.meta["armature"]]
    _disable_animation(armature)
    slots = {action.name: slot for action, slot in _armature_actions(armature)}
    action = bpy.data.actions[character.action_names[character.pose_action[frame]]]
    armature.data.pose_position = "POSE"
    for pose_bone in armature.pose.bones:
        pose_bone.matrix_basis = Matrix.Identity(4)
    armature.animation_data.action = action
    armature.animation_data.action_slot = slots[action.name]
    time_of_frame = float(character.pose_frame[frame])
    whole = math.floor(time_of_frame)
    bpy.context.scene.frame_set(whole, subframe=time_of_frame - whole)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    posed = []
    for name in character.part_names:
        evaluated = bpy.data.objects[name].evaluated_get(depsgraph)
        mesh = evaluated.to_mesh()
        local = np.empty(len(mesh.vertices) * 3, dtype=np.float64)
        mesh.vertices.foreach_get("co", local)
        posed.append(transform_points(np.array(evaluated.matrix_world), local.reshape(-1, 3)))
        evaluated.to_mesh_clear()
    return transform_points(character.world_to_unit, np.concatenate(posed))
