"""3D Gaussian Splatting as Markov Chain Monte Carlo (Kheradmand et al. 2024) as a strategy object.

A fixed Gaussian budget instead of gradient thresholds: every ``refine_every`` iterations the
"dead" Gaussians (opacity <= ``min_opacity``) are moved onto live ones drawn with probability
proportional to opacity, then 5 % more are added the same way up to ``cap_max``; a Gaussian
copied into N leaves N Gaussians that render as it did (:func:`relocation`). After every Adam
step the means get noise that is large for nearly transparent Gaussians and shaped by each one's
covariance, and the loss gets opacity and scale L1 terms (:meth:`MCMCStrategy.regularization`).
No 2D gradients: it works unchanged through coarse-to-fine stages. Hooks as
:class:`~.densify.DefaultStrategy`, but ``step_post_backward`` runs after the optimizer step
(as in gsplat's MCMCStrategy, the reference design).
"""
from __future__ import annotations

from dataclasses import dataclass, replace
import math

import torch

from . import gaussians as G
from ..render import quat_to_rotmat

N_MAX = 51   # copies of one Gaussian the relocation formula handles (gsplat's table size)


def _binomials(n_max: int = N_MAX) -> torch.Tensor:
    """(n_max + 1, n_max + 1) float64 table C(n, k)."""
    t = torch.zeros(n_max + 1, n_max + 1, dtype=torch.float64)
    for n in range(n_max + 1):
        for k in range(n + 1):
            t[n, k] = math.comb(n, k)
    return t


_BINOMS = _binomials()


def relocation(opacities: torch.Tensor, scales: torch.Tensor, copies: torch.Tensor):
    """Opacity and scale of each of ``copies`` (N) Gaussians replacing one (the paper's eq. 8-9):
    o' = 1 - (1 - o)^(1/N), so N copies at one point composite to o; and
    s' = o / (sum_{i=1..N} sum_{k=0..i-1} C(i-1, k) (-1)^k o'^(k+1) / sqrt(k+1)) * s, so their
    summed opacity profile peaks where the original's did. The double sum is sum_{j=1..N}
    C(N, j) (-1)^(j-1) o'^j / sqrt(j) (hockey stick: sum_i C(i-1, j-1) = C(N, j)); float64."""
    n = copies.clamp(1, N_MAX).to(torch.float64)
    o = opacities.to(torch.float64)
    o_new = 1 - (1 - o) ** (1 / n)
    j = torch.arange(1, N_MAX + 1, dtype=torch.float64)
    coef = _BINOMS[n.long()][:, 1:] * (-1.0) ** (j - 1) / j.sqrt()          # C(N, j) = 0 for j > N
    denom = (coef * o_new[:, None] ** j).sum(1)
    s_new = scales.to(torch.float64) * (o / denom)[:, None]
    return o_new.to(opacities.dtype), s_new.to(scales.dtype)


