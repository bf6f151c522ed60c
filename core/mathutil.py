"""Small numeric helpers shared across core and the add-on, each defined once (no bpy)."""
from __future__ import annotations

import math

import numpy as np

SH_C0 = 0.28209479177387814
"""Degree-0 spherical-harmonic constant: colour = 0.5 + SH_C0 * sh_dc."""


def sigmoid(x) -> np.ndarray:
    """1 / (1 + exp(-x)), computed in float64, returned as float32."""
    return (1.0 / (1.0 + np.exp(-np.asarray(x, np.float64)))).astype(np.float32)


def logit(p):
    """log(p / (1 - p)): a float for a float, else float32 (computed in float64)."""
    if np.isscalar(p):
        return math.log(p / (1 - p))
    p = np.asarray(p, np.float64)
    return np.log(p / (1.0 - p)).astype(np.float32)


def srgb_to_linear(c: float) -> float:
    """One sRGB-encoded channel value in [0, 1] to linear light."""
    return c / 12.92 if c <= 0.04045 else ((c + 0.055) / 1.055) ** 2.4
