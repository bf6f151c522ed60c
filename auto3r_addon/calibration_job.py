"""The panel's camera calibration (Calibrate Camera, the twin of ``auto3r calibrate``): the
settings checked on the main thread, the session in a worker thread, the main-thread pump.

::

    main thread (bpy)                              worker thread (no bpy)
    -----------------                              ----------------------
    request_from_settings(scene.auto3r)            plain values only
    request.check()   one-line refusal, nothing written
    CalibrationJob.start() --------------------->  live._calibration_devices (arm over CAN, D435)
                                                   calibration_run.calibrate(..., say)
    poll() <- bpy.app.timers pump, or the   <----  ("view", line) per view of the board
            operator's modal timer                 ("done", result) | ("error", line) | ("cancelled", line)
    cancel() -> threading.Event  ------------->    checked before each view and while the arm moves;
                                                   then arm.hold(): it stops where it is

The worker never touches bpy; :meth:`CalibrationJob.poll` (main thread) drains the queue and
writes ``scene.auto3r.calibration_report``, which the panel shows. One calibration at a time.
"""
from __future__ import annotations

from dataclasses import dataclass
import importlib.util
import math
import os
import queue
import threading
import time
import traceback
from types import SimpleNamespace

import bpy
import numpy as np

from ..core.fileio import OutputError, ensure_writable_dir
from .settings import _decimal, output_dir

SOURCES = {"REALSENSE": "realsense", "TWIN": "twin"}
MIN_VIEWS, MAX_VIEWS = 15, 30                   # auto3r calibrate's range
PACKAGES = {"piper_sdk": "piper_sdk", "can": "python-can", "pyrealsense2": "pyrealsense2",
            "cv2": "opencv-python-headless", "scipy": "scipy"}
POLL_S = 0.1                                    # the pump's period


class CalibrationInputError(ValueError):
    """A setting Calibrate Camera refuses; the one-line message says what to change."""


class _Cancelled(Exception):
    """Raised inside the worker when cancel() was asked for."""


@dataclass(frozen=True)
class CalibrationRequest:
    """A snapshot of the panel's calibration settings (plain values: the worker may read them)."""
    source: str                 # "realsense" or "twin"
    board_at: str               # "X Y YAW" (m, m, degrees)
    views: int
    mount: str                  # the rough mount, "x y z roll pitch yaw" (mm, degrees)
    out: str                    # the calibration file, absolute ('' when the setting is blank)
    can_port: str = "can0"
    speed: float = 0.3
    seed: int = 0

    def check(self):
        """(the nominal CameraMount, (x, y, yaw)); CalibrationInputError with one line, before
        anything moves or is written."""
        from ..core.robot.piper import CameraMount, MountError
        from .live import _parse_board_at
        if self.source not in SOURCES.values():
            raise CalibrationInputError(f"Source must be RealSense or Digital Twin, not {self.source!r}")
        if not MIN_VIEWS <= self.views <= MAX_VIEWS:
            raise CalibrationInputError(f"Views must be {MIN_VIEWS} to {MAX_VIEWS}, not {self.views}: the hand-eye "
                                        f"fit needs at least {MIN_VIEWS} views of the board")
        try:
            board = _parse_board_at(self.board_at)
        except ValueError as e:
            raise CalibrationInputError(str(e).replace("--board-at", "Board At")) from None
        try:
            nominal = CameraMount.parse(self.mount).check()
        except MountError as e:
            raise CalibrationInputError(f"Camera Mount: {e}") from None
        if not 0.0 < self.speed <= 1.0:
            raise CalibrationInputError(f"Arm Speed must be more than 0 (and at most 1), not {self.speed:g}")
        if self.source == "realsense" and not self.can_port.strip():
            raise CalibrationInputError("CAN Port is empty: give the real arm's port, e.g. can0")
        self._check_out()
        missing = [pip for name, pip in PACKAGES.items() if importlib.util.find_spec(name) is None]
        if missing:
            raise CalibrationInputError(f"Calibrate Camera needs {', '.join(missing)}, not installed in this Python: "
                                        f"pip install {' '.join(missing)} (see docs/robot.md)")
        return nominal, board

    def _check_out(self) -> None:
        if not self.out.strip():
            raise CalibrationInputError("Calibration File is empty: choose the file to write, e.g. "
                                        "//camera_calibration.json")
        if self.out.endswith(("/", os.sep)) or os.path.isdir(self.out):
            raise CalibrationInputError(f"Calibration File {self.out} is a folder: give a file name in it, e.g. "
                                        f"camera_calibration.json")
        try:
            ensure_writable_dir(os.path.dirname(self.out) or ".")
        except OutputError as e:
            raise CalibrationInputError(str(e).replace("choose another --out", "choose another Calibration File")
                                        .replace("output folder", "folder").replace("output path", "path")) from None


