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


C1, C2 = 0.01 ** 2, 0.03 ** 2
_cpu_kernels = True   # False: the torch path on the CPU too (the GPU's; tests and bench/blur.py)


def _numba(x: torch.Tensor) -> bool:
    return _cpu_kernels and x.device.type == "cpu" and x.dtype in (torch.float32, torch.float64)


def _terms(st: torch.Tensor, c: int):
    mx, my, exx, eyy, exy = st.split(c, 1)
    a1, a2 = 2 * mx * my + C1, 2 * (exy - mx * my) + C2
    b1, b2 = mx * mx + my * my + C1, (exx - mx * mx) + (eyy - my * my) + C2
    return mx, my, a1, a2, b1, b2


def _grad_maps(st: torch.Tensor, grad: torch.Tensor, c: int, want_y: bool) -> list[torch.Tensor]:
    """dL/dmu_x, dL/de_xx (= dL/de_yy), dL/de_xy and, with ``want_y``, dL/dmu_y for the upstream
    gradient of the SSIM map: as blur_cpu._ssim_grad_maps, dividing by b1 and b2 only (a1 and a2
    cross zero; SSIM / a2 was 0 / 0 there)."""
    mx, my, a1, a2, b1, b2 = _terms(st, c)
    q = grad / (b1 * b2)
    s, d = q * a1 * a2, q * (a2 - a1)
    r = s * (1 / b2 - 1 / b1)
    maps = [2 * (my * d + mx * r), -s / b2, 2 * q * a1]
    return maps + [2 * (mx * d + my * r)] if want_y else maps


class _SSIM(torch.autograd.Function):
    """Per-pixel SSIM of x against y, (1, C, H, W) each, with its gradient written out: with the
    local means mu, second moments e and the blur B (its own adjoint: a symmetric window, zero
    padding), dL/dx = B(dL/dmu_x) + 2 x B(dL/de_xx) + y B(dL/de_xy). Two blurs instead of the
    autograd graph of some twenty image-sized operations; on the CPU numba kernels
    (core/render/blur_cpu.py), elsewhere torch's."""

    @staticmethod
    def forward(ctx, x, y, g):
        ctx.g = g
        ctx.save_for_backward(x, y)
        if _numba(x):
            from ..render.blur_cpu import ssim_forward
            s, ctx.st = ssim_forward(x[0].numpy(), y[0].numpy(), g.numpy(), C1, C2)
            return torch.from_numpy(s)[None]
        ctx.st = _blur_conv(torch.cat([x, y, x * x, y * y, x * y], 1), g)
        _, _, a1, a2, b1, b2 = _terms(ctx.st, x.shape[1])
        return (a1 * a2) / (b1 * b2)

    @staticmethod
    def backward(ctx, grad):
        x, y = ctx.saved_tensors
        want_y = ctx.needs_input_grad[1]
        if _numba(x):
            from ..render.blur_cpu import ssim_backward
            gx, gy = ssim_backward(ctx.st, x[0].numpy(), y[0].numpy(), grad[0].numpy(), ctx.g.numpy(), C1, C2, want_y)
            return torch.from_numpy(gx)[None], (torch.from_numpy(gy)[None] if want_y else None), None
        c = x.shape[1]
        bl = _blur_conv(torch.cat(_grad_maps(ctx.st, grad, c, want_y), 1), ctx.g).split(c, 1)
        gx = bl[0] + 2 * x * bl[1] + y * bl[2]
        return gx, (bl[3] + 2 * y * bl[1] + x * bl[2]) if want_y else None, None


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
