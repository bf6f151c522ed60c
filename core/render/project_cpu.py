"""numba kernels for the per-Gaussian stages: EWA projection and spherical harmonics.

Forward and hand-written backward; each mirrors a torch reference in core/render/__init__.py
(``project_torch``, ``eval_sh``) that the tests differentiate with autograd.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

from ..mathutil import SH_C0
from .raster_cpu import ALPHA_MIN

COV2D_BLUR = 0.3        # px^2: INRIA 3DGS's screen-space dilation (antialias off)
MIP_FILTER_2D = 0.1     # px^2: Mip-Splatting's 2D mip filter, with opacity compensation
MIP_RATIO_MIN = 2.5e-5  # floor of det(cov2d) / det(cov2d + s I) in the compensation
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792,
         0.5462742152960396)
SH_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
         -0.4570457994644658, 1.445305721320277, -0.5900435899266435)

_jit = dict(nogil=True, cache=True, error_model="numpy")


@nb.njit(inline="always", **_jit)
def _rotmat(qw, qx, qy, qz):
    """Normalised quaternion (w, x, y, z) and its rotation matrix, as scalars."""
    n = max(math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz), 1e-12)
    w = qw / n; x = qx / n; y = qy / n; z = qz / n
    return (w, x, y, z, n,
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))


@nb.njit(**_jit)
def _rigid(w2c):
    """Rotation (3, 3) and translation (3,) of a 4x4 world-to-camera matrix, as contiguous copies
    (element loops: numba's slice copies take seconds longer to compile)."""
    V = np.empty((3, 3), w2c.dtype)
    t = np.empty(3, w2c.dtype)
    for i in range(3):
        for j in range(3):
            V[i, j] = w2c[i, j]
        t[i] = w2c[i, 3]
    return V, t


@nb.njit(inline="always", **_jit)
def _setup(means, quats, scales, V, t, g, fx, fy, limx, limy, near):
    """Shared by forward and backward: camera-space mean, Jacobian rows, M = R(q) S, P = J V M."""
    px = means[g, 0]; py = means[g, 1]; pz = means[g, 2]
    x = V[0, 0] * px + V[0, 1] * py + V[0, 2] * pz + t[0]
    y = V[1, 0] * px + V[1, 1] * py + V[1, 2] * pz + t[1]
    z = V[2, 0] * px + V[2, 1] * py + V[2, 2] * pz + t[2]
    zs = z if z > near else 1.0
    u = min(limx, max(-limx, x / zs))
    v = min(limy, max(-limy, y / zs))
    j00 = fx / zs; j02 = -fx * u / zs
    j11 = fy / zs; j12 = -fy * v / zs
    # T = J V (2x3)
    t00 = j00 * V[0, 0] + j02 * V[2, 0]; t01 = j00 * V[0, 1] + j02 * V[2, 1]; t02 = j00 * V[0, 2] + j02 * V[2, 2]
    t10 = j11 * V[1, 0] + j12 * V[2, 0]; t11 = j11 * V[1, 1] + j12 * V[2, 1]; t12 = j11 * V[1, 2] + j12 * V[2, 2]
    w, qx, qy, qz, qn, r00, r01, r02, r10, r11, r12, r20, r21, r22 = _rotmat(
        quats[g, 0], quats[g, 1], quats[g, 2], quats[g, 3])
    s0 = scales[g, 0]; s1 = scales[g, 1]; s2 = scales[g, 2]
    m00 = r00 * s0; m01 = r01 * s1; m02 = r02 * s2
    m10 = r10 * s0; m11 = r11 * s1; m12 = r12 * s2
    m20 = r20 * s0; m21 = r21 * s1; m22 = r22 * s2
    # P = T M (2x3); cov2d = P P^T + blur
    p00 = t00 * m00 + t01 * m10 + t02 * m20; p01 = t00 * m01 + t01 * m11 + t02 * m21
    p02 = t00 * m02 + t01 * m12 + t02 * m22
    p10 = t10 * m00 + t11 * m10 + t12 * m20; p11 = t10 * m01 + t11 * m11 + t12 * m21
    p12 = t10 * m02 + t11 * m12 + t12 * m22
    return (x, y, z, zs, u, v, t00, t01, t02, t10, t11, t12, w, qx, qy, qz, qn,
            r00, r01, r02, r10, r11, r12, r20, r21, r22, m00, m01, m02, m10, m11, m12, m20, m21, m22,
            p00, p01, p02, p10, p11, p12)


# numba kernel, kept specialised: its prologue repeats in project_bwd (the math is shared in
# _setup; numba cannot share the 41-value unpacking of its result)
@nb.njit(parallel=True, **_jit)
def project_fwd(means, quats, scales, opacities, w2c, fx, fy, cx, cy, width, height, near, filter2d, compensate):
    """cov2d + filter2d * I; ``compensate``: also the opacity factor comp = sqrt(max(det(cov2d) /
    det(cov2d + filter2d I), MIP_RATIO_MIN)) (else 1), which the extent and culling use too."""
    n = means.shape[0]
    means2d = np.zeros((n, 2), np.float32)
    conics = np.zeros((n, 3), np.float32)
    depths = np.zeros(n, np.float32)
    radii = np.zeros(n, np.int32)
    comps = np.ones(n, np.float32)
    limx = 1.3 * 0.5 * width / fx
    limy = 1.3 * 0.5 * height / fy
    V, t = _rigid(w2c)
    for g in nb.prange(n):
        (x, y, z, zs, u, v, t00, t01, t02, t10, t11, t12, w, qx, qy, qz, qn,
         r00, r01, r02, r10, r11, r12, r20, r21, r22, m00, m01, m02, m10, m11, m12, m20, m21, m22,
         p00, p01, p02, p10, p11, p12) = _setup(means, quats, scales, V, t, g, fx, fy, limx, limy, near)
        depths[g] = z
        mx = fx * x / zs + cx
        my = fy * y / zs + cy
        means2d[g, 0] = mx
        means2d[g, 1] = my
        a0 = p00 * p00 + p01 * p01 + p02 * p02
        b = p00 * p10 + p01 * p11 + p02 * p12
        c0 = p10 * p10 + p11 * p11 + p12 * p12
        a = a0 + filter2d
        c = c0 + filter2d
        det = a * c - b * b
        if not det > 1e-12:
            continue
        conics[g, 0] = c / det; conics[g, 1] = -b / det; conics[g, 2] = a / det
        op = opacities[g]
        if compensate:
            comp = math.sqrt(max((a0 * c0 - b * b) / det, MIP_RATIO_MIN))
            comps[g] = comp
            op *= comp
        if not (z > near and op > ALPHA_MIN):
            continue
        mid = 0.5 * (a + c)
        lam = mid + math.sqrt(max(0.1, mid * mid - det))
        k = min(3.0, math.sqrt(2.0 * math.log(max(1.0, op / ALPHA_MIN))))
        r = math.ceil(k * math.sqrt(lam))
        if math.isfinite(r) and mx + r > 0 and mx - r < width and my + r > 0 and my - r < height:
            radii[g] = int(r)
    return means2d, conics, depths, radii, comps


# numba kernel, kept specialised and whole (92 lines): the chain rule of project_fwd inlined
@nb.njit(parallel=True, **_jit)
def project_bwd(means, quats, scales, w2c, fx, fy, cx, cy, width, height, near, filter2d, compensate,
                g_means2d, g_conics, g_depths, g_comps):
    """Gradients w.r.t. means (N,3), quats (N,4), scales (N,3) of project_fwd's means2d, conics,
    depths and comps."""
    n = means.shape[0]
    gm = np.zeros((n, 3), np.float32)
    gq = np.zeros((n, 4), np.float32)
    gs = np.zeros((n, 3), np.float32)
    limx = 1.3 * 0.5 * width / fx
    limy = 1.3 * 0.5 * height / fy
    V, t = _rigid(w2c)
    for g in nb.prange(n):
        (x, y, z, zs, u, v, t00, t01, t02, t10, t11, t12, w, qx, qy, qz, qn,
         r00, r01, r02, r10, r11, r12, r20, r21, r22, m00, m01, m02, m10, m11, m12, m20, m21, m22,
         p00, p01, p02, p10, p11, p12) = _setup(means, quats, scales, V, t, g, fx, fy, limx, limy, near)
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            continue  # non-finite mean: culled, zero gradient (not 0 * inf = NaN)
        in_front = z > near
        a0 = p00 * p00 + p01 * p01 + p02 * p02
        b = p00 * p10 + p01 * p11 + p02 * p12
        c0 = p10 * p10 + p11 * p11 + p12 * p12
        a = a0 + filter2d
        c = c0 + filter2d
        det = a * c - b * b
        gxm = g_means2d[g, 0]; gym = g_means2d[g, 1]
        gx = gxm * fx / zs
        gy = gym * fy / zs
        gz = g_depths[g]
        if in_front:
            gz += -gxm * fx * x / (zs * zs) - gym * fy * y / (zs * zs)
        if det > 1e-12:
            gA = g_conics[g, 0]; gB = g_conics[g, 1]; gC = g_conics[g, 2]
            d2 = det * det
            ga = (-gA * c * c + gB * b * c - gC * b * b) / d2
            gb = 0.5 * (2 * gA * b * c + gB * (-det - 2 * b * b) + 2 * gC * a * b) / d2
            gc = (-gA * b * b + gB * a * b - gC * a * a) / d2
            ratio = (a0 * c0 - b * b) / det
            if compensate and ratio > MIP_RATIO_MIN:
                # comp = sqrt(ratio), ratio = det0 / det: d ratio = (d det0 - ratio d det) / det
                gr = 0.5 * g_comps[g] / (math.sqrt(ratio) * det)
                ga += gr * (c0 - ratio * c)
                gc += gr * (a0 - ratio * a)
                gb -= gr * b * (1 - ratio)  # halved, as gb
            # dL/dP = 2 G2 P with G2 = [[ga, gb], [gb, gc]] (gb already halved)
            q00 = 2 * (ga * p00 + gb * p10); q01 = 2 * (ga * p01 + gb * p11); q02 = 2 * (ga * p02 + gb * p12)
            q10 = 2 * (gb * p00 + gc * p10); q11 = 2 * (gb * p01 + gc * p11); q12 = 2 * (gb * p02 + gc * p12)
            # dL/dM = T^T dL/dP
            gm00 = t00 * q00 + t10 * q10; gm01 = t00 * q01 + t10 * q11; gm02 = t00 * q02 + t10 * q12
            gm10 = t01 * q00 + t11 * q10; gm11 = t01 * q01 + t11 * q11; gm12 = t01 * q02 + t11 * q12
            gm20 = t02 * q00 + t12 * q10; gm21 = t02 * q01 + t12 * q11; gm22 = t02 * q02 + t12 * q12
            s0 = scales[g, 0]; s1 = scales[g, 1]; s2 = scales[g, 2]
            gs[g, 0] = gm00 * r00 + gm10 * r10 + gm20 * r20
            gs[g, 1] = gm01 * r01 + gm11 * r11 + gm21 * r21
            gs[g, 2] = gm02 * r02 + gm12 * r12 + gm22 * r22
            G00 = gm00 * s0; G01 = gm01 * s1; G02 = gm02 * s2
            G10 = gm10 * s0; G11 = gm11 * s1; G12 = gm12 * s2
            G20 = gm20 * s0; G21 = gm21 * s1; G22 = gm22 * s2
            dw = 2 * (-qz * G01 + qy * G02 + qz * G10 - qx * G12 - qy * G20 + qx * G21)
            dx = 2 * (qy * G01 + qz * G02 + qy * G10 - 2 * qx * G11 - w * G12 + qz * G20 + w * G21 - 2 * qx * G22)
            dy = 2 * (-2 * qy * G00 + qx * G01 + w * G02 + qx * G10 + qz * G12 - w * G20 + qz * G21 - 2 * qy * G22)
            dz = 2 * (-2 * qz * G00 - w * G01 + qx * G02 + w * G10 - 2 * qz * G11 + qy * G12 + qx * G20 + qy * G21)
            dot = w * dw + qx * dx + qy * dy + qz * dz
            gq[g, 0] = (dw - w * dot) / qn
            gq[g, 1] = (dx - qx * dot) / qn
            gq[g, 2] = (dy - qy * dot) / qn
            gq[g, 3] = (dz - qz * dot) / qn
            # dL/dT = dL/dP M^T; T = J V, so dL/dJ = dL/dT V^T (only the 4 non-zero J entries)
            gt00 = q00 * m00 + q01 * m01 + q02 * m02; gt01 = q00 * m10 + q01 * m11 + q02 * m12
            gt02 = q00 * m20 + q01 * m21 + q02 * m22
            gt10 = q10 * m00 + q11 * m01 + q12 * m02; gt11 = q10 * m10 + q11 * m11 + q12 * m12
            gt12 = q10 * m20 + q11 * m21 + q12 * m22
            gj00 = gt00 * V[0, 0] + gt01 * V[0, 1] + gt02 * V[0, 2]
            gj02 = gt00 * V[2, 0] + gt01 * V[2, 1] + gt02 * V[2, 2]
            gj11 = gt10 * V[1, 0] + gt11 * V[1, 1] + gt12 * V[1, 2]
            gj12 = gt10 * V[2, 0] + gt11 * V[2, 1] + gt12 * V[2, 2]
            z2 = zs * zs
            # J00 = fx/z, J02 = -fx u/z, J11 = fy/z, J12 = -fy v/z, u = clamp(x/z); behind the
            # near plane z is replaced by the constant 1, but u = clamp(x) still depends on x
            if in_front:
                gz += -fx / z2 * gj00 - fy / z2 * gj11 + fx * u / z2 * gj02 + fy * v / z2 * gj12
            if -limx <= x / zs <= limx:
                gx += -fx / z2 * gj02
                if in_front:
                    gz += fx * x / (z2 * zs) * gj02
            if -limy <= y / zs <= limy:
                gy += -fy / z2 * gj12
                if in_front:
                    gz += fy * y / (z2 * zs) * gj12
        gm[g, 0] = V[0, 0] * gx + V[1, 0] * gy + V[2, 0] * gz
        gm[g, 1] = V[0, 1] * gx + V[1, 1] * gy + V[2, 1] * gz
        gm[g, 2] = V[0, 2] * gx + V[1, 2] * gy + V[2, 2] * gz
    return gm, gq, gs


@nb.njit(**_jit)
def _sh_basis(x, y, z, degree, out):
    out[0] = SH_C0
    if degree < 1:
        return
    out[1] = -SH_C1 * y; out[2] = SH_C1 * z; out[3] = -SH_C1 * x
    if degree < 2:
        return
    xx = x * x; yy = y * y; zz = z * z
    out[4] = SH_C2[0] * x * y; out[5] = SH_C2[1] * y * z; out[6] = SH_C2[2] * (2 * zz - xx - yy)
    out[7] = SH_C2[3] * x * z; out[8] = SH_C2[4] * (xx - yy)
    if degree < 3:
        return
    out[9] = SH_C3[0] * y * (3 * xx - yy); out[10] = SH_C3[1] * x * y * z
    out[11] = SH_C3[2] * y * (4 * zz - xx - yy); out[12] = SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy)
    out[13] = SH_C3[4] * x * (4 * zz - xx - yy); out[14] = SH_C3[5] * z * (xx - yy)
    out[15] = SH_C3[6] * x * (xx - 3 * yy)


