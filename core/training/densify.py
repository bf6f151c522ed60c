"""Adaptive density control (INRIA 3DGS) as a strategy object.

``DefaultStrategy`` fields are its settings (in iterations of a 30k-iteration run; the trainer
rescales them to its budget). Hooks: ``initialize_state()``, ``step_post_backward(...)``.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import torch

from . import gaussians as G
from ..render import RenderResult, quat_to_rotmat


@dataclass
class DefaultStrategy:
    grad_threshold: float = 2e-4      # mean NDC-space gradient norm of the 2D centre
    grow_scale: float = 0.01          # clone if max scale <= grow_scale * extent, else split
    split_factor: float = 1.6         # split children get scale / 1.6
    prune_opacity: float = 0.005
    prune_scale: float = 0.1          # after prune_big_after: prune scale > 0.1 * extent ...
    prune_screen_px: float = 120.0    # ... or screen radius > 120 px at 800 px (scaled: 15 % of the long
    # side, gsplat's prune_scale2d). INRIA's 20 px (2.5 %) is 1.6 px at 64 px and 3.2 px at 128, below
    # the radius of nearly every Gaussian there: each densification step pruned all but its new
    # ones, and at 40 views the engine mesh collapsed to a few hundred Gaussians
    prune_big_after: int = 3000
    densify_from: int = 500
    densify_until: int = 15000
    densify_every: int = 100
    reset_every: int = 3000
    reset_value: float = 0.01
    reset_until: int | None = None    # no opacity reset from here on (None: densify_until, as INRIA)
    max_gaussians: int = 200_000      # hard cap for CPU budgets

    def scaled(self, factor: float, min_every: int = 1) -> "DefaultStrategy":
        """All iteration counts multiplied by ``factor`` (a budget of factor * 30k)."""
        s = lambda x: max(min_every, int(round(x * factor)))
        return replace(self, prune_big_after=s(self.prune_big_after), densify_from=s(self.densify_from),
                       densify_until=s(self.densify_until), densify_every=s(self.densify_every),
                       reset_every=s(self.reset_every),
                       reset_until=None if self.reset_until is None else s(self.reset_until))

    def initialize_state(self, n: int) -> dict:
        return {"grad2d": torch.zeros(n), "count": torch.zeros(n), "max_radius": torch.zeros(n)}

    def _accumulate(self, state, res: RenderResult, width, height, grad_scale: float = 1.0):
        g = res.means2d.grad
        if g is None:
            return
        vis = res.visible
        gn = torch.stack([g[:, 0] * width / 2, g[:, 1] * height / 2], -1).norm(dim=-1) * grad_scale
        state["grad2d"][vis] += gn[vis]
        state["count"][vis] += 1
        r = res.radii.float() / max(width, height)
        state["max_radius"] = torch.maximum(state["max_radius"], r)

    def step_post_backward(self, gaussians: G.Gaussians, optimizer, state: dict, step: int,
                           res: RenderResult, width: int, height: int, extent: float,
                           generator: torch.Generator | None = None, grad_scale: float = 1.0) -> dict:
        """Call after loss.backward() and before optimizer.step(). Returns stats of changes.
        ``grad_scale`` multiplies the screen-space gradients (coarse-to-fine: a stage k times the
        first one's size sees gradients about 1/k as large per pixel; k keeps them comparable, so
        the Gaussians grow as the resolution rises)."""
        info = {}
        if step >= self.densify_until:
            return info
        self._accumulate(state, res, width, height, grad_scale)
        if step > self.densify_from and step % self.densify_every == 0:
            info.update(self._grow_and_prune(gaussians, optimizer, state, step, extent, generator))
        until = self.densify_until if self.reset_until is None else self.reset_until
        if 0 < step < until and step % self.reset_every == 0:
            G.reset_opacity(gaussians, optimizer, self.reset_value)
            info["reset"] = True
        return info

    @torch.no_grad()
    def _grow_and_prune(self, gs: G.Gaussians, opt, state, step, extent, generator=None) -> dict:
        n0 = len(gs)
        avg = state["grad2d"] / state["count"].clamp_min(1)
        high = avg >= self.grad_threshold
        scales = gs.scales
        small = scales.max(1).values <= self.grow_scale * extent
        room = max(0, self.max_gaussians - n0)
        clone = high & small
        split = high & ~small
        # respect the cap: keep the highest-gradient candidates
        if int(clone.sum() + split.sum()) > room:
            cand = torch.nonzero(clone | split).squeeze(1)
            keep = cand[torch.argsort(avg[cand], descending=True)[:room]]
            sel = torch.zeros_like(clone)
            sel[keep] = True
            clone &= sel
            split &= sel
        n_clone, n_split = int(clone.sum()), int(split.sum())
        p = gs.params
        if n_clone:
            G.append(gs, opt, {k: v.detach()[clone] for k, v in p.items()})
        if n_split:
            idx = torch.nonzero(split).squeeze(1)
            sc = torch.exp(p["log_scales"].detach()[idx])
            R = quat_to_rotmat(p["quats"].detach()[idx])
            new = {}
            for k, v in p.items():
                new[k] = v.detach()[idx].repeat(2, *([1] * (v.dim() - 1)))
            offs = (R.repeat(2, 1, 1) @ (sc.repeat(2, 1) * torch.randn(2 * len(idx), 3, generator=generator))[..., None])[..., 0]
            new["means"] = new["means"] + offs
            new["log_scales"] = torch.log(sc / self.split_factor).repeat(2, 1)
            G.append(gs, opt, new)
        # prune: the split parents, transparent ones, and (later) huge ones
        n = len(gs)
        remove = torch.zeros(n, dtype=torch.bool)
        if n_split:
            remove[:n0] = split
        remove |= gs.opacities.detach() < self.prune_opacity
        if step > self.prune_big_after:
            big_world = gs.scales.detach().max(1).values > self.prune_scale * extent
            mr = torch.zeros(n)
            mr[:n0] = state["max_radius"]
            big_screen = mr > self.prune_screen_px / 800.0
            remove |= big_world | big_screen
        remove |= ~gs.finite_mask()
        if remove.all():  # never prune to nothing
            remove[torch.argmax(gs.opacities.detach())] = False
        G.prune(gs, opt, ~remove)
        state.update(self.initialize_state(len(gs)))
        return {"cloned": n_clone, "split": n_split, "pruned": int(remove.sum()), "n": len(gs)}
