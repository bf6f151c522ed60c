"""Where a scan looks from: the candidate and test cameras around the object, its bounds (no bpy).

:meth:`ScanSetup.around` is the one place that turns an object's geometry and a
:class:`~.config.ScanConfig` into cameras, so the rules (camera distance, the box padding, the
scene extent) exist once, for the CLI, the panel and the benchmarks alike.
"""
from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Callable

import numpy as np

from ..cameras import Camera, look_at
from .config import ScanConfig
from .layouts import candidate_directions, fit_distance, test_directions

BOX_PAD = 0.02          # the initialisation box is the vertices' box grown by this x radius
EXTENT_FACTOR = 1.1     # 3DGS scene extent (learning rate and densification scale) x distance


class SetupError(ValueError):
    """The cameras cannot see the object as configured; the message says what to change."""


@dataclass
class ObjectGeometry:
    """What a scan needs to know of the object, gathered by the front end (world space)."""
    center: np.ndarray       # bounding-sphere centre
    radius: float            # bounding-sphere radius
    vert_min: np.ndarray     # axis-aligned box of the evaluated vertices
    vert_max: np.ndarray


@dataclass
class ScanSetup:
    candidates: list[Camera]      # the pool the policy chooses from (fixed mode: the views)
    test_cameras: list[Camera]    # held-out views: never trained on, never offered
    center: np.ndarray
    radius: float
    box_min: np.ndarray           # Gaussians are initialised in this box
    box_max: np.ndarray
    distance: float               # camera distance from the centre

    @property
    def extent(self) -> float:
        return EXTENT_FACTOR * self.distance

    @classmethod
    def around(cls, config: ScanConfig, geometry: ObjectGeometry, make_camera: Callable[[np.ndarray], Camera],
               candidates: list[Camera] | None = None, distance: float | None = None) -> "ScanSetup":
        """Cameras around ``geometry``. ``make_camera(c2w_opencv)`` gives the capture's intrinsics.

        ``candidates``: cameras placed elsewhere (the panel's camera objects) instead of the
        layout's; the test cameras then sit at ``distance`` (default: their median distance).
        """
        center = np.asarray(geometry.center, np.float64)
        radius = float(geometry.radius)
        if distance is None and candidates is None:
            fov_deg = math.degrees(make_camera(np.eye(4)).fov_x)
            distance = config.distance or fit_distance(radius, fov_deg)
        if candidates is None:
            candidates = [make_camera(look_at(center + distance * d, center))
                          for d in candidate_directions(config.pool_size, config.layout)]
        elif distance is None:
            distance = float(np.median([np.linalg.norm(c.center - center) for c in candidates]))
        tests = [make_camera(look_at(center + distance * d, center))
                 for d in test_directions(config.eval_views, config.layout)] if config.eval_views else []
        for c in candidates + tests:
            check_outside(c.center, center, radius)
        return cls(list(candidates), tests, center, radius, *padded_box(geometry), float(distance))

    def check(self) -> None:
        """ValueError if a held-out camera coincides with a candidate (it would be trained on)."""
        if not self.candidates or not self.test_cameras:
            return
        cand = np.stack([c.center for c in self.candidates])
        for t in self.test_cameras:
            if np.linalg.norm(cand - t.center, axis=1).min() <= 1e-9 * max(1.0, self.distance):
                raise ValueError("evaluation views overlap the training views: a held-out camera is also "
                                 "a candidate")

    def summary(self) -> dict:
        """The setup without its cameras (those are in the captures' cameras.json)."""
        return {"center": self.center.tolist(), "radius": self.radius, "distance": self.distance,
                "extent": self.extent, "box_min": self.box_min.tolist(), "box_max": self.box_max.tolist(),
                "candidates": len(self.candidates), "test_views": len(self.test_cameras)}

    @classmethod
    def from_summary(cls, d: dict, candidates: list[Camera], test_cameras: list[Camera]) -> "ScanSetup":
        return cls(list(candidates), list(test_cameras), np.array(d["center"], np.float64), float(d["radius"]),
                   np.array(d["box_min"], np.float64), np.array(d["box_max"], np.float64), float(d["distance"]))


def padded_box(geometry: ObjectGeometry) -> tuple[np.ndarray, np.ndarray]:
    """The box Gaussians are initialised in: the vertices' box grown by BOX_PAD radii."""
    pad = BOX_PAD * float(geometry.radius)
    return (np.asarray(geometry.vert_min, np.float64) - pad, np.asarray(geometry.vert_max, np.float64) + pad)


def check_outside(position, center, radius: float) -> None:
    """SetupError if a camera at ``position`` lies inside the object's bounding sphere."""
    pos = np.asarray(position, np.float64).reshape(3)
    d = float(np.linalg.norm(pos - np.asarray(center, np.float64).reshape(3)))
    if d <= float(radius):
        raise SetupError(f"a camera at {np.round(pos, 3).tolist()} is inside the object's bounding sphere "
                         f"(distance {d:.3g} <= radius {float(radius):.3g}); move the cameras further away")
