"""The scan's normalised frame (no bpy): every scan trains with the object at the origin and of
radius 1, whatever its size and position in the scene, and maps back to world on export.

So the camera clip range, the depth values, the densification thresholds, the learning rates,
the near plane of the rasteriser and every absolute tolerance in the trainer see the same
numbers for a 0.1 mm part and a 40 m building: a scan's quality does not depend on its units.
``local = (world - center) / scale``; rotations, colours and opacities are unchanged.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
import math

import numpy as np

from ..cameras import Camera


@dataclass(frozen=True)
class Frame:
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)   # world position of the local origin
    scale: float = 1.0                                     # world units per local unit

    def __post_init__(self):
        c = tuple(float(v) for v in np.asarray(self.center, np.float64).reshape(3))
        if not (all(math.isfinite(v) for v in c) and math.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"a scan frame needs a finite centre and a positive scale, not {c}, {self.scale}")
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "scale", float(self.scale))

    @classmethod
    def around(cls, center, radius: float) -> "Frame":
        """The frame that puts a bounding sphere at the origin with radius 1."""
        return cls(tuple(np.asarray(center, np.float64).reshape(3)), float(radius))

    @property
    def is_identity(self) -> bool:
        return self.scale == 1.0 and self.center == (0.0, 0.0, 0.0)

    # --- points and cameras -----------------------------------------------------------------
    def point_to_local(self, p) -> np.ndarray:
        return (np.asarray(p, np.float64) - np.asarray(self.center)) / self.scale

    def point_to_world(self, p) -> np.ndarray:
        return np.asarray(p, np.float64) * self.scale + np.asarray(self.center)

    def camera_to_local(self, cam: Camera) -> Camera:
        if self.is_identity:
            return cam
        c2w = cam.c2w.copy()
        c2w[:3, 3] = self.point_to_local(c2w[:3, 3])
        return replace(cam, c2w=c2w, near=cam.near / self.scale, far=cam.far / self.scale)

    def camera_to_world(self, cam: Camera) -> Camera:
        """The camera a renderer uses: pose, clip range (near, far) in world units."""
        if self.is_identity:
            return cam
        c2w = cam.c2w.copy()
        c2w[:3, 3] = self.point_to_world(c2w[:3, 3])
        return replace(cam, c2w=c2w, near=cam.near * self.scale, far=cam.far * self.scale)

    # --- views (planar depth scales with the frame) -------------------------------------------
    def view_to_local(self, view):
        if self.is_identity:
            return view
        return replace(view, camera=self.camera_to_local(view.camera),
                       depth=(view.depth.astype(np.float64) / self.scale).astype(np.float32))

    def view_to_world(self, view):
        if self.is_identity:
            return view
        return replace(view, camera=self.camera_to_world(view.camera),
                       depth=(view.depth.astype(np.float64) * self.scale).astype(np.float32))

    # --- Gaussians ----------------------------------------------------------------------------
    def asset_to_world(self, asset):
        """A :class:`~..assets.asset.GaussianAsset` trained in this frame, in world units."""
        if self.is_identity or asset is None:
            return asset
        return replace(asset, means=self.point_to_world(asset.means),
                       scales_log=asset.scales_log.astype(np.float64) + math.log(self.scale))

    def to_dict(self) -> dict:
        return {"center": list(self.center), "scale": self.scale}

    @classmethod
    def from_dict(cls, d: dict | None) -> "Frame":
        return cls() if not d else cls(tuple(d["center"]), float(d["scale"]))
