"""A live scan's Blender side: the digital twin's renders and the front ends' wiring.

``live_capture`` turns the scan's Blender capture into a :class:`~..core.robot.live.LiveCapture`:

- ``twin``: piper_sdk drives a simulated arm (:class:`~..core.robot.twin_arm.PiperTwin`) on a
  virtual CAN bus, and pyrealsense2 reads a simulated D435
  (:class:`~..core.robot.twin_camera.CameraTwin`) that Cycles renders for, at 640x480 from the
  pose the simulated arm really has, on a table top. That pose differs from what the scan is
  told, as a real arm's does: the joints report with noise, the arm's true kinematics are off by
  a few hundredths of a degree per joint and the camera sits a few millimetres off its nominal
  mount (``TWIN_ERRORS``). Held-out views are Blender renders of the object (ground truth).
- ``realsense``: a real Piper on ``config.can_port`` and a real D435; no held-out views.
- ``replay``: a recorded session: its frames from the recording's file, its joints from its log.

A live session records into ``config.recording`` (default OUT/recording): ``frames.db3`` (what
the camera streamed, pyrealsense2's recorder: librealsense 2.59 writes ROS 2 .db3 bags, not
ROS 1 .bag) and ``captures.json`` (the joints at each capture). A resumed session records the
rest into ``resume_N`` inside it; a replay plays a session recorded in one go.
Blender's main thread runs every render; the arm's feedback thread is piper_sdk's own.
"""
from __future__ import annotations

from contextlib import ExitStack, contextmanager
import itertools
import math
import os
import time
from pathlib import Path

import numpy as np

from ..core.cameras import Camera
from ..core.robot.piper import CameraMount, camera_pose
from ..core.scan.config import Capture

# what the twin's arm and camera really are, against what the scan is told (mm and degrees)
TWIN_ERRORS = {"mount": "2.0 -1.5 1.0 0.3 -0.2 0.25", "joint_offsets_deg": (0.03, -0.05, 0.04, 0.06, -0.06, 0.04),
               "joint_noise_deg": 0.01}
TWIN_WIDTH = 640
_channels = itertools.count()


def recording_dir(config, out) -> Path:
    """Where a live session records (a resumed one: the next ``resume_N`` inside it, so the part
    before the stop stays whole); a replay's recording."""
    rec = Path(config.recording) if config.recording else Path(out) / "recording"
    if config.capture is not Capture.REPLAY and (rec / "captures.json").exists():
        k = 1
        while (rec / f"resume_{k}").exists():
            k += 1
        rec = rec / f"resume_{k}"
    return rec


def twin_render(stage, twin_arm, base_world, true_mount: CameraMount, width: int = TWIN_WIDTH):
    """The camera twin's render callback: Cycles from where the simulated arm really is (its
    joints off by TWIN_ERRORS' offsets, its camera on ``true_mount``)."""
    from ..core.robot.piper import d435_intrinsics
    from ..core.robot.twin_table import on_table
    w, h, f, cx, cy = d435_intrinsics(width)
    offsets = np.radians(TWIN_ERRORS["joint_offsets_deg"])

    def render():
        q = twin_arm.true_joints() + offsets
        # the true mount is the nominal one moved by the twin's error, in the flange frame
        c2w = base_world @ camera_pose(q, true_mount)
        cam = Camera(w, h, f, f, cx + 0.5, cy + 0.5, c2w)
        v = stage.capture(cam, "twin")
        return on_table(v.rgb, v.alpha, v.depth, cam, base_world)
    return render


def _nominal_plus(nominal: CameraMount, error: CameraMount) -> CameraMount:
    """The twin's true mount: the nominal one composed with the error (translation in mm and
    rotation in the camera's frame)."""
    return CameraMount.from_matrix(nominal.matrix @ error.matrix)


