"""Every button as a user presses it: default settings, a fresh Blender session, an animated character.

Each run is a new process (default_session.py) that registers the add-on and presses one button through
`invoke` (as the panel does; in background mode it runs synchronously) with nothing of the engine loaded
yet, so a reach into an engine submodule that only another test happened to load fails here. The
checkpoints are the untrained test ones (conftest.py), whose recorded cage budget is what Cage Faces 0
picks for Show Cage; Skin's default method, bone heat, and Segment's, the humanoid armature, read no
checkpoint.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

BLENDER_TESTS = Path(__file__).resolve().parent


def press(button):
    """Press one button in a fresh Blender session; returns what the session reports about it."""
    done = subprocess.run(
        [sys.executable, str(BLENDER_TESTS / "default_session.py"), button],
        env=os.environ.copy(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    lines = [line for line in done.stdout.splitlines() if line.startswith("RESULT ")]
    assert done.returncode == 0 and lines, done.stdout[-3000:] + done.stderr[-3000:]
    return json.loads(lines[-1][len("RESULT ") :]), done.stdout


@pytest.mark.parametrize("button", ["skin", "segment", "show_cage"])
def test_each_button_at_its_defaults_in_a_fresh_session(checkpoints, button):
    result, output = press(button)
    assert result["engine_before"] == [] and result["cage_faces"] == 0  # fresh, and the default budget
    assert result["outcome"] == ["FINISHED"], output
    # the animated character is left as it was: frame 1 of its action, posed, every bone's pose kept
    assert (result["frame"], result["action"], result["pose_position"]) == (1, "Walk", "POSE")
    assert result["pose_kept"]
    if button == "skin":
        # the default method, as the operator's report names the one the engine ran
        assert result["method"] == "heat" and "to 11 bones of 'Rig' by Bone Heat" in output
        assert "Skinned 8 objects" in output and len(result["groups"]) == 11
        assert result["preview_start"] == result["preview_stop"] == ["FINISHED"]
        assert result["preview_moves"] > 0.05 and result["pose_back"]
    elif button == "segment":
        # the meshes name their armature (the sword's bone parent), a humanoid: Segment By Armature uses it
        assert result["segment_by"] == "ARMATURE" and "from armature 'Rig' in" in output, output
        assert result["labelled"]
    else:
        assert 0 < result["cage_faces_made"] <= 2 * 2000 and result["encloses"]  # the test budget, 2000
