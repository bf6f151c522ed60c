"""``auto3r batch``: scan many objects, each in its own process, resumably (no bpy).

::

    OUT/batch.json               the scan settings and each input's folder name (kept on reruns)
    OUT/objects/NAME/            the scan's output layout, thumb_gt.png, thumb_recon.png, log.txt,
                                 done.json (written last: the object is finished, ok or failed)
    OUT/summary.csv, report.html one row per object; rewritten as objects finish

An object is skipped on a rerun when its done.json says ok (or failed, unless --retry-failed)
and its source file is unchanged; one without a marker (in flight when a batch was killed)
continues from its checkpoint.
"""
from __future__ import annotations

from dataclasses import dataclass
import json
import os
from pathlib import Path
import signal
import sys
import time

from ..fileio import atomic_write_text, ensure_writable_dir
from ..folderlock import FolderLock
from .inputs import BatchInputError, Item, OBJECTS_DIR, expand_inputs, open_manifest
from .report import read_json, write_report
from .runner import FAILED, JOB, MARKER, OK, RESULT, ObjectRun, Outcome

EXIT_FAILED_OBJECTS = 3   # the batch ran to its end and some objects failed


@dataclass
class BatchOptions:
    workers: int = 0                 # objects scanned at once (0: 1 here; on Ray, the cluster's CPUs / threads)
    threads: int = 0                 # threads per object (0: the cores / workers)
    timeout: float = 0.0             # seconds per object (0: none)
    max_memory_mb: float = 0.0       # kill an object's process above this resident memory (0: none)
    retry_failed: bool = False
    ray: str | None = None           # a Ray address, or "local"
    ray_transfer: str = "auto"       # shared: tasks write OUT; return: tasks send their folder back
    blender: str | None = None       # run each object in this Blender binary instead of the bpy module
    report_every: float = 20.0       # seconds between report rewrites while objects finish
    dry_run: bool = False            # list what would be scanned, write nothing

    def resolved_threads(self) -> int:
        if self.threads:
            return self.threads
        if self.ray:
            return 1
        return max(1, (os.cpu_count() or 1) // max(1, self.workers))


def _stamp(item: Item) -> dict | None:
    try:
        st = os.stat(item.source)
        return {"size": st.st_size, "mtime_ns": st.st_mtime_ns}
    except OSError:
        return None


def _read_marker(folder: Path) -> dict | None:
    return read_json(folder / MARKER) or None


def write_marker(folder: Path, item: Item, outcome: Outcome, attempts: int) -> dict:
    m = {"status": outcome.status, "error": outcome.error, "source": item.key, "stamp": _stamp(item),
         "seconds": round(outcome.seconds, 3), "peak_memory_mb": outcome.peak_memory_mb,
         "returncode": outcome.returncode, "attempts": attempts, "how": outcome.result.get("how"),
         "node": outcome.result.get("node"), "finished": time.strftime("%Y-%m-%dT%H:%M:%S")}
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write_text(folder / MARKER, json.dumps(m, indent=1))
    for f in (RESULT, JOB):
        (folder / f).unlink(missing_ok=True)
    return m


class Progress:
    """One status line: objects done, failures, what runs now, the time left."""

    def __init__(self, total: int, skipped: int, workers: int, stream=None):
        self.total, self.skipped, self.workers = total, skipped, max(1, workers)
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.done = self.failed = 0
        self.times: list[float] = []
        self.t0 = time.monotonic()

    def eta(self) -> float | None:
        left = self.total - self.done
        if not self.times or left <= 0:
            return None
        per = sum(self.times) / len(self.times)
        return per * left / min(self.workers, max(1, left))

    def line(self, running: list[str]) -> str:
        n, width = self.done + self.skipped, 24
        whole = self.total + self.skipped
        fill = int(width * n / whole) if whole else width
        eta = self.eta()
        eta_s = "" if eta is None else f"  ETA {eta / 60:.0f} min" if eta >= 90 else f"  ETA {eta:.0f} s"
        now = f"  now: {', '.join(running[:3])}{' ...' if len(running) > 3 else ''}" if running else ""
        fail = f", {self.failed} failed" if self.failed else ""
        return f"[{'#' * fill}{'.' * (width - fill)}] {n}/{whole} objects{fail}{now}{eta_s}"

    def show(self, running: list[str]) -> None:
        if self.tty:
            self.stream.write("\r\033[K" + self.line(running))
            self.stream.flush()

    def finished(self, name: str, outcome: Outcome, running: list[str]) -> None:
        self.done += 1
        self.failed += outcome.status != OK
        self.times.append(outcome.seconds)
        m = outcome.result.get("metrics") or {}
        what = (f"ok, PSNR {m['psnr_mean']:.2f} dB" if outcome.status == OK and m.get("psnr_mean") is not None
                else outcome.status if outcome.status == OK else f"{outcome.status}: {outcome.error}")
        msg = f"[auto3r] batch {self.done + self.skipped}/{self.total + self.skipped}: {name} {what} ({outcome.seconds:.0f} s)"
        if self.tty:
            self.stream.write("\r\033[K" + msg + "\n" + self.line(running))
        else:
            eta = self.eta()
            self.stream.write(msg + ("" if eta is None else f"; ETA {eta / 60:.1f} min") + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


class _Interrupted(Exception):
    def __init__(self, signum: int):
        self.signum = signum


def _raise_interrupt(signum, frame):
    raise _Interrupted(signum)


class LocalPool:
    """Up to ``workers`` ObjectRuns at once on this machine."""

    def __init__(self, opts: BatchOptions):
        self.opts, self.running = opts, {}
        self.slots = opts.workers or 1

    def submit(self, name: str, job: dict, folder: Path) -> None:
        run = ObjectRun(job, folder, timeout=self.opts.timeout, max_memory_mb=self.opts.max_memory_mb,
                        threads=self.opts.resolved_threads(), blender=self.opts.blender)
        run.start()
        self.running[name] = run

    @property
    def free(self) -> int:
        return self.slots - len(self.running)

    def names(self) -> list[str]:
        return list(self.running)

    def wait_any(self, timeout: float = 0.25) -> list[tuple[str, Outcome]]:
        done = []
        for name, run in list(self.running.items()):
            o = run.poll()
            if o is not None:
                done.append((name, o))
                del self.running[name]
        if not done:
            time.sleep(timeout)
        return done

    def stop_all(self) -> list[tuple[str, Outcome]]:
        for run in self.running.values():
            run.stop("stopped")
        out = []
        while self.running:
            out += self.wait_any(0.1)
        return out

    def close(self) -> None:
        pass


def run_batch(inputs: list[str], out, config, opts: BatchOptions, say=None, progress_stream=None) -> int:
    """Scan every input into ``out``, holding its lock; returns the exit status (0: every object
    ok, EXIT_FAILED_OBJECTS: some failed, 128 + signal: interrupted). BatchInputError for bad
    input, FolderBusy (an OutputError) when another batch holds ``out``."""
    say = say or (lambda m: print(f"[auto3r] {m}", file=sys.stderr, flush=True))
    if opts.timeout < 0 or opts.workers < 0 or opts.max_memory_mb < 0 or opts.threads < 0:
        raise BatchInputError("--workers, --threads, --timeout and --max-memory must be 0 (auto or none) or positive")
    if opts.ray_transfer not in ("auto", "shared", "return"):
        raise BatchInputError("--ray-transfer must be auto, shared or return")
    config.validate()
    if opts.ray:
        from .ray_pool import check_address
        check_address(opts.ray)
    out = Path(os.path.abspath(os.path.expanduser(os.fspath(out))))
    items = expand_inputs(inputs, out, on_skip=lambda folder, why: say(f"skipped {folder} ({why})"))
    if opts.dry_run:      # writes nothing: neither takes the folder's lock nor minds who holds it
        return _dry_run(items, open_manifest(out, config.to_dict(), items, write=False), out, opts)
    with FolderLock(ensure_writable_dir(out), "auto3r batch"):    # one batch per folder, for its whole run
        return _run_locked(items, out, config, opts, say, progress_stream)


def _run_locked(items: list[Item], out: Path, config, opts: BatchOptions, say, progress_stream) -> int:
    manifest = open_manifest(out, config.to_dict(), items)
    todo, skipped, skipped_failed, unreadable = _jobs(items, manifest, out, config, opts)
    say(f"batch of {len(items)} objects in {out}: {len(todo) + unreadable} to do, {skipped} already finished"
        + (f" ({skipped_failed} failed: --retry-failed retries them)" if skipped_failed else ""))
    rows = write_report(out, manifest)
    if not todo:
        return _exit_code(rows)
    interrupted = _run_jobs(todo, out, manifest, opts, say, progress_stream, len(items))
    rows = write_report(out, manifest)
    if interrupted is not None:
        say(f"stopped; rerun the same command to continue ({out / 'report.html'})")
        return 128 + int(interrupted)
    n_ok = sum(r["status"] == OK for r in rows)
    say(f"{n_ok} of {len(rows)} objects scanned" + (f" ({len(rows) - n_ok} failed)" if n_ok < len(rows) else "")
        + f"; report: {out / 'report.html'}")
    return _exit_code(rows)


def _jobs(items: list[Item], manifest: dict, out: Path, config, opts: BatchOptions):
    """The objects this run scans, as (name, item, job, attempts); unreadable files get their
    error marker here. Returns (todo, skipped, skipped_failed, unreadable)."""
    todo, skipped, skipped_failed, unreadable = [], 0, 0, 0
    for it in items:
        name = manifest["objects"][it.key]
        folder = out / OBJECTS_DIR / name
        marker = _read_marker(folder)
        plan = _plan(it, marker, opts.retry_failed)
        if plan.startswith("skip"):
            skipped += 1
            skipped_failed += plan == "skip-failed"
            continue
        attempts = marker.get("attempts", 0) + 1 if marker is not None and plan != "rescan" else 1
        if plan == "error":
            write_marker(folder, it, Outcome("error", f"{Path(it.source).name}: {it.problem}"), attempts)
            unreadable += 1
            continue
        job = {"object": it.key, "folder": str(folder), "config": config.to_dict(), "batch_out": str(out),
               "batch_id": manifest["id"], "name": name,
               "fresh": plan == "rescan"}    # the source changed: its old checkpoint is not of it
        todo.append((name, it, job, attempts))
    return todo, skipped, skipped_failed, unreadable


def _run_jobs(todo, out: Path, manifest: dict, opts: BatchOptions, say, progress_stream, n_items: int):
    """Scan ``todo`` on the pool, writing each marker as it ends; returns the signal that
    stopped the batch, or None."""
    objects = out / OBJECTS_DIR
    pool = _make_pool(opts, out)
    progress = Progress(len(todo), n_items - len(todo), pool.slots, progress_stream)
    queue = list(todo)
    by_name = {name: (it, attempts) for name, it, _job, attempts in todo}
    old = {s: signal.signal(s, _raise_interrupt) for s in (signal.SIGINT, signal.SIGTERM)}
    last_report, interrupted = time.monotonic(), None
    try:
        try:
            while queue or pool.names():
                while queue and pool.free > 0:
                    name, it, job, _ = queue.pop(0)
                    pool.submit(name, job, objects / name)
                for name, outcome in pool.wait_any():
                    _finish(objects / name, by_name[name], outcome)
                    progress.finished(name, outcome, pool.names())
                    if time.monotonic() - last_report > opts.report_every:
                        write_report(out, manifest, set(pool.names()))
                        last_report = time.monotonic()
                progress.show(pool.names())
        except (_Interrupted, KeyboardInterrupt) as e:
            interrupted = getattr(e, "signum", signal.SIGINT)
            for s in old:      # a second signal quits at once (the scans die with the batch)
                signal.signal(s, signal.SIG_DFL)
            progress.close()
            say(f"{signal.Signals(interrupted).name}: stopping the scans in flight, keeping their checkpoints "
                f"(send it again to quit at once)")
            for name, outcome in pool.stop_all():
                _finish(objects / name, by_name[name], outcome)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        pool.close()
    progress.close()
    return interrupted


def _plan(item: Item, marker: dict | None, retry_failed: bool) -> str:
    """What a run does with an object: skip-ok, skip-failed, error (unreadable), rescan (its file
    changed), retry (failed before) or scan (new, or in flight when a batch stopped: the worker
    continues it from its checkpoint)."""
    same = marker is not None and marker.get("stamp") == _stamp(item) and marker.get("source") == item.key
    if same and (marker["status"] == OK or (marker["status"] in FAILED and not retry_failed)):
        return "skip-ok" if marker["status"] == OK else "skip-failed"
    if item.problem is not None:
        return "error"
    return "rescan" if marker is not None and not same else ("retry" if marker is not None else "scan")


def _dry_run(items: list[Item], manifest: dict, out: Path, opts: BatchOptions) -> int:
    words = {"skip-ok": "done (ok)", "skip-failed": "done (failed: --retry-failed retries it)", "error": "error",
             "rescan": "scan again (the file changed)", "retry": "retry", "scan": "scan"}
    for it in items:
        name = manifest["objects"][it.key]
        plan = _plan(it, _read_marker(out / OBJECTS_DIR / name), opts.retry_failed)
        if plan == "scan" and (out / OBJECTS_DIR / name / "checkpoint.pt").exists():
            plan = "continue from its checkpoint"
        what = words.get(plan, plan) + (f": {it.problem}" if plan == "error" else "")
        print(f"{name:<32} {what:<44} {it.key}")
    return 0


def _finish(folder: Path, entry: tuple[Item, int], outcome: Outcome) -> None:
    it, attempts = entry
    if outcome.status == "stopped":      # no marker: the next run continues it
        for f in (RESULT, JOB):
            (folder / f).unlink(missing_ok=True)
        return
    write_marker(folder, it, outcome, attempts)


def _exit_code(rows: list[dict]) -> int:
    return 0 if all(r["status"] == OK for r in rows) else EXIT_FAILED_OBJECTS


def _make_pool(opts: BatchOptions, out: Path):
    if opts.ray:
        from .ray_pool import RayPool
        return RayPool(opts, out)
    return LocalPool(opts)
