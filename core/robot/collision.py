"""The arm's collision model (no bpy): a capsule per link and one for the wrist camera, checked
against the object's box and the table plane. The rig's procedural link geometry is built
from the same capsules, so what is drawn is what is checked.

Everything is in the robot base frame (metres). Self-collision is not modelled: the joint
limits keep the Piper's own links apart over the poses a scan uses.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .piper import CameraMount, DH_A, link_frames

# (name, the link frame it rides on, radius m); endpoints come from link_segments
LINKS = (("base", 0, 0.050), ("shoulder", 1, 0.045), ("upper_arm", 2, 0.038), ("elbow", 3, 0.034),
         ("forearm", 4, 0.032), ("wrist", 5, 0.032), ("camera", 6, 0.018))
CAMERA_HALF_WIDTH = 0.045    # the D435 is 90 x 25 x 25 mm, its long side along the camera's x


def link_segments(q, mount: CameraMount = CameraMount()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Capsules of the arm at joints ``q`` (..., 6): (starts (..., 7, 3), ends (..., 7, 3), radii (7,))."""
    F = link_frames(q)
    o = F[..., :3, 3]                       # frame origins 0..6
    # the elbow offset: frame 4 starts a4 along frame 3's x, then runs d4 along its own z
    elbow = o[..., 3, :] + DH_A[3] * F[..., 3, :3, 0]
    cam = F[..., 6, :, :] @ mount.matrix
    c0 = cam[..., :3, 3] - CAMERA_HALF_WIDTH * cam[..., :3, 0]
    c1 = cam[..., :3, 3] + CAMERA_HALF_WIDTH * cam[..., :3, 0]
    # the shoulder: a short capsule across joint 2's axis (frame 2's z)
    sh = 0.06 * F[..., 2, :3, 2]
    starts = np.stack([o[..., 0, :], o[..., 2, :] - sh, o[..., 2, :], o[..., 3, :], elbow, o[..., 5, :], c0], -2)
    ends = np.stack([o[..., 1, :], o[..., 2, :] + sh, o[..., 3, :], elbow, o[..., 4, :], o[..., 6, :], c1], -2)
    radii = np.array([r for _, _, r in LINKS])
    return starts, ends, radii


@dataclass(frozen=True)
class Obstacles:
    """What the arm must not touch, in the base frame: the object's axis-aligned box (grown by
    ``margin``) and the table plane z = ``table_z`` (the base itself stands on it)."""
    box_min: np.ndarray
    box_max: np.ndarray
    table_z: float = 0.0
    margin: float = 0.01

    def clearance(self, q, mount: CameraMount = CameraMount()) -> np.ndarray:
        """Smallest signed distance (m) from any capsule to the object box or the table at each
        joint vector of ``q`` (..., 6); negative = in collision."""
        s, e, r = link_segments(q, mount)
        t = np.linspace(0.0, 1.0, 9)
        pts = s[..., None, :] + (e - s)[..., None, :] * t[:, None]         # (..., 7, 9, 3)
        step = np.linalg.norm(e - s, axis=-1)[..., None] / (len(t) - 1)   # sampling slack
        lo, hi = np.asarray(self.box_min) - self.margin, np.asarray(self.box_max) + self.margin
        d_out = np.linalg.norm(np.maximum(np.maximum(lo - pts, pts - hi), 0.0), axis=-1)
        d_in = np.minimum(pts - lo, hi - pts).min(-1)
        d_box = np.where(d_out > 0, d_out, -d_in) - r[:, None] - 0.5 * step
        box = d_box.min((-1, -2))
        # the table: every capsule but the base and the shoulder must stay above it
        z = pts[..., 2:, :, 2] - r[2:, None] - self.table_z - self.margin
        table = z.min((-1, -2))
        return np.minimum(box, table)

    def free(self, q, mount: CameraMount = CameraMount()) -> np.ndarray:
        return self.clearance(q, mount) >= 0.0
