"""The AgileX Piper arm (no bpy): its modified-DH chain, limits, forward kinematics, the
wrist-camera mount and piper_sdk units.

Lengths are in metres here (the DH table is in mm, as the SDK's), angles in radians. Every
function takes joint vectors batched or not: ``q`` of shape (6,) or (..., 6). The base frame
is DH frame 0: z up, at the arm's mounting face (the table top).
"""
from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np

MM = 1e-3

# modified (Craig) DH, per link: RotX(alpha) . TransX(a) . RotZ(theta + offset) . TransZ(d)
DH_ALPHA = np.array([0.0, -math.pi / 2, 0.0, math.pi / 2, -math.pi / 2, math.pi / 2])
DH_A = np.array([0.0, 0.0, 285.03, -21.98, 0.0, 0.0]) * MM
DH_D = np.array([123.0, 0.0, 0.0, 250.75, 0.0, 91.0]) * MM
DH_OFFSET = np.radians([0.0, -172.22, -102.78, 0.0, 0.0, 0.0])   # piper_sdk's default (dh_is_offset=1)

JOINT_MIN = np.array([-2.6179, 0.0, -2.967, -1.745, -1.22, -2.0944])
JOINT_MAX = np.array([2.6179, 3.14, 0.0, 1.745, 1.22, 2.0944])
URDF_VELOCITY = np.array([5.0, 5.0, 5.0, 5.0, 5.0, 3.0])   # rad/s
SDK_SPEED_CAP = 3.0                                          # rad/s, every joint
VELOCITY_LIMIT = np.minimum(URDF_VELOCITY, SDK_SPEED_CAP)   # what a plan may use
ACCELERATION_LIMIT = np.full(6, 5.0)                         # rad/s^2 (the SDK's default)
REACH = 0.6277                                               # m, joint 2 to the flange, stretched
SHOULDER_HEIGHT = 0.123                                      # m, joint 2 above the base

CHECK_POSE_FLANGE_MM = (56.128, 0.0, 213.266)                # FK at q = 0 (piper_sdk)
SDK_ANGLE_UNIT = math.radians(0.001)                         # JointCtrl: integers of 0.001 degree


def link_transform(alpha, a, theta, d) -> np.ndarray:
    """One modified-DH link, batched over ``theta``: RotX(alpha) TransX(a) RotZ(theta) TransZ(d)."""
    theta = np.asarray(theta, np.float64)
    ca, sa = math.cos(alpha), math.sin(alpha)
    ct, st = np.cos(theta), np.sin(theta)
    m = np.zeros(theta.shape + (4, 4))
    m[..., 0, 0], m[..., 0, 1], m[..., 0, 3] = ct, -st, a
    m[..., 1, 0], m[..., 1, 1], m[..., 1, 2], m[..., 1, 3] = st * ca, ct * ca, -sa, -sa * d
    m[..., 2, 0], m[..., 2, 1], m[..., 2, 2], m[..., 2, 3] = st * sa, ct * sa, ca, ca * d
    m[..., 3, 3] = 1.0
    return m


def link_frames(q) -> np.ndarray:
    """Frames of the base and links 1..6 in the base frame, shape (..., 7, 4, 4); [..., 6] is
    the flange. Frame i's z axis is joint i's axis."""
    q = np.asarray(q, np.float64)
    if q.shape[-1] != 6:
        raise ValueError(f"the Piper has 6 joints, got a joint vector of shape {q.shape}")
    out = np.zeros(q.shape[:-1] + (7, 4, 4))
    T = np.broadcast_to(np.eye(4), q.shape[:-1] + (4, 4)).copy()
    out[..., 0, :, :] = T
    for i in range(6):
        T = T @ link_transform(DH_ALPHA[i], DH_A[i], q[..., i] + DH_OFFSET[i], DH_D[i])
        out[..., i + 1, :, :] = T
    return out


def flange_pose(q) -> np.ndarray:
    """Forward kinematics: the flange frame in the base frame, (..., 4, 4), metres."""
    return link_frames(q)[..., 6, :, :]


def rpy_from_matrix(R) -> tuple[float, float, float]:
    """Roll, pitch, yaw (radians) with R = Rz(yaw) Ry(pitch) Rx(roll), as piper_sdk reports."""
    R = np.asarray(R, np.float64)
    pitch = math.atan2(-R[2, 0], math.hypot(R[0, 0], R[1, 0]))
    if abs(math.cos(pitch)) < 1e-9:
        return math.atan2(-R[1, 2], R[1, 1]), pitch, 0.0
    return math.atan2(R[2, 1], R[2, 2]), pitch, math.atan2(R[1, 0], R[0, 0])


def matrix_from_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw), math.sin(yaw))
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def within_limits(q, tol: float = 1e-9) -> np.ndarray:
    q = np.asarray(q, np.float64)
    return np.all((q >= JOINT_MIN - tol) & (q <= JOINT_MAX + tol), axis=-1)


