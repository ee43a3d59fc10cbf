"""Acceptance run of the add-on on the real characters: import as a user does, press Skin, Show Cage, Segment.

    python scripts/real_files.py [--data DIR] [--only PATTERN] [--limit N] [--timeout 300]
                                 [--out docs/REAL_FILES.md] [--jsonl docs/real_files/results.jsonl]

Every .glb, .gltf and .fbx under the data folder runs in its own Blender process (one subprocess per file,
so a crash costs one file), in a fresh empty scene:

1. import with Blender's own importer and its default options, exactly as a user gets the file (pose,
   action, frame, deform flags, object transforms, shape keys untouched). When the stock FBX importer
   aborts on a light (bpy 5.0: `CyclesLightSettings` lost `cast_shadow`, a Blender bug a user of 5.0.1
   meets too), the run says so in the importer column and imports again with the training loader's
   workaround (`training.data.loader.import_file`), so the add-on is still exercised on the file;
2. decide humanoid from the artist's weights (`training.data.seglabels.character_labels` on the scene read
   by `training.data.loader.read_scene`, on a saved copy so the user's scene is reopened untouched);
3. remove the artist's vertex groups (what a user who re-rigs does) and keep the Armature modifiers (a
   re-rig keeps the modifier; the add-on must reuse it, not add a second one);
4. select every visible mesh (not the importer's bone display shapes) and the armature, armature active;
   press Show Cage (the first engine call of the process, as a user who looks at the cage first); press
   Skin through `bpy.ops.object.cagenet_skin()` with the default settings (bone heat since 2026-12-18);
   check the weights, modifier, parent, pose, action, frame, Pose Position, transforms and shape keys;
   undo once (`bpy.ops.ed.undo`: the stack is live in bpy-as-a-module after `ed.undo_push`, and the
   operators are called with undo=True so they push their step as a button press does) and check the
   vertex groups are gone again; redo and check they are back;
5. press Show Cage again, then Segment on the humanoids, and check what each made.

The table (docs/REAL_FILES.md) gets one row per file; .b3d files are listed as not importable by Blender.
`check_character` is the per-file check; blender_tests/test_real_files.py runs it on a few files.
"""

import argparse
import datetime
import json
import os
import platform
import re
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
DATA_ENV = "CAGENET_DATA"
IMPORTABLE_SUFFIXES = (".glb", ".gltf", ".fbx")
NOT_IMPORTABLE_SUFFIXES = (".b3d",)
DEFAULT_TIMEOUT_S = 300
DEFAULT_OUT = REPO_ROOT / "docs" / "REAL_FILES.md"
DEFAULT_JSONL = REPO_ROOT / "docs" / "real_files" / "results.jsonl"

# The add-on's output contract (cagenet_addon/properties.py defaults, operators.py ids).
MAX_INFLUENCES = 8  # cagenet_engine.RIGGING_MAX_INFLUENCES, the add-on's Max Influences default
ROW_SUM_TOLERANCE = 1e-4
POSE_TOLERANCE = 1e-6
SEGMENT_ATTRIBUTE = "cagenet_segment"
CAGE_MARKER = "cagenet_cage"
N_SEGMENT_LABELS = 8

# Refusals a rigger would agree with: (pattern in the operator's message, why it is acceptable).
ACCEPTABLE_REFUSALS = (
    ("No armature", "the file has no armature: there is nothing to skin against"),
    ("too large", "above the engine's size limit; the message says how to skin a decimated copy"),
    ("share one mesh", "instanced mesh data cannot carry two sets of weights; the message says how to fix"),
    ("linked from a library", "linked data cannot be edited in this file"),
)

# Checks in table order, with the words the table uses for them.
CHECKS = {
    "weighted": "every vertex of every selected mesh has a bone group weight > 0",
    "rows_sum_1": f"bone weights of every vertex sum to 1 within {ROW_SUM_TOLERANCE:g}",
    "max_influences": f"at most {MAX_INFLUENCES} influences per vertex",
    "groups_are_bones": "every vertex group written names a bone of the armature",
    "modifier": "exactly one Armature modifier points at the armature, and no other armature's modifier "
    "deforms through the groups Skin wrote (such a leftover modifier moves the mesh too wherever that "
    "armature leaves its rest pose)",
    "parent": "every mesh parented to the armature",
    "pose": f"every pose bone's matrix_basis unchanged (within {POSE_TOLERANCE:g})",
    "action": "the armature's action unchanged",
    "frame": "the scene frame unchanged",
    "pose_position": "the armature's Pose Position unchanged",
    "transforms": "every mesh's world matrix with the armature in Rest Position unchanged (a part "
    "parented to a bone may move in the pose: the Armature modifier now moves it)",
    "shape_keys": "every mesh's shape keys unchanged",
    "undo": "one bpy.ops.ed.undo() removes every vertex group again and restores modifiers and parents",
    "redo": "bpy.ops.ed.redo() brings the weights back",
    "cage_first": "Show Cage pressed first (before Skin, the process's first engine call) made one cage "
    "object with faces",
    "cage": "Show Cage pressed after Skin made one cage object with faces",
    "segment": "Segment wrote a face label in 0..7 on every face of every selected mesh (humanoids only)",
}


