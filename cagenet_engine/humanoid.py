"""Humanoid segmentation labels from a skeleton and skin weights, robust to bone naming conventions.

numpy only. Training labels its ground truth with the artists' weights; `segment(..., skeleton=...)` labels
a mesh with bone heat weights of the user's armature, by the same rules.

Each vertex gets the label of its dominant bone; each bone gets one of the 8 labels of the human
segmentation benchmark (`SEGMENT_LABELS`) by its place in the skeleton:

1. Sides. A bone is on a side when its name carries a side token (`.L`/`.R`, `_l`/`_r`, `l-`/`r-`,
   `Left`/`Right` in CamelCase, `-left`, `mixamorig:Left...`) or, for unnamed rigs (`Node_12`,
   `Bone.003`), when its head is off the symmetry plane. Other bones are central.
2. Limbs. Connected groups of side bones are limb chains. A chain whose geometry (its dominated
   vertices) reaches the floor is a leg; one that does not is an arm, unless its names say wing, fin,
   flipper, tail, ear or eye (those are torso, or head when they hang from the head).
3. Levels inside a chain, walking down from its top: shoulder / clavicle / hip bones are torso; then
   upper, lower, end (hand or foot). A name decides where it can (`upper`, `up`, `thigh` -> upper;
   `lower`, `low`, `fore`, `down`, `calf`, `shin` -> lower; `hand`, `palm`, `wrist`, fingers, `foot`,
   `toe`, `ball` -> end); otherwise a bone takes the level after its parent's (Mixamo's `LeftArm`,
   `LeftForeArm`, `LeftHand`; `r-thigh`, `r-leg`, `r-foot`; `leg_joint_L_1..3`). A chain that is one
   level only (Kenney's single `arm-left` bone) is split along its length (upper < 0.45 <= lower <
   0.8 <= end of the distance from the chain's top to its far end).
4. Central bones named head, neck, skull, jaw, face, eye, ... and everything below them are head
   (the neck belongs to the head label, as in the benchmark's meshes); for unnamed rigs the central
   bones hanging below the arm attachment bone and above the arms are head; all other central bones
   are torso.
5. Humanoid test: an arm and a leg chain on each side, a head, the head above the leg attachment by at
   least 30% of the height and more above it than in front of it (not a T-rex), and no quadruped limb
   names (`FrontLeg`, `BackLeg`, `MidLeg`). Non-humanoids get no labels and are skipped for
   segmentation.

Up is +z (Blender's axis after both importers' conversion).
"""

import re
from dataclasses import dataclass, field

import numpy as np

from .specification import SEGMENT_LABELS

HEAD, TORSO, UPPER_ARM, LOWER_ARM, HAND, UPPER_LEG, LOWER_LEG, FOOT = (
    SEGMENT_LABELS.index(name)
    for name in ("head", "torso", "upper_arm", "lower_arm", "hand", "upper_leg", "lower_leg", "foot")
)

_SIDE_TOKENS = {"l": "L", "left": "L", "r": "R", "right": "R"}
# (substrings of the joined lower-case name, whole tokens): short words only as tokens ("ear" is in
# "forearm", "ring" in "spring")
_HEAD_WORDS = (("head", "neck", "skull", "jaw", "mouth", "tongue", "hair", "nose"),
               ("face", "eye", "eyes", "ear", "ears", "brow"))
_NON_LIMB_WORDS = (("wing", "flipper", "tail", "tentacle", "breast", "cape"),
                   ("ear", "ears", "eye", "eyes", "fin"))
_QUADRUPED_TOKENS = ("front", "back", "mid", "bottom", "top")
_END_WORDS = (("hand", "palm", "wrist", "finger", "thumb", "index", "middle", "pinky", "metacarpal",
               "foot", "feet", "toe", "ankle", "heel"), ("ring", "little", "ball"))
_LOWER_WORDS = (("lower", "forearm", "calf", "shin", "knee", "elbow"), ("fore", "low", "down"))
_UPPER_WORDS = (("upper", "thigh", "upleg", "uparm"), ("up",))
_TORSO_WORDS = (("clavicle", "shoulder", "collar", "scapula", "pelvis"), ("hip",))
# level inside a limb chain: 0 torso (shoulder, hip), 1 upper, 2 lower, 3 end (hand, foot)
_ARM_LEVELS = (TORSO, UPPER_ARM, LOWER_ARM, HAND)
_LEG_LEVELS = (TORSO, UPPER_LEG, LOWER_LEG, FOOT)
_SPLIT_FRACTIONS = (0.45, 0.8)