def to_sdk_units(q) -> np.ndarray:
    """Joint angles (rad) -> piper_sdk JointCtrl integers (0.001 degree)."""
    return np.rint(np.asarray(q, np.float64) / SDK_ANGLE_UNIT).astype(np.int64)


def from_sdk_units(ticks) -> np.ndarray:
    return np.asarray(ticks, np.float64) * SDK_ANGLE_UNIT


class MountError(ValueError):
    """The flange-to-camera mount is not physically possible."""


@dataclass(frozen=True)
class CameraMount:
    """Where the wrist camera sits on the flange: a translation (mm) and roll/pitch/yaw (deg,
    R = Rz Ry Rx) of the camera's OpenCV frame (z along the optical axis, x right, y down) in the
    flange frame. The default is a common hand-made mount: 10 mm past the flange, the optical
    axis along the flange's z axis."""
    x_mm: float = 0.0
    y_mm: float = 0.0
    z_mm: float = 10.0
    roll_deg: float = 0.0
    pitch_deg: float = 0.0
    yaw_deg: float = 0.0

    FLANGE_RADIUS_MM = 32.0   # the flange disc the camera bolts to

    @classmethod
    def parse(cls, text: str) -> "CameraMount":
        """From "x y z roll pitch yaw" (mm, degrees; commas allowed, missing values default)."""
        parts = str(text).replace(",", " ").split()
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            raise MountError(f"the camera mount must be up to six numbers 'x y z roll pitch yaw' (mm, "
                             f"degrees), not {text!r}") from None
        if len(vals) > 6 or not all(math.isfinite(v) for v in vals):
            raise MountError(f"the camera mount must be up to six finite numbers 'x y z roll pitch yaw' "
                             f"(mm, degrees), not {text!r}")
        return cls(*vals)

    @classmethod
    def from_matrix(cls, T) -> "CameraMount":
        """From a camera (OpenCV axes) to flange 4x4 in metres (the inverse of :attr:`matrix`)."""
        T = np.asarray(T, np.float64)
        rpy = np.degrees(rpy_from_matrix(T[:3, :3]))
        return cls(*(T[:3, 3] / MM), *rpy)

    def __str__(self) -> str:
        return " ".join(f"{v:.15g}" for v in (self.x_mm, self.y_mm, self.z_mm, self.roll_deg, self.pitch_deg,
                                           self.yaw_deg))

    @property
    def matrix(self) -> np.ndarray:
        """Camera (OpenCV axes) to flange, 4x4, metres."""
        T = np.eye(4)
        T[:3, :3] = matrix_from_rpy(*np.radians([self.roll_deg, self.pitch_deg, self.yaw_deg]))
        T[:3, 3] = np.array([self.x_mm, self.y_mm, self.z_mm]) * MM
        return T

    def check(self) -> "CameraMount":
        """MountError if the camera sits inside the flange or looks back into the arm."""
        T = self.matrix
        if self.z_mm <= 0 and math.hypot(self.x_mm, self.y_mm) < self.FLANGE_RADIUS_MM:
            raise MountError(f"the camera mount puts the camera inside the flange (z = {self.z_mm:g} mm, "
                             f"{math.hypot(self.x_mm, self.y_mm):g} mm off the axis): mount it past the "
                             f"flange face, z > 0 mm")
        if T[2, 2] < 0.0:
            raise MountError(f"the camera mount points the camera back into the arm (its optical axis is "
                             f"{math.degrees(math.acos(max(-1.0, T[2, 2]))):.0f} deg from the flange axis); "
                             f"keep it within 90 deg")
        if np.linalg.norm(T[:3, 3]) > 0.3:
            raise MountError(f"the camera mount is {np.linalg.norm(T[:3, 3]) * 1e3:.0f} mm from the flange; "
                             f"a wrist mount is within 300 mm")
        return self


def camera_pose(q, mount: CameraMount = CameraMount()) -> np.ndarray:
    """The camera's OpenCV camera-to-base pose at joints ``q``, (..., 4, 4)."""
    return flange_pose(q) @ mount.matrix


# the D435 colour stream at 640x480 (one unit's factory values; fx and fy averaged: Blender
# renders square pixels)
D435_COLOR = {"width": 640, "height": 480, "f": 611.5, "cx": 314.3, "cy": 237.8}
D435_MIN_DEPTH = 0.2    # m: the D435's stereo depth has holes closer than about this


def d435_intrinsics(width: int) -> tuple[int, int, float, float, float]:
    """(width, height, f, cx, cy) of the D435 colour stream scaled to ``width`` px (4:3)."""
    d = D435_COLOR
    s = int(width) / d["width"]
    return int(width), max(1, int(round(d["height"] * s))), d["f"] * s, d["cx"] * s, d["cy"] * s