def data_dir():
    """The characters folder, by the training data's rule (`training.data.build.default_data_dir`:
    $CAGENET_DATA, else ../shared/data/characters beside the repo, else /work/shared/data/characters);
    it may not exist."""
    if str(REPO_ROOT) not in sys.path:
        sys.path.insert(0, str(REPO_ROOT))
    from training.data.build import default_data_dir

    return default_data_dir()


def interleave_sources(paths):
    """`paths` taken in turn from each top-level source folder, so a stopped run still covers every source."""
    by_source = {}
    for path in paths:
        by_source.setdefault(path.split("/", 1)[0], []).append(path)
    queues = list(by_source.values())
    ordered = []
    while any(queues):
        for queue in queues:
            if queue:
                ordered.append(queue.pop(0))
    return ordered


def list_files(root):
    """(importable, not importable) relative paths under `root`, sorted."""
    importable, not_importable = [], []
    for path in sorted(root.rglob("*")):
        suffix = path.suffix.lower()
        if suffix in IMPORTABLE_SUFFIXES:
            importable.append(path.relative_to(root).as_posix())
        elif suffix in NOT_IMPORTABLE_SUFFIXES:
            not_importable.append(path.relative_to(root).as_posix())
    return importable, not_importable


# ---------------------------------------------------------------------------------------------------------
# The per-file check (runs inside Blender: bpy imported, the add-on registered)


def _ensure_addon():
    """Register the add-on once in this process (as blender_tests/conftest.py does)."""
    import bpy

    if not hasattr(bpy.ops.object, "cagenet_skin") or not hasattr(bpy.types.Scene, "cagenet_skin"):
        import cagenet_addon

        cagenet_addon.register()


def _stock_import(path):
    """Import `path` into the current scene with Blender's importer and its default options."""
    import bpy

    if path.suffix.lower() == ".fbx":
        bpy.ops.import_scene.fbx(filepath=str(path))
        return "fbx"
    bpy.ops.import_scene.gltf(filepath=str(path))
    return "gltf"


def _scene_objects(armature_name):
    """(armature or None, meshes to select, names left out and why) in the current scene."""
    import bpy

    layer = bpy.context.view_layer
    armatures = [o for o in layer.objects if o.type == "ARMATURE"]
    armature = bpy.data.objects.get(armature_name) if armature_name else None
    if armature is None and armatures:
        armature = max(armatures, key=lambda o: (len(o.data.bones), o.name))
    shapes = {b.custom_shape.name for a in armatures for b in a.pose.bones if b.custom_shape is not None}
    meshes, left_out = [], []
    for obj in layer.objects:
        if obj.type != "MESH":
            continue
        if obj.name in shapes:
            left_out.append(f"{obj.name} (bone display shape)")
        elif not obj.visible_get():
            left_out.append(f"{obj.name} (hidden)")
        else:
            meshes.append(obj)
    return armature, sorted(meshes, key=lambda o: o.name), left_out


def _select(armature_name, mesh_names):
    import bpy

    layer = bpy.context.view_layer
    for obj in layer.objects:
        obj.select_set(obj.name in mesh_names or obj.name == armature_name)
    layer.objects.active = bpy.data.objects.get(armature_name) if armature_name else None


def _snapshot(armature_name, mesh_names):
    """What Skin must leave as it was: pose, action, frame, Pose Position, transforms, shape keys."""
    import bpy
    import numpy as np

    scene = bpy.context.scene
    state = {"frame": scene.frame_current, "meshes": {}}
    armature = bpy.data.objects.get(armature_name) if armature_name else None
    if armature is not None:
        data = armature.animation_data
        state["action"] = data.action.name if data is not None and data.action is not None else None
        state["pose_position"] = armature.data.pose_position
        state["pose"] = {b.name: np.array(b.matrix_basis) for b in armature.pose.bones}
    rest_world = _rest_world_matrices(armature, mesh_names)
    for name in mesh_names:
        obj = bpy.data.objects[name]
        keys = obj.data.shape_keys
        state["meshes"][name] = {
            "matrix_world": rest_world[name],
            "shape_keys": [k.name for k in keys.key_blocks] if keys is not None else [],
            "modifiers": [
                (m.type, m.object.name if getattr(m, "object", None) else None) for m in obj.modifiers
            ],
            "parent": (obj.parent.name if obj.parent else None, obj.parent_type, obj.parent_bone),
            "groups": [g.name for g in obj.vertex_groups],
        }
    return state


