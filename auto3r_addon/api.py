"""The headless Python API (bpy + core): gather the target, then the core scan.

    from auto3r.auto3r_addon import api
    from auto3r.core.scan import ScanConfig
    metrics = api.scan(ScanConfig(views=20), out="/tmp/scan", object="suzanne")

Used by the ``auto3r`` CLI, by ``blender --background --python script.py`` and by the
benchmarks. Runs synchronously on the calling (main) thread.
"""
from __future__ import annotations

import contextlib
import math
import os
import time
from typing import Callable

import bpy
import numpy as np

from ..core.scan import Pool, ScanConfig, ScanFailed, ScanSetup, make_policy, run_scan, view_name, write_outputs
from ..core.scan.checkpoint import ResumeError, ScanStore, check_resumable
from ..core.scan.config import DEFAULT_OBJECT, ConfigError
from ..core.scan.setup import SetupError
from ..core.deps import require_scan_dependencies
from ..core.scan.folder import prepare_output
from ..core.fileio import ensure_writable_dir
from . import scene as S
from .capture import CaptureStage, render_settings


def load_target(spec):
    """The scan target: the built-in default or an imported mesh file (in a reset scene), or a
    mesh object of the open file (the scene is left as it is)."""
    if isinstance(spec, bpy.types.Object):
        from .target import TargetError, check_target
        try:
            check_target(spec)
        except TargetError as e:
            raise ValueError(str(e)) from None
        return spec
    load_target_check(spec)
    S.reset_scene()
    spec = os.fspath(spec)
    if spec.lower() == DEFAULT_OBJECT:
        return S.build_default_object()
    return S.import_mesh(spec)


def object_spec(spec) -> str:
    """How a checkpoint remembers the target: the default's name, a file's absolute path or
    the object's name."""
    if isinstance(spec, bpy.types.Object):
        return f"blend:{spec.name}"
    spec = os.fspath(spec)
    return spec if spec.lower() == DEFAULT_OBJECT else os.path.abspath(os.path.expanduser(spec))


def log_progress(info: dict) -> None:
    """The CLI's progress lines."""
    stage = info.get("stage")
    if stage == "select":
        psnr = f"; held-out PSNR {info['psnr_mean']:.2f}" if info.get("psnr_mean") is not None else ""
        pred = (f"; predicted {info['predicted_psnr_mean']:.2f}" if info.get("predicted_psnr_mean") is not None
                else "")
        picks = info.get("batch") or [info["selected"]]
        which = f"candidate {picks[0]}" if len(picks) == 1 else "candidates " + ", ".join(map(str, picks))
        print(f"[auto3r] selected {which} at iteration {info['iteration']} "
              f"({info['views'] + len(picks)} views; {info['selection_ms']:.0f} ms{psnr}{pred})", flush=True)
    elif stage == "stop":
        print(f"[auto3r] no more views after {info['views']}: {info['stopped']}; training the rest of the "
              f"budget", flush=True)
    elif stage == "train":
        print(f"[auto3r] train {info['step']}/{info['iterations']}  loss {info['loss']:.4f}  "
              f"gaussians {info['gaussians']}  {info['seconds']:.1f}s", flush=True)
    else:
        print(f"[auto3r] {info.get('message', info)}", flush=True)


