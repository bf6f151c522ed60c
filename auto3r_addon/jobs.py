"""The panel's scan job: the worker thread, its queues and the main-thread pump (no scan logic).

::

    worker thread (no bpy)                     main thread (bpy)
    ---------------------                      -----------------
    core.scan.run_scan(...)                     pump()  <- bpy.app.timers, or by hand in tests
      capture(pool, i) -- Request --> requests -->  renders it (CaptureStage), replies
                   <--- View ------ reply    <--
      progress(info) ---------> updates    -->    progress props, marker colours, capture
      live Gaussians (numpy) -> updates    -->    marks, the live Gaussian object, redraw
      should_stop() <- threading.Event  <-- cancel()
      write_outputs (pure Python) ---- done -->   final Gaussian object, clean-up

A robot scan (Layout: Robot Arm) also renders the frames path mode takes along a move
(``Pool.PATH``) through the same queue; when it ends, even cancelled or stopped with partial
work, the main thread adds the rig animated through the planned trajectory to the scene
(timeline markers per capture, the camera's path), so Play shows the arm scanning.

In ``bpy.app.background`` the scan blocks: the same worker thread runs and the main thread
serves it until the end (``blocking`` mode). ``inline`` mode runs the very same worker function
on the main thread instead: its capture callback renders directly and each update is applied
as it is posted. The target, its candidates and the capture scene are set up by
:mod:`.target` and :mod:`.capture`; the scan itself is :func:`~..core.scan.run_scan`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
import queue
import threading
import time
import traceback
import uuid
from pathlib import Path

import bpy
from bpy.app.handlers import persistent

from ..core.deps import require_scan_dependencies
from ..core.fileio import OutputError, ensure_writable_dir
from ..core.scan.folder import prepare_output
from ..core.scan.config import ConfigError, ScanConfig
from ..core.scan.protocol import FG_MIN, CaptureCancelled, CaptureFailed, Pool, view_name
from . import candidates as C
from .capture import CaptureStage, render_settings
from .target import TargetError, check_target, needs_placing, place_candidates, scan_setup

TARGET_TAG = "auto3r_scan_target"
GAUSSIANS_SUFFIX = " Gaussians"
RESULT_TAG = "auto3r_scan_of"
POLL_S = 0.05                      # worker's wait granularity on a capture reply (cancel latency)


class ScanError(RuntimeError):
    """A problem the user must fix; the message says what to do."""


def _panel_words(message: str) -> str:
    """An output-folder message in the panel's words instead of the command line's."""
    return (message.replace("choose another --out", "choose another Output Folder")
            .replace("pass --overwrite to replace it, --resume to continue it", "tick Overwrite to replace it"))


# what operators report as a one-line error (anything else is a bug and shows a traceback)
USER_ERRORS = (ScanError, TargetError, ConfigError, OutputError, ValueError)


@dataclass
class Request:
    pool: Pool
    index: int
    done: threading.Event = field(default_factory=threading.Event)
    view: object = None
    error: str | None = None


_current: "ScanJob | None" = None
_last: dict = {}                # scene name -> the last finished ScanJob (for Export Captures)


def current() -> "ScanJob | None":
    """The running scan job, if any (one at a time)."""
    return _current if _current is not None and _current.running else None


def last_job(scene_name: str) -> "ScanJob | None":
    return _last.get(scene_name)


@dataclass
class RobotOutcome:
    """What the main thread needs of a robot scan's result to animate the rig (no trainer)."""
    setup: object                  # the ScanSetup (robot, frame, candidates)
    trajectory: object             # the planned core.robot.Trajectory

    @property
    def seconds(self) -> float:
        return float(self.trajectory.duration)

    @property
    def moves(self) -> int:
        return len(self.trajectory.moves)