def _rest_world_matrices(armature, mesh_names):
    """{mesh name: (4, 4) world matrix with the armature in Rest Position} (Pose Position is put back).

    A part parented to a bone sits where the pose puts it; once skinned it sits at its rest placement
    and the Armature modifier moves it. What must not change is where it is in the rest pose.
    """
    import bpy
    import numpy as np

    shown = armature.data.pose_position if armature is not None else None
    if armature is not None:
        armature.data.pose_position = "REST"
        bpy.context.view_layer.update()
    matrices = {name: np.array(bpy.data.objects[name].matrix_world) for name in mesh_names}
    if armature is not None:
        armature.data.pose_position = shown
        bpy.context.view_layer.update()
    return matrices


def _mesh_weights(obj):
    """(n, G) float64 weights of every vertex group of `obj` and the group names."""
    import numpy as np

    names = [g.name for g in obj.vertex_groups]
    weights = np.zeros((len(obj.data.vertices), len(names)))
    for vertex in obj.data.vertices:
        for element in vertex.groups:
            weights[vertex.index, element.group] = element.weight
    return weights, names


def _weight_checks(armature, meshes):
    """The weight, modifier and parent checks after Skin: {check: (ok, detail)}."""
    import numpy as np

    bone_names = set(armature.data.bones.keys())
    worst = {
        "weighted": [],
        "rows_sum_1": [],
        "max_influences": [],
        "groups_are_bones": [],
        "modifier": [],
        "parent": [],
    }
    for obj in meshes:
        weights, names = _mesh_weights(obj)
        bone_columns = [j for j, name in enumerate(names) if name in bone_names]
        other = [name for name in names if name not in bone_names]
        if other:
            worst["groups_are_bones"].append(f"{obj.name}: {other[:3]}")
        bone_weights = weights[:, bone_columns]
        unweighted = int((~(bone_weights > 0).any(axis=1)).sum())
        if unweighted:
            worst["weighted"].append(f"{obj.name}: {unweighted} of {len(weights)} vertices")
        error = float(np.abs(bone_weights.sum(axis=1) - 1.0).max()) if len(weights) else 0.0
        if error > ROW_SUM_TOLERANCE:
            worst["rows_sum_1"].append(f"{obj.name}: |sum - 1| up to {error:.2g}")
        influences = int((bone_weights > 0).sum(axis=1).max()) if len(weights) else 0
        if influences > MAX_INFLUENCES:
            worst["max_influences"].append(f"{obj.name}: {influences} influences")
        modifiers = [m for m in obj.modifiers if m.type == "ARMATURE"]
        ours = [m for m in modifiers if m.object == armature]
        # another armature's modifier deforms through the groups named like its bones
        written = {names[j] for j in bone_columns}
        clashing = [
            m.object.name
            for m in modifiers
            if m.object not in (None, armature)
            and m.show_viewport
            and written & set(m.object.data.bones.keys())
        ]
        if len(ours) != 1 or clashing:
            targets = [m.object.name if m.object else None for m in modifiers]
            worst["modifier"].append(
                f"{obj.name}: Armature modifiers -> {targets}"
                + (f" ({clashing} also deform through the new groups)" if clashing else "")
            )
        if obj.parent != armature:
            worst["parent"].append(f"{obj.name}: parent {obj.parent.name if obj.parent else None}")
    return {key: (not problems, "; ".join(problems[:3])) for key, problems in worst.items()}


def _state_checks(before, after):
    """{check: (ok, detail)} for what Skin must not change."""
    import numpy as np

    checks = {}
    if "pose" in before:
        moved = [
            name
            for name, matrix in before["pose"].items()
            if name not in after["pose"] or not np.allclose(after["pose"][name], matrix, atol=POSE_TOLERANCE)
        ]
        checks["pose"] = (not moved, f"moved: {moved[:5]}" if moved else "")
        checks["action"] = (before["action"] == after["action"], f"{before['action']} -> {after['action']}")
        checks["pose_position"] = (
            before["pose_position"] == after["pose_position"],
            f"{before['pose_position']} -> {after['pose_position']}",
        )
    checks["frame"] = (before["frame"] == after["frame"], f"{before['frame']} -> {after['frame']}")
    moved, keys = [], []
    for name, mesh in before["meshes"].items():
        now = after["meshes"][name]
        scale = max(1.0, float(np.abs(mesh["matrix_world"]).max()))
        if not np.allclose(now["matrix_world"], mesh["matrix_world"], atol=1e-5 * scale):
            moved.append(name)
        if now["shape_keys"] != mesh["shape_keys"]:
            keys.append(name)
    checks["transforms"] = (not moved, f"moved: {moved[:5]}" if moved else "")
    checks["shape_keys"] = (not keys, f"changed: {keys[:5]}" if keys else "")
    return checks


