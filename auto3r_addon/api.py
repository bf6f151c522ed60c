"""The headless Python API (bpy + core): ``scan(ScanOptions(...))``.

Used by the ``auto3r`` CLI, by ``blender --background --python script.py`` and by the
operators. Runs synchronously on the calling (main) thread.
"""
from __future__ import annotations

import contextlib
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
from ..core.active import ActiveConfig, ActiveScan
from ..core.pipeline import reconstruct, write_outputs
from ..core.policies import available_policies, get_policy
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
    policy: str = "auto3r"            # next-best-view policy (see core/policies), or "fixed"
    #                                   (well-spread views, no selection)
    uq_weights: str = ""              # Auto3R uncertainty-model weights ("" = the shipped ones)
    candidates: int = 64              # candidate pool (paper: 256)
    initial_views: int = 4            # camera 0 + farthest-point sampling
    layout: str = "sphere"            # "sphere" or "hemisphere" (objects on a table)

    def validate(self):
        checks = [(self.views >= 1, "--views must be at least 1"),
                  (self.eval_views >= 1, "--eval-views must be at least 1"),
                  (self.resolution >= 16, "--resolution must be at least 16 px"),
                  (self.iterations >= 1, "--iterations must be at least 1"),
                  (self.samples >= 1, "--samples must be at least 1"),
                  (self.distance >= 0 and math.isfinite(self.distance), "--distance must be >= 0"),
                  (self.init_points >= 1, "--init-points must be at least 1"),
                  (self.layout in ("sphere", "hemisphere"), "--layout must be sphere or hemisphere"),
                  (self.policy == "fixed" or self.policy in available_policies(),
                   f"--policy must be fixed or one of {', '.join(available_policies())}"),
                  (self.policy == "fixed" or 1 <= self.initial_views <= self.views,
                   "--initial-views must be between 1 and --views"),
                  (self.policy == "fixed" or self.candidates >= self.views,
                   "--candidates must be at least --views")]
        for ok, msg in checks:
            if not ok:
                raise ValueError(msg)


def load_target(spec: str) -> "bpy.types.Object":
    """The scan target in the current scene: the built-in default or an imported mesh file."""
    if spec.lower() == DEFAULT_OBJECT:
        return S.build_default_object()
    return S.import_mesh(spec)


def _log_progress(info: dict):
    if info.get("stage") == "select":
        print(f"[auto3r] selected candidate {info['selected']} at iteration {info['iteration']} "
              f"({info['views'] + 1} views; {info['selection_ms']:.0f} ms"
              + (f"; held-out PSNR {info['psnr_mean']:.2f}" if info.get("psnr_mean") is not None else "") + ")",
              flush=True)
    elif info.get("stage") == "train":
        print(f"[auto3r] train {info['step']}/{info['iterations']}  loss {info['loss']:.4f}  "
              f"gaussians {info['gaussians']}  {info['seconds']:.1f}s", flush=True)
    else:
        print(f"[auto3r] {info.get('message', info)}", flush=True)


@dataclass
class Target:
    """The scan target in Blender, its camera pools and a capturer (main thread only)."""
    capturer: BlenderCapturer
    object_name: str
    center: np.ndarray
    radius: float
    box_min: np.ndarray
    box_max: np.ndarray
    distance: float
    candidates: list          # core Camera per candidate (the fixed views for policy "fixed")
    eval_cameras: list        # held-out cameras, never offered for selection

    def capture(self, i: int):
        return self.capturer.capture(self.candidates[i], f"cand_{i:03d}")

    def capture_eval(self) -> list:
        return [self.capturer.capture(c, f"eval_{i:03d}") for i, c in enumerate(self.eval_cameras)]


@contextlib.contextmanager
def open_target(opts: ScanOptions, say: Callable[[str], None] = lambda m: None):
    """Reset the scene, load the target, set up the capturer and the camera pools."""
    S.reset_scene()
    obj = load_target(opts.object)
    verts = S.evaluated_world_vertices(obj)
    center, radius = S.object_bounds(obj)
    pad = 0.02 * radius
    settings = RenderSettings(resolution=opts.resolution, samples=opts.samples, hdri=opts.hdri,
                              seed=opts.seed)
    with BlenderCapturer(bpy.context.scene, settings) as cap:
        fov_deg = math.degrees(cap.camera(np.eye(4)).fov_x)
        dist = opts.distance or VP.fit_distance(radius, fov_deg)
        n = opts.views if opts.policy == "fixed" else opts.candidates
        cams = [cap.camera(look_at(center + dist * d, center)) for d in VP.candidate_directions(n, opts.layout)]
        evals = [cap.camera(look_at(center + dist * d, center))
                 for d in VP.test_directions(opts.eval_views, opts.layout)]
        for c in cams + evals:
            check_camera_outside(c, center, radius)
        say(f"object {obj.name!r}: radius {radius:.3f}, camera distance {dist:.3f}; {n} "
            f"{'views' if opts.policy == 'fixed' else 'candidates'}, {opts.eval_views} held-out views, "
            f"{opts.resolution}px")
        yield Target(cap, obj.name, center, radius, verts.min(0) - pad, verts.max(0) + pad, dist, cams, evals)


