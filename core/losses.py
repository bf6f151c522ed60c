"""Training losses (torch): L1 and a differentiable SSIM with an 11x11 Gaussian window."""
from __future__ import annotations

import functools

import torch
import torch.nn.functional as F


@functools.lru_cache(maxsize=8)
def _window(size: int, sigma: float, channels: int, dtype, device) -> torch.Tensor:
    x = torch.arange(size, dtype=torch.float64) - (size - 1) / 2
    g = torch.exp(-x * x / (2 * sigma * sigma))
    g = (g / g.sum()).to(dtype)
    w = torch.outer(g, g)[None, None].repeat(channels, 1, 1, 1)
    return w.to(device)


def ssim_map(img: torch.Tensor, gt: torch.Tensor, size: int = 11, sigma: float = 1.5) -> torch.Tensor:
    """img, gt: (H, W, C) in [0, 1] -> per-pixel SSIM (H, W, C) (zero padding, as INRIA)."""
    c = img.shape[-1]
    x = img.permute(2, 0, 1)[None]
    y = gt.permute(2, 0, 1)[None]
    w = _window(size, sigma, c, img.dtype, str(img.device))
    pad = size // 2
    mu_x = F.conv2d(x, w, padding=pad, groups=c)
    mu_y = F.conv2d(y, w, padding=pad, groups=c)
    sxx = F.conv2d(x * x, w, padding=pad, groups=c) - mu_x ** 2
    syy = F.conv2d(y * y, w, padding=pad, groups=c) - mu_y ** 2
    sxy = F.conv2d(x * y, w, padding=pad, groups=c) - mu_x * mu_y
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    m = ((2 * mu_x * mu_y + c1) * (2 * sxy + c2)) / ((mu_x ** 2 + mu_y ** 2 + c1) * (sxx + syy + c2))
    return m[0].permute(1, 2, 0)


def ssim(img: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    return ssim_map(img, gt).mean()


def photometric_loss(img: torch.Tensor, gt: torch.Tensor, lambda_dssim: float = 0.2) -> torch.Tensor:
    """INRIA 3DGS loss: (1 - l) * L1 + l * (1 - SSIM)."""
    return (1 - lambda_dssim) * (img - gt).abs().mean() + lambda_dssim * (1 - ssim(img, gt))