def _undo_check(before_skin, after_undo):
    """{'undo': (ok, detail)}: groups, modifiers and parents as they were before Skin."""
    problems = []
    for name, mesh in before_skin["meshes"].items():
        now = after_undo["meshes"].get(name)
        if now is None:
            problems.append(f"{name} missing after undo")
            continue
        if now["groups"]:
            problems.append(f"{name}: {len(now['groups'])} vertex groups left")
        if now["modifiers"] != mesh["modifiers"] or now["parent"] != mesh["parent"]:
            problems.append(f"{name}: modifiers or parent not restored")
    return {"undo": (not problems, "; ".join(problems[:3]))}


def _cage_check(bpy, finished, message):
    """(ok, detail) of a Show Cage press: finished, and exactly one cage object with faces in the scene."""
    cages = [o for o in bpy.context.scene.objects if o.get(CAGE_MARKER)]
    if not finished:
        return False, message
    ok = len(cages) == 1 and len(cages[0].data.polygons) > 0
    return ok, "" if ok else f"{len(cages)} cage objects"


def _run_operator(operator):
    """Call a bpy operator as a button press does (undo step pushed); -> (finished: bool, message, seconds).

    A Python call pushes no undo step unless asked (`undo=True`, the third positional argument); with it,
    an operator with 'UNDO' in bl_options gets its step as from the UI, one without gets none.
    """
    started = time.perf_counter()
    try:
        result = operator("EXEC_DEFAULT", True)
        message = "" if "FINISHED" in result else f"returned {sorted(result)}"
        finished = "FINISHED" in result
    except RuntimeError as error:  # an ERROR report with CANCELLED reaches Python as RuntimeError
        message = " ".join(str(error).split())
        message = re.sub(r"^Error:\s*", "", message)
        finished = False
    return finished, message, round(time.perf_counter() - started, 2)


def _refusal_reason(message):
    for pattern, why in ACCEPTABLE_REFUSALS:
        if pattern in message:
            return why
    return None


def _humanoid(path, workdir):
    """(humanoid: bool or None, reason, armature name or None) from the artist's weights in the scene.

    The current scene is saved, read by the training loader (which changes pose settings), and reopened.
    """
    import bpy

    from training.data.loader import CharacterLoadError, read_scene
    from training.data.seglabels import character_labels

    saved = Path(workdir) / "imported.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(saved), copy=True)
    try:
        character = read_scene(max_actions=0)
        labels = character_labels(character)
        found = labels.humanoid, labels.reason, character.meta["armature"]
    except CharacterLoadError as error:
        found = None, f"not a rigged character for the loader: {error}", None
    bpy.ops.wm.open_mainfile(filepath=str(saved))
    return found


def check_character(path, relative_path=None, *, segment_humanoids=True):
    """Run the user's workflow on one file in this Blender process and check every step.

    Parameters
    ----------
    path : str or Path, a .glb, .gltf or .fbx file
    relative_path : str shown in the record (defaults to the file name)
    segment_humanoids : bool, press Segment when the artist's weights say humanoid

    Returns
    -------
    dict with path, importer, parts, vertices, bones, humanoid, result ("pass", "refused", "failed"),
    seconds (per step), checks ({name: [ok, detail]}), message, notes.
    """
    import bpy

    from training.data import loader

    _ensure_addon()
    path = Path(path)
    record = {
        "path": relative_path or path.name,
        "importer": None,
        "parts": None,
        "vertices": None,
        "bones": None,
        "humanoid": None,
        "result": "failed",
        "seconds": {},
        "checks": {},
        "message": "",
        "notes": [],
    }
    try:
        with tempfile.TemporaryDirectory(prefix="cagenet-real-") as workdir:
            _check_steps(bpy, loader, path, record, workdir, segment_humanoids)
    except Exception as error:  # a bug or crash in a step: the record says which step
        record["result"] = "failed"
        record["message"] = (
            f"{record.get('stage', 'start')}: {type(error).__name__}: " + " ".join(str(error).split())[-600:]
        )
    record.pop("stage", None)
    return record