class ScanJob:
    """One scan of one object. Create with :func:`start_scan`."""

    def __init__(self, scene, obj, config: ScanConfig, out: str, live_every: int = 300, overwrite: bool = False,
                 links_folder: str | None = None):
        self.config = config.validate().resolved()
        self.links_folder = links_folder
        check_target(obj)
        from ..core.scan.checkpoint import ScanStore
        try:
            self.store = ScanStore(ensure_writable_dir(out))
            self.store.hold(f"a scan from Blender's Auto3R panel ({obj.name!r})")   # one writer, until _finish
            try:
                prepare_output(out, overwrite)
            except BaseException:
                self.store.release()
                raise
        except OutputError as e:
            raise ScanError(_panel_words(str(e))) from None
        self.out, self.live_every = out, max(1, int(live_every))
        self.scene_name, self.target_name = scene.name, obj.name
        self.gaussians_name = obj.name + GAUSSIANS_SUFFIX
        self.tag = uuid.uuid4().hex
        self.requests: queue.Queue = queue.Queue()
        self.updates: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self.thread: threading.Thread | None = None
        self.threaded, self.mode, self.running = False, "", False
        self.state, self.message, self.error = "IDLE", "", None   # RUNNING, DONE, CANCELLED, ERROR
        self.progress = {"stage": "setup", "iteration": 0, "iterations": self.config.iterations, "views": 0,
                         "step": 0, "psnr": None}
        self.captured: list[int] = []
        self.views: list = []              # captured training views (core View), capture order
        self.eval_views: list = []
        self.path_views: list = []         # robot path mode: the frames taken along the moves
        self.train_views: list = []        # every training view in the trainer's order (path frames too)
        self.train_indices: list[int] = []  # ... each one's candidate index, -1 for a path frame
        self.view_budget = self.config.views
        self.notes: list[str] = []         # what the scan changed or skipped (core's ScanResult.notes)
        self.robot: RobotOutcome | None = None
        self.rig_name: str | None = None   # the animated armature after a robot scan
        self.result: dict | None = None
        self.score_range = (0.0, 0.0)
        self.t0, self.t_end = time.perf_counter(), None
        self._timer = None
        self._last_live = 0
        self.live_updates = 0
        self.files: list[str] = []
        try:
            self._prepare(scene, obj)
        except BaseException:
            self.store.release()
            raise

    # === main thread ===========================================================================
    def _prepare(self, scene, obj):
        objs = C.candidate_objects(scene)
        if needs_placing(objs, obj, self.config):
            objs = place_candidates(scene, obj, self.config, self.links_folder)
        try:
            self._capture_stage = CaptureStage(obj, render_settings(self.config))
        except RuntimeError as e:
            raise ScanError(str(e)) from None
        try:
            self.setup = scan_setup(obj, objs, self.config, self._capture_stage.camera)
        except TargetError:
            self._teardown_capture()
            raise
        if self.setup.robot is not None and self.config.mode.value == "active":
            self.view_budget = min(self.config.views, len(self.setup.candidates))  # the loop says so too
        obj[TARGET_TAG] = self.tag
        C.reset_marks()

    def _teardown_capture(self):
        stage, self._capture_stage = self._capture_stage, None
        if stage is not None:
            stage.close()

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
        """Undo/redo re-creates every datablock: drop the capture stage's references (without
        using them) and build the capture scene again; a capture in flight is simply retried."""
        stage, self._capture_stage = self._capture_stage, None
        if stage is not None:
            stage.forget()
        obj = self.find_target()
        if obj is None or bpy.data.scenes.get(self.scene_name) is None:
            return  # the next capture reports the target as deleted
        self._capture_stage = CaptureStage(obj, render_settings(self.config))

    def _render(self, pool: Pool, index: int):
        """Render one requested view on the main thread (raises ScanError on a problem)."""
        if self.find_target() is None:
            raise ScanError(f"the target object {self.target_name!r} was deleted during the scan; "
                            f"stopped (the partial asset is kept)")
        stage = self._capture_stage
        if stage is None or not stage.alive:
            raise ScanError("the capture scene was removed during the scan (undo?); stopped")
        try:
            view = stage.capture(self.setup.world_camera(pool, index), view_name(pool, index))
        except (RuntimeError, ReferenceError) as e:
            raise ScanError(f"capture failed: {e}") from None
        if pool is Pool.TEST:
            self.eval_views.append(view)
        elif pool is Pool.VALIDATION:   # the scan's own estimate reads it: neither trained on nor shown
            pass
        elif pool is Pool.PATH:   # a frame along a robot move: trained on, not a candidate
            self.path_views.append(view)
            self.train_views.append(view)
            self.train_indices.append(-1)
        elif view.alpha.max() >= FG_MIN:  # else the loop skips it: the view sees nothing of the object
            self.captured.append(index)
            self.views.append(view)
            self.train_views.append(view)
            self.train_indices.append(index)
            C.mark_captured(index, len(self.captured))
        return view

    def _serve(self, req: Request):
        try:
            if self._stop.is_set():
                req.error = "cancelled"
            else:
                req.view = self._render(req.pool, req.index)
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
            elif kind == "scores":
                self.score_range = C.apply_scores(*payload)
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
        self.notes = list(res.get("notes") or [])
        self.robot = res.get("robot")
        if self.robot is not None and self.robot.trajectory.captures:
            self._add_robot(res)
        obj = self.find_target()
        if obj is not None and TARGET_TAG in obj:
            del obj[TARGET_TAG]
        self.files = res.get("files", [])
        self.error = res.get("error")
        self.state = "ERROR" if self.error else ("CANCELLED" if res.get("cancelled") else "DONE")
        self.t_end = time.perf_counter()
        self.message = self._final_message(res)
        print(f"[auto3r] {self.message}", flush=True)
        for note in self.notes:
            print(f"[auto3r] {note}", flush=True)
        self.running = False
        self.store.release()
        _last[self.scene_name] = self
        self._write_props()
        self._push_undo()

    def _add_robot(self, res: dict) -> None:
        """The rig, animated through the scan's trajectory, in the artist's scene (main thread)."""
        from .robot_scene import add_robot
        scene = bpy.data.scenes.get(self.scene_name)
        if scene is None:
            return
        try:
            rig = add_robot(self.robot, scene, self.links_folder)
            scene.frame_set(scene.frame_start)
            self.rig_name = rig.armature
        except Exception as e:  # noqa: BLE001 - the outputs are written; say what is missing
            traceback.print_exc()
            res["error"] = res.get("error") or f"could not add the animated robot rig: {e}"

    def robot_line(self) -> str:
        """'robot 11.3 s over 5 moves' (empty for other layouts)."""
        r = self.robot
        if r is None or not r.trajectory.captures:
            return ""
        return f"robot {r.seconds:.1f} s over {r.moves} move{'s' if r.moves != 1 else ''}"

    def _final_message(self, res: dict) -> str:
        n = len(self.captured)
        robot = self.robot_line()
        robot = f"; {robot}" + (f" (Play: {self.rig_name})" if self.rig_name else "") if robot else ""
        if self.state == "ERROR":
            return f"Error: {self.error}"
        if self.state == "CANCELLED":
            return (f"Cancelled after {n} views, iteration {self.progress.get('iteration', 0)}" + robot
                    + ("; partial asset in " + self.out if res.get("asset") is not None else ""))
        m = res.get("metrics") or {}
        psnr, pred = m.get("psnr_mean"), m.get("predicted_psnr_mean")
        return (f"Done: {n} views, {m.get('gaussians', '?')} Gaussians"
                + (f", held-out PSNR {psnr:.2f} dB" if psnr is not None else "")
                + (f", predicted {pred:.2f} dB" if pred is not None else "")
                + (f"; views stopped early: {m['stopped_early']}" if m.get("stopped_early") else "")
                + robot + f"; wrote {self.out}")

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
        return max(0.0, min(1.0, it / max(1, self.config.iterations)))

    def elapsed(self) -> float:
        return (self.t_end or time.perf_counter()) - self.t0

    def remaining(self) -> float | None:
        f = self.fraction()
        if not self.running or f <= 0.02:
            return None
        return self.elapsed() * (1 - f) / f

    def status_line(self) -> str:
        p = self.progress
        return (f"step {p.get('step', 0)}, {len(self.captured)}/{self.view_budget} views, "
                f"iteration {p.get('iteration', 0)}/{self.config.iterations}")

    # --- control --------------------------------------------------------------------------
    def start(self, mode: str = "auto") -> "ScanJob":
        """``background``: worker thread, a timer serves it, returns at once. ``blocking``: worker
        thread, this (main) thread serves it until the end. ``inline``: the worker function runs
        on this thread. ``auto``: blocking in ``bpy.app.background``, else background.

        Blocking uses the worker thread too: torch runs several times slower on Blender's main
        thread (intra-op threads contend with Blender's own), and it keeps one code path."""
        global _current
        if current() is not None:
            self.store.release()             # this job never runs: its folder is free again
            raise ScanError(f"a scan of {current().target_name!r} is already running; cancel it first")
        if mode not in ("auto", "background", "blocking", "inline"):
            self.store.release()
            raise ValueError(f"unknown mode {mode!r}")
        if mode == "auto":
            mode = "blocking" if bpy.app.background else "background"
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

    def _capture(self, pool: Pool, index: int):
        if self._stop.is_set():
            raise CaptureCancelled()
        req = Request(pool, index)
        if not self.threaded:
            self._serve(req)
        else:
            self.requests.put(req)
            while not req.done.wait(POLL_S):
                if self._stop.is_set():
                    raise CaptureCancelled()
        if req.error == "cancelled":
            raise CaptureCancelled()
        if req.error:
            raise CaptureFailed(req.error)
        return req.view

    def _on_progress(self, info: dict):
        stage = info.get("stage")
        if stage == "select":
            # path mode scores whole paths: each by the candidate it ends at
            scores = info["scores"] if "scores" in info else info.get("path_scores", {})
            self._post("scores", (int(info["step"]), dict(scores)))
            self._post("progress", {"step": int(info["step"]) + 1, "iteration": int(info["iteration"]),
                                    "views": int(info["views"]) + 1, "psnr": info.get("psnr_mean"),
                                    "predicted_psnr": info.get("predicted_psnr_mean"),
                                    "estimate_rough": info.get("estimate_rough"),
                                    "validation_views": info.get("validation_views"),
                                    "predicted_psnr_se": info.get("predicted_psnr_se")})
        elif stage == "stop":   # the stop rule: no more views, the rest of the budget trains
            self._post("progress", {"psnr": info.get("psnr_mean"), "predicted_psnr": info.get("predicted_psnr_mean"),
                                    "validation_views": info.get("validation_views"),
                                    "predicted_psnr_se": info.get("predicted_psnr_se"),
                                    "estimate_rough": info.get("estimate_rough"), "stopped": info["stopped"]})
        elif stage == "train":
            self._post("progress", {"iteration": int(info["step"]), "views": int(info["views"]),
                                    "gaussians": int(info["gaussians"]), "loss": info.get("loss")})
            if info["step"] - self._last_live >= self.live_every:
                self._last_live = info["step"]
                self._post("gaussians", self.setup.frame.asset_to_world(info["trainer"].to_asset(sh_degree=0)))

    def _worker_main(self):
        from ..core.scan.loop import run_scan  # torch loads when a scan starts, not with the add-on
        from ..core.scan.outputs import write_outputs
        result, err = None, None
        try:
            result = run_scan(self.config, self.setup, self._capture, self._on_progress, self._stop.is_set,
                              store=self.store, extra={"object": f"blend:{self.target_name}"})
        except Exception as e:  # noqa: BLE001 - reported in the panel; partial work is kept
            traceback.print_exc()
            err = f"{type(e).__name__}: {e}"
        res = {"cancelled": bool(result and result.cancelled), "error": err or (result and result.error),
               "asset": None, "files": [], "metrics": None, "notes": list(result.notes) if result else [],
               "robot": (RobotOutcome(result.setup, result.trajectory)
                         if result is not None and result.trajectory is not None else None)}
        if result is not None and result.trainer is not None and result.trainer.step > 0:
            try:
                self.store.lock.check()    # never write, nor report, into a folder another process took over
                res["metrics"] = write_outputs(result, self.out, {"object": self.target_name})
                res["asset"] = result.asset
                res["files"] = [str(Path(self.out) / f) for f in res["metrics"]["files"]]
            except (OutputError, OSError) as e:
                res["error"] = res["error"] or f"could not write the outputs: {e}"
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


