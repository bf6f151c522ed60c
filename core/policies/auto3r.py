"""Auto3R (the paper's policy): render every available candidate from the current Gaussians,
predict colour and depth uncertainty with the two networks (core/uqnet.py), score each view
(core/uqscore.py) and take the argmax. Variants are the paper's ablations."""
from __future__ import annotations

import functools
import os

import numpy as np
import torch

from ..uqnet import DEFAULT_WEIGHTS, load_model
from ..uqscore import view_scores
from . import register


@functools.lru_cache(maxsize=4)
def _model(path: str, mtime: float, device: str):
    return load_model(path, device)


def cached_model(weights=None, device="cpu"):
    path = os.fspath(weights or DEFAULT_WEIGHTS)
    mtime = os.path.getmtime(path) if os.path.exists(path) else 0.0
    return _model(path, mtime, str(device))


class _Auto3RBase:
    variant = "full"

    def __init__(self, weights: str | None = None, resolution: int = 64, batch: int = 32,
                 iteration_scale: bool = True):
        self.weights = weights            # None: the shipped weights
        self.resolution = resolution      # candidates are rendered at this size (0 = capture size)
        self.batch = batch
        self.iteration_scale = iteration_scale  # lam2 uses the iteration on the paper's 30k scale
        cached_model(weights)             # fail early with a clear error if the weights are bad

    @torch.no_grad()
    def render_candidates(self, tr, cams):
        rgb, dep, alp = [], [], []
        for cam in cams:
            if self.resolution:
                cam = cam.scaled(self.resolution, self.resolution)
            r = tr.render(cam)
            rgb.append(r.color.clamp(0, 1).float().cpu())
            dep.append(r.depth.float().cpu())
            alp.append(r.alpha.clamp(0, 1).float().cpu())
        return torch.stack(rgb), torch.stack(dep), torch.stack(alp)

    def score(self, ctx):
        tr = ctx.trainer
        model = cached_model(self.weights, tr.device)
        it = float(ctx.iteration)
        if self.iteration_scale:
            it *= tr.config.reference_iterations / max(1, tr.config.iterations)
        out = []
        for i in range(0, len(ctx.available), self.batch):
            ctx.check_stop()
            cams = [ctx.candidates[j] for j in ctx.available[i:i + self.batch]]
            rgb, dep, alp = self.render_candidates(tr, cams)
            U, d, D = model.predict(rgb, dep, alp, batch=self.batch)
            out.append(view_scores(U, d, D, it, self.variant))
        return torch.cat(out).double().numpy()


@register("auto3r")
class Auto3RPolicy(_Auto3RBase):
    variant = "full"


@register("auto3r-no-depth-uq")
class Auto3RNoDepthUQ(_Auto3RBase):
    variant = "no-depth-uq"


@register("auto3r-no-depth-blend")
class Auto3RNoDepthBlend(_Auto3RBase):
    variant = "no-depth-blend"


@register("auto3r-depth2")
class Auto3RDepth2(_Auto3RBase):
    variant = "depth2"
