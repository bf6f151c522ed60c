"""Wrist-camera calibration (core/robot/calibrate.py) on twin sequences: a known camera mount and
a board on the table, the arm driven through calibration_poses, joint readings with noise, the
board rendered as the D435 sees it, detected, and the mount and board recovered by hand-eye;
bad sequences refused with one line; the calibration file's round trip and a corrupt file."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from auto3r.core.robot.calibrate import (Board, Calibration, CalibrationError, calibration_poses, detect,
                                         hand_eye, load, render_board, rotation_spread, save)
from auto3r.core.robot.piper import (JOINT_MAX, JOINT_MIN, CameraMount, camera_pose, d435_intrinsics, flange_pose,
                                     rpy_from_matrix)

TRUE_MOUNT = CameraMount(6.0, -32.0, 24.0, 1.5, -2.0, 90.0)    # what the arm really carries
NOMINAL = CameraMount(0.0, -30.0, 25.0, 0.0, 0.0, 90.0)        # what the user measured roughly
JOINT_NOISE_DEG = 0.015                                          # the arm's joint readings
W, H, F, CX, CY = d435_intrinsics(640)
K = np.array([[F, 0, CX], [0, F, CY], [0, 0, 1.0]])
BOARD = Board()


def board_on_table(x=0.32, y=0.05, yaw_deg=20.0) -> np.ndarray:
    """The board lying face up on the table (its z axis into the table), centred at (x, y)."""
    a = math.radians(yaw_deg)
    B = np.eye(4)
    B[:3, 0], B[:3, 1], B[:3, 2] = [math.cos(a), math.sin(a), 0], [math.sin(a), -math.cos(a), 0], [0, 0, -1]
    B[:3, 3] = np.array([x, y, 0.0]) - B[:3, :3] @ BOARD.center
    return B


BOARD_BASE = board_on_table()


def angle_deg(Ra, Rb) -> float:
    return math.degrees(math.acos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1)))


def view(cam_base, seed=0):
    """The image of the board from a camera pose (base frame), and its detection."""
    img = render_board(BOARD, K, (W, H), np.linalg.inv(cam_base) @ BOARD_BASE, seed=seed)
    return img, detect(img, BOARD, K)


@pytest.fixture(scope="module")
def twin():
    """Joints from calibration_poses (planned with the nominal mount), the flange poses from noisy
    joint readings, and each image's detection (rendered with the true mount)."""
    joints = np.array(calibration_poses(BOARD_BASE, n=20, seed=0, mount=NOMINAL))
    read = joints + np.radians(np.random.default_rng(7).normal(0.0, JOINT_NOISE_DEG, joints.shape))
    dets = [view(flange_pose(q) @ TRUE_MOUNT.matrix, seed=i)[1] for i, q in enumerate(joints)]
    return joints, flange_pose(read), dets


def refused(fn, *args, **kw) -> str:
    with pytest.raises(CalibrationError) as e:
        fn(*args, **kw)
    msg = str(e.value)
    assert "\n" not in msg and len(msg) < 400, msg
    return msg


# --- board, render, detect ---------------------------------------------------------------------

def test_board_prints_at_scale_and_its_corners_are_metres():
    img = BOARD.image(px_per_mm=10, margin_mm=10)
    assert img.dtype == np.uint8 and img.shape == ((150 + 20) * 10, (210 + 20) * 10)
    assert img[:100].min() == 255 and img[100:400, 100:400].max() == 0   # the paper margin, a black square
    c = BOARD.corners_3d
    assert c.shape == (24, 3) and np.allclose(c[0], [0.03, 0.03, 0]) and np.allclose(c[-1], [0.18, 0.12, 0])
    assert BOARD.cv2().getChessboardSize() == (7, 5)


def test_a_rendered_board_is_detected_where_it_projects():
    """The render is the exact pinhole image: corners found within 0.1 px of their projections
    (OpenCV 4.10's CharucoDetector alone is 0.5 px off) and the pose within 0.1 mm / 0.05 deg."""
    cam = camera_pose(calibration_poses(BOARD_BASE, n=15, seed=3, mount=NOMINAL)[4], NOMINAL)
    T = np.linalg.inv(cam) @ BOARD_BASE
    img, d = view(cam, seed=1)
    assert d is not None and len(d.ids) >= 20 and d.rms_px < 0.2
    p = (T[:3, :3] @ BOARD.corners_3d[d.ids].T).T + T[:3, 3]
    proj = (K @ p.T).T
    err = np.linalg.norm(proj[:, :2] / proj[:, 2:] - d.corners, axis=1)
    assert err.max() < 0.15 and abs(np.mean(d.corners - proj[:, :2] / proj[:, 2:])) < 0.05, err
    assert np.linalg.norm(d.T_cam_board[:3, 3] - T[:3, 3]) < 1e-4
    assert angle_deg(d.T_cam_board[:3, :3], T[:3, :3]) < 0.05
    assert img.shape == (H, W) and 20 < img.std() and np.median(img) > 60


