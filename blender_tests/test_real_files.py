"""The real-file acceptance check (scripts/real_files.py) on one shared character per importer and quirk.

Each case runs `real_files.run_file`: the same per-file check as the full run, in its own Blender
process (a fresh process is what a user has when they first press a button, and an importer crash
costs one test). The shared characters folder ($CAGENET_DATA, else /work/shared/data/characters) is
not in the repository: without it these tests skip.

The quick cases leave Segment out (it takes 20 s and more on these files); the slow ones (larger files,
`pytest -m slow`) run the whole workflow, Segment included on humanoids.
"""

import importlib.util
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "real_files.py"
_spec = importlib.util.spec_from_file_location("real_files", SCRIPT)
real_files = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(real_files)

DATA = real_files.data_dir()
needs_data = pytest.mark.skipif(
    not DATA.is_dir(),
    reason=f"shared characters folder {DATA} is missing (set ${real_files.DATA_ENV} to where it is)",
)

# (quirk, path under the characters folder); seconds are this 2-core machine's, shared with other work
QUICK_CASES = [
    # the glTF importer leaves the first frame of the first animation on the bones (about 4-10 s)
    ("posed glTF", "khronos_gltf_samples/RiggedSimple/RiggedSimple.glb"),
    # IK pole targets (deform bones) far outside the mesh's bounding box; posed too (about 10-20 s)
    ("pole targets outside the mesh", "quaternius_fbx/Animated_Men_Characters_Feb_2019/Male_Casual.fbx"),
    # the stock bpy 5.0 FBX importer aborts on the light in this file; posed too (about 10-20 s)
    ("FBX with a light", "quaternius_fbx/Animals_Pack_Oct_2016/bird.fbx"),
    # 12 rigid parts parented to bones with no vertex groups, plus 2 skinned meshes (about 10-40 s)
    ("rigid multi-part FBX", "quaternius_fbx/Animated_Robot_Oct_2018/Robot.fbx"),
]
SLOW_CASES = [
    # posed KayKit glTF with 76 actions, helmet and weapons parented to bones; humanoid, so Segment runs
    # (about 35-90 s)
    ("rigid multi-part posed glTF, Segment", "kaykit/adventurers_1.0_Knight_defold/Knight.glb"),
]
FBX_IMPORTERS = ("fbx (stock)", "fbx (stock aborts on a light; loader workaround)")


def assert_passes(record):
    failed = {name: detail for name, (ok, detail) in record["checks"].items() if not ok}
    assert record["result"] == "pass", (
        f"{record['path']} ({record.get('importer')}): {record['result']}: {record['message']}; "
        f"failed checks: {failed}"
    )
    assert not failed


@needs_data
@pytest.mark.parametrize("quirk, relative_path", QUICK_CASES, ids=[c[0] for c in QUICK_CASES])
def test_real_file_quick(quirk, relative_path):
    record = real_files.run_file(DATA, relative_path, segment_humanoids=False)
    if relative_path.endswith(".fbx"):  # imported, by the stock importer or (said so) the workaround
        assert record["importer"] in FBX_IMPORTERS
    assert record["parts"] >= 1 and record["vertices"] > 0 and record["bones"] > 0
    assert_passes(record)
    assert {"cage_first", "weighted", "pose", "undo", "cage"} <= set(record["checks"])


@pytest.mark.slow
@needs_data
@pytest.mark.parametrize("quirk, relative_path", SLOW_CASES, ids=[c[0] for c in SLOW_CASES])
def test_real_file_whole_workflow(quirk, relative_path):
    record = real_files.run_file(DATA, relative_path)
    assert record["parts"] > 1
    assert_passes(record)
    if record["humanoid"]:
        assert "segment" in record["checks"]


@needs_data
def test_b3d_files_are_listed_as_not_importable():
    importable, not_importable = real_files.list_files(DATA)
    assert not_importable and all(p.endswith(".b3d") for p in not_importable)
    assert not any(p.endswith(".b3d") for p in importable)
    assert all(p.rsplit(".", 1)[-1].lower() in ("glb", "gltf", "fbx") for p in importable)


def test_only_a_riggers_reason_makes_a_refusal_acceptable():
    def concluded(refusal, acceptable, checks):
        record = {"checks": checks}
        real_files._conclude(record, refusal, acceptable)
        return record["result"]

    no_armature = "Skin: No armature: select the character's mesh objects, then the armature last"
    posed = "Skin: Armature 'Rig' is posed (bones hips): set Pose Position to Rest Position"
    assert real_files._refusal_reason(no_armature) is not None
    assert real_files._refusal_reason(posed) is None
    assert concluded(no_armature, True, {}) == "refused"
    assert concluded(no_armature, True, {"cage_first": (False, "AttributeError")}) == "failed"
    assert concluded(posed, False, {}) == "failed"
    assert concluded(None, False, {"weighted": (True, "")}) == "pass"
    assert concluded(None, False, {"weighted": (True, ""), "undo": (False, "3 groups left")}) == "failed"


def test_table_counts_and_lists_every_file(tmp_path):
    records = [
        {
            "path": "a.glb",
            "importer": "gltf (stock)",
            "parts": 2,
            "vertices": 10,
            "bones": 3,
            "humanoid": True,
            "result": "pass",
            "seconds": {"skin": 1.5},
            "checks": {"weighted": [True, ""]},
            "message": "",
            "notes": ["cage 3000 faces"],
        },
        {
            "path": "b.fbx",
            "result": "failed",
            "message": "timed out after 300 s",
            "checks": {},
            "seconds": {},
            "notes": [],
        },
    ]
    out = tmp_path / "table.md"
    real_files.write_table(
        records,
        ["c.b3d"],
        out,
        command="python scripts/real_files.py",
        commit="abc1234",
        started="2026-01-01 00:00",
        finished="2026-01-01 00:01",
    )
    text = out.read_text()
    assert "1 passed, 0 refused (acceptable), 1 failed, of 2 files; 1 .b3d files not importable" in text
    assert "`abc1234`" in text
    rows = [line for line in text.splitlines() if line.startswith("| `")]
    assert [row.split("|")[1].strip() for row in rows] == ["`a.glb`", "`b.fbx`", "`c.b3d`"]
    assert "not importable by Blender" in rows[2] and "timed out after 300 s" in rows[1]
    assert "- 1 files: timed out after … s (e.g. `b.fbx`)" in text  # failures grouped by cause


def test_failures_group_by_cause_without_names():
    def failed(path, armature):
        return {"path": path, "result": "failed", "checks": {"cage_first": [True, ""]},
                "message": f"Skin refused: Skin: Armature '{armature}' is posed (bones hips and 3 more): set "
                "Pose Position to Rest Position"}

    first, second = failed("a.glb", "Rig"), failed("b.fbx", "Armature")
    assert real_files.failure_causes(first) == real_files.failure_causes(second)
    assert real_files.failure_causes({**first, "result": "refused"}) == []
