"""Auto3R (the paper's policy): render every available candidate from the current Gaussians,
predict colour and depth uncertainty with the two networks (core/uncertainty/network.py), score each view
(core/uncertainty/score.py) and take the argmax. Variants are the paper's ablations.

One addition to the paper: the score is multiplied by a view-spacing term (``spacing``), which
damps candidates close to a captured view (like GauSS-MI's (1 - overlap) factor; the paper asks
the model to avoid "redundant views"). The candidates scored early in a short scan come from a
barely trained reconstruction, and the plain argmax keeps picking big-silhouette views next to
each other; ``auto3r-no-spacing`` is the paper's plain argmax, for comparison."""
from __future__ import annotations

import functools
import os

import numpy as np
import torch

from ...uncertainty.estimate import render_views
from ...uncertainty.network import DEFAULT_WEIGHTS, TTA_FLIPS, load_model
from ...uncertainty.score import view_scores
from ...uncertainty.visibility import observed_angle, photo_error, unseen_fraction
from . import register

SPACING_DEG = 20.0


@functools.lru_cache(maxsize=4)
def _model(path: str, mtime: float, device: str):
    return load_model(path, device)


def cached_model(weights=None, device="cpu"):
    path = os.fspath(weights or DEFAULT_WEIGHTS)
    mtime = os.path.getmtime(path) if os.path.exists(path) else 0.0
    return _model(path, mtime, str(device))


def _nonneg(name: str, value) -> float:
    value = float(value)
    if value < 0:
        raise ValueError(f"{name} must be >= 0, got {value}")
    return value