@nb.njit(parallel=True, **_jit)
def sh_basis_all(dirs, degree):
    """Real SH basis (N, 16) for unit directions (N, 3), zero beyond ``degree``."""
    n = dirs.shape[0]
    out = np.zeros((n, 16))
    for g in nb.prange(n):
        _sh_basis(dirs[g, 0], dirs[g, 1], dirs[g, 2], degree, out[g])
    return out


@nb.njit(parallel=True, **_jit)
def sh_fwd(sh, means, campos, degree):
    """Colours (N,3) = clamp(SH(dir) + 0.5, 0); dir from the camera to each mean (not differentiated)."""
    n = sh.shape[0]
    nb_ = (degree + 1) ** 2
    colors = np.zeros((n, 3), np.float32)
    basis_all = np.empty((n, 16))
    for g in nb.prange(n):
        dx = means[g, 0] - campos[0]; dy = means[g, 1] - campos[1]; dz = means[g, 2] - campos[2]
        l = max(math.sqrt(dx * dx + dy * dy + dz * dz), 1e-12)
        basis = basis_all[g]
        _sh_basis(dx / l, dy / l, dz / l, degree, basis)
        for ch in range(3):
            acc = 0.5
            for k in range(nb_):
                acc += basis[k] * sh[g, k, ch]
            colors[g, ch] = max(acc, 0.0)
    return colors


@nb.njit(parallel=True, **_jit)
def sh_bwd(sh, means, campos, degree, colors, g_colors):
    n, K = sh.shape[0], sh.shape[1]
    nb_ = (degree + 1) ** 2
    gsh = np.zeros((n, K, 3), np.float32)
    basis_all = np.empty((n, 16))
    for g in nb.prange(n):
        dx = means[g, 0] - campos[0]; dy = means[g, 1] - campos[1]; dz = means[g, 2] - campos[2]
        l = max(math.sqrt(dx * dx + dy * dy + dz * dz), 1e-12)
        if not math.isfinite(l):
            continue  # non-finite mean: culled, zero gradient (not NaN)
        basis = basis_all[g]
        _sh_basis(dx / l, dy / l, dz / l, degree, basis)
        for ch in range(3):
            if colors[g, ch] <= 0.0:
                continue
            for k in range(nb_):
                gsh[g, k, ch] = basis[k] * g_colors[g, ch]
    return gsh
