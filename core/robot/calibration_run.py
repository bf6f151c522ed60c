"""``auto3r calibrate``'s session (no bpy): drive the arm through views of the board, grab and
detect each, and solve the hand-eye calibration (core/robot/calibrate.py).

The board's place (``board_on_table``) only needs to be rough: it plans the views; the fit
finds where the board really is. The digital twin's camera draws the board exactly
(``board_twin_render``) from where the simulated arm really is, with its mount and joint errors.
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np

from .calibrate import Board, Calibration, calibration_poses, detect, hand_eye, render_board
from .collision import Obstacles
from .live import stream_move
from .piper import CameraMount, camera_pose, flange_pose
from .planning import Planner


def board_on_table(x: float, y: float, yaw_deg: float = 0.0, board: Board = Board()) -> np.ndarray:
    """The board lying face up on the table (its z axis into the table), centred at (x, y) m in
    the arm's base frame and turned ``yaw_deg`` about the vertical: its 4x4 board-to-base pose."""
    a = math.radians(yaw_deg)
    B = np.eye(4)
    B[:3, 0], B[:3, 1], B[:3, 2] = [math.cos(a), math.sin(a), 0], [math.sin(a), -math.cos(a), 0], [0, 0, -1]
    B[:3, 3] = np.array([x, y, 0.0]) - B[:3, :3] @ board.center
    return B


def board_twin_render(twin_arm, board_base, true_mount: CameraMount, joint_offsets, intrinsics,
                      board: Board = Board(), seed: int = 0) -> Callable:
    """A :class:`~.twin_camera.CameraTwin` render callback: the board as the camera on the
    simulated arm really sees it (``joint_offsets`` rad: the arm's true kinematics against its
    readings), grey on RGB, with no depth."""
    K = intrinsics.matrix()
    size = (intrinsics.width, intrinsics.height)
    calls = [0]

    def render():
        q = twin_arm.true_joints() + np.asarray(joint_offsets, np.float64)
        T = np.linalg.inv(camera_pose(q, true_mount)) @ np.asarray(board_base, np.float64)
        calls[0] += 1
        grey = render_board(board, K, size, T, seed=seed + calls[0])
        return np.repeat(grey[..., None], 3, -1), np.zeros(grey.shape, np.float32)
    return render


def calibrate(arm, camera, board_base, mount: CameraMount, n: int = 20, board: Board = Board(),
              speed: float = 0.3, seed: int = 0, say: Callable[[str], None] = lambda m: None,
              settle_tol: float = math.radians(0.05), timeout: float = 15.0) -> Calibration:
    """Move the arm through ``n`` views of the board at the rough ``board_base``, from the camera on
    the rough ``mount``; grab, detect, and solve. CalibrationError / ArmError / CameraError with one line."""
    intr = camera.intrinsics
    K = intr.matrix()
    q0, _ = arm.joints()
    poses = calibration_poses(board_base, n, seed=seed, mount=mount, board=board,
                              intrinsics=(intr.width, intr.height, intr.fx, intr.cx, intr.cy), q_start=q0)
    c = board_base[:3, :3] @ board.center + board_base[:3, 3]
    half = np.array([1.0, 1.0, 0.0]) * 0.5 * math.hypot(*board.size_m)
    planner = Planner(Obstacles(c - half, c + half + [0, 0, 0.002], table_z=min(0.0, float(c[2]))), mount, speed)
    flanges, dets = [], []
    for k, target in enumerate(poses):
        q_now, _ = arm.joints()
        stream_move(arm, planner.plan(q_now, target))
        q, _ = arm.settle(target, settle_tol, timeout)
        frame = camera.grab()
        grey = frame.rgb.mean(-1).round().astype(np.uint8)
        d = detect(grey, board, K)
        flanges.append(flange_pose(q))
        dets.append(d)
        say(f"view {k + 1}/{len(poses)}: " + (f"{len(d.ids)} corners, {d.rms_px:.2f} px" if d is not None
                                              else "board not found"))
    return hand_eye(np.stack(flanges), dets, board)