def request_from_settings(s) -> CalibrationRequest:
    """The request of ``scene.auto3r`` (main thread): Source, Board At, Views, Calibration File, and
    the Robot Arm box's Camera Mount, Arm Speed, Seed."""
    path = s.calibration_file.strip()
    return CalibrationRequest(source=SOURCES[s.calibration_source], board_at=s.board_at, views=int(s.calibration_views),
                              mount=s.robot_mount, out=output_dir(path) if path else "", can_port=s.can_port,
                              speed=_decimal(s.robot_speed), seed=int(s.seed))


class _StoppableArm:
    """The arm as calibrate() sees it: cancel() raises _Cancelled before the next view (its
    first ``joints()``) or during a move (follow's sleeps); everything else is the arm's."""

    def __init__(self, arm, stop: threading.Event):
        self._arm, self._stop = arm, stop

    def __getattr__(self, name):
        return getattr(self._arm, name)

    def _check(self) -> None:
        if self._stop.is_set():
            raise _Cancelled()

    def _sleep(self, seconds: float) -> None:
        if self._stop.wait(max(0.0, seconds)):
            raise _Cancelled()

    def joints(self):
        self._check()
        return self._arm.joints()

    def follow(self, samples, dt):
        self._check()
        return self._arm.follow(samples, dt, sleep=self._sleep)

    def settle(self, *args, **kw):
        self._check()
        return self._arm.settle(*args, **kw)


_current: "CalibrationJob | None" = None


def current() -> "CalibrationJob | None":
    """The running calibration, if any (one at a time)."""
    return _current if _current is not None and _current.running else None


def last() -> "CalibrationJob | None":
    """The latest calibration, running or finished."""
    return _current


def cancel_all(wait: float = 5.0) -> None:
    job = current()
    if job is not None:
        job.cancel(wait)


def _hold(arm) -> None:
    """Stop the arm where it is (it may already be gone: a lost link is the error being reported)."""
    try:
        arm.hold()
    except Exception:  # noqa: BLE001 - the session's own error, if any, is the one to report
        pass


def _angle_deg(R) -> float:
    return math.degrees(math.acos(float(np.clip((np.trace(R) - 1) / 2, -1, 1))))


