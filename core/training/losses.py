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


def _blur_conv(x: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """Separable Gaussian blur of (1, C, H, W) with zero padding (same as the 2D window), as two
    depthwise convolutions: the GPU's path, and the CPU kernel's reference."""
    c, k = x.shape[1], g.numel()
    x = F.conv2d(x, g.view(1, 1, k, 1).expand(c, 1, k, 1), padding=(k // 2, 0), groups=c)
    return F.conv2d(x, g.view(1, 1, 1, k).expand(c, 1, 1, k), padding=(0, k // 2), groups=c)


def _blur(x: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """The blur (no autograd): on the CPU the numba kernel (core/render/blur_cpu.py), 8-10x
    faster than the convolutions (bench/blur.py)."""
    if x.device.type == "cpu" and x.dtype in (torch.float32, torch.float64):
        from ..render.blur_cpu import separable_blur
        return torch.from_numpy(separable_blur(x.detach()[0].numpy(), g.numpy()))[None]
    return _blur_conv(x, g)


C1, C2 = 0.01 ** 2, 0.03 ** 2


class _SSIM(torch.autograd.Function):
    """Per-pixel SSIM of x against y, (1, C, H, W) each, with its gradient written out: with the
    local means mu, second moments e and the blur B (its own adjoint: a symmetric window, zero
    padding), dL/dx = B(dL/dmu_x) + 2 x B(dL/de_xx) + y B(dL/de_xy). Three blurs instead of the
    autograd graph of some twenty image-sized operations."""

    @staticmethod
    def forward(ctx, x, y, g):
        c = x.shape[1]
        mx, my, exx, eyy, exy = _blur(torch.cat([x, y, x * x, y * y, x * y], 1), g).split(c, 1)
        a1, a2 = 2 * mx * my + C1, 2 * (exy - mx * my) + C2
        b1, b2 = mx * mx + my * my + C1, (exx - mx * mx) + (eyy - my * my) + C2
        s = (a1 * a2) / (b1 * b2)
        ctx.save_for_backward(x, y, mx, my, a1, a2, b1, b2, s)
        ctx.g = g
        return s

    @staticmethod
    def backward(ctx, grad):
        x, y, mx, my, a1, a2, b1, b2, s = ctx.saved_tensors
        t = grad * s
        d_exy = 2 * t / a2
        out = []
        for u, v, mu, mv, want in ((x, y, mx, my, ctx.needs_input_grad[0]), (y, x, my, mx, ctx.needs_input_grad[1])):
            if not want:
                out.append(None)
                continue
            d_mu = 2 * t * (mv / a1 - mv / a2 - mu / b1 + mu / b2)
            b_mu, b_e, b_exy = _blur(torch.cat([d_mu, -t / b2, d_exy], 1).contiguous(), ctx.g).split(u.shape[1], 1)
            out.append(b_mu + 2 * u * b_e + v * b_exy)
        return out[0], out[1], None


def ssim_map(img: torch.Tensor, gt: torch.Tensor, size: int = 11, sigma: float = 1.5) -> torch.Tensor:
    """img, gt: (H, W, C) in [0, 1] -> per-pixel SSIM (H, W, C) (zero padding, as INRIA)."""
    x = img.permute(2, 0, 1)[None].contiguous()
    y = gt.permute(2, 0, 1)[None].contiguous()
    g = _window_1d(size, sigma, img.dtype, str(img.device))
    return _SSIM.apply(x, y, g)[0].permute(1, 2, 0)


def ssim_map_reference(img: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """:func:`ssim_map` as INRIA writes it, differentiated by autograd through the depthwise
    convolutions: the reference of the tests and bench/blur.py."""
    c = img.shape[-1]
    x, y = img.permute(2, 0, 1)[None], gt.permute(2, 0, 1)[None]
    mx, my, exx, eyy, exy = _blur_conv(torch.cat([x, y, x * x, y * y, x * y], 1),
                                       _window_1d(11, 1.5, img.dtype, str(img.device))).split(c, 1)
    sxx, syy, sxy = exx - mx ** 2, eyy - my ** 2, exy - mx * my
    m = ((2 * mx * my + C1) * (2 * sxy + C2)) / ((mx ** 2 + my ** 2 + C1) * (sxx + syy + C2))
    return m[0].permute(1, 2, 0)


def ssim(img: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    return ssim_map(img, gt).mean()


def photometric_loss(img: torch.Tensor, gt: torch.Tensor, lambda_dssim: float = 0.2) -> torch.Tensor:
    """INRIA 3DGS loss: (1 - l) * L1 + l * (1 - SSIM)."""
    return (1 - lambda_dssim) * (img - gt).abs().mean() + lambda_dssim * (1 - ssim(img, gt))