@dataclass
class MCMCStrategy:
    cap_max: int | None = None        # the Gaussian budget at full size (None: per_pixel x the capture's pixels)
    per_pixel: float = 0.125          # default budget: one Gaussian per 8 capture pixels, at least the start's
    refine_from: int = 500            # (in iterations of a 30k run; the trainer rescales them)
    refine_until: int = 25000
    refine_every: int = 100
    min_opacity: float = 0.005        # "dead" at or below
    grow: float = 1.05                # each refinement adds up to this factor more
    noise_lr: float = 5e5             # noise = lr_means * noise_lr * sigmoid(-k (o - t)) * Sigma @ randn
    noise_k: float = 100.0
    noise_t: float = 0.005            # gsplat's sigmoid(k ((1 - o) - 0.995))
    opacity_reg: float = 0.01         # loss + opacity_reg * mean(o) + scale_reg * mean(s)
    scale_reg: float = 0.01

    def scaled(self, factor: float, min_every: int = 1) -> "MCMCStrategy":
        """All iteration counts multiplied by ``factor`` (a budget of factor * 30k)."""
        s = lambda x: max(min_every, int(round(x * factor)))
        return replace(self, refine_from=s(self.refine_from), refine_until=s(self.refine_until),
                       refine_every=s(self.refine_every))

    def initialize_state(self, n: int) -> dict:
        return {"n_init": torch.tensor(n)}

    def budget(self, state: dict, pixels: int, stage_pixels: int | None = None) -> int:
        """The Gaussian budget: cap_max, or per_pixel x the capture's ``pixels``; coarse to fine, a
        stage of ``stage_pixels`` holds that share of it (the budget is reached at full size, so
        the early, small stages stay cheap); at least the initial Gaussians."""
        cap = self.cap_max if self.cap_max is not None else self.per_pixel * pixels
        if stage_pixels is not None and stage_pixels < pixels:
            cap = cap * stage_pixels / pixels
        return max(int(state["n_init"]), int(cap))

    def regularization(self, gs: G.Gaussians) -> torch.Tensor:
        return self.opacity_reg * gs.opacities.mean() + self.scale_reg * gs.scales.mean()

    def step_post_backward(self, gaussians: G.Gaussians, optimizer, state: dict, step: int, lr: float,
                           pixels: int, generator: torch.Generator | None = None,
                           stage_pixels: int | None = None) -> dict:
        """Call after optimizer.step(): refine on schedule, then perturb the means. ``lr``: the
        means' learning rate of this step; ``pixels``: the capture size, ``stage_pixels`` the size
        trained at now (coarse to fine; see :meth:`budget`)."""
        info = {}
        if self.refine_from < step < self.refine_until and step % self.refine_every == 0:
            info["relocated"] = self._relocate(gaussians, optimizer, generator)
            info["added"] = self._add(gaussians, optimizer, self.budget(state, pixels, stage_pixels), generator)
        self._inject_noise(gaussians, lr, generator)
        return info

    @torch.no_grad()
    def _copy(self, gs: G.Gaussians, opt, src: torch.Tensor, dst: torch.Tensor | None) -> None:
        """Split each sampled ``src`` Gaussian into itself plus its copies (into the ``dst`` rows,
        or appended when None) by :func:`relocation`; their Adam moments start from zero."""
        copies = torch.bincount(src, minlength=len(gs))[src] + 1
        o, s = relocation(gs.opacities.detach()[src], gs.scales.detach()[src], copies)
        o = o.clamp(self.min_opacity, 1 - torch.finfo(o.dtype).eps)
        new = {"logit_opacity": torch.logit(o), "log_scales": torch.log(s)}
        reset = src if dst is None else torch.cat([src, dst])

        def p_fn(name, p):
            p = p.clone()
            if name in new:
                p[src] = new[name].to(p)
            if dst is None:
                return torch.cat([p, p[src]])
            p[dst] = p[src]
            return p

        def s_fn(name, m):
            m = m.clone()
            m[reset] = 0
            return torch.cat([m, m.new_zeros((len(src), *m.shape[1:]))]) if dst is None else m
        G._replace(gs, opt, p_fn, s_fn)

    def _relocate(self, gs: G.Gaussians, opt, generator) -> int:
        o = gs.opacities.detach()
        dead = o <= self.min_opacity
        n_dead = int(dead.sum())
        if not n_dead or n_dead == len(gs):
            return 0
        alive = torch.nonzero(~dead).squeeze(1)
        src = alive[torch.multinomial(o[alive].cpu(), n_dead, replacement=True, generator=generator).to(o.device)]
        self._copy(gs, opt, src, torch.nonzero(dead).squeeze(1))
        return n_dead

    def _add(self, gs: G.Gaussians, opt, cap: int, generator) -> int:
        n = len(gs)
        k = max(0, min(cap, int(self.grow * n)) - n)
        if k:
            o = gs.opacities.detach()
            src = torch.multinomial(o.cpu(), k, replacement=True, generator=generator).to(o.device)
            self._copy(gs, opt, src, None)
        return k

    @torch.no_grad()
    def _inject_noise(self, gs: G.Gaussians, lr: float, generator) -> None:
        p = gs.params
        o = gs.opacities.detach()
        R = quat_to_rotmat(p["quats"].detach())
        cov = R @ torch.diag_embed(gs.scales.detach() ** 2) @ R.transpose(1, 2)
        gate = torch.sigmoid(-self.noise_k * (o - self.noise_t))
        eta = torch.randn(len(gs), 3, generator=generator).to(o.device)
        p["means"].add_((cov @ (eta * (gate * lr * self.noise_lr)[:, None])[..., None])[..., 0])
