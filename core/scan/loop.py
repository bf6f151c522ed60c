"""The one scan loop (no bpy): :func:`run_scan` serves the CLI, the panel and the benchmarks.

Train; at scheduled iterations ask the policy for the next view among the candidates, capture
it through the ``capture`` callback, add it, keep training. Fixed mode is the same loop with
every view captured up front and no schedule. The callback is Blender's renderer in the add-on
(queued to the main thread by the panel) and a replayed image set in tests and benchmarks.
Test views are only ever used for evaluation: they are not part of the candidate pool.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import cached_property
import time
from typing import Callable

import numpy as np

from ..assets.captures import View
from ..cameras import Camera
from ..training.densify import DefaultStrategy
from ..training.mcmc import MCMCStrategy
from ..training.trainer import Trainer, TrainConfig
from ..viewpoints import farthest_point_order, plan_cells
from .checkpoint import ScanStore
from .config import Layout, ScanConfig, ScanMode, Switch
from .evaluation import MeasuredEstimate, evaluate
from .protocol import FG_MIN, CaptureCancelled, CaptureFailed, Pool, view_name
from .policies import Policy, SelectionCancelled, SelectionContext, get_policy, select
from .policies.auto3r import SPACING_DEG, spacing
from .schedule import view_schedule
from .setup import ScanSetup

Capture = Callable[[Pool, int], View]   # (pool, index) -> the rendered view
Progress = Callable[[dict], None]


@dataclass
class ScanResult:
    config: ScanConfig                   # resolved: resolution, iterations, samples filled in
    setup: ScanSetup
    trainer: Trainer | None              # None when stopped before any training view arrived
    test_views: list[View]
    metrics: dict                        # held-out quality and the scan's figures
    test_renders: list[np.ndarray] = field(default_factory=list)
    curve: list[dict] = field(default_factory=list)    # held-out PSNR against iteration
    captured: list[int] = field(default_factory=list)  # candidate indices in capture order
    steps: list[dict] = field(default_factory=list)    # one record per selection
    cancelled: bool = False
    error: str | None = None             # why the scan stopped early (a capture failed)
    view_names: list[str] = field(default_factory=list)  # the training views, in the trainer's order
    trajectory: object = None            # robot layout: the planned core.robot.Trajectory
    notes: list[str] = field(default_factory=list)       # what the scan changed or skipped, and why

    @property
    def train_views(self) -> list[View]:
        return list(self.trainer.views) if self.trainer is not None else []

    @cached_property
    def asset(self):
        """The final Gaussians as a GaussianAsset (full SH, world units), or None before any training."""
        tr = self.trainer
        if tr is None or tr.step == 0:
            return None
        return self.setup.frame.asset_to_world(tr.to_asset(sh_degree=tr.config.sh_degree))


def make_policy(config: ScanConfig) -> Policy | None:
    """The configured policy (None in fixed mode); bad uncertainty weights fail here."""
    if config.mode is ScanMode.FIXED:
        return None
    kw = {"weights": config.uq_weights} if config.policy.startswith("auto3r") and config.uq_weights else {}
    return get_policy(config.policy, **kw)


def initial_order(config: ScanConfig, positions: np.ndarray, plan: int = 0) -> list[int]:
    """An active scan's candidates in the order its first views are taken: farthest points from
    first_view; with a ``plan`` (the pool's first cameras, ScanConfig.plan_size) the plan's own
    farthest-point order first, from first_view (-1: a plan view drawn from the seed) or the plan
    view nearest it, then the other candidates (taken only where views see nothing)."""
    pos = np.asarray(positions, np.float64)
    if not plan:
        return farthest_point_order(pos, first=first_view(config, len(pos)))
    if config.first_view < 0:
        first = first_view(config, plan)
    else:
        first = int(np.argmin(np.linalg.norm(pos[:plan] - pos[first_view(config, len(pos))], axis=1)))
    return farthest_point_order(pos[:plan], first=first) + [
        i for i in farthest_point_order(pos, first=first) if i >= plan]


def first_view(config: ScanConfig, n: int) -> int:
    """The candidate (of ``n``) the first views spread from: config.first_view, or -1 drawn from
    the seed (its own stream, so nothing else a seed draws changes)."""
    if config.first_view < 0:
        return int(np.random.default_rng([config.seed, 104729]).integers(n))
    if config.first_view >= n:
        raise ValueError(f"first_view {config.first_view}: this scan has only {n} candidates "
                         f"(use 0 to {n - 1}, or -1)")
    return config.first_view


def train_config(config: ScanConfig, iterations: int | None = None) -> TrainConfig:
    """The trainer's settings (``iterations``: another budget, a two-phase scan's provisional one)."""
    from .config import parse_stages
    config = config.resolved()
    until = config.preset.densify_until   # a fraction of the budget (0.5: INRIA)
    stages = parse_stages(config.stages)
    mcmc = MCMCStrategy(cap_max=config.cap_max or None)
    if stages:   # coarse-to-fine: the budget keeps relocating through the first half of the last stage
        mcmc = replace(mcmc, refine_until=max(mcmc.refine_until, int(round((1 + stages[-1][0]) / 2 * 30000))))
    return TrainConfig(iterations=iterations or config.iterations, seed=config.seed, init_points=config.init_points,
                       strategy=DefaultStrategy(max_gaussians=config.max_gaussians,
                                                densify_until=int(round(until * 30000))),
                       densify=config.densify.value, mcmc=mcmc, antialias=config.antialias is Switch.ON,
                       stages=stages, pose_refine=config.pose_refine is Switch.ON)


def run_scan(config: ScanConfig, setup: ScanSetup, capture: Capture, progress: Progress | None = None,
             should_stop: Callable[[], bool] | None = None, *, policy: Policy | None = None,
             store: ScanStore | None = None, resume: dict | None = None, extra: dict | None = None) -> ScanResult:
    """Scan with ``config`` from ``setup``'s cameras; ``capture(pool, i)`` renders a view of
    ``setup.world_camera(pool, i)`` (world units; the loop maps it into the scan frame).

    ``progress(info)`` gets dicts with ``stage`` "train" (every 5 % of the budget; ``trainer``
    is the live model) and "select" (each selection: the step record with every score).
    ``should_stop()`` ends the scan early (``cancelled``), as does :class:`CaptureCancelled`; a
    :class:`CaptureFailed` ends it with ``error``. Either way the result keeps the work so far.
    A candidate whose view sees nothing of the object (a flat object edge-on) is skipped, named in
    ``notes`` and metrics ``blind``; an object no candidate sees ends the scan with ``error``.
    ``policy`` overrides the configured one (benchmark oracles). ``store``: each captured view
    is saved at once and the scan state every ``config.checkpoint_every`` iterations, on a stop
    and at the end (with ``extra``, the front end's notes); ``resume``: a state
    ``store.load()`` read, to continue from.
    """
    config = config.validate().resolved()
    setup.check()
    config, notes = _fit_to_pool(config, setup)
    loop = _ScanLoop(config, setup, capture, policy if policy is not None else make_policy(config),
                     progress, should_stop, store, extra)
    loop.notes = notes
    return loop.run(resume)


def _fit_to_pool(config: ScanConfig, setup: ScanSetup) -> tuple[ScanConfig, list[str]]:
    """A robot pool smaller than the view budget: scan every reachable view, and say so; an active
    pool that is not the plan and the candidates (cameras removed or placed by hand) is chosen
    from without the plan, and that is said too."""
    n = len(setup.candidates)
    if config.mode is ScanMode.ACTIVE and config.plan_size and n != config.pool_size:
        return config, [f"{n} cameras are not the placed plan and candidates ({config.plan_size} and "
                        f"{config.candidates}): the views are chosen from all of them, without the plan"]
    if setup.robot is None or n >= config.views:
        return config, []
    fitted = replace(config, views=n, initial_views=min(config.initial_views, n))
    return fitted, [f"the arm reaches {n} of the {setup.robot.lattice} lattice poses: the scan takes those "
                    f"{n} views instead of {config.views}"]


class _NoMove(Exception):
    """No available candidate fits the robot budget or has a collision-free move."""


class _StopRule(Exception):
    """The quality estimate says the scan has enough views (config.stop_at / stop_gain)."""


class _NoneLeft(Exception):
    """Every candidate not yet captured sees nothing of the object (a flat object edge-on)."""


MAX_NAMED = 8   # a note names at most this many views


def _named(names: list[str]) -> str:
    more = len(names) - MAX_NAMED
    return ", ".join(names[:MAX_NAMED]) + (f", ... ({more} more)" if more > 0 else "")


def make_estimator(config: ScanConfig):
    """The quality estimator (None when config.estimate is off): measured on the validation views
    where the scan captures them, else the uncertainty model's prediction, where a stop rule
    without a calibration for the case fails here, with what to do."""
    if not config.estimate:
        return None
    if config.validation_count:
        return MeasuredEstimate()
    stop = bool(config.stop_at or config.stop_gain)
    try:
        from ..uncertainty.estimate import QualityEstimator, calibration_path
        est = QualityEstimator(config.uq_weights or None)
    except (ImportError, ValueError, OSError):   # a build without the uncertainty model: no estimate
        if stop:
            raise
        return None
    if est.calibration is None and stop:
        raise ValueError(f"the stop rule needs a PSNR calibration of the uncertainty model, and "
                         f"{calibration_path(config.uq_weights or None)} is missing or belongs to other weights: "
                         f"fit one with 'python -m auto3r.research calibrate', or scan without --stop-at / --stop-gain")
    rough = estimate_rough(est, config)
    if rough and stop:   # off its calibration the estimate is too far off to stop on (docs/results.md)
        raise ValueError(f"{rough}, so --stop-at / --stop-gain would end the views at the wrong time: scan "
                         f"without them, or fit a calibration for this case ('python -m auto3r.research calibrate')")
    return est


def estimate_rough(est, config: ScanConfig) -> str | None:
    """Why the estimate is only rough for this scan (no calibration, or one fitted on other
    cases), or None."""
    if est is None or isinstance(est, MeasuredEstimate):
        return None
    if est.calibration is None:
        return "the quality estimate has no calibration"
    c = config.resolved()
    return est.calibration.covers(c.layout.value, c.resolution, c.views)


def stop_reason(config: ScanConfig, steps: list[dict]) -> str | None:
    """Why the scan should add no more views after ``steps`` (their ``predicted_psnr_mean``), or None."""
    p = [s.get("predicted_psnr_mean") for s in steps]
    if not p or p[-1] is None:
        return None
    if config.stop_at and p[-1] >= config.stop_at:
        return f"the predicted PSNR {p[-1]:.2f} dB reached the target {config.stop_at:g} dB"
    half = steps[-1].get("views", 0) >= (config.views + 1) // 2   # the gain rule keeps half the budget
    if config.stop_gain and half and len(p) >= 3 and None not in p[-3:]:
        gain = (p[-1] - p[-3]) / 2
        if gain < config.stop_gain:
            return (f"the last two views added {gain:+.2f} dB of predicted PSNR each, below the "
                    f"{config.stop_gain:g} dB threshold")
    return None


class _ScanLoop:
    def __init__(self, config, setup, capture, policy, progress, should_stop, store, extra):
        self.config, self.setup, self.capture, self.policy = config, setup, capture, policy
        self.progress = progress or (lambda info: None)
        self.should_stop = should_stop or (lambda: False)
        self.store, self.extra = store, dict(extra or {})
        self.active = config.mode is ScanMode.ACTIVE
        if len(setup.candidates) < (config.views if self.active else 1):
            raise ValueError(f"{len(setup.candidates)} candidates cannot provide {config.views} views")
        # the plan (fixed mode's views) at the front of the pool, 0 where the pool is cameras of
        # another kind; with one, each plan view's cell takes one view (plan_cells)
        self.plan = config.plan_size if self.active and len(setup.candidates) == config.pool_size else 0
        self.cells = plan_cells([c.center for c in setup.candidates], setup.center, self.plan,
                                config.layout is Layout.HEMISPHERE) if self.plan else None
        # a two-phase scan (select_iterations): the views are chosen on a provisional reconstruction,
        # then a fresh one trains the whole budget on all of them ("select", then "final")
        self.phase = "select" if self.active and config.select_iterations else "final"
        self.schedule = (view_schedule(config.select_iterations or config.iterations, config.initial_views,
                                       config.views, warmup=config.warmup) if self.active else [])
        self.rng = np.random.default_rng(config.seed + 7919)
        self.trainer: Trainer | None = None
        self.test_views: list[View] = []
        self.captured: list[int] = []
        self.blind: list[tuple[int, int]] = []   # (candidate, selection step or -1: the first views) that saw nothing
        self.steps: list[dict] = []
        self.curve: list[dict] = []
        self.next_add = 0
        self.select_seconds = 0.0
        self.eval_seconds = 0.0
        self.seconds_before = 0.0   # wall time of the runs this one resumes
        self.t0 = time.perf_counter()
        self._setup_state = setup.state() if store is not None else None  # fixed for the whole scan
        self.view_names: list[str] = []     # the trainer's views in order (path mode adds frames)
        self.robot_log: list[list] = []     # the arm's moves: ["go", idx] / ["path", idx, names]
        self.notes: list[str] = []
        self.robot = None
        if setup.robot is not None:
            from .robot_scan import RobotScan
            self.robot = RobotScan(config, setup)
        if config.validation_count and not setup.validation_cameras:   # a setup made without them (resumed)
            config = self.config = replace(config, validation_views=0)
        self.estimator = make_estimator(config)
        self.measured = isinstance(self.estimator, MeasuredEstimate)   # on the validation views
        self.estimate_rough = estimate_rough(self.estimator, config)   # the panel says so beside the number
        self.val_views: list[View] = []
        self.probes = []
        if self.estimator is not None and not self.measured:
            from ..uncertainty.estimate import probe_cameras
            self.probes = probe_cameras(setup.candidates, setup.center)
        self.estimate_seconds = 0.0
        self.stopped_early: str | None = None   # the stop rule's reason
        self.stop_record: dict | None = None    # the step record at which it stopped

    def initial_indices(self) -> list[int]:
        """The order the first views are taken in: fixed mode every view (on the robot, the
        planned tour: the order the arm visits them fastest); active mode the whole farthest-point
        order from first_view, walked until initial_views of them see the object."""
        if not self.active:
            every = list(range(len(self.setup.candidates)))
            return self.robot.tour(every) if self.robot is not None else every
        pos = np.stack([c.center for c in self.setup.candidates])
        return initial_order(self.config, pos, self.plan)

    # --- views: from the store when a resumed scan has them, else captured (and stored) -------
    def _view(self, pool: Pool, idx: int) -> View:
        name = view_name(pool, idx)
        if self.store is not None and self.store.has_view(name):
            return self.store.load_view(name)
        view = self.setup.frame.view_to_local(self.capture(pool, idx))
        view.name = view.name or name
        if self.store is not None:
            self.store.save_view(view, name)
        return view

    def _capture(self, idx: int, robot_move: bool = True, step: int = -1) -> View | None:
        """Candidate ``idx``'s view, or None when it sees nothing of the object (a flat object
        edge-on, or outside the frame): then it is recorded in ``blind`` (selection ``step``,
        -1 for the first views) and never offered again."""
        if idx in self.captured or idx in self._blind_set():
            raise RuntimeError(f"candidate {idx} was already captured")
        view = self._view(Pool.CANDIDATE, idx)
        if view.alpha.max() < FG_MIN:
            self.blind.append((int(idx), int(step)))
            return None
        if self.robot is not None and robot_move:   # the arm's move there (after the capture succeeded)
            self.robot.go(idx, view_name(Pool.CANDIDATE, idx))
            self.robot_log.append(["go", idx])
        self.captured.append(idx)
        self.view_names.append(view_name(Pool.CANDIDATE, idx))
        return view

    def _blind_set(self) -> set[int]:
        return {i for i, _ in self.blind}

    def _taken(self) -> set[int]:
        """The candidates no selection may offer: captured, seen to be blind, and with a plan
        those outside every plan view's cell or in a cell a captured view took already."""
        taken = set(self.captured) | self._blind_set()
        if self.cells is not None:
            cell, inside = self.cells
            full = {int(cell[i]) for i in self.captured}
            taken |= {i for i in range(len(cell)) if not inside[i] or int(cell[i]) in full}
        return taken

    def _available(self) -> np.ndarray:
        """The candidates a selection may offer (see _taken)."""
        taken = self._taken()
        return np.array([i for i in range(len(self.setup.candidates)) if i not in taken], dtype=np.int64)

    def _few_seeing(self) -> None:
        """The note for a pool with fewer candidates that see the object than the view budget."""
        n, k = len(self.setup.candidates), len(self.captured)
        note = (f"only {k} of the {n} candidates see the object: the scan takes those {k} views instead of "
                f"{self.config.views}")
        if note not in self.notes:
            self.notes.append(note)

    def _nothing_seen(self) -> str:
        """Why an object no candidate sees is refused, and what to change (one line)."""
        n = len(self.setup.candidates)
        what = f"candidate sees the object: the views from all {n} candidates" if self.active else \
            f"view sees the object: all {n} views"
        return (f"no {what} are empty (camera distance {self.setup.world_distance:.4g}, object radius "
                f"{self.setup.world_radius:.4g}); check that the object renders (not hidden, not transparent) "
                f"and set a camera distance that frames it (0: fit)")

    def _blind_notes(self) -> list[str]:
        """One line naming the candidates that saw nothing, and one for such held-out views."""
        notes = []
        names = [view_name(Pool.CANDIDATE, i) for i in sorted(self._blind_set())]
        if names:
            one = len(names) == 1
            what = ("candidate" if self.active else "view") + ("" if one else "s")
            notes.append(f"{len(names)} {what} {'sees' if one else 'see'} nothing of the object (edge-on or "
                         f"outside the frame) and {'was' if one else 'were'} skipped: {_named(names)}")
        empty = [v.name or view_name(Pool.TEST, i) for i, v in enumerate(self.test_views) if v.alpha.max() < FG_MIN]
        if empty:
            one = len(empty) == 1
            notes.append(f"{len(empty)} held-out view{'' if one else 's'} {'sees' if one else 'see'} nothing of the "
                         f"object (edge-on or outside the frame): {_named(empty)}; {'it is' if one else 'they are'} "
                         f"scored on the background alone (stray Gaussians)")
        return notes

    # --- the state (checkpoint.pt) -------------------------------------------------------------
    def _loop_state(self) -> dict:
        return {"config": self.config.to_dict(), "setup": self._setup_state, "extra": self.extra,
                "captured": list(self.captured), "view_names": list(self.view_names),
                "blind": [list(b) for b in self.blind],
                "robot_log": list(self.robot_log), "notes": list(self.notes),
                "path_cameras": [c.to_dict() for c in self.setup.path_cameras],
                "steps": list(self.steps), "curve": list(self.curve), "next_add": self.next_add,
                "rng": self.rng.bit_generator.state, "select_seconds": self.select_seconds,
                "eval_seconds": self.eval_seconds, "estimate_seconds": self.estimate_seconds,
                "stopped_early": self.stopped_early, "stop_record": self.stop_record, "seconds": self.seconds(),
                "phase": self.phase, "completed": False}

    def _state(self) -> dict:
        return {**self._loop_state(), "trainer": self.trainer.state() if self.trainer is not None else None}

    def _save(self, **changes) -> None:
        if self.store is not None:
            self.store.save({**self._state(), **changes})

    def _waiting(self, waiting: bool) -> None:
        """Tell the store the trainer is idle (a capture is running), so a stop signal that a
        long render holds up can still save the Gaussians (ScanStore.emergency_asset)."""
        if self.store is not None:
            self.store.waiting = self if waiting else None

    def _restore(self, st: dict) -> bool:
        """Continue from a saved state; False when it saved no training (start over, views reused)."""
        self._held_out()
        ts = st.get("trainer")
        if ts is None:
            return False
        self._set_captures(st)
        self.setup.path_cameras[:] = [Camera.from_dict(c) for c in st.get("path_cameras", [])]
        if self.robot is not None:   # plans are deterministic: the trajectory so far, again
            self._replay_robot(st.get("robot_log", []))
        views = [self.store.load_view(n) for n in self.view_names]  # the trainer's order
        self.phase = st.get("phase", "final")
        self.trainer = Trainer(train_config(self.config, self.budget), self.setup.box_min, self.setup.box_max,
                               self.setup.extent, views)
        self.trainer.load_state(ts)
        self.steps, self.curve, self.next_add = list(st["steps"]), list(st["curve"]), int(st["next_add"])
        self.rng.bit_generator.state = st["rng"]
        self.select_seconds, self.eval_seconds = st["select_seconds"], st["eval_seconds"]
        self.estimate_seconds, self.stopped_early = st.get("estimate_seconds", 0.0), st.get("stopped_early")
        self.stop_record = st.get("stop_record")
        self.notes += [n for n in st.get("notes", []) if n not in self.notes]
        self.seconds_before = st["seconds"]
        return True

    def _set_captures(self, st: dict) -> None:
        """The captured candidates, blind ones and trainer view names of a loop state."""
        self.captured = [int(i) for i in st["captured"]]
        self.blind = [(int(i), int(s)) for i, s in st.get("blind", [])]
        self.view_names = list(st.get("view_names") or [view_name(Pool.CANDIDATE, i) for i in self.captured])

    def _replay_robot(self, log: list) -> None:
        for entry in log:
            if entry[0] == "go":
                self.robot.go(int(entry[1]), view_name(Pool.CANDIDATE, int(entry[1])))
            else:
                _, idx, names = entry
                opt = next(o for o in self.robot.path_options([int(idx)], self.setup.candidates[0], self.setup.frame))
                self.robot.take_path(opt, names)
        self.robot_log = [list(e) for e in log]

    def seconds(self) -> float:
        return self.seconds_before + time.perf_counter() - self.t0

    def _evaluate(self, rec: dict) -> None:
        t0 = time.perf_counter()
        m, _ = evaluate(self.trainer, self.test_views)
        self.eval_seconds += time.perf_counter() - t0
        rec.update(psnr_mean=m["psnr_mean"], psnr_worst5=m["psnr_worst5"], ssim_mean=m["ssim_mean"])

    def _estimate(self) -> dict:
        """The predicted held-out quality of the current Gaussians ({} without an estimator)."""
        if self.estimator is None or self.trainer is None:
            return {}
        t0 = time.perf_counter()
        if self.measured:
            est = self.estimator.estimate(self.trainer, self.val_views)
        else:
            est = self.estimator.estimate(self.trainer, self.probes, self.config.resolution,
                                          self.config.layout.value)
        self.estimate_seconds += time.perf_counter() - t0
        return {**est, "estimate_rough": self.estimate_rough} if self.estimate_rough else est

    def _select_and_add(self, step: int) -> int:
        """One selection: the views it adds (``views_per_step``), as schedule slots used."""
        tr = self.trainer
        before = self._loop_state()     # what a stop during this selection goes back to
        rec = {"step": step, "iteration": tr.step, "views": len(tr.views)}
        try:
            if self.config.eval_each_step and self.test_views:
                self._evaluate(rec)
            rec.update(self._estimate())
            why = stop_reason(self.config, self.steps + [rec])
            if why is not None:
                self.stop_record = {**rec, "stopped": why}
                self.progress({"stage": "stop", **self.stop_record})
                raise _StopRule(why)
            dt_all, cache = 0.0, {}   # the captured views' renders, once per step (see SelectionContext)
            while True:   # a pick that sees nothing is left out and the step selects again
                available = self._available()
                if not len(available):
                    raise _NoneLeft()
                ctx = SelectionContext(tr, self.setup.candidates, available, list(self.captured), tr.step, step,
                                       self.rng, self.setup.center, self.should_stop, self.setup.radius, cache)
                if self.robot is not None and self.robot.path_frames:
                    self._take_path(ctx, rec, before)
                    return 1
                idx, scores, dt = select(self.policy, ctx)
                dt_all += dt
                if self.robot is not None:
                    adjusted = self.robot.adjust(available, scores, rec)
                    if not np.isfinite(adjusted).any():
                        raise _NoMove()
                    idx = int(available[int(np.argmax(adjusted))])
                t0 = time.perf_counter()
                if self.store is not None:  # a render may take long: nothing trained is lost meanwhile
                    self.store.save({**before, "trainer": tr.state()})
                self._waiting(True)
                try:
                    view = self._capture(idx, step=step)
                finally:
                    self._waiting(False)
                if view is not None:
                    break
                before = self._loop_state()   # a stop from here on resumes with this pick left out
            views = [view] + self._more_picks(available, scores, min(self.config.views_per_step,
                                                                      len(self.schedule) - step) - 1, step)
        except BaseException:
            self.rng.bit_generator.state = before["rng"]   # a resumed scan selects again, identically
            self._set_captures(before)   # the step is taken whole or not at all
            raise
        for v in views:
            tr.add_view(v)
        blind = [i for i, s in self.blind if s == step]
        if blind:
            rec["blind"] = blind
        rec.update(selected=idx, selection_ms=dt_all * 1e3, ms_per_candidate=dt * 1e3 / len(available),
                   capture_ms=(time.perf_counter() - t0) * 1e3,
                   scores={int(i): float(s) for i, s in zip(available, scores)})
        if len(views) > 1:
            rec["batch"] = self.captured[-len(views):]
        self.steps.append(rec)
        self.progress({"stage": "select", **rec})
        return len(views)

    def _more_picks(self, available: np.ndarray, scores: np.ndarray, k: int, step: int) -> list[View]:
        """Up to ``k`` more views from one selection's scores (``views_per_step``): each next pick
        the best score after damping the candidates near this step's earlier picks by the view-
        spacing factor (the scores shifted to start at 0 first, so it damps whatever their sign)."""
        if k <= 0:
            return []
        s = np.asarray(scores, np.float64)
        ok = np.isfinite(s)
        s = np.where(ok, s - (s[ok].min() if ok.any() else 0.0) + 1e-12, -np.inf)
        centers = [self.setup.candidates[j].center for j in available]
        first, views = len(self.captured) - 1, []   # this step's first pick is captured already
        self._waiting(True)
        try:
            while len(views) < k:
                taken = self._taken()
                damp = spacing(centers, [self.setup.candidates[j].center for j in self.captured[first:]],
                               self.setup.center, SPACING_DEG)
                adj = np.where(np.isin(available, list(taken)), -np.inf, s * damp)
                if not np.isfinite(adj).any():
                    break
                v = self._capture(int(available[int(np.argmax(adj))]), step=step)
                if v is not None:
                    views.append(v)
        finally:
            self._waiting(False)
        return views

    def _take_path(self, ctx: SelectionContext, rec: dict, before: dict) -> None:
        """Path mode: score the candidate paths by their frames, move along the best capturing them."""
        tr, setup, n_frames = self.trainer, self.setup, self.robot.path_frames
        options = self.robot.path_options(ctx.available, setup.candidates[0], setup.frame)
        if not options:
            raise _NoMove()
        frames = [c for o in options for c in o["cameras"]]
        # what the scan has seen: the captured views and the frames taken along earlier paths
        cams = frames + [setup.candidates[j] for j in self.captured] + list(setup.path_cameras)
        fctx = SelectionContext(tr, cams, np.arange(len(frames)), list(range(len(frames), len(cams))), tr.step,
                                ctx.step, self.rng, setup.center, self.should_stop, setup.radius, sequence=n_frames)
        _, fscores, dt = select(self.policy, fctx)
        path_scores = np.array([np.mean(fscores[k * n_frames:(k + 1) * n_frames]) for k in range(len(options))])
        if self.robot.travel > 0:
            lo, hi = path_scores.min(), path_scores.max()
            t = np.array([o["seconds"] for o in options])
            path_scores = ((path_scores - lo) / max(hi - lo, 1e-12) + 1e-6) / (1.0 + t / self.robot.travel)
        best = options[int(np.argmax(path_scores))]
        idx = best["index"]
        t0 = time.perf_counter()
        if self.store is not None:
            self.store.save({**before, "trainer": tr.state()})
        names, views = [], []
        n_names, n_paths, n_captured = len(self.view_names), len(setup.path_cameras), len(self.captured)
        n_blind = len(self.blind)
        self._waiting(True)
        try:
            begin = getattr(self.capture, "begin_path", None)   # a live arm: the frames are grabbed as it moves
            if begin is not None:
                begin(self.robot.robot.joints[idx], [t / max(best["seconds"], 1e-9) for t in best["times"][:-1]],
                      best["joints"][:-1])
            for k, cam in enumerate(best["cameras"]):
                if k == n_frames - 1:           # the last frame is the candidate itself (None: it sees nothing,
                    v = self._capture(idx, robot_move=False, step=ctx.step)   # the frames on the way are kept)
                    if v is not None:
                        views.append(v)
                    names.append(view_name(Pool.CANDIDATE, idx))
                    continue
                j = len(setup.path_cameras)
                setup.path_cameras.append(cam)
                v = self._view(Pool.PATH, j)
                views.append(v)
                names.append(view_name(Pool.PATH, j))
                self.view_names.append(names[-1])
        except BaseException:   # the path is taken whole or not at all
            del self.view_names[n_names:], setup.path_cameras[n_paths:], self.captured[n_captured:]
            del self.blind[n_blind:]
            raise
        finally:
            self._waiting(False)
        self.robot.take_path(best, names)
        self.robot_log.append(["path", idx, names])
        for v in views:
            tr.add_view(v)
        if len(self.blind) > n_blind:
            rec["blind"] = [idx]
        rec.update(selected=idx, path_frames=names, selection_ms=dt * 1e3,
                   ms_per_candidate=dt * 1e3 / max(1, len(frames)), capture_ms=(time.perf_counter() - t0) * 1e3,
                   path_scores={int(o["index"]): float(s) for o, s in zip(options, path_scores)},
                   move_seconds={int(o["index"]): float(o["seconds"]) for o in options})
        self.steps.append(rec)
        self.progress({"stage": "select", **rec})

    @property
    def budget(self) -> int:
        """The current reconstruction's iterations (the provisional one's while views are chosen)."""
        return self.config.select_iterations if self.phase == "select" else self.config.iterations

    def _after_step(self, info: dict) -> None:
        tr, c = self.trainer, self.config
        iters = self.budget
        if tr.step % max(1, iters // 20) == 0 or tr.step == iters:
            self.progress({"stage": "train", "step": tr.step, "iterations": iters, "loss": info.get("loss"),
                           "gaussians": len(tr.gaussians), "views": len(tr.views),
                           "seconds": self.seconds(), "trainer": tr})
        if c.eval_every and tr.step % c.eval_every == 0 and tr.step < iters and self.test_views:
            rec = {"iteration": tr.step, "views": len(tr.views)}
            self._evaluate(rec)
            rec.update(train_seconds=tr.seconds, gaussians=len(tr.gaussians))
            self.curve.append(rec)
        if c.checkpoint_every and tr.step % c.checkpoint_every == 0 and tr.step < iters:
            self._save()

    def _train(self) -> bool:
        """Train to the budget, adding views on the schedule; False when cancelled. A two-phase
        scan then trains a fresh reconstruction on every view, for the whole budget."""
        if not self._train_phase():
            return False
        if self.phase == "select":
            self._final_phase()
            return self._train_phase()
        return True

    def _final_phase(self) -> None:
        """The views are chosen: a fresh reconstruction of all of them (the provisional one's
        views, in its order) trains the whole budget, as a fixed scan of those views would."""
        self.next_add = len(self.schedule)
        views = list(self.trainer.views)
        self.phase = "final"
        self.trainer = Trainer(train_config(self.config), self.setup.box_min, self.setup.box_max,
                               self.setup.extent, views)
        self.progress({"stage": "info", "message": f"{len(views)} views chosen on a provisional reconstruction; "
                                                   f"training a fresh one on them for {self.config.iterations} "
                                                   f"iterations"})
        self._save()

    def _train_phase(self) -> bool:
        tr = self.trainer
        while tr.step < self.budget:
            if self.phase == "select" and self.next_add >= len(self.schedule):
                break                   # every view is chosen: the provisional reconstruction has done its part
            if self.should_stop():
                return False
            if self.next_add < len(self.schedule) and tr.step >= self.schedule[self.next_add]:
                ts, added = time.perf_counter(), 1
                try:
                    added = self._select_and_add(self.next_add)
                except SelectionCancelled:  # cancelled while the policy was scoring
                    return False
                except _StopRule as e:      # enough views: train the rest of the budget on them
                    self.stopped_early = str(e)
                    self.notes.append(f"no view was added after {len(self.captured)}: {e}")
                    self.next_add = len(self.schedule)
                    continue
                except _NoneLeft:           # no candidate left that sees the object
                    self._few_seeing()
                    self.next_add = len(self.schedule)
                    continue
                except _NoMove:             # the robot budget is spent, or nothing is reachable
                    self.notes.append(f"no view was added after {len(self.captured)}: "
                                      + ("the robot-seconds budget is spent" if self.robot.budget
                                         else "no remaining view is reachable by a collision-free move"))
                    self.next_add = len(self.schedule)
                    continue
                finally:
                    self.select_seconds += time.perf_counter() - ts
                self.next_add += added
                continue
            self._after_step(tr.train_step())
        return True

    def _start(self) -> None:
        """A fresh scan: the held-out views, the first views, a new trainer."""
        self.captured, self.blind = [], []
        self._save()                    # a scan killed from here on can be resumed
        self._held_out()
        views, want = [], self.config.initial_views if self.active else len(self.setup.candidates)
        for i in self.initial_indices():   # views that see nothing are skipped (a flat object edge-on)
            if len(views) >= want:
                break
            if self.should_stop():
                raise CaptureCancelled()
            view = self._capture(i)
            if view is not None:
                views.append(view)
        if not views:
            raise CaptureFailed(self._nothing_seen())
        if self.active and len(views) < want:
            self._few_seeing()
        if self.should_stop():
            raise CaptureCancelled()
        self.trainer = Trainer(train_config(self.config, self.budget), self.setup.box_min, self.setup.box_max,
                               self.setup.extent, views)

    def _held_out(self) -> None:
        """Capture (or load) the test views and, for a measured estimate, the validation views."""
        self.test_views, self.val_views = [], []
        n_val = len(self.setup.validation_cameras) if self.measured else 0
        for pool, n, out in ((Pool.TEST, len(self.setup.test_cameras), self.test_views),
                             (Pool.VALIDATION, n_val, self.val_views)):
            for i in range(n):
                if self.should_stop():
                    raise CaptureCancelled()
                out.append(self._view(pool, i))
        # a validation view that sees nothing would score the background alone (near the PSNR
        # ceiling) and lift the estimate: it is left out, and said
        blind = [v.name or view_name(Pool.VALIDATION, i) for i, v in enumerate(self.val_views)
                 if v.alpha.max() < FG_MIN]
        if blind:
            self.val_views = [v for v in self.val_views if v.alpha.max() >= FG_MIN]
            note = (f"{len(blind)} validation view(s) see nothing of the object and are left out of the estimate: "
                    f"{_named(blind)}")
            if note not in self.notes:
                self.notes.append(note)

    def run(self, resume: dict | None = None) -> ScanResult:
        cancelled, error = False, None
        try:
            if resume is None or not self._restore(resume):
                self._start()
            cancelled = not self._train()
        except CaptureCancelled:
            cancelled = True
        except CaptureFailed as e:
            error = str(e)
        done = not cancelled and error is None
        self._save(completed=done, stopped=None if done else ("cancelled" if cancelled else error))
        return self._result(cancelled, error)

    def _result(self, cancelled: bool, error: str | None) -> ScanResult:
        tr, c = self.trainer, self.config
        metrics, renders = (evaluate(tr, self.test_views) if tr is not None and self.test_views else ({}, []))
        metrics.update(views=len(self.captured), iterations=tr.step if tr else 0, seconds=self.seconds(),
                       train_seconds=tr.seconds if tr else 0.0, selection_seconds=self.select_seconds,
                       gaussians=len(tr.gaussians) if tr else 0,
                       completed=tr is not None and tr.step >= c.iterations and not cancelled and not error,
                       nan_recoveries=tr.recoveries if tr else 0, device=str(tr.device) if tr else None,
                       policy=self.policy.name if self.policy is not None else None,
                       mode=c.mode.value, schedule=self.schedule, stopped_early=self.stopped_early,
                       stop_record=self.stop_record, blind=sorted(self._blind_set()))
        if tr is not None and self.estimator is not None and not cancelled:   # a cancel returns at once
            metrics.update(self._estimate(), estimate_seconds=self.estimate_seconds)
        trajectory = None
        if self.robot is not None:
            trajectory = self.robot.trajectory()
            metrics.update(self.robot.metrics(), frames=len(self.view_names))
        if tr is not None and tr.poses is not None:   # world millimetres (metres in the robot layout)
            metrics["pose_refinement"] = tr.poses.summary(self.setup.frame.scale * 1000.0)
        notes = self.notes + self._blind_notes()
        if notes:
            metrics["notes"] = notes
        keys = ("iteration", "views", "psnr_mean", "psnr_worst5", "predicted_psnr_mean")
        stops = [self.stop_record] if self.stop_record else []
        curve = sorted([{k: s.get(k) for k in keys} for s in self.steps + stops] + self.curve,
                       key=lambda r: r["iteration"])
        if metrics.get("psnr_mean") is not None:
            curve.append({"iteration": tr.step, "views": len(tr.views), "psnr_mean": metrics["psnr_mean"],
                          "psnr_worst5": metrics["psnr_worst5"], "train_seconds": tr.seconds,
                          "predicted_psnr_mean": metrics.get("predicted_psnr_mean"),
                          "gaussians": len(tr.gaussians)})
        return ScanResult(c, self.setup, tr, self.test_views, metrics, renders, curve, list(self.captured),
                          self.steps, cancelled, error, list(self.view_names), trajectory, notes)
