"""The add-on's settings: one property group on the scene (`scene.cagenet_skin`) and the preferences.

`SkinSettings` is the plain-Python form of those settings that every function below the operators takes,
so the operators, the headless batch and the tests pass the same object.
"""

import os
from dataclasses import dataclass

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, StringProperty

# Environment variables that point the add-on at checkpoint files when the preferences leave them empty
# (the tests and the batch on a render farm use them); unset, the engine uses its shipped checkpoints.
SKIN_CHECKPOINT_ENV = "CAGENET_SKIN_CHECKPOINT"
SEG_CHECKPOINT_ENV = "CAGENET_SEG_CHECKPOINT"

WRITE_MODES = (
    (
        "REPLACE",
        "Replace",
        "Empty the vertex group of every bone that is skinned, then write the new weights",
    ),
    ("ADD", "Add", "Add the new weights onto the weights already in the bone vertex groups"),
)

# cagenet_engine.SKIN_METHODS, in that order, with what each does; the identifiers are the engine's, so
# the setting goes to skin_weights(method=...) as it is (blender_tests/test_registration.py checks them).
SKIN_METHODS = (
    (
        "heat",
        "Bone Heat",
        "Bone heat on the mesh itself, welded and re-oriented first so that triangle soups and flipped "
        "faces work. The default: the closest to artists' weights on held-out characters, and it needs "
        "no cage",
    ),
    (
        "network",
        "Network",
        "The trained CageNet network on a cage around the mesh (Cage Faces and Cage Offset), carried to "
        "the mesh",
    ),
)

# Where Segment's labels come from (core.prepare_segment).
SEGMENT_BY = (
    (
        "ARMATURE",
        "Armature",
        "Labels from the character's humanoid armature: bone heat on the mesh, each bone labelled by its "
        "place in the skeleton (sides, limb chains, head); no network. The network when there is no "
        "armature or it is not humanoid (two arms, two legs, a head above them, up along world +Z)",
    ),
    (
        "NETWORK",
        "Network",
        "The segmentation network on a cage around the mesh (Cage Faces), whatever armature there is",
    ),
)


@dataclass(frozen=True)
class SkinSettings:
    """Every setting of Skin, Segment and Show Cage, detached from Blender.

    Attributes
    ----------
    method : str
        How Skin computes the weights, one of cagenet_engine.SKIN_METHODS: "heat" (bone heat on the
        welded, re-oriented mesh; no cage) or "network" (the network on the cage; see SKIN_METHODS).
    segment_by : str
        Where Segment's labels come from: "ARMATURE" (the humanoid armature; the network when there is
        none or it is not humanoid) or "NETWORK" (see SEGMENT_BY).
    cage_faces : int
        Face budget of the simplified cage (Segment by the network, Show Cage, and Skin with "network");
        0 uses the budget the network was trained with.
    eps : float
        Cage offset in unit-box units (paper: 0.01), for Show Cage and Skin with "network".
    max_influences : int
        Most bones per vertex; 0 keeps every bone.
    prune_threshold : float
        Weights below this are dropped (rows renormalised by the engine).
    rigid_parts : bool
        Separate pieces that are small or mostly on one bone follow that bone alone (engine
        `rigid_part_weights`).
    normalise : bool
        Rows sum to 1 over the bone groups, locked groups included.
    deform_only : bool
        Skin only bones with Deform enabled.
    keep_locked : bool
        Leave vertex groups whose weights are locked untouched.
    write_mode : str
        "REPLACE" or "ADD" (see WRITE_MODES).
    skin_checkpoint, seg_checkpoint : str or None
        Checkpoint .npz files; None uses the engine's shipped checkpoints.
    """

    # cagenet_engine.DEFAULT_SKIN_METHOD, written out like the two below
    method: str = "heat"
    segment_by: str = "ARMATURE"
    cage_faces: int = 0
    eps: float = 0.01
    # cagenet_engine.RIGGING_MAX_INFLUENCES and RIGGING_PRUNE_THRESHOLD, written out because reading them
    # imports the whole engine at registration; blender_tests/test_registration.py checks they agree.
    max_influences: int = 8
    prune_threshold: float = 0.01
    rigid_parts: bool = True
    normalise: bool = True
    deform_only: bool = True
    keep_locked: bool = True
    write_mode: str = "REPLACE"
    skin_checkpoint: str | None = None
    seg_checkpoint: str | None = None


