"""Humanoid segmentation labels (training.data.seglabels) on stick figures named by several conventions."""

import numpy as np
import pytest

from training.data.seglabels import SEGMENT_LABELS, bone_side, face_labels, humanoid_labels, name_tokens

# canonical bone: (parent, head, tail) of a T-posed figure 1 tall, facing -y, its left at +x
FIGURE = {
    "hips": (None, (0, 0, 0.50), (0, 0, 0.60)),
    "spine": ("hips", (0, 0, 0.60), (0, 0, 0.72)),
    "neck": ("spine", (0, 0, 0.80), (0, 0, 0.85)),
    "head": ("neck", (0, 0, 0.85), (0, 0, 1.00)),
    "shoulder.L": ("spine", (0.03, 0, 0.76), (0.10, 0, 0.76)),
    "upper_arm.L": ("shoulder.L", (0.10, 0, 0.76), (0.25, 0, 0.76)),
    "lower_arm.L": ("upper_arm.L", (0.25, 0, 0.76), (0.38, 0, 0.76)),
    "hand.L": ("lower_arm.L", (0.38, 0, 0.76), (0.46, 0, 0.76)),
    "upper_leg.L": ("hips", (0.08, 0, 0.48), (0.08, 0, 0.27)),
    "lower_leg.L": ("upper_leg.L", (0.08, 0, 0.27), (0.08, 0, 0.05)),
    "foot.L": ("lower_leg.L", (0.08, 0, 0.05), (0.08, -0.08, 0.0)),
}
FIGURE.update({
    name.replace(".L", ".R"): (parent.replace(".L", ".R") if parent else None,
                               (-head[0], head[1], head[2]), (-tail[0], tail[1], tail[2]))
    for name, (parent, head, tail) in list(FIGURE.items()) if name.endswith(".L")
})
EXPECTED = {"hips": "torso", "spine": "torso", "neck": "head", "head": "head", "shoulder": "torso",
            "upper_arm": "upper_arm", "lower_arm": "lower_arm", "hand": "hand",
            "upper_leg": "upper_leg", "lower_leg": "lower_leg", "foot": "foot"}

MIXAMO = {"hips": "mixamorig:Hips", "spine": "mixamorig:Spine", "neck": "mixamorig:Neck",
          "head": "mixamorig:Head", "shoulder": "mixamorig:{S}Shoulder", "upper_arm": "mixamorig:{S}Arm",
          "lower_arm": "mixamorig:{S}ForeArm", "hand": "mixamorig:{S}Hand", "upper_leg": "mixamorig:{S}UpLeg",
          "lower_leg": "mixamorig:{S}Leg", "foot": "mixamorig:{S}Foot"}
QUATERNIUS = {"hips": "Hips", "spine": "Torso", "neck": "Neck", "head": "Head", "shoulder": "Shoulder.{s}",
              "upper_arm": "UpperArm.{s}", "lower_arm": "LowerArm.{s}", "hand": "Palm.{s}",
              "upper_leg": "UpperLeg.{s}", "lower_leg": "LowerLeg.{s}", "foot": "Foot.{s}"}
UNREAL = {"hips": "pelvis", "spine": "spine_01", "neck": "neck_01", "head": "head",
          "shoulder": "clavicle_{l}", "upper_arm": "upperarm_{l}", "lower_arm": "lowerarm_{l}",
          "hand": "hand_{l}", "upper_leg": "thigh_{l}", "lower_leg": "calf_{l}", "foot": "foot_{l}"}
GODOT_ROBOT = {"hips": "hip", "spine": "chest", "neck": "neck", "head": "head", "shoulder": "{l}-shoulder",
               "upper_arm": "{l}-arm", "lower_arm": "{l}-forearm", "hand": "{l}-hand",
               "upper_leg": "{l}-thigh", "lower_leg": "{l}-leg", "foot": "{l}-foot"}
