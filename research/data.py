"""Training data for the Auto3R uncertainty networks (no bpy).

For one object with ground-truth views (rendered by Blender, see research/generate.py):
train 3DGS on random subsets of 2-25 views, snapshot it at several training stages (so every
quality level of a real scan is seen), render views it was NOT trained on and pair each render
with its targets:

* R = 1 - SSIM(render, GT) per pixel (scikit-image's full Gaussian-window SSIM map, channels
  averaged), clipped to [0, 1];
* D = depth error: |z_render - z_gt| / (0.4 * object radius) clipped to [0, 1] where both see the
  object, 1 where exactly one of them does (missing or spurious geometry), 0 where neither does.
  z_render is the alpha-normalised expected depth (typically ~0.1 r behind the surface).

``mode="active"`` replays the active loop instead (core/scan/schedule.py's schedule on the same budget):
start from 4 farthest-point views, add random unseen views at the scan's add-iterations, and
snapshot just before every 4th addition and at the end, the states in which a policy really
scores candidates (the newest views barely trained, views of every age mixed).

One compressed ``.npz`` per object, written atomically, so generation resumes by skipping
objects already on disk. Images are stored as uint8 (depth as float16).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
import io
import json
from pathlib import Path
import time

import numpy as np
import torch

from ..core.fileio import atomic_write_bytes, atomic_write_text
from ..core.metrics import ssim_map
from ..core.training.trainer import Trainer, TrainConfig
from ..core.viewpoints import farthest_point_order
from ..core.assets.captures import View

FORMAT_VERSION = 1
DEPTH_TAU = 0.4     # depth error normaliser, in object radii (3DGS expected depth is biased ~0.1 r)
FG = 0.5            # alpha threshold for "sees the object"
MODES = ("subsets", "active")
PART_SETS = ("base", "thin")  # as research/procedural.py


@dataclass
class UQDataConfig:
    resolution: int = 64
    samples: int = 16               # Cycles samples per pixel of the ground truth
    views: int = 60                 # random views per object (paper: 60)
    subsets: int = 2                # 3DGS runs per object, each on a random 2-25 view subset
    min_train: int = 2
    max_train: int = 25
    iterations: int = 1500          # 3DGS budget per run (schedules scale to it)
    snapshots: list = field(default_factory=lambda: [150, 500, 1500])  # stages rendered
    eval_per_snapshot: int = 8      # held-out views rendered per snapshot
    init_points: int = 5000
    seed: int = 0
    mode: str = "subsets"           # "subsets" or "active" (replay the active loop's schedule)
    initial_views: int = 4          # active mode: the scan's initial and final view counts
    final_views: int = 20
    warmup: int = 300               # active mode: as ScanConfig.warmup
    parts: str = "base"             # procedural part set: "base", or "thin" (also rods, frames, grilles)
    meshes: str = ""                # instead of procedural objects: the mesh files of this folder, sorted

    def validate(self):
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.parts not in PART_SETS:
            raise ValueError(f"parts must be one of {', '.join(PART_SETS)}, got {self.parts!r}")
        if self.mode == "active":
            if not 1 <= self.initial_views <= self.final_views:
                raise ValueError("need 1 <= initial_views <= final_views")
            if self.views < self.final_views + self.eval_per_snapshot:
                raise ValueError(f"{self.views} views cannot hold {self.final_views} scanned and "
                                 f"{self.eval_per_snapshot} held-out views")
            return
        if not 2 <= self.min_train <= self.max_train:
            raise ValueError("need 2 <= min_train <= max_train")
        if self.views < self.max_train + self.eval_per_snapshot:
            raise ValueError(f"{self.views} views cannot hold {self.max_train} training and "
                             f"{self.eval_per_snapshot} held-out views")
        if not self.snapshots or max(self.snapshots) > self.iterations or min(self.snapshots) < 1:
            raise ValueError("snapshots must lie in 1..iterations")


def depth_error_target(depth_r: np.ndarray, alpha_r: np.ndarray, depth_gt: np.ndarray,
                       alpha_gt: np.ndarray, radius: float) -> np.ndarray:
    """The D target (H, W) in [0, 1]; see the module docstring."""
    fr, fg = alpha_r > FG, alpha_gt > FG
    z_r = depth_r / np.maximum(alpha_r, 1e-6)
    err = np.clip(np.abs(z_r - depth_gt) / (DEPTH_TAU * radius), 0.0, 1.0)
    out = np.where(fr & fg, err, 0.0)
    out[fr ^ fg] = 1.0
    return out.astype(np.float32)


def render_error_target(rgb: np.ndarray, gt_rgb: np.ndarray) -> np.ndarray:
    """The R target (H, W): 1 - per-pixel SSIM, channels averaged, clipped to [0, 1]."""
    return np.clip(1.0 - ssim_map(rgb, gt_rgb), 0.0, 1.0).astype(np.float32)


def _u8(x):
    return np.clip(np.rint(np.asarray(x) * 255.0), 0, 255).astype(np.uint8)


def _new_rows():
    keys = ("rgb", "depth", "alpha", "gt_rgb", "gt_depth", "gt_alpha", "r_target", "d_target")
    return ({k: [] for k in keys},
            {k: [] for k in ("subset", "n_train", "iteration", "view", "ssim", "psnr")})


def _snapshot(tr: Trainer, views: list[View], eval_idx, radius: float, rows: dict, meta: dict, sub: int):
    """Render the held-out views ``eval_idx`` from the current Gaussians and store render/target pairs."""
    bg = np.ones(3, np.float32)
    for vi in eval_idx:
        v = views[int(vi)]
        with torch.no_grad():
            r = tr.render(v.camera)
        rgb = r.color.clamp(0, 1).cpu().numpy()
        dep, alp = r.depth.cpu().numpy(), r.alpha.clamp(0, 1).cpu().numpy()
        gt = v.composite(bg)
        rmap = render_error_target(rgb, gt)
        rows["rgb"].append(_u8(rgb))
        rows["depth"].append(dep.astype(np.float16))
        rows["alpha"].append(_u8(alp))
        rows["gt_rgb"].append(_u8(gt))
        rows["gt_depth"].append(v.depth.astype(np.float16))
        rows["gt_alpha"].append(_u8(v.alpha))
        rows["r_target"].append(_u8(rmap))
        rows["d_target"].append(_u8(depth_error_target(dep, alp, v.depth, v.alpha, radius)))
        mse = float(np.mean((rgb - gt) ** 2))
        meta["subset"].append(sub)
        meta["n_train"].append(len(tr.views))
        meta["iteration"].append(tr.step)
        meta["view"].append(int(vi))
        meta["ssim"].append(float(1.0 - rmap.mean()))
        meta["psnr"].append(-10 * np.log10(max(mse, 1e-10)))


def _active_run(views, box_min, box_max, extent, radius, cfg, rng, rows, meta, sub, should_stop) -> bool:
    """One replay of the active loop with random additions; False if stopped."""
    from ..core.scan.schedule import view_schedule
    pos = np.stack([v.camera.center for v in views])
    first = int(rng.integers(len(views)))
    taken = farthest_point_order(pos, first=first, k=cfg.initial_views)
    sched = view_schedule(cfg.iterations, cfg.initial_views, cfg.final_views, warmup=cfg.warmup)
    stages = set(range(0, len(sched), 4))
    tc = TrainConfig(iterations=cfg.iterations, seed=int(rng.integers(1 << 30)), init_points=cfg.init_points)
    tr = Trainer(tc, box_min, box_max, extent, [views[i] for i in taken])
    for k, it in enumerate(sched + [cfg.iterations]):
        while tr.step < it:
            if should_stop():
                return False
            tr.train_step()
        rest = np.array([i for i in range(len(views)) if i not in taken])
        if k in stages or k == len(sched):
            _snapshot(tr, views, rng.choice(rest, cfg.eval_per_snapshot, replace=False), radius, rows, meta, sub)
        if k < len(sched):
            nxt = int(rng.choice(rest))
            taken.append(nxt)
            tr.add_view(views[nxt])
    return True


def object_samples(views: list[View], box_min, box_max, extent: float, radius: float,
                   cfg: UQDataConfig, seed: int, should_stop=lambda: False) -> dict | None:
    """Run cfg.subsets 3DGS trainings on one object's views; returns the arrays to store
    (None if stopped)."""
    cfg.validate()
    rng = np.random.default_rng(seed)
    rows, meta = _new_rows()
    snaps = sorted(set(int(s) for s in cfg.snapshots))
    for sub in range(cfg.subsets):
        if cfg.mode == "active":
            if not _active_run(views, box_min, box_max, extent, radius, cfg, rng, rows, meta, sub, should_stop):
                return None
            continue
        k = int(rng.integers(cfg.min_train, cfg.max_train + 1))
        perm = rng.permutation(len(views))
        train_idx, rest = perm[:k], perm[k:]
        tc = TrainConfig(iterations=cfg.iterations, seed=int(rng.integers(1 << 30)), init_points=cfg.init_points)
        tr = Trainer(tc, box_min, box_max, extent, [views[i] for i in train_idx])
        for it in snaps:
            while tr.step < it:
                if should_stop():
                    return None
                tr.train_step()
            _snapshot(tr, views, rng.choice(rest, cfg.eval_per_snapshot, replace=False), radius, rows, meta, sub)
    return pack(rows, meta, radius)


def pack(rows: dict, meta: dict, radius: float) -> dict:
    """One object's arrays: the samples stacked, their metadata, the object's radius."""
    out = {k: np.stack(v) for k, v in rows.items()}
    out.update({k: np.asarray(v) for k, v in meta.items()})
    out["radius"] = np.float32(radius)
    return out


def save_object(path: Path, arrays: dict, version: int = FORMAT_VERSION) -> Path:
    buf = io.BytesIO()
    np.savez_compressed(buf, format_version=version, **arrays)
    return atomic_write_bytes(path, buf.getvalue())


def object_path(root: Path, index: int) -> Path:
    return Path(root) / "objects" / f"obj_{index:05d}.npz"


def is_validation(index: int) -> bool:
    """Every 8th object is held out for validation (as in the paper)."""
    return index % 8 == 7


def write_manifest(root: Path, cfg: UQDataConfig, extra: dict | None = None) -> None:
    root = Path(root)
    p = root / "manifest.json"
    if p.exists():
        old = json.loads(p.read_text())
        # settings added later read as their defaults in older manifests
        if {**asdict(UQDataConfig()), **old.get("config", {})} != asdict(cfg):
            raise ValueError(f"{root} holds data made with other settings ({p}); use another --out "
                             f"or the same settings to resume")
    atomic_write_text(p, json.dumps({"format_version": FORMAT_VERSION, "config": asdict(cfg),
                                     "updated": time.strftime("%Y-%m-%d %H:%M:%S"), **(extra or {})},
                                    indent=1))


def list_objects(root: Path) -> list[Path]:
    files = sorted((Path(root) / "objects").glob("obj_*.npz"))
    if not files:
        raise FileNotFoundError(f"no training data in {root}; generate it with 'python -m auto3r.research uq-data --out {root}'")
    return files


def load_object(path: Path) -> dict:
    with np.load(path) as z:
        if int(z["format_version"]) != FORMAT_VERSION:
            raise ValueError(f"{path}: data format {int(z['format_version'])}, expected {FORMAT_VERSION}")
        return {k: z[k] for k in z.files}