def test_blank_and_noise_images_have_no_board():
    assert detect(np.full((H, W), 128, np.uint8), BOARD, K) is None
    assert detect(np.random.default_rng(0).integers(0, 256, (H, W), dtype=np.uint8), BOARD, K) is None
    # the board behind the camera (its homography alone would show it mirrored): background only
    behind = np.eye(4)
    behind[:3, 3] = [-0.1, -0.07, -0.3]
    img = render_board(BOARD, K, (W, H), behind, noise=0)
    assert img.max() == img.min() == 128 and detect(img, BOARD, K) is None
    behind[2, 3] = 0.3   # in front: seen
    assert detect(render_board(BOARD, K, (W, H), behind), BOARD, K) is not None


# --- poses for the arm -------------------------------------------------------------------------

def test_calibration_poses_are_reachable_varied_and_see_the_board(twin):
    joints = twin[0]
    assert joints.shape == (20, 6) and np.all((joints >= JOINT_MIN) & (joints <= JOINT_MAX))
    cams = camera_pose(joints, NOMINAL)
    c = BOARD_BASE[:3, :3] @ BOARD.center + BOARD_BASE[:3, 3]
    tilt = np.degrees(np.arccos(np.clip(cams[:, :3, 2] @ [0, 0, -1.0], -1, 1)))
    assert tilt.min() > 5 and tilt.max() < 60 and np.ptp(tilt) > 20
    largest, second = rotation_spread(flange_pose(joints))
    assert largest > 40 and second > 25, (largest, second)
    assert np.all(np.linalg.norm(cams[:, :3, 3] - c, axis=1) < 0.32)
    assert all(d is not None and len(d.ids) >= 18 for d in twin[2])


def test_a_board_out_of_reach_is_refused():
    msg = refused(calibration_poses, board_on_table(x=0.75), n=20, mount=NOMINAL)
    assert "reachable" in msg and "nearer the arm" in msg


# --- hand-eye ----------------------------------------------------------------------------------

def test_hand_eye_recovers_the_mount_and_the_board(twin):
    _, flanges, dets = twin
    cal = hand_eye(flanges, dets, BOARD)
    X, T = cal.mount.matrix, TRUE_MOUNT.matrix
    mount_mm, mount_deg = np.linalg.norm(X[:3, 3] - T[:3, 3]) * 1e3, angle_deg(X[:3, :3], T[:3, :3])
    c_true = BOARD_BASE[:3, :3] @ BOARD.center + BOARD_BASE[:3, 3]
    board_mm = np.linalg.norm(cal.board_center - c_true) * 1e3
    board_deg = angle_deg(cal.board_base[:3, :3], BOARD_BASE[:3, :3])
    print(f"mount {mount_mm:.3f} mm {mount_deg:.3f} deg, board {board_mm:.3f} mm {board_deg:.3f} deg, "
          f"{cal.method}, {cal.reprojection_px:.2f} px, {cal.rms_position_mm:.2f} mm {cal.rms_rotation_deg:.2f} deg")
    assert mount_mm < 2.0 and mount_deg < 0.5
    assert board_mm < 2.0 and board_deg < 0.5
    # the nominal mount is off by more than that: the fit did the work
    assert np.linalg.norm(NOMINAL.matrix[:3, 3] - T[:3, 3]) * 1e3 > 5 and angle_deg(NOMINAL.matrix[:3, :3], T[:3, :3]) > 2
    assert cal.views_used == list(range(20)) and cal.position_mm.shape == (20,) and cal.rms_position_mm < 1.0
    assert cal.reprojection_px < 1.0 and abs(cal.mount.yaw_deg - 90) < 0.5
    assert np.allclose(cal.mount.matrix, _matrix_of(cal.mount), atol=1e-9)
    assert np.linalg.norm(cal.object_position((10, 0, 5)) - c_true - BOARD_BASE[:3, 0] * 0.01
                          - [0, 0, 0.005]) < 2e-3


def test_exact_joint_readings_give_a_sharper_mount(twin):
    """Without joint noise only the corners' noise is left: the joint refinement brings the mount
    within 0.05 mm / 0.03 deg (OpenCV's closed-form methods alone stay near 0.1 mm)."""
    joints, _, dets = twin
    cal = hand_eye(flange_pose(joints), dets, BOARD)
    X, T = cal.mount.matrix, TRUE_MOUNT.matrix
    assert np.linalg.norm(X[:3, 3] - T[:3, 3]) < 5e-5 and angle_deg(X[:3, :3], T[:3, :3]) < 0.03
    assert cal.reprojection_px < 0.15 and cal.rms_position_mm < 0.1 and cal.rms_rotation_deg < 0.05


def _matrix_of(m: CameraMount) -> np.ndarray:
    """The mount's matrix rebuilt from its text (what the file stores)."""
    again = CameraMount.parse(str(m)).matrix
    assert np.allclose(np.degrees(rpy_from_matrix(again[:3, :3])), [m.roll_deg, m.pitch_deg, m.yaw_deg], atol=1e-9)
    return again


