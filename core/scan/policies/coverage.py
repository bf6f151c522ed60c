"""Coverage heuristic: the candidate farthest in angle from every captured view."""
from __future__ import annotations

import numpy as np

from .registry import register


def _dirs(cams, center):
    d = np.stack([c.center for c in cams]) - center
    return d / np.linalg.norm(d, axis=1, keepdims=True)


@register("coverage")
class CoveragePolicy:
    def __init__(self):
        pass

    def score(self, ctx):
        cand = _dirs([ctx.candidates[i] for i in ctx.available], ctx.center)
        if not len(ctx.captured):
            return np.zeros(len(cand))  # nothing captured yet: every direction is equally new
        got = _dirs([ctx.candidates[i] for i in ctx.captured], ctx.center)
        cos = np.clip(cand @ got.T, -1, 1)
        return np.arccos(cos).min(1)  # angle to the nearest captured view
