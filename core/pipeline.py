"""Reconstruction from captured views and the scan outputs (no bpy).

``reconstruct`` trains on the training views only and evaluates on held-out views;
``write_outputs`` writes the asset (.ply, .splat), captures, metrics.json and compare.png,
every file atomically.
"""
from __future__ import annotations

from dataclasses import dataclass, field
import json
import logging
import math
import platform
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from . import metrics as M
from .asset_io import write_ply, write_splat
from .fileio import atomic_path, atomic_write_text, ensure_writable_dir
from .train import Trainer, TrainConfig
from .views import View, save_views

log = logging.getLogger("auto3r.pipeline")


@dataclass
class ReconstructionResult:
    trainer: Trainer
    metrics: dict
    eval_images: list[np.ndarray] = field(default_factory=list)  # renders of the eval views
    curve: list[dict] = field(default_factory=list)               # PSNR vs wall time / iteration


def evaluate(trainer: Trainer, eval_views: list[View]) -> tuple[dict, list[np.ndarray]]:
    """PSNR / SSIM of renders against the held-out ground truth (never trained on)."""
    ps, ss, imgs = [], [], []
    bg = trainer.config.background
    for v in eval_views:
        img = trainer.render_image(v.camera)
        gt = v.composite(bg)
        ps.append(M.psnr(img, gt))
        ss.append(M.ssim(img, gt))
        imgs.append(img)
    out = M.summarize(ps, ss)
    out["lpips_mean"] = out["lpips_worst5"] = None
    out["lpips"] = M.LPIPS_UNAVAILABLE
    out["psnr_per_view"] = ps
    out["ssim_per_view"] = ss
    return out, imgs


def reconstruct(train_views: list[View], eval_views: list[View], config: TrainConfig, box_min, box_max,
                extent: float, progress: Callable[[dict], None] | None = None,
                should_stop: Callable[[], bool] | None = None, eval_every: int = 0,
                checkpoint: str | Path | None = None, checkpoint_every: int = 1000) -> ReconstructionResult:
    """Train 3DGS on ``train_views`` for ``config.iterations`` and evaluate on ``eval_views``."""
    names = {v.name for v in train_views}
    if any(v.name in names for v in eval_views if v.name):
        raise ValueError("evaluation views overlap the training views")
    trainer = Trainer(config, box_min, box_max, extent, train_views)
    curve = []
    t0 = time.perf_counter()
    eval_time = 0.0
    report_every = max(1, config.iterations // 20)
    while trainer.step < config.iterations:
        if should_stop is not None and should_stop():
            break
        info = trainer.train_step()
        step = trainer.step
        if progress is not None and (step % report_every == 0 or step == config.iterations):
            progress({"stage": "train", "step": step, "iterations": config.iterations,
                      "loss": info.get("loss"), "gaussians": len(trainer.gaussians),
                      "seconds": time.perf_counter() - t0 - eval_time})
        if eval_every and step % eval_every == 0 and step < config.iterations:
            te = time.perf_counter()
            m, _ = evaluate(trainer, eval_views)
            eval_time += time.perf_counter() - te
            curve.append({"iteration": step, "train_seconds": time.perf_counter() - t0 - eval_time,
                          "psnr_mean": m["psnr_mean"], "psnr_worst5": m["psnr_worst5"],
                          "gaussians": len(trainer.gaussians)})
        if checkpoint and step % checkpoint_every == 0:
            trainer.save_checkpoint(checkpoint)
    train_seconds = time.perf_counter() - t0 - eval_time
    metrics, imgs = evaluate(trainer, eval_views)
    curve.append({"iteration": trainer.step, "train_seconds": train_seconds, "psnr_mean": metrics["psnr_mean"],
                  "psnr_worst5": metrics["psnr_worst5"], "gaussians": len(trainer.gaussians)})
    metrics.update(views=len(train_views), iterations=trainer.step, seconds=train_seconds,
                   gaussians=len(trainer.gaussians), completed=trainer.step >= config.iterations,
                   nan_recoveries=trainer.recoveries, device=str(trainer.device))
    if checkpoint:
        trainer.save_checkpoint(checkpoint)
    return ReconstructionResult(trainer, metrics, imgs, curve)


def compare_image(eval_views: list[View], renders: list[np.ndarray], background=(1, 1, 1),
                  max_rows: int = 8) -> np.ndarray:
    """Grid: one row per held-out view, columns GT | reconstruction | |error| x4 (uint8 RGB)."""
    rows = []
    idx = np.linspace(0, len(eval_views) - 1, min(max_rows, len(eval_views))).round().astype(int)
    for i in dict.fromkeys(idx.tolist()):
        gt = eval_views[i].composite(background)
        img = np.clip(renders[i], 0, 1)
        err = np.clip(np.abs(img - gt).mean(-1, keepdims=True) * 4, 0, 1).repeat(3, -1)
        sep = np.ones((gt.shape[0], 2, 3), np.float32)
        rows.append(np.concatenate([gt, sep, img, sep, err], 1))
        rows.append(np.ones((2, rows[-1].shape[1], 3), np.float32))
    grid = np.concatenate(rows[:-1], 0)
    return (grid * 255 + 0.5).astype(np.uint8)


def write_outputs(out_dir: str | Path, result: ReconstructionResult, train_views: list[View],
                  eval_views: list[View], extra: dict | None = None) -> dict:
    """Write asset.ply, asset.splat, captures/{train,eval}/, metrics.json, compare.png."""
    from PIL import Image
    out = ensure_writable_dir(out_dir)
    tr = result.trainer
    asset = tr.gaussians.to_asset(sh_degree=tr.config.sh_degree)
    write_ply(out / "asset.ply", asset)
    write_splat(out / "asset.splat", asset)
    save_views(train_views, out / "captures" / "train")
    save_views(eval_views, out / "captures" / "eval")
    with atomic_path(out / "compare.png") as tmp:
        Image.fromarray(compare_image(eval_views, result.eval_images, tr.config.background)).save(tmp, format="PNG")
    metrics = dict(result.metrics)
    metrics["curve"] = result.curve
    metrics["train_config"] = tr.config.to_dict()
    metrics["environment"] = {"python": platform.python_version(), "torch": torch.__version__,
                              "threads": torch.get_num_threads(), "machine": platform.machine()}
    metrics["depth_convention"] = "planar camera-space z"
    metrics["files"] = ["asset.ply", "asset.splat", "captures/train", "captures/eval", "compare.png"]
    if extra:
        metrics.update(extra)
    atomic_write_text(out / "metrics.json", json.dumps(_jsonable(metrics), indent=1))
    return metrics


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if math.isfinite(v) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    return x
