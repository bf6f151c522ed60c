"""Diagonal Fisher information of the rendered colour image w.r.t. the Gaussian parameters
(FisherRF): H[theta] = sum over pixels and channels of (dI_p / d theta)^2.

Exact for the optimised parameters (means, log-scales, logit-opacity, SH) except rotation,
which FisherRF leaves out. The rasterizer accumulates, per Gaussian, the 2D outer products
sum_p S2 * (dalpha/du)(dalpha/du)^T (core/raster_cpu.py ``_fisher``); the per-Gaussian Jacobian
of the 2D parameters u w.r.t. the 3D ones comes from the projection backward kernel applied to
one-hot cotangents. Tested against per-pixel autograd in tests/test_fisher.py.
"""
from __future__ import annotations

import numpy as np

from . import project_cpu as P
from .cameras import Camera
from .raster_cpu import fisher_2d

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
    m2, con, dep, radii = P.project_fwd(means, quats, scales, opac, w2c, *intr, W, H, camera.near)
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
        gm, _gq, gs = P.project_bwd(means, quats, scales, w2c, *intr, W, H, camera.near, g2, g3, zero_d)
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
