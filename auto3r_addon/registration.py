"""Registration of every Blender class of the extension, in one ordered tuple.

``register()`` registers ``classes`` in order and adds ``Scene.auto3r``; ``unregister()`` undoes
both in reverse. Errors propagate: a half-registered add-on must be visible, not silent.
"""
import bpy
from bpy.props import IntProperty, PointerProperty, StringProperty

from ..operators import io as operators_io
from ..panels import main as panels_main


class AUTO3R_PG_settings(bpy.types.PropertyGroup):
    """Scan settings stored on the scene (``scene.auto3r``)."""

    output_dir: StringProperty(name="Output Folder", subtype='DIR_PATH', default="//auto3r_scan",
                               description="Folder for captured views, Gaussian assets and reports")
    views: IntProperty(name="Views", default=20, min=1, soft_max=200,
                       description="Number of views to capture")
    resolution: IntProperty(name="Resolution", default=128, min=16, soft_max=1024,
                            description="Width and height of each captured view in pixels")
    iterations: IntProperty(name="Iterations", default=3000, min=1, soft_max=30000,
                            description="Gaussian Splatting training iterations")
    samples: IntProperty(name="Samples", default=16, min=1, soft_max=1024,
                         description="Cycles samples per captured view")
    seed: IntProperty(name="Seed", default=0, min=0, description="Random seed")
    eval_views: IntProperty(name="Eval Views", default=16, min=0, soft_max=200,
                            description="Held-out views rendered to evaluate the result")


classes = (
    AUTO3R_PG_settings,
    *operators_io.CLASSES,
    *panels_main.CLASSES,
)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)
    bpy.types.Scene.auto3r = PointerProperty(type=AUTO3R_PG_settings)


def unregister():
    del bpy.types.Scene.auto3r
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
