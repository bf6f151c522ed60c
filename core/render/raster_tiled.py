"""Tiled rasterization in plain PyTorch: the path for CUDA (and any device without the numba kernels).

The same function as core/render/raster_torch.py (the same skip and stop rules, the same depth
order), but each 16x16 tile is composited only against the Gaussians whose pixel rectangles
(raster_cpu.rect_record's, which hold every pixel a Gaussian can touch) reach it, so work and
memory grow with the (pixel, Gaussian) pairs of tiles, not with pixels x Gaussians. Tiles are
processed in chunks of a bounded number of pairs, each under activation checkpointing: backward
recomputes one chunk at a time, so peak memory is one chunk's, whatever the image size.
"""
from __future__ import annotations

import torch
from torch.utils.checkpoint import checkpoint

from .raster_cpu import ALPHA_MAX, ALPHA_MIN, POWER_MIN, T_MIN

CHUNK_PAIRS = 1 << 22   # (tile pixel, Gaussian) pairs per chunk: ~16 float tensors of this size at once


def _instances(means2d, conics, opacities, depths, radii, width, height, tile):
    """Per tile (row-major, ceil(W/tile) x ceil(H/tile)): the Gaussians that can touch it, front to
    back. Returns (counts per tile, starts per tile, Gaussian index per instance)."""
    ntx, nty = -(-width // tile), -(-height // tile)
    order = torch.argsort(depths, stable=True)
    order = order[radii[order] > 0]
    m, con, op = means2d[order], conics[order], opacities[order]
    det = con[:, 0] * con[:, 2] - con[:, 1] ** 2
    pt = torch.log(ALPHA_MIN / op.clamp_min(1e-30)).clamp_min(POWER_MIN)
    det_s = torch.where(det > 0, det, torch.ones_like(det))
    hx = torch.sqrt(-2 * pt * con[:, 2] / det_s) * (1 + 1e-4) + 1e-3
    hy = torch.sqrt(-2 * pt * con[:, 0] / det_s) * (1 + 1e-4) + 1e-3
    x0 = torch.ceil(m[:, 0] - hx - 0.5).clamp_min(0)
    x1 = torch.floor(m[:, 0] + hx - 0.5).clamp_max(width - 1)
    y0 = torch.ceil(m[:, 1] - hy - 0.5).clamp_min(0)
    y1 = torch.floor(m[:, 1] + hy - 0.5).clamp_max(height - 1)
    ok = ((op > ALPHA_MIN) & (det > 0) & torch.isfinite(hx) & torch.isfinite(hy) & torch.isfinite(m).all(1)
          & (x0 <= x1) & (y0 <= y1))
    order, x0, x1, y0, y1 = order[ok], x0[ok], x1[ok], y0[ok], y1[ok]
    tx0, tx1 = (x0 // tile).long(), (x1 // tile).long()
    ty0, ty1 = (y0 // tile).long(), (y1 // tile).long()
    nx = tx1 - tx0 + 1
    cnt = nx * (ty1 - ty0 + 1)
    dev = means2d.device
    gid = torch.repeat_interleave(torch.arange(len(order), device=dev), cnt)
    local = torch.arange(len(gid), device=dev) - torch.repeat_interleave(torch.cumsum(cnt, 0) - cnt, cnt)
    tid = (ty0[gid] + local // nx[gid]) * ntx + tx0[gid] + local % nx[gid]
    srt = torch.argsort(tid, stable=True)          # stable: front to back within each tile
    counts = torch.bincount(tid, minlength=ntx * nty)
    return counts, torch.cumsum(counts, 0) - counts, order[gid[srt]]


def _composite(means2d, conics, opacities, colors, depths, gi, valid, px, py):
    """Tiles (T, P pixels) against their Gaussians gi (T, L): colour (T, P, 3), depth and alpha (T, P)."""
    dx = means2d[gi, 0][:, None, :] - px[:, :, None]
    dy = means2d[gi, 1][:, None, :] - py[:, :, None]
    a, b, c = (conics[gi, k][:, None, :] for k in range(3))
    power = -0.5 * (a * dx * dx + c * dy * dy) - b * dx * dy
    alpha = torch.clamp(opacities[gi][:, None, :] * torch.exp(power), max=ALPHA_MAX)
    ok = (power >= POWER_MIN) & (power <= 0) & (alpha >= ALPHA_MIN) & valid[:, None, :]
    alpha = torch.where(ok, alpha, torch.zeros_like(alpha))
    t_after = torch.cumprod(1 - alpha, dim=2)
    alpha = torch.where(t_after.detach() >= T_MIN, alpha, torch.zeros_like(alpha))
    t_incl = torch.cumprod(1 - alpha, dim=2)
    w = alpha * torch.cat([torch.ones_like(t_incl[..., :1]), t_incl[..., :-1]], 2)
    return (torch.einsum("tpl,tlc->tpc", w, colors[gi]), torch.einsum("tpl,tl->tp", w, depths[gi]),
            1 - t_incl[..., -1])


def rasterize_tiled(means2d, conics, opacities, colors, depths, radii, width: int, height: int,
                    tile: int = 16, chunk_pairs: int = CHUNK_PAIRS):
    """Returns (color (H,W,3) premultiplied, depth (H,W), alpha (H,W)), as rasterize_torch."""
    dev, dt = means2d.device, means2d.dtype
    with torch.no_grad():
        counts, starts, inst = _instances(means2d.detach(), conics.detach(), opacities.detach(), depths.detach(),
                                          radii, width, height, tile)
    ntx = -(-width // tile)
    ly, lx = torch.meshgrid(torch.arange(tile, device=dev), torch.arange(tile, device=dev), indexing="ij")
    ly, lx = ly.reshape(-1), lx.reshape(-1)
    tiles = torch.nonzero(counts).squeeze(1)
    tiles = tiles[torch.argsort(counts[tiles], descending=True, stable=True)]
    cnt = counts[tiles].tolist()
    grad = torch.is_grad_enabled() and any(x.requires_grad for x in (means2d, conics, opacities, colors, depths))
    pids, parts = [], []
    i = 0
    while i < len(tiles):
        lmax = cnt[i]                                   # the longest list of the chunk (sorted)
        j = min(len(tiles), i + max(1, chunk_pairs // (lmax * tile * tile)))
        t = tiles[i:j]
        k = torch.arange(lmax, device=dev)
        valid = k[None] < counts[t][:, None]
        gi = inst[(starts[t][:, None] + k[None]).clamp_max(len(inst) - 1)]
        xs = (t % ntx)[:, None] * tile + lx[None]
        ys = (t // ntx)[:, None] * tile + ly[None]
        px, py = xs.to(dt) + 0.5, ys.to(dt) + 0.5
        args = (means2d, conics, opacities, colors, depths, gi, valid, px, py)
        c, d, a = checkpoint(_composite, *args, use_reentrant=False) if grad else _composite(*args)
        inside = ((xs < width) & (ys < height)).reshape(-1)
        pids.append((ys * width + xs).reshape(-1)[inside])
        parts.append(torch.cat([c.reshape(-1, 3), d.reshape(-1, 1), a.reshape(-1, 1)], 1)[inside])
        i = j
    out = torch.zeros(height * width, 5, device=dev, dtype=dt)   # pixels no Gaussian reaches stay 0
    if pids:
        out = out.index_copy(0, torch.cat(pids), torch.cat(parts))
    return out[:, :3].reshape(height, width, 3), out[:, 3].reshape(height, width), out[:, 4].reshape(height, width)
