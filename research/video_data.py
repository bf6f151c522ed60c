"""Training data for the path-level (video) uncertainty network (no bpy).

For one procedural object (research/generate.py's ``render_object``: the same objects, views and
lighting as the per-frame data) and ``paths`` paths over its random views (each from a random
view to one of its ``near`` nearest views by direction from the centre; ``frames`` frames along
it, direction slerped and distance lerped, looking at the centre, the last frame the end view;
rendered by Cycles as ground truth in research/video_generate.py): train 3DGS on random subsets
of 2-25 of the random views (never a path's end view: the end is the candidate a scan has not
captured), snapshot it at several stages, render every path's frames from the Gaussians and
store per sequence (``S`` sequences of ``T`` frames):

* rgb (S, T, H, W, 3) uint8, depth (S, T, H, W) float16, alpha uint8, gt_rgb uint8;
* r_target (S, T, H, W) uint8: R = 1 - SSIM per pixel (research/data.py's render_error_target);
* ssim (S, T): each frame's mean SSIM (the path's true error is 1 - the mean over its frames);
* subset, iteration, n_train, path (S,): which reconstruction state and which path.

One compressed ``.npz`` per object, written atomically; generation resumes by skipping files on
disk. Every 8th object index is validation (research/data.py's is_validation).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
import json
from pathlib import Path
import time

import numpy as np
import torch

from ..core.fileio import atomic_write_text
from ..core.training.trainer import Trainer, TrainConfig
from . import data as UD

FORMAT_VERSION = 1
FORMAT = "auto3r-uq-video"


@dataclass
class VideoDataConfig(UD.UQDataConfig):
    paths: int = 8          # paths per object
    frames: int = 8         # frames per path (T)
    near: int = 3           # a path ends at one of the start view's ``near`` nearest views

    def validate(self):
        if self.mode != "subsets" or self.meshes:
            raise ValueError("video data: subsets mode on procedural objects only")
        if self.paths < 1 or self.frames < 2 or self.near < 1:
            raise ValueError("need paths >= 1, frames >= 2, near >= 1")
        if not 2 <= self.min_train <= self.max_train:
            raise ValueError("need 2 <= min_train <= max_train")
        if self.views < self.max_train + self.paths or self.views <= self.near:
            raise ValueError(f"{self.views} views cannot hold {self.max_train} training views and "
                             f"{self.paths} path ends")
        if not self.snapshots or max(self.snapshots) > self.iterations or min(self.snapshots) < 1:
            raise ValueError("snapshots must lie in 1..iterations")


def slerp(a: np.ndarray, b: np.ndarray, t: float) -> np.ndarray:
    """Spherical interpolation of unit vectors a -> b."""
    cos = float(np.clip(a @ b, -1.0, 1.0))
    om = np.arccos(cos)
    if om < 1e-6:
        v = a + t * (b - a)
    else:
        v = (np.sin((1 - t) * om) * a + np.sin(t * om) * b) / np.sin(om)
    return v / np.linalg.norm(v)


def make_paths(eyes: np.ndarray, center: np.ndarray, cfg: VideoDataConfig, rng: np.random.Generator):
    """The object's paths: a list of (start view, end view, frame eyes (T, 3)); frame k at
    t = (k + 1) / T from the start, so the last frame is the end view (a robot path's frames
    start after the pose it leaves and end at the candidate)."""
    rel = np.asarray(eyes, np.float64) - np.asarray(center, np.float64)
    dist = np.linalg.norm(rel, axis=1)
    dirs = rel / dist[:, None]
    out = []
    starts = rng.choice(len(eyes), cfg.paths, replace=len(eyes) < cfg.paths)
    for s in starts:
        cos = dirs @ dirs[s]
        cos[s] = -np.inf
        e = int(rng.choice(np.argsort(-cos)[:cfg.near]))
        ts = (np.arange(cfg.frames) + 1.0) / cfg.frames
        fr = np.stack([center + ((1 - t) * dist[s] + t * dist[e]) * slerp(dirs[s], dirs[e], t) for t in ts])
        out.append((int(s), e, fr))
    return out


def _new_rows():
    return ({k: [] for k in ("rgb", "depth", "alpha", "gt_rgb", "r_target", "ssim")},
            {k: [] for k in ("subset", "iteration", "n_train", "path")})


def _snapshot(tr: Trainer, path_views: list[list], rows: dict, meta: dict, sub: int) -> None:
    """Render every path's frames from the current Gaussians; store them with their targets."""
    bg = np.ones(3, np.float32)
    for p, frames in enumerate(path_views):
        seq = {k: [] for k in rows}
        for v in frames:
            with torch.no_grad():
                r = tr.render(v.camera)
            rgb = r.color.clamp(0, 1).cpu().numpy()
            gt = v.composite(bg)
            rmap = UD.render_error_target(rgb, gt)
            seq["rgb"].append(UD._u8(rgb))
            seq["depth"].append(r.depth.cpu().numpy().astype(np.float16))
            seq["alpha"].append(UD._u8(r.alpha.clamp(0, 1).cpu().numpy()))
            seq["gt_rgb"].append(UD._u8(gt))
            seq["r_target"].append(UD._u8(rmap))
            seq["ssim"].append(np.float32(1.0 - rmap.mean()))
        for k in rows:
            rows[k].append(np.stack(seq[k]))
        meta["subset"].append(sub)
        meta["iteration"].append(tr.step)
        meta["n_train"].append(len(tr.views))
        meta["path"].append(p)


