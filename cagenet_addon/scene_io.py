"""The Blender <-> numpy boundary: meshes and armatures out as arrays, weights, labels and cages back in.

Everything crosses as flat C-contiguous buffers through `foreach_get` / `foreach_set`; the only Python
loops are over objects, bones, distinct weight values, or (when locked or existing weights must be read,
for which Blender has no bulk API) over vertices.
"""

from dataclasses import dataclass

import bpy
import numpy as np
from mathutils import Matrix

SEGMENT_ATTRIBUTE = "cagenet_segment"
SEGMENT_MATERIAL_PREFIX = "CageSkin "
CAGE_OBJECT_NAME = "CageSkin Cage"
CAGE_MARKER = "cagenet_cage"


@dataclass
class MergedMesh:
    """Several mesh objects merged in world space.

    Attributes
    ----------
    vertices : (n, 3) float64
        World-space positions of every object's base mesh, object after object.
    faces : (m, 3) int64
        Triangles indexing `vertices` (Blender's own loop triangulation of each polygon).
    part_ids : (n,) int64
        Index into `objects` of the object each vertex comes from.
    objects : list of bpy.types.Object
    vertex_ranges : list of (start, stop)
        Rows of `vertices` that belong to each object.
    """

    vertices: np.ndarray
    faces: np.ndarray
    part_ids: np.ndarray
    objects: list
    vertex_ranges: list


def _matrix_array(matrix):
    return np.array(matrix, dtype=np.float64).reshape(4, 4)


def mesh_world_arrays(obj):
    """Base-mesh arrays of one object in world space (modifiers and shape keys are not applied).

    Returns
    -------
    vertices : (n, 3) float64
    triangles : (t, 3) int64
    """
    mesh = obj.data
    local = np.empty(len(mesh.vertices) * 3, dtype=np.float64)
    mesh.vertices.foreach_get("co", local)
    local = local.reshape(-1, 3)
    world = _matrix_array(obj.matrix_world)
    vertices = local @ world[:3, :3].T + world[:3, 3]
    mesh.calc_loop_triangles()
    triangles = np.empty(len(mesh.loop_triangles) * 3, dtype=np.int32)
    mesh.loop_triangles.foreach_get("vertices", triangles)
    return vertices, triangles.reshape(-1, 3).astype(np.int64)


def merge_objects(objects):
    """Merge mesh objects in world space into one wild mesh with part ids (see MergedMesh)."""
    vertices, faces, part_ids, ranges = [], [], [], []
    start = 0
    for part, obj in enumerate(objects):
        v, f = mesh_world_arrays(obj)
        vertices.append(v)
        faces.append(f + start)
        part_ids.append(np.full(len(v), part, dtype=np.int64))
        ranges.append((start, start + len(v)))
        start += len(v)
    return MergedMesh(
        vertices=np.ascontiguousarray(np.concatenate(vertices), dtype=np.float64),
        faces=np.ascontiguousarray(np.concatenate(faces), dtype=np.int64),
        part_ids=np.concatenate(part_ids),
        objects=list(objects),
        vertex_ranges=ranges,
    )


def skinned_bones(armature, deform_only):
    """Bones that get vertex groups, in the armature's order.

    Returns
    -------
    list of bpy.types.Bone
    """
    return [bone for bone in armature.data.bones if bone.use_deform or not deform_only]


def armature_skeleton(armature, bones):
    """World-space rest-pose skeleton of the given bones of an armature.

    A bone whose parent is not skinned (a control bone, say) takes its nearest skinned ancestor.

    Returns
    -------
    names : list of str, B entries
    heads, tails : (B, 3) float64
    parents : (B,) int64, -1 for a root
    """
    index = {bone.name: i for i, bone in enumerate(bones)}
    heads = np.array([bone.head_local for bone in bones], dtype=np.float64).reshape(-1, 3)
    tails = np.array([bone.tail_local for bone in bones], dtype=np.float64).reshape(-1, 3)
    world = _matrix_array(armature.matrix_world)
    heads = heads @ world[:3, :3].T + world[:3, 3]
    tails = tails @ world[:3, :3].T + world[:3, 3]
    parents = np.full(len(bones), -1, dtype=np.int64)
    for i, bone in enumerate(bones):
        ancestor = bone.parent
        while ancestor is not None and ancestor.name not in index:
            ancestor = ancestor.parent
        if ancestor is not None:
            parents[i] = index[ancestor.name]
    return [bone.name for bone in bones], heads, tails, parents


