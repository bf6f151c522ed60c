"""Research variants of the Auto3R policy, registered for the benchmarks only (the product ships
``auto3r``, ``auto3r-paper``, ``coverage``, ``fisherrf`` and ``random``; core/scan/policies/).

:func:`register_all` (bench/common.py calls it) registers, under their historical names:

* the paper's ablations ``auto3r-no-depth-uq``, ``auto3r-no-depth-blend``, ``auto3r-depth2`` and
  its plain argmax ``auto3r-no-spacing``;
* ``auto3r-cover`` (the networks choose among the views that keep the coverage), ``auto3r-spread``
  (the uncertainty summed around each view), ``auto3r-gain`` (the new coverage a view adds,
  weighted by the uncertainty there), ``auto3r-seen`` (the score times the unseen fraction).

Each is :class:`Research` with other defaults: the shipped ``auto3r`` class with every term off
by default, plus the cover set, spread and gain scores below. Every option can be set with
``bench/active.py --auto3r-opt KEY=NUMBER``.
"""
from __future__ import annotations

import os

import numpy as np
import torch

from auto3r.core.scan.policies.auto3r import SPACING_DEG, Auto3R, Auto3RPaper, nonneg, unit_dirs
from auto3r.core.scan.policies.registry import register


class Research(Auto3R):
    """The Auto3R score with every research term; the defaults are the paper's score, spaced."""
    default_spacing_deg = SPACING_DEG
    default_cover_frac = 0.0
    default_spread_deg = 0.0
    default_gain_deg = 0.0
    default_unseen_deg = 0.0
    default_unseen_power = 1.0
    default_photo_power = 0.0
    default_score_power = 1.0
    default_photo_resolution = -1

    def __init__(self, weights: str | None = None, resolution: int = 64, batch: int = 32,
                 iteration_scale: bool = True, spacing_deg: float | None = None, cover_frac: float | None = None,
                 spread_deg: float | None = None, gain_deg: float | None = None, gain_power: float = 1.0,
                 gain_mirror: bool = True, gain_density: bool = False, tta: int = 1,
                 unseen_deg: float | None = None, unseen_power: float | None = None,
                 photo_power: float | None = None, score_power: float | None = None,
                 photo_resolution: int | None = None):
        pick = lambda v, d: d if v is None else v
        super().__init__(weights, resolution, batch, iteration_scale, pick(spacing_deg, self.default_spacing_deg),
                         tta, pick(score_power, self.default_score_power), pick(unseen_deg, self.default_unseen_deg),
                         pick(unseen_power, self.default_unseen_power), pick(photo_power, self.default_photo_power),
                         pick(photo_resolution, self.default_photo_resolution))
        # only candidates at least this fraction of the farthest one's angle from the captured
        # views are scored (see cover_set); 0: all of them
        self.cover_frac = float(pick(cover_frac, self.default_cover_frac))
        if not 0.0 <= self.cover_frac <= 1.0:
            raise ValueError(f"cover_frac must be in [0, 1], got {self.cover_frac}")
        # a view's score is the uncertainty of the candidates around it (see spread); 0: its own
        self.spread_deg = nonneg("spread_deg", pick(spread_deg, self.default_spread_deg))
        # a view's score is the new coverage it adds, weighted by the uncertainty there (see gain)
        self.gain_deg = nonneg("gain_deg", pick(gain_deg, self.default_gain_deg))
        # gain's weights raised to this power: 1 the default, 0 pure kernel coverage (no network run)
        self.gain_power = nonneg("gain_power", gain_power)
        self.gain_mirror = bool(gain_mirror)  # mirror the candidates on a hemisphere (see gain); False: never
        self.gain_density = bool(gain_density)  # weight each candidate by 1 / the pool's local density (see gain)

    def score(self, ctx):
        avail = list(ctx.available)
        cen = [ctx.candidates[j].center for j in avail]
        cap = [ctx.candidates[j].center for j in ctx.captured]
        keep = cover_set(cen, cap, ctx.center, self.cover_frac)
        s = np.zeros(len(avail))
        if self.gain_deg > 0 and self.gain_power == 0:
            s[keep] = 1.0                                           # uniform weights: nothing to render
        else:
            s[keep] = self.terms(ctx, [avail[k] for k in keep])     # only these are rendered
        if self.gain_deg > 0:
            pool = [c.center for c in ctx.candidates] if self.gain_density else None
            return gain(cen, cap, s, ctx.center, self.gain_deg, self.gain_power, None if self.gain_mirror else False,
                        pool)
        if self.spread_deg > 0:
            s = spread(cen, s, ctx.center, self.spread_deg)
        return self.spaced(ctx, s)