def _check_steps(bpy, loader, path, record, workdir, segment_humanoids):
    """The steps of `check_character`; fills `record` as it goes (record["stage"]: the current step)."""
    seconds = record["seconds"]
    checks = record["checks"]

    record["stage"] = "import"
    bpy.ops.wm.read_homefile(use_empty=True)
    started = time.perf_counter()
    try:
        record["importer"] = _stock_import(path) + " (stock)"
    except RuntimeError as error:
        if path.suffix.lower() != ".fbx" or "cast_shadow" not in str(error):
            raise
        loader.import_file(path)
        record["importer"] = "fbx (stock aborts on a light; loader workaround)"
    seconds["import"] = round(time.perf_counter() - started, 2)

    record["stage"] = "humanoid"
    humanoid, reason, armature_name = _humanoid(path, workdir)
    record["humanoid"] = humanoid
    if humanoid is not True:
        record["notes"].append(f"not humanoid: {reason}")

    record["stage"] = "select"
    armature, meshes, left_out = _scene_objects(armature_name)
    if left_out:
        record["notes"].append(f"not selected: {', '.join(left_out)}")
    armature_name = armature.name if armature is not None else None
    mesh_names = [o.name for o in meshes]
    record["parts"] = len(meshes)
    record["vertices"] = sum(len(o.data.vertices) for o in meshes)
    record["bones"] = len(armature.data.bones) if armature is not None else 0
    artist_groups = sum(len(o.vertex_groups) for o in meshes)
    for obj in meshes:
        obj.vertex_groups.clear()
    if artist_groups:
        record["notes"].append(f"removed {artist_groups} artist vertex groups")
    _select(armature_name, mesh_names)
    record["stage"] = "Show Cage first"
    finished, message, seconds["cage_first"] = _run_operator(bpy.ops.object.cagenet_show_cage)
    checks["cage_first"] = _cage_check(bpy, finished, message)
    _select(armature_name, mesh_names)
    before = _snapshot(armature_name, mesh_names)
    bpy.ops.ed.undo_push(message="before Skin")

    record["stage"] = "Skin"
    finished, message, seconds["skin"] = _run_operator(bpy.ops.object.cagenet_skin)
    if not finished:
        why = _refusal_reason(message)
        _conclude(record, f"Skin refused: {message}" + (f" [acceptable: {why}]" if why else ""), bool(why))
        return
    armature = bpy.data.objects[armature_name]
    meshes = [bpy.data.objects[name] for name in mesh_names]
    checks.update(_weight_checks(armature, meshes))
    checks.update(_state_checks(before, _snapshot(armature_name, mesh_names)))

    record["stage"] = "undo"
    started = time.perf_counter()
    bpy.ops.ed.undo()
    seconds["undo"] = round(time.perf_counter() - started, 2)
    checks.update(_undo_check(before, _snapshot(armature_name, mesh_names)))
    bpy.ops.ed.redo()
    back = all(len(bpy.data.objects[name].vertex_groups) > 0 for name in mesh_names)
    checks["redo"] = (back, "" if back else "no vertex groups after redo")

    record["stage"] = "Show Cage"
    _select(armature_name, mesh_names)
    finished, message, seconds["show_cage"] = _run_operator(bpy.ops.object.cagenet_show_cage)
    checks["cage"] = _cage_check(bpy, finished, message)
    cages = [o for o in bpy.context.scene.objects if o.get(CAGE_MARKER)]
    if checks["cage"][0]:
        encloses = bool(cages[0].get("encloses", True))
        record["notes"].append(
            f"cage {len(cages[0].data.polygons)} faces" + ("" if encloses else ", does NOT enclose")
        )

    if segment_humanoids and humanoid:
        record["stage"] = "Segment"
        _select(armature_name, mesh_names)
        finished, message, seconds["segment"] = _run_operator(bpy.ops.object.cagenet_segment)
        problems = [] if finished else [message]
        used = set()
        for name in mesh_names if finished else []:
            mesh = bpy.data.objects[name].data
            attribute = mesh.attributes.get(SEGMENT_ATTRIBUTE)
            if attribute is None or attribute.domain != "FACE":
                problems.append(f"{name}: no face attribute {SEGMENT_ATTRIBUTE}")
                continue
            values = [d.value for d in attribute.data]
            if len(values) != len(mesh.polygons) or not all(0 <= v < N_SEGMENT_LABELS for v in values):
                problems.append(f"{name}: labels outside 0..{N_SEGMENT_LABELS - 1}")
            used.update(values)
        checks["segment"] = (not problems, "; ".join(problems[:3]))
        if not problems:
            record["notes"].append(f"segment: {len(used)} of {N_SEGMENT_LABELS} labels used")

    _conclude(record)


def _conclude(record, refusal=None, acceptable=False):
    """Set result and message: pass, refused (only an acceptable refusal and no failed check), failed."""
    checks = record["checks"]
    failed = [name for name, (ok, _) in checks.items() if not ok]
    messages = ([refusal] if refusal else []) + [f"{name}: {checks[name][1]}" for name in failed]
    if refusal:
        record["result"] = "refused" if acceptable and not failed else "failed"
    else:
        record["result"] = "failed" if failed else "pass"
    record["message"] = "; ".join(messages)


