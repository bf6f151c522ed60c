"""Registration of every Blender class of the extension, in one ordered tuple.

``register()`` registers ``classes`` in order and adds ``Scene.auto3r``; ``unregister()`` undoes
both in reverse (cancelling a running scan first). Errors propagate: a half-registered add-on
must be visible, not silent.
"""
import bpy
from bpy.app.handlers import persistent
from bpy.props import (BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty,
                       StringProperty)

from ..operators import io as operators_io
from ..operators import scan as operators_scan
from ..panels import main as panels_main

LAYOUTS = [("SPHERE", "Sphere", "Candidates all around the object (a Fibonacci sphere)"),
           ("HEMISPHERE", "Upper Hemisphere", "Candidates above the object only (objects on a table)")]
# Robot-reachable candidates arrive with the robot arm (see README).

QUALITY = [("PREVIEW", "Preview", "64 px, 1000 iterations, 8 samples: a quick look (~20 s on 2 cores)"),
           ("STANDARD", "Standard", "128 px, 3000 iterations, 16 samples (~1.5 min on 2 cores)"),
           ("HIGH", "High", "256 px, 10000 iterations, 64 samples (a GPU or patience)"),
           ("CUSTOM", "Custom", "Set resolution, iterations and samples yourself")]

# Stable numbers: the .blend stores the number. A method whose policy is not registered falls
# back to Coverage with a note (see jobs.resolve_policy).
METHODS = [("AUTO3R", "Auto3R", "The data-driven Auto3R next-best-view policy", 0),
           ("FISHERRF", "FisherRF", "Fisher information of the current reconstruction", 1),
           ("RANDOM", "Random", "A random candidate each step (baseline)", 2),
           ("COVERAGE", "Coverage", "The candidate farthest from the captured views (heuristic)", 3)]


def _default_method() -> str:
    import importlib.util
    try:
        found = importlib.util.find_spec(__package__.rsplit(".", 1)[0] + ".core.policies.auto3r")
    except (ImportError, ValueError):
        found = None
    return "AUTO3R" if found is not None else "COVERAGE"


def _is_mesh(self, obj):
    return obj.type == 'MESH'


class AUTO3R_PG_settings(bpy.types.PropertyGroup):
    """Scan settings stored on the scene (``scene.auto3r``)."""

    target: PointerProperty(name="Target", type=bpy.types.Object, poll=_is_mesh,
                            description="Mesh object to scan (empty: the active object)")
    layout: EnumProperty(name="Layout", items=LAYOUTS, default="SPHERE",
                         description="Where the candidate cameras are placed")
    candidates: IntProperty(name="Candidates", default=64, min=1, soft_max=512,
                            description="Number of candidate cameras the policy chooses from")
    auto_radius: BoolProperty(name="Auto Radius", default=True,
                              description="Fit the candidate radius to the object's bounds and the lens")
    radius: FloatProperty(name="Radius", default=0.0, min=0.0, soft_max=100.0, unit='LENGTH',
                          description="Distance of the candidate cameras from the object's centre")
    output_dir: StringProperty(name="Output Folder", subtype='DIR_PATH', default="//auto3r_scan",
                               description="Folder for captured views, Gaussian assets and reports")
    views: IntProperty(name="View Budget", default=20, min=1, soft_max=200,
                       description="Number of views to capture")
    quality: EnumProperty(name="Quality", items=QUALITY, default="STANDARD",
                          description="Resolution, iterations and render samples")
    method: EnumProperty(name="Method", items=METHODS, default=_default_method(),
                         description="Next-best-view policy")
    resolution: IntProperty(name="Resolution", default=128, min=16, soft_max=1024,
                            description="Width and height of each captured view in pixels (Custom quality)")
    iterations: IntProperty(name="Iterations", default=3000, min=1, soft_max=30000,
                            description="Gaussian Splatting training iterations (Custom quality)")
    samples: IntProperty(name="Samples", default=16, min=1, soft_max=1024,
                         description="Cycles samples per captured view (Custom quality)")
    seed: IntProperty(name="Seed", default=0, min=0, description="Random seed")
    eval_views: IntProperty(name="Held-out Views", default=16, min=0, soft_max=200,
                            description="Extra views, never trained on, to measure the result (0: none)")
    live_every: IntProperty(name="Live Update", default=300, min=1, soft_max=5000,
                            description="Update the viewport Gaussians every this many iterations")
    # written by the scan (read-only in the UI)
    status: StringProperty(name="Status", default="", options={'SKIP_SAVE'})
    progress: FloatProperty(name="Progress", default=0.0, min=0.0, max=1.0, subtype='FACTOR',
                            options={'SKIP_SAVE'})
    gaussians_object: StringProperty(name="Gaussians", default="",
                                     description="The Gaussian object of the last scan")


classes = (
    AUTO3R_PG_settings,
    *operators_io.CLASSES,
    *operators_scan.CLASSES,
    *panels_main.CLASSES,
)


@persistent
def _cancel_on_load(*_args):
    """Opening another file invalidates every datablock the scan uses: stop it first."""
    from . import jobs
    jobs.cancel_all()
    jobs.forget()


@persistent
def _rebind_on_undo(*_args):
    """Undo/redo during a scan re-creates the datablocks the capture scene uses."""
    from . import jobs
    jobs.on_undo()


_HANDLERS = (("load_pre", _cancel_on_load), ("undo_post", _rebind_on_undo), ("redo_post", _rebind_on_undo))


def register():
    for cls in classes:
        bpy.utils.register_class(cls)
    bpy.types.Scene.auto3r = PointerProperty(type=AUTO3R_PG_settings)
    for name, fn in _HANDLERS:
        getattr(bpy.app.handlers, name).append(fn)


def unregister():
    from . import jobs
    jobs.cancel_all()
    jobs.forget()
    for name, fn in _HANDLERS:
        if fn in getattr(bpy.app.handlers, name):
            getattr(bpy.app.handlers, name).remove(fn)
    del bpy.types.Scene.auto3r
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
