"""numba kernels for the per-Gaussian stages: EWA projection and spherical harmonics.

Forward and hand-written backward; each mirrors a torch reference in core/render/__init__.py
(``project_torch``, ``eval_sh``) that the tests differentiate with autograd.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

from ..mathutil import SH_C0
from .raster_cpu import ALPHA_MIN, NREC, rect_record
from .simd import DLANES, lane, mask4, pack4, select, vceil, vlog, vmax, vmin, vsqrt

COV2D_BLUR = 0.3        # px^2: INRIA 3DGS's screen-space dilation (antialias off)
MIP_FILTER_2D = 0.1     # px^2: Mip-Splatting's 2D mip filter, with opacity compensation
MIP_RATIO_MIN = 2.5e-5  # floor of det(cov2d) / det(cov2d + s I) in the compensation
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792,
         0.5462742152960396)
SH_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
         -0.4570457994644658, 1.445305721320277, -0.5900435899266435)

_jit = dict(nogil=True, cache=True, error_model="numpy")
# the per-Gaussian kernels run over chunks of CHUNK Gaussians (a multiple of the 4 lanes), each
# with its own SH basis buffer
CHUNK = 256


# The projection works on 4 Gaussians at a time, in float64 vectors (simd.D4): index g0 and the
# three after it, clamped to the last Gaussian (the extra lanes' results are not stored).

@nb.njit(inline="always", **_jit)
def lanes4(g0, n):
    """The 4 indices of the group of Gaussians at g0 (clamped to n - 1) and how many are real."""
    last = n - 1
    return g0, min(g0 + 1, last), min(g0 + 2, last), min(g0 + 3, last), min(DLANES, n - g0)


@nb.njit(inline="always", **_jit)
def _at(arr, i):
    """arr[i] (the 4 indices) of a 1-d array, as float64 lanes."""
    return pack4(arr[i[0]], arr[i[1]], arr[i[2]], arr[i[3]])


@nb.njit(inline="always", **_jit)
def _col(arr, i, j):
    """Column j of rows i (the 4 indices) of a 2-d array, as float64 lanes."""
    return pack4(arr[i[0], j], arr[i[1], j], arr[i[2], j], arr[i[3], j])


@nb.njit(inline="always", **_jit)
def _rotmat(qw, qx, qy, qz):
    """Normalised quaternion (w, x, y, z) and its rotation matrix."""
    n = vmax(vsqrt(qw * qw + qx * qx + qy * qy + qz * qz), 1e-12)
    inv = 1.0 / n
    w = qw * inv; x = qx * inv; y = qy * inv; z = qz * inv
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
def _setup(means, quats, scales, V, t, i, fx, fy, limx, limy, near):
    """Shared by forward and backward: camera-space mean, Jacobian rows, M = R(q) S, P = J V M."""
    px = _col(means, i, 0); py = _col(means, i, 1); pz = _col(means, i, 2)
    x = V[0, 0] * px + V[0, 1] * py + V[0, 2] * pz + t[0]
    y = V[1, 0] * px + V[1, 1] * py + V[1, 2] * pz + t[1]
    z = V[2, 0] * px + V[2, 1] * py + V[2, 2] * pz + t[2]
    zs = select(z > near, z, 1.0)
    iz = 1.0 / zs
    u = vmin(limx, vmax(-limx, x * iz))
    v = vmin(limy, vmax(-limy, y * iz))
    j00 = fx * iz; j02 = -fx * u * iz
    j11 = fy * iz; j12 = -fy * v * iz
    # T = J V (2x3)
    t00 = j00 * V[0, 0] + j02 * V[2, 0]; t01 = j00 * V[0, 1] + j02 * V[2, 1]; t02 = j00 * V[0, 2] + j02 * V[2, 2]
    t10 = j11 * V[1, 0] + j12 * V[2, 0]; t11 = j11 * V[1, 1] + j12 * V[2, 1]; t12 = j11 * V[1, 2] + j12 * V[2, 2]
    w, qx, qy, qz, qn, r00, r01, r02, r10, r11, r12, r20, r21, r22 = _rotmat(
        _col(quats, i, 0), _col(quats, i, 1), _col(quats, i, 2), _col(quats, i, 3))
    s0 = _col(scales, i, 0); s1 = _col(scales, i, 1); s2 = _col(scales, i, 2)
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


@nb.njit(inline="always", **_jit)
def _project(g0, n, means, quats, scales, opacities, V, t, fx, fy, cx, cy, limx, limy, width, height, near,
             filter2d, compensate, means2d, conics, depths, radii, comps):
    """The rows g0.. (4, or fewer at the end) of every project_fwd output."""
    i = lanes4(g0, n)
    (x, y, z, zs, u, v, t00, t01, t02, t10, t11, t12, w, qx, qy, qz, qn,
     r00, r01, r02, r10, r11, r12, r20, r21, r22, m00, m01, m02, m10, m11, m12, m20, m21, m22,
     p00, p01, p02, p10, p11, p12) = _setup(means, quats, scales, V, t, i, fx, fy, limx, limy, near)
    iz = 1.0 / zs
    mx = fx * x * iz + cx
    my = fy * y * iz + cy
    a0 = p00 * p00 + p01 * p01 + p02 * p02
    b = p00 * p10 + p01 * p11 + p02 * p12
    c0 = p10 * p10 + p11 * p11 + p12 * p12
    a = a0 + filter2d
    c = c0 + filter2d
    det = a * c - b * b
    ok = det > 1e-12
    idet = 1.0 / det
    op = _at(opacities, i)
    comp = pack4(1.0, 1.0, 1.0, 1.0)
    if compensate:
        comp = select(ok, vsqrt(vmax((a0 * c0 - b * b) * idet, MIP_RATIO_MIN)), 1.0)
        op = op * comp
    mid = 0.5 * (a + c)
    lam = mid + vsqrt(vmax(0.1, mid * mid - det))
    q = vmax(1.0, op / ALPHA_MIN)
    k = vmin(3.0, vsqrt(2.0 * vlog(q)))
    r = vceil(k * vsqrt(lam))
    keep = (ok & (z > near) & (op > ALPHA_MIN) & (r < math.inf) & (mx + r > 0) & (mx - r < width)
            & (my + r > 0) & (my - r < height))
    ca = c * idet; cb = -b * idet; cc = a * idet
    for l in range(i[4]):
        g = g0 + l
        depths[g] = lane(z, l)
        means2d[g, 0] = lane(mx, l)
        means2d[g, 1] = lane(my, l)
        live = lane(ok, l)
        conics[g, 0] = lane(ca, l) if live else 0
        conics[g, 1] = lane(cb, l) if live else 0
        conics[g, 2] = lane(cc, l) if live else 0
        comps[g] = lane(comp, l)
        radii[g] = int(lane(r, l)) if lane(keep, l) else 0


@nb.njit(parallel=True, **_jit)
def project_fwd(means, quats, scales, opacities, w2c, fx, fy, cx, cy, width, height, near, filter2d, compensate):
    """EWA projection of cov2d + filter2d * I: means2d (N,2), conics (N,3), depths (N,), radii (N,)
    int32 (0 = culled) and comps (N,); ``compensate``: comp = sqrt(max(det(cov2d) /
    det(cov2d + filter2d I), MIP_RATIO_MIN)) (else 1), the opacity factor the extent and culling use too."""
    n = means.shape[0]
    means2d = np.empty((n, 2), np.float32)
    conics = np.empty((n, 3), np.float32)
    depths = np.empty(n, np.float32)
    radii = np.empty(n, np.int32)
    comps = np.empty(n, np.float32)
    limx = 1.3 * 0.5 * width / fx
    limy = 1.3 * 0.5 * height / fy
    V, t = _rigid(w2c)
    for ci in nb.prange((n + CHUNK - 1) // CHUNK):
        for g0 in range(ci * CHUNK, min(n, (ci + 1) * CHUNK), DLANES):
            _project(g0, n, means, quats, scales, opacities, V, t, fx, fy, cx, cy, limx, limy, width, height,
                     near, filter2d, compensate, means2d, conics, depths, radii, comps)
    return means2d, conics, depths, radii, comps


# numba kernel, the chain rule of _project inlined whole (one function: numba cannot share the
# 41-value unpacking of _setup's result)
@nb.njit(inline="always", **_jit)
def _project_grad(g0, n, live, means, quats, scales, V, t, fx, fy, limx, limy, near, filter2d, compensate,
                  gxm, gym, gA, gB, gC, gz, g_comp, gm, gq, gs):
    """The rows g0.. (4, or fewer at the end) of the gradients w.r.t. means, quats and scales,
    given those of means2d (gxm, gym), conics (gA, gB, gC), depth (gz) and comp (float64
    lanes); zero where ``live`` (a mask) is not set."""
    i = lanes4(g0, n)
    (x, y, z, zs, u, v, t00, t01, t02, t10, t11, t12, w, qx, qy, qz, qn,
     r00, r01, r02, r10, r11, r12, r20, r21, r22, m00, m01, m02, m10, m11, m12, m20, m21, m22,
     p00, p01, p02, p10, p11, p12) = _setup(means, quats, scales, V, t, i, fx, fy, limx, limy, near)
    # non-finite mean: culled, zero gradient (not 0 * inf = NaN)
    live = live & (x - x == 0) & (y - y == 0) & (z - z == 0)
    in_front = z > near
    a0 = p00 * p00 + p01 * p01 + p02 * p02
    b = p00 * p10 + p01 * p11 + p02 * p12
    c0 = p10 * p10 + p11 * p11 + p12 * p12
    a = a0 + filter2d
    c = c0 + filter2d
    det = a * c - b * b
    iz = 1.0 / zs
    iz2 = iz * iz
    gx = gxm * fx * iz
    gy = gym * fy * iz
    gz = gz + select(in_front, -(gxm * fx * x + gym * fy * y) * iz2, 0.0)
    ok = det > 1e-12
    idet = 1.0 / det
    id2 = idet * idet
    ga = (-gA * c * c + gB * b * c - gC * b * b) * id2
    gb = 0.5 * (2 * gA * b * c + gB * (-det - 2 * b * b) + 2 * gC * a * b) * id2
    gc = (-gA * b * b + gB * a * b - gC * a * a) * id2
    ratio = (a0 * c0 - b * b) * idet
    if compensate:
        # comp = sqrt(ratio), ratio = det0 / det: d ratio = (d det0 - ratio d det) / det
        on = ratio > MIP_RATIO_MIN
        gr = 0.5 * g_comp * idet / vsqrt(ratio)
        ga = ga + select(on, gr * (c0 - ratio * c), 0.0)
        gc = gc + select(on, gr * (a0 - ratio * a), 0.0)
        gb = gb - select(on, gr * b * (1 - ratio), 0.0)  # halved, as gb
    # dL/dP = 2 G2 P with G2 = [[ga, gb], [gb, gc]] (gb already halved)
    q00 = 2 * (ga * p00 + gb * p10); q01 = 2 * (ga * p01 + gb * p11); q02 = 2 * (ga * p02 + gb * p12)
    q10 = 2 * (gb * p00 + gc * p10); q11 = 2 * (gb * p01 + gc * p11); q12 = 2 * (gb * p02 + gc * p12)
    # dL/dM = T^T dL/dP
    gm00 = t00 * q00 + t10 * q10; gm01 = t00 * q01 + t10 * q11; gm02 = t00 * q02 + t10 * q12
    gm10 = t01 * q00 + t11 * q10; gm11 = t01 * q01 + t11 * q11; gm12 = t01 * q02 + t11 * q12
    gm20 = t02 * q00 + t12 * q10; gm21 = t02 * q01 + t12 * q11; gm22 = t02 * q02 + t12 * q12
    s0 = _col(scales, i, 0); s1 = _col(scales, i, 1); s2 = _col(scales, i, 2)
    gs0 = gm00 * r00 + gm10 * r10 + gm20 * r20
    gs1 = gm01 * r01 + gm11 * r11 + gm21 * r21
    gs2 = gm02 * r02 + gm12 * r12 + gm22 * r22
    G00 = gm00 * s0; G01 = gm01 * s1; G02 = gm02 * s2
    G10 = gm10 * s0; G11 = gm11 * s1; G12 = gm12 * s2
    G20 = gm20 * s0; G21 = gm21 * s1; G22 = gm22 * s2
    dw = 2 * (-qz * G01 + qy * G02 + qz * G10 - qx * G12 - qy * G20 + qx * G21)
    dx = 2 * (qy * G01 + qz * G02 + qy * G10 - 2 * qx * G11 - w * G12 + qz * G20 + w * G21 - 2 * qx * G22)
    dy = 2 * (-2 * qy * G00 + qx * G01 + w * G02 + qx * G10 + qz * G12 - w * G20 + qz * G21 - 2 * qy * G22)
    dz = 2 * (-2 * qz * G00 - w * G01 + qx * G02 + w * G10 - 2 * qz * G11 + qy * G12 + qx * G20 + qy * G21)
    dot = w * dw + qx * dx + qy * dy + qz * dz
    iqn = 1.0 / qn
    # dL/dT = dL/dP M^T; T = J V, so dL/dJ = dL/dT V^T (only the 4 non-zero J entries)
    gt00 = q00 * m00 + q01 * m01 + q02 * m02; gt01 = q00 * m10 + q01 * m11 + q02 * m12
    gt02 = q00 * m20 + q01 * m21 + q02 * m22
    gt10 = q10 * m00 + q11 * m01 + q12 * m02; gt11 = q10 * m10 + q11 * m11 + q12 * m12
    gt12 = q10 * m20 + q11 * m21 + q12 * m22
    gj00 = gt00 * V[0, 0] + gt01 * V[0, 1] + gt02 * V[0, 2]
    gj02 = gt00 * V[2, 0] + gt01 * V[2, 1] + gt02 * V[2, 2]
    gj11 = gt10 * V[1, 0] + gt11 * V[1, 1] + gt12 * V[1, 2]
    gj12 = gt10 * V[2, 0] + gt11 * V[2, 1] + gt12 * V[2, 2]
    # J00 = fx/z, J02 = -fx u/z, J11 = fy/z, J12 = -fy v/z, u = clamp(x/z); behind the
    # near plane z is replaced by the constant 1, but u = clamp(x) still depends on x
    gz = gz + select(ok & in_front, (-fx * gj00 - fy * gj11 + fx * u * gj02 + fy * v * gj12) * iz2, 0.0)
    inx = ok & (x * iz >= -limx) & (x * iz <= limx)
    gx = gx + select(inx, -fx * iz2 * gj02, 0.0)
    gz = gz + select(inx & in_front, fx * x * iz2 * iz * gj02, 0.0)
    iny = ok & (y * iz >= -limy) & (y * iz <= limy)
    gy = gy + select(iny, -fy * iz2 * gj12, 0.0)
    gz = gz + select(iny & in_front, fy * y * iz2 * iz * gj12, 0.0)
    gm0 = V[0, 0] * gx + V[1, 0] * gy + V[2, 0] * gz
    gm1 = V[0, 1] * gx + V[1, 1] * gy + V[2, 1] * gz
    gm2 = V[0, 2] * gx + V[1, 2] * gy + V[2, 2] * gz
    shape = live & ok
    for l in range(i[4]):
        g = g0 + l
        on, sh_on = lane(live, l), lane(shape, l)
        gm[g, 0] = lane(gm0, l) if on else 0
        gm[g, 1] = lane(gm1, l) if on else 0
        gm[g, 2] = lane(gm2, l) if on else 0
        gs[g, 0] = lane(gs0, l) if sh_on else 0
        gs[g, 1] = lane(gs1, l) if sh_on else 0
        gs[g, 2] = lane(gs2, l) if sh_on else 0
        gq[g, 0] = lane((dw - w * dot) * iqn, l) if sh_on else 0
        gq[g, 1] = lane((dx - qx * dot) * iqn, l) if sh_on else 0
        gq[g, 2] = lane((dy - qy * dot) * iqn, l) if sh_on else 0
        gq[g, 3] = lane((dz - qz * dot) * iqn, l) if sh_on else 0


@nb.njit(parallel=True, **_jit)
def project_bwd(means, quats, scales, w2c, fx, fy, cx, cy, width, height, near, filter2d, compensate,
                g_means2d, g_conics, g_depths, g_comps):
    """Gradients w.r.t. means (N,3), quats (N,4), scales (N,3) of project_fwd's means2d, conics,
    depths and comps."""
    n = means.shape[0]
    gm = np.empty((n, 3), np.float32)
    gq = np.empty((n, 4), np.float32)
    gs = np.empty((n, 3), np.float32)
    limx = 1.3 * 0.5 * width / fx
    limy = 1.3 * 0.5 * height / fy
    V, t = _rigid(w2c)
    for ci in nb.prange((n + CHUNK - 1) // CHUNK):
        for g0 in range(ci * CHUNK, min(n, (ci + 1) * CHUNK), DLANES):
            i = lanes4(g0, n)
            gz = _at(g_depths, i)
            gc = _at(g_comps, i)
            _project_grad(g0, n, mask4(True, True, True, True), means, quats, scales, V, t, fx, fy, limx, limy, near,
                          filter2d, compensate, _col(g_means2d, i, 0), _col(g_means2d, i, 1),
                          _col(g_conics, i, 0), _col(g_conics, i, 1), _col(g_conics, i, 2), gz, gc, gm, gq, gs)
    return gm, gq, gs


@nb.njit(inline="always", **_jit)
def _sh_basis(x, y, z, degree, out):
    """Real SH basis of a unit direction into out[:(degree + 1)^2]."""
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


@nb.njit(inline="always", **_jit)
def _view_basis(g, means, campos, degree, basis):
    """SH basis of the direction from the camera to mean g (not differentiated) into basis;
    False where that direction is not finite."""
    dx = means[g, 0] - campos[0]; dy = means[g, 1] - campos[1]; dz = means[g, 2] - campos[2]
    l = max(math.sqrt(dx * dx + dy * dy + dz * dz), 1e-12)
    _sh_basis(dx / l, dy / l, dz / l, degree, basis)
    return math.isfinite(l)


@nb.njit(inline="always", **_jit)
def _sh_color(g, sh, degree, basis, colors):
    """colors[g] = clamp(SH + 0.5, 0)."""
    acc0 = acc1 = acc2 = 0.5
    for k in range((degree + 1) ** 2):
        acc0 += basis[k] * sh[g, k, 0]; acc1 += basis[k] * sh[g, k, 1]; acc2 += basis[k] * sh[g, k, 2]
    colors[g, 0] = max(acc0, 0.0); colors[g, 1] = max(acc1, 0.0); colors[g, 2] = max(acc2, 0.0)


@nb.njit(inline="always", **_jit)
def _sh_grad(g, degree, finite, basis, colors, g0, g1, g2, gsh):
    """gsh[g] from the colour gradient (g0, g1, g2); none through a clamped channel."""
    nb_ = (degree + 1) ** 2
    if not finite:  # non-finite mean: culled, zero gradient (not NaN)
        g0 = g1 = g2 = 0.0
    g0 = g0 if colors[g, 0] > 0 else 0.0
    g1 = g1 if colors[g, 1] > 0 else 0.0
    g2 = g2 if colors[g, 2] > 0 else 0.0
    for k in range(gsh.shape[1]):
        bk = basis[k] if k < nb_ else 0.0
        gsh[g, k, 0] = bk * g0; gsh[g, k, 1] = bk * g1; gsh[g, k, 2] = bk * g2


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
    colors = np.empty((n, 3), np.float32)
    for c in nb.prange((n + CHUNK - 1) // CHUNK):
        basis = np.empty(16)
        for g in range(c * CHUNK, min(n, (c + 1) * CHUNK)):
            _view_basis(g, means, campos, degree, basis)
            _sh_color(g, sh, degree, basis, colors)
    return colors


@nb.njit(parallel=True, **_jit)
def sh_bwd(sh, means, campos, degree, colors, g_colors):
    n, K = sh.shape[0], sh.shape[1]
    gsh = np.empty((n, K, 3), np.float32)
    for c in nb.prange((n + CHUNK - 1) // CHUNK):
        basis = np.empty(16)
        for g in range(c * CHUNK, min(n, (c + 1) * CHUNK)):
            finite = _view_basis(g, means, campos, degree, basis)
            _sh_grad(g, degree, finite, basis, colors, g_colors[g, 0], g_colors[g, 1], g_colors[g, 2], gsh)
    return gsh


# ------------------------------------------------------------------------------------------
# render()'s CPU path: projection, colours and the rasterizer's per-Gaussian records in one
# pass forward, their chain rule in one pass backward
# ------------------------------------------------------------------------------------------

@nb.njit(parallel=True, **_jit)
def render_fwd(means, quats, scales, opacities, sh, degree, colors_in, campos, w2c, fx, fy, cx, cy,
               width, height, near, filter2d, compensate):
    """project_fwd's outputs, the colours (sh_fwd; colors_in where degree < 0; 0 where culled) and
    the rasterizer's rectangles and records (raster_cpu.rect_record) of opacities * comps."""
    n = means.shape[0]
    means2d = np.empty((n, 2), np.float32)
    conics = np.empty((n, 3), np.float32)
    depths = np.empty(n, np.float32)
    radii = np.empty(n, np.int32)
    comps = np.empty(n, np.float32)
    colors = np.empty((n, 3), np.float32)
    rect = np.empty((n, 4), np.int32)
    grec = np.empty((n, NREC), np.float32)
    limx = 1.3 * 0.5 * width / fx
    limy = 1.3 * 0.5 * height / fy
    V, t = _rigid(w2c)
    for ci in nb.prange((n + CHUNK - 1) // CHUNK):
        basis = np.empty(16)
        for g0 in range(ci * CHUNK, min(n, (ci + 1) * CHUNK), DLANES):
            _project(g0, n, means, quats, scales, opacities, V, t, fx, fy, cx, cy, limx, limy, width, height,
                     near, filter2d, compensate, means2d, conics, depths, radii, comps)
            for g in range(g0, min(n, g0 + DLANES)):
                if degree < 0:
                    for ch in range(3):
                        colors[g, ch] = colors_in[g, ch]
                elif radii[g] > 0:
                    _view_basis(g, means, campos, degree, basis)
                    _sh_color(g, sh, degree, basis, colors)
                else:
                    for ch in range(3):
                        colors[g, ch] = 0
                rect_record(g, means2d[g, 0], means2d[g, 1], conics[g, 0], conics[g, 1], conics[g, 2],
                            opacities[g] * comps[g], colors[g, 0], colors[g, 1], colors[g, 2], depths[g], radii[g],
                            width, height, rect, grec)
    return means2d, conics, depths, radii, comps, colors, rect, grec


@nb.njit(inline="always", **_jit)
def _live(grad, g):
    """Whether row g of the rasterizer's gradient has a non-zero entry (a zero row: no work)."""
    live = False
    for j in range(10):
        live = live or grad[g, j] != 0
    return live


@nb.njit(parallel=True, **_jit)
def render_bwd(means, quats, scales, opacities, sh, degree, colors, campos, w2c, fx, fy, cx, cy,
               width, height, near, filter2d, compensate, comps, grad):
    """Gradients w.r.t. means, quats, scales, opacities and sh (N, K, 3; degree < 0: none, the
    colours' are grad[:, 6:9]) from those of means2d, conics, the rasterized opacity, colour and
    depth (grad (N, 10), the rasterizer's columns). A zero row gives zeros without work."""
    n = means.shape[0]
    gm = np.empty((n, 3), np.float32)
    gq = np.empty((n, 4), np.float32)
    gs = np.empty((n, 3), np.float32)
    gop = np.empty(n, np.float32)
    gsh = np.empty((sh.shape[0], sh.shape[1], 3), np.float32)
    limx = 1.3 * 0.5 * width / fx
    limy = 1.3 * 0.5 * height / fy
    V, t = _rigid(w2c)
    for ci in nb.prange((n + CHUNK - 1) // CHUNK):
        basis = np.empty(16)
        for g0 in range(ci * CHUNK, min(n, (ci + 1) * CHUNK), DLANES):
            i = lanes4(g0, n)
            live = _live(grad, i[0]), _live(grad, i[1]), _live(grad, i[2]), _live(grad, i[3])
            if live[0] or live[1] or live[2] or live[3]:
                _project_grad(g0, n, mask4(*live), means, quats, scales, V, t, fx, fy, limx, limy, near,
                              filter2d, compensate, _col(grad, i, 0), _col(grad, i, 1), _col(grad, i, 2),
                              _col(grad, i, 3), _col(grad, i, 4), _col(grad, i, 9),
                              _col(grad, i, 5) * _at(opacities, i), gm, gq, gs)
            else:
                for g in range(g0, min(n, g0 + DLANES)):
                    for j in range(3):
                        gm[g, j] = 0; gs[g, j] = 0
                    for j in range(4):
                        gq[g, j] = 0
            for g in range(g0, min(n, g0 + DLANES)):
                gop[g] = grad[g, 5] * comps[g]
                if degree < 0:
                    continue
                if live[g - g0]:
                    finite = _view_basis(g, means, campos, degree, basis)
                    _sh_grad(g, degree, finite, basis, colors, grad[g, 6], grad[g, 7], grad[g, 8], gsh)
                else:
                    for k in range(gsh.shape[1]):
                        for ch in range(3):
                            gsh[g, k, ch] = 0
    return gm, gq, gs, gop, gsh
