"""3DGS training (INRIA recipe) with views that can be added while training continues.

One config dataclass; schedules are written for a 30k-iteration run and scaled to
``TrainConfig.iterations``. Deterministic under ``seed`` on the CPU.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
import io
import logging
import math
import os
from pathlib import Path
import time
import warnings

import numpy as np
import torch

from . import filters, gaussians as G
from ..cameras import Camera
from .densify import DefaultStrategy
from .mcmc import MCMCStrategy
from .poses import PoseConfig, PoseRefiner
from ..fileio import atomic_write_bytes
from .losses import photometric_loss
from ..render import RenderResult, render
from ..assets.captures import View
from . import TrainingDiverged
from .adam import Adam

log = logging.getLogger("auto3r.train")


@dataclass
class TrainConfig:
    iterations: int = 3000            # total budget; every schedule below is scaled to it
    reference_iterations: int = 30000  # the budget the INRIA schedule was written for
    # Adam learning rates (INRIA); means are multiplied by the scene extent
    lr_means: float = 1.6e-4
    lr_means_final: float = 1.6e-6
    lr_sh_dc: float = 2.5e-3
    lr_sh_rest: float = 2.5e-3 / 20
    lr_opacity: float = 0.05
    lr_scales: float = 0.005
    lr_quats: float = 0.001
    lr_boost: float = 1.0             # multiplies every rate (short budgets converge faster)
    sh_degree: int = 3
    sh_every: int = 1000              # SH degree +1 every this many (reference) iterations
    lambda_dssim: float = 0.2
    init_points: int = 5000           # random initialisation inside the object's bounds
    init_opacity: float = 0.1
    background: tuple = (1.0, 1.0, 1.0)
    # Mip-Splatting's anti-aliasing: the 2D mip filter and the 3D smoothing filter (filters.py);
    # False: INRIA's fixed 0.3 px^2 screen-space dilation, as before
    antialias: bool = False
    strategy: DefaultStrategy = field(default_factory=DefaultStrategy)
    densify: str = "default"          # "default": ``strategy`` (INRIA); "mcmc": ``mcmc`` (3DGS-MCMC, a Gaussian budget)
    mcmc: MCMCStrategy = field(default_factory=MCMCStrategy)
    min_densify_every: int = 20       # scaled densification interval never goes below this
    seed: int = 0
    device: str = "auto"              # "auto": CUDA when available, else CPU
    snapshot_every: int = 100         # in-memory snapshot for NaN recovery
    max_recoveries: int = 5
    # coarse-to-fine: ((fraction of the budget, long side px), ...) from that iteration on the
    # views train at that size (0: as captured); () trains at the capture size throughout
    stages: tuple = ()
    stage_grad_power: float = 1.0     # screen gradients x (stage size / first size) ** this
    # live captures: learn a correction of each training view's pose with the Gaussians (poses.py)
    pose_refine: bool = False
    pose: PoseConfig = field(default_factory=PoseConfig)

    @property
    def factor(self) -> float:
        return self.iterations / self.reference_iterations

    def scaled_strategy(self) -> DefaultStrategy | MCMCStrategy:
        if self.densify not in ("default", "mcmc"):
            raise ValueError(f"densify must be 'default' or 'mcmc', not {self.densify!r}")
        if self.densify == "default":
            return self.strategy.scaled(self.factor, self.min_densify_every)
        cap = self.mcmc.cap_max
        if cap is not None and cap < self.init_points:
            raise ValueError(f"the MCMC budget cap_max ({cap}) is below init_points ({self.init_points})")
        return self.mcmc.scaled(self.factor, self.min_densify_every)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["background"] = list(self.background)
        d["stages"] = [list(s) for s in self.stages]
        return d

    def side_at(self, step: int) -> int:
        """The long side views train at in iteration ``step`` (0: the capture size)."""
        side = 0
        for frac, px in self.stages:
            if step >= int(round(frac * self.iterations)):
                side = int(px)
        return side


def pick_device(name: str = "auto") -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _area(img: torch.Tensor, cam: Camera) -> torch.Tensor:
    """(H, W, C) ``img`` area-averaged to ``cam``'s size."""
    return torch.nn.functional.interpolate(img.permute(2, 0, 1)[None], size=(cam.height, cam.width),
                                           mode="area")[0].permute(1, 2, 0).contiguous()


