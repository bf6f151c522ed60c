"""The two Auto3R policies. Both render every available candidate from the current Gaussians,
predict colour and depth uncertainty with the two networks (core/uncertainty/network.py) and
score each view with the paper's formula (core/uncertainty/score.py):

* ``auto3r-paper`` (:class:`Auto3RPaper`): the paper's score times a view-spacing factor.
* ``auto3r`` (:class:`Auto3R`, the default): the networks' score, tempered (to the power 0.25),
  times how much of the view no captured view saw (per surface point, occlusion-aware), times
  how much the captured images disagree with the render where they did see it (photo
  consistency), times the same spacing factor.

The spacing factor is the one addition to the paper in both: it damps candidates close to a
captured view (like GauSS-MI's (1 - overlap) factor; the paper asks the model to avoid
"redundant views"). Early in a short scan the candidates come from a barely trained
reconstruction and the plain argmax keeps picking big-silhouette views next to each other.
The research variants (ablations, coverage-set, spread and gain scores) and the oracles live in
bench/research_policies.py.
"""
from __future__ import annotations

import numpy as np
import torch

from ...uncertainty.network import TTA_FLIPS, cached_model
from ...uncertainty.renders import render_views
from ...uncertainty.score import view_scores
from ...uncertainty.visibility import observed_angle, photo_error, unseen_fraction
from .registry import register

SPACING_DEG = 20.0


def nonneg(name: str, value) -> float:
    value = float(value)
    if value < 0:
        raise ValueError(f"{name} must be >= 0, got {value}")
    return value


class NetworkScore:
    """What both Auto3R policies share: the candidates rendered (``resolution`` px long side; 0:
    the capture size), the networks' (U, d, D) maps in batches of ``batch`` (``tta`` flips
    averaged), the paper's per-view score, and the view-spacing factor (``spacing_deg``; 0: off).
    ``weights`` None: the shipped weights; bad weights fail at construction."""
    variant = "full"            # core.uncertainty.score.VARIANTS (the benchmarks' ablations change it)
    name = ""

    def __init__(self, weights: str | None = None, resolution: int = 64, batch: int = 32,
                 iteration_scale: bool = True, spacing_deg: float = SPACING_DEG, tta: int = 1):
        self.weights = weights
        self.resolution = resolution
        self.batch = batch
        self.iteration_scale = iteration_scale  # lam2 uses the iteration on the paper's 30k scale
        self.spacing_deg = nonneg("spacing_deg", spacing_deg)
        self.tta = int(tta)
        if self.tta not in TTA_FLIPS:
            raise ValueError(f"tta must be one of {', '.join(map(str, TTA_FLIPS))}, got {tta}")
        cached_model(weights)             # fail early with a clear error if the weights are bad

    def render_candidates(self, tr, cams):
        return render_views(tr, cams, self.resolution)

    def score_iteration(self, ctx) -> float:
        """The iteration lam2 sees: on the paper's 30k scale unless iteration_scale is off."""
        it = float(ctx.iteration)
        if self.iteration_scale:
            it *= ctx.trainer.config.reference_iterations / max(1, ctx.trainer.config.iterations)
        return it

    def maps(self, ctx, idx, renders: list | None = None):
        """Render candidates ``idx`` and predict their (U, d, D) maps, each (len(idx), H, W);
        ``renders`` (a list) also receives each batch's (cameras, rgb, depth, alpha)."""
        model = cached_model(self.weights, ctx.trainer.device)
        out = []
        for i in range(0, len(idx), self.batch):
            ctx.check_stop()
            cams = [ctx.candidates[j] for j in idx[i:i + self.batch]]
            r = self.render_candidates(ctx.trainer, cams)
            if renders is not None:
                renders.append((cams, *r))
            out.append(model.predict(*r, batch=self.batch, tta=self.tta))
        return tuple(torch.cat(m) for m in zip(*out))

    def network_scores(self, ctx, idx, renders: list | None = None) -> np.ndarray:
        """The paper's score of candidates ``idx`` (float64)."""
        U, d, D = self.maps(ctx, idx, renders)
        return view_scores(U, d, D, self.score_iteration(ctx), self.variant).double().numpy()

    def spacing_factor(self, ctx) -> np.ndarray:
        """The view-spacing factor of every available candidate (see spacing)."""
        return spacing([ctx.candidates[j].center for j in ctx.available],
                       [ctx.candidates[j].center for j in ctx.captured], ctx.center, self.spacing_deg)

    def spaced(self, ctx, s: np.ndarray) -> np.ndarray:
        return s if self.spacing_deg <= 0 else s * self.spacing_factor(ctx)


