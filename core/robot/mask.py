"""The object's mask in a real capture, from its depth (no bpy).

A live frame has no transparent film: the object stands on a table in a room. Every pixel with
depth is lifted into the arm's base frame; the object is what lies inside its box (padded by
``margin``) and above the table plane. The mask is cleaned (a small opening, small islands
dropped, holes filled: the D435 leaves holes on dark and shiny spots) and becomes the view's
alpha, which the trainer already composites over one background colour.
"""
from __future__ import annotations

import numpy as np


def lift(depth_m: np.ndarray, K: np.ndarray, cam_to_base: np.ndarray) -> np.ndarray:
    """Planar depth (H, W) metres -> base-frame points (H, W, 3) (pixel centres at +0.5, the
    product's convention; 0 depth lifts to the camera centre and is masked out by the caller)."""
    h, w = depth_m.shape
    u = (np.arange(w) + 0.5 - K[0, 2]) / K[0, 0]
    v = (np.arange(h) + 0.5 - K[1, 2]) / K[1, 1]
    uu, vv = np.meshgrid(u, v)
    pc = np.stack([uu, vv, np.ones_like(uu)], -1) * depth_m[..., None]
    return pc @ cam_to_base[:3, :3].T + cam_to_base[:3, 3]


def depth_mask(depth_m, K, cam_to_base, box_min, box_max, table_z: float = 0.0,
               margin: float = 0.01, table_margin: float = 0.003, min_island: float = 0.02) -> np.ndarray:
    """The object's mask (H, W) bool: depth inside the box padded by ``margin``, more than
    ``table_margin`` above ``table_z`` (the D435's depth is good to about a millimetre at 0.3 m:
    3 mm keeps the table out and the object's foot in), cleaned. ``box_min``/``box_max``/
    ``table_z`` in the base frame (m); islands smaller than ``min_island`` of the largest are dropped."""
    from scipy import ndimage
    depth_m = np.asarray(depth_m, np.float64)
    p = lift(depth_m, np.asarray(K, np.float64), np.asarray(cam_to_base, np.float64))
    lo = np.asarray(box_min, np.float64) - margin
    hi = np.asarray(box_max, np.float64) + margin
    inside = (depth_m > 0) & np.all((p >= lo) & (p <= hi), axis=-1) & (p[..., 2] > table_z + table_margin)
    inside = ndimage.binary_opening(inside, iterations=1)
    labels, n = ndimage.label(inside)
    if n == 0:
        return inside
    sizes = ndimage.sum(inside, labels, index=np.arange(1, n + 1))
    keep = np.flatnonzero(sizes >= min_island * sizes.max()) + 1
    return ndimage.binary_fill_holes(np.isin(labels, keep))


def area_resize(img: np.ndarray, width: int, height: int) -> np.ndarray:
    """``img`` (H, W[, C]) float resampled to (height, width) by pixel-area averaging (exact for
    integer factors, as 640x480 -> 160x120; box-filtered otherwise)."""
    from PIL import Image
    a = np.asarray(img, np.float32)
    if a.shape[:2] == (height, width):
        return a.copy()
    chans = a[..., None] if a.ndim == 2 else a
    out = np.stack([np.asarray(Image.fromarray(chans[..., c], mode="F").resize((width, height), Image.BOX))
                    for c in range(chans.shape[-1])], -1)
    return out[..., 0] if a.ndim == 2 else out
