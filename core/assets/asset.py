"""The Gaussian asset (no bpy): :class:`GaussianAsset`, the in-memory form every format module
reads into and writes from (:mod:`.formats` picks the file format; :mod:`.ply`, :mod:`.spz`,
:mod:`.playcanvas` and :mod:`.sog` hold them).

A :class:`GaussianAsset` holds the raw (activation-free) parameters exactly as the INRIA 3DGS
PLY stores them: log scales, opacity logits, unnormalised (w, x, y, z) quaternions and
spherical-harmonic colour coefficients.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..mathutil import SH_C0, sigmoid


SH_REST_COUNT = {0: 0, 1: 3, 2: 8, 3: 15}
"""SH degree -> number K of non-DC coefficients per colour channel."""
SH_DEGREE_OF_K = {k: d for d, k in SH_REST_COUNT.items()}
"""K -> SH degree (the inverse of :data:`SH_REST_COUNT`)."""


def sh_dc_from_rgb(rgb) -> np.ndarray:
    """Colour in [0, 1] -> degree-0 SH coefficient (inverse of :attr:`GaussianAsset.rgb`)."""
    return ((np.asarray(rgb, dtype=np.float32) - 0.5) / SH_C0).astype(np.float32)


@dataclass
class GaussianAsset:
    """N Gaussians, stored as float32 arrays in the 3DGS PLY's raw parameterisation."""

    means: np.ndarray          # (N, 3) world positions
    scales_log: np.ndarray     # (N, 3) log standard deviations along the local axes
    quats: np.ndarray          # (N, 4) rotation (w, x, y, z), not necessarily normalised
    opacity_logit: np.ndarray  # (N,)  opacity before the sigmoid
    sh_dc: np.ndarray          # (N, 3) degree-0 SH coefficient per colour channel
    sh_rest: np.ndarray | None = None  # (N, K, 3), K in {0, 3, 8, 15}; None means K = 0

    def __post_init__(self):
        def f32(name, value):
            arr = np.ascontiguousarray(value, dtype=np.float32)
            setattr(self, name, arr)
            return arr

        means = f32("means", self.means)
        if means.ndim != 2 or means.shape[1] != 3:
            raise ValueError(f"GaussianAsset: means must have shape (N, 3), got {means.shape}")
        n = means.shape[0]
        if self.sh_rest is None:
            self.sh_rest = np.zeros((n, 0, 3), np.float32)
        for name, shape in (("scales_log", (n, 3)), ("quats", (n, 4)), ("opacity_logit", (n,)),
                            ("sh_dc", (n, 3))):
            arr = f32(name, getattr(self, name))
            if arr.shape != shape:
                raise ValueError(f"GaussianAsset: {name} must have shape {shape} for N={n} "
                                 f"Gaussians, got {arr.shape}")
        rest = f32("sh_rest", self.sh_rest)
        if rest.ndim != 3 or rest.shape[0] != n or rest.shape[2] != 3 or rest.shape[1] not in SH_DEGREE_OF_K:
            raise ValueError(f"GaussianAsset: sh_rest must have shape (N={n}, K, 3) with K in "
                             f"{{0, 3, 8, 15}} (SH degree 0..3), got {rest.shape}")

    def __len__(self) -> int:
        return self.means.shape[0]

    @property
    def sh_degree(self) -> int:
        """Spherical-harmonic degree 0..3."""
        return SH_DEGREE_OF_K[self.sh_rest.shape[1]]

    @property
    def rgb(self) -> np.ndarray:
        """(N, 3) view-independent colour in [0, 1]: 0.5 + SH_C0 * sh_dc, clipped."""
        return np.clip(0.5 + SH_C0 * self.sh_dc, 0.0, 1.0).astype(np.float32)

    @property
    def opacity(self) -> np.ndarray:
        """(N,) opacity in (0, 1): sigmoid(opacity_logit)."""
        return sigmoid(self.opacity_logit)

    @property
    def scales(self) -> np.ndarray:
        """(N, 3) standard deviations: exp(scales_log)."""
        return np.exp(self.scales_log).astype(np.float32)

    @property
    def quats_normalized(self) -> np.ndarray:
        """(N, 4) unit quaternions (w, x, y, z); a zero quaternion becomes the identity."""
        norm = np.linalg.norm(self.quats.astype(np.float64), axis=1, keepdims=True)
        q = np.where(norm > 0, self.quats / np.where(norm > 0, norm, 1.0), [1.0, 0.0, 0.0, 0.0])
        return q.astype(np.float32)


def finite_part(asset: GaussianAsset) -> tuple[GaussianAsset, int]:
    """(the Gaussians whose every value is finite, how many were dropped)."""
    ok = (np.isfinite(asset.means).all(1) & np.isfinite(asset.scales_log).all(1) & np.isfinite(asset.quats).all(1)
          & np.isfinite(asset.opacity_logit) & np.isfinite(asset.sh_dc).all(1)
          & np.isfinite(asset.sh_rest).all(axis=(1, 2)))
    dropped = int(len(asset) - ok.sum())
    if not dropped:
        return asset, 0
    return GaussianAsset(asset.means[ok], asset.scales_log[ok], asset.quats[ok], asset.opacity_logit[ok],
                         asset.sh_dc[ok], asset.sh_rest[ok]), dropped


def read_bytes(path: Path) -> bytes:
    """The file's bytes; ``ValueError`` with one readable line when it is missing or unreadable."""
    if not path.exists():
        raise ValueError(f"{path}: file not found")
    if not path.is_file():
        raise ValueError(f"{path}: not a file")
    try:
        return path.read_bytes()
    except OSError as e:
        raise ValueError(f"{path}: cannot read ({e.strerror or e})") from None