def start_scan(scene, obj, config: ScanConfig, out: str, mode: str = "auto", live_every: int = 300,
               overwrite: bool = False, links_folder: str | None = None) -> ScanJob:
    """Scan ``obj``; see :meth:`ScanJob.start` for ``mode``. Blocking runs return when finished;
    background ones at once (Blender's timer serves them; in the ``bpy`` module, which runs no
    timers, call ``job.pump()`` or ``job.wait()``). ``links_folder``: a robot scan's rig meshes
    (piper_description's; None: capsules)."""
    if current() is not None:
        raise ScanError(f"a scan of {current().target_name!r} is already running; cancel it first")
    require_scan_dependencies()
    return ScanJob(scene, obj, config, out, live_every, overwrite, links_folder).start(mode)


def forget() -> None:
    """Drop finished jobs (their datablock names mean nothing in another file)."""
    _last.clear()


def cancel_all(wait: float = 2.0) -> None:
    job = current()
    if job is not None:
        job.cancel(wait)


@persistent
def _cancel_on_load(*_args):
    """Opening another file invalidates every datablock the scan uses: stop it first."""
    cancel_all()
    forget()


@persistent
def _rebind_on_undo(*_args):
    """Undo/redo during a scan re-creates the datablocks the capture scene uses."""
    on_undo()


_HANDLERS = (("load_pre", _cancel_on_load), ("undo_post", _rebind_on_undo), ("redo_post", _rebind_on_undo))


def add_handlers() -> None:
    for name, fn in _HANDLERS:
        getattr(bpy.app.handlers, name).append(fn)


def remove_handlers() -> None:
    for name, fn in _HANDLERS:
        if fn in getattr(bpy.app.handlers, name):
            getattr(bpy.app.handlers, name).remove(fn)