@dataclass
class HumanoidLabels:
    """Segmentation labels of one character.

    humanoid : bool; reason : str (why not, or "humanoid");
    bone_labels : (B,) int64 index into SEGMENT_LABELS, -1 for bones that dominate no vertex and for
        non-humanoids;
    vertex_labels : (n,) int64 index into SEGMENT_LABELS (-1 for non-humanoids);
    split_chains : names of the top bones of chains split by length (one-level chains).
    """

    humanoid: bool
    reason: str
    bone_labels: np.ndarray
    vertex_labels: np.ndarray
    split_chains: list = field(default_factory=list)


def name_tokens(name):
    """Lower-case tokens of a bone name: `mixamorig:LeftUpLeg` -> ['left', 'up', 'leg'];
    a capital before a capitalised word is a token of its own (CMU's `LThumb` -> ['l', 'thumb'])."""
    name = name.split(":")[-1]
    name = re.sub(r"([A-Z])([A-Z][a-z])", r"\1 \2", re.sub(r"([a-z])([A-Z])", r"\1 \2", name))
    pieces = re.split(r"[^A-Za-z]+", name)
    return [p.lower() for p in pieces if p]


def bone_side(name):
    """'L', 'R' or None from the name's tokens."""
    sides = {_SIDE_TOKENS[t] for t in name_tokens(name) if t in _SIDE_TOKENS}
    return sides.pop() if len(sides) == 1 else None


def _has_word(name, words):
    """Whether the name holds one of `words` = (substrings, whole tokens)."""
    substrings, whole_tokens = words
    tokens = name_tokens(name)
    joined = "".join(tokens)
    return any(w in joined for w in substrings) or any(t in whole_tokens for t in tokens)


def _name_level(name):
    """0..3 when the name says where in a limb chain the bone sits, else None."""
    if _has_word(name, _END_WORDS):
        return 3
    if _has_word(name, _LOWER_WORDS):
        return 2
    if _has_word(name, _UPPER_WORDS):
        return 1
    if _has_word(name, _TORSO_WORDS):
        return 0
    return None


