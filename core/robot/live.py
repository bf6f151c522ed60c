"""Live capture (no bpy): the scan's capture callback on a Piper arm with a wrist D435.

``LiveCapture(pool, i)`` is what :func:`~..scan.loop.run_scan` calls for each view, as it calls a
Blender render otherwise, so the same policies, checkpoints, resume and outputs serve a real arm:

1. plan a collision-free move from the joints the arm reports to candidate ``i``'s joints and
   stream it (:class:`~.arm.PiperArm`), then wait until the arm has settled there;
2. grab colour and aligned depth (:class:`~.camera.RealSenseCamera`);
3. pose the view from the joints the arm *reached* (forward kinematics and the calibrated mount),
   not the planned ones, and mask the object from the depth (:mod:`.mask`);
4. log the capture (planned and reached joints, the frame's number and time) so a recorded
   session replays to the same scan.

In path mode the scan calls :meth:`LiveCapture.begin_path` with the chosen path; its move then
streams from a worker thread while each of the path's frames is grabbed as the arm passes it
(at its planned share of the move) and posed from the joint feedback interpolated at the frame's
own timestamp (the camera's global time on the host's clock); the path's last view is taken
settled, as any other.

Held-out views come from ``held_out`` (the digital twin renders them in Blender; a real arm has
no ground truth to evaluate against).
"""
from __future__ import annotations

from dataclasses import dataclass, field
import json
from pathlib import Path
import threading
import time
from typing import Callable

import numpy as np

from ..cameras import Camera
from ..fileio import atomic_write_text
from ..scan.protocol import CaptureFailed, Pool, view_name
from .mask import area_resize, depth_mask
from .piper import JOINT_MAX, JOINT_MIN, CameraMount, camera_pose
from .planning import Planner, PlanningError

SETTLE_TOL_RAD = np.radians(0.05)   # the arm's settled pose, per joint
SETTLE_TIMEOUT = 15.0                # s: a move that has not settled by then is a fault
STREAM_DT = 0.01                     # s between streamed joint targets (100 Hz)
MIN_OBJECT_PX = 16                   # a mask smaller than this (at the capture's size) sees nothing


@dataclass
class CaptureLog:
    """What a live scan captured, in order: enough to replay it from a recording. With ``path``
    every capture rewrites the file (atomically), so a crash keeps all but the frame in flight."""
    entries: list[dict] = field(default_factory=list)
    path: Path | None = None

    def add(self, name: str, planned, reached, frame) -> None:
        self.entries.append({"name": name, "planned": [float(v) for v in planned],
                             "reached": [float(v) for v in reached], "frame": int(frame.index),
                             "timestamp": float(frame.timestamp)})
        if self.path is not None:
            self.save(self.path)

    def save(self, path) -> None:
        atomic_write_text(Path(path), json.dumps({"format": "auto3r-capture-log", "version": 1,
                                                  "captures": self.entries}, indent=1))

    @classmethod
    def load(cls, path) -> "CaptureLog":
        try:
            d = json.loads(Path(path).read_text())
            if d.get("format") != "auto3r-capture-log":
                raise ValueError("not an auto3r capture log")
            return cls(list(d["captures"]))
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise CaptureFailed(f"cannot read the capture log {path} ({e}): record the session again") from None


def live_view(frame, joints, mount: CameraMount, robot, planned: Camera, name: str):
    """The :class:`~..assets.captures.View` of a live ``frame`` taken at ``joints`` (reached),
    at the planned camera's size and in world units. Colour is averaged over the mask (straight
    colour), alpha is the mask's coverage, depth its mean over the mask."""
    from ..assets.captures import View
    intr = frame.intrinsics
    # RealSense's principal point counts pixel centres from 0; the product's from 0.5
    K = np.array([[intr.fx, 0, intr.cx + 0.5], [0, intr.fy, intr.cy + 0.5], [0, 0, 1.0]])
    cam_base = camera_pose(np.asarray(joints, np.float64), mount)
    m = depth_mask(frame.depth, K, cam_base, robot.box_min, robot.box_max, 0.0).astype(np.float32)
    w, h = planned.width, planned.height
    a = area_resize(m, w, h)
    safe = np.maximum(a, 1e-6)
    rgb = area_resize(frame.rgb.astype(np.float32) / 255.0 * m[..., None], w, h) / safe[..., None]
    depth = area_resize(frame.depth * m, w, h) / safe
    sx, sy = w / intr.width, h / intr.height
    cam = Camera(w, h, intr.fx * sx, intr.fy * sy, K[0, 2] * sx, K[1, 2] * sy,
                 robot.base_world @ cam_base, planned.near, planned.far)
    return View(cam, np.clip(rgb, 0, 1) * (a[..., None] > 0), a, np.where(a > 0, depth, 0.0), name)


