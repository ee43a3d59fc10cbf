"""The Blender <-> numpy boundary: arrays out in world space, weights and labels back in exactly."""

import bpy
import numpy as np
import rigs

from cagenet_addon import scene_io


def stored_weights(obj, group_names):
    """(n, G) weights and the (n,) number of groups each vertex is in, read vertex by vertex."""
    index = {obj.vertex_groups[name].index: j for j, name in enumerate(group_names)}
    weights = np.zeros((len(obj.data.vertices), len(group_names)))
    counts = np.zeros(len(obj.data.vertices), dtype=int)
    for vertex in obj.data.vertices:
        counts[vertex.index] = len(vertex.groups)
        for element in vertex.groups:
            weights[vertex.index, index[element.group]] = element.weight
    return weights, counts


def test_merge_objects_is_world_space_with_part_ids():
    armature, meshes = rigs.make_character(location=(2.0, 0.0, 0.0))
    head = bpy.data.objects["Head"]
    head.location = (0.5, 0.0, 0.0)  # object offset on top of the vertex offset
    bpy.context.view_layer.update()
    merged = scene_io.merge_objects(meshes)
    assert merged.vertices.dtype == np.float64 and merged.faces.dtype == np.int64
    assert len(merged.vertices) == sum(len(o.data.vertices) for o in meshes)
    a, b = merged.vertex_ranges[meshes.index(head)]
    np.testing.assert_array_equal(merged.part_ids[a:b], meshes.index(head))
    # Head sphere: centred at (0, 0, 1.75) in the rig, moved +2 by the character and +0.5 by the object.
    np.testing.assert_allclose(merged.vertices[a:b].mean(axis=0), (2.5, 0.0, 1.75), atol=1e-6)
    assert merged.faces.min() >= 0 and merged.faces.max() < len(merged.vertices)
    # Quads become two triangles each; Blender's triangulation covers every polygon.
    n_triangles = sum(sum(len(p.vertices) - 2 for p in o.data.polygons) for o in meshes)
    assert len(merged.faces) == n_triangles


def test_armature_skeleton_world_space_with_skipped_control_bone():
    armature, _ = rigs.make_character(location=(0.0, 1.0, 0.0))
    bones = scene_io.skinned_bones(armature, deform_only=True)
    names, heads, tails, parents = scene_io.armature_skeleton(armature, bones)
    assert names == rigs.DEFORM_BONES
    hips = names.index("hips")
    assert parents[hips] == -1  # its parent root_ctrl is not a deform bone
    assert parents[names.index("shin.L")] == names.index("thigh.L")
    np.testing.assert_allclose(heads[hips], (0.0, 1.0, 0.95), atol=1e-6)
    np.testing.assert_allclose(tails[names.index("head")], (0.0, 1.0, 1.95), atol=1e-6)
    assert len(scene_io.skinned_bones(armature, deform_only=False)) == len(rigs.CHARACTER_BONES)


def test_armature_skeleton_is_the_rest_pose_through_the_object_transform_whatever_the_pose():
    import math

    armature = rigs.make_armature(location=(1.0, 2.0, 3.0))
    armature.rotation_euler = (0.0, 0.0, math.pi / 2)
    armature.scale = (2.0, 2.0, 2.0)
    spine = armature.pose.bones["spine"]  # the arms hang from the spine: posing it would move them
    spine.rotation_mode = "XYZ"
    spine.rotation_euler = (0.7, 0.0, 0.3)
    bpy.context.view_layer.update()
    assert armature.data.pose_position == "POSE"
    names, heads, tails, _ = scene_io.armature_skeleton(armature, list(armature.data.bones))
    arm = names.index("upper_arm.L")
    # rest head (0.22, 0, 1.5) scaled by 2, turned 90 degrees about z ((x, y) -> (-y, x)), moved by (1, 2, 3)
    np.testing.assert_allclose(heads[arm], (1.0, 2.44, 6.0), atol=1e-6)
    np.testing.assert_allclose(tails[arm], (1.0, 3.1, 6.0), atol=1e-6)


