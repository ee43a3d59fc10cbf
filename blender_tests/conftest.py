"""Fixtures of the add-on tests: the add-on registered once, a fresh scene per test, test checkpoints.

The test checkpoints are UNTRAINED: seeded random parameters in the engine's real checkpoint format, so
Skin and Segment run the real engine path (cage, MVC, operators, features, network) in seconds. Their
weights and labels are valid in form but meaningless in quality; no test here judges quality with them.
They reach the add-on the way a studio's own checkpoint would: through $CAGENET_SKIN_CHECKPOINT and
$CAGENET_SEG_CHECKPOINT (see cagenet_addon/properties.py).
"""

import sys
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

sys.path.insert(0, str(Path(__file__).resolve().parent))

import cagenet_addon  # noqa: E402
from cagenet_addon.properties import SEG_CHECKPOINT_ENV, SKIN_CHECKPOINT_ENV  # noqa: E402

# A small cage keeps every engine run in the tests to a few seconds. It is recorded in the test
# checkpoints as the budget they were "trained with", so the tests run Skin, Segment and Show Cage at
# their default Cage Faces (0: the checkpoint's budget), the path users run.
TEST_CAGE_FACES = 2000


@pytest.fixture(scope="session", autouse=True)
def registered_addon():
    cagenet_addon.register()
    yield
    cagenet_addon.unregister()


@pytest.fixture(autouse=True)
def fresh_scene():
    """Every test starts from Blender's factory scene (cube, camera, light) with the add-on's defaults."""
    bpy.ops.wm.read_homefile(app_template="")
    yield


def write_untrained_checkpoint(path, kind, seed):
    """An untrained checkpoint of `kind` ("skin" or "seg") with seeded random parameters.

    Returns
    -------
    Path of the .npz
    """
    from cagenet_engine import checkpoint, specification

    architecture = specification.default_architecture(kind)
    rng = np.random.default_rng(seed)
    arrays = {}
    for name, shape in specification.parameter_shapes(kind, architecture).items():
        if name.endswith("diffusion_time"):
            arrays[name] = rng.uniform(1e-3, 1e-1, shape)
        elif name.endswith("bias"):
            arrays[name] = np.zeros(shape)
        else:
            arrays[name] = rng.normal(0.0, 1.0 / np.sqrt(shape[-1]), shape)
    metadata = {
        "kind": kind,
        "architecture": architecture,
        "input": specification.input_metadata(kind, k=32),  # fewer eigenpairs than the paper: fast tests
        "training": {
            "untrained": True,
            "note": f"seeded random parameters (seed {seed}) for add-on tests only",
            "hyper_parameters": {"cage_faces": TEST_CAGE_FACES},
        },
        "metrics": {},
    }
    npz_path, _ = checkpoint.save_checkpoint(path, arrays, metadata)
    return npz_path


@pytest.fixture(scope="session")
def untrained_checkpoints(tmp_path_factory):
    """(skin .npz, seg .npz) untrained test checkpoints; skips while the engine pipeline is missing."""
    pytest.importorskip("cagenet_engine.pipeline", reason="needs cagenet_engine.pipeline (skin_weights)")
    folder = tmp_path_factory.mktemp("checkpoints")
    return write_untrained_checkpoint(folder / "skin", "skin", 0), write_untrained_checkpoint(
        folder / "seg", "seg", 1
    )


@pytest.fixture
def checkpoints(untrained_checkpoints, monkeypatch):
    """Point the add-on at the untrained test checkpoints through the environment."""
    skin, seg = untrained_checkpoints
    monkeypatch.setenv(SKIN_CHECKPOINT_ENV, str(skin))
    monkeypatch.setenv(SEG_CHECKPOINT_ENV, str(seg))
    return skin, seg
