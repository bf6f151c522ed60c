"""Diagonal Fisher information of the rendered colour image w.r.t. the Gaussian parameters
(FisherRF): H[theta] = sum over pixels and channels of (dI_p / d theta)^2.

Exact for the optimised parameters (means, log-scales, logit-opacity, SH) except rotation,
which FisherRF leaves out. The rasterizer accumulates, per Gaussian, the 2D outer products
sum_p S2 * (dalpha/du)(dalpha/du)^T (``_fisher`` below, over the rasterizer's tile records); the per-Gaussian Jacobian
of the 2D parameters u w.r.t. the 3D ones comes from the projection backward kernel applied to
one-hot cotangents. The projection is INRIA's (``render(antialias=False)``: the fixed dilation,
no opacity compensation), whose opacity does not depend on the shape. Tested against per-pixel
autograd in tests/test_active.py.
"""
from __future__ import annotations

import numba as nb
import numpy as np

from . import project_cpu as P
from ..cameras import Camera
from .raster_cpu import (ALPHA_MAX, ALPHA_MIN, FAST, CpuRasterizer, _CA, _CB, _CC, _B, _G, _MX, _MY,
                         _OP, _PT, _R, _jit, _row_span, fast_exp)

# --- Fisher information (FisherRF) ---------------------------------------------------------
# Per instance: 0-14 the 5x5 upper triangle of sum_p S2 * dG5 dG5^T over the 2D shape
# parameters (mx, my, ca, cb, cc); 15 sum S2 * (da/dop)^2; 16 sum (a T)^2 (colour weight^2).
# S2 = sum_c (dI_c/da)^2, with I the colour composited over the background.
NFISH = 17


# numba kernel, kept specialised: the same back-to-front walk as raster_cpu._backward, other sums
@nb.njit(parallel=True, fastmath=FAST, **_jit)
def _fisher(offsets, rec, irect, last, trans, bg, width, height, tile):
    ntx = (width + tile - 1) // tile
    nty = (height + tile - 1) // tile
    out = np.zeros((rec.shape[0], NFISH), np.float32)
    for t in nb.prange(ntx * nty):
        ty = t // ntx
        tx = t - ty * ntx
        ox = tx * tile; oy = ty * tile
        ex = min(width, ox + tile) - 1; ey = min(height, oy + tile) - 1
        start = offsets[t]
        nn = tile * tile
        lst = np.full(nn, start, np.int64)
        st = np.zeros((nn, 10), np.float32)  # 0 T, 1 T_final, 2-4 colour behind, 5-8 previous a, rgb
        kmax = start
        for py in range(oy, ey + 1):
            for px in range(ox, ex + 1):
                i = (py - oy) * tile + px - ox
                st[i, 0] = trans[py, px]; st[i, 1] = trans[py, px]
                lst[i] = last[py, px]
                kmax = max(kmax, lst[i])
        d5 = np.zeros(5, np.float32)
        for k in range(kmax - 1, start - 1, -1):
            x0 = max(irect[k, 0], ox); x1 = min(irect[k, 1], ex)
            y0 = max(irect[k, 2], oy); y1 = min(irect[k, 3], ey)
            mx = rec[k, _MX]; my = rec[k, _MY]
            ca = rec[k, _CA]; cb = rec[k, _CB]; cc = rec[k, _CC]
            op = rec[k, _OP]; pt = rec[k, _PT]
            cr = rec[k, _R]; cg = rec[k, _G]; cbl = rec[k, _B]
            acc = np.zeros(NFISH, np.float32)
            for py in range(y0, y1 + 1):
                dy, xa, xb = _row_span(mx, my, ca, cb, cc, pt, py, x0, x1)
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
                    acc[16] += w * w
                    la = st[i, 5]
                    a0 = la * st[i, 6] + (1 - la) * st[i, 2]
                    a1 = la * st[i, 7] + (1 - la) * st[i, 3]
                    a2 = la * st[i, 8] + (1 - la) * st[i, 4]
                    st[i, 2] = a0; st[i, 3] = a1; st[i, 4] = a2
                    st[i, 5] = a; st[i, 6] = cr; st[i, 7] = cg; st[i, 8] = cbl
                    if raw > ALPHA_MAX:
                        continue
                    tb = st[i, 1] / (1 - a)
                    s0 = Ti * (cr - a0) - bg[0] * tb
                    s1 = Ti * (cg - a1) - bg[1] * tb
                    s2 = Ti * (cbl - a2) - bg[2] * tb
                    S2 = s0 * s0 + s1 * s1 + s2 * s2
                    gdx = G * dx
                    gdy = G * dy
                    d5[0] = op * (-gdx * ca - gdy * cb)
                    d5[1] = op * (-gdy * cc - gdx * cb)
                    d5[2] = op * np.float32(-0.5) * gdx * dx
                    d5[3] = op * (-gdx * dy)
                    d5[4] = op * np.float32(-0.5) * gdy * dy
                    m = 0
                    for r in range(5):
                        for c in range(r, 5):
                            acc[m] += S2 * d5[r] * d5[c]
                            m += 1
                    acc[15] += S2 * G * G
            for j in range(NFISH):
                out[k, j] = acc[j]
    return out


