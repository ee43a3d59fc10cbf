"""Every bad input gets a clear report, the operator is cancelled, and nothing in the scene changes."""

import bpy
import numpy as np
import pytest
import rigs

from cagenet_addon.properties import SKIN_CHECKPOINT_ENV


def scene_fingerprint():
    """What Skin may write: vertex groups, modifiers and parents of every mesh."""
    return {
        o.name: ([g.name for g in o.vertex_groups], [m.type for m in o.modifiers], o.parent, o.parent_type)
        for o in bpy.data.objects
        if o.type == "MESH"
    }


def assert_refused(match, operator=None):
    before = scene_fingerprint()
    with pytest.raises(RuntimeError, match=match):
        (operator or bpy.ops.object.cagenet_skin)()
    assert scene_fingerprint() == before


@pytest.fixture
def character():
    return rigs.make_character()


def test_no_armature(character):
    _, meshes = character
    rigs.select(meshes, meshes[0])
    assert_refused("No armature: select the character's mesh objects, then the armature last")


def test_no_mesh():
    armature = rigs.make_armature()
    rigs.select([armature], armature)
    assert_refused("No mesh: no mesh object is selected and armature 'Rig' parents or deforms no mesh")


def test_no_mesh_for_segment_and_show_cage():
    bpy.data.objects.remove(bpy.data.objects["Cube"])
    for operator in (bpy.ops.object.cagenet_segment, bpy.ops.object.cagenet_show_cage):
        assert_refused("No mesh: no mesh object is selected; select the character's meshes", operator)


def test_two_armatures_and_neither_active(character):
    armature, meshes = character
    other = rigs.make_armature("Other")
    rigs.select([armature, other, *meshes], meshes[0])
    assert_refused(r"2 armatures are selected \(.*\): make the one to use the active object")


def test_no_deform_bones(character):
    armature, meshes = character
    for bone in armature.data.bones:
        bone.use_deform = False
    rigs.select([*meshes, armature], armature)
    assert_refused("Armature 'Rig' has no deform bones .*: enable Deform on the bones to skin")


@pytest.mark.parametrize(
    ("transform", "value"), [("location", (0.0, 0.0, 3.0)), ("scale", (100.0, 100.0, 100.0))]
)
def test_armature_in_another_frame_than_its_meshes(character, checkpoints, transform, value):
    armature, meshes = character
    setattr(armature, transform, value)  # an armature moved off its character, or in centimetres
    body = [o for o in meshes if o.name != "Sword"]  # the sword hangs from a bone: it moves along
    rigs.select([*body, armature], armature)
    assert_refused(
        r"11 of 11 bones lie entirely outside the mesh's bounding box .*: the armature and the mesh are not "
        r"in the same frame\. .*apply the object transforms"
    )


def test_edit_mode(character):
    armature, meshes = character
    rigs.select([*meshes, armature], armature)
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        assert_refused("Skin works in Object Mode: press Tab")
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")


def test_only_empty_meshes(character):
    armature, _ = character
    empty = rigs.mesh_object("Empty Mesh", np.zeros((0, 3)), [])
    rigs.select([empty, armature], armature)
    assert_refused("No mesh with vertices is selected")


def test_huge_mesh(character):
    import cagenet_engine

    armature, _ = character
    mesh = bpy.data.meshes.new("Huge")
    mesh.vertices.add(cagenet_engine.MAX_VERTICES + 1)
    huge = bpy.data.objects.new("Huge", mesh)
    bpy.context.scene.collection.objects.link(huge)
    rigs.select([huge, armature], armature)
    assert_refused(r"The selection is too large: 4,000,001 vertices .* Skin a decimated copy")


def test_missing_checkpoint_file(character, monkeypatch):
    pytest.importorskip("cagenet_engine.pipeline", reason="needs cagenet_engine.pipeline")
    armature, meshes = character
    monkeypatch.setenv(SKIN_CHECKPOINT_ENV, "/nonexistent/skin.npz")
    rigs.select([*meshes, armature], armature)
    bpy.context.scene.cagenet_skin.method = "network"
    assert_refused("/nonexistent/skin.npz does not exist")
    bpy.context.scene.cagenet_skin.method = "heat"  # reads no checkpoint: the missing file does not stop it
    assert bpy.ops.object.cagenet_skin() == {"FINISHED"}


def test_mesh_without_faces_is_refused_by_the_engine(character, checkpoints):
    armature, _ = character
    points = rigs.mesh_object("Points", np.random.default_rng(0).random((50, 3)), [])
    rigs.select([points, armature], armature)
    assert_refused("Skin: .*")


def test_meshes_sharing_one_mesh_datablock(character):
    armature, meshes = character
    twin = bpy.data.objects.new("Head Twin", bpy.data.objects["Head"].data)
    bpy.context.scene.collection.objects.link(twin)
    rigs.select([*meshes, twin, armature], armature)
    assert_refused("Head and Head Twin share one mesh, .* Make Single User > Object & Data")
    rigs.select([bpy.data.objects["Head"], twin], twin)
    assert_refused("Head and Head Twin share one mesh", bpy.ops.object.cagenet_segment)


def test_linked_library_meshes(character, tmp_path):
    armature, meshes = character
    library_path = tmp_path / "props.blend"
    bpy.data.libraries.write(str(library_path), {bpy.data.objects["Cube"]})
    with bpy.data.libraries.load(str(library_path), link=True) as (source, target):
        target.objects = ["Cube"]
    linked = target.objects[0]
    bpy.context.scene.collection.objects.link(linked)
    rigs.select([*meshes, linked, armature], armature)
    assert_refused("Cube: linked from a library, so they cannot be changed here; make them local")
