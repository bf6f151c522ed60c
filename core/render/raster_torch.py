"""Plain-PyTorch reference for the 2D rasterization stage (differentiable by autograd).

Computes exactly what core/render/raster_cpu.py computes (same skip and stop rules), densely over
(pixel, Gaussian) pairs. Used to test the fast kernel, as a float64 brute force, and as the
path on CUDA until a dedicated kernel exists. Pixels are processed in row blocks, each block
only against the Gaussians whose bounding boxes reach it, so memory stays bounded.
"""
from __future__ import annotations

import torch

from .raster_cpu import ALPHA_MAX, ALPHA_MIN, POWER_MIN, T_MIN


def rasterize_torch(means2d, conics, opacities, colors, depths, radii, width: int, height: int,
                    rows_per_block: int = 16):
    """Returns (color (H,W,3) premultiplied, depth (H,W), alpha (H,W))."""
    dev, dt = means2d.device, means2d.dtype
    order = torch.argsort(depths.detach(), stable=True)
    vis = radii[order] > 0
    order = order[vis]
    m, con, op, col, z = means2d[order], conics[order], opacities[order], colors[order], depths[order]
    r = radii[order].to(dt)
    out_c, out_d, out_a = [], [], []
    xs = torch.arange(width, device=dev, dtype=dt) + 0.5
    for y0 in range(0, height, rows_per_block):
        y1 = min(height, y0 + rows_per_block)
        ys = torch.arange(y0, y1, device=dev, dtype=dt) + 0.5
        sel = ((m[:, 1] + r) >= y0) & ((m[:, 1] - r) < y1) & ((m[:, 0] + r) >= 0) & ((m[:, 0] - r) < width)
        idx = torch.nonzero(sel).squeeze(1)
        npx = (y1 - y0) * width
        if idx.numel() == 0:
            out_c.append(torch.zeros(npx, 3, device=dev, dtype=dt))
            out_d.append(torch.zeros(npx, device=dev, dtype=dt))
            out_a.append(torch.zeros(npx, device=dev, dtype=dt))
            continue
        py, px = torch.meshgrid(ys, xs, indexing="ij")
        dx = m[idx, 0][None] - px.reshape(-1, 1)
        dy = m[idx, 1][None] - py.reshape(-1, 1)
        a, b, c = con[idx, 0][None], con[idx, 1][None], con[idx, 2][None]
        power = -0.5 * (a * dx * dx + c * dy * dy) - b * dx * dy
        alpha = torch.clamp(op[idx][None] * torch.exp(power), max=ALPHA_MAX)
        ok = (power >= POWER_MIN) & (power <= 0) & (alpha >= ALPHA_MIN)
        alpha = torch.where(ok, alpha, torch.zeros_like(alpha))
        t_after = torch.cumprod(1 - alpha, dim=1)
        # T is non-increasing, so "stop before T < 1e-4" keeps exactly the prefix below
        alpha = torch.where(t_after.detach() >= T_MIN, alpha, torch.zeros_like(alpha))
        t_incl = torch.cumprod(1 - alpha, dim=1)
        t_before = torch.cat([torch.ones_like(t_incl[:, :1]), t_incl[:, :-1]], 1)
        w = alpha * t_before
        out_c.append(w @ col[idx])
        out_d.append(w @ z[idx])
        out_a.append(1 - t_incl[:, -1])
    color = torch.cat(out_c).reshape(height, width, 3)
    depth = torch.cat(out_d).reshape(height, width)
    alpha = torch.cat(out_a).reshape(height, width)
    return color, depth, alpha
