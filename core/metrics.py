"""Image quality metrics on held-out views (no bpy)."""
from __future__ import annotations

import math

import numpy as np


def psnr(img: np.ndarray, gt: np.ndarray) -> float:
    mse = float(np.mean((np.clip(img, 0, 1).astype(np.float64) - gt.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else -10.0 * math.log10(mse)


def ssim(img: np.ndarray, gt: np.ndarray) -> float:
    """Gaussian-window SSIM (sigma 1.5, as in the 3DGS papers), channels averaged."""
    from skimage.metrics import structural_similarity
    return float(structural_similarity(np.clip(img, 0, 1), gt, data_range=1.0, channel_axis=-1,
                                       gaussian_weights=True, sigma=1.5, use_sample_covariance=False))


def view_error(render: np.ndarray, view) -> float:
    """The true error of a view's current render: 1 - SSIM against its ground truth (a
    :class:`~.assets.captures.View`, composited over white). Oracles and benchmarks rank by it."""
    return 1.0 - ssim(render, view.composite())


def ssim_map(img: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Per-pixel SSIM (H, W), channels averaged (scikit-image's full map)."""
    from skimage.metrics import structural_similarity
    _, m = structural_similarity(np.clip(img, 0, 1), gt, data_range=1.0, channel_axis=-1,
                                 gaussian_weights=True, sigma=1.5, use_sample_covariance=False, full=True)
    return m.mean(-1)


def worst_fraction(values, fraction: float = 0.05, higher_is_better: bool = True) -> float:
    """Mean of the worst ``fraction`` of the values (at least one)."""
    v = np.sort(np.asarray(values, dtype=np.float64))
    if not higher_is_better:
        v = v[::-1]
    k = max(1, int(math.ceil(fraction * len(v))))
    return float(v[:k].mean())


def summarize(psnrs, ssims) -> dict:
    return {"psnr_mean": float(np.mean(psnrs)), "psnr_worst5": worst_fraction(psnrs),
            "ssim_mean": float(np.mean(ssims)), "ssim_worst5": worst_fraction(ssims),
            "n_eval_views": len(psnrs)}


# LPIPS needs pretrained AlexNet/VGG features; no such weights ship with the product and none
# can be downloaded at run time, so it is reported as unavailable, never as a made-up number.
LPIPS_UNAVAILABLE = "unavailable (LPIPS network weights are not available offline)"