@register("auto3r-paper")
class Auto3RPaper(NetworkScore):
    """The paper's score of each candidate, times the view-spacing factor (``spacing_deg=0``:
    the paper's plain argmax)."""

    def score(self, ctx):
        return self.spaced(ctx, self.network_scores(ctx, list(ctx.available)))


@register("auto3r")
class Auto3R(NetworkScore):
    """The default: score^score_power x unseen^unseen_power x photo^photo_power x spacing.

    * unseen: the fraction of the view's surface no captured view saw from within about
      ``unseen_deg`` (visibility.unseen_fraction; 0: the term is off).
    * photo: 1 - SSIM of the render against the captured images reprojected into the view,
      where they saw its surface (visibility.photo_error), measured at ``photo_resolution`` long
      side at most the capture size (0: the capture size; -1: the networks' resolution).
      ``photo_power`` 0: off.
    The defaults were chosen on the development objects (docs/results.md)."""

    def __init__(self, weights: str | None = None, resolution: int = 64, batch: int = 32,
                 iteration_scale: bool = True, spacing_deg: float = SPACING_DEG, tta: int = 1,
                 score_power: float = 0.25, unseen_deg: float = 30.0, unseen_power: float = 0.5,
                 photo_power: float = 1.0, photo_resolution: int = 128):
        super().__init__(weights, resolution, batch, iteration_scale, spacing_deg, tta)
        self.score_power = nonneg("score_power", score_power)
        self.unseen_deg = nonneg("unseen_deg", unseen_deg)
        self.unseen_power = nonneg("unseen_power", unseen_power)
        self.photo_power = nonneg("photo_power", photo_power)
        self.photo_resolution = int(photo_resolution)
        if self.photo_resolution < -1:
            raise ValueError(f"photo_resolution must be -1, 0 or a size in pixels, got {self.photo_resolution}")

    def terms(self, ctx, idx) -> np.ndarray:
        """The product of the terms for candidates ``idx``, before spacing."""
        renders = [] if self.unseen_deg > 0 or self.photo_power > 0 else None
        s = self.network_scores(ctx, idx, renders)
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

    def score(self, ctx):
        return self.spaced(ctx, self.terms(ctx, list(ctx.available)))

    def unseen(self, ctx, cams, rgb, depth, alpha) -> np.ndarray:
        """Per candidate (rendered as ``depth``/``alpha``): the fraction of the object it shows
        that no captured view saw from within about ``unseen_deg`` (occlusion-aware, per
        surface point)."""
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
        into it (1 - SSIM where a captured view sees the surface point, no error elsewhere).
        Where the Gaussians' geometry or colour is wrong, the views that saw the surface
        disagree with the render; a view of well-reconstructed surface scores about 0."""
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


def unit_dirs(x, center) -> np.ndarray:
    """Unit vectors from ``center`` to each row of ``x``."""
    x = np.asarray(x, np.float64).reshape(-1, 3) - np.asarray(center, np.float64)
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


def spacing(centers, captured, center, sigma_deg: float) -> np.ndarray:
    """1 - exp((cos theta - 1) / sigma^2) (~ 1 - exp(-theta^2 / 2 sigma^2)), theta the angle (seen
    from the object centre) to the nearest captured view: a view next to a captured one adds
    little that is new. sigma 20 deg: 0.54 at 25 deg (about the spacing of 64 candidates), 0.91
    at 45 deg."""
    if len(captured) == 0:
        return np.ones(len(centers))
    cos = (unit_dirs(centers, center) @ unit_dirs(captured, center).T).max(1)
    return 1.0 - np.exp((cos - 1.0) / np.radians(sigma_deg) ** 2)