@contextlib.contextmanager
def open_target(config: ScanConfig, object=DEFAULT_OBJECT, say: Callable[[str], None] = lambda m: None,
                saved: ScanSetup | None = None):
    """Load the target; yields (ScanSetup, capture) with ``capture(pool, i)`` rendering in a
    private capture scene (as the panel does). ``saved``: a resumed scan's setup, which the
    object must still match."""
    config = config.validate().resolved()
    if config.object_size and isinstance(object, bpy.types.Object):
        raise ValueError("object_size scales an object the scan loads (the built-in one or a mesh file); "
                         "scale an object of the open file in Blender")
    obj = load_target(object)
    if config.object_size:
        S.scale_to_size(obj, config.object_size)
    with CaptureStage(obj, render_settings(config)) as stage:
        try:
            setup = ScanSetup.around(config, S.object_geometry(obj), stage.camera)
        except SetupError as e:
            raise ValueError(str(e)) from None
        if saved is not None:
            _check_same_target(saved, setup, obj)
            setup = saved

        def capture(pool: Pool, i: int):
            return stage.capture(setup.world_camera(pool, i), view_name(pool, i))
        capture.stage = stage   # for renders of other cameras (the benchmarks' robot path frames)

        views = (f"candidates, {config.views} views chosen by {config.policy}" if config.mode.value == "active"
                 else "well-spread views (fixed mode)")
        say(f"object {obj.name!r}: radius {setup.world_radius:.4g}, camera distance {setup.world_distance:.4g}; "
            f"{len(setup.candidates)} {views}, {config.eval_views} held-out views"
            + (f", {len(setup.validation_cameras)} validation views (the quality estimate)"
               if setup.validation_cameras else "") + f", {config.resolution}px")
        if setup.robot is not None:
            r = setup.robot
            say(f"robot: {r.reachable} of {r.lattice} lattice poses reachable without collisions; "
                f"{len(setup.candidates)} kept as candidates (the arm's base at "
                f"{', '.join(f'{v:.3f}' for v in r.base_world[:3, 3])} m)")
        yield setup, capture


def _check_same_target(saved: ScanSetup, now: ScanSetup, obj) -> None:
    a, b = saved.frame, now.frame
    same = (math.isclose(a.scale, b.scale, rel_tol=1e-5)
            and np.allclose(a.center, b.center, rtol=0, atol=1e-5 * a.scale)
            and len(saved.candidates) == len(now.candidates) and len(saved.test_cameras) == len(now.test_cameras)
            and len(saved.validation_cameras) in (0, len(now.validation_cameras)))   # 0: saved before they existed
    if not same:
        raise ResumeError(f"{obj.name!r} is not the object this scan started with (its size or place "
                          f"changed); rerun the scan with --overwrite")


def _check_out(out) -> None:
    if not isinstance(out, (str, os.PathLike)) or not os.fspath(out):
        raise ValueError(f"out must be a folder path, not {out!r}")


def scan(config: ScanConfig, out, object=DEFAULT_OBJECT,
         progress: Callable[[dict], None] | None = log_progress,
         should_stop: Callable[[], bool] | None = None, *, overwrite: bool = False,
         store: ScanStore | None = None) -> dict:
    """Scan ``object`` ("suzanne", a mesh file, or a mesh object of the open file) with
    ``config`` into ``out``; returns the metrics (metrics.json). Raises ConfigError / ValueError
    / OutputError with a one-line message for bad input, before any rendering; ScanFailed after
    writing partial outputs. A folder that holds a scan is refused unless ``overwrite``.
    ``store``: the folder's ScanStore, when the caller needs it (the CLI's signal handling)."""
    if not isinstance(config, ScanConfig):
        raise ValueError(f"config must be a ScanConfig, not {type(config).__name__}")
    require_scan_dependencies()
    _check_out(out)
    config = config.validate().resolved()
    if not isinstance(object, bpy.types.Object):
        load_target_check(object)
    store = store or ScanStore(ensure_writable_dir(out))
    with _holding(store, "an Auto3R scan (Python API)"):   # one writer: before --overwrite removes anything
        out = prepare_output(store.out, overwrite)     # fail before any expensive work
        policy = make_policy(config)             # bad weights fail here too
        return _run(config, out, object, progress, should_stop, policy, store, None,
                    {"object": object_spec(object)})


@contextlib.contextmanager
def _holding(store: ScanStore, what: str):
    """The folder's lock for the scan's whole life (already held: by the caller, who releases it)."""
    took = store.hold(what)
    try:
        yield store
    finally:
        if took:
            store.release()


def resume(out, progress: Callable[[dict], None] | None = log_progress,
           should_stop: Callable[[], bool] | None = None, *, object=None, store: ScanStore | None = None) -> dict:
    """Continue the stopped or killed scan in ``out`` from its checkpoint (the target is loaded
    again from what the checkpoint names, or ``object``); returns the metrics."""
    require_scan_dependencies()
    _check_out(out)
    store = store or ScanStore(os.fspath(out))
    if not store.out.is_dir():
        check_resumable(store.out)        # "holds no scan checkpoint", and no folder made by the lock
    with _holding(store, "an Auto3R scan (Python API)"):
        return _resume(store, progress, should_stop, object)


