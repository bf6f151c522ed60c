"""Training losses (torch): L1 and a differentiable SSIM with an 11x11 Gaussian window."""
from __future__ import annotations

import functools

import torch
import torch.nn.functional as F


@functools.lru_cache(maxsize=8)
def _window_1d(size: int, sigma: float, dtype, device) -> torch.Tensor:
    x = torch.arange(size, dtype=torch.float64) - (size - 1) / 2
    g = torch.exp(-x * x / (2 * sigma * sigma))
    return (g / g.sum()).to(dtype).to(device)


def _blur(x: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """Separable Gaussian blur of (1, C, H, W) with zero padding (same as the 2D window)."""
    c, k = x.shape[1], g.numel()
    x = F.conv2d(x, g.view(1, 1, k, 1).expand(c, 1, k, 1), padding=(k // 2, 0), groups=c)
    return F.conv2d(x, g.view(1, 1, 1, k).expand(c, 1, 1, k), padding=(0, k // 2), groups=c)


def ssim_map(img: torch.Tensor, gt: torch.Tensor, size: int = 11, sigma: float = 1.5) -> torch.Tensor:
    """img, gt: (H, W, C) in [0, 1] -> per-pixel SSIM (H, W, C) (zero padding, as INRIA)."""
    c = img.shape[-1]
    x = img.permute(2, 0, 1)[None]
    y = gt.permute(2, 0, 1)[None]
    g = _window_1d(size, sigma, img.dtype, str(img.device))
    # all five local statistics in one blur
    stats = _blur(torch.cat([x, y, x * x, y * y, x * y], 1), g)
    mu_x, mu_y, exx, eyy, exy = stats.split(c, 1)
    sxx, syy, sxy = exx - mu_x ** 2, eyy - mu_y ** 2, exy - mu_x * mu_y
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    m = ((2 * mu_x * mu_y + c1) * (2 * sxy + c2)) / ((mu_x ** 2 + mu_y ** 2 + c1) * (sxx + syy + c2))
    return m[0].permute(1, 2, 0)


def ssim(img: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    return ssim_map(img, gt).mean()


def photometric_loss(img: torch.Tensor, gt: torch.Tensor, lambda_dssim: float = 0.2) -> torch.Tensor:
    """INRIA 3DGS loss: (1 - l) * L1 + l * (1 - SSIM)."""
    return (1 - lambda_dssim) * (img - gt).abs().mean() + lambda_dssim * (1 - ssim(img, gt))