UNNAMED = {key: f"Node_{i}" for i, key in enumerate(EXPECTED)}


def _figure(convention, *, rotate_quarter_turn=False, samples=12):
    """Bone names, heads, parents, vertices (points along each bone) and one-hot weights."""
    order = list(FIGURE)
    names = []
    for bone in order:
        key, _, side = bone.partition(".")
        template = convention[key]
        names.append(template.format(S={"L": "Left", "R": "Right"}.get(side, ""), s=side, l=side.lower()))
    if convention is UNNAMED:
        names = [f"Node_{i}" for i in range(len(order))]
    heads = np.array([FIGURE[b][1] for b in order], dtype=np.float64)
    tails = np.array([FIGURE[b][2] for b in order], dtype=np.float64)
    parents = np.array([order.index(FIGURE[b][0]) if FIGURE[b][0] else -1 for b in order])
    t = np.linspace(0.05, 0.95, samples)[:, None]
    vertices = np.concatenate([heads[b] + t * (tails[b] - heads[b]) for b in range(len(order))])
    weights = np.repeat(np.eye(len(order)), samples, axis=0)
    if rotate_quarter_turn:  # the character faces +x instead of -y
        rotation = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        heads, vertices = heads @ rotation.T, vertices @ rotation.T
    return names, heads, parents, vertices, weights, order


# unnamed rigs carry no side names, so their lateral axis is taken as +x: they are tested facing -y only
NAMED = (MIXAMO, QUATERNIUS, UNREAL, GODOT_ROBOT)
CASES = [(c, r) for c in NAMED for r in (False, True)] + [(UNNAMED, False)]
CASE_IDS = [f"{n}-{f}" for n in ("mixamo", "quaternius", "unreal", "godot") for f in ("facing-y", "facing+x")]


@pytest.mark.parametrize(("convention", "rotated"), CASES, ids=[*CASE_IDS, "unnamed-facing-y"])
def test_every_convention_gives_the_same_labels(convention, rotated):
    names, heads, parents, vertices, weights, order = _figure(convention, rotate_quarter_turn=rotated)
    labels = humanoid_labels(names, heads, parents, vertices, weights)
    assert labels.humanoid, labels.reason
    for bone, label in zip(order, labels.bone_labels, strict=True):
        key = bone.partition(".")[0]
        assert SEGMENT_LABELS[label] == EXPECTED[key], f"{names[order.index(bone)]}"
    np.testing.assert_array_equal(labels.vertex_labels, labels.bone_labels[weights.argmax(axis=1)])