# ---------------------------------------------------------------------------------------------------------
# The run: one subprocess per file, then the table


def _worker_main(args):
    import bpy  # noqa: F401  (before anything that loads pymeshlab)

    sys.path.insert(0, str(REPO_ROOT))
    record = check_character(
        Path(args.data) / args.worker, args.worker, segment_humanoids=not args.no_segment
    )
    record["checks"] = {k: [bool(ok), detail] for k, (ok, detail) in record["checks"].items()}
    Path(args.record).write_text(json.dumps(record))


def _worker_environment():
    env = dict(os.environ)
    home = Path(tempfile.gettempdir()) / "cagenet-real-files-blender"
    env.setdefault("BLENDER_USER_RESOURCES", str(home / "resources"))
    env.setdefault("XDG_CACHE_HOME", str(home / "cache"))
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
        env.setdefault(name, "1")
    # default settings: the shipped checkpoints, whatever the caller's shell points at
    env.pop("CAGENET_SKIN_CHECKPOINT", None)
    env.pop("CAGENET_SEG_CHECKPOINT", None)
    return env


def run_file(data, relative_path, timeout_s=DEFAULT_TIMEOUT_S, *, segment_humanoids=True):
    """Check one file in a fresh Blender process; -> its record (a crash or timeout is a failed record)."""
    with tempfile.TemporaryDirectory(prefix="cagenet-real-run-") as folder:
        record_path = Path(folder) / "record.json"
        command = [
            sys.executable,
            str(Path(__file__).resolve()),
            "--worker",
            relative_path,
            "--data",
            str(data),
            "--record",
            str(record_path),
        ]
        if not segment_humanoids:
            command.append("--no-segment")
        started = time.perf_counter()
        try:
            done = subprocess.run(
                command,
                env=_worker_environment(),
                capture_output=True,
                text=True,
                timeout=timeout_s,
                cwd=REPO_ROOT,
            )
            outcome = (
                None
                if record_path.exists()
                else f"process exited {done.returncode}: "
                + " ".join((done.stderr or done.stdout).split())[-500:]
            )
        except subprocess.TimeoutExpired:
            outcome = f"timed out after {timeout_s} s"
        wall = round(time.perf_counter() - started, 1)
        if outcome is None:
            record = json.loads(record_path.read_text())
        else:
            record = {
                "path": relative_path,
                "result": "failed",
                "message": outcome,
                "checks": {},
                "seconds": {},
                "notes": [],
            }
        record["seconds"]["process"] = wall
        return record


def _checks_cell(record):
    checks = record.get("checks") or {}
    if not checks:
        return "not reached"
    failed = [name for name, (ok, _) in checks.items() if not ok]
    if failed:
        return f"{len(checks) - len(failed)}/{len(checks)} ok; failed: {', '.join(failed)}"
    return f"all {len(checks)} ok"


def _seconds_cell(record):
    s = record.get("seconds", {})
    parts = [f"{s[key]:.1f}" if key in s else "-" for key in ("cage_first", "skin", "show_cage", "segment")]
    return " / ".join(parts)


def _cell(value):
    text = "-" if value is None else str(value)
    return text.replace("|", "\\|").replace("\n", " ")


