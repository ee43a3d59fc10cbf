"""Fixtures shared by the engine tests."""

import pytest
from wild_meshes import humanoid


@pytest.fixture(scope="module")
def mesh():
    """(V, F) of `wild_meshes.humanoid(0)`, the multi-part figure the heat, pipeline and segmentation
    tests rig with `test_pipeline.make_skeleton` (a module may define its own `mesh`)."""
    return humanoid(0)
