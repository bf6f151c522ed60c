"""The panel's settings (``scene.auto3r``) and their one conversion to a core ScanConfig.

Defaults come from :class:`~..core.scan.config.ScanConfig` and its quality presets, so the
panel, the CLI and the Python API start from the same scan. ``SETTING_LABELS`` names each
ScanConfig field as the panel shows it, for error messages.
"""
from __future__ import annotations

import math
import os
import tempfile

import bpy
import numpy as np
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty, StringProperty

from ..core.scan.config import AUTO_VALIDATION_VIEWS, QUALITY_PRESETS, ConfigError, Layout, Quality, ScanConfig

DEFAULTS = ScanConfig()
STANDARD = QUALITY_PRESETS[Quality.STANDARD]

LAYOUTS = [("SPHERE", "Sphere", "Candidates all around the object (a Fibonacci sphere)"),
           ("HEMISPHERE", "Upper Hemisphere", "Candidates above the object only (objects on a table)"),
           ("ROBOT", "Robot Arm (Piper)", "Camera poses an AgileX Piper arm's wrist camera reaches")]


def _preset_item(q: Quality, label: str, note: str, number: int):
    p = QUALITY_PRESETS[q]
    return (q.name, label, f"{p.resolution} px, {p.iterations} iterations, {p.samples} samples{note}", number)


# stable numbers (the .blend stores the number): Artist and Hero came after Custom
QUALITY = [_preset_item(Quality.PREVIEW, "Preview", ": a quick look (~20 s on 2 cores)", 0),
           _preset_item(Quality.STANDARD, "Standard", " (~1.5 min on 2 cores)", 1),
           _preset_item(Quality.HIGH, "High", " (a GPU or patience)", 2),
           _preset_item(Quality.ARTIST, "Artist", ", coarse-to-fine, MCMC, anti-aliased, denoised (~8 min on 2 cores)", 4),
           _preset_item(Quality.HERO, "Hero", ", the artist recipe at 1024 px for close-ups (~35 min on 2 cores)", 5),
           ("CUSTOM", "Custom", "Set resolution, iterations and samples yourself", 3)]

# The five shipped policies (core/scan/policies/registry.py SHIPPED). Stable numbers: the .blend
# stores the number.
METHODS = [("AUTO3R", "Auto3R", "The data-driven Auto3R next-best-view policy, checked against the captured "
                                "images (auto3r, the default)", 0),
           ("AUTO3R_PAPER", "Auto3R (paper)", "The paper's Auto3R score alone, with view spacing (auto3r-paper)", 4),
           ("COVERAGE", "Coverage", "The candidate farthest from the captured views (heuristic)", 3),
           ("FISHERRF", "FisherRF", "Fisher information of the current reconstruction", 1),
           ("RANDOM", "Random", "A random candidate each step (baseline)", 2)]
SELECTIONS = [("AUTO", "Automatic", "Well-spread views (on the robot, visited in the quickest order): as good as "
                                    "chosen ones in less time, measured; the Method chooses them with a stop "
                                    "target, travel, a robot budget or path frames, or when another Method is "
                                    "picked", 0),
              ("ACTIVE", "Chosen by Method", "The Method chooses the views, four at a time, on a provisional "
               "reconstruction, then a fresh one trains on them all (one at a time while it trains on the "
               "robot or with a stop target)", 1),
              ("FIXED", "Well Spread", "The views spread evenly over the layout, no selection", 2)]
CALIBRATION_SOURCES = [("REALSENSE", "RealSense", "The real Piper arm on the CAN Port and its D435 wrist camera", 0),
                       ("TWIN", "Digital Twin", "The simulated arm and D435 drawing the board (no hardware)", 1)]
METHOD_POLICIES = {"AUTO3R": "auto3r", "AUTO3R_PAPER": "auto3r-paper", "COVERAGE": "coverage",
                   "FISHERRF": "fisherrf", "RANDOM": "random"}

# ScanConfig field -> the panel's name for it (ConfigError.render)
SETTING_LABELS = {"views": "View Budget", "candidates": "Candidates", "layout": "Layout", "distance": "Radius",
                  "eval_views": "Held-out Views", "validation_views": "Validation Views",
                  "resolution": "Resolution", "iterations": "Iterations",
                  "samples": "Samples", "seed": "Seed", "policy": "Method", "initial_views": "initial views", "first_view": "first view",
                  "quality": "Quality", "robot_distance": "Arm Distance", "robot_height": "Height Above Table",
                  "robot_mount": "Camera Mount", "robot_roll": "Roll Limit", "robot_speed": "Arm Speed",
                  "travel": "Travel Weight", "robot_budget": "Robot Budget", "path_frames": "Path Frames",
                  "path_candidates": "Path Candidates", "stop_at": "Stop at PSNR", "stop_gain": "Stop Below Gain",
                  "estimate": "quality estimate", "mode": "Views", "calibration": "Calibration File"}