def write_table(
    records, not_importable, out, *, command, commit, started, finished, n_files=None, interleaved=True
):
    """Write the markdown table of `records` (rows sorted by path); `finished` None: a run stopped early.

    n_files : int or None, files the run set out to check (a stopped run has fewer records)
    interleaved : bool, the run took files in turn from each source folder (else in path order)
    """
    records = sorted(records, key=lambda r: r["path"])
    partial = ""
    if finished is None or (n_files is not None and len(records) < n_files):
        order = "in turn from each source folder" if interleaved else "in path order"
        partial = f" **Partial run: stopped after {len(records)} of {n_files or '?'} files** (taken {order})."
    counts = {kind: sum(r["result"] == kind for r in records) for kind in ("pass", "refused", "failed")}
    humanoid = {True: "yes", False: "no", None: "-"}
    lines = [
        "# The add-on on the real characters",
        "",
        "Generated by `scripts/real_files.py` (do not edit by hand). Every character file of the shared",
        "folder that Blender imports, each in a fresh Blender process and a fresh empty scene, imported",
        "with the stock importer and its defaults exactly as a user gets it (pose, action, frame, deform",
        "flags, transforms and shape keys untouched). The artist's vertex groups are removed (a re-rig);",
        "the Armature modifiers are kept (the add-on must reuse them). Every visible mesh and the armature",
        "(active) are selected and the operators are pressed with the default settings and the shipped",
        "checkpoints: Show Cage, Skin, one undo and one redo, Show Cage again, and Segment on the",
        "humanoids (decided by `training.data.seglabels.character_labels` on the artist's weights).",
        "",
        f"**Summary: {counts['pass']} passed, {counts['refused']} refused (acceptable), "
        f"{counts['failed']} failed, of {len(records)} files; {len(not_importable)} .b3d files not "
        "importable by Blender.**" + partial,
        "",
        f"- Command: `{command}`",
        f"- Ran on main at `{commit}`, {started} to {finished or 'stopped'} UTC",
        f"- Machine: {platform.node()}, {platform.machine()}, {os.cpu_count()} cores "
        f"(shared with other work), Python {platform.python_version()}, bpy {_bpy_version()}",
        "- Result: pass = every operator finished and every check held; refused = Skin cancelled for a",
        "  reason a rigger would agree with (the message says which); failed = anything else (an",
        "  unacceptable refusal, a failed check, an operator error, a crash or a timeout).",
        "- Seconds: wall time of each operator call: Show Cage (first) / Skin / Show Cage (after Skin) /",
        "  Segment (- = not run). Show Cage is pressed once before Skin too: as the process's first engine",
        "  call it catches what only works once Skin has loaded the engine.",
        "- Importer: `fbx (stock aborts on a light; loader workaround)` means Blender 5.0's own FBX importer",
        "  fails on the file (`CyclesLightSettings` has no `cast_shadow`, a Blender bug a user meets too);",
        "  the run then imports it with `training.data.loader.import_file`, which gives the property back.",
        "- Undo: bpy-as-a-module keeps an undo stack (32 steps by default); the run pushes one step",
        "  before Skin (`bpy.ops.ed.undo_push`), calls each operator with `('EXEC_DEFAULT', True)` so it",
        "  pushes its own step as a button press does (only with 'UNDO' in its bl_options), and checks",
        "  that one `bpy.ops.ed.undo()` undoes Skin.",
        "- Humanoid: the scene is saved, read by `training.data.loader.read_scene` (artist weights, rest",
        "  pose) for `character_labels`, and reopened, so the buttons meet the scene as imported.",
        "- Acceptable refusals (anything else fails): "
        + "; ".join(f"'{pattern}': {why}" for pattern, why in ACCEPTABLE_REFUSALS)
        + ".",
        "- Not covered: the quality of the weights and labels (only their form is checked; see",
        "  docs/RESULTS.md for accuracy), and Esc (in background mode the operators run synchronously).",
        "",
        "Checks:",
        "",
    ]
    lines += [f"- `{name}`: {what}" for name, what in CHECKS.items()]
    lines += [
        "",
        "| path | importer | parts | vertices | bones | humanoid | result | seconds | checks | message |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in records:
        lines.append(
            "| "
            + " | ".join(
                _cell(v)
                for v in (
                    f"`{r['path']}`",
                    r.get("importer"),
                    r.get("parts"),
                    r.get("vertices"),
                    r.get("bones"),
                    humanoid[r.get("humanoid")],
                    r["result"],
                    _seconds_cell(r),
                    _checks_cell(r),
                    r.get("message") or "",
                )
            )
            + " |"
        )
    for path in not_importable:
        lines.append(
            f"| `{path}` | - | - | - | - | - | not importable by Blender | - | - | Blitz3D (.b3d): "
            "Blender has no importer for it |"
        )
    by_cause = {}
    for r in records:
        for cause in failure_causes(r):
            by_cause.setdefault(cause, []).append(r["path"])
    if by_cause:
        lines += ["", "## Failures by cause", "", "Names and counts in the messages are replaced by `…`.", ""]
        for cause, paths in sorted(by_cause.items(), key=lambda item: (-len(item[1]), item[0])):
            shown = ", ".join(f"`{p}`" for p in paths[:3]) + (
                f" and {len(paths) - 3} more" if len(paths) > 3 else ""
            )
            lines.append(f"- {len(paths)} files: {_cell(cause)} (e.g. {shown})")
    notes = [(r["path"], r.get("notes")) for r in records if r.get("notes")]
    if notes:
        lines += ["", "## Notes per file", ""]
        lines += [f"- `{path}`: {'; '.join(n)}" for path, n in notes]
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    Path(out).write_text("\n".join(lines) + "\n")


def failure_causes(record):
    """The distinct causes of a failed record, with object names and counts left out (for grouping)."""
    if record["result"] != "failed":
        return []

    def general(text):
        text = re.sub(r"'[^']*'", "'…'", text)
        text = re.sub(r"\([^()]*\)", "(…)", text)
        text = re.sub(r"\[[^\[\]]*\]", "[…]", text)
        return re.sub(r"\d+(\.\d+)?", "…", text)

    causes = []
    message = record.get("message") or ""
    if message.startswith("Skin refused: "):
        causes.append(general(message.split("; ")[0]))
    for name, (ok, detail) in (record.get("checks") or {}).items():
        if not ok:
            causes.append(
                f"{name}: {general(detail.split(': ', 1)[-1]) if ': ' in detail else general(detail)}"
            )
    if not causes:  # a crash, a timeout or an exception in a step
        causes.append(general(message))
    return list(dict.fromkeys(causes))


def _bpy_version():
    try:
        from importlib.metadata import version

        return version("bpy")
    except Exception:
        return "?"


def _commit():
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=REPO_ROOT, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--data",
        default=str(data_dir()),
        help=f"characters folder (default ${DATA_ENV}, else the shared folder beside the repo)",
    )
    parser.add_argument("--only", default="", help="keep paths containing this substring (or regex)")
    parser.add_argument("--limit", type=int, default=0, help="check at most N files")
    parser.add_argument(
        "--jobs", type=int, default=1, help="files at once (only 1 is supported: a shared 2-core machine)"
    )
    parser.add_argument("--timeout", type=int, default=DEFAULT_TIMEOUT_S, help="seconds per file")
    parser.add_argument("--out", default=str(DEFAULT_OUT), help="markdown table to write")
    parser.add_argument("--jsonl", default=str(DEFAULT_JSONL), help="one JSON record per file")
    parser.add_argument(
        "--commit",
        default="",
        help="commit of the code under test, for the table (default: HEAD of this checkout; pass it when "
        "running from an exported snapshot such as `git archive HEAD`)",
    )
    parser.add_argument("--no-segment", action="store_true", help="do not press Segment (quicker)")
    parser.add_argument(
        "--table-from",
        metavar="JSONL",
        help="write the table again from a run's records (JSONL and its .meta.json), running nothing",
    )
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--record", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        return _worker_main(args)
    if args.table_from:
        records = [json.loads(line) for line in Path(args.table_from).read_text().splitlines() if line]
        meta = json.loads(Path(args.table_from).with_suffix(".meta.json").read_text())
        write_table(
            records,
            meta["not_importable"],
            args.out,
            command=meta["command"],
            commit=meta["commit"],
            started=meta["started"],
            finished=meta["finished"],
            n_files=meta.get("n_files"),
            interleaved=meta.get("order", "interleaved") == "interleaved",
        )
        return 0
    if args.jobs != 1:
        parser.error("--jobs: only 1 is supported (one Blender process at a time)")
    data = Path(args.data)
    if not data.is_dir():
        parser.error(f"--data {data} is not a folder; pass the characters folder or set ${DATA_ENV}")
    importable, not_importable = list_files(data)
    if args.only:
        pattern = re.compile(args.only)
        importable = [p for p in importable if args.only in p or pattern.search(p)]
        not_importable = [p for p in not_importable if args.only in p or pattern.search(p)]
    importable = interleave_sources(importable)
    if args.limit:
        importable = importable[: args.limit]
    command = "python scripts/real_files.py " + shlex.join(argv if argv is not None else sys.argv[1:])
    started = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M")
    commit = args.commit or _commit()
    jsonl = Path(args.jsonl)
    jsonl.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "command": command.strip(),
        "commit": commit,
        "started": started,
        "finished": None,
        "data": str(data),
        "n_files": len(importable),
        "order": "interleaved",
        "not_importable": not_importable,
    }
    jsonl.with_suffix(".meta.json").write_text(json.dumps(meta, indent=1) + "\n")
    records = []
    with jsonl.open("w") as stream:
        for number, relative_path in enumerate(importable, 1):
            record = run_file(data, relative_path, args.timeout, segment_humanoids=not args.no_segment)
            records.append(record)
            stream.write(json.dumps(record) + "\n")
            stream.flush()
            print(
                f"[{number}/{len(importable)}] {record['result']:7s} "
                f"{record['seconds'].get('process', 0):6.1f} s "
                f"{relative_path}: {record.get('message', '')[:160]}",
                flush=True,
            )
    finished = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M")
    meta["finished"] = finished
    jsonl.with_suffix(".meta.json").write_text(json.dumps(meta, indent=1) + "\n")
    write_table(
        records,
        not_importable,
        args.out,
        command=command.strip(),
        commit=commit,
        started=started,
        finished=finished,
        n_files=len(importable),
    )
    counts = {kind: sum(r["result"] == kind for r in records) for kind in ("pass", "refused", "failed")}
    print(
        f"{counts['pass']} passed, {counts['refused']} refused, {counts['failed']} failed; table {args.out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