def test_write_group_weights_round_trips_and_skips_zeros():
    _, meshes = rigs.make_character()
    obj = bpy.data.objects["Arm.L"]
    n = len(obj.data.vertices)
    rng = np.random.default_rng(3)
    weights = rng.random((n, 3)).astype(np.float32)
    weights[rng.random((n, 3)) < 0.4] = 0.0
    weights[:10] = (1.0, 0.0, 0.0)  # repeated values share one add() call
    names = ["a", "b", "c"]
    obj.vertex_groups.new(name="b").add(list(range(n)), 0.5, "REPLACE")  # replaced, not added to
    scene_io.write_group_weights(obj, names, weights)
    stored, counts = stored_weights(obj, names)
    np.testing.assert_allclose(stored, weights, atol=1e-7)
    np.testing.assert_array_equal(counts, (weights > 0).sum(axis=1))
    np.testing.assert_allclose(
        scene_io.read_group_weights(obj, names + ["absent"])[:, :3], weights, atol=1e-7
    )


def test_parent_keep_transform_turns_a_bone_child_into_an_object_child_in_place():
    armature, _ = rigs.make_character(location=(0.3, 0.0, 0.0))
    sword = bpy.data.objects["Sword"]
    assert sword.parent_type == "BONE"
    before = scene_io.mesh_world_arrays(sword)[0]
    scene_io.parent_keep_transform(sword, armature)
    bpy.context.view_layer.update()
    assert sword.parent == armature and sword.parent_type == "OBJECT"
    np.testing.assert_allclose(scene_io.mesh_world_arrays(sword)[0], before, atol=1e-5)


def test_a_new_armature_modifier_goes_first_in_the_stack():
    armature, meshes = rigs.make_character()
    head = bpy.data.objects["Head"]
    head.modifiers.new("Subdivision", "SUBSURF")
    scene_io.ensure_armature_modifier(head, armature)
    assert [m.type for m in head.modifiers] == ["ARMATURE", "SUBSURF"]


def test_ensure_armature_modifier_reuses_an_existing_one():
    armature, meshes = rigs.make_character()
    body = meshes[0]
    body.modifiers.new("Subdivision", "SUBSURF")
    existing = body.modifiers.new("Old Armature", "ARMATURE")
    assert scene_io.ensure_armature_modifier(body, armature) == existing
    assert scene_io.ensure_armature_modifier(body, armature) == existing
    assert [m.type for m in body.modifiers].count("ARMATURE") == 1
    assert existing.object == armature and existing.use_vertex_groups and not existing.use_bone_envelopes


def test_face_labels_average_logits_and_assign_materials_and_attribute():
    _, meshes = rigs.make_character()
    body = bpy.data.objects["Body"]
    vertices = scene_io.mesh_world_arrays(body)[0]
    upper = vertices[:, 2] > 1.25
    logits = np.stack([np.where(upper, 0.0, 1.0), np.where(upper, 3.0, 0.0)], axis=1)  # upper votes count 3x
    labels = scene_io.face_labels(body, logits)
    corners = [list(p.vertices) for p in body.data.polygons]
    expected = [int(logits[c].mean(axis=0).argmax()) for c in corners]
    np.testing.assert_array_equal(labels, expected)
    assert 0 < labels.sum() < len(labels)
    materials = [
        scene_io.segment_material(name, colour) for name, colour in (("low", (1, 0, 0)), ("up", (0, 0, 1)))
    ]
    scene_io.assign_face_labels(body, labels, materials)
    slots = [body.data.materials[p.material_index].name for p in body.data.polygons]
    assert slots == [materials[label].name for label in labels]
    attribute = body.data.attributes[scene_io.SEGMENT_ATTRIBUTE]
    assert (attribute.domain, attribute.data_type) == ("FACE", "INT")
    stored = np.empty(len(body.data.polygons), dtype=np.int32)
    attribute.data.foreach_get("value", stored)
    np.testing.assert_array_equal(stored, labels)
