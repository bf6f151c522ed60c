"""Camera pose refinement during training (no bpy; experimental, ``--pose-refine on``).

A live capture is posed from the joints the arm reports and a calibrated mount: right to a few
millimetres, which at 640x480 is several pixels. ``PoseRefiner`` learns a small correction of
each training view's camera (a translation and a rotation in the camera's own frame), and one
shared by every view (the mount's error), with the Gaussians, from the gradients training
computes anyway: moving the camera by ``t`` renders what moving every Gaussian by ``-t``
renders, so dL/dt = -sum(dL/dmean); turning it by ``w`` about its centre renders what turning
the Gaussians by ``-w`` about it renders, so dL/dw = sum(dL/dmean x (mean - centre)) plus the
quaternions' part (:func:`orientation_gradient`); the view-dependent colour's part is left out
(the SH are not turned). Each correction has its own Adam state; the rates decay to a tenth by
the end of training. Nothing in the images fixes where the whole scene sits, how it is turned,
nor its scale, so after each step the corrections are re-centred (:meth:`PoseRefiner._recentre`).

Measured on the digital twin (docs/results.md): it recovers part of what a mis-measured mount
costs, but it also moves exact poses by about 2 mm / 0.3 degrees, so it is off by default;
``auto3r calibrate`` is the fix for the mount.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
import math

import numpy as np
import torch

from ..cameras import Camera

SHARED = -1     # the shared correction's key in the Adam state


def _so3(w: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation matrix of the rotation vector ``w``."""
    th = float(np.linalg.norm(w))
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * K @ K


def orientation_gradient(q: torch.Tensor, gq: torch.Tensor) -> torch.Tensor:
    """dL/dw (3,) of turning every Gaussian's orientation by -w (q' = (1, -w/2) * q): from the
    quaternions (N, 4, w x y z) and their gradient. d q'/d w_k = -1/2 (0, e_k) * q, and
    (0, v) * (s, u) = (-v.u, s v + v x u), so dL/dw = -1/2 sum(-g_s u + s g_u + u x g_u)."""
    s, u = q[:, :1], q[:, 1:]
    g_s, g_u = gq[:, :1], gq[:, 1:]
    return -0.5 * (-g_s * u + s * g_u + torch.linalg.cross(u, g_u)).sum(0)


def correction_matrix(delta: np.ndarray) -> np.ndarray:
    """(6,) [translation, rotation vector] in the camera frame -> 4x4 right factor of c2w."""
    T = np.eye(4)
    T[:3, :3] = _so3(np.asarray(delta[3:], np.float64))
    T[:3, 3] = delta[:3]
    return T


@dataclass
class PoseConfig:
    start: float = 0.02         # fraction of the iterations before the poses move: before the Gaussians
                                # settle around wrong poses (on the twin's suzanne 2 % recovered more
                                # than 10 %: bench/twin.py --pose-opt start=0.1, docs/history.md)
    lr_translation: float = 3e-3  # trainer units (the object's radius is 1) per update
    lr_rotation: float = 3e-3   # rad per update
    final_factor: float = 0.1   # the rates decay exponentially to this fraction at the end
    shared: bool = True         # also one correction shared by every view: the camera mount's error
    own_factor: float = 1.0     # each view's own correction's rate, x the shared one's
    beta1: float = 0.9          # Adam's momentum: higher averages the gradient's noise out longer


