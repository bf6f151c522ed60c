"""The separable blur of the SSIM loss on the CPU (numba): a (C, H, W) image filtered along H,
then along W, with a 1-D window and zero padding, as torch's two depthwise convolutions
compute it, 8-10x faster than them on 2 cores (`bench/blur.py`).

The operator is its own adjoint when the window is symmetric (both 1-D filters are symmetric
Toeplitz matrices, acting on different axes), so the backward pass is the same blur of the
gradient (core/training/losses.py). Each channel is one thread's, so the result does not depend
on the thread count.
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