@contextmanager
def _twin(config, setup, stage, seed: int):
    from ..core.robot.arm import PiperArm
    from ..core.robot.camera import RealSenseCamera
    from ..core.robot.twin_arm import PiperTwin
    from ..core.robot.twin_camera import CameraTwin
    channel = f"auto3r-twin-{os.getpid()}-{next(_channels)}"
    nominal = CameraMount.parse(config.robot_mount)
    true_mount = _nominal_plus(nominal, CameraMount.parse(TWIN_ERRORS["mount"]))
    with ExitStack() as stack:
        arm_twin = stack.enter_context(PiperTwin(channel, q0=setup.robot.home, seed=seed,
                                                 noise_rad=math.radians(TWIN_ERRORS["joint_noise_deg"])))
        arm = stack.enter_context(PiperArm(channel, bustype="virtual", speed=config.robot_speed))
        arm.connect()
        arm.enable()
        cam_twin = CameraTwin(twin_render(stage, arm_twin, setup.robot.base_world, true_mount),
                              width=TWIN_WIDTH, seed=seed, clock=time.time)   # global time, as a D435
        camera = stack.enter_context(RealSenseCamera.open_twin(cam_twin))
        yield arm, camera


@contextmanager
def _hardware(config):
    from ..core.robot.arm import PiperArm
    from ..core.robot.camera import RealSenseCamera
    with ExitStack() as stack:
        arm = stack.enter_context(PiperArm(config.can_port, speed=config.robot_speed))
        arm.connect()
        arm.enable()
        camera = stack.enter_context(RealSenseCamera.open_device())
        yield arm, camera


@contextmanager
def live_capture(config, setup, capture, out, say=lambda m: None):
    """``capture`` (the scan's Blender capture, with its ``stage``) replaced by the live one of
    ``config.capture``; yields the capture callback. CameraError / ArmError while connecting
    become one-line ValueErrors for the front ends."""
    from ..core.robot.arm import ArmError
    from ..core.robot.camera import CameraError, RealSenseCamera
    from ..core.robot.live import CaptureLog, LiveCapture, ReplayArm
    from ..core.scan.protocol import CaptureFailed, view_name
    rec = recording_dir(config, out)
    stage = capture.stage
    held_out = None
    if config.eval_views or config.validation_count:
        def held_out(pool, i):
            return stage.capture(setup.world_camera(pool, i), view_name(pool, i))
    try:
        with ExitStack() as stack:
            if config.capture is Capture.REPLAY:
                log = CaptureLog.load(rec / "captures.json")
                arm = ReplayArm(log, setup.robot.home)
                camera = stack.enter_context(RealSenseCamera.open_bag(rec / "frames.db3"))
                log = CaptureLog()
            else:
                arm, camera = stack.enter_context(_twin(config, setup, stage, config.seed)
                                                  if config.capture is Capture.TWIN else _hardware(config))
                rec.mkdir(parents=True, exist_ok=True)
                camera.record(rec / "frames.db3")
                log = CaptureLog(path=rec / "captures.json")
                say(f"live capture ({config.capture.value}): recording into {rec}")
            # the mount the setup planned with: the calibration file's, else --robot-mount
            lc = LiveCapture(setup, config, arm, camera, setup.robot.mount, held_out, log)
            lc.out = out
            if config.capture is not Capture.REPLAY:
                lc.home()
            try:
                yield lc
            finally:
                arm.hold()
    except (ArmError, CameraError, CaptureFailed) as e:   # connecting or the first move home
        raise ValueError(str(e)) from None


# the twin's board lies this far from where --board-at says (mm, mm, degrees): the fit must find it
TWIN_BOARD_ERROR = (4.0, -3.0, 2.0)


def _parse_board_at(text: str):
    try:
        x, y, yaw = (list(map(float, str(text).replace(",", " ").split())) + [0.0])[:3]
    except ValueError:
        raise ValueError(f"--board-at must be 'X Y YAW' (m, m, degrees), not {text!r}") from None
    if not all(math.isfinite(v) for v in (x, y, yaw)):
        raise ValueError(f"--board-at must be finite numbers, not {text!r}")
    return x, y, yaw


