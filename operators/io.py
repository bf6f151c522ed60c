"""File operators: import / export a Gaussian asset (.ply, .compressed.ply, .splat, .spz, .sog, .glb), export the
scan's captures."""
from pathlib import Path

import bpy
from bpy.props import EnumProperty, StringProperty
from bpy_extras.io_utils import ExportHelper, ImportHelper

from ..auto3r_addon import jobs
from ..auto3r_addon.gaussians_bpy import create_gaussian_object, gaussian_asset_in_world, is_gaussian_object
from ..core.assets.captures import write_captures
from ..core.assets.formats import GAUSSIAN_SUFFIXES, finite_part, gaussian_suffix, read_gaussians, write_gaussians
from ..core.fileio import OutputError

GAUSSIAN_GLOB = ";".join(f"*{suffix}" for suffix in GAUSSIAN_SUFFIXES)
SUFFIX_LIST = ", ".join(GAUSSIAN_SUFFIXES)
# the axis policy (core.assets.formats.FILE_AXES), like the Forward / Up options of Blender's exporters
IMPORT_AXES = [
    ('auto', "From the File", "The format's axes: an .spz or a .glb in RUB (their specs); a PLY as its header says, else "
                              "the 3DGS convention (y down), as training code and web viewers write"),
    ('3dgs', "3DGS (Y Down)", "The file is in the 3DGS convention: x right, y down, z forward"),
    ('blender', "Blender (Z Up)", "The file is in Blender's axes, as Blender's own PLY importer reads it "
                                  "(not for .spz or .glb)"),
]
EXPORT_AXES = [
    ('auto', "Format Default", "An .spz and a .glb in RUB (their specs); .ply, .compressed.ply, .splat and .sog in the 3DGS "
                               "convention (y down): upright in SuperSplat, Spark and other web viewers"),
    ('blender', "Blender (Z Up)", "Blender's axes as they are, as Blender's own PLY importer reads them "
                                  "(not for .spz or .glb)"),
]


class AUTO3R_OT_import_gaussians(bpy.types.Operator, ImportHelper):
    """Import 3D Gaussians (INRIA or compressed .ply, a point-cloud .ply, .splat, .spz, .sog, .glb) as a Gaussian object"""

    bl_idname = "auto3r.import_gaussians"
    bl_label = "Import Gaussians"
    bl_options = {'REGISTER', 'UNDO'}

    filename_ext = ".ply"
    filter_glob: StringProperty(default=GAUSSIAN_GLOB, options={'HIDDEN'})
    axes: EnumProperty(name="Axes", items=IMPORT_AXES, default='auto',
                       description="The axes the file is in; the object is made in Blender's, at the world origin")

    def execute(self, context):
        if not self.filepath:
            self.report({'ERROR'}, f"no file chosen: choose a Gaussian file ({SUFFIX_LIST}) to import")
            return {'CANCELLED'}
        path = Path(bpy.path.abspath(self.filepath))
        if path.is_dir():
            self.report({'ERROR'}, f"{path} is a folder: choose a Gaussian file ({SUFFIX_LIST}) in it")
            return {'CANCELLED'}
        try:
            asset = read_gaussians(path, self.axes)  # reads and checks everything before touching bpy.data
        except ValueError as e:
            self.report({'ERROR'}, str(e))
            return {'CANCELLED'}
        asset, dropped = finite_part(asset)
        if len(asset) == 0:
            self.report({'ERROR'}, f"{path.name} holds no usable Gaussians"
                                   + (f" (all {dropped} have NaN/inf values)" if dropped else " (it is empty)"))
            return {'CANCELLED'}
        if dropped:
            self.report({'WARNING'}, f"dropped {dropped} of {len(asset) + dropped} Gaussians in {path.name} "
                                     f"with NaN/inf values")
        suffix = gaussian_suffix(path)
        obj = create_gaussian_object(asset, path.name[:-len(suffix)] if suffix else path.stem, context.collection)
        for other in context.selected_objects:
            other.select_set(False)
        obj.select_set(True)
        context.view_layer.objects.active = obj
        self.report({'INFO'}, f"Imported {len(asset)} Gaussians (SH degree {asset.sh_degree}) "
                              f"from {path.name}")
        return {'FINISHED'}


