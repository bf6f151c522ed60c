"""Tile-based Gaussian rasterization kernels for the CPU, compiled on the fly with numba.

Inputs are the projected 2D Gaussians (see core/render/__init__.py). The kernels compute, per pixel,
front-to-back alpha compositing:

    C = sum_i c_i a_i T_i,   D = sum_i z_i a_i T_i,   A = 1 - prod_i (1 - a_i)

with a_i = min(0.99, o_i exp(power_i)), a Gaussian skipped when its Mahalanobis power is
below -4.5 (outside 3 sigma) or a_i < 1/255, and compositing stopped before T would drop
below 1e-4. These rules do not depend on the tiling, so the plain-torch reference
(core/render/raster_torch.py) computes exactly the same function.

Work is split by 16x16 tiles across threads (numba prange). Gradients are accumulated per
(tile, Gaussian) instance, each owned by one tile, then reduced serially: no atomics, and the
result is deterministic whatever the thread count.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

ALPHA_MIN = np.float32(1.0 / 255.0)
ALPHA_MAX = np.float32(0.99)
T_MIN = np.float32(1e-4)
POWER_MIN = np.float32(-4.5)  # 3 sigma

# instance record columns
_MX, _MY, _CA, _CB, _CC, _OP, _R, _G, _B, _Z, _PT = range(11)
NREC = 11

_jit = dict(nogil=True, cache=True, error_model="numpy")
# fast-math without nnan/ninf, so NaN/inf checks stay meaningful
FAST = {"contract", "arcp", "reassoc", "nsz", "afn"}


@nb.njit(parallel=True, **_jit)
def _pixel_rects(means2d, conics, opacities, radii, width, height):
    """Per Gaussian: the inclusive pixel rectangle holding every pixel centre it can touch
    (3 sigma, or less where low opacity makes alpha < 1/255 sooner); x0 > x1 if none."""
    n = means2d.shape[0]
    rect = np.empty((n, 4), np.int32)
    for g in nb.prange(n):
        rect[g, 0] = 1; rect[g, 1] = 0; rect[g, 2] = 1; rect[g, 3] = 0
        op = opacities[g]
        if radii[g] <= 0 or not op > ALPHA_MIN:
            continue
        a = conics[g, 0]; b = conics[g, 1]; c = conics[g, 2]
        det = a * c - b * b
        if not det > 0.0:
            continue
        k2 = -2.0 * max(POWER_MIN, math.log(ALPHA_MIN / op))
        hx = math.sqrt(k2 * c / det) * (1.0 + 1e-4) + 1e-3
        hy = math.sqrt(k2 * a / det) * (1.0 + 1e-4) + 1e-3
        mx = means2d[g, 0]; my = means2d[g, 1]
        if not (math.isfinite(hx) and math.isfinite(hy) and math.isfinite(mx) and math.isfinite(my)):
            continue
        x0 = max(0.0, math.ceil(mx - hx - 0.5)); x1 = min(width - 1.0, math.floor(mx + hx - 0.5))
        y0 = max(0.0, math.ceil(my - hy - 0.5)); y1 = min(height - 1.0, math.floor(my + hy - 0.5))
        if x0 > x1 or y0 > y1:
            continue
        rect[g, 0] = int(x0); rect[g, 1] = int(x1); rect[g, 2] = int(y0); rect[g, 3] = int(y1)
    return rect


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
def _gather(inst, rect, means2d, conics, opacities, colors, depths):
    """Pack per-instance records contiguously so the loops stream memory."""
    m = inst.shape[0]
    rec = np.empty((m, NREC), np.float32)
    irect = np.empty((m, 4), np.int32)
    for k in nb.prange(m):
        g = inst[k]
        op = opacities[g]
        rec[k, _MX] = means2d[g, 0]
        rec[k, _MY] = means2d[g, 1]
        rec[k, _CA] = conics[g, 0]
        rec[k, _CB] = conics[g, 1]
        rec[k, _CC] = conics[g, 2]
        rec[k, _OP] = op
        rec[k, _R] = colors[g, 0]
        rec[k, _G] = colors[g, 1]
        rec[k, _B] = colors[g, 2]
        rec[k, _Z] = depths[g]
        # power below which alpha < 1/255 (or outside 3 sigma): skip without exp()
        rec[k, _PT] = max(POWER_MIN, math.log(ALPHA_MIN / op))
        for j in range(4):
            irect[k, j] = rect[g, j]
    return rec, irect


@nb.njit(inline="always", fastmath=FAST, **_jit)
def fast_exp(x):
    """exp(x) for x in [-4.5, 0] (float32, relative error ~1e-7): exp(x/8)^8 by Taylor."""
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


# Boxes narrower than this many pixels are scanned whole: the per-pixel test is cheaper than the
# square root and divisions of the exact span (same pixels pass either way, same results).
SPAN_MIN_WIDTH = 7


@nb.njit(inline="always", **_jit)
def _row_range(mx, my, ca, cb, cc, pt, py, x0, x1):
    """(dy, xa, xb): the pixels of row ``py`` in [x0, x1] worth testing against the ellipse."""
    if x1 - x0 + 1 >= SPAN_MIN_WIDTH:
        return _row_span(mx, my, ca, cb, cc, pt, py, x0, x1)
    return my - (py + np.float32(0.5)), x0, x1


# per-pixel forward state columns
_SC0, _SC1, _SC2, _SD, _ST = range(5)


# numba kernel, kept specialised: its record unpacking repeats in _backward and fisher._fisher,
# where a shared helper returning 11 values would cost registers in the hot per-pixel loop
@nb.njit(parallel=True, fastmath=FAST, **_jit)
def _forward(offsets, rec, irect, width, height, tile):
    """Per tile, Gaussians front to back, each over the pixels of its ellipse within the tile."""
    ntx = (width + tile - 1) // tile
    nty = (height + tile - 1) // tile
    color = np.zeros((height, width, 3), np.float32)
    depth = np.zeros((height, width), np.float32)
    trans = np.ones((height, width), np.float32)
    last = np.zeros((height, width), np.int64)
    for t in nb.prange(ntx * nty):
        ty = t // ntx
        tx = t - ty * ntx
        ox = tx * tile; oy = ty * tile
        ex = min(width, ox + tile) - 1; ey = min(height, oy + tile) - 1
        npx = (ex - ox + 1) * (ey - oy + 1)
        start = offsets[t]
        st = np.zeros((tile * tile, 5), np.float32)
        st[:, _ST] = 1.0
        lst = np.full(tile * tile, start, np.int64)
        done = np.zeros(tile * tile, np.bool_)
        ndone = 0
        for k in range(start, offsets[t + 1]):
            x0 = max(irect[k, 0], ox); x1 = min(irect[k, 1], ex)
            y0 = max(irect[k, 2], oy); y1 = min(irect[k, 3], ey)
            mx = rec[k, _MX]; my = rec[k, _MY]
            ca = rec[k, _CA]; cb = rec[k, _CB]; cc = rec[k, _CC]
            op = rec[k, _OP]; pt = rec[k, _PT]
            cr = rec[k, _R]; cg = rec[k, _G]; cbl = rec[k, _B]; cz = rec[k, _Z]
            for py in range(y0, y1 + 1):
                dy, xa, xb = _row_range(mx, my, ca, cb, cc, pt, py, x0, x1)
                row = (py - oy) * tile - ox
                for px in range(xa, xb + 1):
                    i = row + px
                    if done[i]:
                        continue
                    dx = mx - (px + np.float32(0.5))
                    power = np.float32(-0.5) * (ca * dx * dx + cc * dy * dy) - cb * dx * dy
                    if power < pt or power > 0:
                        continue
                    a = min(ALPHA_MAX, op * fast_exp(power))
                    if a < ALPHA_MIN:
                        continue
                    T = st[i, _ST]
                    tt = T * (1 - a)
                    if tt < T_MIN:
                        done[i] = True
                        ndone += 1
                        continue
                    w = a * T
                    st[i, _SC0] += cr * w
                    st[i, _SC1] += cg * w
                    st[i, _SC2] += cbl * w
                    st[i, _SD] += cz * w
                    st[i, _ST] = tt
                    lst[i] = k + 1
            if ndone == npx:
                break
        for py in range(oy, ey + 1):
            for px in range(ox, ex + 1):
                i = (py - oy) * tile + px - ox
                color[py, px, 0] = st[i, _SC0]
                color[py, px, 1] = st[i, _SC1]
                color[py, px, 2] = st[i, _SC2]
                depth[py, px] = st[i, _SD]
                trans[py, px] = st[i, _ST]
                last[py, px] = lst[i]
    return color, depth, trans, last


# numba kernel, kept specialised and whole (83 lines): the reverse pass of _forward, one loop
@nb.njit(parallel=True, fastmath=FAST, **_jit)
def _backward(offsets, rec, irect, last, trans, g_color, g_depth, g_alpha, width, height, tile):
    """Per-instance gradients: columns mx, my, ca, cb, cc, op, r, g, b, z.
    Per tile, Gaussians back to front; per-pixel running sums live in a tile-local array."""
    ntx = (width + tile - 1) // tile
    nty = (height + tile - 1) // tile
    grad = np.zeros((rec.shape[0], 10), np.float32)
    for t in nb.prange(ntx * nty):
        ty = t // ntx
        tx = t - ty * ntx
        ox = tx * tile; oy = ty * tile
        ex = min(width, ox + tile) - 1; ey = min(height, oy + tile) - 1
        start = offsets[t]
        nn = tile * tile
        lst = np.full(nn, start, np.int64)
        # 0 T, 1 T_final, 2-6 dL/d(C rgb, D, A), 7-10 colour/depth behind, 11-15 previous a, rgb, z
        st = np.zeros((nn, 16), np.float32)
        kmax = start
        for py in range(oy, ey + 1):
            for px in range(ox, ex + 1):
                i = (py - oy) * tile + px - ox
                st[i, 0] = trans[py, px]; st[i, 1] = trans[py, px]
                lst[i] = last[py, px]
                kmax = max(kmax, lst[i])
                st[i, 2] = g_color[py, px, 0]; st[i, 3] = g_color[py, px, 1]
                st[i, 4] = g_color[py, px, 2]; st[i, 5] = g_depth[py, px]; st[i, 6] = g_alpha[py, px]
        for k in range(kmax - 1, start - 1, -1):
            x0 = max(irect[k, 0], ox); x1 = min(irect[k, 1], ex)
            y0 = max(irect[k, 2], oy); y1 = min(irect[k, 3], ey)
            mx = rec[k, _MX]; my = rec[k, _MY]
            ca = rec[k, _CA]; cb = rec[k, _CB]; cc = rec[k, _CC]
            op = rec[k, _OP]; pt = rec[k, _PT]
            cr = rec[k, _R]; cg = rec[k, _G]; cbl = rec[k, _B]; cz = rec[k, _Z]
            s_mx = np.float32(0); s_my = np.float32(0); s_ca = np.float32(0); s_cb = np.float32(0)
            s_cc = np.float32(0); s_op = np.float32(0); s_r = np.float32(0); s_g = np.float32(0)
            s_b = np.float32(0); s_z = np.float32(0)
            for py in range(y0, y1 + 1):
                dy, xa, xb = _row_range(mx, my, ca, cb, cc, pt, py, x0, x1)
                row = (py - oy) * tile - ox
                for px in range(xa, xb + 1):
                    i = row + px
                    if k >= lst[i]:
                        continue
                    dx = mx - (px + np.float32(0.5))
                    power = np.float32(-0.5) * (ca * dx * dx + cc * dy * dy) - cb * dx * dy
                    if power < pt or power > 0:
                        continue
                    G = fast_exp(power)
                    raw = op * G
                    a = min(ALPHA_MAX, raw)
                    if a < ALPHA_MIN:
                        continue
                    Ti = st[i, 0] / (1 - a)
                    st[i, 0] = Ti
                    w = a * Ti
                    gr = st[i, 2]; gg = st[i, 3]; gbb = st[i, 4]; gd = st[i, 5]
                    s_r += w * gr
                    s_g += w * gg
                    s_b += w * gbb
                    s_z += w * gd
                    la = st[i, 11]
                    a0 = la * st[i, 12] + (1 - la) * st[i, 7]
                    a1 = la * st[i, 13] + (1 - la) * st[i, 8]
                    a2 = la * st[i, 14] + (1 - la) * st[i, 9]
                    az = la * st[i, 15] + (1 - la) * st[i, 10]
                    st[i, 7] = a0; st[i, 8] = a1; st[i, 9] = a2; st[i, 10] = az
                    st[i, 11] = a; st[i, 12] = cr; st[i, 13] = cg; st[i, 14] = cbl; st[i, 15] = cz
                    g_a = (Ti * ((cr - a0) * gr + (cg - a1) * gg + (cbl - a2) * gbb + (cz - az) * gd)
                           + st[i, 1] / (1 - a) * st[i, 6])
                    if raw > ALPHA_MAX:  # clamped: no gradient to opacity or shape
                        continue
                    s_op += G * g_a
                    g_G = op * g_a
                    gdx = G * dx
                    gdy = G * dy
                    s_mx += g_G * (-gdx * ca - gdy * cb)
                    s_my += g_G * (-gdy * cc - gdx * cb)
                    s_ca += np.float32(-0.5) * gdx * dx * g_G
                    s_cb += -gdx * dy * g_G
                    s_cc += np.float32(-0.5) * gdy * dy * g_G
            grad[k, 0] = s_mx; grad[k, 1] = s_my; grad[k, 2] = s_ca; grad[k, 3] = s_cb
            grad[k, 4] = s_cc; grad[k, 5] = s_op; grad[k, 6] = s_r; grad[k, 7] = s_g
            grad[k, 8] = s_b; grad[k, 9] = s_z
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
        rect = _pixel_rects(means2d, conics, opacities, radii, width, height)
        offsets, inst = _bin(rect, depths, width, height, self.tile)
        rec, irect = _gather(inst, rect, means2d, conics, opacities, colors, depths)
        color, depth, trans, last = _forward(offsets, rec, irect, width, height, self.tile)
        self.saved = (offsets, inst, rec, irect, last, trans, width, height, means2d.shape[0])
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
