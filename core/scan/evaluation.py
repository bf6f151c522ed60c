"""Held-out evaluation of a reconstruction and the comparison grid (no bpy)."""
from __future__ import annotations

import math

import numpy as np

from .. import metrics as M
from ..assets.captures import View
from ..training.trainer import Trainer

# A render equal to its ground truth has an infinite PSNR (a held-out view of the background
# alone that no Gaussian reaches: an object edge-on or outside the frame); it counts as the PSNR of
# 8-bit quantisation noise, the finest difference the captures (PNG) can tell apart, so every mean
# stays finite.
PSNR_CEILING = 20.0 * math.log10(255.0) + 10.0 * math.log10(12.0)   # 58.9 dB


def evaluate(trainer: Trainer, eval_views: list[View]) -> tuple[dict, list[np.ndarray]]:
    """PSNR / SSIM of renders against the held-out ground truth (never trained on); each view's
    PSNR at most PSNR_CEILING."""
    ps, ss, imgs = [], [], []
    bg = trainer.config.background
    for v in eval_views:
        img = trainer.render_image(v.camera)
        gt = v.composite(bg)
        ps.append(min(M.psnr(img, gt), PSNR_CEILING))
        ss.append(M.ssim(img, gt))
        imgs.append(img)
    out = M.summarize(ps, ss)
    out["lpips_mean"] = out["lpips_worst5"] = None
    out["lpips"] = M.LPIPS_UNAVAILABLE
    out["psnr_per_view"] = ps
    out["ssim_per_view"] = ss
    return out, imgs


class MeasuredEstimate:
    """The scan's quality estimate measured on its validation views (captured like the test views,
    never trained on, offered or reported): no calibration, so it holds on any layout, size or
    object, within the sampling error of a few views (docs/results.md §5); never rough."""

    def estimate(self, trainer: Trainer, views: list[View]) -> dict:
        if not views:   # none of them sees the object
            return {"predicted_psnr_mean": None, "predicted_ssim_mean": None, "estimate_source": "validation",
                    "validation_views": 0}
        m, _ = evaluate(trainer, views)
        ps = np.asarray(m["psnr_per_view"], np.float64)
        se = float(ps.std(ddof=1) / math.sqrt(len(ps))) if len(ps) > 1 else None   # the sampling error
        return {"predicted_psnr_mean": m["psnr_mean"], "predicted_psnr_se": se, "predicted_ssim_mean": m["ssim_mean"],
                "predicted_psnr_min": float(ps.min()), "estimate_source": "validation", "validation_views": len(views)}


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
