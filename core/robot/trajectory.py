"""A planned robot scan as a timed joint trajectory (no bpy): what the rig animates and what
the export writes for a real arm.

``joints[i]`` is the arm's joint vector (rad) at ``i * dt`` seconds from the scan's start. The
arm stops at each view's pose for its capture (one view per move) or captures while moving
(path mode); ``captures`` records each, with the camera pose the plan expects there.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .piper import CameraMount

SAMPLE_RATE = 50.0    # Hz: one sample per animation frame (50 fps); the replay streams at 200 Hz, interpolating


@dataclass
class RobotCapture:
    time: float                 # seconds from the scan's start
    name: str                   # the view's name (cand_012, path_003, ...)
    joints: np.ndarray          # (6,) rad
    camera_base: np.ndarray     # (4, 4) OpenCV camera-to-base pose the plan expects, metres


@dataclass
class RobotMove:
    start: float                # seconds from the scan's start
    duration: float             # seconds of motion (the capture dwell not included)
    to_view: str                # the view the move ends at
    waypoints: int = 2          # joint-space waypoints of its path (2: a straight line)


@dataclass
class Trajectory:
    dt: float = 1.0 / SAMPLE_RATE
    joints: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)))
    captures: list[RobotCapture] = field(default_factory=list)
    moves: list[RobotMove] = field(default_factory=list)
    mount: CameraMount = field(default_factory=CameraMount)
    base_world: np.ndarray = field(default_factory=lambda: np.eye(4))   # the base frame in the scene

    @property
    def times(self) -> np.ndarray:
        return np.arange(len(self.joints)) * self.dt

    @property
    def duration(self) -> float:
        return max(0.0, (len(self.joints) - 1) * self.dt)