# the panel's default method is the ScanConfig default policy (the CLI's and the API's)
DEFAULT_METHOD = next(m for m, p in METHOD_POLICIES.items() if p == DEFAULTS.policy)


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
    stop_at: FloatProperty(name="Stop at PSNR", default=DEFAULTS.stop_at, min=0.0, max=100.0, soft_max=40.0,
                           description="Add no more views once the predicted held-out PSNR reaches this many dB "
                                       "(0: use the whole view budget)")
    stop_gain: FloatProperty(name="Stop Below Gain", default=DEFAULTS.stop_gain, min=0.0, max=100.0, soft_max=2.0,
                             precision=2, description="Add no more views once the last two views each added less "
                                                      "than this many dB of predicted PSNR and half the View Budget "
                                                      "is taken (0: never)")
    quality: EnumProperty(name="Quality", items=QUALITY, default=DEFAULTS.quality.name,
                          description="Resolution, iterations and render samples")
    selection: EnumProperty(name="Views", items=SELECTIONS, default='AUTO',
                            description="How the views are picked")
    method: EnumProperty(name="Method", items=METHODS, default=DEFAULT_METHOD,
                         description="Next-best-view policy (views chosen by Method)")
    resolution: IntProperty(name="Resolution", default=STANDARD.resolution, min=16, soft_max=1024,
                            description="Width and height of each captured view in pixels (Custom quality)")
    iterations: IntProperty(name="Iterations", default=STANDARD.iterations, min=1, soft_max=30000,
                            description="Gaussian Splatting training iterations (Custom quality)")
    samples: IntProperty(name="Samples", default=STANDARD.samples, min=1, soft_max=1024,
                         description="Cycles samples per captured view (Custom quality)")
    seed: IntProperty(name="Seed", default=DEFAULTS.seed, min=0, description="Random seed")
    eval_views: IntProperty(name="Held-out Views", default=DEFAULTS.eval_views, min=0, soft_max=200,
                            description="Extra views, never trained on, to measure the result (0: none)")
    validation_views: IntProperty(name="Validation Views", default=AUTO_VALIDATION_VIEWS, min=0, soft_max=64,
                                  description="Views the scan renders for its own quality estimate and Stop at PSNR, "
                                              "never trained on or offered (0: the uncertainty model predicts the "
                                              "quality, roughly)")
    # the robot arm (Layout: Robot Arm; scene units are metres)
    robot_distance: FloatProperty(name="Arm Distance", default=DEFAULTS.robot_distance, min=0.0, soft_max=0.6,
                                  unit='LENGTH', precision=3,
                                  description="Horizontal distance from the arm's base axis to the object's centre")
    robot_height: FloatProperty(name="Height Above Table", default=DEFAULTS.robot_height, soft_min=0.0,
                                soft_max=0.4, unit='LENGTH', precision=3,
                                description="Height of the object's lowest point above the table the arm stands on")
    robot_mount: StringProperty(name="Camera Mount", default=DEFAULTS.robot_mount,
                                description="The wrist camera on the flange: 'x y z roll pitch yaw' (mm, degrees; "
                                            "the optical axis along the flange's z at 0 0 0)")
    robot_roll: FloatProperty(name="Roll Limit", default=math.radians(DEFAULTS.robot_roll), min=0.0, max=math.pi,
                              subtype='ANGLE',
                              description="How far the camera may roll about its optical axis from upright "
                                          "(180°: free, 0°: always upright)")
    robot_speed: FloatProperty(name="Arm Speed", default=DEFAULTS.robot_speed, min=0.0, max=1.0, subtype='FACTOR',
                               description="Fraction of the arm's velocity and acceleration limits a move uses")
    travel: FloatProperty(name="Travel Weight", default=DEFAULTS.travel, min=0.0, soft_max=30.0,
                          subtype='TIME_ABSOLUTE',
                          description="Travel-aware selection: a view this many robot seconds away counts half "
                                      "its score (0: the plain argmax)")
    robot_budget: FloatProperty(name="Robot Budget", default=DEFAULTS.robot_budget, min=0.0, soft_max=600.0,
                                subtype='TIME_ABSOLUTE',
                                description="Add no view whose move would end past this many robot seconds "
                                            "(0: no budget, the View Budget counts)")
    path_frames: IntProperty(name="Path Frames", default=DEFAULTS.path_frames, min=0, max=16,
                             description="Path mode: score whole paths to the nearest candidates from frames "
                                         "rendered along them, then capture this many frames along the best, "
                                         "the last at the view (0: one view per move)")
    path_candidates: IntProperty(name="Path Candidates", default=DEFAULTS.path_candidates, min=0, soft_max=64,
                                 description="Path mode: candidate paths scored at each move, the nearest in "
                                             "move time (0: a path to every reachable candidate)")
    robot_links: StringProperty(name="Links Folder", subtype='DIR_PATH', default="",
                                description="Optional: the folder of piper_description's link meshes (base_link, "
                                            "link1..link6 .STL/.obj) to draw the arm with (empty: capsules)")
    robot_report: StringProperty(name="Robot Pool", default="",
                                 description="The arm's reachable pool at the last Place Candidates")
    # the wrist camera's hand-eye calibration (Calibrate Camera; auto3r calibrate)
    calibration_file: StringProperty(name="Calibration File", subtype='FILE_PATH', default="//camera_calibration.json",
                                     description="The camera calibration file Calibrate Camera writes (the mount "
                                                 "and the board's place) and a robot scan reads (Use Calibration)")
    calibration_source: EnumProperty(name="Source", items=CALIBRATION_SOURCES, default='REALSENSE',
                                     description="The arm and camera Calibrate Camera drives")
    board_at: StringProperty(name="Board At", default="0.3 0 0",
                             description="Roughly where the board's centre lies in the arm's base frame: 'X Y YAW' "
                                         "(m, m, degrees); it plans the views, the fit finds the board's true place")
    calibration_views: IntProperty(name="Views", default=20, min=1, max=99, soft_min=15, soft_max=30,
                                   description="Views of the board the arm moves the camera through (15 to 30)")
    can_port: StringProperty(name="CAN Port", default=DEFAULTS.can_port,
                             description="RealSense: the CAN port of the real arm (e.g. can0)")
    use_calibration: BoolProperty(name="Use Calibration", default=False,
                                  description="A robot scan takes the camera mount and the object's place from "
                                              "the Calibration File instead of Camera Mount, Arm Distance and "
                                              "Height Above Table")
    calibration_report: StringProperty(name="Calibration", default="", options={'SKIP_SAVE'},
                                       description="Calibrate Camera's progress and its last result")
    live_every: IntProperty(name="Live Update", default=300, min=1, soft_max=5000,
                            description="Update the viewport Gaussians every this many iterations")
    # written by the scan (read-only in the UI)
    status: StringProperty(name="Status", default="", options={'SKIP_SAVE'})
    progress: FloatProperty(name="Progress", default=0.0, min=0.0, max=1.0, subtype='FACTOR',
                            options={'SKIP_SAVE'})
    gaussians_object: StringProperty(name="Gaussians", default="",
                                     description="The Gaussian object of the last scan")


