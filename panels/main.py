"""The Auto3R sidebar panel (View3D > Sidebar > Auto3R)."""
import bpy


def _draw_scan_settings(layout, settings):
    col = layout.column(align=True)
    col.prop(settings, "output_dir")
    col = layout.column(align=True)
    col.prop(settings, "views")
    col.prop(settings, "resolution")
    col.prop(settings, "samples")
    col = layout.column(align=True)
    col.prop(settings, "iterations")
    col.prop(settings, "eval_views")
    col.prop(settings, "seed")


def _draw_assets(layout):
    layout.operator("auto3r.import_gaussians", icon='IMPORT')


class AUTO3R_PT_main(bpy.types.Panel):
    bl_label = "Auto3R"
    bl_idname = "AUTO3R_PT_main"
    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = "Auto3R"

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        _draw_scan_settings(layout, context.scene.auto3r)
        layout.separator()
        _draw_assets(layout)


CLASSES = (AUTO3R_PT_main,)
