"""The Auto3R view score (no bpy), batched over candidate views.

Per pixel, from the authors' released code (see the paper's eq. for l):

    M = U*D + lam0*U*(1 - d)*D + lam2*d + lam1*U,   summed over the image,

U: predicted render uncertainty, d: predicted depth uncertainty, D: rendered depth normalised
per view (uqnet.normalize_depth); lam0 = 0.5, lam1 = 0.8, lam2 = iteration / 40000. Ablations
(the paper's ablation table): ``no-depth-uq`` drops the depth-uncertainty terms (M = U*D + lam1*U),
``no-depth-blend`` keeps only the colour uncertainty (M = lam1*U), ``depth2`` blends with D^2.
"""
from __future__ import annotations

import torch

VARIANTS = ("full", "no-depth-uq", "no-depth-blend", "depth2")
LAM0, LAM1, LAM2_DIVISOR = 0.5, 0.8, 40000.0


def view_scores(U: torch.Tensor, d: torch.Tensor, D: torch.Tensor, iteration: float, variant: str = "full",
                lam0: float = LAM0, lam1: float = LAM1, lam2: float | None = None) -> torch.Tensor:
    """U, d, D: (B, H, W) maps -> (B,) scores, higher = more informative view."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown Auto3R score variant {variant!r}; choose one of {', '.join(VARIANTS)}")
    if not (U.shape == d.shape == D.shape and U.dim() == 3):
        raise ValueError(f"U, d, D must be (B, H, W) maps of one shape; got {tuple(U.shape)}, "
                         f"{tuple(d.shape)}, {tuple(D.shape)}")
    lam2 = iteration / LAM2_DIVISOR if lam2 is None else lam2
    if variant == "no-depth-blend":
        m = lam1 * U
    elif variant == "no-depth-uq":
        m = U * D + lam1 * U
    else:
        w = D * D if variant == "depth2" else D
        m = U * w + lam0 * U * (1 - d) * w + lam2 * d + lam1 * U
    return m.sum((1, 2))