def _resume(store: ScanStore, progress, should_stop, object) -> dict:
    st = check_resumable(store.out)
    try:
        config = ScanConfig.from_dict(st["config"]).validate().resolved()
    except ConfigError as e:
        raise ResumeError(f"the checkpoint's settings are not valid here ({e})") from None
    spec = st["extra"].get("object") if object is None else object
    if isinstance(spec, str) and spec.startswith("blend:"):
        obj = bpy.data.objects.get(spec[len("blend:"):])
        if obj is None:
            raise ResumeError(f"this scan was of the object {spec[6:]!r} of a Blender file; open that file "
                              f"and call api.resume(out, object=...)")
        spec = obj
    saved = ScanSetup.from_state(st["setup"])
    return _run(config, store.out, spec, progress, should_stop, make_policy(config), store, st,
                {**st["extra"], "resumed": st["extra"].get("resumed", 0) + 1}, saved)


def _run(config, out, object, progress, should_stop, policy, store, resume_state, extra, saved=None) -> dict:
    say = (lambda m: progress({"stage": "info", "message": m})) if progress else (lambda m: None)
    t0 = time.perf_counter()
    with open_target(config, object, say, saved) as (setup, blender_capture), \
            _live(config, setup, blender_capture, out, say) as capture:
        if resume_state is not None:
            tr = resume_state.get("trainer")
            say(f"resuming at iteration {tr['step'] if tr else 0} with {len(resume_state['captured'])} views")
        result = run_scan(config, setup, capture, progress, should_stop, policy=policy, store=store,
                          resume=resume_state, extra=extra)
    if result.error and result.trainer is None:
        raise ScanFailed(result.error)
    store.lock.check()            # never write, nor report, into a folder another process took over
    metrics = write_outputs(result, out, {**extra, "total_seconds": time.perf_counter() - t0})
    for note in result.notes:
        say(note)
    if result.trajectory is not None and result.trajectory.captures:
        from .robot_scene import robot_scene
        blend = robot_scene(result, out)
        say(f"robot: {metrics['robot_seconds']:.1f} s of arm motion over {metrics['moves']} moves; press Play "
            f"in {blend}")
    if result.error:
        raise ScanFailed(f"{result.error} (partial outputs in {out})")
    if result.cancelled:
        say(f"stopped at iteration {metrics['iterations']} with {metrics['views']} views; wrote {out}")
        return metrics
    rough = ", rough: " + metrics["estimate_rough"] if metrics.get("estimate_rough") else ""
    if metrics.get("estimate_source") == "validation":
        se = metrics.get("predicted_psnr_se")
        rough = ((f" ± {se:.2f}" if se is not None else "")
                 + f", measured on {metrics['validation_views']} validation views")
    pred = (f" (predicted {metrics['predicted_psnr_mean']:.2f}{rough})" if metrics.get("predicted_psnr_mean") is not None
            else "")
    say(f"PSNR {metrics['psnr_mean']:.2f} dB{pred} (worst 5% {metrics['psnr_worst5']:.2f}), SSIM "
        f"{metrics['ssim_mean']:.4f}; {metrics['gaussians']} Gaussians; {metrics['views']} views; wrote {out}"
        if "psnr_mean" in metrics else f"{metrics['gaussians']} Gaussians; wrote {out}")
    return metrics


def _live(config, setup, capture, out, say):
    """The scan's capture: Blender's, or a live arm and camera (auto3r_addon/live.py)."""
    from contextlib import nullcontext
    if config.capture.value == "blender":
        return nullcontext(capture)
    from .live import live_capture
    return live_capture(config.resolved(), setup, capture, out, say)


def load_target_check(spec) -> None:
    """The checks load_target makes before touching the scene (a bad path fails before any work)."""
    if not isinstance(spec, (str, os.PathLike)) or not os.fspath(spec):
        raise ValueError(f"object must be 'suzanne', a mesh file path or a mesh object, not {spec!r}")
    spec = os.fspath(spec)
    if spec.lower() != DEFAULT_OBJECT:
        S.check_mesh_path(spec)