def humanoid_labels(bone_names, heads, parents, vertices, weights, *, side_tolerance=0.02, body=None):
    """Label a character for segmentation (see module docstring).

    bone_names : list of B str; heads : (B,3) float64; parents : (B,) int64 (-1 root);
    vertices : (n,3) float64 rest pose, z up; weights : (n,B) rows summing to 1.
    side_tolerance : distance from the symmetry plane (fraction of the height) beyond which an
    unnamed bone counts as on a side.
    body : (n,) bool or None, the vertices of the body (None: all). Only they decide whether a limb
    reaches the floor (when the limb moves any of them), so a spear held down to the ground does not
    make an arm a leg. Every vertex is labelled.
    Returns `HumanoidLabels`.
    """
    heads = np.asarray(heads, dtype=np.float64)
    parents = np.asarray(parents, dtype=np.int64)
    vertices = np.asarray(vertices, dtype=np.float64)
    weights = np.asarray(weights)
    n_bones = len(bone_names)
    expected = ((n_bones, 3), (n_bones,), (len(vertices), n_bones))
    if (heads.shape, parents.shape, weights.shape) != expected:
        raise ValueError(
            f"expected heads (B,3), parents (B,) and weights (n,B) for B={n_bones} bones and "
            f"n={len(vertices)} vertices; got {heads.shape}, {parents.shape}, {weights.shape}"
        )
    dominant = weights.argmax(axis=1)
    carries = np.bincount(dominant, minlength=n_bones) > 0
    body = np.ones(len(vertices), dtype=bool) if body is None else np.asarray(body, dtype=bool)
    floor, top = vertices[:, 2].min(), vertices[:, 2].max()
    height = top - floor
    children = [[] for _ in range(n_bones)]
    for bone, parent in enumerate(parents):
        if parent >= 0:
            children[parent].append(bone)

    named_sides = [bone_side(name) for name in bone_names]
    lateral = _lateral_axis(heads, named_sides)
    across = heads @ lateral
    centre = float(np.median(across[carries]))
    side = []
    for b, named in enumerate(named_sides):
        if named is None and abs(across[b] - centre) > side_tolerance * height:
            named = "L" if across[b] > centre else "R"
        side.append(named)

    not_humanoid = HumanoidLabels(
        False, "", np.full(n_bones, -1, np.int64), np.full(len(vertices), -1, np.int64)
    )
    weighted_names = [bone_names[b] for b in range(n_bones) if carries[b]]
    if any(_has_word(n, (("leg",), ())) and _has_word(n, ((), _QUADRUPED_TOKENS)) for n in weighted_names):
        not_humanoid.reason = "quadruped or insect limb names (front/back/mid legs)"
        return not_humanoid

    head_bones = _central_head_bones(bone_names, parents, side, children)
    chains = _limb_chains(parents, side, children)
    bone_labels = np.full(n_bones, TORSO, dtype=np.int64)
    for b in head_bones:
        bone_labels[b] = HEAD
    arms = {"L": [], "R": []}
    legs = {"L": [], "R": []}
    chain_kind = {}
    for top_bone, members in chains.items():
        if parents[top_bone] >= 0 and (parents[top_bone] in head_bones):
            bone_labels[members] = HEAD
            continue
        if any(_has_word(bone_names[b], _NON_LIMB_WORDS) for b in members):
            continue
        dominated = np.isin(dominant, members)
        if not dominated.any():
            continue
        reaching = dominated & body
        lowest = vertices[reaching if reaching.any() else dominated, 2].min()
        kind = "leg" if lowest < floor + 0.15 * height else "arm"
        chain_kind[top_bone] = kind
        (legs if kind == "leg" else arms)[side[top_bone]].append(top_bone)

    if not head_bones:
        head_bones = _unnamed_head_bones(parents, side, children, heads, arms)
        bone_labels[head_bones] = HEAD
    reason = _humanoid_reason(arms, legs, head_bones, heads, vertices, dominant, height)
    if reason:
        not_humanoid.reason = reason
        return not_humanoid

    vertex_labels = np.empty(len(vertices), dtype=np.int64)
    split_chains = []
    for top_bone, kind in chain_kind.items():
        levels = _ARM_LEVELS if kind == "arm" else _LEG_LEVELS
        chain_levels = _chain_levels(top_bone, bone_names, children, carries, heads)
        for b, level in chain_levels.items():
            bone_labels[b] = levels[level]
        weighted_levels = {chain_levels[b] for b in chain_levels if carries[b]}
        if 1 in weighted_levels and weighted_levels <= {0, 1}:
            split_chains.append(bone_names[top_bone])
    vertex_labels[:] = bone_labels[dominant]
    for top_bone in [b for b in chain_kind if bone_names[b] in split_chains]:
        levels = _ARM_LEVELS if chain_kind[top_bone] == "arm" else _LEG_LEVELS
        chain_levels = _chain_levels(top_bone, bone_names, children, carries, heads)
        members = [b for b, level in chain_levels.items() if level == 1]
        rows = np.flatnonzero(np.isin(dominant, members))
        if len(rows):
            origin = heads[top_bone]
            offsets = vertices[rows] - origin
            far = offsets[np.argmax(np.linalg.norm(offsets, axis=1))]
            fraction = offsets @ far / max(float(far @ far), 1e-12)
            vertex_labels[rows] = np.where(
                fraction < _SPLIT_FRACTIONS[0], levels[1],
                np.where(fraction < _SPLIT_FRACTIONS[1], levels[2], levels[3]),
            )
    bone_labels[~carries] = -1
    return HumanoidLabels(True, "humanoid", bone_labels, vertex_labels, split_chains)


def _central_head_bones(bone_names, parents, side, children):
    """Central bones named like head parts, with every bone below them."""
    named = [b for b, name in enumerate(bone_names) if side[b] is None and _has_word(name, _HEAD_WORDS)]
    # the topmost named ones: their whole subtrees are head
    tops = [b for b in named if not any(a in named for a in _ancestors(b, parents))]
    return sorted({d for b in tops for d in _subtree(b, children)})