class PoseRefiner:
    def __init__(self, config: PoseConfig, iterations: int):
        self.config, self.iterations = config, int(iterations)
        self.delta: dict[int, np.ndarray] = {}
        self._m: dict[int, np.ndarray] = {}
        self._v: dict[int, np.ndarray] = {}
        self._n: dict[int, int] = {}
        self._R: dict[int, np.ndarray] = {}   # each view's camera rotation (world from camera)
        self.shared = np.zeros(6)             # the correction every view shares (the mount's)

    def camera(self, i: int, cam: Camera) -> Camera:
        d = self.delta.get(i)
        if d is None and not self.config.shared:
            return cam
        return replace(cam, c2w=cam.c2w @ correction_matrix(self.total(i)))

    def total(self, i: int) -> np.ndarray:
        """View ``i``'s whole correction: the shared part (the mount's) and its own."""
        return self.shared + self.delta.get(i, np.zeros(6))

    def active(self, step: int) -> bool:
        return step >= int(self.config.start * self.iterations)

    def update(self, i: int, cam: Camera, means: torch.Tensor, grad: torch.Tensor | None, step: int,
               quats: torch.Tensor | None = None, quats_grad: torch.Tensor | None = None) -> None:
        """One Adam step of view ``i``'s correction (and the shared one) from the means' and the
        quaternions' gradients of its loss (``cam``: the corrected camera that rendered it)."""
        if grad is None or not self.active(step):
            return
        c = torch.as_tensor(cam.center, dtype=means.dtype, device=means.device)
        g = grad.detach()
        t_w = -g.sum(0)
        w_w = torch.linalg.cross(g, means.detach() - c).sum(0)
        if quats is not None and quats_grad is not None:
            w_w = w_w + orientation_gradient(quats.detach(), quats_grad.detach())
        R = cam.c2w[:3, :3]
        gr = np.concatenate([R.T @ t_w.double().cpu().numpy(), R.T @ w_w.double().cpu().numpy()])
        if not np.all(np.isfinite(gr)):
            return
        lr = self._rates(step)
        self.delta[i] = self.delta.get(i, np.zeros(6)) - self._adam(i, gr, lr * self.config.own_factor)
        if self.config.shared:
            self.shared = self.shared - self._adam(SHARED, gr, lr)
        self._R[i] = R
        self._recentre()

    def _adam(self, key: int, gr: np.ndarray, lr: np.ndarray) -> np.ndarray:
        b1 = self.config.beta1
        m = self._m.get(key, np.zeros(6)) * b1 + (1 - b1) * gr
        v = self._v.get(key, np.zeros(6)) * 0.999 + 0.001 * gr * gr
        n = self._n.get(key, 0) + 1
        self._m[key], self._v[key], self._n[key] = m, v, n
        return lr * (m / (1 - b1 ** n)) / (np.sqrt(v / (1 - 0.999 ** n)) + 1e-12)

    def _recentre(self) -> None:
        """The views' own corrections hold what differs between views: their mean in the camera
        frame moves into the shared one (the mount's error), then their mean world-frame
        translation and rotation and their mean move along the cameras' axes (the scene's place,
        turn and scale, which nothing in the images fixes) are removed; the shared part's move
        along the axis is the scale too."""
        if len(self.delta) < 3:
            return
        keys = list(self.delta)
        d = np.stack([self.delta[k] for k in keys])
        if self.config.shared:
            self.shared = self.shared + d.mean(0)
            d = d - d.mean(0)
            self.shared[2] = 0.0
        R = np.stack([self._R[k] for k in keys])
        mt = np.einsum("nij,nj->i", R, d[:, :3]) / len(keys)
        mr = np.einsum("nij,nj->i", R, d[:, 3:]) / len(keys)
        mz = d[:, 2].mean()
        for k, Rk, dk in zip(keys, R, d):
            self.delta[k] = dk - np.concatenate([Rk.T @ mt + [0.0, 0.0, mz], Rk.T @ mr])

    def _rates(self, step: int) -> np.ndarray:
        c = self.config
        s0 = int(c.start * self.iterations)
        t = min(1.0, max(0.0, (step - s0) / max(1, self.iterations - s0)))
        f = c.final_factor ** t
        return np.array([c.lr_translation] * 3 + [c.lr_rotation] * 3) * f

    def summary(self, mm_per_unit: float = 1.0) -> dict:
        """The corrections learned: each view's whole correction (mean and largest translation, mm
        with ``mm_per_unit`` millimetres per trainer unit, and rotation, degrees) and the shared one."""
        if not self.delta:
            return {"views": 0}
        d = np.stack([self.total(k) for k in self.delta])
        t = np.linalg.norm(d[:, :3], axis=1) * mm_per_unit
        r = np.degrees(np.linalg.norm(d[:, 3:], axis=1))
        return {"views": len(d), "translation_mean_mm": float(t.mean()), "translation_max_mm": float(t.max()),
                "rotation_mean_deg": float(r.mean()), "rotation_max_deg": float(r.max()),
                "shared_translation_mm": float(np.linalg.norm(self.shared[:3]) * mm_per_unit),
                "shared_rotation_deg": float(np.degrees(np.linalg.norm(self.shared[3:])))}

    def state(self) -> dict:
        return {k: {int(i): a.tolist() for i, a in getattr(self, k).items()}
                for k in ("delta", "_m", "_v", "_R")} | {"_n": dict(self._n), "shared": self.shared.tolist()}

    def load(self, st: dict | None) -> None:
        st = st or {}
        for k in ("delta", "_m", "_v", "_R"):
            setattr(self, k, {int(i): np.asarray(a, np.float64) for i, a in st.get(k, {}).items()})
        self._n = {int(i): int(n) for i, n in st.get("_n", {}).items()}
        self.shared = np.asarray(st.get("shared", np.zeros(6)), np.float64)
