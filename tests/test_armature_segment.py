"""segment(..., skeleton=...): labels from the armature (bone heat weights and the skeleton rules of
`cagenet_engine.humanoid_labels`), on a stick humanoid, clean and souped, and its fallback."""

import numpy as np
import pytest
from test_pipeline import FAST, make_skeleton
from wild_meshes import triangle_soup

from cagenet_engine import SEGMENT_LABELS, Skeleton, segment


@pytest.fixture(scope="module")
def armature_labels(mesh):
    V, F = mesh
    return segment(V, F, skeleton=make_skeleton(), return_info=True)


def _label(name):
    return SEGMENT_LABELS.index(name)


def test_a_humanoid_armature_labels_every_body_part(mesh, armature_labels):
    V, _ = mesh
    labels, info = armature_labels
    assert info["method"] == "armature" and "armature" not in info
    assert labels.shape == (len(V),) and labels.dtype == np.int64
    # one-bone limbs are split along their length; this figure's capsules have no vertices mid-limb
    found = {SEGMENT_LABELS[k] for k in np.unique(labels)}
    assert found >= {"head", "torso", "upper_arm", "hand", "upper_leg", "foot"}
    assert labels[np.argmax(V[:, 2])] == _label("head")
    assert labels[np.argmin(V[:, 2])] == _label("foot")
    assert labels[np.argmax(V[:, 0])] == _label("hand") and labels[np.argmin(V[:, 0])] == _label("hand")
    hips = np.argmin(np.linalg.norm(V - [0.0, 0.0, 1.2], axis=1))
    assert labels[hips] == _label("torso")
    np.testing.assert_array_equal(info["vertex_logits"].argmax(axis=1), labels)


def test_a_flipped_soup_gets_the_labels_of_the_clean_mesh(mesh, armature_labels):
    V, F = mesh
    soup_V, soup_F = triangle_soup(V, F, flip_fraction=0.5)
    labels = segment(soup_V, soup_F, skeleton=make_skeleton())
    np.testing.assert_array_equal(labels, armature_labels[0][F.reshape(-1)])


def test_an_armature_that_is_not_humanoid_falls_back_on_the_network(mesh, monkeypatch):
    """The network's run is replaced here (no checkpoint needed): what matters is that it is the one
    asked, and that info says why the armature was not used."""
    from cagenet_engine import pipeline

    V, F = mesh
    chain = Skeleton(["root", "tip"], [(0, 0, 0.1), (0, 0, 0.9)], [(0, 0, 0.9), (0, 0, 1.7)], [-1, 0])
    asked = {}

    def network_run(vertices, faces, **options):
        asked.update(options)
        raise RuntimeError("network asked")

    monkeypatch.setattr(pipeline, "_prepare", lambda *args: network_run(*args[:2]))
    with pytest.raises(RuntimeError, match="network asked"):
        segment(V, F, skeleton=chain, **FAST)
    labels_info = pipeline._armature_segment(V, F, chain, None, None)
    assert labels_info[0] is None and "not humanoid: no arm chain" in labels_info[1]["armature"]


def test_a_skeleton_of_the_wrong_type_is_refused(mesh):
    V, F = mesh
    with pytest.raises(ValueError, match="skeleton must be a cagenet_engine.Skeleton"):
        segment(V, F, skeleton={"names": ["a"]})
