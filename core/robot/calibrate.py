"""Wrist-camera calibration of the Piper (no bpy): the camera mount on the flange (hand-eye,
eye-in-hand) and the place of a ChArUco board in the arm's base frame, from the board seen
from 15-30 arm poses.

The board lies on the table where the object will stand (or a measured offset from it), so
the calibration also says where the object is. Board frame: OpenCV's ChArUco frame, origin at
the board's top-left corner (as printed), x along its rows, y down its columns, z into the paper
(a board lying face up on the table has z pointing down). Metres and radians inside; the file
and the messages use mm and degrees.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime, timezone
import itertools
import json
import math
from pathlib import Path

import numpy as np

from .piper import MM, CameraMount, MountError, camera_pose, d435_intrinsics, rpy_from_matrix

FORMAT = "auto3r-camera-calibration"
VERSION = 1
MIN_VIEWS = 15               # views with the board found
MIN_CORNERS = 6              # ChArUco corners for a view's board pose
MIN_SPREAD_DEG = 20.0        # rotation spread of the poses about each of two axes
MAX_RMS_MM, MAX_RMS_DEG = 2.0, 1.0          # hand-eye residual (RMS over the views) ...
MAX_VIEW_MM, MAX_VIEW_DEG = 6.0, 3.0        # ... and in any one view
ROTATION_LENGTH = 0.25       # m: 1 rad of board rotation weighs as 0.25 m in the fit
METHODS = ("TSAI", "PARK", "HORAUD", "ANDREFF", "DANIILIDIS")


class CalibrationError(ValueError):
    """The calibration cannot be made or read; the one-line message says what to do."""


def _cv2():
    import cv2   # opencv-python-headless: only calibration needs it
    return cv2


@dataclass(frozen=True)
class Board:
    """A ChArUco board; the default (7 x 5 squares of 30 mm, 22 mm markers) fits A4 landscape."""
    squares_x: int = 7
    squares_y: int = 5
    square_mm: float = 30.0
    marker_mm: float = 22.0
    dictionary: str = "DICT_5X5_100"

    def cv2(self):
        cv2 = _cv2()
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_mm * MM,
                                      self.marker_mm * MM, d)

    @property
    def size_m(self) -> tuple[float, float]:
        return self.squares_x * self.square_mm * MM, self.squares_y * self.square_mm * MM

    @property
    def center(self) -> np.ndarray:
        """The board's centre in its frame (m)."""
        w, h = self.size_m
        return np.array([w / 2, h / 2, 0.0])

    @property
    def corners_3d(self) -> np.ndarray:
        """The chessboard corners (id order) in the board frame, (N, 3) m, z = 0."""
        return np.asarray(self.cv2().getChessboardCorners(), np.float64).reshape(-1, 3)

    def image(self, px_per_mm: float = 10.0, margin_mm: float = 10.0) -> np.ndarray:
        """The printable board (uint8, white paper margin of ``margin_mm``): print at 100 % scale."""
        sq = int(round(self.square_mm * px_per_mm))
        if abs(sq - self.square_mm * px_per_mm) > 1e-6:
            raise ValueError(f"px_per_mm {px_per_mm:g} gives {self.square_mm * px_per_mm:g} px squares: "
                             f"choose one that gives whole pixels")
        m = int(round(margin_mm * px_per_mm))
        return self.cv2().generateImage((self.squares_x * sq + 2 * m, self.squares_y * sq + 2 * m), marginSize=m,
                                        borderBits=1)

    def to_dict(self) -> dict:
        return {"squares_x": self.squares_x, "squares_y": self.squares_y, "square_mm": self.square_mm,
                "marker_mm": self.marker_mm, "dictionary": self.dictionary}


