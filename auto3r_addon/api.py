"""The headless Python API (bpy + core): ``scan(ScanOptions(...))``.

Used by the ``auto3r`` CLI, by ``blender --background --python script.py`` and by the
operators. Runs synchronously on the calling (main) thread.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
import math
from pathlib import Path
import time
from typing import Callable

import bpy
import numpy as np

from ..core import viewpoints as VP
from ..core.cameras import look_at
from ..core.fileio import ensure_writable_dir
from ..core.pipeline import reconstruct, write_outputs
from ..core.train import TrainConfig
from . import scene as S
from .capture import BlenderCapturer, RenderSettings, check_camera_outside

DEFAULT_OBJECT = "suzanne"


@dataclass
class ScanOptions:
    out: str
    object: str = DEFAULT_OBJECT      # "suzanne" (built-in textured default) or a mesh path
    views: int = 20                   # training views (fixed Fibonacci sphere for now)
    eval_views: int = 16              # held-out views, never trained on
    resolution: int = 128             # square images, px
    iterations: int = 3000
    samples: int = 32                 # Cycles samples per pixel
    seed: int = 0
    hdri: str = "courtyard"
    distance: float = 0.0             # camera distance from the object centre; 0 = fit the view
    init_points: int = 5000

    def validate(self):
        checks = [(self.views >= 1, "--views must be at least 1"),
                  (self.eval_views >= 1, "--eval-views must be at least 1"),
                  (self.resolution >= 16, "--resolution must be at least 16 px"),
                  (self.iterations >= 1, "--iterations must be at least 1"),
                  (self.samples >= 1, "--samples must be at least 1"),
                  (self.distance >= 0 and math.isfinite(self.distance), "--distance must be >= 0"),
                  (self.init_points >= 1, "--init-points must be at least 1")]
        for ok, msg in checks:
            if not ok:
                raise ValueError(msg)


def load_target(spec: str) -> "bpy.types.Object":
    """The scan target in the current scene: the built-in default or an imported mesh file."""
    if spec.lower() == DEFAULT_OBJECT:
        return S.build_default_object()
    return S.import_mesh(spec)


def _log_progress(info: dict):
    if info.get("stage") == "train":
        print(f"[auto3r] train {info['step']}/{info['iterations']}  loss {info['loss']:.4f}  "
              f"gaussians {info['gaussians']}  {info['seconds']:.1f}s", flush=True)
    else:
        print(f"[auto3r] {info.get('message', info)}", flush=True)


@dataclass
class Captured:
    """Everything the reconstruction needs from Blender."""
    train: list
    evals: list
    box_min: np.ndarray
    box_max: np.ndarray
    center: np.ndarray
    radius: float
    distance: float
    seconds: float


def capture_views(opts: ScanOptions, say: Callable[[str], None] = lambda m: None) -> Captured:
    """Reset the scene, load the target, render the training and held-out views."""
    t0 = time.perf_counter()
    S.reset_scene()
    obj = load_target(opts.object)
    verts = S.evaluated_world_vertices(obj)
    center, radius = S.object_bounds(obj)
    pad = 0.02 * radius
    box_min, box_max = verts.min(0) - pad, verts.max(0) + pad
    settings = RenderSettings(resolution=opts.resolution, samples=opts.samples, hdri=opts.hdri,
                              seed=opts.seed)
    with BlenderCapturer(bpy.context.scene, settings) as cap:
        fov_deg = math.degrees(cap.camera(np.eye(4)).fov_x)
        dist = opts.distance or VP.fit_distance(radius, fov_deg)
        dirs_train = VP.fibonacci_directions(opts.views)
        dirs_eval = VP.fibonacci_directions(opts.eval_views, offset=0.25, rotation=1.0)
        cams_train = [cap.camera(look_at(center + dist * d, center)) for d in dirs_train]
        cams_eval = [cap.camera(look_at(center + dist * d, center)) for d in dirs_eval]
        for c in cams_train + cams_eval:
            check_camera_outside(c, center, radius)
        say(f"object {obj.name!r}: radius {radius:.3f}, camera distance {dist:.3f}; capturing "
            f"{opts.views} training + {opts.eval_views} held-out views at {opts.resolution}px")
        train = [cap.capture(c, f"train_{i:03d}") for i, c in enumerate(cams_train)]
        evals = [cap.capture(c, f"eval_{i:03d}") for i, c in enumerate(cams_eval)]
    for v in train:
        if v.alpha.max() < 0.5:
            raise ValueError(f"view {v.name} does not see the object; check the object and --distance")
    return Captured(train, evals, box_min, box_max, center, radius, dist, time.perf_counter() - t0)


def train_config(opts: ScanOptions) -> TrainConfig:
    return TrainConfig(iterations=opts.iterations, seed=opts.seed, init_points=opts.init_points)


def scan(opts: ScanOptions, progress: Callable[[dict], None] | None = _log_progress,
         should_stop: Callable[[], bool] | None = None) -> dict:
    """Headless scan of one object from fixed well-spread views; returns the metrics dict.

    Writes OUT/asset.ply, asset.splat, captures/, metrics.json, compare.png, checkpoint.pt.
    Raises ValueError / OutputError with a one-line message for bad input.
    """
    opts.validate()
    out = ensure_writable_dir(opts.out)  # fail before any expensive work
    say = (lambda m: progress({"stage": "info", "message": m})) if progress else (lambda m: None)
    t0 = time.perf_counter()
    cap = capture_views(opts, say)
    result = reconstruct(cap.train, cap.evals, train_config(opts), cap.box_min, cap.box_max,
                         extent=1.1 * cap.distance, progress=progress, should_stop=should_stop,
                         checkpoint=Path(out) / "checkpoint.pt")
    metrics = write_outputs(out, result, cap.train, cap.evals, extra={
        "object": opts.object, "options": asdict(opts), "capture_seconds": cap.seconds,
        "camera_distance": cap.distance, "object_radius": cap.radius,
        "total_seconds": time.perf_counter() - t0})
    say(f"PSNR {metrics['psnr_mean']:.2f} dB (worst 5% {metrics['psnr_worst5']:.2f}), SSIM "
        f"{metrics['ssim_mean']:.4f}; {metrics['gaussians']} Gaussians; wrote {out}")
    return metrics
