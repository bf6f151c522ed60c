"""The Gaussian model: parameters, activations, initialisation, and the tensor surgery
(append / prune / reset) that keeps the Adam state in step. No bpy."""
from __future__ import annotations


import numpy as np
import torch

from ..assets.asset import GaussianAsset
from ..mathutil import SH_C0, logit

PARAM_NAMES = ("means", "quats", "log_scales", "logit_opacity", "sh_dc", "sh_rest")


def rgb_to_sh(rgb):
    return (rgb - 0.5) / SH_C0


class Gaussians:
    """3D Gaussians as a dict of leaf tensors (names in PARAM_NAMES).

    means (N,3); quats (N,4) w,x,y,z; log_scales (N,3); logit_opacity (N,);
    sh_dc (N,1,3); sh_rest (N,15,3) (SH degree 3; lower degrees use a prefix).
    """

    def __init__(self, params: dict[str, torch.Tensor]):
        missing = set(PARAM_NAMES) - set(params)
        if missing:
            raise ValueError(f"Gaussians: missing parameters {sorted(missing)}")
        self.params = {k: params[k] for k in PARAM_NAMES}

    def __len__(self):
        return self.params["means"].shape[0]

    @property
    def means(self):
        return self.params["means"]

    @property
    def quats(self):
        return self.params["quats"]

    @property
    def scales(self):
        return torch.exp(self.params["log_scales"])

    @property
    def opacities(self):
        return torch.sigmoid(self.params["logit_opacity"])

    @property
    def sh(self):
        return torch.cat([self.params["sh_dc"], self.params["sh_rest"]], 1)

    @property
    def device(self):
        return self.params["means"].device

    # --- construction -------------------------------------------------------------------
    @classmethod
    def random_in_box(cls, n: int, box_min, box_max, generator: torch.Generator,
                      device="cpu", opacity: float = 0.1) -> "Gaussians":
        """Random initialisation (no SfM points): uniform positions in the box, grey-ish random
        colours, isotropic scale from the mean distance to the 3 nearest neighbours."""
        lo = torch.as_tensor(np.asarray(box_min, np.float32))
        hi = torch.as_tensor(np.asarray(box_max, np.float32))
        means = lo + (hi - lo) * torch.rand(n, 3, generator=generator)
        rgb = 0.5 + 0.1 * (torch.rand(n, 3, generator=generator) - 0.5)
        d = knn_mean_distance(means, 3)
        params = {
            "means": means,
            "quats": torch.cat([torch.ones(n, 1), torch.zeros(n, 3)], 1),
            "log_scales": torch.log(d.clamp_min(1e-7))[:, None].repeat(1, 3),
            "logit_opacity": torch.full((n,), logit(opacity)),
            "sh_dc": rgb_to_sh(rgb)[:, None, :],
            "sh_rest": torch.zeros(n, 15, 3),
        }
        return cls({k: v.to(device).requires_grad_(True) for k, v in params.items()})

    @classmethod
    def from_asset(cls, asset: GaussianAsset, device="cpu") -> "Gaussians":
        n = asset.means.shape[0]
        rest = torch.zeros(n, 15, 3)
        k = asset.sh_rest.shape[1]
        if k:
            rest[:, :k] = torch.as_tensor(asset.sh_rest)
        params = {"means": torch.as_tensor(asset.means), "quats": torch.as_tensor(asset.quats),
                  "log_scales": torch.as_tensor(asset.scales_log),
                  "logit_opacity": torch.as_tensor(asset.opacity_logit),
                  "sh_dc": torch.as_tensor(asset.sh_dc)[:, None, :], "sh_rest": rest}
        return cls({k: v.float().clone().to(device).requires_grad_(True) for k, v in params.items()})

    def to_asset(self, sh_degree: int = 3) -> GaussianAsset:
        p = {k: v.detach().cpu().float().numpy() for k, v in self.params.items()}
        k = (sh_degree + 1) ** 2 - 1
        return GaussianAsset(means=p["means"], scales_log=p["log_scales"], quats=p["quats"],
                             opacity_logit=p["logit_opacity"], sh_dc=p["sh_dc"][:, 0],
                             sh_rest=p["sh_rest"][:, :k])

    def state_dict(self):
        return {k: v.detach().cpu().clone() for k, v in self.params.items()}

    @classmethod
    def from_state_dict(cls, sd, device="cpu"):
        return cls({k: v.to(device).clone().requires_grad_(True) for k, v in sd.items()})

    def finite_mask(self) -> torch.Tensor:
        ok = torch.ones(len(self), dtype=torch.bool, device=self.device)
        for v in self.params.values():
            ok &= torch.isfinite(v.detach().reshape(len(self), -1)).all(1)
        return ok


def knn_mean_distance(points: torch.Tensor, k: int = 3, chunk: int = 2048) -> torch.Tensor:
    """Mean distance of each point to its k nearest neighbours (brute force in chunks)."""
    n = points.shape[0]
    if n <= 1:
        return torch.full((n,), 0.01)
    k = min(k, n - 1)
    out = torch.empty(n)
    # one intra-op thread: cdist's matrix-product path (MKL) gives run-to-run different last bits
    # with 2 threads (seen in about 1 of 3 processes), which made a seeded scan irreproducible
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for i in range(0, n, chunk):
            d = torch.cdist(points[i:i + chunk], points)
            vals = torch.topk(d, k + 1, largest=False).values[:, 1:]
            out[i:i + chunk] = vals.mean(1)
    finally:
        torch.set_num_threads(threads)
    return out


# --- tensor surgery keeping the optimizer in step ------------------------------------------
def _replace(gaussians: Gaussians, optimizer: torch.optim.Optimizer, fn_param, fn_state):
    """Apply ``fn_param`` to every parameter and ``fn_state`` to its Adam moments."""
    for group in optimizer.param_groups:
        old = group["params"][0]
        name = group["name"]
        new = fn_param(name, old.detach()).requires_grad_(True)
        state = optimizer.state.pop(old, None)
        if state is not None:
            for key in ("exp_avg", "exp_avg_sq"):
                state[key] = fn_state(name, state[key])
            optimizer.state[new] = state
        group["params"][0] = new
        gaussians.params[name] = new


def prune(gaussians: Gaussians, optimizer, keep: torch.Tensor):
    _replace(gaussians, optimizer, lambda n, p: p[keep].clone(), lambda n, s: s[keep].clone())


def append(gaussians: Gaussians, optimizer, extra: dict[str, torch.Tensor]):
    _replace(gaussians, optimizer, lambda n, p: torch.cat([p, extra[n].to(p)], 0),
             lambda n, s: torch.cat([s, torch.zeros_like(extra[n]).to(s)], 0))


def reset_opacity(gaussians: Gaussians, optimizer, value: float = 0.01):
    cap = logit(value)

    def p_fn(n, p):
        return p.clamp(max=cap) if n == "logit_opacity" else p

    def s_fn(n, s):
        return torch.zeros_like(s) if n == "logit_opacity" else s

    _replace(gaussians, optimizer, p_fn, s_fn)