def read_group_weights(obj, group_names):
    """Current weights of named vertex groups (0 where a vertex is not in a group or the group is absent).

    Returns
    -------
    (n, G) float32
    """
    n = len(obj.data.vertices)
    weights = np.zeros((n, len(group_names)), dtype=np.float32)
    column = {}
    for j, name in enumerate(group_names):
        group = obj.vertex_groups.get(name)
        if group is not None:
            column[group.index] = j
    if not column:
        return weights
    # Blender has no bulk read of deform weights; this loop visits each vertex's own few groups.
    for vertex in obj.data.vertices:
        for element in vertex.groups:
            j = column.get(element.group)
            if j is not None:
                weights[vertex.index, j] = element.weight
    return weights


def write_group_weights(obj, group_names, weights):
    """Replace the contents of vertex groups with the given weights, skipping zeros.

    Each group is emptied with one call, then filled with one `VertexGroup.add` per distinct weight value.

    Parameters
    ----------
    obj : bpy.types.Object
        A mesh object with n vertices.
    group_names : list of str, G entries
        Groups are created when missing.
    weights : (n, G) float32
    """
    n = len(obj.data.vertices)
    all_vertices = list(range(n))
    for j, name in enumerate(group_names):
        group = obj.vertex_groups.get(name) or obj.vertex_groups.new(name=name)
        group.remove(all_vertices)
        column = weights[:, j]
        rows = np.flatnonzero(column > 0.0)
        if len(rows) == 0:
            continue
        values, inverse = np.unique(column[rows], return_inverse=True)
        order = np.argsort(inverse, kind="stable")
        splits = np.cumsum(np.bincount(inverse, minlength=len(values)))[:-1]
        for value, members in zip(values.tolist(), np.split(rows[order], splits), strict=True):
            group.add(members.tolist(), value, "REPLACE")


def conflicting_armature_modifiers(obj, armature, bone_names):
    """Armature modifiers of `obj` that point at another armature with a bone named like one of `bone_names`.

    Such a modifier (a hat rigged to its own one-bone armature, both bones called 'Bone') would read the
    vertex groups Skin writes for `armature` and move the mesh a second time.

    Returns
    -------
    list of bpy.types.ArmatureModifier
    """
    names = set(bone_names)
    return [
        m
        for m in obj.modifiers
        if m.type == "ARMATURE"
        and m.object is not None
        and m.object != armature
        and m.object.type == "ARMATURE"
        and names.intersection(bone.name for bone in m.object.data.bones)
    ]


def ensure_armature_modifier(obj, armature, replace=()):
    """The object's Armature modifier pointed at `armature` (an existing one is reused, else one added first).

    `replace`: modifiers of `obj` pointing at other armatures (`conflicting_armature_modifiers`); the first
    is pointed at `armature` when the object has no modifier for it yet, and the others are removed.

    Returns
    -------
    bpy.types.ArmatureModifier
    """
    modifiers = [m for m in obj.modifiers if m.type == "ARMATURE"]
    modifier = next((m for m in modifiers if m.object == armature), None)
    replace = list(replace)
    if modifier is None and replace:
        modifier = replace.pop(0)
    for other in replace:
        obj.modifiers.remove(other)
    if modifier is None:
        modifier = next((m for m in modifiers if m.object is None), None)
    if modifier is None:
        modifier = obj.modifiers.new(name="Armature", type="ARMATURE")
        obj.modifiers.move(len(obj.modifiers) - 1, 0)  # deform the base mesh, before Subdivision etc.
    modifier.object = armature
    modifier.use_vertex_groups = True
    modifier.use_bone_envelopes = False
    return modifier


def parent_keep_transform(obj, armature):
    """Parent `obj` to `armature` (object parent, not a bone) without moving it in the world."""
    if obj.parent == armature and obj.parent_type == "OBJECT":
        return
    world = obj.matrix_world.copy()
    obj.parent = armature
    obj.parent_type = "OBJECT"
    obj.matrix_parent_inverse = armature.matrix_world.inverted()
    obj.matrix_world = world


