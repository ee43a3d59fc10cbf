"""Segment writes one coloured material per label and a face attribute; Show Cage shows a closed cage."""

import bpy
import numpy as np
import pytest
import rigs

import cagenet_engine
from cagenet_addon import core, scene_io


def test_segment_assigns_a_labelled_material_to_every_face(checkpoints, capfd):
    from cagenet_engine import SEGMENT_LABELS

    _, meshes = rigs.make_character()
    rigs.select(meshes, meshes[0])
    assert bpy.ops.object.cagenet_segment() == {"FINISHED"}
    assert "untrained" in capfd.readouterr().out
    materials = [bpy.data.materials[scene_io.SEGMENT_MATERIAL_PREFIX + label] for label in SEGMENT_LABELS]
    colours = {tuple(np.round(m.diffuse_color[:3], 3)) for m in materials}
    assert len(colours) == len(SEGMENT_LABELS)
    for obj in meshes:
        labels = np.empty(len(obj.data.polygons), dtype=np.int32)
        obj.data.attributes[scene_io.SEGMENT_ATTRIBUTE].data.foreach_get("value", labels)
        assert labels.min() >= 0 and labels.max() < len(SEGMENT_LABELS), obj.name
        names = [obj.data.materials[p.material_index].name for p in obj.data.polygons]
        assert names == [materials[label].name for label in labels], obj.name


def test_segment_twice_reuses_materials_and_slots(checkpoints):
    _, meshes = rigs.make_character()
    rigs.select(meshes[:2], meshes[0])
    bpy.ops.object.cagenet_segment()
    n_materials, n_slots = len(bpy.data.materials), len(meshes[0].data.materials)
    bpy.ops.object.cagenet_segment()
    assert (len(bpy.data.materials), len(meshes[0].data.materials)) == (n_materials, n_slots)


def closed_manifold(obj):
    """True when every edge of the mesh is shared by exactly two faces."""
    faces = np.array([p.vertices[:] for p in obj.data.polygons])
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return bool((counts == 2).all())


def test_show_cage_makes_one_wireframe_cage_around_the_selection(checkpoints):
    import igl

    armature, meshes = rigs.make_character()
    rigs.select([*meshes, armature], armature)
    assert bpy.ops.object.cagenet_show_cage() == {"FINISHED"}
    cages = [o for o in bpy.data.objects if o.get(scene_io.CAGE_MARKER)]
    assert len(cages) == 1
    cage = cages[0]
    assert cage.display_type == "WIRE" and cage.hide_render and cage.show_in_front
    # Cage Faces 0 (the default): the budget the skinning checkpoint records (the test one: 2000), up to twice
    budget = cagenet_engine.trained_cage_faces(checkpoints[0])
    assert budget == 2000 and 0 < len(cage.data.polygons) <= 2 * budget
    assert closed_manifold(cage)
    mesh_points = scene_io.merge_objects(meshes).vertices
    cage_points, cage_faces = scene_io.mesh_world_arrays(cage)
    assert (cage_points.min(axis=0) < mesh_points.min(axis=0)).all()
    assert (cage_points.max(axis=0) > mesh_points.max(axis=0)).all()
    # What the cage says about itself holds: every vertex of the character is inside it (winding >= 0.5).
    winding = igl.fast_winding_number(cage_points, cage_faces, mesh_points)
    assert cage["encloses"] is True and winding.min() >= 0.5
    assert abs(cage["min_winding"] - winding.min()) < 0.01
    assert cage["eps"] >= 0.01 - 1e-9
    # Asked again, it replaces the first cage, and the cage is never part of the next selection.
    rigs.select([*meshes, cage, armature], armature)
    assert bpy.ops.object.cagenet_show_cage() == {"FINISHED"}
    assert len([o for o in bpy.data.objects if o.get(scene_io.CAGE_MARKER)]) == 1


def test_show_cage_needs_no_armature_and_reports_the_cage(capfd):
    _, meshes = rigs.make_character()
    rigs.select(meshes[:1], meshes[0])
    assert bpy.ops.object.cagenet_show_cage() == {"FINISHED"}
    assert "Cage 'CageSkin Cage':" in capfd.readouterr().out


@pytest.mark.parametrize("operator", ["cagenet_segment", "cagenet_show_cage"])
def test_cage_object_alone_is_not_a_target(operator):
    bpy.data.objects.remove(bpy.data.objects["Cube"])
    _, meshes = rigs.make_character()
    rigs.select(meshes[:1], meshes[0])
    bpy.ops.object.cagenet_show_cage()
    cage = next(o for o in bpy.data.objects if o.get(scene_io.CAGE_MARKER))
    rigs.select([cage], cage)
    with pytest.raises(RuntimeError, match="No mesh"):
        getattr(bpy.ops.object, operator)()


def test_segment_colours_cover_every_label():
    from cagenet_engine import SEGMENT_LABELS

    assert len(core.SEGMENT_COLOURS) == len(SEGMENT_LABELS)