def object_sequences(views: list, path_views: list[list], ends: list[int], box_min, box_max, extent: float,
                     radius: float, cfg: VideoDataConfig, seed: int, should_stop=lambda: False) -> dict | None:
    """cfg.subsets 3DGS trainings on random 2-25 view subsets of ``views`` (never a path end in
    ``ends``), every path of ``path_views`` (lists of T Views) rendered at every snapshot;
    the arrays to store (None if stopped)."""
    cfg.validate()
    rng = np.random.default_rng(seed)
    rows, meta = _new_rows()
    pool = np.array([i for i in range(len(views)) if i not in set(ends)])
    for sub in range(cfg.subsets):
        k = int(rng.integers(cfg.min_train, min(cfg.max_train, len(pool)) + 1))
        train_idx = rng.permutation(pool)[:k]
        tc = TrainConfig(iterations=cfg.iterations, seed=int(rng.integers(1 << 30)), init_points=cfg.init_points)
        tr = Trainer(tc, box_min, box_max, extent, [views[i] for i in train_idx])
        for it in sorted(set(int(s) for s in cfg.snapshots)):
            while tr.step < it:
                if should_stop():
                    return None
                tr.train_step()
            _snapshot(tr, path_views, rows, meta, sub)
    return UD.pack(rows, meta, radius)


def save_object(path: Path, arrays: dict) -> Path:
    return UD.save_object(path, arrays, FORMAT_VERSION)


def load_object(path: Path) -> dict:
    with np.load(path) as z:
        if "format_version" not in z.files or int(z["format_version"]) != FORMAT_VERSION or "path" not in z.files:
            raise ValueError(f"{path} is not video uncertainty data (format {FORMAT} {FORMAT_VERSION})")
        return {k: z[k] for k in z.files}


def write_manifest(root: Path, cfg: VideoDataConfig) -> None:
    p = Path(root) / "manifest.json"
    if p.exists():
        old = json.loads(p.read_text())
        if old.get("format") != FORMAT or {**asdict(VideoDataConfig()), **old.get("config", {})} != asdict(cfg):
            raise ValueError(f"{root} holds data made with other settings ({p}); use another --out "
                             f"or the same settings to resume")
    atomic_write_text(p, json.dumps({"format": FORMAT, "format_version": FORMAT_VERSION, "config": asdict(cfg),
                                     "updated": time.strftime("%Y-%m-%d %H:%M:%S")}, indent=1))


object_path = UD.object_path
is_validation = UD.is_validation


def list_objects(root: Path) -> list[Path]:
    files = sorted((Path(root) / "objects").glob("obj_*.npz"))
    if not files:
        raise FileNotFoundError(f"no video training data in {root}; generate it with "
                                f"'python -m auto3r.research uq-video-data --out {root}'")
    return files