@contextmanager
def _calibration_devices(args, board_base_true, nominal: CameraMount):
    """The arm and camera ``auto3r calibrate`` drives: the real ones, or the twin drawing the board."""
    from ..core.robot.arm import PiperArm
    from ..core.robot.camera import RealSenseCamera
    if args.capture == "realsense":
        with PiperArm(args.can_port, speed=args.speed) as arm, RealSenseCamera.open_device() as camera:
            arm.connect()
            arm.enable()
            yield arm, camera, None
        return
    from ..core.robot.calibration_run import board_twin_render
    from ..core.robot.piper import d435_intrinsics
    from ..core.robot.twin_arm import PiperTwin
    from ..core.robot.twin_camera import CameraTwin
    from ..core.robot.camera import Intrinsics
    channel = f"auto3r-calibrate-{os.getpid()}-{next(_channels)}"
    true_mount = _nominal_plus(nominal, CameraMount.parse(TWIN_ERRORS["mount"]))
    w, h, f, cx, cy = d435_intrinsics(TWIN_WIDTH)
    with PiperTwin(channel, seed=args.seed, noise_rad=math.radians(TWIN_ERRORS["joint_noise_deg"])) as arm_twin, \
            PiperArm(channel, bustype="virtual", speed=args.speed) as arm:
        arm.connect()
        arm.enable()
        render = board_twin_render(arm_twin, board_base_true, true_mount, np.radians(TWIN_ERRORS["joint_offsets_deg"]),
                                   Intrinsics(w, h, f, f, cx, cy), seed=args.seed)
        with RealSenseCamera.open_twin(CameraTwin(render, width=TWIN_WIDTH, seed=args.seed)) as camera:
            yield arm, camera, true_mount


def run_calibration(args) -> int:
    """``auto3r calibrate``: 0 when the file is written; ValueError (exit 2, one line) when refused."""
    from ..core.robot.arm import ArmError
    from ..core.robot.calibrate import Board, CalibrationError, save
    from ..core.robot.calibration_run import board_on_table, calibrate
    from ..core.robot.camera import CameraError
    from ..core.robot.piper import MountError
    board = Board()
    if args.board_image:
        from PIL import Image
        Image.fromarray(board.image(10.0)).save(args.board_image)
        print(f"auto3r: wrote the board ({board.squares_x}x{board.squares_y} squares of {board.square_mm:g} mm, "
              f"{board.dictionary}) to {args.board_image}: print it at 100 % on A4 and lay it flat")
        return 0
    if not args.out:
        raise ValueError("--out is required: the calibration file to write")
    try:   # before the arm moves: a folder that cannot be made would lose its minute of views
        Path(args.out).expanduser().parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValueError(f"cannot make the folder for --out {args.out} ({e.strerror}): choose a writable "
                         f"place") from None
    if not 15 <= args.views <= 30:
        raise ValueError(f"--views must be 15 to 30, not {args.views}")
    x, y, yaw = _parse_board_at(args.board_at)
    try:
        nominal = CameraMount.parse(args.robot_mount).check()
        rough = board_on_table(x, y, yaw, board)
        dx, dy, dyaw = TWIN_BOARD_ERROR if args.capture == "twin" else (0.0, 0.0, 0.0)
        true_board = board_on_table(x + dx * 1e-3, y + dy * 1e-3, yaw + dyaw, board)
        with _calibration_devices(args, true_board, nominal) as (arm, camera, true_mount):
            cal = calibrate(arm, camera, rough, nominal, args.views, board, args.speed, args.seed,
                            say=lambda m: print(f"auto3r: {m}", flush=True))
            intr = camera.intrinsics
            path = save(args.out, cal, {"width": intr.width, "height": intr.height, "fx": intr.fx, "fy": intr.fy,
                                        "cx": intr.cx, "cy": intr.cy})
    except (CalibrationError, ArmError, CameraError, MountError) as e:
        raise ValueError(str(e)) from None
    c = cal.board_center
    print(f"auto3r: mount {cal.mount} (mm, degrees); residual {cal.rms_position_mm:.2f} mm / "
          f"{cal.rms_rotation_deg:.2f} degrees, {cal.reprojection_px:.2f} px over {len(cal.views_used)} views; the "
          f"board's centre at {c[0]:.4f} {c[1]:.4f} {c[2]:.4f} m; wrote {path}")
    if true_mount is not None:
        d = np.linalg.inv(true_mount.matrix) @ cal.mount.matrix
        ang = math.degrees(math.acos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))
        print(f"auto3r: twin: the true mount is {true_mount}; recovered within {np.linalg.norm(d[:3, 3]) * 1e3:.2f} mm "
              f"and {ang:.3f} degrees")
    print(f"auto3r: stand the object where the board's centre was and scan with --calibration {path}")
    return 0
