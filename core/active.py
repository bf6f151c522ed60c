"""The active scan loop (no bpy): train, at scheduled iterations ask a policy for the next view
from the candidate pool, capture it through a callback, add it, keep training.

The capture callback is Blender's renderer in the add-on and a replayed image set in tests;
progress and cancellation go through callbacks, so the add-on can drive the loop from a worker
thread. Test views are only ever used for evaluation: they are not part of the candidate pool.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
import time
from typing import Callable

import numpy as np

from .cameras import Camera
from .pipeline import ReconstructionResult, evaluate
from .policies import Policy, SelectionCancelled, SelectionContext, select
from .train import Trainer, TrainConfig
from .viewpoints import farthest_point_order
from .views import View

PAPER_SCHEDULE = [400, 900, 1500, 2200, 3000, 3900, 4900, 6000, 7200, 8500, 9900, 11400, 13000,
                  14700, 16500, 18400]  # of 30000 iterations, 4 -> 20 views


def view_schedule(iterations: int, initial_views: int = 4, final_views: int = 20,
                  reference_iterations: int = 30000, warmup: int = 0) -> list[int]:
    """Iterations at which views are added: FisherRF's schedule (the gap grows by 100 x the
    current view count, starting at 100 x the initial count) scaled to the budget.

    ``warmup``: the first view is never added before this many iterations (capped at a quarter
    of the budget). Scaled to a small budget, the paper's first additions would come after a few
    dozen iterations, when the random initial Gaussians say nothing about the object yet; the
    additions are then spread linearly between the warm-up and the scaled last addition. The
    paper's 30k budget is unaffected by a warm-up below 400.
    """
    n_add = final_views - initial_views
    if n_add < 0:
        raise ValueError(f"final views ({final_views}) < initial views ({initial_views})")
    t, cur = [], 100 * initial_views
    for k in range(n_add):
        t.append(cur)
        cur += 100 * (initial_views + k + 1)
    scale = iterations / reference_iterations
    x = np.array(t, np.float64) * scale
    w = min(int(warmup), iterations // 4)
    if n_add and x[0] < w:
        last = max(x[-1], w + n_add)
        x = w + (x - x[0]) * ((last - w) / max(x[-1] - x[0], 1e-9)) if n_add > 1 else np.array([w], np.float64)
    out, prev = [], 0
    for v in x:
        s = max(prev + 1, int(round(v)))
        out.append(s)
        prev = s
    if out and out[-1] >= iterations:
        raise ValueError(f"{iterations} iterations are too few to add {n_add} views; raise --iterations")
    return out


@dataclass
class ActiveConfig:
    candidates: int = 256          # candidate pool size (paper: 256)
    test_views: int = 256          # separate evaluation pool (paper: 256)
    initial_views: int = 4         # camera 0 + farthest-point sampling
    final_views: int = 20
    layout: str = "sphere"         # "sphere" or "hemisphere" (objects on a table)
    eval_each_step: bool = True    # evaluate the test views at every selection step (for curves)
    schedule: list[int] | None = None  # explicit add-iterations; default: view_schedule(...)
    warmup: int = 300              # no view is added before this iteration (capped at budget/4)

    def validate(self):
        if self.layout not in ("sphere", "hemisphere"):
            raise ValueError(f"layout must be 'sphere' or 'hemisphere', got {self.layout!r}")
        if self.initial_views < 1:
            raise ValueError("initial views must be at least 1")
        if self.final_views < self.initial_views:
            raise ValueError("final views must be >= initial views")
        if self.candidates < self.final_views:
            raise ValueError(f"{self.candidates} candidates cannot provide {self.final_views} views")


@dataclass
class ActiveResult:
    reconstruction: ReconstructionResult
    captured: list[int]                 # candidate indices in capture order
    steps: list[dict] = field(default_factory=list)
    cancelled: bool = False


class ActiveScan:
    def __init__(self, config: ActiveConfig, train_config: TrainConfig, candidates: list[Camera],
                 capture: Callable[[int], View], policy: Policy, box_min, box_max, extent: float,
                 center, test_views: list[View] = (), progress: Callable[[dict], None] | None = None,
                 should_stop: Callable[[], bool] | None = None):
        config.validate()
        if len(candidates) < config.final_views:
            raise ValueError(f"{len(candidates)} candidates cannot provide {config.final_views} views")
        self.config, self.train_config = config, train_config
        self.candidates, self.capture, self.policy = list(candidates), capture, policy
        self.box = (box_min, box_max)
        self.extent, self.center = extent, np.asarray(center, np.float64)
        self.test_views = list(test_views)
        self.progress = progress or (lambda info: None)
        self.should_stop = should_stop or (lambda: False)
        self.schedule = (list(config.schedule) if config.schedule is not None else
                         view_schedule(train_config.iterations, config.initial_views, config.final_views,
                                       warmup=config.warmup))
        self.rng = np.random.default_rng(train_config.seed + 7919)
        self.trainer: Trainer | None = None
        self.captured: list[int] = []
        self.steps: list[dict] = []

    def initial_indices(self) -> list[int]:
        pos = np.stack([c.center for c in self.candidates])
        return farthest_point_order(pos, first=0, k=self.config.initial_views)

    def _capture(self, idx: int) -> View:
        if idx in self.captured:
            raise RuntimeError(f"candidate {idx} was already captured")
        view = self.capture(idx)
        self.captured.append(idx)
        return view

    def _select_and_add(self, step: int):
        tr = self.trainer
        rec = {"step": step, "iteration": tr.step, "views": len(tr.views)}
        if self.config.eval_each_step and self.test_views:
            m, _ = evaluate(tr, self.test_views)
            rec.update(psnr_mean=m["psnr_mean"], psnr_worst5=m["psnr_worst5"], ssim_mean=m["ssim_mean"])
        taken = set(self.captured)
        available = np.array([i for i in range(len(self.candidates)) if i not in taken])
        ctx = SelectionContext(tr, self.candidates, available, list(self.captured), tr.step, step,
                               self.rng, self.center, self.should_stop)
        idx, scores, dt = select(self.policy, ctx)
        t0 = time.perf_counter()
        tr.add_view(self._capture(idx))
        rec.update(selected=idx, selection_ms=dt * 1e3, ms_per_candidate=dt * 1e3 / len(available),
                   capture_ms=(time.perf_counter() - t0) * 1e3,
                   scores={int(i): float(s) for i, s in zip(available, scores)})
        self.steps.append(rec)
        self.progress({"stage": "select", **{k: v for k, v in rec.items() if k != "scores"}})

    def run(self) -> ActiveResult:
        t0 = time.perf_counter()
        views = [self._capture(i) for i in self.initial_indices()]
        self.trainer = tr = Trainer(self.train_config, *self.box, self.extent, views)
        iters = self.train_config.iterations
        report_every = max(1, iters // 20)
        next_add = 0
        cancelled = False
        select_s = 0.0
        while tr.step < iters:
            if self.should_stop():
                cancelled = True
                break
            if next_add < len(self.schedule) and tr.step >= self.schedule[next_add]:
                ts = time.perf_counter()
                try:
                    self._select_and_add(next_add)
                except SelectionCancelled:  # cancelled while the policy was scoring
                    cancelled = True
                    break
                finally:
                    select_s += time.perf_counter() - ts
                next_add += 1
                continue
            info = tr.train_step()
            if tr.step % report_every == 0 or tr.step == iters:
                self.progress({"stage": "train", "step": tr.step, "iterations": iters, "loss": info.get("loss"),
                               "gaussians": len(tr.gaussians), "views": len(tr.views),
                               "seconds": time.perf_counter() - t0})
        metrics, imgs = evaluate(tr, self.test_views) if self.test_views else ({}, [])
        wall = time.perf_counter() - t0
        metrics.update(views=len(tr.views), iterations=tr.step, seconds=wall, train_seconds=tr.seconds,
                       selection_seconds=select_s, gaussians=len(tr.gaussians), completed=not cancelled,
                       nan_recoveries=tr.recoveries, device=str(tr.device), policy=self.policy.name,
                       captured=list(self.captured), schedule=self.schedule,
                       active_config=asdict(self.config))
        curve = [{"iteration": s["iteration"], "views": s["views"], "psnr_mean": s.get("psnr_mean"),
                  "psnr_worst5": s.get("psnr_worst5")} for s in self.steps]
        if metrics.get("psnr_mean") is not None:
            curve.append({"iteration": tr.step, "views": len(tr.views), "psnr_mean": metrics["psnr_mean"],
                          "psnr_worst5": metrics["psnr_worst5"]})
        return ActiveResult(ReconstructionResult(tr, metrics, imgs, curve), list(self.captured), self.steps,
                            cancelled)
