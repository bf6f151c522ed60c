"""Tile-based Gaussian rasterization kernels for the CPU, compiled on the fly with numba.

Inputs are the projected 2D Gaussians (see core/render/__init__.py). The kernels compute, per pixel,
front-to-back alpha compositing:

    C = sum_i c_i a_i T_i,   D = sum_i z_i a_i T_i,   A = 1 - prod_i (1 - a_i)

with a_i = min(0.99, o_i exp(power_i)), a Gaussian skipped when its Mahalanobis power is
below -4.5 (outside 3 sigma) or a_i < 1/255, and compositing stopped before T would drop
below 1e-4. These rules do not depend on the tiling, so the plain-torch reference
(core/render/raster_torch.py) computes exactly the same function.

Work is split by 16x16 tiles across threads (numba prange); within a tile the per-pixel work
runs on 8-pixel vectors (AVX2-width LLVM vector code, core/render/simd.py). Gradients are
accumulated per (tile, Gaussian) instance, each owned by one tile, then reduced serially: no
atomics, and the result is deterministic whatever the thread count.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

from .simd import LANES, block_dx, block_dy, count, hsum, row_dx, row_dy, select, vload2, vmax, vmin, vstore2

ALPHA_MIN = np.float32(1.0 / 255.0)
ALPHA_MAX = np.float32(0.99)
T_MIN = np.float32(1e-4)
POWER_MIN = np.float32(-4.5)  # 3 sigma
POWER_FLOOR = np.float32(-8.0)  # the vector loops clamp power to [POWER_FLOOR, 0] before exp()

# instance record columns
_MX, _MY, _CA, _CB, _CC, _OP, _R, _G, _B, _Z, _PT = range(11)
NREC = 11

_jit = dict(nogil=True, cache=True, error_model="numpy")
# fast-math without nnan/ninf, so NaN/inf checks stay meaningful
FAST = {"contract", "arcp", "reassoc", "nsz", "afn"}


@nb.njit(inline="always", **_jit)
def rect_record(g, mx, my, a, b, c, op, cr, cg, cbl, z, radius, width, height, rect, grec):
    """Gaussian g's inclusive pixel rectangle holding every pixel centre it can touch (3 sigma,
    or less where low opacity makes alpha < 1/255 sooner; x0 > x1 if none) into rect[g], and
    its instance record into grec[g]."""
    rect[g, 0] = 1; rect[g, 1] = 0; rect[g, 2] = 1; rect[g, 3] = 0
    if radius <= 0 or not op > ALPHA_MIN:
        return
    det = a * c - b * b
    if not det > 0.0:
        return
    # power below which alpha < 1/255 (or outside 3 sigma): skip without exp()
    pt = max(POWER_MIN, math.log(ALPHA_MIN / op))
    k2 = -2.0 * pt
    hx = math.sqrt(k2 * c / det) * (1.0 + 1e-4) + 1e-3
    hy = math.sqrt(k2 * a / det) * (1.0 + 1e-4) + 1e-3
    if not (math.isfinite(hx) and math.isfinite(hy) and math.isfinite(mx) and math.isfinite(my)):
        return
    x0 = max(0.0, math.ceil(mx - hx - 0.5)); x1 = min(width - 1.0, math.floor(mx + hx - 0.5))
    y0 = max(0.0, math.ceil(my - hy - 0.5)); y1 = min(height - 1.0, math.floor(my + hy - 0.5))
    if x0 > x1 or y0 > y1:
        return
    rect[g, 0] = int(x0); rect[g, 1] = int(x1); rect[g, 2] = int(y0); rect[g, 3] = int(y1)
    grec[g, _MX] = mx; grec[g, _MY] = my
    grec[g, _CA] = a; grec[g, _CB] = b; grec[g, _CC] = c
    grec[g, _OP] = op; grec[g, _PT] = pt
    grec[g, _R] = cr; grec[g, _G] = cg; grec[g, _B] = cbl
    grec[g, _Z] = z


@nb.njit(parallel=True, **_jit)
def _pixel_rects(means2d, conics, opacities, colors, depths, radii, width, height):
    """Per Gaussian: its pixel rectangle and instance record (rect_record)."""
    n = means2d.shape[0]
    rect = np.empty((n, 4), np.int32)
    grec = np.empty((n, NREC), np.float32)
    for g in nb.prange(n):
        rect_record(g, means2d[g, 0], means2d[g, 1], conics[g, 0], conics[g, 1], conics[g, 2], opacities[g],
                    colors[g, 0], colors[g, 1], colors[g, 2], depths[g], radii[g], width, height, rect, grec)
    return rect, grec


@nb.njit(**_jit)
def _depth_order(rect, depths):
    """Indices of the Gaussians with a non-empty rect, sorted by depth, ties by index, NaN last:
    the order of a stable argsort, by an LSD radix sort (3 x 11 bits) of order-preserving keys
    made from the float32 bit patterns (-0.0 and +0.0 equal)."""
    n = rect.shape[0]
    d32 = np.empty(n, np.float32)
    for g in range(n):  # the kernels' precision (float32 inputs: an exact copy); a loop compiles 4 s faster
        d32[g] = depths[g]
    bits = d32.view(np.uint32)
    m = 0
    for g in range(n):
        if rect[g, 0] <= rect[g, 1]:
            m += 1
    key = np.empty(m, np.int64)
    idx = np.empty(m, np.int32)
    j = 0
    for g in range(n):
        if rect[g, 0] > rect[g, 1]:
            continue
        d = d32[g]
        b = np.int64(bits[g])
        if d != d:
            k = np.int64(0xFFFFFFFF)
        elif d == 0:
            k = np.int64(0x80000000)
        elif b >= 0x80000000:  # negative: reverse the order of the magnitudes
            k = np.int64(0xFFFFFFFF) - b
        else:
            k = b + np.int64(0x80000000)
        key[j] = k
        idx[j] = g
        j += 1
    key2 = np.empty(m, np.int64)
    idx2 = np.empty(m, np.int32)
    for shift in (0, 11, 22):
        cnt = np.zeros(2049, np.int64)
        for j in range(m):
            cnt[((key[j] >> shift) & 0x7FF) + 1] += 1
        single = False
        for v in range(2049):
            single = single or cnt[v] == m
        if single:
            continue  # one digit value: this pass would not move anything
        for v in range(2048):
            cnt[v + 1] += cnt[v]
        for j in range(m):
            v = (key[j] >> shift) & 0x7FF
            c = cnt[v]
            key2[c] = key[j]
            idx2[c] = idx[j]
            cnt[v] = c + 1
        key, key2 = key2, key
        idx, idx2 = idx2, idx
    return idx


@nb.njit(**_jit)
def _bin(rect, depths, width, height, tile):
    """Depth-sorted instance list per tile (offsets into ``inst``)."""
    n = rect.shape[0]
    ntx = (width + tile - 1) // tile
    nty = (height + tile - 1) // tile
    counts = np.zeros(ntx * nty + 1, np.int64)
    # tile range of each rect (pixel coordinates are >= 0; a shift for power-of-two tiles)
    trect = np.empty((n, 4), np.int32)
    shift = -1
    if tile > 0 and tile & (tile - 1) == 0:
        shift = 0
        while (1 << shift) < tile:
            shift += 1
    for g in range(n):
        if rect[g, 0] > rect[g, 1]:
            continue
        for j in range(4):
            trect[g, j] = rect[g, j] >> shift if shift >= 0 else rect[g, j] // tile
        for ty in range(trect[g, 2], trect[g, 3] + 1):
            for tx in range(trect[g, 0], trect[g, 1] + 1):
                counts[ty * ntx + tx + 1] += 1
    offsets = np.cumsum(counts)
    inst = np.empty(offsets[-1], np.int32)
    cursor = offsets[:-1].copy()
    order = _depth_order(rect, depths)  # stable: deterministic ties
    for k in range(order.shape[0]):
        g = order[k]
        for ty in range(trect[g, 2], trect[g, 3] + 1):
            for tx in range(trect[g, 0], trect[g, 1] + 1):
                t = ty * ntx + tx
                inst[cursor[t]] = g
                cursor[t] += 1
    return offsets, inst


@nb.njit(parallel=True, **_jit)
def _gather(inst, rect, grec):
    """Pack per-instance records contiguously so the loops stream memory."""
    m = inst.shape[0]
    rec = np.empty((m, NREC), np.float32)
    irect = np.empty((m, 4), np.int32)
    for k in nb.prange(m):
        g = inst[k]
        for j in range(NREC):
            rec[k, j] = grec[g, j]
        for j in range(4):
            irect[k, j] = rect[g, j]
    return rec, irect


@nb.njit(inline="always", fastmath=FAST, **_jit)
def fast_exp(x):
    """exp(x) for x in [-4.5, 0] (float32, relative error ~1e-7): exp(x/8)^8 by Taylor.
    Scalars and vectors alike."""
    y = x * np.float32(0.125)
    p = np.float32(1.0) + y * (np.float32(1.0) + y * (np.float32(0.5) + y * (np.float32(1 / 6) + y * (
        np.float32(1 / 24) + y * (np.float32(1 / 120) + y * (np.float32(1 / 720) + y * np.float32(1 / 5040)))))))
    p = p * p
    p = p * p
    return p * p


@nb.njit(inline="always", **_jit)
def _row_span(mx, my, ca, cb, cc, pt, py, x0, x1):
    """Pixels of row ``py`` in [x0, x1] whose centre can satisfy power >= pt (with a margin)."""
    dy = my - (py + np.float32(0.5))
    # power >= pt  <=>  ca dx^2 + 2 cb dy dx + cc dy^2 + 2 pt <= 0
    disc = cb * cb * dy * dy - ca * (cc * dy * dy + 2 * pt)
    if disc < 0:
        return dy, 1, 0
    r = math.sqrt(disc)
    lo = (-cb * dy - r) / ca - np.float32(1e-3)
    hi = (-cb * dy + r) / ca + np.float32(1e-3)
    # dx = mx - (px + 0.5) in [lo, hi]  <=>  px in [mx - 0.5 - hi, mx - 0.5 - lo]
    a = max(x0, int(math.ceil(mx - np.float32(0.5) - hi)))
    b = min(x1, int(math.floor(mx - np.float32(0.5) - lo)))
    return dy, a, b


# The per-pixel loops work on 8 pixels at a time: a row of 8 (rows of wider rectangles are first
# narrowed to the span the ellipse can reach), or a 4x2 block for rectangles at most 4 pixels
# wide, most of them. Per-pixel state lives in tile buffers, one array per quantity, with rows
# tile + 8 apart and one row more than the tile: a vector that starts in the tile's last column
# or row stays inside (its extra lanes are masked).


@nb.njit(inline="always", **_jit)
def _vector_walk(x0, x1, rs):
    """Lane offsets (column, row), row step and second-half offset of the vectors covering
    columns [x0, x1]."""
    if x1 - x0 < LANES // 2:
        return block_dx(), block_dy(), 2, rs
    return row_dx(), row_dy(), 1, LANES // 2


@nb.njit(inline="always", **_jit)
def _buffer_size(tile):
    return (tile + 1) * (tile + LANES)


# numba kernel, kept specialised: its record unpacking repeats in _backward and fisher._fisher,
# where a shared helper returning 11 values would cost registers in the hot per-pixel loop
@nb.njit(parallel=True, fastmath=FAST, **_jit)
def _forward(offsets, rec, irect, width, height, tile):
    """Per tile, Gaussians front to back, each over the pixels of its rectangle within the tile."""
    ntx = (width + tile - 1) // tile
    nty = (height + tile - 1) // tile
    rs = tile + LANES
    nn = _buffer_size(tile)
    color = np.empty((height, width, 3), np.float32)
    depth = np.empty((height, width), np.float32)
    trans = np.empty((height, width), np.float32)
    last = np.empty((height, width), np.int32)
    # tile buffers: transmittance, colour, depth, done (0/1), 1 + last contributor
    for t in nb.prange(ntx * nty):
        bT = np.empty(nn, np.float32); bR = np.empty(nn, np.float32)
        bG = np.empty(nn, np.float32); bB = np.empty(nn, np.float32)
        bZ = np.empty(nn, np.float32); bD = np.empty(nn, np.float32)
        bL = np.empty(nn, np.int32)
        ty = t // ntx
        tx = t - ty * ntx
        ox = tx * tile; oy = ty * tile
        ex = min(width, ox + tile) - 1; ey = min(height, oy + tile) - 1
        npx = (ex - ox + 1) * (ey - oy + 1)
        start = offsets[t]
        for i in range(nn):
            bT[i] = 1; bR[i] = 0; bG[i] = 0; bB[i] = 0; bZ[i] = 0; bD[i] = 0; bL[i] = start
        ndone = 0
        for k in range(start, offsets[t + 1]):
            x0 = max(irect[k, 0], ox); x1 = min(irect[k, 1], ex)
            y0 = max(irect[k, 2], oy); y1 = min(irect[k, 3], ey)
            mx = rec[k, _MX]; my = rec[k, _MY]
            ca = rec[k, _CA]; cb = rec[k, _CB]; cc = rec[k, _CC]
            op = rec[k, _OP]; pt = rec[k, _PT]
            cr = rec[k, _R]; cg = rec[k, _G]; cbl = rec[k, _B]; cz = rec[k, _Z]
            kk = np.int32(k + 1)
            lx, ly, rstep, half = _vector_walk(x0, x1, rs)
            for py in range(y0, y1 + 1, rstep):
                xa = x0; xb = x1
                if x1 - x0 >= LANES:
                    _, xa, xb = _row_span(mx, my, ca, cb, cc, pt, py, x0, x1)
                dy = (my - np.float32(py) - np.float32(0.5)) - ly
                in_rows = ly <= np.float32(y1 - py)
                row = (py - oy) * rs - ox
                for cs in range(xa, xb + 1, LANES):
                    i = row + cs
                    j = i + half
                    dx = (mx - np.float32(cs) - np.float32(0.5)) - lx
                    power = np.float32(-0.5) * (ca * dx * dx + cc * dy * dy) - cb * dx * dy
                    # clamped: no overflow in the lanes the mask drops
                    a = vmin(op * fast_exp(vmin(vmax(power, POWER_FLOOR), np.float32(0))), ALPHA_MAX)
                    T = vload2(bT, i, j)
                    tt = T * (np.float32(1) - a)
                    ok = (in_rows & (lx <= np.float32(xb - cs)) & (power >= pt) & (power <= np.float32(0))
                          & (a >= ALPHA_MIN) & (vload2(bD, i, j) == np.float32(0)))
                    c = ok & (tt >= T_MIN)
                    w = a * T
                    r = vload2(bR, i, j); vstore2(bR, i, j, select(c, r + cr * w, r))
                    g = vload2(bG, i, j); vstore2(bG, i, j, select(c, g + cg * w, g))
                    b = vload2(bB, i, j); vstore2(bB, i, j, select(c, b + cbl * w, b))
                    z = vload2(bZ, i, j); vstore2(bZ, i, j, select(c, z + cz * w, z))
                    vstore2(bT, i, j, select(c, tt, T))
                    vstore2(bL, i, j, select(c, kk, vload2(bL, i, j)))
                    stop = ok & (tt < T_MIN)
                    nstop = count(stop)
                    if nstop:
                        vstore2(bD, i, j, select(stop, np.float32(1), vload2(bD, i, j)))
                        ndone += nstop
            if ndone == npx:
                break
        for py in range(oy, ey + 1):
            for px in range(ox, ex + 1):
                i = (py - oy) * rs + px - ox
                color[py, px, 0] = bR[i]; color[py, px, 1] = bG[i]; color[py, px, 2] = bB[i]
                depth[py, px] = bZ[i]; trans[py, px] = bT[i]; last[py, px] = bL[i]
    return color, depth, trans, last


# numba kernel, kept specialised and whole: the reverse pass of _forward, one loop
@nb.njit(parallel=True, fastmath=FAST, **_jit)
def _backward(offsets, rec, irect, last, trans, g_color, g_depth, g_alpha, width, height, tile):
    """Per-instance gradients: columns mx, my, ca, cb, cc, op, r, g, b, z.
    Per tile, Gaussians back to front from each pixel's last contributor, with T_i recovered
    from the final T; dL/da_i = T_i c_i.g - (B_i - T_final g_A) / (1 - a_i), where
    B_i = sum_{j > i} a_j T_j c_j.g is what lies behind (c = rgb and depth, g = dL/d(rgb, depth))."""
    ntx = (width + tile - 1) // tile
    nty = (height + tile - 1) // tile
    rs = tile + LANES
    nn = _buffer_size(tile)
    grad = np.empty((rec.shape[0], 10), np.float32)
    # tile buffers (zeros: finite in the lanes outside the image): T, B, T_final g_A,
    # dL/d(rgb, depth), last contributor + 1
    for t in nb.prange(ntx * nty):
        bT = np.zeros(nn, np.float32); bB = np.zeros(nn, np.float32)
        bQ = np.zeros(nn, np.float32)
        gR = np.zeros(nn, np.float32); gG = np.zeros(nn, np.float32)
        gB = np.zeros(nn, np.float32); gZ = np.zeros(nn, np.float32)
        bL = np.zeros(nn, np.int32)
        ty = t // ntx
        tx = t - ty * ntx
        ox = tx * tile; oy = ty * tile
        ex = min(width, ox + tile) - 1; ey = min(height, oy + tile) - 1
        start = offsets[t]
        kmax = start
        for py in range(oy, ey + 1):
            for px in range(ox, ex + 1):
                i = (py - oy) * rs + px - ox
                bT[i] = trans[py, px]; bB[i] = 0; bQ[i] = trans[py, px] * g_alpha[py, px]
                gR[i] = g_color[py, px, 0]; gG[i] = g_color[py, px, 1]; gB[i] = g_color[py, px, 2]
                gZ[i] = g_depth[py, px]
                bL[i] = last[py, px]
                kmax = max(kmax, last[py, px])
        for k in range(kmax - 1, start - 1, -1):
            x0 = max(irect[k, 0], ox); x1 = min(irect[k, 1], ex)
            y0 = max(irect[k, 2], oy); y1 = min(irect[k, 3], ey)
            mx = rec[k, _MX]; my = rec[k, _MY]
            ca = rec[k, _CA]; cb = rec[k, _CB]; cc = rec[k, _CC]
            op = rec[k, _OP]; pt = rec[k, _PT]
            cr = rec[k, _R]; cg = rec[k, _G]; cbl = rec[k, _B]; cz = rec[k, _Z]
            kk = np.int32(k)
            # sums over the pixels of u = dL/dG / op, u dx, u dy, u dx^2, u dx dy, u dy^2 and of
            # dL/d(rgb, depth); the shape gradients follow from them per instance
            s_u = s_x = s_y = s_xx = s_xy = s_yy = s_r = s_g = s_b = s_z = row_dy()  # zeros
            lx, ly, rstep, half = _vector_walk(x0, x1, rs)
            for py in range(y0, y1 + 1, rstep):
                xa = x0; xb = x1
                if x1 - x0 >= LANES:
                    _, xa, xb = _row_span(mx, my, ca, cb, cc, pt, py, x0, x1)
                dy = (my - np.float32(py) - np.float32(0.5)) - ly
                in_rows = ly <= np.float32(y1 - py)
                row = (py - oy) * rs - ox
                for cs in range(xa, xb + 1, LANES):
                    i = row + cs
                    j = i + half
                    dx = (mx - np.float32(cs) - np.float32(0.5)) - lx
                    power = np.float32(-0.5) * (ca * dx * dx + cc * dy * dy) - cb * dx * dy
                    G = fast_exp(vmin(vmax(power, POWER_FLOOR), np.float32(0)))
                    raw = op * G
                    a = vmin(raw, ALPHA_MAX)
                    m = (in_rows & (lx <= np.float32(xb - cs)) & (power >= pt) & (power <= np.float32(0))
                         & (a >= ALPHA_MIN) & (vload2(bL, i, j) > kk))
                    # masked lanes contribute exact zeros, whatever their buffers hold
                    gr = select(m, vload2(gR, i, j), np.float32(0)); gg = select(m, vload2(gG, i, j), np.float32(0))
                    gb = select(m, vload2(gB, i, j), np.float32(0)); gd = select(m, vload2(gZ, i, j), np.float32(0))
                    inv = np.float32(1) / (np.float32(1) - a)
                    T = vload2(bT, i, j)
                    Ti = T * inv
                    w = select(m, a * Ti, np.float32(0))
                    s_r = s_r + w * gr; s_g = s_g + w * gg; s_b = s_b + w * gb; s_z = s_z + w * gd
                    cdot = cr * gr + cg * gg + cbl * gb + cz * gd
                    B = vload2(bB, i, j)
                    vstore2(bT, i, j, select(m, Ti, T))
                    vstore2(bB, i, j, select(m, B + w * cdot, B))
                    # clamped alpha: no gradient to opacity or shape
                    g_a = select(m & (raw <= ALPHA_MAX), Ti * cdot - inv * (B - vload2(bQ, i, j)), np.float32(0))
                    u = G * g_a
                    ux = u * dx
                    uy = u * dy
                    s_u = s_u + u; s_x = s_x + ux; s_y = s_y + uy
                    s_xx = s_xx + ux * dx; s_xy = s_xy + ux * dy; s_yy = s_yy + uy * dy
            # power = -(ca dx^2 + cc dy^2) / 2 - cb dx dy, with dx = mx - px, dy = my - py
            x = op * hsum(s_x); y = op * hsum(s_y)
            grad[k, 0] = -(ca * x + cb * y); grad[k, 1] = -(cc * y + cb * x)
            grad[k, 2] = np.float32(-0.5) * op * hsum(s_xx); grad[k, 3] = -op * hsum(s_xy)
            grad[k, 4] = np.float32(-0.5) * op * hsum(s_yy); grad[k, 5] = hsum(s_u)
            grad[k, 6] = hsum(s_r); grad[k, 7] = hsum(s_g); grad[k, 8] = hsum(s_b); grad[k, 9] = hsum(s_z)
        for k in range(kmax, offsets[t + 1]):  # behind every pixel's last contributor
            for j in range(10):
                grad[k, j] = 0
    return grad


@nb.njit(**_jit)
def _reduce(inst, grad, n):
    out = np.zeros((n, 10), np.float32)
    for k in range(inst.shape[0]):
        g = inst[k]
        for j in range(10):
            out[g, j] += grad[k, j]
    return out


class CpuRasterizer:
    """Forward/backward on numpy float32 arrays; keeps what backward needs between calls."""

    def __init__(self, tile: int = 16):
        self.tile = tile

    def forward(self, means2d, conics, opacities, colors, depths, radii, width, height):
        rect, grec = _pixel_rects(means2d, conics, opacities, colors, depths, radii, width, height)
        return self.forward_rects(rect, grec, depths, width, height)

    def forward_rects(self, rect, grec, depths, width, height):
        """forward() from the rectangles and records (rect_record) of the Gaussians."""
        offsets, inst = _bin(rect, depths, width, height, self.tile)
        rec, irect = _gather(inst, rect, grec)
        color, depth, trans, last = _forward(offsets, rec, irect, width, height, self.tile)
        self.saved = (offsets, inst, rec, irect, last, trans, width, height, rect.shape[0])
        return color, depth, 1.0 - trans

    def backward(self, g_color, g_depth, g_alpha):
        offsets, inst, rec, irect, last, trans, width, height, n = self.saved
        grad = _backward(offsets, rec, irect, last, trans, g_color, g_depth, g_alpha, width, height, self.tile)
        out = _reduce(inst, grad, n)
        self.saved = None
        return out  # (N, 10): mx, my, ca, cb, cc, op, r, g, b, z

    @staticmethod
    def n_instances(offsets) -> int:
        return int(offsets[-1])
