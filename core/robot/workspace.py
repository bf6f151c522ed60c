"""The arm's workspace for the robot layout (no bpy): the object placed in front of the arm, and
the candidate camera poses the arm reaches without its links or camera entering the object's
box or the table, from a denser lattice of views around the object.

The scene's units are metres (Blender's default). The arm stands on the table (the plane of
its base) facing +x; the object keeps its place in the scene and the arm is placed around it:
``distance`` m from the base axis to the object's centre, the object's lowest point ``height``
m above the table.
"""
from __future__ import annotations

from dataclasses import dataclass, field
import math

import numpy as np

from ..cameras import look_at
from .collision import Obstacles
from .ik import ik_solutions, nearest
from .piper import REACH, SHOULDER_HEIGHT, CameraMount, camera_pose

HOME = np.zeros(6)              # the Piper's folded rest pose: where every robot scan starts
MAX_RADIUS = 0.2                # m: larger objects leave the camera no room within the reach
BASE_CLEARANCE = 0.08           # m between the object's box and the base axis
LATTICE_FACTOR = 4              # lattice directions tried per candidate wanted
SHELLS = (1.0, 1.25, 1.5)       # lattice distances, x the camera distance (the wrist's +-70 deg
                                # joint 5 leaves few directions at any one distance)


class WorkspaceError(ValueError):
    """The object cannot be scanned by the arm as placed; the message says what to change."""


@dataclass
class RobotSetup:
    """The arm's side of a robot-layout scan: where it stands, its camera mount, and the
    joints of every candidate (in the pool's order)."""
    base_world: np.ndarray                 # the base frame in the scene (4x4)
    mount: CameraMount
    joints: np.ndarray                     # (N, 6) rad, candidate i's pose
    box_min: np.ndarray                    # the object's box in the base frame
    box_max: np.ndarray
    home: np.ndarray = field(default_factory=lambda: HOME.copy())
    roll_limit_deg: float = 180.0
    speed: float = 0.5
    lattice: int = 0                       # lattice poses tried
    reachable: int = 0                     # of them, reachable without collisions from the rest pose

    @property
    def obstacles(self) -> Obstacles:
        return Obstacles(self.box_min, self.box_max, 0.0)

    def to_base(self, T_world) -> np.ndarray:
        return np.linalg.inv(self.base_world) @ T_world

    def summary(self) -> dict:
        return {"base_world": self.base_world.tolist(), "mount": str(self.mount), "lattice": self.lattice,
                "reachable": self.reachable, "candidates": len(self.joints), "speed": self.speed,
                "roll_limit_deg": self.roll_limit_deg}

    def state(self) -> dict:
        return {**self.summary(), "joints": self.joints.tolist(), "box_min": list(map(float, self.box_min)),
                "box_max": list(map(float, self.box_max)), "home": self.home.tolist()}

    @classmethod
    def from_state(cls, d: dict | None) -> "RobotSetup | None":
        if not d:
            return None
        return cls(np.array(d["base_world"]), CameraMount.parse(d["mount"]), np.array(d["joints"]).reshape(-1, 6),
                   np.array(d["box_min"]), np.array(d["box_max"]), np.array(d["home"]), float(d["roll_limit_deg"]),
                   float(d["speed"]), int(d["lattice"]), int(d["reachable"]))


def place_base(center, vert_min, vert_max, distance: float, height: float, lateral: float = 0.0) -> np.ndarray:
    """The base frame (4x4, scene) that puts the object ``distance`` m in front of the arm (and
    ``lateral`` m to its left: a calibrated place) with its lowest point ``height`` m above the
    table."""
    if not (math.isfinite(distance) and math.isfinite(height) and math.isfinite(lateral)):
        raise WorkspaceError("the object's distance and height in the workspace must be finite numbers")
    if height < 0:
        raise WorkspaceError(f"the object would reach {-height * 1e3:.0f} mm into the table (height "
                             f"{height:g} m): set the height above the table to 0 or more")
    c = np.asarray(center, np.float64)
    T = np.eye(4)
    T[:3, 3] = (c[0] - distance, c[1] - lateral, float(vert_min[2]) - height)
    half_x = 0.5 * (float(vert_max[0]) - float(vert_min[0]))
    half_y = 0.5 * (float(vert_max[1]) - float(vert_min[1]))
    if math.hypot(distance, lateral) < half_x + BASE_CLEARANCE and half_y > 0:
        raise WorkspaceError(f"the object ({2 * half_x * 1e3:.0f} mm deep) at {distance * 1e3:.0f} mm from the "
                             f"arm's base overlaps it: set the distance to at least "
                             f"{(half_x + BASE_CLEARANCE) * 1e3:.0f} mm")
    return T