def variant(name: str, score_variant: str, doc: str, **defaults) -> type:
    attrs = {"name": name, "variant": score_variant, "__doc__": doc,
             **{f"default_{k}": v for k, v in defaults.items()}}
    return type(f"Research[{name}]", (Research,), attrs)


VARIANTS = [
    variant("auto3r-no-depth-uq", "no-depth-uq", "Ablation: M = U*D + lam1*U (no depth-uncertainty terms), spaced."),
    variant("auto3r-no-depth-blend", "no-depth-blend", "Ablation: M = lam1*U (colour uncertainty only), spaced."),
    variant("auto3r-depth2", "depth2", "Ablation: the blend weighted by D^2 instead of D, spaced."),
    variant("auto3r-no-spacing", "full", "The paper's plain argmax of the full score.", spacing_deg=0.0),
    variant("auto3r-cover", "full", "The full score, spaced, chosen among the candidates at least 0.8 of the "
            "farthest one's angle from the captured views.", cover_frac=0.8),
    variant("auto3r-spread", "full", "The full score summed over each candidate's neighbours (20 deg), spaced.",
            spread_deg=20.0),
    variant("auto3r-gain", "full", "The new coverage a view adds (20 deg kernel), weighted by log(1 + score / "
            "median score) where it adds it; no separate spacing term.", gain_deg=20.0, spacing_deg=0.0),
    variant("auto3r-seen", "full", "The full score times the square root of the unseen fraction (30 deg), spaced.",
            unseen_deg=30.0, unseen_power=0.5),
]


VIDEO_WEIGHTS_ENV = "AUTO3R_VIDEO_WEIGHTS"   # the video net's weights for auto3r-video (default: shipped)