def face_labels(obj, vertex_logits):
    """Per-polygon labels: argmax of the logits averaged over the polygon's vertices (CageNet's face rule).

    Parameters
    ----------
    vertex_logits : (n, L) float
        Per-vertex logits (or one-hot labels, for a majority vote) of the object's n vertices.

    Returns
    -------
    (p,) int64, one label per polygon
    """
    mesh = obj.data
    loop_vertices = np.empty(len(mesh.loops), dtype=np.int32)
    mesh.loops.foreach_get("vertex_index", loop_vertices)
    loop_totals = np.empty(len(mesh.polygons), dtype=np.int32)
    mesh.polygons.foreach_get("loop_total", loop_totals)
    polygon_of_loop = np.repeat(np.arange(len(mesh.polygons)), loop_totals)
    logits = np.asarray(vertex_logits, dtype=np.float64)
    sums = np.zeros((len(mesh.polygons), logits.shape[1]))
    np.add.at(sums, polygon_of_loop, logits[loop_vertices])
    return (sums / np.maximum(loop_totals, 1)[:, None]).argmax(axis=1).astype(np.int64)


def segment_material(label, colour):
    """The shared material of one segment label, created on first use.

    Parameters
    ----------
    label : str
    colour : (3,) float RGB in [0, 1]
    """
    name = SEGMENT_MATERIAL_PREFIX + label
    material = bpy.data.materials.get(name) or bpy.data.materials.new(name)
    material.diffuse_color = (*colour, 1.0)
    return material


def assign_face_labels(obj, labels, materials):
    """Give each polygon the material of its label and store labels as an INT face attribute.

    Parameters
    ----------
    labels : (p,) int64, per polygon, indexing `materials`
    materials : list of bpy.types.Material, one per label
    """
    mesh = obj.data
    slot_of_label = []
    for material in materials:
        slot = mesh.materials.find(material.name)
        if slot < 0:
            mesh.materials.append(material)
            slot = len(mesh.materials) - 1
        slot_of_label.append(slot)
    slots = np.asarray(slot_of_label, dtype=np.int32)[labels]
    mesh.polygons.foreach_set("material_index", np.ascontiguousarray(slots))
    attribute = mesh.attributes.get(SEGMENT_ATTRIBUTE)
    if attribute is not None and (attribute.domain != "FACE" or attribute.data_type != "INT"):
        mesh.attributes.remove(attribute)
        attribute = None
    if attribute is None:
        attribute = mesh.attributes.new(SEGMENT_ATTRIBUTE, "INT", "FACE")
    attribute.data.foreach_set("value", np.ascontiguousarray(labels, dtype=np.int32))
    mesh.update()


def replace_cage_object(scene, vertices, faces, properties):
    """Show a cage as a wireframe object, replacing the one an earlier call made.

    Parameters
    ----------
    vertices : (c, 3) float64, world space
    faces : (f, 3) int64
    properties : dict of str -> float/int/bool, stored as custom properties (eps, encloses, ...)

    Returns
    -------
    bpy.types.Object
    """
    for old in [o for o in scene.objects if o.get(CAGE_MARKER)]:
        old_mesh = old.data
        bpy.data.objects.remove(old)
        if old_mesh.users == 0:
            bpy.data.meshes.remove(old_mesh)
    mesh = bpy.data.meshes.new(CAGE_OBJECT_NAME)
    mesh.vertices.add(len(vertices))
    mesh.vertices.foreach_set("co", np.ascontiguousarray(vertices, dtype=np.float32).ravel())
    mesh.loops.add(faces.size)
    mesh.loops.foreach_set("vertex_index", np.ascontiguousarray(faces, dtype=np.int32).ravel())
    mesh.polygons.add(len(faces))
    mesh.polygons.foreach_set("loop_start", np.arange(0, faces.size, 3, dtype=np.int32))
    mesh.update()
    mesh.validate()
    obj = bpy.data.objects.new(CAGE_OBJECT_NAME, mesh)
    obj.matrix_world = Matrix.Identity(4)
    obj.display_type = "WIRE"
    obj.show_in_front = True
    obj.hide_render = True
    obj[CAGE_MARKER] = True
    for key, value in properties.items():
        obj[key] = value
    scene.collection.objects.link(obj)
    return obj
