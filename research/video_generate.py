"""Generate the video uncertainty network's training data (Blender side; main thread).

    python -m auto3r.research uq-video-data --out DIR --objects N [--start I]

Object i is research/generate.py's object i (``render_object``: the same procedural object,
HDRI and 60 random views). Then ``paths`` paths over those views (research/video_data.py's
make_paths) are rendered by Cycles with the same render settings as ground truth, and
video_data.object_sequences trains 3DGS and stores the sequences. One file per object, written
atomically: rerunning resumes.
"""
from __future__ import annotations

from pathlib import Path
import time
from typing import Callable
from unittest import mock

import bpy
import numpy as np

from . import generate as G
from . import video_data as VD
from ..core.cameras import look_at
from ..core.fileio import ensure_writable_dir
from ..auto3r_addon.capture import BlenderCapturer


class _Recorder(BlenderCapturer):
    """A BlenderCapturer that remembers its settings, so the paths render exactly as the views."""
    settings_seen: list = []

    def __init__(self, scene=None, settings=None, workdir=None):
        super().__init__(scene, settings, workdir)
        _Recorder.settings_seen.append(self.settings)


def render_object_paths(index: int, cfg: VD.VideoDataConfig):
    """Object ``index``'s views (as generate.render_object) and its paths' frames rendered by
    Cycles: (views, path_views, ends, box_min, box_max, extent, radius, info)."""
    _Recorder.settings_seen = []
    with mock.patch.object(G, "BlenderCapturer", _Recorder):
        views, bmin, bmax, extent, radius, info = G.render_object(index, cfg)
    settings = _Recorder.settings_seen[-1]
    center = 0.5 * (np.asarray(bmin, np.float64) + np.asarray(bmax, np.float64))
    # the views look at the object's centre: recover it as the point nearest all optical axes
    center = _axes_center([v.camera.c2w for v in views], center)
    rng = np.random.default_rng([cfg.seed, index, 1])
    paths = VD.make_paths(np.stack([v.camera.center for v in views]), center, cfg, rng)
    path_views = []
    with BlenderCapturer(bpy.context.scene, settings) as cap:
        for p, (_, _, eyes) in enumerate(paths):
            path_views.append([cap.capture(cap.camera(look_at(e, center)), f"p{p}_{k}") for k, e in enumerate(eyes)])
    return views, path_views, [e for _, e, _ in paths], bmin, bmax, extent, radius, info


def _axes_center(c2ws, fallback) -> np.ndarray:
    """The least-squares point nearest every camera's optical axis (OpenCV: +z forward)."""
    A, b = np.zeros((3, 3)), np.zeros(3)
    for m in c2ws:
        o, d = m[:3, 3], m[:3, 2] / np.linalg.norm(m[:3, 2])
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ o
    try:
        return np.linalg.solve(A, b)
    except np.linalg.LinAlgError:
        return np.asarray(fallback, np.float64)


def generate(out: str, objects: int, cfg: VD.VideoDataConfig | None = None, start: int = 0,
             say: Callable[[str], None] = print, should_stop: Callable[[], bool] = lambda: False) -> int:
    """Generate objects start..start+objects-1 not on disk yet; returns how many were made."""
    cfg = cfg or VD.VideoDataConfig()
    cfg.validate()
    if objects < 1:
        raise ValueError("--objects must be at least 1")
    root = ensure_writable_dir(out)
    (Path(root) / "objects").mkdir(exist_ok=True)
    VD.write_manifest(root, cfg)
    made = 0
    for i in range(start, start + objects):
        path = VD.object_path(root, i)
        if path.exists():
            continue
        if should_stop():
            break
        t0 = time.perf_counter()
        views, path_views, ends, bmin, bmax, extent, radius, info = render_object_paths(i, cfg)
        t1 = time.perf_counter()
        arrays = VD.object_sequences(views, path_views, ends, bmin, bmax, extent, radius, cfg,
                                     seed=int(1_000_003 * cfg.seed + i), should_stop=should_stop)
        if arrays is None:
            break
        VD.save_object(path, arrays)
        made += 1
        say(f"[auto3r] uq-video-data object {i}: {len(arrays['rgb'])} sequences of {cfg.frames}, mean SSIM "
            f"{arrays['ssim'].mean():.3f}, render {t1 - t0:.1f}s, train {time.perf_counter() - t1:.1f}s")
    return made
