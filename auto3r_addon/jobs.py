"""The scan job behind the UI: torch in a worker thread, bpy on the main thread only.

::

    worker thread (no bpy)                     main thread (bpy)
    ---------------------                      -----------------
    ActiveScan.run()                            pump()  <- bpy.app.timers, or by hand in tests
      capture(i) --- Request ---> requests -->    renders it (Cycles, capture scene), replies
                 <-- View ------- reply     <--
      progress(info) ---------> updates    -->    progress props, marker colours, capture
      live Gaussians (numpy) -> updates    -->    marks, the live Gaussian object, redraw
      should_stop() <- threading.Event  <-- cancel()
      writes asset.ply/.splat, captures,
      metrics.json (pure Python)  ---- done -->   final Gaussian object, clean-up

In ``bpy.app.background`` the scan blocks: the same worker thread runs and the main thread
serves it until the end (``blocking`` mode). ``inline`` mode runs the very same worker function
on the main thread instead: its capture callback renders directly and each update is applied
as it is posted.

Captures are rendered in a private scene (``Auto3R Capture``) that links the target object, so
the artist's scene keeps its render settings, world, camera and compositor. Every datablock is
looked up by name when used, never held across timer ticks (undo invalidates references).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
import math
import os
from pathlib import Path
import queue
import tempfile
import threading
import time
import traceback
import uuid

import bpy
import numpy as np

from ..core.fileio import OutputError, ensure_writable_dir
from . import candidates as C
from . import exports

CAPTURE_SCENE = "Auto3R Capture"
TARGET_TAG = "auto3r_scan_target"
GAUSSIANS_SUFFIX = " Gaussians"
RESULT_TAG = "auto3r_scan_of"
POLL_S = 0.05                      # worker's wait granularity on a capture reply (cancel latency)

# quality preset -> (resolution px, iterations, Cycles samples)
PRESETS = {
    "PREVIEW": (64, 1000, 8),
    "STANDARD": (128, 3000, 16),
    "HIGH": (256, 10000, 64),
}
# UI method -> policy name in core.policies (the registry decides what exists)
METHODS = {"AUTO3R": "auto3r", "FISHERRF": "fisherrf", "RANDOM": "random", "COVERAGE": "coverage"}
FALLBACK_POLICY = "coverage"


class ScanError(RuntimeError):
    """A problem the user must fix; the message says what to do."""


class ScanCancelled(Exception):
    pass


@dataclass
class ScanParams:
    """Everything a scan needs, independent of the UI (``params_from_settings`` fills it)."""
    out: str
    views: int = 20
    candidates: int = 64
    layout: str = "sphere"            # "sphere" or "hemisphere"
    distance: float = 0.0             # candidate radius (camera distance); 0 = auto from the bounds
    resolution: int = 128
    iterations: int = 3000
    samples: int = 16
    policy: str = "coverage"
    eval_views: int = 16
    initial_views: int = 4
    seed: int = 0
    init_points: int = 5000
    hdri: str = "courtyard"
    live_every: int = 300             # live Gaussian object update every this many iterations

    def validate(self):
        checks = [(self.views >= 1, "the view budget must be at least 1"),
                  (self.candidates >= self.views, f"{self.candidates} candidates cannot provide "
                   f"{self.views} views: raise the candidate count or lower the view budget"),
                  (1 <= self.initial_views <= self.views, "initial views must be between 1 and the view budget"),
                  (self.resolution >= 16, "resolution must be at least 16 px"),
                  (self.iterations >= 1, "iterations must be at least 1"),
                  (self.samples >= 1, "render samples must be at least 1"),
                  (self.eval_views >= 0, "held-out views must be >= 0"),
                  (self.layout in ("sphere", "hemisphere"), "layout must be sphere or hemisphere"),
                  (self.distance >= 0 and math.isfinite(self.distance), "the candidate radius must be >= 0")]
        for ok, msg in checks:
            if not ok:
                raise ScanError(msg)
        from ..core.active import view_schedule  # torch is imported when a scan starts, not on load
        try:
            view_schedule(self.iterations, self.initial_views, self.views)
        except ValueError as e:
            raise ScanError(str(e).replace("--iterations", "the iterations")) from None


def resolve_policy(method: str) -> tuple[str, str | None]:
    """(policy name, note): a UI method whose policy is not registered falls back to coverage."""
    from ..core.policies import available_policies
    name = METHODS.get(method, method.lower())
    avail = available_policies()
    if name in avail:
        return name, None
    return FALLBACK_POLICY, (f"the {method.title()} policy is not available in this build; "
                             f"using {FALLBACK_POLICY}")


def output_dir(path: str) -> str:
    """Absolute output folder; '//' paths in an unsaved file go to the temporary folder."""
    if path.startswith("//") and not bpy.data.filepath:
        return os.path.join(tempfile.gettempdir(), path[2:] or "auto3r_scan")
    return os.path.abspath(bpy.path.abspath(path))


def params_from_settings(settings) -> tuple[ScanParams, str | None]:
    """(ScanParams from ``scene.auto3r``, note about a policy fallback or None)."""
    if settings.quality == "CUSTOM":
        res, iters, spp = settings.resolution, settings.iterations, settings.samples
    else:
        res, iters, spp = PRESETS[settings.quality]
    policy, note = resolve_policy(settings.method)
    p = ScanParams(out=output_dir(settings.output_dir), views=settings.views, candidates=settings.candidates,
                   layout=settings.layout.lower(), distance=0.0 if settings.auto_radius else settings.radius,
                   resolution=res, iterations=iters, samples=spp, policy=policy,
                   eval_views=settings.eval_views, seed=settings.seed,
                   live_every=max(1, settings.live_every))
    return p, note


# --- the target ---------------------------------------------------------------------------

def check_target(obj) -> None:
    """ScanError unless ``obj`` is a mesh object with a surface."""
    from .scene import object_bounds
    if obj is None:
        raise ScanError("no target: select a mesh object (or set Target in the Auto3R panel)")
    if obj.type != 'MESH':
        raise ScanError(f"{obj.name!r} is a {obj.type.lower()} object, not a mesh; select a mesh object")
    try:
        object_bounds(obj)
    except ValueError as e:
        raise ScanError(str(e)) from None
    mesh = obj.data
    if len(mesh.polygons) == 0:
        raise ScanError(f"{obj.name!r} has no faces (points or wires only); a scan needs a surface mesh")


def target_geometry(obj):
    """(centre, bounding radius, box min, box max) of the evaluated object in world space."""
    from .scene import evaluated_world_vertices, object_bounds
    center, radius = object_bounds(obj)
    verts = evaluated_world_vertices(obj)
    pad = 0.02 * radius
    return center, radius, verts.min(0) - pad, verts.max(0) + pad


def place_candidates(scene, obj, params: ScanParams) -> list:
    """Candidate cameras around ``obj`` (replacing any previous ones); returns the camera objects."""
    check_target(obj)
    center, radius, _, _ = target_geometry(obj)
    distance = params.distance or C.auto_distance(radius)
    if distance <= radius:
        raise ScanError(f"candidate radius {distance:.3g} is inside the object (bounding radius "
                        f"{radius:.3g}); use a larger radius or Auto")
    objs = C.place(scene, center, distance, params.candidates, params.layout, object_radius=radius)
    bpy.data.collections[C.COLLECTION]["auto3r_target"] = obj.name
    return objs


def _needs_placing(objs, obj, params: ScanParams) -> bool:
    """Place (again) unless the existing candidates match the target, count, layout and radius.
    Cameras the artist moved by hand are kept."""
    coll = bpy.data.collections.get(C.COLLECTION)
    if not objs or coll is None or len(objs) != params.candidates:
        return True
    if coll.get("auto3r_target") != obj.name or coll.get("auto3r_layout") != params.layout:
        return True
    return bool(params.distance) and not math.isclose(coll.get("auto3r_distance", 0.0), params.distance,
                                                      rel_tol=1e-6)


# --- the job ------------------------------------------------------------------------------

@dataclass
class Request:
    kind: str                   # "cand" or "eval"
    index: int
    done: threading.Event = field(default_factory=threading.Event)
    view: object = None
    error: str | None = None


@dataclass
class Plan:
    """What the worker gets: plain data, no bpy."""
    params: ScanParams
    cameras: list               # core Camera per candidate
    eval_cameras: list
    box_min: np.ndarray
    box_max: np.ndarray
    center: np.ndarray
    extent: float
    object_name: str


_current: "ScanJob | None" = None
_last: dict = {}                # scene name -> the last finished ScanJob (for Export Captures)


def current() -> "ScanJob | None":
    """The running scan job, if any (one at a time)."""
    return _current if _current is not None and _current.running else None


def last_job(scene_name: str) -> "ScanJob | None":
    return _last.get(scene_name)


class ScanJob:
    """One scan of one object. Create with :func:`start_scan`."""

    def __init__(self, scene, obj, params: ScanParams):
        params.validate()
        check_target(obj)
        try:
            ensure_writable_dir(params.out)
        except OutputError as e:
            raise ScanError(str(e).replace("choose another --out", "choose another Output Folder")) from None
        self.params = params
        self.scene_name = scene.name
        self.target_name = obj.name
        self.gaussians_name = obj.name + GAUSSIANS_SUFFIX
        self.tag = uuid.uuid4().hex
        self.requests: queue.Queue = queue.Queue()
        self.updates: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self.thread: threading.Thread | None = None
        self.threaded = False
        self.mode = ""
        self.running = False
        self.state = "IDLE"      # RUNNING, DONE, CANCELLED, ERROR
        self.message = ""
        self.error: str | None = None
        self.progress = {"stage": "setup", "iteration": 0, "iterations": params.iterations, "views": 0,
                         "step": 0, "psnr": None}
        self.captured: list[int] = []
        self.views: list = []              # captured training views (core View), capture order
        self.eval_views: list = []
        self.result: dict | None = None
        self.score_range = (0.0, 0.0)
        self.t0 = time.perf_counter()
        self.t_end: float | None = None
        self._capture_stage = None
        self._timer = None
        self.live_updates = 0
        self.files: list[str] = []

        objs = C.candidate_objects(scene)
        if _needs_placing(objs, obj, params):
            objs = place_candidates(scene, obj, params)
        center, radius, box_min, box_max = target_geometry(obj)
        try:
            self._setup_capture(scene, obj)
        except (RuntimeError, ValueError) as e:
            self._teardown_capture()
            raise ScanError(f"could not set up the capture scene: {e}") from None
        cap = self._capture_stage
        cams = C.cameras_from_objects(objs, cap.capturer.camera)
        from ..core import viewpoints as VP
        from ..core.cameras import look_at
        dist = float(np.median([np.linalg.norm(c.center - center) for c in cams]))
        for c in cams:
            if np.linalg.norm(c.center - center) <= radius:
                self._teardown_capture()
                raise ScanError(f"candidate camera at {np.round(c.center, 3).tolist()} is inside the "
                                f"object's bounding sphere; place the candidates again")
        evals = [cap.capturer.camera(look_at(center + dist * d, center))
                 for d in VP.test_directions(params.eval_views, params.layout)] if params.eval_views else []
        self.plan = Plan(params, cams, evals, box_min, box_max, center, 1.1 * dist, obj.name)
        self.candidate_names = [o.name for o in objs]
        obj[TARGET_TAG] = self.tag
        C.reset_marks()

    # === main thread ===========================================================================
    def _setup_capture(self, scene, obj):
        from .capture import BlenderCapturer, RenderSettings
        cs = bpy.data.scenes.get(CAPTURE_SCENE)
        if cs is not None:
            bpy.data.scenes.remove(cs)
        cs = bpy.data.scenes.new(CAPTURE_SCENE)
        cs.collection.objects.link(obj)
        settings = RenderSettings(resolution=self.params.resolution, samples=self.params.samples,
                                  hdri=self.params.hdri, seed=self.params.seed)

        class Stage:
            pass
        stage = Stage()
        stage.scene_name = cs.name
        stage.capturer = BlenderCapturer(cs, settings)
        self._capture_stage = stage

    def _teardown_capture(self):
        stage, self._capture_stage = self._capture_stage, None
        if stage is None:
            return
        cs = bpy.data.scenes.get(stage.scene_name)
        if cs is not None:
            # turning persistent data off frees the Cycles session kept between captures, so no
            # render engine outlives the scene (and its pointers into it)
            cs.render.use_persistent_data = False
        try:
            stage.capturer.close()
        except Exception:  # noqa: BLE001 - clean-up must go on
            traceback.print_exc()
        cs = bpy.data.scenes.get(stage.scene_name)
        if cs is not None:
            bpy.data.scenes.remove(cs)
        from .capture import WORLD_NAME
        world = bpy.data.worlds.get(WORLD_NAME)
        if world is not None and world.users == 0:
            bpy.data.worlds.remove(world)

    def find_target(self):
        """The target in the artist's scene, found by its tag (renamed is fine) or, when an undo
        dropped the tag, by its name; None if it was deleted."""
        scene = bpy.data.scenes.get(self.scene_name)
        if scene is None:
            return None
        for o in scene.objects:
            if o.get(TARGET_TAG) == self.tag:
                self.target_name = o.name
                return o
        obj = scene.objects.get(self.target_name)
        if obj is not None and obj.type == 'MESH' and TARGET_TAG not in obj:
            obj[TARGET_TAG] = self.tag
            return obj
        return None

    def rebind_after_undo(self):
        """Undo/redo re-creates every datablock: drop the capturer's references (without using
        them) and build the capture scene again; a capture in flight is simply retried."""
        stage, self._capture_stage = self._capture_stage, None
        if stage is not None:
            stage.capturer.__dict__.update(scene=None, camera_object=None, world=None, compositor=None)
        obj = self.find_target()
        scene = bpy.data.scenes.get(self.scene_name)
        if obj is None or scene is None:
            return  # the next capture reports the target as deleted
        self._setup_capture(scene, obj)

    def _render(self, kind: str, index: int):
        """Render one requested view on the main thread (raises ScanError on a problem)."""
        if self.find_target() is None:
            raise ScanError(f"the target object {self.target_name!r} was deleted during the scan; "
                            f"stopped (the partial asset is kept)")
        stage = self._capture_stage
        if stage is None or bpy.data.scenes.get(stage.scene_name) is None:
            raise ScanError("the capture scene was removed during the scan (undo?); stopped")
        cam = self.plan.cameras[index] if kind == "cand" else self.plan.eval_cameras[index]
        try:
            view = stage.capturer.capture(cam, f"{kind}_{index:03d}")
        except (RuntimeError, ReferenceError) as e:
            raise ScanError(f"capture failed: {e}") from None
        if kind == "cand":
            if view.alpha.max() < 0.5:
                raise ScanError(f"candidate {index} does not see the object; place the candidates again")
            self.captured.append(index)
            self.views.append(view)
            C.mark_captured(index, len(self.captured))
        else:
            self.eval_views.append(view)
        return view

    def _serve(self, req: Request):
        try:
            if self._stop.is_set():
                req.error = "cancelled"
            else:
                req.view = self._render(req.kind, req.index)
        except ScanError as e:
            req.error = str(e)
        except Exception as e:  # noqa: BLE001 - reported to the worker, which stops cleanly
            traceback.print_exc()
            req.error = f"capture failed: {type(e).__name__}: {e}"
        req.done.set()

    def pump(self, max_requests: int = 1) -> bool:
        """Main-thread step: serve capture requests, apply updates, redraw. True while running."""
        for _ in range(max_requests):
            if _render_busy():  # the artist is rendering (F12): serve the capture later
                break
            try:
                req = self.requests.get_nowait()
            except queue.Empty:
                break
            self._serve(req)
        self._apply_updates()
        return self.running

    def _tick(self):
        try:
            running = self.pump()
        except Exception:  # noqa: BLE001 - a timer must never die silently
            traceback.print_exc()
            running = self.running
        if not running:
            return None
        return 0.05 if not self.requests.empty() else 0.1

    def _apply_updates(self):
        changed = False
        while True:
            try:
                kind, payload = self.updates.get_nowait()
            except queue.Empty:
                break
            changed = True
            if kind == "progress":
                self.progress.update(payload)
            elif kind == "message":
                self.message = payload
            elif kind == "scores":
                step, scores = payload
                self.score_range = C.apply_scores(step, scores)
            elif kind == "gaussians":
                self._show_gaussians(payload)
                self.live_updates += 1
            elif kind == "done":
                self._finish(payload)
        if changed:
            self._write_props()
            _redraw()

    def _show_gaussians(self, asset):
        from .gaussians_bpy import create_gaussian_object, is_gaussian_object, update_gaussian_object
        obj = bpy.data.objects.get(self.gaussians_name)
        scene = bpy.data.scenes.get(self.scene_name)
        if obj is not None and is_gaussian_object(obj) and obj.get(RESULT_TAG) is not None:
            update_gaussian_object(obj, asset)
        else:
            if scene is None:
                return
            obj = create_gaussian_object(asset, self.gaussians_name, scene.collection)
            self.gaussians_name = obj.name
            obj[RESULT_TAG] = self.target_name
        if scene is not None and obj.name not in scene.objects:
            scene.collection.objects.link(obj)

    def _finish(self, res: dict):
        self.result = res
        if res.get("asset") is not None:
            try:
                self._show_gaussians(res["asset"])
            except Exception as e:  # noqa: BLE001
                traceback.print_exc()
                res["error"] = res.get("error") or f"could not update the Gaussian object: {e}"
        self._teardown_capture()
        obj = self.find_target()
        if obj is not None and TARGET_TAG in obj:
            del obj[TARGET_TAG]
        self.files = res.get("files", [])
        self.error = res.get("error")
        self.state = "ERROR" if self.error else ("CANCELLED" if res.get("cancelled") else "DONE")
        self.t_end = time.perf_counter()
        m = res.get("metrics") or {}
        n = len(self.captured)
        if self.state == "ERROR":
            self.message = f"Error: {self.error}"
        elif self.state == "CANCELLED":
            self.message = (f"Cancelled after {n} views, iteration {self.progress.get('iteration', 0)}"
                            + ("; partial asset in " + self.params.out if res.get("asset") is not None else ""))
        else:
            psnr = m.get("psnr_mean")
            self.message = (f"Done: {n} views, {m.get('gaussians', '?')} Gaussians"
                            + (f", held-out PSNR {psnr:.2f} dB" if psnr is not None else "")
                            + f"; wrote {self.params.out}")
        print(f"[auto3r] {self.message}", flush=True)
        self.running = False
        _last[self.scene_name] = self
        self._write_props()
        self._push_undo()

    def _push_undo(self):
        """Record the scan's results as one undo step (the timer's edits belong to no operator,
        so without it undoing the next operator would also drop them). Interactive Blender
        only: headless there is no undo stack unless a script made one."""
        if bpy.app.background:
            return
        try:
            bpy.ops.ed.undo_push(message=f"Auto3R Scan of {self.target_name}")
        except RuntimeError:
            traceback.print_exc()

    def _write_props(self):
        scene = bpy.data.scenes.get(self.scene_name)
        if scene is None or not hasattr(scene, "auto3r"):
            return
        s = scene.auto3r
        s.status = self.message or self.status_line()
        s.progress = self.fraction()
        s.gaussians_object = self.gaussians_name if bpy.data.objects.get(self.gaussians_name) else ""

    # --- progress figures (panel) ---------------------------------------------------------
    def fraction(self) -> float:
        if self.state in ("DONE",):
            return 1.0
        it = self.progress.get("iteration", 0) or 0
        return max(0.0, min(1.0, it / max(1, self.params.iterations)))

    def elapsed(self) -> float:
        return (self.t_end or time.perf_counter()) - self.t0

    def remaining(self) -> float | None:
        f = self.fraction()
        if not self.running or f <= 0.02:
            return None
        return self.elapsed() * (1 - f) / f

    def status_line(self) -> str:
        p = self.progress
        return (f"step {p.get('step', 0)}, {len(self.captured)}/{self.params.views} views, "
                f"iteration {p.get('iteration', 0)}/{self.params.iterations}")

    # --- control --------------------------------------------------------------------------
    def start(self, mode: str = "auto") -> "ScanJob":
        """``background``: worker thread, a timer serves it, returns at once. ``blocking``: worker
        thread, this (main) thread serves it until the end. ``inline``: the worker function runs
        on this thread. ``auto``: blocking in ``bpy.app.background``, else background.

        Blocking uses the worker thread too: torch runs several times slower on Blender's main
        thread (intra-op threads contend with Blender's own), and it keeps one code path."""
        global _current
        if current() is not None:
            raise ScanError(f"a scan of {current().target_name!r} is already running; cancel it first")
        if mode == "auto":
            mode = "blocking" if bpy.app.background else "background"
        if mode not in ("background", "blocking", "inline"):
            raise ValueError(f"unknown mode {mode!r}")
        self.mode = mode
        self.threaded = mode != "inline"
        self.running = True
        self.state = "RUNNING"
        self.message = ""
        self.t0 = time.perf_counter()
        _current = self
        self._write_props()
        if not self.threaded:
            self._worker_main()  # same worker code, captures rendered inline
            self._apply_updates()
            return self
        self.thread = threading.Thread(target=self._worker_main, name="auto3r-scan", daemon=True)
        self.thread.start()
        if mode == "background":
            self._timer = self._tick  # one bound method, so is_registered() can find it
            bpy.app.timers.register(self._timer, first_interval=0.1)
        else:
            try:
                self.wait()
            except KeyboardInterrupt:
                self.cancel()
                raise
        return self

    def cancel(self, wait: float = 2.0) -> bool:
        """Ask the worker to stop; wait up to ``wait`` s for it and apply the final state.
        Returns True when the job has finished."""
        self._stop.set()
        if self.threaded and self.thread is not None:
            deadline = time.perf_counter() + wait
            while self.thread.is_alive() and time.perf_counter() < deadline:
                self._drain_requests_cancelled()
                self.thread.join(timeout=0.02)
        self._drain_requests_cancelled()
        self._apply_updates()
        return not self.running

    def _drain_requests_cancelled(self):
        while True:
            try:
                req = self.requests.get_nowait()
            except queue.Empty:
                return
            req.error = "cancelled"
            req.done.set()

    def wait(self, timeout: float | None = None, poll: float = 0.02) -> bool:
        """Pump on this (main) thread until the job ends (for scripts and tests)."""
        deadline = None if timeout is None else time.perf_counter() + timeout
        while self.running:
            self.pump()
            if deadline is not None and time.perf_counter() > deadline:
                return False
            if self.requests.empty():
                time.sleep(poll)
        return True

    # === worker thread: NO bpy below this line (tests enforce it) ================================
    def _post(self, kind: str, payload=None):
        self.updates.put((kind, payload))
        if not self.threaded:
            self._apply_updates()  # synchronous mode: we are the main thread

    def _capture(self, kind: str, index: int):
        if self._stop.is_set():
            raise ScanCancelled()
        if not self.threaded:
            req = Request(kind, index)
            self._serve(req)
        else:
            req = Request(kind, index)
            self.requests.put(req)
            while not req.done.wait(POLL_S):
                if self._stop.is_set():
                    raise ScanCancelled()
        if req.error == "cancelled":
            raise ScanCancelled()
        if req.error:
            raise ScanError(req.error)
        return req.view

    def _worker_main(self):
        from ..core.active import ActiveConfig, ActiveScan
        from ..core.policies import get_policy
        from ..core.train import TrainConfig
        plan, p = self.plan, self.plan.params
        loop = None
        err = None
        cancelled = False
        active = None
        t0 = time.perf_counter()
        last_live = [0]

        def progress(info: dict):
            stage = info.get("stage")
            if stage == "select":
                rec = loop.steps[-1]
                self._post("scores", (int(rec["step"]), dict(rec["scores"])))
                self._post("progress", {"step": int(rec["step"]) + 1, "iteration": int(rec["iteration"]),
                                        "views": int(rec["views"]) + 1, "psnr": rec.get("psnr_mean")})
            elif stage == "train":
                self._post("progress", {"iteration": int(info["step"]), "views": int(info["views"]),
                                        "gaussians": int(info["gaussians"]), "loss": info.get("loss")})
                if info["step"] - last_live[0] >= p.live_every and loop.trainer is not None:
                    last_live[0] = info["step"]
                    self._post("gaussians", loop.trainer.gaussians.to_asset(sh_degree=0))

        try:
            self._post("message", "capturing held-out views" if plan.eval_cameras else "capturing initial views")
            evals = [self._capture("eval", i) for i in range(len(plan.eval_cameras))]
            self._post("message", "")
            acfg = ActiveConfig(candidates=len(plan.cameras), test_views=len(evals), initial_views=p.initial_views,
                                final_views=p.views, layout=p.layout)
            tcfg = TrainConfig(iterations=p.iterations, seed=p.seed, init_points=p.init_points)
            loop = ActiveScan(acfg, tcfg, plan.cameras, lambda i: self._capture("cand", i), get_policy(p.policy),
                              plan.box_min, plan.box_max, plan.extent, plan.center, evals, progress,
                              self._stop.is_set)
            active = loop.run()
            cancelled = active.cancelled
        except ScanCancelled:
            cancelled = True
        except ScanError as e:
            err = str(e)
        except Exception as e:  # noqa: BLE001 - reported in the panel; partial work is kept
            traceback.print_exc()
            err = f"{type(e).__name__}: {e}"
        res = {"cancelled": cancelled, "error": err, "asset": None, "files": [], "metrics": None}
        trainer = loop.trainer if loop is not None else None
        if trainer is not None and trainer.step > 0:
            try:
                asset = trainer.gaussians.to_asset(sh_degree=trainer.config.sh_degree)
                res["asset"] = asset
                files = exports.write_asset(p.out, asset)
                views = list(trainer.views)
                if views:
                    files.append(exports.write_transforms(views, Path(p.out) / "captures",
                                                          list(loop.captured[:len(views)])))
                metrics = dict(active.reconstruction.metrics) if active is not None else {
                    "views": len(views), "iterations": trainer.step, "gaussians": len(trainer.gaussians)}
                metrics.pop("psnr_per_view", None)
                report = {**metrics, "object": plan.object_name, "params": asdict(p),
                          "captured": list(loop.captured), "steps": loop.steps, "cancelled": cancelled,
                          "error": err, "total_seconds": time.perf_counter() - t0}
                files.append(exports.write_report(p.out, report))
                res["metrics"] = metrics
                res["files"] = [str(f) for f in files]
            except (OutputError, OSError) as e:
                res["error"] = err or f"could not write the outputs: {e}"
        self._post("done", res)


def _render_busy() -> bool:
    try:
        return bool(bpy.app.is_job_running('RENDER'))
    except (AttributeError, TypeError):
        return False


def on_undo() -> None:
    job = current()
    if job is not None:
        job.rebind_after_undo()


def _redraw():
    wm = getattr(bpy.context, "window_manager", None)
    if wm is None:
        return
    for win in wm.windows:
        for area in win.screen.areas:
            if area.type == 'VIEW_3D':
                area.tag_redraw()


def start_scan(scene, obj, params: ScanParams, mode: str = "auto") -> ScanJob:
    """Scan ``obj``; see :meth:`ScanJob.start` for ``mode``. Blocking runs return when finished;
    background ones at once (Blender's timer serves them; in the ``bpy`` module, which runs no
    timers, call ``job.pump()`` or ``job.wait()``)."""
    if current() is not None:
        raise ScanError(f"a scan of {current().target_name!r} is already running; cancel it first")
    return ScanJob(scene, obj, params).start(mode)


def forget() -> None:
    """Drop finished jobs (their datablock names mean nothing in another file)."""
    _last.clear()


def cancel_all(wait: float = 2.0) -> None:
    job = current()
    if job is not None:
        job.cancel(wait)