class CAGENET_PG_settings(bpy.types.PropertyGroup):
    """The panel's settings, stored per scene as `scene.cagenet_skin`."""

    method: EnumProperty(
        name="Method",
        description="How Skin computes the weights",
        items=SKIN_METHODS,
        default=SkinSettings.method,
    )
    segment_by: EnumProperty(
        name="Segment By",
        description="Where Segment's body-part labels come from",
        items=SEGMENT_BY,
        default=SkinSettings.segment_by,
    )
    cage_faces: IntProperty(
        name="Cage Faces",
        description="Face budget of the cage the networks run on (Segment by the network, and Skin with "
        "Method Network) and Show Cage shows; 0 uses the budget the network was trained with (the "
        "shipped one: 3000; the paper uses 12000). The cage grows up to twice this when it does not "
        "enclose the mesh. Fewer faces: faster, coarser weights",
        default=SkinSettings.cage_faces,
        min=0,
        max=48000,
    )
    eps: FloatProperty(
        name="Cage Offset",
        description="Distance of the cage from the mesh, as a fraction of the character's largest "
        "dimension (the paper uses 0.01), for Show Cage and Skin with Method Network. It grows by "
        "itself until all parts are in one cage",
        default=SkinSettings.eps,
        min=0.001,
        max=0.1,
        precision=3,
    )
    max_influences: IntProperty(
        name="Max Influences",
        description="Most bones that may move one vertex (8: what artists' weights and Unreal use; 4 for "
        "engines that take no more, though Blender's glTF exporter and Unity limit to 4 themselves); 0 keeps "
        "every bone",
        default=SkinSettings.max_influences,
        min=0,
        max=32,
    )
    prune_threshold: FloatProperty(
        name="Prune Below",
        description="Weights smaller than this are removed and the rest renormalised (0.01 cleans the "
        "faint tails a network's softmax leaves on far bones); 0 keeps all non-zero weights",
        default=SkinSettings.prune_threshold,
        min=0.0,
        max=0.5,
        precision=4,
    )
    rigid_parts: BoolProperty(
        name="Rigid Parts",
        description="Every separate piece that is tiny (an eye, a tooth), small and leaning on one bone (a "
        "helmet, a buckle) or already mostly on one bone (a sword, a robot's plate) follows that bone "
        "alone, as an artist would weight it. Clothes, long hair, bodies and one-piece hands span joints "
        "and stay smooth. Pieces are found after merging vertices that share a position",
        default=SkinSettings.rigid_parts,
    )
    normalise: BoolProperty(
        name="Normalise",
        description="Make each vertex's bone weights sum to 1, counting locked groups (new weights fill "
        "what the locked groups leave)",
        default=SkinSettings.normalise,
    )
    deform_only: BoolProperty(
        name="Deform Bones Only",
        description="Skin only bones with Deform enabled (control and mechanism bones get no group)",
        default=SkinSettings.deform_only,
    )
    keep_locked: BoolProperty(
        name="Keep Locked Groups",
        description="Leave vertex groups whose weights are locked (lock icon) exactly as they are; with "
        "Normalise the other bones fill what they leave, also where Skin would have put everything on "
        "a locked bone",
        default=SkinSettings.keep_locked,
    )
    write_mode: EnumProperty(
        name="Write",
        description="What happens to weights already in the bone vertex groups",
        items=WRITE_MODES,
        default=SkinSettings.write_mode,
    )


class CAGENET_AP_preferences(bpy.types.AddonPreferences):
    """Checkpoint overrides for studios that train their own model."""

    bl_idname = __package__

    skin_checkpoint: StringProperty(
        name="Skinning Checkpoint",
        description="A skinning checkpoint (.npz with its .json beside it) to use instead of the shipped "
        f"one; empty uses ${SKIN_CHECKPOINT_ENV} or the shipped checkpoint",
        subtype="FILE_PATH",
    )
    seg_checkpoint: StringProperty(
        name="Segmentation Checkpoint",
        description="A segmentation checkpoint (.npz with its .json beside it) to use instead of the "
        f"shipped one; empty uses ${SEG_CHECKPOINT_ENV} or the shipped checkpoint",
        subtype="FILE_PATH",
    )

    def draw(self, context):
        self.layout.prop(self, "skin_checkpoint")
        self.layout.prop(self, "seg_checkpoint")


def environment_checkpoint(env_name):
    """The checkpoint file named by an environment variable, or None when it is unset or empty."""
    return os.environ.get(env_name) or None


def checkpoint_paths(context):
    """Checkpoint files chosen by the preferences, else by the environment, else None (shipped ones).

    Returns
    -------
    (skin, seg) : tuple of str or None
    """
    addon = context.preferences.addons.get(__package__)
    prefs = addon.preferences if addon is not None else None

    def pick(pref_name, env_name):
        chosen = getattr(prefs, pref_name, "") if prefs is not None else ""
        return bpy.path.abspath(chosen) if chosen else environment_checkpoint(env_name)

    return pick("skin_checkpoint", SKIN_CHECKPOINT_ENV), pick("seg_checkpoint", SEG_CHECKPOINT_ENV)


def settings_from_context(context):
    """SkinSettings from `context.scene.cagenet_skin` and the checkpoint choice."""
    props = context.scene.cagenet_skin
    skin_checkpoint, seg_checkpoint = checkpoint_paths(context)
    return SkinSettings(
        method=props.method,
        segment_by=props.segment_by,
        cage_faces=props.cage_faces,
        eps=props.eps,
        max_influences=props.max_influences,
        prune_threshold=props.prune_threshold,
        rigid_parts=props.rigid_parts,
        normalise=props.normalise,
        deform_only=props.deform_only,
        keep_locked=props.keep_locked,
        write_mode=props.write_mode,
        skin_checkpoint=skin_checkpoint,
        seg_checkpoint=seg_checkpoint,
    )


CLASSES = (CAGENET_PG_settings, CAGENET_AP_preferences)


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.cagenet_skin = bpy.props.PointerProperty(type=CAGENET_PG_settings)


def unregister():
    del bpy.types.Scene.cagenet_skin
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