def test_single_bone_limbs_are_split_along_their_length():
    keep = ["hips", "spine", "head", "upper_arm.L", "upper_arm.R", "upper_leg.L", "upper_leg.R"]
    names, heads, parents, vertices, weights, order = _figure(QUATERNIUS)
    index = [order.index(b) for b in keep]
    # one bone per limb from shoulder to fingertip / hip to toe, named without level words
    limb_ends = {"upper_arm.L": (0.46, 0, 0.76), "upper_arm.R": (-0.46, 0, 0.76),
                 "upper_leg.L": (0.08, 0, 0.0), "upper_leg.R": (-0.08, 0, 0.0)}
    new_names = ["root", "torso", "head", "arm-left", "arm-right", "leg-left", "leg-right"]
    new_parents = np.array([-1, 0, 1, 1, 1, 0, 0])
    new_heads = heads[index]
    t = np.linspace(0.0, 1.0, 40)[:, None]
    points, bones = [], []
    for i, bone in enumerate(keep):
        tail = np.array(limb_ends.get(bone, FIGURE[bone][2]), dtype=np.float64)
        points.append(new_heads[i] + t * (tail - new_heads[i]))
        bones += [i] * len(t)
    vertices = np.concatenate(points)
    weights = np.eye(len(keep))[bones]
    labels = humanoid_labels(new_names, new_heads, new_parents, vertices, weights)
    assert labels.humanoid, labels.reason
    assert sorted(labels.split_chains) == ["arm-left", "arm-right", "leg-left", "leg-right"]
    arm = np.flatnonzero(np.array(bones) == 3)
    along = labels.vertex_labels[arm]
    assert [SEGMENT_LABELS[i] for i in (along[0], along[len(along) // 2], along[-1])] == [
        "upper_arm", "lower_arm", "hand"]
    assert (np.diff(along) >= 0).all()  # upper, then lower, then hand, never back


def test_quadrupeds_and_limbless_rigs_are_not_humanoid():
    names, heads, parents, vertices, weights, _ = _figure(QUATERNIUS)
    quadruped = [n.replace("UpperArm", "FrontUpLeg").replace("UpperLeg", "BackUpLeg") for n in names]
    result = humanoid_labels(quadruped, heads, parents, vertices, weights)
    assert not result.humanoid and "quadruped" in result.reason
    assert (result.vertex_labels == -1).all() and (result.bone_labels == -1).all()
    no_legs = ~np.isin(weights.argmax(axis=1), [i for i, n in enumerate(names) if "Leg" in n or "Foot" in n])
    result = humanoid_labels(names, heads, parents, vertices[no_legs], weights[no_legs])
    assert not result.humanoid and "no leg chain" in result.reason


def test_figure_leaning_far_forward_is_not_upright():
    names, heads, parents, vertices, weights, _ = _figure(MIXAMO)

    def lean(points):  # above the hips, move forward (-y) three times as fast as up: a T-rex posture
        points = points.copy()
        points[:, 1] -= 3.0 * np.clip(points[:, 2] - 0.5, 0.0, None)
        return points

    result = humanoid_labels(names, lean(heads), parents, lean(vertices), weights)
    assert not result.humanoid and "in front" in result.reason


def test_name_tokens_and_sides():
    assert name_tokens("mixamorig:LeftUpLeg") == ["left", "up", "leg"]
    assert name_tokens("Skeleton_arm_joint_L__4_") == ["skeleton", "arm", "joint", "l"]
    assert name_tokens("LHipJoint") == ["l", "hip", "joint"] and bone_side("RThumb") == "R"
    names = ("hand.l", "UpperArm.R", "arm-left", "r-thigh", "RightHand", "spine_01")
    assert [bone_side(n) for n in names] == ["L", "R", "L", "R", "R", None]


def test_face_labels_take_the_majority():
    vertex_labels = np.array([0, 0, 1, 2])
    faces = np.array([[0, 1, 2], [1, 2, 3], [2, 3, 3]])
    np.testing.assert_array_equal(face_labels(vertex_labels, faces), [0, 0, 2])


def test_bad_shapes_raise():
    names, heads, parents, vertices, weights, _ = _figure(MIXAMO)
    with pytest.raises(ValueError, match="expected heads"):
        humanoid_labels(names, heads, parents, vertices, weights[:, :-1])


def test_a_spear_held_down_to_the_floor_does_not_make_the_arm_a_leg():
    names, heads, parents, vertices, weights, order = _figure(QUATERNIUS)
    hand = order.index("hand.R")
    spear = np.column_stack([np.full(20, -0.46), np.zeros(20), np.linspace(0.0, 1.0, 20)])  # to the ground
    vertices = np.concatenate([vertices, spear])
    weights = np.concatenate([weights, np.eye(len(order))[[hand] * 20]])
    body = np.arange(len(vertices)) < len(vertices) - 20
    assert not humanoid_labels(names, heads, parents, vertices, weights).humanoid  # the arm "reaches"
    labels = humanoid_labels(names, heads, parents, vertices, weights, body=body)
    assert labels.humanoid, labels.reason
    assert SEGMENT_LABELS[labels.bone_labels[hand]] == "hand"
    assert (labels.vertex_labels[~body] == labels.bone_labels[hand]).all()  # the spear is labelled too