class Auto3RVideo(Auto3RPaper):
    """``auto3r-video``: auto3r-paper whose U maps come from the video uncertainty network
    (research/video_net.py) when the candidates come in sequences (``ctx.sequence`` > 0, path
    mode: each path's frames in travel order), and from the image net otherwise. The depth net,
    the score and the spacing factor are auto3r-paper's, so the two isolate the temporal network.
    ``video_weights`` None: $AUTO3R_VIDEO_WEIGHTS, else core/weights/auto3r_video.pt."""
    name = "auto3r-video"

    def __init__(self, weights: str | None = None, resolution: int = 64, batch: int = 32,
                 iteration_scale: bool = True, spacing_deg: float = SPACING_DEG, tta: int = 1,
                 video_weights: str | None = None):
        from auto3r.research.video_net import cached_video_model
        super().__init__(weights, resolution, batch, iteration_scale, spacing_deg, tta)
        self.video_weights = video_weights or os.environ.get(VIDEO_WEIGHTS_ENV) or None
        cached_video_model(self.video_weights)      # fail early with a clear error if the weights are bad

    def maps(self, ctx, idx, renders: list | None = None):
        seq = int(getattr(ctx, "sequence", 0) or 0)
        if seq <= 0 or len(idx) % seq:
            return super().maps(ctx, idx, renders)
        from auto3r.core.uncertainty.network import cached_model
        from auto3r.research.video_net import cached_video_model
        model = cached_model(self.weights, ctx.trainer.device)
        video = cached_video_model(self.video_weights, ctx.trainer.device)
        step = max(1, self.batch // seq) * seq           # whole sequences per batch
        out = []
        for i in range(0, len(idx), step):
            ctx.check_stop()
            cams = [ctx.candidates[j] for j in idx[i:i + step]]
            r = self.render_candidates(ctx.trainer, cams)
            if renders is not None:
                renders.append((cams, *r))
            _, d, dn = model.predict(*r, batch=self.batch, tta=self.tta)
            rgb = r[0]
            u = video.predict(rgb.reshape(-1, seq, *rgb.shape[1:])).reshape(len(cams), *rgb.shape[1:3])
            out.append((u, d, dn))
        return tuple(torch.cat(m) for m in zip(*out))


def register_all() -> list[str]:
    """Register every variant with the product's policy registry; their names."""
    for cls in VARIANTS + [Auto3RVideo]:
        register(cls.name)(cls)
    return [cls.name for cls in VARIANTS + [Auto3RVideo]]


def cover_set(centers, captured, center, frac: float) -> np.ndarray:
    """Indices of the candidates whose angle to the nearest captured view is at least ``frac``
    times the largest such angle: the uncertainty chooses among the views that keep the scan's
    coverage nearly farthest-point (frac 0: every candidate)."""
    n = len(centers)
    if frac <= 0 or len(captured) == 0 or n == 0:
        return np.arange(n)
    ang = np.arccos(np.clip((unit_dirs(centers, center) @ unit_dirs(captured, center).T).max(1), -1, 1))
    return np.flatnonzero(ang >= frac * ang.max() - 1e-12)


def spread(centers, scores, center, sigma_deg: float) -> np.ndarray:
    """Each candidate's score replaced by the kernel-weighted sum of its neighbours' scores,
    exp((cos theta - 1) / sigma^2) (itself weighted 1): a view also fixes the views around it,
    so the best next view is where the uncertainty is spread widest, not where one view is worst."""
    u = unit_dirs(centers, center)
    w = np.exp((u @ u.T - 1.0) / np.radians(sigma_deg) ** 2)
    return w @ np.asarray(scores, np.float64)


def gain(centers, captured, scores, center, sigma_deg: float, power: float = 1.0,
         mirror: bool | None = None, pool=None) -> np.ndarray:
    """The coverage a view would add, weighted by the uncertainty where it adds it:
    sum_u w_u max(0, k(u, v) - K_u), k(u, v) = exp((cos theta_uv - 1) / sigma^2) and K_u the
    coverage the captured views already give candidate u (its largest k to one of them). The
    candidates sample the sphere evenly, so the sum approximates the held-out views' mean.
    On a hemisphere (every candidate above the centre's horizontal plane; ``mirror`` None detects
    it) a rim view would cover only half a kernel of candidates, yet it is the only kind of view
    that sees the object's underside: the sum also runs over the candidates mirrored below the
    plane (same weights, covered by the real views), so the rim is not under-sampled.
    w = log(1 + s / median(s)): mean PSNR is a log error, so a view where the error is twice as high
    is worth more but not twice as much (s uniform: pure kernel coverage; s linear: the error
    oracle's bias to the worst views). ``power`` p tempers it: w ** p (0: pure kernel coverage).
    ``pool`` (every candidate's centre, captured ones included): each candidate's weight is divided
    by the pool's kernel density around it (normalised to mean 1), so the sum approximates an
    even integral over the directions the pool spans even where the candidates cluster (the arm's
    reachable poses); on an even lattice it changes little."""
    u = unit_dirs(centers, center)
    s = np.clip(np.nan_to_num(np.asarray(scores, np.float64), nan=0.0), 0.0, None)
    med = np.median(s) if len(s) else 0.0
    w = np.log1p(s / med) if med > 0 else (np.ones(len(s)) if s.max(initial=0.0) <= 0 else s / s.max())
    w = np.where(w > 0, w ** power, 0.0) if power != 1.0 else w
    r2 = np.radians(sigma_deg) ** 2
    if pool is not None and len(u):
        p = unit_dirs(pool, center)
        rho = np.exp((u @ p.T - 1.0) / r2).sum(1)
        w = w * (rho.mean() / rho)
    if mirror is None:
        mirror = len(u) > 0 and bool(u[:, 2].min() > -1e-3)
    dom = np.concatenate([u, u * [1.0, 1.0, -1.0]]) if mirror else u   # the candidates summed over
    wd = np.concatenate([w, w]) if mirror else w
    have = np.zeros(len(dom)) if len(captured) == 0 else \
        np.exp(((dom @ unit_dirs(captured, center).T).max(1) - 1.0) / r2)
    k = np.exp((dom @ u.T - 1.0) / r2)               # k[a, v]: how much view v covers candidate a
    return (wd[:, None] * np.clip(k - have[:, None], 0.0, None)).sum(0)