class _Auto3RBase:
    variant = "full"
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
        self.weights = weights            # None: the shipped weights
        self.resolution = resolution      # candidates are rendered at this size (0 = capture size)
        self.batch = batch
        self.iteration_scale = iteration_scale  # lam2 uses the iteration on the paper's 30k scale
        # damp views close to a captured one (see spacing); 0 = the paper's plain argmax
        self.spacing_deg = float(self.default_spacing_deg if spacing_deg is None else spacing_deg)
        # only candidates at least this fraction of the farthest one's angle from the captured
        # views are scored (see cover_set); 0: all of them
        self.cover_frac = float(self.default_cover_frac if cover_frac is None else cover_frac)
        if not 0.0 <= self.cover_frac <= 1.0:
            raise ValueError(f"cover_frac must be in [0, 1], got {self.cover_frac}")
        # a view's score is the uncertainty of the candidates around it (see spread); 0: its own
        self.spread_deg = _nonneg("spread_deg", self.default_spread_deg if spread_deg is None else spread_deg)
        # a view's score is the new coverage it adds, weighted by the uncertainty there (see gain)
        self.gain_deg = _nonneg("gain_deg", self.default_gain_deg if gain_deg is None else gain_deg)
        # gain's weights raised to this power: 1 the default, 0 pure kernel coverage (no network run)
        self.gain_power = _nonneg("gain_power", gain_power)
        self.gain_mirror = bool(gain_mirror)  # mirror the candidates on a hemisphere (see gain); False: never
        self.gain_density = bool(gain_density)  # weight each candidate by 1 / the pool's local density (see gain)
        # the score times the fraction of the view's surface no captured view saw within about this
        # angle (see unseen); 0: off
        self.unseen_deg = _nonneg("unseen_deg", self.default_unseen_deg if unseen_deg is None else unseen_deg)
        # the unseen fraction raised to this power (softer below 1)
        self.unseen_power = _nonneg("unseen_power", self.default_unseen_power if unseen_power is None else unseen_power)
        # the score times the error the captured images show the render has (see photo), to this power; 0: off
        self.photo_power = _nonneg("photo_power", self.default_photo_power if photo_power is None else photo_power)
        # the networks' score raised to this power (below 1: it only tempers the other terms)
        self.score_power = _nonneg("score_power", self.default_score_power if score_power is None else score_power)
        # the photo error is measured at this long side, at most the capture size (0: the capture size;
        # -1: the networks' resolution)
        self.photo_resolution = int(self.default_photo_resolution if photo_resolution is None else photo_resolution)
        if self.photo_resolution < -1:
            raise ValueError(f"photo_resolution must be -1, 0 or a size in pixels, got {self.photo_resolution}")
        self.tta = int(tta)               # test-time flips averaged (network.TTA_FLIPS)
        if self.tta not in TTA_FLIPS:
            raise ValueError(f"tta must be one of {', '.join(map(str, TTA_FLIPS))}, got {tta}")
        cached_model(weights)             # fail early with a clear error if the weights are bad

    def render_candidates(self, tr, cams):
        return render_views(tr, cams, self.resolution)

    def score_iteration(self, ctx) -> float:
        """The iteration lam2 sees: on the paper's 30k scale unless iteration_scale is off."""
        tr = ctx.trainer
        it = float(ctx.iteration)
        if self.iteration_scale:
            it *= tr.config.reference_iterations / max(1, tr.config.iterations)
        return it

    def maps(self, ctx, idx, renders: list | None = None):
        """Render candidates ``idx`` and predict their (U, d, D) maps, each (len(idx), H, W);
        ``renders`` (a list) also receives each batch's (cameras, rgb, depth, alpha)."""
        tr = ctx.trainer
        model = cached_model(self.weights, tr.device)
        out = []
        for i in range(0, len(idx), self.batch):
            ctx.check_stop()
            cams = [ctx.candidates[j] for j in idx[i:i + self.batch]]
            r = self.render_candidates(tr, cams)
            if renders is not None:
                renders.append((cams, *r))
            out.append(model.predict(*r, batch=self.batch, tta=self.tta))
        return tuple(torch.cat(m) for m in zip(*out))

    def raw_scores(self, ctx, idx) -> np.ndarray:
        renders = [] if self.unseen_deg > 0 or self.photo_power > 0 else None
        U, d, D = self.maps(ctx, idx, renders)
        s = view_scores(U, d, D, self.score_iteration(ctx), self.variant).double().numpy()
        if self.score_power != 1.0:
            s = np.maximum(s, 0.0) ** self.score_power
        if self.unseen_deg > 0:
            s = s * np.concatenate([self.unseen(ctx, *r) for r in renders]) ** self.unseen_power
        if self.photo_power > 0 and renders:
            side = self.photo_side(renders[0][0][0])
            photo = [self.photo(ctx, *r) if side == max(r[2].shape[-2:])      # the networks' renders will do
                     else self.photo(ctx, r[0], *render_views(ctx.trainer, r[0], side)) for r in renders]
            s = s * np.concatenate(photo) ** self.photo_power
        return s

    def unseen(self, ctx, cams, rgb, depth, alpha) -> np.ndarray:
        """Per candidate (rendered as ``depth``/``alpha``): the fraction of the object it shows
        that no captured view saw from within about ``unseen_deg`` (visibility.unseen_fraction:
        occlusion-aware, per surface point)."""
        if not ctx.captured:
            return np.ones(len(cams))
        size = max(depth.shape[-2:])
        if "captured_renders" not in ctx.cache:     # the captured views' renders, once per step
            tcams = [ctx.candidates[j] for j in ctx.captured]
            ctx.cache["captured_renders"] = (tcams, *render_views(ctx.trainer, tcams, size)[1:])
        tcams, tdep, talp = ctx.cache["captured_renders"]
        ang = observed_angle([c.scaled_long_side(size) for c in cams], depth, alpha,
                             [c.scaled_long_side(size) for c in tcams], tdep, talp, ctx.radius)
        return unseen_fraction(ang, alpha, self.unseen_deg).numpy()

    def photo_side(self, cam) -> int:
        """The long side the photo error of a candidate like ``cam`` is measured at."""
        full = max(cam.width, cam.height)
        if self.photo_resolution == -1:
            return self.resolution or full
        return min(full, self.photo_resolution) if self.photo_resolution > 0 else full

    def photo(self, ctx, cams, rgb, depth, alpha) -> np.ndarray:
        """Per candidate: the mean error of its render against the captured images reprojected
        into it (visibility.photo_error: 1 - SSIM where a captured view sees the surface point,
        no error elsewhere). Where the Gaussians' geometry or colour is wrong, the views that saw
        the surface disagree with the render; a view of well-reconstructed surface scores 0."""
        if not ctx.captured:
            return np.ones(len(cams))
        size = max(depth.shape[-2:])
        key = ("captured_photo", size)
        if key not in ctx.cache:                    # the captured images and their renders, once per step
            tcams, timg = ctx.trainer.targets_at(size)
            ctx.cache[key] = (tcams, *render_views(ctx.trainer, tcams, 0)[1:], timg)
        tcams, tdep, talp, timg = ctx.cache[key]
        err, _ = photo_error([c.scaled_long_side(size) for c in cams], rgb, depth, alpha, tcams, tdep, talp, timg,
                             ctx.radius)
        return err.mean((1, 2)).clamp_min(1e-6).numpy()

    def spacing_factor(self, ctx) -> np.ndarray:
        """The view-spacing factor of every available candidate (see spacing)."""
        return spacing([ctx.candidates[j].center for j in ctx.available],
                       [ctx.candidates[j].center for j in ctx.captured], ctx.center, self.spacing_deg)

    def score(self, ctx):
        avail = list(ctx.available)
        cen = [ctx.candidates[j].center for j in avail]
        cap = [ctx.candidates[j].center for j in ctx.captured]
        keep = cover_set(cen, cap, ctx.center, self.cover_frac)
        s = np.zeros(len(avail))
        if self.gain_deg > 0 and self.gain_power == 0:
            s[keep] = 1.0                                           # uniform weights: nothing to render
        else:
            s[keep] = self.raw_scores(ctx, [avail[k] for k in keep])   # only these are rendered
        if self.gain_deg > 0:
            pool = [c.center for c in ctx.candidates] if self.gain_density else None
            return gain(cen, cap, s, ctx.center, self.gain_deg, self.gain_power, None if self.gain_mirror else False,
                        pool)
        if self.spread_deg > 0:
            s = spread(cen, s, ctx.center, self.spread_deg)
        return s if self.spacing_deg <= 0 else s * self.spacing_factor(ctx)


