"""The README's example runs end to end: Knight re-rigged, .blend and picture written, honest labels."""

import os
import subprocess
import sys
from pathlib import Path

import bpy
import numpy as np
import pytest

import cagenet_engine

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow  # 13 s on an idle 2-core machine (the whole Knight re-rig); scripts/test.sh runs it
def test_rig_knight_example_writes_blend_and_picture(tmp_path, checkpoints):
    skin_checkpoint, _ = checkpoints
    out = tmp_path / "example"
    result = subprocess.run(
        [
            sys.executable,
            str(REPO / "examples" / "rig_knight.py"),
            "--out",
            str(out),
            "--method",
            "network",  # the path whose untrained checkpoint must be labelled as such
            "--cage-faces",
            "2000",
        ],
        cwd=REPO,
        env={**os.environ, "CAGENET_SKIN_CHECKPOINT": str(skin_checkpoint)},
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "Knight.glb: 15 parts, 7,024 vertices, 41 bones; removed" in result.stdout
    assert "labelled untrained" in result.stdout  # the engine's warning reaches the user
    assert "Blender Automatic Weights:" in result.stdout
    picture = out / "knight.png"
    import matplotlib.image

    pixels = matplotlib.image.imread(picture)
    assert pixels.shape[0] > 500 and pixels.shape[1] > 1200
    red = (pixels[..., 0] > 0.8) & (pixels[..., 1] < 0.3) & (pixels[..., 2] < 0.3)
    assert red.mean() > 0.001  # the UNTRAINED banner (and the parts Automatic Weights leaves empty)

    bpy.ops.wm.open_mainfile(filepath=str(out / "knight_rigged.blend"))
    armature = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    parts = [o for o in bpy.context.scene.objects if o.type == "MESH" and o.vertex_groups]
    assert len(parts) == 15
    for obj in parts:
        assert any(m.type == "ARMATURE" and m.object == armature for m in obj.modifiers), obj.name
        counts = np.array([len(v.groups) for v in obj.data.vertices])
        assert counts.min() >= 1 and counts.max() <= cagenet_engine.RIGGING_MAX_INFLUENCES, obj.name
