"""File operators: import a Gaussian asset (.ply / .splat) as a Blender object."""
from pathlib import Path

import bpy
from bpy.props import StringProperty
from bpy_extras.io_utils import ImportHelper

from ..auto3r_addon.gaussians_bpy import create_gaussian_object
from ..core.asset_io import read_gaussians


class AUTO3R_OT_import_gaussians(bpy.types.Operator, ImportHelper):
    """Import 3D Gaussians from a 3DGS .ply or an antimatter15 .splat as a point mesh"""

    bl_idname = "auto3r.import_gaussians"
    bl_label = "Import Gaussians"
    bl_options = {'REGISTER', 'UNDO'}

    filename_ext = ".ply"
    filter_glob: StringProperty(default="*.ply;*.splat", options={'HIDDEN'})

    def execute(self, context):
        path = Path(bpy.path.abspath(self.filepath))
        try:
            asset = read_gaussians(path)  # reads and checks everything before touching bpy.data
        except ValueError as e:
            self.report({'ERROR'}, str(e))
            return {'CANCELLED'}
        obj = create_gaussian_object(asset, path.stem, context.collection)
        for other in context.selected_objects:
            other.select_set(False)
        obj.select_set(True)
        context.view_layer.objects.active = obj
        self.report({'INFO'}, f"Imported {len(asset)} Gaussians (SH degree {asset.sh_degree}) "
                              f"from {path.name}")
        return {'FINISHED'}


CLASSES = (AUTO3R_OT_import_gaussians,)