@nb.njit(**_jit)
def _reduce_n(inst, vals, n):
    out = np.zeros((n, vals.shape[1]), np.float32)
    for k in range(inst.shape[0]):
        g = inst[k]
        for j in range(vals.shape[1]):
            out[g, j] += vals[k, j]
    return out


def fisher_2d(means2d, conics, opacities, colors, depths, radii, width, height, background, tile=16):
    """Per-Gaussian Fisher accumulators (N, NFISH) of the colour image w.r.t. the 2D parameters."""
    r = CpuRasterizer(tile)
    r.forward(means2d, conics, opacities, colors, depths, radii, width, height)
    offsets, inst, rec, irect, last, trans, w, h, n = r.saved
    vals = _fisher(offsets, rec, irect, last, trans, np.asarray(background, np.float32), w, h, tile)
    return _reduce_n(inst, vals, n)


# columns of the (N, 55) result
MEANS, LOG_SCALES, LOGIT_OPACITY, SH = slice(0, 3), slice(3, 6), slice(6, 7), slice(7, 55)
N_PARAMS = 55
_TRIU = [(r, c) for r in range(5) for c in range(r, 5)]


def fisher_diag(means, quats, log_scales, logit_opacity, sh, camera: Camera, sh_degree: int,
                background=(1.0, 1.0, 1.0)) -> np.ndarray:
    """(N, 55) diagonal Fisher information for one view (numpy float32 inputs)."""
    f32 = lambda a: np.ascontiguousarray(a, np.float32)
    means, quats, sh = f32(means), f32(quats), f32(sh)
    scales = f32(np.exp(log_scales))
    opac = f32(1 / (1 + np.exp(-np.asarray(logit_opacity, np.float64))))
    n = len(means)
    w2c = np.ascontiguousarray(camera.w2c)
    intr = (float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy))
    W, H = camera.width, camera.height
    m2, con, dep, radii, _ = P.project_fwd(means, quats, scales, opac, w2c, *intr, W, H, camera.near,
                                           P.COV2D_BLUR, False)
    colors = P.sh_fwd(sh, means, camera.center.astype(np.float64), sh_degree)
    A = fisher_2d(m2, con, opac, colors, dep, radii, W, H, background).astype(np.float64)
    out = np.zeros((n, N_PARAMS), np.float64)
    if n == 0:
        return out.astype(np.float32)
    # Jacobian rows of the 2D shape parameters (mx, my, ca, cb, cc) w.r.t. means and scales
    Jm = np.zeros((n, 5, 3))
    Js = np.zeros((n, 5, 3))
    zero_d = np.zeros(n, np.float32)
    for i in range(5):
        g2 = np.zeros((n, 2), np.float32)
        g3 = np.zeros((n, 3), np.float32)
        if i < 2:
            g2[:, i] = 1
        else:
            g3[:, i - 2] = 1
        gm, _gq, gs = P.project_bwd(means, quats, scales, w2c, *intr, W, H, camera.near, P.COV2D_BLUR, False,
                                    g2, g3, zero_d, zero_d)
        Jm[:, i], Js[:, i] = gm, gs
    S = np.zeros((n, 5, 5))
    for m, (r, c) in enumerate(_TRIU):
        S[:, r, c] = A[:, m]
        S[:, c, r] = A[:, m]
    out[:, MEANS] = np.einsum("nij,nik,nkj->nj", Jm, S, Jm)
    out[:, LOG_SCALES] = np.einsum("nij,nik,nkj->nj", Js, S, Js) * scales.astype(np.float64) ** 2
    sig = opac.astype(np.float64)
    out[:, 6] = A[:, 15] * (sig * (1 - sig)) ** 2
    d = means - camera.center[None].astype(np.float32)
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    basis = P.sh_basis_all(np.ascontiguousarray(d, np.float64), sh_degree)
    live = (colors > 0).astype(np.float64)                       # clamped channels get no gradient
    h_sh = basis[:, :, None] ** 2 * A[:, 16, None, None] * live[:, None, :]  # (N, 16, 3)
    out[:, SH] = h_sh.reshape(n, 48)
    return out.astype(np.float32)