def _unit(x, center) -> np.ndarray:
    x = np.asarray(x, np.float64).reshape(-1, 3) - np.asarray(center, np.float64)
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


def cover_set(centers, captured, center, frac: float) -> np.ndarray:
    """Indices of the candidates whose angle to the nearest captured view is at least ``frac``
    times the largest such angle: the uncertainty chooses among the views that keep the scan's
    coverage nearly farthest-point (frac 0: every candidate)."""
    n = len(centers)
    if frac <= 0 or len(captured) == 0 or n == 0:
        return np.arange(n)
    ang = np.arccos(np.clip((_unit(centers, center) @ _unit(captured, center).T).max(1), -1, 1))
    return np.flatnonzero(ang >= frac * ang.max() - 1e-12)


def spread(centers, scores, center, sigma_deg: float) -> np.ndarray:
    """Each candidate's score replaced by the kernel-weighted sum of its neighbours' scores,
    exp((cos theta - 1) / sigma^2) (itself weighted 1): a view also fixes the views around it,
    so the best next view is where the uncertainty is spread widest, not where one view is worst."""
    u = _unit(centers, center)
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
    u = _unit(centers, center)
    s = np.clip(np.nan_to_num(np.asarray(scores, np.float64), nan=0.0), 0.0, None)
    med = np.median(s) if len(s) else 0.0
    w = np.log1p(s / med) if med > 0 else (np.ones(len(s)) if s.max(initial=0.0) <= 0 else s / s.max())
    w = np.where(w > 0, w ** power, 0.0) if power != 1.0 else w
    r2 = np.radians(sigma_deg) ** 2
    if pool is not None and len(u):
        p = _unit(pool, center)
        rho = np.exp((u @ p.T - 1.0) / r2).sum(1)
        w = w * (rho.mean() / rho)
    if mirror is None:
        mirror = len(u) > 0 and bool(u[:, 2].min() > -1e-3)
    dom = np.concatenate([u, u * [1.0, 1.0, -1.0]]) if mirror else u   # the candidates summed over
    wd = np.concatenate([w, w]) if mirror else w
    have = np.zeros(len(dom)) if len(captured) == 0 else \
        np.exp(((dom @ _unit(captured, center).T).max(1) - 1.0) / r2)
    k = np.exp((dom @ u.T - 1.0) / r2)               # k[a, v]: how much view v covers candidate a
    return (wd[:, None] * np.clip(k - have[:, None], 0.0, None)).sum(0)