def stream_move(arm, move) -> None:
    """Send a planned ``move`` to ``arm`` as joint samples every STREAM_DT (none when it is
    already there)."""
    if move.duration <= 0.0:
        return
    n = max(1, int(np.ceil(move.duration / STREAM_DT)))
    q = move.joints(np.arange(1, n + 1) * (move.duration / n))
    # a plan is within the limits up to rounding (the rest pose sits on joint 3's)
    arm.follow(np.clip(q, JOINT_MIN, JOINT_MAX), move.duration / n)


class _PathMove:
    """A path's move, streamed by a worker thread while the scan grabs its frames; ``fractions``:
    when each frame is due, as shares of the move's duration; ``planned``: their planned joints."""

    def __init__(self, arm, move, fractions, planned):
        self.arm, self.move, self.k, self.error = arm, move, 0, None
        self.fractions, self.planned = [float(f) for f in fractions], np.asarray(planned, np.float64)
        self.replay = isinstance(arm, ReplayArm)        # a recording: its frames come as they were taken
        self.t0, self.done = time.monotonic(), threading.Event()
        self.thread = threading.Thread(target=self._run, name="auto3r-path-move", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        """Stream the move, then keep reading the feedback (a late frame is posed from it too)."""
        try:
            stream_move(self.arm, self.move)
            while not self.done.wait(0.005):
                self.arm.joints()
        except BaseException as e:      # raised on the scan's thread, at its next frame
            self.error = e

    def _raise(self) -> None:
        if self.error is not None:
            e, self.error = self.error, None
            raise e

    def next_frame(self) -> np.ndarray:
        """Wait until the arm is due at the next frame; that frame's planned joints."""
        if self.k >= len(self.fractions):
            raise CaptureFailed(f"the path has {len(self.fractions)} frames on the way, not more: "
                                f"resume the scan (its path is taken again)")
        due = self.t0 + self.fractions[self.k] * self.move.duration
        while not self.replay and self.thread.is_alive() and (left := due - time.monotonic()) > 0:
            time.sleep(min(left, 0.002))
        self._raise()
        self.k += 1
        return self.planned[self.k - 1]

    def finish(self) -> None:
        self.done.set()
        self.thread.join()
        self._raise()

    def stop(self) -> None:
        """The scan stopped mid-path: end the stream, the arm holding where it is."""
        self.done.set()
        if self.thread.is_alive():
            self.arm.abort()
            self.thread.join(5.0)


class LiveCapture:
    """The capture callback of a scan on ``arm`` and ``camera``. ``setup``: the scan's setup (world
    units; its ``robot`` the arm's side); ``mount``: the calibrated camera mount; ``held_out``:
    a callback ``(pool, i) -> View`` for the held-out views (the twin's Blender renders)."""

    def __init__(self, setup, config, arm, camera, mount: CameraMount,
                 held_out: Callable | None = None, log: CaptureLog | None = None,
                 settle_tol: float = SETTLE_TOL_RAD, settle_timeout: float = SETTLE_TIMEOUT):
        r = setup.robot
        if r is None:
            raise ValueError("a live capture needs the robot layout (--layout robot)")
        self.setup, self.robot, self.arm, self.camera, self.mount = setup, r, arm, camera, mount
        self.held_out, self.log = held_out, log if log is not None else CaptureLog()
        self.settle_tol, self.settle_timeout = settle_tol, settle_timeout
        self.out = None          # the scan's folder, for the messages (the front end sets it)
        self._path: _PathMove | None = None
        self.planner = Planner(r.obstacles, mount, config.robot_speed, config.robot_roll,
                               nodes=np.concatenate([r.home[None], r.joints]))

    def __call__(self, pool: Pool, i: int):
        name = view_name(pool, i)
        if pool in (Pool.TEST, Pool.VALIDATION):   # simulated views (the twin's renders), off the arm's reach
            if self.held_out is None:
                flag = "--eval-views" if pool is Pool.TEST else "--validation-views"
                raise CaptureFailed(f"a live scan has no held-out views to evaluate against: run it with {flag} 0")
            return self.held_out(pool, i)
        from .arm import ArmError
        from .camera import CameraError
        try:
            if pool is Pool.PATH:
                target, q, frame = self._path_frame()
            else:
                target = self.robot.joints[i]
                path, self._path = self._path, None
                if path is not None:
                    path.finish()           # the path's move ends at its candidate
                else:
                    self.go(target)
                q, _ = self.arm.settle(target, self.settle_tol, self.settle_timeout)
                frame = self.camera.grab()
        except (ArmError, CameraError) as e:   # their "--resume OUT" made the scan's own folder
            self.end_path()
            msg = str(e).replace("--resume OUT", f"--resume {self.out}") if self.out else str(e)
            raise CaptureFailed(msg) from None
        except BaseException:
            self.end_path()
            raise
        self.log.add(name, target, q, frame)
        return live_view(frame, q, self.mount, self.robot, self.setup.world_camera(pool, i), name)

    # --- path mode -------------------------------------------------------------------------------
    def begin_path(self, target, fractions, planned) -> None:
        """Start the move to ``target`` (a candidate's joints) whose frames on the way are due at
        ``fractions`` of it and were planned at joints ``planned`` (N, 6); the scan then asks for
        them in order (Pool.PATH) and for the candidate itself last."""
        self.end_path()
        self._path = _PathMove(self.arm, self.plan(target), fractions, planned)

    def end_path(self) -> None:
        path, self._path = self._path, None
        if path is not None:
            path.stop()

    def _path_frame(self):
        """The next frame on the path's way: (planned joints, the joints at its timestamp, frame)."""
        if self._path is None:
            raise CaptureFailed("a path frame was asked for with no path under way: resume the scan")
        planned = self._path.next_frame()
        frame = self.camera.grab()
        if isinstance(self.arm, ReplayArm):
            return planned, self.arm.frame_joints(frame, planned), frame
        if frame.host_time is None:
            from .camera import CameraError
            raise CameraError("the camera stamps frames with its own clock, so frames taken while the arm "
                              "moves cannot be posed: enable its global time (rs.option.global_time_enabled), "
                              "or scan with one view per move (--path-frames 0)")
        return planned, self.arm.joints_at(frame.host_time), frame

    def plan(self, target):
        """The move from where the arm is to ``target``."""
        q0, _ = self.arm.joints()
        try:
            return self.planner.plan(q0, target)
        except PlanningError as e:
            raise CaptureFailed(f"no collision-free move from the arm's pose to the next view ({e}): "
                                f"move the arm to its rest pose and resume") from None

    def go(self, target) -> None:
        """Plan from where the arm is to ``target`` and stream the move."""
        stream_move(self.arm, self.plan(target))

    def home(self) -> None:
        """To the rest pose the scan's plan starts from (before the first view)."""
        from .arm import ArmError
        try:
            self.go(self.robot.home)
            self.arm.settle(self.robot.home, self.settle_tol, self.settle_timeout)
        except ArmError as e:
            raise CaptureFailed(str(e)) from None


class ReplayArm:
    """The arm of a recorded live session: each settle returns the joints the arm reached at that
    capture then (a capture log's entries, in order), and refuses a scan that asks for another
    view than the recording holds, since its frames would not match."""

    def __init__(self, log: CaptureLog, home):
        self.entries, self.k = list(log.entries), 0
        self.q = np.asarray(home, np.float64)

    def joints(self):
        return self.q.copy(), 0.0

    def follow(self, samples, dt):
        return self.q.copy(), 0.0

    def settle(self, target, tol_rad=None, timeout=None):
        from .arm import ArmError
        if self.k >= len(self.entries):
            raise ArmError(f"the recording ends after {len(self.entries)} captures: replay it with the "
                           f"settings it was recorded with (its metrics.json)")
        e = self.entries[self.k]
        if not np.allclose(e["planned"], np.asarray(target, np.float64), atol=1e-9):
            raise ArmError(f"capture {self.k + 1} of the recording is {e['name']}, not this view: replay it "
                           f"with the settings it was recorded with (its metrics.json)")
        self.k += 1
        self.q = np.asarray(e["reached"], np.float64)
        return self.q.copy(), float(e["timestamp"])

    def frame_joints(self, frame, planned):
        """The joints recorded for a path frame taken on the way: the next capture of the log,
        which must be this frame, planned at ``planned``."""
        from .arm import ArmError
        e = self.entries[self.k] if self.k < len(self.entries) else None
        if e is None or e["frame"] != frame.index or not np.allclose(e["planned"], planned, atol=1e-9):
            got = "nothing more" if e is None else f"{e['name']} (frame {e['frame']})"
            raise ArmError(f"capture {self.k + 1} of the recording is {got}, not this path frame: replay it "
                           f"with the settings it was recorded with (its metrics.json)")
        self.k += 1
        return np.asarray(e["reached"], np.float64)

    def hold(self):
        return self.q.copy(), 0.0

    def abort(self):
        pass

    def close(self):
        pass
