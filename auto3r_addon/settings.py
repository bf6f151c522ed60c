"""The panel's settings (``scene.auto3r``) and their one conversion to a core ScanConfig.

Defaults come from :class:`~..core.scan.config.ScanConfig` and its quality presets, so the
panel, the CLI and the Python API start from the same scan. ``SETTING_LABELS`` names each
ScanConfig field as the panel shows it, for error messages.
"""
from __future__ import annotations

import os
import tempfile

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty, StringProperty

from ..core.scan.config import QUALITY_PRESETS, ConfigError, Layout, Quality, ScanConfig

DEFAULTS = ScanConfig()
STANDARD = QUALITY_PRESETS[Quality.STANDARD]

LAYOUTS = [("SPHERE", "Sphere", "Candidates all around the object (a Fibonacci sphere)"),
           ("HEMISPHERE", "Upper Hemisphere", "Candidates above the object only (objects on a table)")]
# Robot-reachable candidates arrive with the robot arm (see README).


def _preset_item(q: Quality, label: str, note: str):
    p = QUALITY_PRESETS[q]
    return (q.name, label, f"{p.resolution} px, {p.iterations} iterations, {p.samples} samples{note}")


QUALITY = [_preset_item(Quality.PREVIEW, "Preview", ": a quick look (~20 s on 2 cores)"),
           _preset_item(Quality.STANDARD, "Standard", " (~1.5 min on 2 cores)"),
           _preset_item(Quality.HIGH, "High", " (a GPU or patience)"),
           ("CUSTOM", "Custom", "Set resolution, iterations and samples yourself")]

# Stable numbers: the .blend stores the number. A method whose policy is not registered falls
# back to Coverage with a note (see resolve_policy).
METHODS = [("AUTO3R", "Auto3R", "The data-driven Auto3R next-best-view policy", 0),
           ("FISHERRF", "FisherRF", "Fisher information of the current reconstruction", 1),
           ("RANDOM", "Random", "A random candidate each step (baseline)", 2),
           ("COVERAGE", "Coverage", "The candidate farthest from the captured views (heuristic)", 3)]
METHOD_POLICIES = {"AUTO3R": "auto3r", "FISHERRF": "fisherrf", "RANDOM": "random", "COVERAGE": "coverage"}
FALLBACK_POLICY = "coverage"

# ScanConfig field -> the panel's name for it (ConfigError.render)
SETTING_LABELS = {"views": "View Budget", "candidates": "Candidates", "layout": "Layout", "distance": "Radius",
                  "eval_views": "Held-out Views", "resolution": "Resolution", "iterations": "Iterations",
                  "samples": "Samples", "seed": "Seed", "policy": "Method", "initial_views": "initial views",
                  "quality": "Quality"}


def _default_method() -> str:
    import importlib.util
    try:
        found = importlib.util.find_spec(__package__.rsplit(".", 1)[0] + ".core.scan.policies.auto3r")
    except (ImportError, ValueError):
        found = None
    return "AUTO3R" if found is not None else "COVERAGE"


def _is_mesh(self, obj):
    return obj.type == 'MESH'


