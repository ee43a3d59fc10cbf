"""The headless batch end to end: `python -m cagenet_addon.batch FILES... --out DIR [--shard i/n]`."""

import os
import re
import subprocess
import sys
from pathlib import Path

import bpy
import numpy as np
import pytest
import rigs

from cagenet_addon import batch, scene_io

REPO = Path(__file__).resolve().parents[1]


def run_batch(*arguments):
    command = [sys.executable, "-m", "cagenet_addon.batch", *map(str, arguments)]  # the default budget
    return subprocess.run(
        command, cwd=REPO, env=os.environ.copy(), capture_output=True, text=True, timeout=300
    )


@pytest.fixture
def library(tmp_path):
    """char.blend (the test character, unweighted), hero.glb (the same, exported) and props.blend (no rig)."""
    bpy.data.objects.remove(bpy.data.objects["Cube"])
    rigs.make_character()
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "char.blend"))
    bpy.ops.export_scene.gltf(filepath=str(tmp_path / "hero.glb"), export_format="GLB")
    bpy.ops.wm.read_homefile(app_template="")
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "props.blend"))
    return [tmp_path / "char.blend", tmp_path / "hero.glb", tmp_path / "props.blend"]


def test_batch_rigs_each_shard_and_fails_loudly(library, tmp_path, checkpoints):
    out = tmp_path / "out"
    first = run_batch(*library, "--out", out, "--shard", "0/2")  # char.blend and props.blend
    assert first.returncode == 1, first.stdout + first.stderr
    table = first.stdout[first.stdout.index("file ") :]
    assert re.search(r"char\.blend +ok", table) and re.search(r"props\.blend +FAILED", table)
    assert "hero.glb" not in table
    assert "no armature with bones in the file" in table
    assert "2 files, 1 rigged, 1 failed" in table
    # the default method, bone heat: its stage is printed, and no cage is built
    assert "\n    bone heat\n" in first.stdout and "building the cage" not in first.stdout
    second = run_batch(*library, "--out", out, "--shard", "1/2", "--quiet")  # hero.glb
    assert second.returncode == 0, second.stdout + second.stderr
    assert "1 files, 1 rigged, 0 failed" in second.stdout
    assert sorted(p.name for p in out.iterdir()) == ["char.blend", "hero.blend"]

    bpy.ops.wm.open_mainfile(filepath=str(out / "char.blend"))
    armature = bpy.data.objects["Rig"]
    meshes = [o for o in bpy.data.objects if o.type == "MESH"]
    assert len(meshes) == 8
    for obj in meshes:
        assert {g.name for g in obj.vertex_groups} == set(rigs.DEFORM_BONES), obj.name
        assert any(m.type == "ARMATURE" and m.object == armature for m in obj.modifiers), obj.name
    bpy.ops.wm.open_mainfile(filepath=str(out / "hero.blend"))
    hero_meshes = [o for o in bpy.data.objects if o.type == "MESH" and o.vertex_groups]
    assert len(hero_meshes) >= 8


def test_batch_method_network_rigs_with_the_network_on_the_cage(library, tmp_path, checkpoints):
    out = tmp_path / "out"
    done = run_batch(library[0], "--out", out, "--method", "network")  # char.blend
    assert done.returncode == 0, done.stdout + done.stderr
    stages = [line.strip() for line in done.stdout[: done.stdout.index("file ")].splitlines()[1:]]
    assert {"building the cage", "network", "mapping to the mesh"} <= set(stages)
    assert "bone heat" not in stages and re.search(r"char\.blend +ok", done.stdout)
    bpy.ops.wm.open_mainfile(filepath=str(out / "char.blend"))
    meshes = [o for o in bpy.data.objects if o.type == "MESH"]
    assert len(meshes) == 8
    for obj in meshes:
        weights = scene_io.read_group_weights(obj, rigs.DEFORM_BONES)
        np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-5, err_msg=obj.name)


def test_batch_refuses_bad_arguments(tmp_path):
    missing = run_batch(tmp_path / "nothing.glb", "--out", tmp_path)
    assert missing.returncode == 2 and "not found" in missing.stderr
    (tmp_path / "notes.txt").write_text("not a character")
    wrong = run_batch(tmp_path / "notes.txt", "--out", tmp_path)
    assert wrong.returncode == 2 and "notes.txt" in wrong.stderr
    shard = run_batch(tmp_path / "notes.txt", "--out", tmp_path, "--shard", "2/2")
    assert shard.returncode == 2 and "0 <= i < n" in shard.stderr
    method = run_batch(tmp_path / "notes.txt", "--out", tmp_path, "--method", "cage")
    assert method.returncode == 2 and "invalid choice: 'cage'" in method.stderr
    assert "heat = bone heat on the mesh" in " ".join(run_batch("--help").stdout.split())


def test_batch_runs_as_a_script_the_way_blender_python_does(tmp_path):
    # `blender --background --python cagenet_addon/batch.py -- ARGS`: no package, arguments after "--".
    command = [
        sys.executable,
        str(REPO / "cagenet_addon" / "batch.py"),
        "--background-like",
        "--",
        str(tmp_path / "absent.fbx"),
        "--out",
        str(tmp_path),
    ]
    result = subprocess.run(command, cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert result.returncode == 2 and "not found: " in result.stderr and "absent.fbx" in result.stderr


def test_shards_partition_the_sorted_file_list():
    files = [Path(f"/lib/{name}.glb") for name in "edcba"]
    shards = [sorted(files)[i::3] for i in range(3)]
    assert sorted(sum(shards, [])) == sorted(files)
    assert batch.parse_shard("2/3") == (2, 3)
    with pytest.raises(Exception, match="i/n"):
        batch.parse_shard("two")


def test_summary_table_lists_every_file():
    results = [
        batch.FileResult(Path("a.glb"), True, 3, 1200, 20, 4.2),
        batch.FileResult(Path("b.fbx"), False, note="ValueError: broken"),
    ]
    table = batch.format_table(results)
    assert "a.glb" in table and "1,200" in table and "FAILED" in table and "ValueError: broken" in table
    assert table.endswith("2 files, 1 rigged, 1 failed")
