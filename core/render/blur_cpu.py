"""The SSIM loss on the CPU (numba). The separable blur: a (C, H, W) image filtered along H,
then along W, with a 1-D window and zero padding, as torch's two depthwise convolutions compute
it, 8-10x faster than them on 2 cores (`bench/blur.py`); and SSIM's per-pixel parts around it,
forward and backward (core/training/losses.py ``_SSIM``).

The blur is its own adjoint when the window is symmetric (both 1-D filters are symmetric
Toeplitz matrices, acting on different axes), so the backward pass blurs the gradient's maps.
Each channel is one thread's, so the result does not depend on the thread count.
"""
from __future__ import annotations

import numba as nb
import numpy as np

from .raster_cpu import FAST

_jit = dict(nogil=True, cache=True, error_model="numpy")


@nb.njit(inline="always", fastmath=FAST, **_jit)
def _axpy(w, src, dst, n):
    for j in range(n):
        dst[j] += w * src[j]


@nb.njit(parallel=True, fastmath=FAST, **_jit)
def _blur(x, g, out):
    C, H, W = x.shape
    k = g.shape[0]
    r = k // 2
    for c in nb.prange(C):
        tmp = np.zeros((H, W), x.dtype)
        xc, oc = x[c], out[c]
        for i in range(H):                  # along H: whole rows, vectorised over W
            ti = tmp[i]
            for t in range(k):
                ii = i + t - r
                if 0 <= ii < H:
                    _axpy(g[t], xc[ii], ti, W)
        for i in range(H):                  # along W: shifted rows
            oi, ti = oc[i], tmp[i]
            oi[:] = 0
            for t in range(k):
                lo, hi = max(0, r - t), min(W, W + r - t)
                _axpy(g[t], ti[lo + t - r:hi + t - r], oi[lo:hi], hi - lo)


def separable_blur(x: np.ndarray, g: np.ndarray) -> np.ndarray:
    """``x`` (C, H, W) float32 or float64 blurred by the odd-length window ``g`` along H then W
    (zero padding); a new array."""
    if x.ndim != 3 or g.ndim != 1 or g.shape[0] % 2 != 1:
        raise ValueError(f"need a (C, H, W) image and an odd 1-D window, got {x.shape} and {g.shape}")
    x = np.ascontiguousarray(x)
    out = np.empty_like(x)
    _blur(x, np.ascontiguousarray(g, dtype=x.dtype), out)
    return out


# --- SSIM's per-pixel parts around the blurs (core/training/losses.py _SSIM) ---------------------

@nb.njit(parallel=True, fastmath=FAST, **_jit)
def _stack(x, y, out):
    """out (5C, H, W) = x, y, x*x, y*y, x*y: what the blur turns into SSIM's local statistics."""
    C, H, W = x.shape
    for c in nb.prange(C):
        for i in range(H):
            for j in range(W):
                a, b = x[c, i, j], y[c, i, j]
                out[c, i, j] = a
                out[C + c, i, j] = b
                out[2 * C + c, i, j] = a * a
                out[3 * C + c, i, j] = b * b
                out[4 * C + c, i, j] = a * b


@nb.njit(inline="always", fastmath=FAST, **_jit)
def _terms(st, C, c, i, j, c1, c2):
    mx, my = st[c, i, j], st[C + c, i, j]
    exx, eyy, exy = st[2 * C + c, i, j], st[3 * C + c, i, j], st[4 * C + c, i, j]
    a1, a2 = 2 * mx * my + c1, 2 * (exy - mx * my) + c2
    b1, b2 = mx * mx + my * my + c1, (exx - mx * mx) + (eyy - my * my) + c2
    return mx, my, a1, a2, b1, b2


@nb.njit(parallel=True, fastmath=FAST, **_jit)
def _ssim(st, c1, c2, out):
    """out (C, H, W): SSIM from the blurred statistics st (5C, H, W)."""
    C, H, W = out.shape
    for c in nb.prange(C):
        for i in range(H):
            for j in range(W):
                _, _, a1, a2, b1, b2 = _terms(st, C, c, i, j, c1, c2)
                out[c, i, j] = (a1 * a2) / (b1 * b2)


@nb.njit(parallel=True, fastmath=FAST, **_jit)
def _ssim_grad_maps(st, grad, c1, c2, out):
    """out (3C or 4C, H, W): dL/dmu_x, dL/de_xx (= dL/de_yy), dL/de_xy and, with 4C, dL/dmu_y,
    for the upstream gradient ``grad`` (C, H, W) of the SSIM map."""
    C, H, W = grad.shape
    want_y = out.shape[0] == 4 * C
    for c in nb.prange(C):
        for i in range(H):
            for j in range(W):
                mx, my, a1, a2, b1, b2 = _terms(st, C, c, i, j, c1, c2)
                # no division by a1 or a2: they cross zero (anti-correlated or negative colours),
                # and SSIM / a2 there was 0 / 0 (b1 >= c1 and b2 >= c2 do not)
                q = grad[c, i, j] / (b1 * b2)
                s, d = q * a1 * a2, q * (a2 - a1)
                r = s * (1 / b2 - 1 / b1)
                out[c, i, j] = 2 * (my * d + mx * r)
                out[C + c, i, j] = -s / b2
                out[2 * C + c, i, j] = 2 * q * a1
                if want_y:
                    out[3 * C + c, i, j] = 2 * (mx * d + my * r)


@nb.njit(parallel=True, fastmath=FAST, **_jit)
def _ssim_grad(bl, u, v, first, out):
    """out (C, H, W) = bl[first] + 2 u bl[C] + v bl[2C] (per channel block of C): the gradient of
    the image u (x, or y with first = 3C) from the blurred maps bl."""
    C, H, W = out.shape
    for c in nb.prange(C):
        for i in range(H):
            for j in range(W):
                out[c, i, j] = bl[first + c, i, j] + 2 * u[c, i, j] * bl[C + c, i, j] + v[c, i, j] * bl[2 * C + c, i, j]


def ssim_forward(x: np.ndarray, y: np.ndarray, g: np.ndarray, c1: float, c2: float):
    """Per-pixel SSIM of x against y ((C, H, W) each, one dtype) with the window g: (map, the
    blurred statistics for :func:`ssim_backward`)."""
    st = np.empty((5 * x.shape[0],) + x.shape[1:], x.dtype)
    _stack(np.ascontiguousarray(x), np.ascontiguousarray(y), st)
    st = separable_blur(st, g)
    out = np.empty_like(x)
    _ssim(st, x.dtype.type(c1), x.dtype.type(c2), out)
    return out, st


def ssim_backward(st, x, y, grad, g, c1: float, c2: float, want_y: bool):
    """The gradients (of x, and of y or None) of the SSIM map for its upstream gradient ``grad``:
    dL/dx = B(dL/dmu_x) + 2 x B(dL/de_xx) + y B(dL/de_xy), B the blur (its own adjoint)."""
    C = x.shape[0]
    maps = np.empty(((4 if want_y else 3) * C,) + x.shape[1:], x.dtype)
    _ssim_grad_maps(st, np.ascontiguousarray(grad, dtype=x.dtype), x.dtype.type(c1), x.dtype.type(c2), maps)
    bl = separable_blur(maps, g)
    gx = np.empty_like(x)
    _ssim_grad(bl, x, y, 0, gx)
    if not want_y:
        return gx, None
    gy = np.empty_like(y)
    _ssim_grad(bl, y, x, 3 * C, gy)
    return gx, gy