def _unnamed_head_bones(parents, side, children, heads, arms):
    """For rigs without head names: central bones below the arms' parent and above the arms."""
    arm_tops = arms["L"] + arms["R"]
    if not arm_tops:
        return []
    attach = {int(parents[b]) for b in arm_tops if parents[b] >= 0}
    arm_height = float(np.mean(heads[arm_tops, 2]))
    found = set()
    for bone in attach:
        for child in children[bone]:
            if side[child] is None and heads[child, 2] >= arm_height:
                found.update(_subtree(child, children))
    return sorted(found)


def _limb_chains(parents, side, children):
    """{top bone: member bones} for connected groups of side bones."""
    chains = {}
    for bone, bone_side_ in enumerate(side):
        parent = parents[bone]
        if bone_side_ is not None and (parent < 0 or side[parent] != bone_side_):
            members = [d for d in _subtree(bone, children) if side[d] == bone_side_]
            chains[bone] = members
    return chains


def _chain_levels(top_bone, bone_names, children, carries, heads):
    """{bone: level 0..3} walking down a chain; levels never decrease from parent to child.

    An unnamed top bone much shorter than the next one (< 0.6 of its length) is a clavicle (level 0).
    """
    levels = {}
    first_level = None
    following = _main_child(top_bone, children, heads)
    if _name_level(bone_names[top_bone]) is None and following is not None:
        after = _main_child(following, children, heads)
        if after is not None and _name_level(bone_names[following]) is None:
            top_length = np.linalg.norm(heads[following] - heads[top_bone])
            if top_length < 0.6 * np.linalg.norm(heads[after] - heads[following]):
                first_level = 0
    stack = [(top_bone, first_level)]
    while stack:
        bone, parent_level = stack.pop()
        named = _name_level(bone_names[bone])
        if named is not None:
            level = named if parent_level is None else max(named, parent_level)
        elif parent_level is None:
            level = 1
        elif bone == top_bone:
            level = parent_level
        else:
            # an unnamed bone that carries weight is the next segment; one without weight is a helper
            level = min(parent_level + 1, 3) if carries[bone] else parent_level
        levels[bone] = level
        stack.extend((child, level) for child in children[bone])
    return levels


def _lateral_axis(heads, named_sides):
    """(3,) unit vector from right to left: from the bones named with sides when there are both,
    else +x (Blender's convention for a character facing -y). Some files face +x (Quaternius Cowboy)."""
    left = [b for b, s in enumerate(named_sides) if s == "L"]
    right = [b for b, s in enumerate(named_sides) if s == "R"]
    if left and right:
        axis = heads[left].mean(axis=0) - heads[right].mean(axis=0)
        axis[2] = 0.0
        if np.linalg.norm(axis) > 0:
            return axis / np.linalg.norm(axis)
    return np.array([1.0, 0.0, 0.0])


def _main_child(bone, children, heads):
    """The child whose subtree reaches farthest from `bone`'s head, or None for a leaf."""
    if not children[bone]:
        return None
    reach = [np.linalg.norm(heads[_subtree(c, children)] - heads[bone], axis=1).max() for c in children[bone]]
    return children[bone][int(np.argmax(reach))]


def _humanoid_reason(arms, legs, head_bones, heads, vertices, dominant, height):
    """'' when the skeleton is humanoid, else the reason it is not. The head's height is that of the
    vertices it dominates (a bone head sits at the neck, low on big-headed characters)."""
    for side in ("L", "R"):
        if not arms[side]:
            return f"no arm chain on side {side}"
        if not legs[side]:
            return f"no leg chain reaching the floor on side {side}"
    head_rows = np.isin(dominant, head_bones)
    if not head_rows.any():
        return "no head bone dominates any vertex"
    head = vertices[head_rows].mean(axis=0)
    hips = heads[legs["L"] + legs["R"]].mean(axis=0)
    rise = head[2] - hips[2]
    if rise < 0.3 * height:
        return f"head only {rise / height:.2f} of the height above the legs (not upright)"
    if np.linalg.norm(head[:2] - hips[:2]) > rise:
        return "head further in front of the legs than above them (not upright)"
    return ""


def _ancestors(bone, parents):
    found = []
    parent = parents[bone]
    while parent >= 0 and len(found) <= len(parents):
        found.append(int(parent))
        parent = parents[parent]
    return found


def _subtree(bone, children):
    found, stack = [], [bone]
    while stack:
        current = stack.pop()
        found.append(int(current))
        stack.extend(children[current])
    return found