def _check_sees(view):
    if view.alpha.max() < 0.5:
        raise ValueError(f"view {view.name} does not see the object; check the object and --distance")
    return view


@dataclass
class Captured:
    """Everything a fixed-view reconstruction needs from Blender."""
    train: list
    evals: list
    box_min: np.ndarray
    box_max: np.ndarray
    center: np.ndarray
    radius: float
    distance: float
    seconds: float


def capture_views(opts: ScanOptions, say: Callable[[str], None] = lambda m: None) -> Captured:
    """Render every view of the pool (fixed views) and the held-out views."""
    t0 = time.perf_counter()
    with open_target(opts, say) as t:
        train = [_check_sees(t.capture(i)) for i in range(len(t.candidates))]
        evals = t.capture_eval()
    return Captured(train, evals, t.box_min, t.box_max, t.center, t.radius, t.distance, time.perf_counter() - t0)


def make_policy(opts: ScanOptions):
    kw = {"weights": opts.uq_weights} if opts.policy.startswith("auto3r") and opts.uq_weights else {}
    return get_policy(opts.policy, **kw)


def train_config(opts: ScanOptions) -> TrainConfig:
    return TrainConfig(iterations=opts.iterations, seed=opts.seed, init_points=opts.init_points)


def active_config(opts: ScanOptions) -> ActiveConfig:
    return ActiveConfig(candidates=opts.candidates, test_views=opts.eval_views, initial_views=opts.initial_views,
                        final_views=opts.views, layout=opts.layout)


def scan(opts: ScanOptions, progress: Callable[[dict], None] | None = _log_progress,
         should_stop: Callable[[], bool] | None = None) -> dict:
    """Headless scan of one object; returns the metrics dict.

    policy "fixed": train on ``views`` well-spread views. Otherwise an active scan: start from
    ``initial_views``, add views chosen by the policy from ``candidates`` until ``views``.
    Writes OUT/asset.ply, asset.splat, captures/, metrics.json, compare.png, checkpoint.pt.
    Raises ValueError / OutputError with a one-line message for bad input.
    """
    opts.validate()
    out = ensure_writable_dir(opts.out)  # fail before any expensive work
    policy = None if opts.policy == "fixed" else make_policy(opts)  # bad weights fail here too
    say = (lambda m: progress({"stage": "info", "message": m})) if progress else (lambda m: None)
    t0 = time.perf_counter()
    extra = {"object": opts.object, "options": asdict(opts)}
    with open_target(opts, say) as t:
        evals = t.capture_eval()
        if opts.policy == "fixed":
            train = [_check_sees(t.capture(i)) for i in range(len(t.candidates))]
            result = reconstruct(train, evals, train_config(opts), t.box_min, t.box_max,
                                 extent=1.1 * t.distance, progress=progress, should_stop=should_stop,
                                 checkpoint=Path(out) / "checkpoint.pt")
        else:
            loop = ActiveScan(active_config(opts), train_config(opts), t.candidates,
                              lambda i: _check_sees(t.capture(i)), policy, t.box_min,
                              t.box_max, 1.1 * t.distance, t.center, evals, progress, should_stop)
            active = loop.run()
            result = active.reconstruction
            train = result.trainer.views
            result.trainer.save_checkpoint(Path(out) / "checkpoint.pt")
            extra.update(steps=active.steps, captured=active.captured, cancelled=active.cancelled)
        extra.update(camera_distance=t.distance, object_radius=t.radius)
    extra["total_seconds"] = time.perf_counter() - t0
    metrics = write_outputs(out, result, train, evals, extra=extra)
    say(f"PSNR {metrics['psnr_mean']:.2f} dB (worst 5% {metrics['psnr_worst5']:.2f}), SSIM "
        f"{metrics['ssim_mean']:.4f}; {metrics['gaussians']} Gaussians; wrote {out}")
    return metrics
