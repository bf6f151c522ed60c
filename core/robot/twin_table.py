"""The digital twin's room (no bpy): what a real wrist camera sees besides the object.

Blender renders the object alone on a transparent film; a D435 over a real table sees the table
top and the room behind it too, with depth for both. ``on_table`` puts the render on a table top
(a plane at the arm base's height, a 1.2 m square, a wood-like checker of 3 cm tiles) before a
far wall beyond the camera's range (no depth), so the scan's mask has to come from depth, as it
does on a real arm (core/robot/mask.py).
"""
from __future__ import annotations

import numpy as np

TABLE_HALF = 0.6          # m: the table top's half width about the base
TILE = 0.03               # m: the checker's tiles
TABLE_RGB = (np.array([172, 128, 84]), np.array([150, 108, 70]))   # two wood tones
WALL_RGB = np.array([88, 92, 98])


def on_table(rgb, alpha, depth, camera, base_world) -> tuple[np.ndarray, np.ndarray]:
    """``rgb`` (H, W, 3) straight colour in [0, 1], ``alpha`` and planar ``depth`` of the object
    alone, seen by ``camera`` (world units, metres) -> (rgb uint8, depth metres) of the object on
    the table top at ``base_world``'s height. The object's pixels keep their depth; the table's
    get the plane's; the wall none."""
    h, w = alpha.shape
    u = (np.arange(w) + 0.5 - camera.cx) / camera.fx
    v = (np.arange(h) + 0.5 - camera.cy) / camera.fy
    uu, vv = np.meshgrid(u, v)
    rays = np.stack([uu, vv, np.ones_like(uu)], -1) @ camera.c2w[:3, :3].T   # planar z = 1 per ray
    o = camera.c2w[:3, 3]
    z0 = float(base_world[2, 3])
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (z0 - o[2]) / rays[..., 2]                  # the planar depth where a ray meets the top
    hit = o[:2] + t[..., None] * rays[..., :2]
    rel = hit - base_world[:2, 3]
    on = (t > 0) & np.all(np.abs(rel) <= TABLE_HALF, axis=-1)
    tiles = (np.floor(hit[..., 0] / TILE) + np.floor(hit[..., 1] / TILE)).astype(np.int64) % 2
    back = np.where(on[..., None], np.where(tiles[..., None] == 0, TABLE_RGB[0], TABLE_RGB[1]), WALL_RGB)
    a = np.clip(np.asarray(alpha, np.float64), 0, 1)[..., None]
    out = np.asarray(rgb, np.float64) * 255.0 * a + back * (1 - a)
    obj = (alpha > 0.5) & (depth > 0)
    d = np.where(obj, depth, np.where(on, t, 0.0))
    return np.clip(np.round(out), 0, 255).astype(np.uint8), d.astype(np.float32)
