"""Small rig fixtures built with bpy: a multi-object capsule character with an armature and wild parts.

Kept small (about 3K vertices) so a Skin run in a test takes seconds.
"""

import bpy
import numpy as np

# name -> (head, tail, parent, deform)
CHARACTER_BONES = {
    "root_ctrl": ((0.0, 0.0, 0.0), (0.0, -0.3, 0.0), None, False),
    "hips": ((0.0, 0.0, 0.95), (0.0, 0.0, 1.2), "root_ctrl", True),
    "spine": ((0.0, 0.0, 1.2), (0.0, 0.0, 1.55), "hips", True),
    "head": ((0.0, 0.0, 1.55), (0.0, 0.0, 1.95), "spine", True),
    "upper_arm.L": ((0.22, 0.0, 1.5), (0.55, 0.0, 1.5), "spine", True),
    "lower_arm.L": ((0.55, 0.0, 1.5), (0.9, 0.0, 1.5), "upper_arm.L", True),
    "upper_arm.R": ((-0.22, 0.0, 1.5), (-0.55, 0.0, 1.5), "spine", True),
    "lower_arm.R": ((-0.55, 0.0, 1.5), (-0.9, 0.0, 1.5), "upper_arm.R", True),
    "thigh.L": ((0.1, 0.0, 0.95), (0.1, 0.0, 0.5), "hips", True),
    "shin.L": ((0.1, 0.0, 0.5), (0.1, 0.0, 0.05), "thigh.L", True),
    "thigh.R": ((-0.1, 0.0, 0.95), (-0.1, 0.0, 0.5), "hips", True),
    "shin.R": ((-0.1, 0.0, 0.5), (-0.1, 0.0, 0.05), "thigh.R", True),
}
DEFORM_BONES = [name for name, (_, _, _, deform) in CHARACTER_BONES.items() if deform]
# The character with hands and feet: every one of the 8 segmentation labels has a bone (Segment By
# Armature); the shins end at the ankles, the feet point forward (-Y) to the soles.
HUMANOID_BONES = {
    **CHARACTER_BONES,
    "hand.L": ((0.9, 0.0, 1.5), (1.0, 0.0, 1.5), "lower_arm.L", True),
    "hand.R": ((-0.9, 0.0, 1.5), (-1.0, 0.0, 1.5), "lower_arm.R", True),
    "shin.L": ((0.1, 0.0, 0.5), (0.1, 0.0, 0.1), "thigh.L", True),
    "shin.R": ((-0.1, 0.0, 0.5), (-0.1, 0.0, 0.1), "thigh.R", True),
    "foot.L": ((0.1, 0.0, 0.1), (0.1, -0.1, 0.0), "shin.L", True),
    "foot.R": ((-0.1, 0.0, 0.1), (-0.1, -0.1, 0.0), "shin.R", True),
}
# Two bones in a chain up a tube: an armature, but not a humanoid one (no arms, no legs, no head).
TWO_BONE_CHAIN = {
    "Bone": ((0.0, 0.0, 0.1), (0.0, 0.0, 0.5), None, True),
    "Bone.001": ((0.0, 0.0, 0.5), (0.0, 0.0, 0.9), "Bone", True),
}
# IK pole targets as importers leave them (Deform on), 1 in front of the knees: outside the character's
# box grown by 10% (the sword reaches 0.62 forward), one hanging from a thigh, one from the control bone.
POLE_TARGETS = {
    "PoleTarget.L": ((0.1, -1.0, 0.5), (0.1, -1.1, 0.5), "thigh.L", True),
    "PoleTarget.R": ((-0.1, -1.0, 0.5), (-0.1, -1.1, 0.5), "root_ctrl", True),
}