CLASSES = (AUTO3R_PG_settings,)


def output_dir(path: str) -> str:
    """Absolute output folder; '//' paths in an unsaved file go to the temporary folder."""
    if path.startswith("//") and not bpy.data.filepath:
        return os.path.join(tempfile.gettempdir(), path[2:] or "auto3r_scan")
    return os.path.abspath(bpy.path.abspath(path))


def links_folder(s) -> str | None:
    """The Links Folder as an absolute path, or None when it is empty (procedural links)."""
    path = s.robot_links.strip()
    return os.path.abspath(bpy.path.abspath(path)) if path else None


def _decimal(x: float) -> float:
    """A float property's value as typed: the shortest decimal that is the same float32 (0.3 stays 0.3,
    not 0.30000001), so the panel's scan is the API's for the same settings."""
    return float(str(np.float32(x)))


def robot_settings(s) -> dict:
    """The ScanConfig fields of the Robot Arm box (the defaults unless the layout is Robot Arm, so
    hidden robot settings never refuse a sphere scan)."""
    if s.layout != 'ROBOT':
        return {}
    # the roll is stored in radians (float32): back to whole-ish degrees, 180 stays 180
    roll = min(180.0, round(math.degrees(s.robot_roll), 4))
    return {"robot_distance": _decimal(s.robot_distance), "robot_height": _decimal(s.robot_height),
            "robot_mount": s.robot_mount, "robot_roll": roll, "robot_speed": _decimal(s.robot_speed),
            "travel": _decimal(s.travel), "robot_budget": _decimal(s.robot_budget), "path_frames": s.path_frames,
            "path_candidates": s.path_candidates, "calibration": calibration_setting(s)}


def calibration_setting(s) -> str:
    """ScanConfig.calibration: the Calibration File as an absolute path with Use Calibration on, else ''."""
    if not s.use_calibration:
        return ""
    if not s.calibration_file.strip():
        raise ConfigError("Use Calibration needs a Calibration File: choose the file Calibrate Camera wrote, or "
                          "untick Use Calibration", ())
    return output_dir(s.calibration_file.strip())


def config_from_settings(s) -> tuple[ScanConfig, str]:
    """(ScanConfig, output folder) from ``scene.auto3r``. Raises ConfigError with the message in
    the panel's words."""
    policy = METHOD_POLICIES[s.method]
    custom = s.quality == 'CUSTOM'
    config = ScanConfig(views=s.views, candidates=s.candidates, layout=Layout[s.layout],
                        distance=0.0 if s.auto_radius else s.radius, eval_views=s.eval_views,
                        validation_views=s.validation_views, seed=s.seed,
                        policy=policy, mode=s.selection.lower(), quality=Quality.STANDARD if custom else Quality[s.quality],
                        resolution=s.resolution if custom else None, iterations=s.iterations if custom else None,
                        samples=s.samples if custom else None, stop_at=_decimal(s.stop_at),
                        stop_gain=_decimal(s.stop_gain), **robot_settings(s))
    try:
        config.validate()
    except ConfigError as e:
        raise ConfigError(e.render(SETTING_LABELS), ()) from None
    return config, output_dir(s.output_dir)