class AUTO3R_PG_settings(bpy.types.PropertyGroup):
    """Scan settings stored on the scene (``scene.auto3r``)."""

    target: PointerProperty(name="Target", type=bpy.types.Object, poll=_is_mesh,
                            description="Mesh object to scan (empty: the active object)")
    layout: EnumProperty(name="Layout", items=LAYOUTS, default=DEFAULTS.layout.name,
                         description="Where the candidate cameras are placed")
    candidates: IntProperty(name="Candidates", default=DEFAULTS.candidates, min=1, soft_max=512,
                            description="Number of candidate cameras the policy chooses from")
    auto_radius: BoolProperty(name="Auto Radius", default=True,
                              description="Fit the candidate radius to the object's bounds and the lens")
    radius: FloatProperty(name="Radius", default=DEFAULTS.distance, min=0.0, soft_max=100.0, unit='LENGTH',
                          description="Distance of the candidate cameras from the object's centre")
    output_dir: StringProperty(name="Output Folder", subtype='DIR_PATH', default="//auto3r_scan",
                               description="Folder for captured views, Gaussian assets and reports")
    overwrite: BoolProperty(name="Overwrite", default=False,
                            description="Replace a previous scan in the Output Folder (only its files; nothing "
                                        "else there is touched)")
    views: IntProperty(name="View Budget", default=DEFAULTS.views, min=1, soft_max=200,
                       description="Number of views to capture")
    quality: EnumProperty(name="Quality", items=QUALITY, default=DEFAULTS.quality.name,
                          description="Resolution, iterations and render samples")
    method: EnumProperty(name="Method", items=METHODS, default=_default_method(),
                         description="Next-best-view policy")
    resolution: IntProperty(name="Resolution", default=STANDARD.resolution, min=16, soft_max=1024,
                            description="Width and height of each captured view in pixels (Custom quality)")
    iterations: IntProperty(name="Iterations", default=STANDARD.iterations, min=1, soft_max=30000,
                            description="Gaussian Splatting training iterations (Custom quality)")
    samples: IntProperty(name="Samples", default=STANDARD.samples, min=1, soft_max=1024,
                         description="Cycles samples per captured view (Custom quality)")
    seed: IntProperty(name="Seed", default=DEFAULTS.seed, min=0, description="Random seed")
    eval_views: IntProperty(name="Held-out Views", default=DEFAULTS.eval_views, min=0, soft_max=200,
                            description="Extra views, never trained on, to measure the result (0: none)")
    live_every: IntProperty(name="Live Update", default=300, min=1, soft_max=5000,
                            description="Update the viewport Gaussians every this many iterations")
    # written by the scan (read-only in the UI)
    status: StringProperty(name="Status", default="", options={'SKIP_SAVE'})
    progress: FloatProperty(name="Progress", default=0.0, min=0.0, max=1.0, subtype='FACTOR',
                            options={'SKIP_SAVE'})
    gaussians_object: StringProperty(name="Gaussians", default="",
                                     description="The Gaussian object of the last scan")


CLASSES = (AUTO3R_PG_settings,)


def resolve_policy(method: str) -> tuple[str, str | None]:
    """(policy name, note): a UI method whose policy is not registered falls back to coverage."""
    from ..core.scan.policies import available_policies
    name = METHOD_POLICIES.get(method, method.lower())
    if name in available_policies():
        return name, None
    return FALLBACK_POLICY, (f"the {method.title()} policy is not available in this build; "
                             f"using {FALLBACK_POLICY}")


def output_dir(path: str) -> str:
    """Absolute output folder; '//' paths in an unsaved file go to the temporary folder."""
    if path.startswith("//") and not bpy.data.filepath:
        return os.path.join(tempfile.gettempdir(), path[2:] or "auto3r_scan")
    return os.path.abspath(bpy.path.abspath(path))


def config_from_settings(s) -> tuple[ScanConfig, str, str | None]:
    """(ScanConfig, output folder, note about a policy fallback or None) from ``scene.auto3r``.
    Raises ConfigError with the message in the panel's words."""
    policy, note = resolve_policy(s.method)
    custom = s.quality == 'CUSTOM'
    config = ScanConfig(views=s.views, candidates=s.candidates, layout=Layout[s.layout],
                        distance=0.0 if s.auto_radius else s.radius, eval_views=s.eval_views, seed=s.seed,
                        policy=policy, quality=Quality.STANDARD if custom else Quality[s.quality],
                        resolution=s.resolution if custom else None, iterations=s.iterations if custom else None,
                        samples=s.samples if custom else None)
    try:
        config.validate()
    except ConfigError as e:
        raise ConfigError(e.render(SETTING_LABELS), ()) from None
    return config, output_dir(s.output_dir), note