def make_armature(name="Rig", bones=CHARACTER_BONES, location=(0.0, 0.0, 0.0)):
    """An armature object with the given bones (edit bones created in object space)."""
    data = bpy.data.armatures.new(name)
    armature = bpy.data.objects.new(name, data)
    armature.location = location
    bpy.context.scene.collection.objects.link(armature)
    bpy.context.view_layer.objects.active = armature
    bpy.ops.object.mode_set(mode="EDIT")
    for bone_name, (head, tail, parent, deform) in bones.items():
        edit_bone = data.edit_bones.new(bone_name)
        edit_bone.head, edit_bone.tail = head, tail
        edit_bone.use_deform = deform
        if parent is not None:
            edit_bone.parent = data.edit_bones[parent]
    bpy.ops.object.mode_set(mode="OBJECT")
    return armature


def mesh_object(name, vertices, faces):
    """A mesh object from (n,3) vertices and (m,k) faces, linked to the scene."""
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(np.asarray(vertices).tolist(), [], [list(map(int, face)) for face in faces])
    mesh.update()
    obj = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def capsule(radius, start, end, sides=16, rings=10):
    """Vertices and quads of a closed tube with flat caps from `start` to `end`.

    Returns
    -------
    vertices : (sides * rings + 2, 3) float64
    faces : list of index lists (quads and cap triangles)
    """
    start, end = np.asarray(start, dtype=np.float64), np.asarray(end, dtype=np.float64)
    axis = end - start
    axis_unit = axis / np.linalg.norm(axis)
    helper = np.array([0.0, 0.0, 1.0]) if abs(axis_unit[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(axis_unit, helper)
    u /= np.linalg.norm(u)
    w = np.cross(axis_unit, u)
    angles = np.linspace(0.0, 2 * np.pi, sides, endpoint=False)
    ring = radius * (np.cos(angles)[:, None] * u + np.sin(angles)[:, None] * w)
    heights = np.linspace(0.0, 1.0, rings)
    vertices = (start + heights[:, None, None] * axis + ring[None]).reshape(-1, 3)
    vertices = np.vstack([vertices, start, end])
    faces = []
    for r in range(rings - 1):
        for s in range(sides):
            a, b = r * sides + s, r * sides + (s + 1) % sides
            faces.append([a, b, b + sides, a + sides])
    bottom, top = len(vertices) - 2, len(vertices) - 1
    for s in range(sides):
        faces.append([bottom, (s + 1) % sides, s])
        faces.append([top, (rings - 1) * sides + s, (rings - 1) * sides + (s + 1) % sides])
    return vertices, faces


def uv_sphere(radius, centre, segments=16, rings=10):
    """Vertices and faces of a UV sphere (via bmesh-free numpy), as for `capsule`."""
    centre = np.asarray(centre, dtype=np.float64)
    theta = np.linspace(0.0, np.pi, rings + 1)[1:-1]
    phi = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack(
        [
            np.sin(theta)[:, None] * np.cos(phi),
            np.sin(theta)[:, None] * np.sin(phi),
            np.repeat(np.cos(theta)[:, None], segments, axis=1),
        ],
        axis=-1,
    ).reshape(-1, 3)
    vertices = np.vstack([ring * radius + centre, centre + (0, 0, radius), centre - (0, 0, radius)])
    faces = []
    for r in range(rings - 2):
        for s in range(segments):
            a, b = r * segments + s, r * segments + (s + 1) % segments
            faces.append([a, b, b + segments, a + segments])
    north, south = len(vertices) - 2, len(vertices) - 1
    last = (rings - 2) * segments
    for s in range(segments):
        faces.append([north, (s + 1) % segments, s])
        faces.append([south, last + s, last + (s + 1) % segments])
    return vertices, faces


def as_soup(vertices, faces):
    """Triangle soup: every triangle its own three vertices, every other one flipped."""
    triangles = []
    for face in faces:
        triangles.extend([face[0], face[i], face[i + 1]] for i in range(1, len(face) - 1))
    triangles = np.asarray(triangles)
    triangles[1::2] = triangles[1::2, ::-1]
    soup_vertices = np.asarray(vertices)[triangles.ravel()]
    return soup_vertices, np.arange(len(soup_vertices)).reshape(-1, 3)


def make_character(location=(0.0, 0.0, 0.0), bones=CHARACTER_BONES):
    """A multi-object capsule character: armature 'Rig' (with `bones`) and eight mesh parts, some wild.

    Parts: Body, Head, Arm.L, Arm.R, Legs (both legs, two components), Eyes (two spheres inside the
    head), Belt (a triangle soup with flipped faces around the hips), Sword (a box parented to the right
    forearm bone). None is parented to the armature except the sword, which is bone-parented.

    Returns
    -------
    armature : bpy.types.Object
    meshes : list of bpy.types.Object
    """
    offset = np.asarray(location, dtype=np.float64)
    armature = make_armature(bones=bones, location=location)
    parts = {
        "Body": capsule(0.2, (0, 0, 0.9), (0, 0, 1.6)),
        "Head": uv_sphere(0.17, (0, 0, 1.75)),
        "Arm.L": capsule(0.06, (0.18, 0, 1.5), (0.95, 0, 1.5), rings=14),
        "Arm.R": capsule(0.06, (-0.18, 0, 1.5), (-0.95, 0, 1.5), rings=14),
    }
    left_leg, left_faces = capsule(0.08, (0.1, 0, 0.95), (0.1, 0, 0.0), rings=14)
    right_leg, right_faces = capsule(0.08, (-0.1, 0, 0.95), (-0.1, 0, 0.0), rings=14)
    parts["Legs"] = (
        np.vstack([left_leg, right_leg]),
        left_faces + [[i + len(left_leg) for i in f] for f in right_faces],
    )
    left_eye, eye_faces = uv_sphere(0.03, (0.06, -0.1, 1.78), segments=8, rings=6)
    right_eye, _ = uv_sphere(0.03, (-0.06, -0.1, 1.78), segments=8, rings=6)
    parts["Eyes"] = (
        np.vstack([left_eye, right_eye]),
        eye_faces + [[i + len(left_eye) for i in f] for f in eye_faces],
    )
    parts["Belt"] = as_soup(*capsule(0.22, (0, 0, 0.92), (0, 0, 1.02), sides=20, rings=3))
    meshes = [mesh_object(name, vertices + offset, faces) for name, (vertices, faces) in parts.items()]
    sword_vertices, sword_faces = capsule(0.02, (-0.95, 0, 1.5), (-0.95, -0.6, 1.5), sides=6, rings=4)
    sword = mesh_object("Sword", sword_vertices + offset, sword_faces)
    world = sword.matrix_world.copy()
    sword.parent = armature
    sword.parent_type = "BONE"
    sword.parent_bone = "lower_arm.R"
    bpy.context.view_layer.update()
    sword.matrix_world = world
    meshes.append(sword)
    bpy.context.view_layer.update()
    return armature, meshes


def pose_with_action(armature, name="Walk"):
    """Key a pose at frames 1 and 20 on several bones (the right forearm, which carries the sword, too) and
    go to frame 1, as glTF and FBX importers leave an animated character.

    Returns
    -------
    bpy.types.Action
    """
    poses = {
        "spine": (0.96, 0.2, 0.0, 0.2),
        "lower_arm.R": (0.8, 0.0, 0.6, 0.0),
        "thigh.L": (0.9, -0.43, 0.0, 0.0),
        "root_ctrl": (0.98, 0.0, 0.0, 0.2),
    }
    for bone_name, quaternion in poses.items():
        pose_bone = armature.pose.bones[bone_name]
        pose_bone.rotation_mode = "QUATERNION"
        pose_bone.rotation_quaternion = quaternion
        pose_bone.location = (0.0, 0.05, 0.0)
        for frame in (1, 20):
            pose_bone.keyframe_insert("rotation_quaternion", frame=frame)
            pose_bone.keyframe_insert("location", frame=frame)
    action = armature.animation_data.action
    action.name = name
    bpy.context.scene.frame_set(1)
    return action


def select(objects, active):
    """Select exactly `objects` and make `active` the active object."""
    for obj in bpy.context.view_layer.objects:
        obj.select_set(False)
    for obj in objects:
        obj.select_set(True)
    bpy.context.view_layer.objects.active = active