def render_board(board: Board, K, size, T_cam_board, background: int = 128, blur: float = 0.0,
                 noise: float = 2.0, seed: int = 0, supersample: int = 3, contrast=(25, 230),
                 margin_mm: float = 10.0) -> np.ndarray:
    """The pinhole image (uint8 grey, ``size`` = (w, h)) of the flat board on its paper at
    ``T_cam_board`` (board to OpenCV camera): the printed board warped by its plane's homography
    at ``supersample`` x the resolution and area-averaged, the paper's black and white at
    ``contrast`` grey levels, an optional Gaussian ``blur`` (px) and sensor ``noise`` (grey levels)."""
    cv2 = _cv2()
    w, h = int(size[0]), int(size[1])
    s, ppm = int(supersample), 8.0
    paper = board.image(ppm, margin_mm)
    lut = np.linspace(contrast[0], contrast[1], 256).astype(np.uint8)
    paper = lut[paper]
    T = np.asarray(T_cam_board, np.float64)
    m = margin_mm * ppm
    A = np.array([[1, 0, 0.5 - m], [0, 1, 0.5 - m], [0, 0, ppm / MM]]) * (MM / ppm)   # paper px -> board m
    S = np.array([[s, 0, (s - 1) / 2], [0, s, (s - 1) / 2], [0, 0, 1.0]])             # px -> supersampled px
    Ks = S @ np.asarray(K, np.float64)
    H = Ks @ T[:3][:, [0, 1, 3]] @ A
    big = cv2.warpPerspective(paper, H, (w * s, h * s), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                              borderValue=int(background))
    # pixels whose rays meet the board's plane behind the camera see only background
    n, t = T[:3, 2], T[:3, 3]
    a = np.linalg.inv(Ks).T @ n * float(n @ t)                   # > 0: the ray meets it in front
    corners = np.array([[0, 0, 1], [w * s, 0, 1], [0, h * s, 1], [w * s, h * s, 1.0]]) @ a
    if corners.min() <= 0:                                       # (linear in x, y: else all in front)
        side = np.arange(w * s)[None, :] * a[0] + np.arange(h * s)[:, None] * a[1] + a[2]
        big[side <= 0] = int(background)
    img = cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA).astype(np.float64)
    if blur > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur)
    if noise > 0:
        img += np.random.default_rng(seed).normal(0.0, noise, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


@dataclass
class Detection:
    """The board in one image: its ChArUco corners and its pose in the camera."""
    ids: np.ndarray              # (N,) corner ids
    corners: np.ndarray          # (N, 2) px
    object_points: np.ndarray    # (N, 3) m, the same corners in the board frame
    T_cam_board: np.ndarray      # 4x4, board to camera
    rms_px: float                # reprojection RMS of that pose
    K: np.ndarray
    dist: np.ndarray | None = None


def _pose_from_corners(obj, px, K, dist):
    """Board pose (rvec, tvec) from planar points: IPPE's better solution, refined (LM)."""
    cv2 = _cv2()
    n, rvecs, tvecs, errs = cv2.solvePnPGeneric(obj, px, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not n:
        return None
    best = int(np.argmin(np.asarray(errs).ravel()))
    rvec, tvec = cv2.solvePnPRefineLM(obj, px, K, dist, rvecs[best].copy(), tvecs[best].copy())
    return rvec, tvec


def _subpix(img, px) -> np.ndarray:
    """The corners refined again by cornerSubPix: OpenCV < 4.13's CharucoDetector returns them
    about +0.5 px off (opencv/opencv#25539). The window stays inside the squares' corners, clear
    of the markers (4 mm in from a 30 mm square's sides)."""
    cv2 = _cv2()
    d = np.linalg.norm(px[:, None] - px[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    half = int(np.clip(0.12 * np.median(d.min(1)), 2, 8))
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
    out = cv2.cornerSubPix(img, px.astype(np.float32).reshape(-1, 1, 2), (half, half), (-1, -1), crit)
    return out.reshape(-1, 2).astype(np.float64)


def detect(image, board: Board, K, dist=None) -> Detection | None:
    """The board's ChArUco corners and pose in ``image`` (grey or BGR), or None where fewer than
    :data:`MIN_CORNERS` corners (or only a line of them) are found."""
    cv2 = _cv2()
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    K = np.asarray(K, np.float64)
    dist = None if dist is None else np.asarray(dist, np.float64).ravel()
    cc, ci, _, _ = cv2.aruco.CharucoDetector(board.cv2()).detectBoard(img)
    if ci is None or len(ci) < MIN_CORNERS:
        return None
    ids = ci.ravel().astype(int)
    px = _subpix(img, cc.reshape(-1, 2))
    obj = board.corners_3d[ids]
    spread = np.linalg.svd(obj[:, :2] - obj[:, :2].mean(0), compute_uv=False)
    if spread[-1] < 0.5 * board.square_mm * MM:     # corners along one line: no pose
        return None
    pose = _pose_from_corners(obj, px, K, dist)
    if pose is None:
        return None
    rvec, tvec = pose
    proj = cv2.projectPoints(obj, rvec, tvec, K, dist)[0].reshape(-1, 2)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
    rms = float(np.sqrt(((proj - px) ** 2).sum(1).mean()))
    return Detection(ids, px, obj, T, rms, K, dist)


@dataclass
class Calibration:
    """The camera mount and the board's place in the base frame, with the fit's residuals."""
    mount: CameraMount
    board_base: np.ndarray                   # 4x4, board to base
    position_mm: np.ndarray                  # per used view: predicted vs detected board centre
    rotation_deg: np.ndarray                 # per used view: predicted vs detected board rotation
    views_used: list[int]
    reprojection_px: float = float("nan")   # RMS over every corner of every used view
    method: str = ""
    board: Board = field(default_factory=Board)
    intrinsics: dict | None = None
    date: str = ""

    @property
    def rms_position_mm(self) -> float:
        return float(np.sqrt(np.mean(np.square(self.position_mm))))

    @property
    def rms_rotation_deg(self) -> float:
        return float(np.sqrt(np.mean(np.square(self.rotation_deg))))

    @property
    def board_center(self) -> np.ndarray:
        """The board's centre in the base frame (m)."""
        return self.board_base[:3, :3] @ self.board.center + self.board_base[:3, 3]

    def object_position(self, offset_mm=(0.0, 0.0, 0.0)) -> np.ndarray:
        """Where the object stands (base frame, m): the board's centre moved by ``offset_mm``
        along the board's x (rows) and y (columns) and up out of its face."""
        R = self.board_base[:3, :3]
        o = np.asarray(offset_mm, np.float64) * MM
        return self.board_center + R[:, 0] * o[0] + R[:, 1] * o[1] - R[:, 2] * o[2]


# --- rotations ---------------------------------------------------------------------------------

def _rotvec(R) -> np.ndarray:
    from scipy.spatial.transform import Rotation
    return Rotation.from_matrix(R).as_rotvec()


def _matrix(rotvec, t) -> np.ndarray:
    from scipy.spatial.transform import Rotation
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def _angle_deg(Ra, Rb) -> np.ndarray:
    """Rotation angle(s) between Ra and Rb (..., 3, 3), degrees."""
    c = (np.trace(np.swapaxes(Ra, -1, -2) @ Rb, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def _mean_rotation(Rs) -> np.ndarray:
    U, _, Vt = np.linalg.svd(np.sum(Rs, 0))
    return U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt


def rotation_spread(flange_poses) -> tuple[float, float]:
    """(largest rotation between any two poses, spread about a second axis), degrees: the extents
    of the poses' rotation vectors about their mean rotation along the first two principal axes."""
    R = np.asarray(flange_poses, np.float64)[:, :3, :3]
    v = np.degrees(_rotvec(np.swapaxes(_mean_rotation(R), 0, 1)[None] @ R))
    axes = np.linalg.svd(v - v.mean(0), full_matrices=False)[2]
    extent = np.ptp(v @ axes.T, axis=0)
    pairs = max((_angle_deg(R[i], R[j]) for i, j in itertools.combinations(range(len(R)), 2)), default=0.0)
    return float(pairs), float(extent[1]) if len(extent) > 1 else 0.0


def _check_spread(F) -> None:
    largest, second = rotation_spread(F)
    if largest < MIN_SPREAD_DEG:
        raise CalibrationError(f"the arm poses rotate the camera by at most {largest:.0f} degrees from each other: "
                               f"hand-eye needs poses that tilt the camera at least {MIN_SPREAD_DEG:.0f} degrees "
                               f"about two different axes (use auto3r calibrate's poses)")
    if second < MIN_SPREAD_DEG:
        raise CalibrationError(f"the arm poses tilt the camera about one axis only ({largest:.0f} degrees about it, "
                               f"{second:.0f} about any other): add poses that view the board from its sides as "
                               f"well, tilting the camera at least {MIN_SPREAD_DEG:.0f} degrees about a second axis")


# --- hand-eye ----------------------------------------------------------------------------------

def _board_from(F, X, dets) -> np.ndarray:
    """The board in the base frame averaged over the views, given the mount X."""
    Bs = np.array([f @ X @ d.T_cam_board for f, d in zip(F, dets)])
    B = np.eye(4)
    B[:3, :3], B[:3, 3] = _mean_rotation(Bs[:, :3, :3]), Bs[:, :3, 3].mean(0)
    return B


def _pose_residuals(F, X, B, dets, center) -> tuple[np.ndarray, np.ndarray]:
    """Per view: (mm between the predicted and detected board centres, degrees between their
    rotations), in the camera."""
    pred = np.linalg.inv(F @ X) @ B
    det = np.array([d.T_cam_board for d in dets])
    c_pred = pred[:, :3, :3] @ center + pred[:, :3, 3]
    c_det = det[:, :3, :3] @ center + det[:, :3, 3]
    return np.linalg.norm(c_pred - c_det, axis=1) / MM, _angle_deg(pred[:, :3, :3], det[:, :3, :3])


def _initial(F, dets, center) -> tuple[np.ndarray, np.ndarray, str]:
    """The best of OpenCV's closed-form hand-eye methods (lowest pose residual): (X, B, name)."""
    cv2 = _cv2()
    args = (F[:, :3, :3], F[:, :3, 3:], np.array([d.T_cam_board[:3, :3] for d in dets]),
            np.array([d.T_cam_board[:3, 3:] for d in dets]))
    best = None
    for name in METHODS:
        try:
            R, t = cv2.calibrateHandEye(*args, method=getattr(cv2, f"CALIB_HAND_EYE_{name}"))
        except cv2.error:
            continue
        X = np.eye(4)
        X[:3, :3], X[:3, 3] = R, np.ravel(t)
        if not np.all(np.isfinite(X)):
            continue
        B = _board_from(F, X, dets)
        pos, rot = _pose_residuals(F, X, B, dets, center)
        score = float(np.sqrt(np.mean(pos ** 2)) + np.sqrt(np.mean(rot ** 2)))
        if np.isfinite(score) and (best is None or score < best[0]):
            best = (score, X, B, name.lower())
    if best is None:
        raise CalibrationError("no hand-eye method found a finite solution: check the arm's joint readings match "
                               "the images (same order, one reading per image)")
    return best[1], best[2], best[3]


def _refine(F, X, B, dets, center) -> tuple[np.ndarray, np.ndarray]:
    """Mount and board together by least squares on every view's board pose: its rotation
    (weighted as the displacement it makes :data:`ROTATION_LENGTH` m away) and its centre. Pose
    residuals rather than pixels: the arm's joint noise, not the corners, dominates, and pixel
    residuals let a mount rotation absorb it (3x worse on twin sequences)."""
    from scipy.optimize import least_squares
    Finv = np.linalg.inv(F)
    Td = np.array([d.T_cam_board for d in dets])
    c_det = Td[:, :3, :3] @ center + Td[:, :3, 3]

    def residuals(p):
        P = np.linalg.inv(_matrix(p[:3], p[3:6])) @ Finv @ _matrix(p[6:9], p[9:])   # predicted camera <- board
        rot = _rotvec(np.swapaxes(P[:, :3, :3], 1, 2) @ Td[:, :3, :3]) * ROTATION_LENGTH
        return np.concatenate([rot.ravel(), (P[:, :3, :3] @ center + P[:, :3, 3] - c_det).ravel()])

    p0 = np.concatenate([_rotvec(X[:3, :3]), X[:3, 3], _rotvec(B[:3, :3]), B[:3, 3]])
    r = least_squares(residuals, p0, method="lm", x_scale="jac")
    return _matrix(r.x[:3], r.x[3:6]), _matrix(r.x[6:9], r.x[9:])


def _reprojection_rms(F, X, B, dets) -> float:
    """RMS distance (px) between the detected corners and the corners the fit predicts."""
    cv2 = _cv2()
    err = []
    for P, d in zip(np.linalg.inv(F @ X) @ B, dets):
        proj = cv2.projectPoints(d.object_points, cv2.Rodrigues(P[:3, :3])[0], P[:3, 3], d.K, d.dist)[0]
        err.append(((proj.reshape(-1, 2) - d.corners) ** 2).sum(1))
    return float(np.sqrt(np.mean(np.concatenate(err))))


def _check_residuals(pos, rot, used) -> None:
    """CalibrationError for residuals over the limits, overall (RMS) or in any one view."""
    rms_p, rms_r = float(np.sqrt(np.mean(pos ** 2))), float(np.sqrt(np.mean(rot ** 2)))
    worst = int(np.argmax(np.maximum(pos / MAX_VIEW_MM, rot / MAX_VIEW_DEG)))
    if rms_p > MAX_RMS_MM or rms_r > MAX_RMS_DEG:
        raise CalibrationError(f"hand-eye residual {rms_p:.1f} mm / {rms_r:.1f} degrees over {len(pos)} views (at "
                               f"most {MAX_RMS_MM:g} mm / {MAX_RMS_DEG:g} degree; worst view {used[worst] + 1}: "
                               f"{pos[worst]:.1f} mm / {rot[worst]:.1f} degrees): check the board lies flat and the "
                               f"arm's joint readings match the images")
    if pos[worst] > MAX_VIEW_MM or rot[worst] > MAX_VIEW_DEG:
        raise CalibrationError(f"view {used[worst] + 1} disagrees with the others by {pos[worst]:.1f} mm / "
                               f"{rot[worst]:.1f} degrees (at most {MAX_VIEW_MM:g} mm / {MAX_VIEW_DEG:g}): retake it "
                               f"or drop it (its joint reading or image is off)")


def hand_eye(flange_poses, detections, board: Board = Board()) -> Calibration:
    """The camera mount and the board's place in the base frame from the flange poses (4x4
    base <- flange, :func:`flange_pose` of the joints the arm reported for each image) and each
    image's :func:`detect` result (None where the board was not found). :class:`CalibrationError`
    for too few views, too little rotation between the poses, residuals over the limits or a
    non-finite result."""
    dets_all = list(detections)
    F_all = np.asarray(flange_poses, np.float64)
    if F_all.ndim != 3 or F_all.shape[1:] != (4, 4) or len(F_all) != len(dets_all):
        got = F_all.shape[0] if F_all.ndim else 0
        raise CalibrationError(f"hand-eye needs one 4x4 flange pose per image: got {got} poses for {len(dets_all)} "
                               f"images")
    used = [i for i, d in enumerate(dets_all) if d is not None]
    if len(used) < MIN_VIEWS:
        raise CalibrationError(f"the board was found in only {len(used)} of {len(dets_all)} views (at least "
                               f"{MIN_VIEWS} needed): light it evenly and keep it in view")
    F, dets = F_all[used], [dets_all[i] for i in used]
    if not np.all(np.isfinite(F)):
        raise CalibrationError("a flange pose is not finite: check the arm's joint readings")
    _check_spread(F)
    center = board.center
    X, B, method = _initial(F, dets, center)
    X, B = _refine(F, X, B, dets, center)
    rms_px = _reprojection_rms(F, X, B, dets)
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(B)) and math.isfinite(rms_px)):
        raise CalibrationError("the hand-eye solution is not finite: check the arm's joint readings and retake "
                               "the views")
    pos, rot = _pose_residuals(F, X, B, dets, center)
    _check_residuals(pos, rot, used)
    rpy = np.degrees(rpy_from_matrix(X[:3, :3]))
    mount = CameraMount.parse(str(CameraMount(*(X[:3, 3] / MM), *rpy)))   # as its file will hold it
    return Calibration(mount, B, pos, rot, used, rms_px, method + "+refined", board)


# --- calibration poses -------------------------------------------------------------------------

def _view_targets(board_base, board: Board, distance: float, m: int, rng):
    """``m`` camera positions and view directions (base frame) looking at the board's centre from
    0.9-1.1 x ``distance`` m, 10-50 degrees off its face's normal, from the arm's side of the board
    (azimuths within 80 degrees of the way back to the base: the Piper cannot look down and back
    at its own side)."""
    B = np.asarray(board_base, np.float64)
    c = B[:3, :3] @ board.center + B[:3, 3]
    up = -B[:3, 2]                                       # out of the board's face
    back = np.array([-c[0], -c[1], 0.0]) - up * (-c[0] * up[0] - c[1] * up[1])
    back = back / np.linalg.norm(back) if np.linalg.norm(back) > 1e-6 else B[:3, 0]
    side = np.cross(up, back)
    tilt = np.radians(rng.uniform(10.0, 50.0, m))
    az = np.radians(rng.uniform(-80.0, 80.0, m))
    u = np.cos(tilt)[:, None] * up + np.sin(tilt)[:, None] * (np.cos(az)[:, None] * back + np.sin(az)[:, None] * side)
    r = distance * rng.uniform(0.9, 1.1, m)
    return c + r[:, None] * u, -u


def _board_in_view(Q, mount, B, board: Board, intrinsics, margin_px: float = 5.0) -> np.ndarray:
    """Which joint vectors (..., 6) see every ChArUco corner and half a square around them inside
    the image, ``margin_px`` clear."""
    w, h, f, cx, cy = intrinsics
    (sx, sy), e = board.size_m, 0.5 * board.square_mm * MM
    inner = np.array([[e, e, 0, 1], [sx - e, e, 0, 1], [sx - e, sy - e, 0, 1], [e, sy - e, 0, 1.0]])
    pts = (inner @ np.asarray(B, np.float64).T)[:, :3]
    C = camera_pose(Q, mount)
    p = (pts - C[..., None, :3, 3]) @ C[..., :3, :3]     # (..., 4, 3) in the camera
    z = p[..., 2]
    zs = np.where(z > 1e-3, z, 1e-3)
    u, v = f * p[..., 0] / zs + cx, f * p[..., 1] / zs + cy
    inside = (u > margin_px) & (u < w - margin_px) & (v > margin_px) & (v < h - margin_px) & (z > 1e-3)
    return inside.all(-1)


def _spread_pick(R, n: int) -> list[int]:
    """``n`` of the rotations R (M, 3, 3) far apart from each other (farthest points by angle)."""
    chosen = [0]
    d = _angle_deg(R[0][None], R)
    for _ in range(n - 1):
        i = int(np.argmax(d))
        chosen.append(i)
        d = np.minimum(d, _angle_deg(R[i][None], R))
    return chosen


def calibration_poses(board_base, n: int = 20, distance: float = 0.25, seed: int = 0,
                      mount: CameraMount = CameraMount(), board: Board = Board(), intrinsics=None,
                      q_start=None) -> list[np.ndarray]:
    """``n`` joint vectors (rad, within the limits, clear of the table) that show every corner of
    the board at ``board_base`` (camera on the nominal ``mount``, ``intrinsics`` (w, h, f, cx, cy),
    default the D435's 640x480) from about ``distance`` m: tilted 10-50 degrees from its face's
    normal, from azimuths over the arm's side of it and at rolls about the optical axis over
    +-60 degrees, the most varied rotations of those reached, in a short order from ``q_start``
    (default the rest pose). The Piper cannot look down from much higher: 0.2-0.3 m works for a
    board 250-350 mm from the base. :class:`CalibrationError` when too few are reachable."""
    from .collision import Obstacles
    from .ik import camera_roll, ik_solutions
    mount.check()
    rng = np.random.default_rng(seed)
    B = np.asarray(board_base, np.float64)
    intrinsics = tuple(intrinsics) if intrinsics is not None else d435_intrinsics(640)
    q0 = np.zeros(6) if q_start is None else np.asarray(q_start, np.float64)
    m = max(4 * n, 48)                                   # targets tried
    pos, dirs = _view_targets(B, board, distance, m, rng)
    Q, ok = ik_solutions(pos, dirs, mount, q0, random_seeds=4, seed=seed, retries=1)
    c = B[:3, :3] @ board.center + B[:3, 3]
    half = np.array([1.0, 1.0, 0.0]) * 0.5 * math.hypot(*board.size_m)      # the board as a flat box
    box = Obstacles(c - half, c + half + [0, 0, 0.002], table_z=min(0.0, float(c[2])))
    ok &= box.free(Q, mount) & _board_in_view(Q, mount, B, board, intrinsics)
    # per target, the valid solution nearest a wanted roll (rolls spread over +-60 degrees)
    want = np.radians(rng.uniform(-60.0, 60.0, m))
    off = np.angle(np.exp(1j * (camera_roll(camera_pose(Q, mount)) - want[:, None])))
    cost = np.where(ok, np.abs(off), np.inf)
    best = cost.argmin(1)
    reach = np.isfinite(cost[np.arange(m), best])
    if reach.sum() < n:
        raise CalibrationError(f"only {int(reach.sum())} of {m} calibration views of the board are reachable "
                               f"({n} needed): place the board nearer the arm (its centre is "
                               f"{np.linalg.norm(c[:2]) * 1e3:.0f} mm from the base axis; 250-350 mm works) or "
                               f"use a shorter distance than {distance * 1e3:.0f} mm")
    q = Q[np.arange(m), best][reach]
    q = q[_spread_pick(camera_pose(q, mount)[:, :3, :3], n)]
    order, cur, left = [], q0, list(range(n))
    while left:   # nearest next pose (joint distance): short moves
        i = min(left, key=lambda k: float(np.abs(q[k] - cur).max()))
        order.append(q[i])
        cur = q[i]
        left.remove(i)
    return order


# --- the calibration file ----------------------------------------------------------------------

def _intrinsics_dict(x) -> dict:
    """{"width", "height", "fx", "fy", "cx", "cy", "distortion"} from such a dict or the tuple
    (width, height, f, cx, cy) of :func:`d435_intrinsics`."""
    if isinstance(x, dict):
        d = {"width": x["width"], "height": x["height"], "fx": x.get("fx", x.get("f")), "fy": x.get("fy", x.get("f")),
             "cx": x["cx"], "cy": x["cy"], "distortion": list(x.get("distortion", []))}
    else:
        w, h, f, cx, cy = x
        d = {"width": w, "height": h, "fx": f, "fy": f, "cx": cx, "cy": cy, "distortion": []}
    d["width"], d["height"] = int(d["width"]), int(d["height"])
    for k in ("fx", "fy", "cx", "cy"):
        d[k] = float(d[k])
    d["distortion"] = [float(v) for v in d["distortion"]]
    if not (d["width"] > 0 and d["height"] > 0 and d["fx"] > 0 and d["fy"] > 0
            and all(math.isfinite(v) for v in [d["cx"], d["cy"], *d["distortion"]])):
        raise ValueError(f"camera intrinsics must be a positive size and focal length and finite values: {x!r}")
    return d


def save(path, calibration: Calibration, intrinsics) -> Path:
    """Write the calibration (JSON, atomically) for the scan to read; returns the path."""
    from ..fileio import atomic_write_text, to_jsonable
    c = calibration
    date = c.date or datetime.now(timezone.utc).isoformat(timespec="seconds")
    doc = {"format": FORMAT, "version": VERSION, "date": date, "mount": str(c.mount), "mount_matrix": c.mount.matrix,
           "board_base": c.board_base, "board": c.board.to_dict(), "intrinsics": _intrinsics_dict(intrinsics),
           "residuals": {"position_mm": c.position_mm, "rotation_deg": c.rotation_deg,
                         "rms_position_mm": c.rms_position_mm, "rms_rotation_deg": c.rms_rotation_deg,
                         "reprojection_px": c.reprojection_px},
           "views_used": list(c.views_used), "method": c.method}
    return atomic_write_text(path, json.dumps(to_jsonable(doc), indent=1) + "\n")


def _rigid(value, what: str) -> np.ndarray:
    T = np.asarray(value, np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"{what} is not a finite 4x4 matrix")
    if (np.abs(T[:3, :3].T @ T[:3, :3] - np.eye(3)).max() > 1e-6 or np.linalg.det(T[:3, :3]) < 0
            or np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9):
        raise ValueError(f"{what} is not a rigid transform")
    return T


def _parse(doc) -> Calibration:
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ValueError(f"it is not an {FORMAT} file")
    if doc.get("version") != VERSION:
        raise ValueError(f"its version {doc.get('version')!r} is not {VERSION}")
    mount = CameraMount.parse(doc["mount"])
    if np.abs(_rigid(doc["mount_matrix"], "mount_matrix") - mount.matrix).max() > 1e-6:
        raise ValueError("its mount and mount_matrix disagree")
    res = doc["residuals"]
    pos, rot = np.asarray(res["position_mm"], np.float64), np.asarray(res["rotation_deg"], np.float64)
    used = [int(i) for i in doc["views_used"]]
    if pos.shape != rot.shape or pos.shape != (len(used),) or not np.all(np.isfinite(pos) & np.isfinite(rot)):
        raise ValueError("its residuals do not match its views")
    return Calibration(mount, _rigid(doc["board_base"], "board_base"), pos, rot, used,
                       float(res.get("reprojection_px") or "nan"), str(doc.get("method", "")),
                       Board(**doc["board"]), _intrinsics_dict(doc["intrinsics"]), str(doc["date"]))


def load(path) -> Calibration:
    """Read a calibration file (its intrinsics in ``.intrinsics``); :class:`CalibrationError` with
    one line for a missing or bad file."""
    path = Path(path)
    again = "run auto3r calibrate again"
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CalibrationError(f"camera calibration file {path} not found: {again} or give its path") from None
    except (OSError, UnicodeDecodeError) as e:
        raise CalibrationError(f"camera calibration file {path} cannot be read ({e}): {again}") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise CalibrationError(f"camera calibration file {path} is not valid JSON (line {e.lineno}): {again}") from None
    try:
        return _parse(doc)
    except MountError as e:
        raise CalibrationError(f"camera calibration file {path} has a bad mount ({e}): {again}") from None
    except KeyError as e:
        raise CalibrationError(f"camera calibration file {path} lacks {e.args[0]!r}: {again}") from None
    except (ValueError, TypeError, AttributeError) as e:
        raise CalibrationError(f"camera calibration file {path} is bad: {e}: {again}") from None