class CalibrationJob:
    """One calibration session of ``request``; ``start()`` checks it and starts the worker."""

    def __init__(self, request: CalibrationRequest, scene_name: str = ""):
        self.request, self.scene_name = request, scene_name
        self.updates: queue.Queue = queue.Queue()      # worker -> main thread
        self._stop = threading.Event()                 # main thread -> worker
        self.thread: threading.Thread | None = None
        self.running, self.state, self.message = False, "IDLE", ""   # RUNNING, DONE, CANCELLED, ERROR
        self.lines: list[str] = []                     # the views' progress lines, in order
        self.views_done = 0
        self.result: dict | None = None                # calibration, path, true_mount (twin), mount_error
        self.t0 = self.t_end = None
        self._timer = None
        self._seen = 0                                 # worker only: views taken

    # === main thread ===========================================================================
    def start(self, pump: bool = True) -> "CalibrationJob":
        """Check the request (CalibrationInputError, nothing started) and start the worker; with
        ``pump`` a bpy.app.timers callback polls it until it ends."""
        global _current
        if current() is not None:
            raise CalibrationInputError("a camera calibration is already running: cancel it first")
        self._nominal, self._board = self.request.check()
        self.running, self.state, self.t0 = True, "RUNNING", time.perf_counter()
        _current = self
        self.thread = threading.Thread(target=self._worker_main, name="auto3r-calibrate", daemon=True)
        self.thread.start()
        self._write_report()
        if pump:
            self._timer = self._tick         # one bound method, so is_registered() finds it
            bpy.app.timers.register(self._timer, first_interval=POLL_S, persistent=True)
        return self

    def poll(self) -> bool:
        """Apply the worker's progress and result (main thread); True while it runs."""
        while True:
            try:
                kind, *rest = self.updates.get_nowait()
            except queue.Empty:
                break
            if kind == "view":
                self.views_done = rest[0]
                self.lines.append(rest[1])
            elif kind == "done":
                self.result = rest[0]
                self._finish("DONE", self._success_message(rest[0]))
            else:
                self._finish("ERROR" if kind == "error" else "CANCELLED", rest[0])
        self._write_report()
        return self.running

    def wait(self, timeout: float | None = None) -> bool:
        """Poll until the job ends (blocking mode; the main thread sleeps between polls). True when ended."""
        end = None if timeout is None else time.perf_counter() + timeout
        while self.poll():
            if end is not None and time.perf_counter() > end:
                return False
            self.thread.join(timeout=POLL_S)
        return True

    def cancel(self, wait: float = 5.0) -> bool:
        """Stop before the next view, or the move under way, and hold the arm; nothing is written.
        Waits up to ``wait`` s for the worker; True once the job has ended."""
        self._stop.set()
        if self.thread is not None:
            self.thread.join(timeout=max(0.0, wait))
        return not self.poll()

    def _tick(self):
        try:
            running = self.poll()
        except Exception:  # noqa: BLE001 - a timer must never die silently
            traceback.print_exc()
            running = self.running
        return POLL_S if running else None

    def _finish(self, state: str, message: str) -> None:
        self.running, self.state, self.message, self.t_end = False, state, message, time.perf_counter()
        if self.thread is not None:
            self.thread.join(timeout=2.0)   # its last act was to post this

    def report_line(self) -> str:
        """The panel's status line (``calibration_report``)."""
        n = self.request.views
        if self.state == "RUNNING":
            if self._stop.is_set():
                return "Cancelling: the arm stops where it is"
            return f"Calibrating ({self.request.source}): " + (self.lines[-1] if self.lines else f"moving to view 1/{n}")
        if self.state == "DONE":
            cal = self.result["calibration"]
            return (f"Residual {cal.rms_position_mm:.2f} mm / {cal.rms_rotation_deg:.2f}°, {cal.reprojection_px:.2f} px "
                    f"over {len(cal.views_used)} views: {self.result['path']}")
        return f"Error: {self.message}" if self.state == "ERROR" else self.message

    def _write_report(self) -> None:
        scene = bpy.data.scenes.get(self.scene_name) if self.scene_name else None
        s = getattr(scene, "auto3r", None)
        if s is None:
            return
        s.calibration_report = self.report_line()
        for window in getattr(bpy.context.window_manager, "windows", ()):
            for area in window.screen.areas:
                if area.type == 'VIEW_3D':
                    area.tag_redraw()

    def _success_message(self, res: dict) -> str:
        cal, c = res["calibration"], res["calibration"].board_center
        text = (f"Calibrated the camera: mount {cal.mount} (mm, degrees); residual {cal.rms_position_mm:.2f} mm / "
                f"{cal.rms_rotation_deg:.2f} degrees, {cal.reprojection_px:.2f} px over {len(cal.views_used)} views; "
                f"the board's centre at {c[0]:.4f} {c[1]:.4f} {c[2]:.4f} m; wrote {res['path']}")
        if res.get("mount_error") is not None:
            mm, deg = res["mount_error"]
            text += f" (twin: {mm:.2f} mm and {deg:.3f} degrees from the true mount)"
        return text

    # === worker thread (no bpy) ================================================================
    def _worker_main(self) -> None:
        from ..core.robot.arm import ArmError
        from ..core.robot.camera import CameraError
        try:
            res = self._session()
        except _Cancelled:
            self.updates.put(("cancelled", f"Calibration cancelled after {self._seen} of {self.request.views} views: "
                                           f"the arm holds where it stopped; nothing was written"))
        except (ArmError, CameraError, ValueError, OSError) as e:     # CalibrationError, MountError are ValueErrors
            self.updates.put(("error", str(e)))
        except Exception as e:  # noqa: BLE001 - reported as one line; the traceback goes to the console
            traceback.print_exc()
            self.updates.put(("error", f"the calibration failed: {type(e).__name__}: {e}"))
        else:
            self.updates.put(("done", res))

    def _say(self, line: str) -> None:
        self._seen += 1
        self.updates.put(("view", self._seen, line))

    def _session(self) -> dict:
        from ..core.robot.calibrate import Board, save
        from ..core.robot.calibration_run import board_on_table, calibrate
        from . import live
        r, board, (x, y, yaw) = self.request, Board(), self._board
        rough = board_on_table(x, y, yaw, board)
        dx, dy, dyaw = live.TWIN_BOARD_ERROR if r.source == "twin" else (0.0, 0.0, 0.0)
        true_board = board_on_table(x + dx * 1e-3, y + dy * 1e-3, yaw + dyaw, board)
        args = SimpleNamespace(capture=r.source, can_port=r.can_port, speed=r.speed, seed=r.seed)
        with live._calibration_devices(args, true_board, self._nominal) as (arm, camera, true_mount):
            try:
                cal = calibrate(_StoppableArm(arm, self._stop), camera, rough, self._nominal, r.views, board,
                                r.speed, r.seed, say=self._say)
                if self._stop.is_set():
                    raise _Cancelled()
                i = camera.intrinsics
                path = save(r.out, cal, {"width": i.width, "height": i.height, "fx": i.fx, "fy": i.fy,
                                         "cx": i.cx, "cy": i.cy})
            finally:
                _hold(arm)
        res = {"calibration": cal, "path": str(path), "true_mount": true_mount, "mount_error": None}
        if true_mount is not None:
            d = np.linalg.inv(true_mount.matrix) @ cal.mount.matrix
            res["mount_error"] = (float(np.linalg.norm(d[:3, 3]) * 1e3), _angle_deg(d[:3, :3]))
        return res


BOARD_IMAGE = "//auto3r_board.png"


def save_board_image(path: str) -> tuple[str, str]:
    """Write the printable ChArUco board (A4, 10 px/mm) as PNG; (the absolute path, what it is).
    CalibrationInputError with one line for a bad path."""
    from ..core.fileio import atomic_path
    from ..core.robot.calibrate import Board
    path = path.strip()
    if not path:
        raise CalibrationInputError(f"the board image's path is empty: choose a .png file, e.g. {BOARD_IMAGE}")
    out = output_dir(path)
    if not out.lower().endswith(".png"):
        out += ".png"
    if os.path.isdir(out):
        raise CalibrationInputError(f"{out} is a folder: give the board image a file name, e.g. auto3r_board.png")
    try:
        ensure_writable_dir(os.path.dirname(out))
    except OutputError as e:
        raise CalibrationInputError(str(e).replace("; choose another --out", ": choose another file")) from None
    from PIL import Image
    board = Board()
    with atomic_path(out) as tmp:
        Image.fromarray(board.image(10.0)).save(tmp, format="PNG")
    return out, (f"the board ({board.squares_x}x{board.squares_y} squares of {board.square_mm:g} mm, "
                 f"{board.dictionary})")
