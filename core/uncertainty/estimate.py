"""The scan's own estimate of its held-out quality, from the uncertainty model (no bpy).

No held-out ground truth is needed. The current Gaussians are rendered from *probe* cameras (the
candidate lattice turned about the vertical axis, so no probe coincides with a captured view,
and the same probes whatever the policy chose) and the colour network predicts each probe's
per-pixel error U (1 - SSIM). The training views anchor it to the object: their PSNR against
their own captures is measured, and the network's U on them predicted too. A calibration fitted
on scans of the development objects combines these features linearly:

    PSNR = a + b log10 U_probes + c log2(resolution / 64) + d PSNR_train + e log10 U_train
           + f log2(views / 20) + g PSNR_train log2(views / 20) + h [robot] + i [hemisphere]

(log10 U: the mean over views of each view's mean U; PSNR_train: the mean over up to 8 training
views; views: the training views so far, whose product with PSNR_train lets few views that fit
their own captures too well count for less; [robot], [hemisphere]: 1 on that layout, else 0). ``predicted_psnr_mean`` estimates ``psnr_mean``; ``predicted_ssim_mean`` is 1 - mean U of
the probes (the network's own scale, uncalibrated). The calibration (``estimate_uq_calibration.json``
beside the weights, written by research/calibration.py) belongs to one weights file, named by its
SHA-256; other weights get no PSNR estimate until calibrated. The estimate's network is
``estimate_uq.pt`` (ESTIMATE_WEIGHTS), the one the shipped calibration was fitted with: the
policies' ``auto3r_uq.pt`` has been retrained since (core/weights/MODEL_CARD.md), and a new fit
for it is a ``make bench-calibration`` away.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
import hashlib
import json
import math
import os
from pathlib import Path

import numpy as np
import torch

from ..cameras import Camera
from .network import DEFAULT_WEIGHTS, cached_model
from .renders import render_views

#: the colour network the shipped calibration was fitted with (the policies' may be newer)
ESTIMATE_WEIGHTS = DEFAULT_WEIGHTS.with_name("estimate_uq.pt")

PROBE_TURN = math.pi * (3 - math.sqrt(5)) / 2   # half the golden angle: off every lattice point
U_FLOOR = 1e-4


def calibration_path(weights=None) -> Path:
    w = Path(weights or ESTIMATE_WEIGHTS)
    return w.with_name(w.stem + "_calibration.json")


def weights_sha(weights=None) -> str:
    h = hashlib.sha256()
    with open(weights or ESTIMATE_WEIGHTS, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


FEATURES = ("log10_u", "log2_res", "train_psnr", "train_log10_u", "log2_views", "train_psnr_log2_views",
            "robot", "hemisphere")


def features(est: dict, resolution: int, views: int | None = None, layout: str = "sphere") -> dict:
    """The calibration's inputs from an estimate's ``predicted_*`` / ``train_*`` fields, the
    number of training views (None: unknown, so a calibration that uses it gives no estimate)
    and the layout."""
    lv = math.log2(max(views, 1) / 20) if views is not None else None
    tp = est.get("train_psnr")
    return {"log10_u": est["predicted_log10_u"], "log2_res": math.log2(max(resolution, 1) / 64),
            "train_psnr": tp, "train_log10_u": est.get("train_log10_u"), "log2_views": lv,
            "train_psnr_log2_views": None if lv is None or tp is None else tp * lv,
            "robot": float(layout == "robot"), "hemisphere": float(layout == "hemisphere")}


@dataclass
class Calibration:
    intercept: float
    coef: dict                 # FEATURES name -> weight (absent: 0)
    weights_sha256: str = ""
    fitted_on: str = ""
    # the cases the fit saw: {"layouts": [...], "resolutions": [min, max]} (empty: unknown, none trusted)
    domain: dict = field(default_factory=dict)

    def covers(self, layout: str, resolution: int, views: int | None = None) -> str | None:
        """None where the fit saw scans like this one; else why its estimate is only rough."""
        layouts = self.domain.get("layouts") or []
        lo, hi = (self.domain.get("resolutions") or [0, 0])[:2]
        if layout not in layouts:
            seen = ", ".join(layouts) or "no known"
            return f"the quality estimate is calibrated for the {seen} layout only, not {layout}"
        if not lo <= resolution <= hi:
            return f"the quality estimate is calibrated for {lo}-{hi} px views only, not {resolution} px"
        vlo, vhi = (self.domain.get("views") or [0, 10 ** 9])[:2]
        if views is not None and not vlo <= views <= vhi:
            span = f"{vlo}" if vlo == vhi else f"{vlo}-{vhi}"
            return f"the quality estimate is calibrated for scans of {span} views only, not {views}"
        return None

    def psnr(self, feats: dict) -> float | None:
        """The predicted PSNR from :func:`features` (None where a used feature is missing)."""
        total = self.intercept
        for k, w in self.coef.items():
            if w == 0:
                continue
            if feats.get(k) is None:
                return None
            total += w * float(feats[k])
        return float(total)

    def save(self, path) -> Path:
        from ..fileio import atomic_write_text
        return atomic_write_text(Path(path), json.dumps(asdict(self), indent=1))

    @classmethod
    def load(cls, weights=None) -> "Calibration | None":
        """The calibration of ``weights`` (None: the shipped ones), or None where there is none
        or it was fitted for another file."""
        path = calibration_path(weights)
        if not path.exists():
            return None
        try:
            d = json.loads(path.read_text())
            cal = cls(**{k: d[k] for k in ("intercept", "coef", "weights_sha256", "fitted_on", "domain") if k in d})
            if not set(cal.coef) <= set(FEATURES):
                return None
        except (OSError, ValueError, TypeError, AttributeError):   # unreadable or another format: no estimate
            return None
        if cal.weights_sha256 and cal.weights_sha256 != _sha_cached(os.fspath(weights or ESTIMATE_WEIGHTS)):
            return None
        return cal


_SHA: dict = {}


def _sha_cached(path: str) -> str:
    key = (path, os.path.getmtime(path))
    if key not in _SHA:
        _SHA[key] = weights_sha(path)
    return _SHA[key]


def turned(cam: Camera, center, angle: float) -> Camera:
    """``cam`` turned by ``angle`` (radians) about the vertical (z) axis through ``center``."""
    c, s = math.cos(angle), math.sin(angle)
    R = np.eye(4)
    R[:2, :2] = [[c, -s], [s, c]]
    T = np.eye(4)
    T[:3, 3] = np.asarray(center, np.float64)
    Ti = np.eye(4)
    Ti[:3, 3] = -T[:3, 3]
    from dataclasses import replace
    return replace(cam, c2w=T @ R @ Ti @ cam.c2w)


def probe_cameras(candidates: list[Camera], center, n: int = 32) -> list[Camera]:
    """``n`` probes spread over the candidate lattice (every k-th candidate), each turned off it."""
    if not candidates:
        return []
    idx = np.unique(np.linspace(0, len(candidates) - 1, min(n, len(candidates))).round().astype(int))
    return [turned(candidates[i], center, PROBE_TURN) for i in idx]


class QualityEstimator:
    """Predicted held-out quality of a trainer's current Gaussians (see the module docstring)."""

    def __init__(self, weights=None, resolution: int = 64, probes: int = 32, batch: int = 32):
        self.weights = weights or ESTIMATE_WEIGHTS
        self.resolution, self.n_probes, self.batch = resolution, probes, batch
        cached_model(self.weights)   # bad weights fail here, with the policy's message
        self.calibration = Calibration.load(self.weights)

    def view_u(self, trainer, cams: list[Camera]) -> np.ndarray:
        """Mean predicted U of each camera's render."""
        model = cached_model(self.weights, trainer.device)
        out = []
        for i in range(0, len(cams), self.batch):
            U, _, _ = model.predict(*render_views(trainer, cams[i:i + self.batch], self.resolution), batch=self.batch)
            out.append(U.mean((1, 2)).double().numpy())
        return np.concatenate(out) if out else np.zeros(0)

    def train_features(self, trainer, n: int = 8) -> dict:
        """The training views' measured PSNR and predicted log10 U (up to ``n``, spread evenly)."""
        from ..metrics import psnr
        views = trainer.views
        if not views:
            return {"train_psnr": None, "train_log10_u": None}
        idx = np.unique(np.linspace(0, len(views) - 1, min(n, len(views))).round().astype(int))
        bg = trainer.config.background
        ps = [psnr(trainer.render_image(views[i].camera), views[i].composite(bg)) for i in idx]
        u = self.view_u(trainer, [views[i].camera for i in idx])
        return {"train_psnr": float(np.mean(ps)), "train_log10_u": float(np.log10(np.maximum(u, U_FLOOR)).mean())}

    def estimate(self, trainer, probes: list[Camera], resolution: int, layout: str = "sphere") -> dict:
        """``predicted_psnr_mean`` (None without a calibration), ``predicted_ssim_mean``, and the
        features (the probes' mean log10 U, the training views' PSNR and log10 U), for test views
        of ``resolution`` px on ``layout``."""
        u = self.view_u(trainer, probes)
        if not len(u):
            return {"predicted_psnr_mean": None, "predicted_ssim_mean": None, "predicted_log10_u": None}
        out = {"predicted_log10_u": float(np.log10(np.maximum(u, U_FLOOR)).mean()),
               "predicted_ssim_mean": float(1 - u.mean()), **self.train_features(trainer)}
        cal = self.calibration
        out["predicted_psnr_mean"] = (cal.psnr(features(out, resolution, len(trainer.views), layout))
                                      if cal is not None else None)
        return out