class Trainer:
    """Owns the Gaussians, the optimizer, the densification state and the training views."""

    def __init__(self, config: TrainConfig, box_min, box_max, extent: float, views=()):
        if not (extent > 0 and math.isfinite(extent)):
            raise ValueError(f"scene extent must be positive, got {extent}")
        box_min, box_max = np.asarray(box_min, float), np.asarray(box_max, float)
        if not np.all(box_max > box_min):
            raise ValueError(f"empty initialisation box {box_min} .. {box_max}")
        self.config = config
        self.device = pick_device(config.device)
        self.extent = float(extent)
        self.box = (box_min, box_max)
        torch.manual_seed(config.seed)
        self.gen = torch.Generator().manual_seed(config.seed)
        self.rng = np.random.default_rng(config.seed)
        self.gaussians = G.Gaussians.random_in_box(config.init_points, box_min, box_max, self.gen,
                                                   self.device, config.init_opacity)
        self.optimizer = self._make_optimizer()
        self.strategy = config.scaled_strategy()
        self.sstate = self.strategy.initialize_state(len(self.gaussians))
        self.step = 0
        self.views: list[View] = []
        self._targets: list[torch.Tensor] = []
        self._order: list[int] = []
        self._small: dict = {}            # coarse-to-fine: (camera, target) of each view at a stage's size
        self.bg = torch.tensor(config.background, dtype=torch.float32, device=self.device)
        self.recoveries = 0
        self._snapshot = None
        self.history: list[dict] = []
        self.seconds = 0.0
        self.filter3d = filters.Filter3D() if config.antialias else None
        self.poses = PoseRefiner(config.pose, config.iterations) if config.pose_refine else None
        for v in views:
            self.add_view(v)

    # --- set-up -------------------------------------------------------------------------
    def _make_optimizer(self):
        c, p, b = self.config, self.gaussians.params, self.config.lr_boost
        groups = [("means", c.lr_means * self.extent), ("sh_dc", c.lr_sh_dc), ("sh_rest", c.lr_sh_rest),
                  ("logit_opacity", c.lr_opacity), ("log_scales", c.lr_scales), ("quats", c.lr_quats)]
        return Adam([{"params": [p[n]], "lr": lr * b, "name": n} for n, lr in groups], lr=0.0, eps=1e-15)

    def add_view(self, view: View):
        """Add a training view; takes effect from the next iteration."""
        self.views.append(view)
        gt = torch.from_numpy(view.composite(self.config.background)).to(self.device)
        self._targets.append(gt)
        self._order = []  # reshuffle including the new view
        if self.filter3d is not None:
            self.filter3d.invalidate()

    def _grad_scale(self, cam: Camera) -> float:
        """Coarse-to-fine: (this stage's size over the first stage's) ** stage_grad_power (1 without stages)."""
        if not self.config.stages:
            return 1.0
        first = self.config.stages[0][1] or max(cam.width, cam.height)
        return max(1.0, max(cam.width, cam.height) / first) ** self.config.stage_grad_power

    def _training_pair(self, i: int) -> tuple[Camera, torch.Tensor]:
        """View ``i``'s camera and target at this iteration's stage size (area-averaged; cached)."""
        view, gt = self.views[i], self._targets[i]
        side = self.config.side_at(self.step)
        if not side or side >= max(view.camera.width, view.camera.height):
            return view.camera, gt
        cache = self._small
        if cache.get("side") != side:
            cache.clear()
            cache["side"] = side
        if i not in cache:
            cam = view.camera.scaled_long_side(side)
            cache[i] = (cam, _area(gt, cam))
        return cache[i]

    def targets_at(self, side: int) -> tuple[list[Camera], torch.Tensor]:
        """Every training view's camera and target image (T, H, W, 3), long side ``side``
        (area-averaged; on the CPU, float32): what the scan captured, at a policy's working size."""
        cams = [v.camera.scaled_long_side(side) for v in self.views]
        if not cams:
            return cams, torch.zeros(0, side, side, 3)
        return cams, torch.stack([_area(gt.float().cpu(), c) for gt, c in zip(self._targets, cams)])

    @property
    def sh_degree(self) -> int:
        every = max(1, int(round(self.config.sh_every * self.config.factor)))
        return min(self.config.sh_degree, self.step // every)

    def _means_lr(self) -> float:
        c = self.config
        t = min(1.0, self.step / max(1, c.iterations))
        lr = math.exp((1 - t) * math.log(c.lr_means) + t * math.log(c.lr_means_final))
        return lr * self.extent * c.lr_boost

    # --- rendering ----------------------------------------------------------------------
    def _filter_var(self) -> torch.Tensor:
        return self.filter3d.variances(self.gaussians.means, [v.camera for v in self.views])

    def render(self, camera: Camera, sh_degree: int | None = None, **kw) -> RenderResult:
        g = self.gaussians
        scales, opacities = g.scales, g.opacities
        if self.filter3d is not None:
            scales, opacities = filters.apply(scales, opacities, self._filter_var())
        return render(g.means, g.quats, scales, opacities, camera, sh=g.sh,
                      sh_degree=self.sh_degree if sh_degree is None else sh_degree,
                      background=self.config.background, antialias=self.config.antialias, **kw)

    def to_asset(self, sh_degree: int = 3):
        """The Gaussians as a GaussianAsset (the trainer's frame) as they render: the 3D filter baked in."""
        a = self.gaussians.to_asset(sh_degree)
        if self.filter3d is None:
            return a
        with torch.no_grad():
            return filters.bake(a, self._filter_var().cpu().numpy())

    @torch.no_grad()
    def render_image(self, camera: Camera) -> np.ndarray:
        return self.render(camera).color.clamp(0, 1).cpu().numpy()

    # --- training -----------------------------------------------------------------------
    def _next_view(self) -> int:
        if not self._order:
            self._order = list(self.rng.permutation(len(self.views)))
        return int(self._order.pop())

    def train_step(self) -> dict:
        if not self.views:
            raise RuntimeError("no training views: add at least one view before training")
        t0 = time.perf_counter()
        if self._snapshot is None or self.step % self.config.snapshot_every == 0:
            if self._snapshot is not None and not self._params_finite():
                return self._recover("parameters")
            self._take_snapshot()
        i = self._next_view()
        cam, gt = self._training_pair(i)
        if self.poses is not None:
            cam = self.poses.camera(i, cam)
        for group in self.optimizer.param_groups:
            if group["name"] == "means":
                group["lr"] = self._means_lr()
        mcmc = isinstance(self.strategy, MCMCStrategy)   # needs no screen-space gradients
        res = self.render(cam, retain_means2d_grad=not mcmc)
        loss = photometric_loss(res.color, gt, self.config.lambda_dssim)
        if mcmc:
            loss = loss + self.strategy.regularization(self.gaussians)
        if not torch.isfinite(loss):
            return self._recover("loss")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.poses is not None:
            p = self.gaussians.params
            self.poses.update(i, cam, p["means"], p["means"].grad, self.step, p["quats"], p["quats"].grad)
        info = {} if mcmc else self.strategy.step_post_backward(self.gaussians, self.optimizer, self.sstate,
                                                                self.step, res, cam.width, cam.height, self.extent,
                                                                self.gen, self._grad_scale(cam))
        self.optimizer.step()
        if not self._params_finite():
            return self._recover("parameters")
        if mcmc:  # after the Adam step, as gsplat: relocate and add on schedule, perturb the means
            view = self.views[i].camera
            info = self.strategy.step_post_backward(self.gaussians, self.optimizer, self.sstate, self.step,
                                                    self._means_lr(), view.width * view.height, self.gen,
                                                    cam.width * cam.height)
        self.step += 1
        self.seconds += time.perf_counter() - t0
        info.update(step=self.step, loss=loss.item(), n=len(self.gaussians), view=i)
        return info

    def train(self, steps: int, callback=None, should_stop=None) -> int:
        """Run ``steps`` iterations; ``callback(info)`` after each, ``should_stop()`` polled."""
        done = 0
        for _ in range(steps):
            if should_stop is not None and should_stop():
                break
            info = self.train_step()
            done += 1
            if callback is not None:
                callback(info)
        return done

    # --- NaN/inf recovery ---------------------------------------------------------------
    def _params_finite(self) -> bool:
        # one reduction per tensor: a NaN/inf anywhere makes its sum non-finite
        with torch.no_grad():
            return bool(torch.isfinite(torch.stack([p.sum() for p in self.gaussians.params.values()])).all())

    def _take_snapshot(self):
        self._snapshot = (self.gaussians.state_dict(), self._opt_state_cpu(), self.step,
                          {k: v.clone() for k, v in self.sstate.items()})

    def _opt_state_cpu(self):
        return [{k: (v.detach().cpu().clone() if torch.is_tensor(v) else v)
                 for k, v in self.optimizer.state.get(g["params"][0], {}).items()}
                for g in self.optimizer.param_groups]

    def _restore(self, params_sd, opt_states, sstate):
        self.gaussians = G.Gaussians.from_state_dict(params_sd, self.device)
        self.optimizer = self._make_optimizer()
        for g, st in zip(self.optimizer.param_groups, opt_states):
            if st:
                self.optimizer.state[g["params"][0]] = {k: (v.to(self.device) if torch.is_tensor(v) else v)
                                                         for k, v in st.items()}
        self.sstate = {k: v.clone() for k, v in sstate.items()}

    def _recover(self, what: str) -> dict:
        self.recoveries += 1
        if self.recoveries > self.config.max_recoveries:
            raise TrainingDiverged(f"training produced NaN/inf {self.recoveries} times (last in the {what}); "
                                   "try a lower --iterations or another --seed")
        params_sd, opt_states, step, sstate = self._snapshot
        self._restore(params_sd, opt_states, sstate)
        # the first time, the same rates (the views come in another order): a one-off NaN that
        # halved them for the rest of a scan cost it 2.3 dB; again, and they are halved each time
        halve = self.recoveries > 1
        if halve:
            self.config.lr_boost *= 0.5
            for g in self.optimizer.param_groups:
                g["lr"] *= 0.5
        msg = (f"NaN/inf in the {what} at iteration {self.step}; restored the snapshot of iteration "
               f"{step}" + (" and halved the learning rates" if halve else ""))
        warnings.warn(msg, RuntimeWarning, stacklevel=2)
        log.warning(msg)
        self.step = step
        return {"step": self.step, "recovered": True, "n": len(self.gaussians)}

    # --- checkpoints --------------------------------------------------------------------
    def state(self) -> dict:
        return {"version": 1, "config": self.config.to_dict(), "step": self.step, "extent": self.extent,
                "box": [b.tolist() for b in self.box], "gaussians": self.gaussians.state_dict(),
                "optimizer": self._opt_state_cpu(), "strategy": {k: v.cpu() for k, v in self.sstate.items()},
                "rng": self.rng.bit_generator.state, "gen": self.gen.get_state(), "order": self._order,
                "torch_rng": torch.get_rng_state(), "recoveries": self.recoveries, "seconds": self.seconds,
                "views": [v.name for v in self.views],
                "filter3d": self.filter3d.state(self.gaussians.means) if self.filter3d is not None else None,
                "poses": self.poses.state() if self.poses is not None else None}

    def save_checkpoint(self, path: str | os.PathLike) -> Path:
        buf = io.BytesIO()
        torch.save(self.state(), buf)
        return atomic_write_bytes(path, buf.getvalue())

    def load_checkpoint(self, path: str | os.PathLike):
        """Restore the training state (the views must be re-added by the caller, same order)."""
        try:
            st = torch.load(path, map_location="cpu", weights_only=False)
        except Exception as e:  # corrupt / truncated / not a checkpoint; pickle's messages can span lines
            raise ValueError(f"cannot read checkpoint {path}: {' '.join(str(e).split()) or type(e).__name__}") from None
        self.load_state(st, str(path))

    def load_state(self, st: dict, where: str = "the checkpoint"):
        """Restore :meth:`state` (the views must be re-added by the caller, same order)."""
        if not isinstance(st, dict) or st.get("version") != 1:
            raise ValueError(f"{where} is not an Auto3R training checkpoint")
        missing = sorted({"step", "extent", "gaussians", "optimizer", "strategy", "rng", "gen", "order",
                          "torch_rng", "recoveries"} - set(st))
        if missing:  # check before changing anything, so a bad file leaves the trainer as it was
            raise ValueError(f"{where} is not a complete Auto3R training checkpoint (missing {', '.join(missing)})")
        self.step = st["step"]
        self.extent = st["extent"]
        self.config.lr_boost = st.get("config", {}).get("lr_boost", self.config.lr_boost)  # halved by recoveries
        self._restore(st["gaussians"], st["optimizer"], st["strategy"])
        self.rng.bit_generator.state = st["rng"]
        self.gen.set_state(st["gen"])
        torch.set_rng_state(st["torch_rng"])
        self._order = list(st["order"])
        self.recoveries = st["recoveries"]
        self.seconds = st.get("seconds", 0.0)
        if self.filter3d is not None:   # older checkpoints have none: recomputed
            self.filter3d.load(st.get("filter3d"), self.gaussians.means)
        if self.poses is not None:
            self.poses.load(st.get("poses"))
        self._snapshot = None
