"""The "Cage Skin" tab of the 3D Viewport sidebar (N panel): the four buttons and the settings."""

import bpy

from .preview import is_previewing, preview_armature


class CAGENET_PT_cage_skin(bpy.types.Panel):
    """Skin, Segment, Preview and Show Cage, with the settings of Skin, Segment and the cage below them."""

    bl_label = "Cage Skin"
    bl_idname = "CAGENET_PT_cage_skin"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Cage Skin"

    def draw(self, context):
        layout = self.layout
        props = context.scene.cagenet_skin
        column = layout.column(align=True)
        column.scale_y = 1.4
        column.operator("object.cagenet_skin", icon="ARMATURE_DATA")
        column.operator("object.cagenet_segment", icon="MATERIAL")
        previewing = is_previewing(preview_armature(context))
        column.operator(
            "object.cagenet_preview",
            text="Stop Preview" if previewing else "Preview",
            icon="PAUSE" if previewing else "PLAY",
        )
        column.operator("object.cagenet_show_cage", icon="MOD_WIREFRAME")

        layout.use_property_split = True
        layout.use_property_decorate = False
        layout.prop(props, "method")
        settings = layout.column(heading="Weights")
        settings.prop(props, "max_influences")
        settings.prop(props, "prune_threshold")
        settings.prop(props, "rigid_parts")
        settings.prop(props, "normalise")
        settings.prop(props, "deform_only")
        settings.prop(props, "keep_locked")
        settings.prop(props, "write_mode")
        layout.prop(props, "segment_by")
        cage = layout.column(heading="Cage")
        cage.prop(props, "cage_faces")
        cage.prop(props, "eps")


def register():
    bpy.utils.register_class(CAGENET_PT_cage_skin)


def unregister():
    bpy.utils.unregister_class(CAGENET_PT_cage_skin)
