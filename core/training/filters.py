"""Mip-Splatting's 3D smoothing filter (Yu et al., CVPR 2024): the training half of the
anti-aliasing; the 2D mip filter is the rasterizer's (``render(antialias=True)``).

A Gaussian seen by the training cameras at most at the sampling rate nu = max_k f_k / z_k (focal
length in px over depth, over the cameras where its centre projects inside the image with a margin)
cannot be constrained finer than that, so it renders as Sigma + (FILTER_3D_VAR / nu^2) I. With
Sigma = R diag(s^2) R^T that is R diag(s^2 + v) R^T: effective scales sqrt(s^2 + v), and the
opacity times sqrt(det Sigma / det(Sigma + v I)) = prod_i s_i / sqrt(s_i^2 + v). ``bake`` writes
these into an asset, so every viewer (Cycles, EEVEE, web) shows what training saw. No bpy.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from ..assets.asset import GaussianAsset
from ..mathutil import logit

FILTER_3D_VAR = 0.2     # Mip-Splatting: variance in units of the finest pixel footprint squared
SCREEN_MARGIN = 0.15    # a camera counts if the centre projects within 15% of the image beyond its borders


@torch.no_grad()
def sampling_rate(means: torch.Tensor, cameras) -> torch.Tensor:
    """(N,) float64: max over ``cameras`` of f / z (px per scene unit) of each mean in front of the
    camera that projects inside its image (with SCREEN_MARGIN); the Gaussians none sees get the
    lowest rate of those seen (Mip-Splatting), all 0 if none is seen."""
    p = means.detach().double()
    nu = torch.zeros(p.shape[0], dtype=torch.float64, device=p.device)
    for cam in cameras:
        w2c = torch.as_tensor(cam.w2c, dtype=torch.float64, device=p.device)
        pc = p @ w2c[:3, :3].T + w2c[:3, 3]
        z = pc[:, 2].clamp_min(cam.near)
        x = cam.fx * pc[:, 0] / z + cam.cx
        y = cam.fy * pc[:, 1] / z + cam.cy
        mx, my = SCREEN_MARGIN * cam.width, SCREEN_MARGIN * cam.height
        ok = ((pc[:, 2] > cam.near) & (x >= -mx) & (x <= cam.width + mx) & (y >= -my) & (y <= cam.height + my))
        nu = torch.where(ok, torch.maximum(nu, max(cam.fx, cam.fy) / z), nu)
    seen = nu > 0
    if seen.any():
        nu[~seen] = nu[seen].min()
    return nu


def variance(nu: torch.Tensor) -> torch.Tensor:
    """The filter's isotropic variance FILTER_3D_VAR / nu^2 (0 where nu is 0), float32."""
    return torch.where(nu > 0, FILTER_3D_VAR / nu.clamp_min(1e-30) ** 2, torch.zeros_like(nu)).float()


def apply(scales: torch.Tensor, opacities: torch.Tensor, var: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Effective (scales (N,3), opacities (N,)) of Sigma + var I; differentiable in both."""
    eff = torch.sqrt(scales * scales + var[:, None])
    return eff, opacities * torch.prod(scales / eff, dim=1)


def bake(asset: GaussianAsset, var: np.ndarray) -> GaussianAsset:
    """``asset`` (in the frame ``var`` was computed in) with the filter in its scales and opacities."""
    ls = asset.scales_log.astype(np.float64)
    eff = 0.5 * np.log(np.exp(2 * ls) + np.asarray(var, np.float64)[:, None])
    op = np.exp((ls - eff).sum(1)) / (1 + np.exp(-asset.opacity_logit.astype(np.float64)))
    return replace(asset, scales_log=eff, opacity_logit=logit(np.clip(op, 1e-30, 1 - 1e-12)))


class Filter3D:
    """The per-Gaussian filter variances, recomputed (no grad) from the means of the moment when
    the Gaussians were replaced (densification, pruning, a restore: new tensors) or a view added;
    between those the filter stays fixed, as in Mip-Splatting."""

    def __init__(self):
        self.var: torch.Tensor | None = None
        self._means: torch.Tensor | None = None   # the means tensor ``var`` belongs to

    def invalidate(self):
        self._means = None

    def _fresh(self, means: torch.Tensor) -> bool:
        return self._means is means and self.var.shape[0] == means.shape[0]

    def variances(self, means: torch.Tensor, cameras) -> torch.Tensor:
        if not self._fresh(means):
            self.var = variance(sampling_rate(means, cameras)).to(means.device)
            self._means = means
        return self.var

    def state(self, means: torch.Tensor) -> torch.Tensor | None:
        """For a checkpoint: the variances, or None when they are due for a recomputation."""
        return self.var.detach().cpu().clone() if self._fresh(means) else None

    def load(self, var: torch.Tensor | None, means: torch.Tensor):
        """Restore :meth:`state` (None, or an older checkpoint without it: recomputed when next used)."""
        self.invalidate()
        if var is not None and var.shape[0] == means.shape[0]:
            self.var, self._means = var.to(means.device), means