def lattice_directions(n: int) -> np.ndarray:
    from ..viewpoints import fibonacci_directions
    return fibonacci_directions(n, hemisphere=False, offset=0.5, rotation=0.3)


def robot_candidates(center, radius: float, vert_min, vert_max, camera_distance: float, n_candidates: int,
                     distance: float, height: float, mount: CameraMount, roll_limit_deg: float = 180.0,
                     speed: float = 0.5, lattice: int = 0, lateral: float = 0.0) -> tuple[list[np.ndarray], RobotSetup]:
    """Candidate camera poses (OpenCV camera-to-world, scene units = m) the arm reaches, and the
    :class:`RobotSetup`. At most ``n_candidates``, well spread (farthest points) over those of a
    lattice of ``lattice`` directions (default 4 x n_candidates) on spheres at :data:`SHELLS` x
    ``camera_distance`` that the arm
    reaches with every link and the camera clear of the object's box and the table."""
    from ..viewpoints import farthest_point_order
    mount.check()
    if radius > MAX_RADIUS:
        raise WorkspaceError(f"the object (radius {radius:.3g} m) is too large for the Piper's workspace: its "
                             f"camera would stand {camera_distance:.2f} m from the centre and the arm reaches "
                             f"{REACH:.2f} m; scale it below {MAX_RADIUS:g} m radius (the scan's object size)")
    base = place_base(center, vert_min, vert_max, distance, height, lateral)
    inv = np.linalg.inv(base)
    c = inv[:3, :3] @ np.asarray(center, np.float64) + inv[:3, 3]
    box_min = inv[:3, :3] @ np.asarray(vert_min, np.float64) + inv[:3, 3]
    box_max = inv[:3, :3] @ np.asarray(vert_max, np.float64) + inv[:3, 3]
    obstacles = Obstacles(box_min, box_max, 0.0)
    if not obstacles.free(HOME, mount):
        raise WorkspaceError(f"the object at {distance * 1e3:.0f} mm touches the arm in its rest pose: move it "
                             f"further away")
    n_dirs = int(lattice) or max(LATTICE_FACTOR * int(n_candidates), 128)
    dirs = lattice_directions(n_dirs)
    pos = np.concatenate([c + k * camera_distance * dirs for k in SHELLS])
    n_lattice = len(pos)
    above = pos[:, 2] > 0.03 + 0.5 * 0.025          # the camera body clear of the table
    shoulder = np.linalg.norm(pos - [0.0, 0.0, SHOULDER_HEIGHT], axis=1)
    near = above & (shoulder < REACH + 0.02)
    reach = np.zeros(n_lattice, bool)
    joints = np.zeros((n_lattice, 6))
    if near.any():
        Q, ok = ik_solutions(pos[near], c - pos[near], mount, HOME, roll_limit_deg, retries=1)
        ok &= obstacles.free(Q.reshape(-1, 6), mount).reshape(ok.shape)
        q, found = nearest(Q, ok, HOME)
        joints[near], reach[near] = q, found
    idx = np.flatnonzero(reach)
    if len(idx):   # keep the poses a chain of collision-free moves joins to the rest pose
        from .planning import Planner
        joined = Planner(obstacles, mount, speed, roll_limit_deg, nodes=joints[idx]).connected(HOME)
        reach[idx[~joined]] = False
        idx = idx[joined]
    if len(idx) == 0:
        raise WorkspaceError(f"no camera pose around the object is reachable: at {distance * 1e3:.0f} mm from the "
                             f"arm (camera {camera_distance * 1e3:.0f} mm from its centre) the object is out of "
                             f"reach; move it closer (distance) or make it smaller")
    cams = camera_pose(joints[idx], mount)
    keep = farthest_point_order(cams[:, :3, 3], first=0, k=min(int(n_candidates), len(idx)))
    idx = idx[keep]
    robot = RobotSetup(base, mount, joints[idx], box_min, box_max, HOME.copy(), float(roll_limit_deg),
                       float(speed), n_lattice, int(reach.sum()))
    return [base @ T for T in camera_pose(joints[idx], mount)], robot


def test_poses(center, camera_distance: float, table_z: float, directions: np.ndarray) -> list[np.ndarray]:
    """Held-out camera poses (scene) looking at ``center`` from ``directions`` (upper hemisphere;
    the test or validation lattice's), above the table: simulated views for evaluation, not
    necessarily reachable by the arm."""
    c = np.asarray(center, np.float64)
    out = []
    for d in directions:
        eye = c + camera_distance * d
        eye[2] = max(eye[2], table_z + 0.02)
        out.append(look_at(eye, c))
    return out
