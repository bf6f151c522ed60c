"""Which surface a candidate view would see that no captured view has seen well (no bpy).

Per pixel of a candidate's render: the surface point under it (the rendered, alpha-normalised
depth), and the smallest angle, seen from that point, between the candidate's ray and the ray of
a captured view that sees the point too (in its frustum, not behind the surface that view
renders opaque there). The view-level coverage heuristic measures the angle to the nearest captured
camera; this one measures it per surface point with occlusion, so a concavity or the far side of
a frame that every nearby view misses still counts as unseen.

The same projection gives each surface point's colour in the captured images
(:func:`reprojected`), and so a pseudo ground truth for a candidate: :func:`photo_error` is the
render's error against it: an estimate of the true error wherever the scan has evidence (close for
a matte surface whose rendered depth is right).
"""
from __future__ import annotations

import math

import numpy as np
import torch

from ..cameras import Camera

FG = 0.5         # alpha above which a captured view's pixel is an opaque surface (it hides what is behind)
CAND_FG = 0.05   # alpha above which a candidate's pixel has a surface point to test
DEPTH_TOL = 0.1  # a point at most this far (in object radii) behind a view's rendered surface is seen


def _z(depth: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    return depth / alpha.clamp_min(1e-6)


def surface_points(cam: Camera, depth: torch.Tensor, alpha: torch.Tensor, fg: float = CAND_FG):
    """World points (H*W, 3) under each pixel of ``cam`` (float64) and the mask (H*W,) of the
    pixels whose alpha exceeds ``fg``."""
    rays = torch.as_tensor(cam.pixel_rays().reshape(-1, 3))
    z = _z(depth.double(), alpha.double()).reshape(-1, 1)
    R = torch.as_tensor(cam.c2w[:3, :3])
    t = torch.as_tensor(cam.c2w[:3, 3])
    return (rays * z) @ R.T + t, alpha.reshape(-1) > fg


def _seen_rays(cams, depth, alpha, train_cams, train_depth, train_alpha, radius, tol):
    """Per candidate b: (fg mask (H*W,), seen (T, P), angle (T, P), u (T, P), v (T, P)) for its P
    object pixels' surface points in the T captured views (``u``/``v``: pixel coordinates there)."""
    tz = _z(train_depth.double(), train_alpha.double())          # (T, h, w)
    tfg = train_alpha > FG
    T, h, w = tz.shape
    w2c = torch.as_tensor(np.stack([c.w2c for c in train_cams]))  # (T, 4, 4)
    K = torch.as_tensor(np.stack([[c.fx, c.fy, c.cx, c.cy] for c in train_cams]))
    tcen = torch.as_tensor(np.stack([c.center for c in train_cams]))  # (T, 3)
    for b, cam in enumerate(cams):
        X, fg = surface_points(cam, depth[b], alpha[b])
        X = X[fg]                                                    # (P, 3)
        pc = torch.einsum("tij,pj->tpi", w2c[:, :3, :3], X) + w2c[:, None, :3, 3]   # (T, P, 3)
        zc = pc[..., 2]
        u = K[:, None, 0] * pc[..., 0] / zc.clamp_min(1e-9) + K[:, None, 2]
        v = K[:, None, 1] * pc[..., 1] / zc.clamp_min(1e-9) + K[:, None, 3]
        inside = (zc > 1e-6) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        ui = u.clamp(0, w - 1).long()
        vi = v.clamp(0, h - 1).long()
        ti = torch.arange(T)[:, None].expand_as(ui)
        seen = inside & ~(tfg[ti, vi, ui] & (zc > tz[ti, vi, ui] + tol * radius))   # in view, not occluded
        dc = X - torch.as_tensor(cam.center)                        # candidate ray at each point
        dc = dc / dc.norm(dim=1, keepdim=True).clamp_min(1e-12)
        dt = X[None] - tcen[:, None]                                 # (T, P, 3)
        dt = dt / dt.norm(dim=2, keepdim=True).clamp_min(1e-12)
        ang = torch.arccos((dt * dc[None]).sum(2).clamp(-1, 1))
        yield fg, seen, ang, u, v


def observed_angle(cams: list[Camera], depth: torch.Tensor, alpha: torch.Tensor, train_cams: list[Camera],
                   train_depth: torch.Tensor, train_alpha: torch.Tensor, radius: float,
                   tol: float = DEPTH_TOL) -> torch.Tensor:
    """(B, H, W) angle in radians to the nearest captured ray that sees each pixel's surface point
    (pi where none does; NaN on background pixels, alpha at most CAND_FG). ``cams`` match
    ``depth``/``alpha`` (B, H, W), ``train_cams`` match ``train_depth``/``train_alpha`` (T, h, w):
    the renders' own sizes."""
    B, H, W = depth.shape
    out = torch.full((B, H * W), float("nan"), dtype=torch.float64)
    if not train_cams:
        return torch.full((B, H, W), math.pi, dtype=torch.float64).masked_fill(~(alpha > CAND_FG), float("nan"))
    for b, (fg, seen, ang, _, _) in enumerate(_seen_rays(cams, depth, alpha, train_cams, train_depth,
                                                         train_alpha, radius, tol)):
        out[b, fg] = torch.where(seen, ang, torch.full_like(ang, math.pi)).amin(0)
    return out.reshape(B, H, W)


def reprojected(cams: list[Camera], depth: torch.Tensor, alpha: torch.Tensor, train_cams: list[Camera],
                train_depth: torch.Tensor, train_alpha: torch.Tensor, train_rgb: torch.Tensor, radius: float,
                tol: float = DEPTH_TOL, sample_fg: float = 0.0):
    """What the captured images say each candidate pixel's surface point looks like.

    ``train_rgb`` (T, h, w, 3): the captured images at the renders' size. Returns (B, H, W) angle
    as :func:`observed_angle`, (B, H, W, 3) the colour of the point in the nearest captured view
    that sees it (NaN where none does or on background), and (B, H, W) the spread (standard
    deviation, channels averaged) of its colour over every captured view that sees it (NaN below
    two views): where the rendered geometry is wrong, views disagree about the same point. A
    sample next to a captured view's silhouette mixes in its background, so a point seen only at
    the edge of the views reads as disagreeing (the object's rim counts as uncertain) unless
    ``sample_fg`` > 0 keeps only the samples where that view's rendered alpha exceeds it."""
    B, H, W = depth.shape
    ang_o = torch.full((B, H * W), float("nan"), dtype=torch.float64)
    col_o = torch.full((B, H * W, 3), float("nan"), dtype=torch.float64)
    std_o = torch.full((B, H * W), float("nan"), dtype=torch.float64)
    if not train_cams:
        ang_o[(alpha.reshape(B, -1) > CAND_FG)] = math.pi
        return ang_o.reshape(B, H, W), col_o.reshape(B, H, W, 3), std_o.reshape(B, H, W)
    img = torch.cat([train_rgb.double().permute(0, 3, 1, 2), train_alpha.double()[:, None]], 1)  # (T, 4, h, w)
    T, _, h, w = img.shape
    for b, (fg, seen, ang, u, v) in enumerate(_seen_rays(cams, depth, alpha, train_cams, train_depth,
                                                         train_alpha, radius, tol)):
        grid = torch.stack([u / w * 2 - 1, v / h * 2 - 1], -1)[:, :, None]   # (T, P, 1, 2)
        c = torch.nn.functional.grid_sample(img, grid, mode="bilinear", padding_mode="border",
                                            align_corners=False)[..., 0].permute(0, 2, 1)   # (T, P, 4)
        if sample_fg > 0:
            seen = seen & (c[..., 3] > sample_fg)
        c = c[..., :3]
        a = torch.where(seen, ang, torch.full_like(ang, math.pi))
        best = a.argmin(0)                                           # (P,)
        amin = a.gather(0, best[None])[0]
        P = len(best)
        near = c[best, torch.arange(P)]
        ok = amin < math.pi
        ang_o[b, fg] = amin
        col_o[b, fg] = torch.where(ok[:, None], near, torch.full_like(near, float("nan")))
        n = seen.double().sum(0)
        m = (c * seen[..., None]).sum(0) / n.clamp_min(1)[:, None]
        var = (((c - m[None]) ** 2) * seen[..., None]).sum(0) / n.clamp_min(1)[:, None]
        std_o[b, fg] = torch.where(n >= 2, var.mean(1).sqrt(), torch.full_like(n, float("nan")))
    return ang_o.reshape(B, H, W), col_o.reshape(B, H, W, 3), std_o.reshape(B, H, W)


def unseen_fraction(angle: torch.Tensor, alpha: torch.Tensor, sigma_deg: float) -> torch.Tensor:
    """(B,) the alpha-weighted mean of :func:`unseen_weight` over each view's object pixels: how
    much of what it shows no captured view saw from nearby (1 where nothing is rendered opaque
    enough to tell, e.g. barely trained Gaussians: no preference)."""
    a = torch.where(torch.isnan(angle), torch.zeros_like(alpha, dtype=torch.float64), alpha.double())
    n = a.sum((1, 2))
    frac = (unseen_weight(angle, sigma_deg) * a).sum((1, 2)) / n.clamp_min(1e-12)
    return torch.where(n > 1e-6, frac, torch.ones_like(frac))


def unseen_weight(angle: torch.Tensor, sigma_deg: float) -> torch.Tensor:
    """1 - exp(-theta^2 / 2 sigma^2) per pixel (the view-spacing kernel of auto3r's ``spacing``,
    per surface point): 0 where a captured view looked from the same direction, 1 where none
    did; 0 on background pixels."""
    s = math.radians(sigma_deg)
    return torch.nan_to_num(1.0 - torch.exp(-angle ** 2 / (2 * s * s)), nan=0.0)


def photo_error(cams: list[Camera], rgb: torch.Tensor, depth: torch.Tensor, alpha: torch.Tensor,
                train_cams: list[Camera], train_depth: torch.Tensor, train_alpha: torch.Tensor,
                train_rgb: torch.Tensor, radius: float, tol: float = DEPTH_TOL, sample_fg: float = 0.0):
    """Per pixel of each candidate's render ``rgb`` (B, H, W, 3): the error the captured images
    show it has. The pseudo ground truth is the render with every pixel whose surface point a
    captured view sees replaced by that point's colour in the nearest such view (see
    :func:`reprojected`); the error is 1 - SSIM against it (channels averaged). Returns the
    (B, H, W) error map and the (B, H, W) mask of pixels with that evidence: elsewhere the map is
    only what blurring the neighbours gives, and the caller supplies its own guess."""
    from ..training.losses import ssim_map
    _, col, _ = reprojected(cams, depth, alpha, train_cams, train_depth, train_alpha, train_rgb, radius, tol,
                            sample_fg)
    ok = ~torch.isnan(col[..., 0])
    r = rgb.double()
    pseudo = torch.where(ok[..., None], torch.nan_to_num(col), r)
    err = torch.stack([1 - ssim_map(r[b], pseudo[b]).mean(-1) for b in range(len(r))]) if len(r) else r[..., 0]
    return err, ok