def test_too_few_views_with_the_board_are_refused(twin):
    _, flanges, dets = twin
    some = [d if i % 5 < 3 else None for i, d in enumerate(dets)]     # 12 of 20 found
    msg = refused(hand_eye, flanges, some, BOARD)
    assert "found in only 12 of 20 views (at least 15 needed)" in msg


def test_a_sequence_of_blank_images_is_refused(twin):
    blank = np.full((H, W), 128, np.uint8)
    dets = [detect(blank, BOARD, K) for _ in range(20)]
    assert "found in only 0 of 20 views" in refused(hand_eye, twin[1], dets, BOARD)


def test_poses_without_rotation_are_refused(twin):
    """The camera only moved (translated), then only turned about its optical axis."""
    F0 = twin[1][0]
    rng = np.random.default_rng(0)
    moved, turned = [], []
    for i in range(15):
        F = F0.copy()
        F[:3, 3] += rng.uniform(-0.03, 0.03, 3)
        moved.append(F)
        R = np.eye(4)
        a = math.radians(-60 + 8.5 * i)
        R[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
        turned.append(F0 @ R)
    dets = [view(F @ TRUE_MOUNT.matrix, seed=i)[1] for i, F in enumerate(moved)]
    assert sum(d is not None for d in dets) == 15
    msg = refused(hand_eye, moved, dets, BOARD)
    assert "rotate the camera by at most 0 degrees" in msg and "two different axes" in msg
    dets = [view(F @ TRUE_MOUNT.matrix, seed=i)[1] for i, F in enumerate(turned)]
    assert sum(d is not None for d in dets) == 15
    assert "about one axis only" in refused(hand_eye, turned, dets, BOARD)


def test_joints_swapped_between_two_views_are_refused(twin):
    _, flanges, dets = twin
    i, j = 2, 11
    assert angle_deg(flanges[i][:3, :3], flanges[j][:3, :3]) > 10
    swapped = flanges.copy()
    swapped[[i, j]] = swapped[[j, i]]
    msg = refused(hand_eye, swapped, dets, BOARD)
    assert "residual" in msg or "disagrees" in msg, msg


def test_mismatched_inputs_are_refused(twin):
    _, flanges, dets = twin
    assert "one 4x4 flange pose per image" in refused(hand_eye, flanges[:19], dets, BOARD)
    bad = flanges.copy()
    bad[3, 0, 0] = np.nan
    assert "not finite" in refused(hand_eye, bad, dets, BOARD)


# --- the file ----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def calibration(twin):
    return hand_eye(twin[1], twin[2], BOARD)


def test_save_load_round_trip(tmp_path, calibration):
    path = save(tmp_path / "camera.json", calibration, d435_intrinsics(640))
    doc = json.loads(path.read_text())
    assert doc["format"] == "auto3r-camera-calibration" and doc["version"] == 1 and doc["date"]
    assert doc["mount"] == str(calibration.mount) and doc["intrinsics"]["fx"] == F
    back = load(path)
    assert isinstance(back, Calibration) and back.mount == calibration.mount
    assert np.allclose(back.board_base, calibration.board_base, atol=1e-12)
    assert np.allclose(back.position_mm, calibration.position_mm) and back.views_used == calibration.views_used
    assert back.intrinsics == {"width": 640, "height": 480, "fx": F, "fy": F, "cx": CX, "cy": CY, "distortion": []}
    assert back.board == BOARD and back.date == doc["date"]
    assert not list(tmp_path.glob(".*.tmp"))   # written atomically: no temporary left


@pytest.mark.parametrize("damage, words", [
    (lambda t: t[: len(t) // 2], "not valid JSON"),
    (lambda t: t.replace('"auto3r-camera-calibration"', '"something-else"'), "not an auto3r-camera-calibration"),
    (lambda t: t.replace('"version": 1', '"version": 7'), "version 7"),
    (lambda t: json.dumps({k: v for k, v in json.loads(t).items() if k != "board_base"}), "lacks 'board_base'"),
    (lambda t: json.dumps({**json.loads(t), "mount": "1 2 x"}), "bad mount"),
    (lambda t: json.dumps({**json.loads(t), "board_base": np.diag([2, 1, 1, 1.0]).tolist()}), "not a rigid"),
    (lambda t: json.dumps({**json.loads(t), "mount": "0 0 10 0 0 0"}), "disagree"),
])
def test_a_bad_file_is_refused_with_one_line(tmp_path, calibration, damage, words):
    path = save(tmp_path / "camera.json", calibration, d435_intrinsics(640))
    path.write_text(damage(path.read_text()))
    msg = refused(load, path)
    assert words in msg and str(path) in msg and "auto3r calibrate" in msg, msg


def test_a_missing_file_is_refused(tmp_path):
    assert "not found" in refused(load, tmp_path / "nothing.json")