def spacing(centers, captured, center, sigma_deg: float) -> np.ndarray:
    """1 - exp((cos theta - 1) / sigma^2) (~ 1 - exp(-theta^2 / 2 sigma^2)), theta the angle (seen
    from the object centre) to the nearest captured view: a view next to a captured one adds
    little that is new. sigma 20 deg: 0.54 at 25 deg (about the spacing of 64 candidates), 0.91
    at 45 deg."""
    if len(captured) == 0:
        return np.ones(len(centers))
    cos = (_unit(centers, center) @ _unit(captured, center).T).max(1)
    return 1.0 - np.exp((cos - 1.0) / np.radians(sigma_deg) ** 2)


def _variant(name: str, variant: str, doc: str, **attrs) -> type:
    cls = type(f"Auto3R[{name}]", (_Auto3RBase,), {"variant": variant, "__doc__": doc, **attrs})
    return register(name)(cls)


Auto3RPolicy = _variant("auto3r", "full", "The paper's full score times the view-spacing factor (default).")
Auto3RNoDepthUQ = _variant("auto3r-no-depth-uq", "no-depth-uq", "Ablation: M = U*D + lam1*U (no depth-uncertainty terms).")
Auto3RNoDepthBlend = _variant("auto3r-no-depth-blend", "no-depth-blend", "Ablation: M = lam1*U (colour uncertainty only).")
Auto3RDepth2 = _variant("auto3r-depth2", "depth2", "Ablation: the blend weighted by D^2 instead of D.")
Auto3RNoSpacing = _variant("auto3r-no-spacing", "full", "The paper's plain argmax of the full score (no "
                           "view-spacing term).", default_spacing_deg=0.0)
Auto3RCover = _variant("auto3r-cover", "full", "The full score, spaced, chosen among the candidates at least 0.8 "
                       "of the farthest one's angle from the captured views (cover_frac 0.8).", default_cover_frac=0.8)
Auto3RSpread = _variant("auto3r-spread", "full", "The full score summed over each candidate's neighbours (spread_deg "
                        "20: the uncertainty a view would fix around it), spaced.", default_spread_deg=20.0)
Auto3RGain = _variant("auto3r-gain", "full", "The new coverage a view adds (20 deg kernel), weighted by log(1 + "
                      "score / median score) where it adds it (see gain); no separate spacing term.",
                      default_gain_deg=20.0, default_spacing_deg=0.0)
Auto3RSeen = _variant("auto3r-seen", "full", "The full score times the square root of the fraction of the view's "
                      "surface that no captured view saw from within about 30 deg (unseen_deg 30, unseen_power "
                      "0.5; occlusion-aware, per surface point), spaced.", default_unseen_deg=30.0,
                      default_unseen_power=0.5)
Auto3RPhoto = _variant("auto3r-photo", "full", "auto3r-seen's score, with the networks' part to the power 0.25, times "
                       "the error the captured images show each render has where they saw its surface (photo "
                       "consistency, per surface point, at the capture size up to 128 px; photo_power 1, "
                       "score_power 0.25, photo_resolution 128), spaced.",
                       default_unseen_deg=30.0, default_unseen_power=0.5, default_photo_power=1.0,
                       default_score_power=0.25, default_photo_resolution=128)
