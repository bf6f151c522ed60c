"""FisherRF (Jiang et al. 2024): expected information gain from the diagonal Fisher information,
score(c) = sum_k H_c[k] / (H_train[k] + lambda), H from core/render/fisher.py."""
from __future__ import annotations

import numpy as np

from ...render.fisher import fisher_diag
from .registry import register


@register("fisherrf")
class FisherRFPolicy:
    def __init__(self, lam: float = 1e-6, resolution: int = 0, sh_rest: bool = True):
        self.lam = lam              # 1e-6 for objects (the paper's setting)
        self.resolution = resolution  # render candidates at this size (0 = the capture size)
        self.sh_rest = sh_rest      # include the view-dependent SH coefficients (FisherRF does)

    def _params(self, trainer):
        p = {k: v.detach().cpu().numpy() for k, v in trainer.gaussians.params.items()}
        sh = np.concatenate([p["sh_dc"], p["sh_rest"]], 1)
        return p["means"], p["quats"], p["log_scales"], p["logit_opacity"], sh

    def _h(self, args, cam, trainer):
        if self.resolution:
            cam = cam.scaled_long_side(self.resolution)
        return fisher_diag(*args, cam, trainer.sh_degree, trainer.config.background).astype(np.float64)

    def score(self, ctx):
        tr = ctx.trainer
        args = self._params(tr)
        h_train = np.zeros((len(args[0]), 55))
        for v in tr.views:
            ctx.check_stop()
            h_train += self._h(args, v.camera, tr)
        denom = h_train + self.lam
        cols = slice(None) if self.sh_rest else slice(0, 10)  # means, scales, opacity, SH DC
        out = []
        for i in ctx.available:
            ctx.check_stop()
            out.append((self._h(args, ctx.candidates[i], tr) / denom)[:, cols].sum())
        return np.array(out)