def export_source(context):
    """The Gaussian object to export: the active one, else the last scan's."""
    obj = context.active_object
    if is_gaussian_object(obj):
        return obj
    s = getattr(context.scene, "auto3r", None)
    obj = bpy.data.objects.get(s.gaussians_object) if s is not None and s.gaussians_object else None
    return obj if is_gaussian_object(obj) else None


def export_path(filepath: str, name: str) -> Path:
    """The file an export writes: a folder (or a path ending in a separator) gets ``NAME.ply``
    inside it; a name without one of GAUSSIAN_SUFFIXES gets .ply."""
    raw = bpy.path.abspath(filepath)
    path = Path(raw)
    if path.is_dir() or raw.endswith(("/", "\\")):
        return path / (bpy.path.clean_name(name) + ".ply")
    if gaussian_suffix(path) is None:
        path = path.with_name(path.name + ".ply")
    return path


class AUTO3R_OT_export_gaussians(bpy.types.Operator, ExportHelper):
    """Export a Gaussian object (the active one, else the last scan's) as .ply, .compressed.ply, .splat, .spz, .sog or .glb"""

    bl_idname = "auto3r.export_gaussians"
    bl_label = "Export Gaussians"
    bl_options = {'REGISTER'}

    filename_ext = ".ply"
    check_extension = None  # any of GAUSSIAN_SUFFIXES, chosen by the name
    filter_glob: StringProperty(default=GAUSSIAN_GLOB, options={'HIDDEN'})
    axes: EnumProperty(name="Axes", items=EXPORT_AXES, default='auto',
                       description="The axes the file is written in (the object's placement is baked in)")

    @classmethod
    def poll(cls, context):
        if export_source(context) is None:
            cls.poll_message_set("No Gaussian object: run a scan or import Gaussians first")
            return False
        return True

    def execute(self, context):
        obj = export_source(context)
        if not self.filepath:
            self.report({'ERROR'}, f"no file chosen: choose a file name ending {SUFFIX_LIST} to export to")
            return {'CANCELLED'}
        path = export_path(self.filepath, obj.name)
        if not path.parent.is_dir():
            self.report({'ERROR'}, f"could not export {obj.name!r} to {path}: folder {path.parent} does not "
                                   f"exist; choose an existing folder")
            return {'CANCELLED'}
        try:
            asset = gaussian_asset_in_world(obj)    # where the object is: its transform baked in
            write_gaussians(path, asset, self.axes)
        except (ValueError, OSError, OutputError) as e:
            self.report({'ERROR'}, f"could not export {obj.name!r} to {path}: {e}")
            return {'CANCELLED'}
        self.report({'INFO'}, f"Exported {len(asset)} Gaussians of {obj.name!r} to {path}")
        return {'FINISHED'}


class AUTO3R_OT_export_captures(bpy.types.Operator):
    """Write the scan's captured views (RGBA PNG, depth .npy) and a nerfstudio transforms.json"""

    bl_idname = "auto3r.export_captures"
    bl_label = "Export Captures"
    bl_options = {'REGISTER'}

    directory: StringProperty(name="Folder", subtype='DIR_PATH')

    @staticmethod
    def _job(context):
        job = jobs.current() or jobs.last_job(context.scene.name)
        return job if job is not None and job.views else None

    @classmethod
    def poll(cls, context):
        if cls._job(context) is None:
            cls.poll_message_set("No captured views in this session: run a scan first")
            return False
        return True

    def invoke(self, context, event):
        if not self.directory:
            self.directory = str(Path(self._job(context).out) / "captures_export") + "/"
        context.window_manager.fileselect_add(self)
        return {'RUNNING_MODAL'}

    def execute(self, context):
        job = self._job(context)
        if not self.directory:
            self.report({'ERROR'}, "choose a folder to export the captures to")
            return {'CANCELLED'}
        folder = Path(bpy.path.abspath(self.directory))
        views = list(job.train_views)      # the trainer's views: a robot path's frames too
        try:
            write_captures(views, list(job.eval_views), folder, list(job.train_indices[:len(views)]))
        except (ValueError, OSError, OutputError) as e:
            self.report({'ERROR'}, f"could not export the captures: {e}")
            return {'CANCELLED'}
        self.report({'INFO'}, f"Exported {len(views)} captures and transforms.json to {folder}")
        return {'FINISHED'}


CLASSES = (AUTO3R_OT_import_gaussians, AUTO3R_OT_export_gaussians, AUTO3R_OT_export_captures)
