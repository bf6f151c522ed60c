"""Where a scan looks from: the candidate and test cameras around the object, its bounds (no bpy).

:meth:`ScanSetup.around` is the one place that turns an object's geometry and a
:class:`~.config.ScanConfig` into cameras, so the rules (camera distance, the box padding, the
scene extent) exist once, for the CLI, the panel and the benchmarks alike.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
import math
from typing import TYPE_CHECKING, Callable

import numpy as np

from ..cameras import Camera, look_at
from ..viewpoints import candidate_directions, fit_distance, test_directions, validation_directions
from .config import Capture, Layout, ScanConfig
from .frame import Frame
from .protocol import Pool

if TYPE_CHECKING:
    from ..robot.workspace import RobotSetup

BOX_PAD = 0.02          # the initialisation box is the vertices' box grown by this x radius
EXTENT_FACTOR = 1.1     # 3DGS scene extent (learning rate and densification scale) x distance
NEAR, FAR = 0.01, 1000.0  # every camera's clip range, in object radii (the scan frame's units)


def _directions(cameras: list[Camera], center: np.ndarray) -> np.ndarray:
    """Unit vectors from ``center`` to each camera."""
    if not cameras:
        return np.zeros((0, 3))
    d = np.stack([c.center for c in cameras]) - center
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _held_out(config: ScanConfig, layout: str, candidates: list[Camera], center) -> tuple[np.ndarray, np.ndarray]:
    """The test and validation directions (unit vectors from ``center``) for these candidates."""
    train = _directions(candidates, center)
    n_test, n_val = config.eval_views, config.validation_count
    tests = test_directions(n_test, layout, train) if n_test else np.zeros((0, 3))
    return tests, (validation_directions(n_val, layout, train, tests) if n_val else np.zeros((0, 3)))


def _robot_cameras(config: ScanConfig, geometry: "ObjectGeometry", make_camera, distance: float):
    """The robot layout's candidates (the poses the arm reaches), test and validation cameras (world
    units; the held-out ones simulated poses above the table), its
    :class:`~..robot.workspace.RobotSetup` and the camera distance."""
    from ..robot.piper import D435_MIN_DEPTH
    from ..robot.workspace import robot_candidates, test_poses
    center, radius = np.asarray(geometry.center, np.float64), float(geometry.radius)
    if config.capture is not Capture.BLENDER and not config.distance:
        # a live camera's depth (the object's mask) needs the near side past its minimum range
        distance = max(distance, D435_MIN_DEPTH + 1.1 * radius)
    mount, place = robot_place(config)
    poses, robot = robot_candidates(center, radius, geometry.vert_min, geometry.vert_max, distance,
                                    config.pool_size, place[0], place[2], mount, config.robot_roll,
                                    config.robot_speed, lateral=place[1])
    candidates = [make_camera(T) for T in poses]
    table = float(robot.base_world[2, 3])
    tests, vals = ([make_camera(T) for T in test_poses(center, distance, table, d)]
                   for d in _held_out(config, "hemisphere", candidates, center))
    return candidates, tests, vals, robot, distance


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
    """Cameras and bounds in the scan's normalised :class:`~.frame.Frame` (the object at the
    origin, radius 1, for objects set up by :meth:`around`); ``frame`` maps them to world."""
    candidates: list[Camera]      # the pool the policy chooses from (fixed mode: the views)
    test_cameras: list[Camera]    # held-out views: never trained on, never offered
    center: np.ndarray
    radius: float
    box_min: np.ndarray           # Gaussians are initialised in this box
    box_max: np.ndarray
    distance: float               # camera distance from the centre
    frame: Frame = field(default_factory=Frame)
    robot: "RobotSetup | None" = None   # the arm's side of a robot-layout scan (world units, m)
    path_cameras: list[Camera] = field(default_factory=list)  # path mode's frames, as they are taken
    # the scan's own held-out views: its quality estimate and stop rule read them; never trained
    # on, offered or reported (the test views stay the report's)
    validation_cameras: list[Camera] = field(default_factory=list)

    @property
    def extent(self) -> float:
        return EXTENT_FACTOR * self.distance

    @classmethod
    def around(cls, config: ScanConfig, geometry: ObjectGeometry, make_camera: Callable[[np.ndarray], Camera],
               candidates: list[Camera] | None = None, distance: float | None = None) -> "ScanSetup":
        """Cameras around ``geometry`` (world units). ``make_camera(c2w_opencv)`` gives the
        capture's intrinsics.

        ``candidates``: cameras placed elsewhere (the panel's camera objects, world units) instead
        of the layout's; the test cameras then sit at ``distance`` (default: their median distance).
        """
        # the cameras are placed in world units (as the panel's camera objects are), then the
        # whole setup moves into the scan's normalised frame once
        center = np.asarray(geometry.center, np.float64)
        radius = float(geometry.radius)
        robot = None
        if distance is None and candidates is None:
            cam = make_camera(np.eye(4))
            distance = config.distance or fit_distance(radius, math.degrees(min(cam.fov_x, cam.fov_y)))
        if candidates is None and config.layout is Layout.ROBOT:
            candidates, tests, vals, robot, distance = _robot_cameras(config, geometry, make_camera, distance)
        else:
            if candidates is None:
                candidates = [make_camera(look_at(center + distance * d, center))
                              for d in candidate_directions(config.pool_size, config.layout, config.plan_size)]
            elif distance is None:
                distance = float(np.median([np.linalg.norm(c.center - center) for c in candidates]))
            tests, vals = ([make_camera(look_at(center + distance * d, center)) for d in dirs]
                           for dirs in _held_out(config, config.layout, candidates, center))
        for c in list(candidates) + tests + vals:
            check_outside(c.center, center, radius)
        frame = Frame.around(center, radius)
        box_min, box_max = padded_box(geometry)

        def local(c: Camera) -> Camera:  # the clip range is set in object radii (any object size)
            return replace(frame.camera_to_local(c), near=NEAR, far=FAR)

        return cls([local(c) for c in candidates], [local(c) for c in tests],
                   np.zeros(3), 1.0, frame.point_to_local(box_min), frame.point_to_local(box_max),
                   float(distance) / frame.scale, frame, robot, validation_cameras=[local(c) for c in vals])

    def world_camera(self, pool: Pool, index: int) -> Camera:
        """The camera a renderer uses for view ``index`` of ``pool``."""
        cams = {Pool.TEST: self.test_cameras, Pool.PATH: self.path_cameras,
                Pool.VALIDATION: self.validation_cameras}.get(pool, self.candidates)
        return self.frame.camera_to_world(cams[index])

    @property
    def world_radius(self) -> float:
        return self.radius * self.frame.scale

    @property
    def world_distance(self) -> float:
        return self.distance * self.frame.scale

    def check(self) -> None:
        """ValueError if a held-out camera coincides with a candidate (it would be trained on) or a
        validation camera with a test one (the estimate would see the report's views)."""
        tol = 1e-9 * max(1.0, self.distance)
        for held, others, what in ((self.test_cameras + self.validation_cameras, self.candidates,
                                    "evaluation views overlap the training views: a held-out camera is also "
                                    "a candidate"),
                                   (self.validation_cameras, self.test_cameras,
                                    "validation views overlap the evaluation views: a validation camera is also "
                                    "a test camera")):
            if not held or not others:
                continue
            pos = np.stack([c.center for c in others])
            if any(np.linalg.norm(pos - t.center, axis=1).min() <= tol for t in held):
                raise ValueError(what)

    def summary(self) -> dict:
        """The setup without its cameras (those are in the captures' cameras.json), in world
        units; ``frame`` is the scan's normalised frame (``extent`` is in its units)."""
        f = self.frame
        return {"center": f.point_to_world(self.center).tolist(), "radius": self.world_radius,
                "distance": self.world_distance, "extent": self.extent,
                "box_min": f.point_to_world(self.box_min).tolist(), "box_max": f.point_to_world(self.box_max).tolist(),
                "candidates": len(self.candidates), "test_views": len(self.test_cameras),
                "validation_views": len(self.validation_cameras), "frame": f.to_dict(),
                **({"robot": self.robot.state()} if self.robot is not None else {})}

    def state(self) -> dict:
        """Everything, exactly (scan frame), for a checkpoint; :meth:`from_state` inverts it."""
        return {"candidates": [c.to_dict() for c in self.candidates],
                "test_cameras": [c.to_dict() for c in self.test_cameras],
                "validation_cameras": [c.to_dict() for c in self.validation_cameras], "center": self.center.tolist(),
                "radius": self.radius, "box_min": self.box_min.tolist(), "box_max": self.box_max.tolist(),
                "distance": self.distance, "frame": self.frame.to_dict(),
                "robot": self.robot.state() if self.robot is not None else None}

    @classmethod
    def from_state(cls, d: dict) -> "ScanSetup":
        from ..robot.workspace import RobotSetup
        return cls([Camera.from_dict(c) for c in d["candidates"]], [Camera.from_dict(c) for c in d["test_cameras"]],
                   np.array(d["center"], np.float64), float(d["radius"]), np.array(d["box_min"], np.float64),
                   np.array(d["box_max"], np.float64), float(d["distance"]), Frame.from_dict(d["frame"]),
                   RobotSetup.from_state(d.get("robot")),
                   validation_cameras=[Camera.from_dict(c) for c in d.get("validation_cameras", [])])

    @classmethod
    def from_summary(cls, d: dict, candidates: list[Camera], test_cameras: list[Camera],
                     validation_cameras: list[Camera] = ()) -> "ScanSetup":
        """Inverse of :meth:`summary`, with the cameras in world units (as cameras.json stores them)."""
        from ..robot.workspace import RobotSetup
        f = Frame.from_dict(d.get("frame"))
        loc = f.point_to_local
        return cls([f.camera_to_local(c) for c in candidates], [f.camera_to_local(c) for c in test_cameras],
                   loc(d["center"]), float(d["radius"]) / f.scale, loc(d["box_min"]), loc(d["box_max"]),
                   float(d["distance"]) / f.scale, f, RobotSetup.from_state(d.get("robot")),
                   validation_cameras=[f.camera_to_local(c) for c in validation_cameras])


def robot_place(config: ScanConfig):
    """The camera mount and where the object stands in the arm's base frame, (forward, left,
    height) m: from the calibration file (the board's centre, which the object replaces), else
    --robot-mount, --robot-distance and --robot-height."""
    from ..robot.piper import CameraMount
    if config.calibration:
        from ..robot.calibrate import CalibrationError, load
        try:
            cal = load(config.calibration)
        except CalibrationError as e:
            raise SetupError(str(e)) from None
        x, y, z = cal.object_position()
        return cal.mount, (float(x), float(y), max(0.0, float(z)))
    return CameraMount.parse(config.robot_mount), (config.robot_distance, 0.0, config.robot_height)


def padded_box(geometry: ObjectGeometry) -> tuple[np.ndarray, np.ndarray]:
    """The box Gaussians are initialised in: the vertices' box grown by BOX_PAD radii."""
    pad = BOX_PAD * float(geometry.radius)
    return (np.asarray(geometry.vert_min, np.float64) - pad, np.asarray(geometry.vert_max, np.float64) + pad)


def check_outside(position, center, radius: float) -> None:
    """SetupError if a camera at ``position`` lies inside the object's bounding sphere."""
    pos = np.asarray(position, np.float64).reshape(3)
    d = float(np.linalg.norm(pos - np.asarray(center, np.float64).reshape(3)))
    if d <= float(radius):
        where = [float(f"{v:.4g}") for v in pos]
        raise SetupError(f"a camera at {where} is inside the object's bounding sphere "
                         f"(distance {d:.3g} <= radius {float(radius):.3g}); move the cameras further away")
