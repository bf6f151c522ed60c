"""The headless Python API (bpy + core): gather the target, then the core scan.

    from auto3r.auto3r_addon import api
    from auto3r.core.scan import ScanConfig
    metrics = api.scan(ScanConfig(views=20), out="/tmp/scan", object="suzanne")

Used by the ``auto3r`` CLI, by ``blender --background --python script.py`` and by the
benchmarks. Runs synchronously on the calling (main) thread.
"""
from __future__ import annotations

import contextlib
import time
from typing import Callable

from ..core.fileio import ensure_writable_dir
from ..core.scan import Pool, ScanConfig, ScanFailed, ScanSetup, make_policy, run_scan, view_name, write_outputs
from ..core.scan.config import DEFAULT_OBJECT
from . import scene as S
from .capture import CaptureStage, render_settings


def load_target(spec: str):
    """The scan target in the current scene: the built-in default or an imported mesh file."""
    if spec is None or not isinstance(spec, str) or not spec:
        raise ValueError(f"object must be 'suzanne' or a mesh file path, not {spec!r}")
    if spec.lower() == DEFAULT_OBJECT:
        return S.build_default_object()
    return S.import_mesh(spec)


def log_progress(info: dict) -> None:
    """The CLI's progress lines."""
    stage = info.get("stage")
    if stage == "select":
        psnr = f"; held-out PSNR {info['psnr_mean']:.2f}" if info.get("psnr_mean") is not None else ""
        print(f"[auto3r] selected candidate {info['selected']} at iteration {info['iteration']} "
              f"({info['views'] + 1} views; {info['selection_ms']:.0f} ms{psnr})", flush=True)
    elif stage == "train":
        print(f"[auto3r] train {info['step']}/{info['iterations']}  loss {info['loss']:.4f}  "
              f"gaussians {info['gaussians']}  {info['seconds']:.1f}s", flush=True)
    else:
        print(f"[auto3r] {info.get('message', info)}", flush=True)


@contextlib.contextmanager
def open_target(config: ScanConfig, object: str = DEFAULT_OBJECT, say: Callable[[str], None] = lambda m: None):
    """Reset the scene, load the target; yields (ScanSetup, capture) with ``capture(pool, i)``
    rendering in a private capture scene (as the panel does)."""
    config = config.validate().resolved()
    S.reset_scene()
    obj = load_target(object)
    with CaptureStage(obj, render_settings(config)) as stage:
        setup = ScanSetup.around(config, S.object_geometry(obj), stage.camera)

        def capture(pool: Pool, i: int):
            cams = setup.candidates if pool is Pool.CANDIDATE else setup.test_cameras
            return stage.capture(cams[i], view_name(pool, i))

        say(f"object {obj.name!r}: radius {setup.radius:.3f}, camera distance {setup.distance:.3f}; "
            f"{len(setup.candidates)} {'candidates' if config.mode.value == 'active' else 'views'}, "
            f"{config.eval_views} held-out views, {config.resolution}px")
        yield setup, capture


def scan(config: ScanConfig, out: str, object: str = DEFAULT_OBJECT,
         progress: Callable[[dict], None] | None = log_progress,
         should_stop: Callable[[], bool] | None = None) -> dict:
    """Scan ``object`` ("suzanne" or a mesh file) with ``config`` into ``out``; returns the
    metrics (metrics.json). Raises ConfigError / ValueError / OutputError with a one-line
    message for bad input, before any rendering; ScanFailed after writing partial outputs."""
    if not isinstance(out, (str, bytes)) and not hasattr(out, "__fspath__"):
        raise ValueError(f"out must be a folder path, not {out!r}")
    config = config.validate().resolved()
    out = ensure_writable_dir(out)           # fail before any expensive work
    policy = make_policy(config)             # bad weights fail here too
    say = (lambda m: progress({"stage": "info", "message": m})) if progress else (lambda m: None)
    t0 = time.perf_counter()
    with open_target(config, object, say) as (setup, capture):
        result = run_scan(config, setup, capture, progress, should_stop, policy=policy,
                          checkpoint=out / "checkpoint.pt")
    if result.error and result.trainer is None:
        raise ScanFailed(result.error)
    metrics = write_outputs(result, out, {"object": object, "total_seconds": time.perf_counter() - t0})
    if result.error:
        raise ScanFailed(f"{result.error} (partial outputs in {out})")
    say(f"PSNR {metrics['psnr_mean']:.2f} dB (worst 5% {metrics['psnr_worst5']:.2f}), SSIM "
        f"{metrics['ssim_mean']:.4f}; {metrics['gaussians']} Gaussians; wrote {out}"
        if "psnr_mean" in metrics else f"{metrics['gaussians']} Gaussians; wrote {out}")
    return metrics
