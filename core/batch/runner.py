"""One object's scan in a process of its own, watched for its exit, a timeout and its memory
(no bpy: the driver of a batch stays small; only the child imports Blender).

The child is ``PYTHON blender_cli.py batch-worker JOB`` (the bpy module's Python) or ``BLENDER
--background --factory-startup --python blender_cli.py -- batch-worker JOB``; it writes
``.result.json`` into the object's folder and exits. It dies with its parent (PR_SET_PDEATHSIG),
so a killed batch leaves no scan writing behind it.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
import json
import os
from pathlib import Path
import signal
import sys
import time

from ..fileio import atomic_write_text

ROOT = Path(__file__).resolve().parents[2]      # the package root (blender_cli.py lives there)
RESULT = ".result.json"
JOB = ".job.json"
LOG = "log.txt"
MARKER = "done.json"                            # written last, atomically: the object is finished
GRACE_SECONDS = 10.0                            # SIGTERM (the scan saves its checkpoint), then SIGKILL
FAULT_ENV = "AUTO3R_BATCH_FAULT"                # tests: "NAME:hang,NAME2:crash,NAME3:memory"

OK = "ok"
FAILED = ("error", "timeout", "crashed", "out-of-memory", "killed")


@dataclass
class Outcome:
    status: str                     # ok, or one of FAILED, or "stopped" (the batch was interrupted)
    error: str | None = None
    seconds: float = 0.0
    peak_memory_mb: float | None = None
    returncode: int | None = None
    result: dict = field(default_factory=dict)   # the child's .result.json

    def to_dict(self) -> dict:
        return asdict(self)


def worker_command(blender: str | None = None) -> list[str]:
    """The child's command line up to the job file."""
    script = str(ROOT / "blender_cli.py")
    if blender:
        return [blender, "--background", "--factory-startup", "--python", script, "--", "batch-worker"]
    return [sys.executable, script, "batch-worker"]


def thread_env(threads: int) -> dict:
    """Every thread pool of the child sized to ``threads`` (torch reads AUTO3R_THREADS)."""
    n = str(max(1, int(threads)))
    return {"AUTO3R_THREADS": n, "OMP_NUM_THREADS": n, "MKL_NUM_THREADS": n, "OPENBLAS_NUM_THREADS": n,
            "NUMBA_NUM_THREADS": n, "PYTHONUNBUFFERED": "1"}


def _die_with_parent():  # runs in the child between fork and exec (Linux)
    try:
        import ctypes
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)   # PR_SET_PDEATHSIG
    except Exception:
        pass


def _rss_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def _signal_name(num: int) -> str:
    try:
        return signal.Signals(num).name
    except ValueError:
        return f"signal {num}"


class ObjectRun:
    """Start with :meth:`start`, then :meth:`poll` until it returns an :class:`Outcome`."""

    def __init__(self, job: dict, folder: Path, *, timeout: float = 0.0, max_memory_mb: float = 0.0,
                 threads: int = 1, blender: str | None = None, env: dict | None = None):
        self.job, self.folder = job, Path(folder)
        self.timeout, self.max_memory_mb = float(timeout or 0), float(max_memory_mb or 0)
        self.threads, self.blender, self.extra_env = threads, blender, env or {}
        self.proc = None
        self.reason: str | None = None     # why we stopped it: timeout, out-of-memory, stopped
        self.kill_at: float | None = None

    def start(self) -> None:
        import subprocess
        self.folder.mkdir(parents=True, exist_ok=True)
        (self.folder / RESULT).unlink(missing_ok=True)
        atomic_write_text(self.folder / JOB, json.dumps(self.job, indent=1))
        env = {**os.environ, **thread_env(self.threads), **self.extra_env}
        if self.blender:   # a factory-startup Blender: find the packages this process found (bundled wheels)
            env["AUTO3R_SYS_PATH"] = os.pathsep.join(p for p in sys.path if p)
        log = open(self.folder / LOG, "ab")
        log.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} scan of {self.job['object']} ===\n".encode())
        log.flush()
        self.t0 = time.monotonic()
        try:
            self.proc = subprocess.Popen(worker_command(self.blender) + [str(self.folder / JOB)], stdin=subprocess.DEVNULL,
                                         stdout=log, stderr=subprocess.STDOUT, env=env, cwd=str(self.folder),
                                         start_new_session=True,
                                         preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None)
        finally:
            log.close()

    @property
    def elapsed(self) -> float:
        return time.monotonic() - self.t0

    def _kill(self, sig) -> None:
        try:
            os.killpg(self.proc.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass

    def stop(self, reason: str = "stopped") -> None:
        """Ask the scan to stop (it saves its checkpoint); killed if still running after the grace."""
        if self.reason is None:
            self.reason = reason
            self._kill(signal.SIGTERM)
            self.kill_at = time.monotonic() + GRACE_SECONDS

    def poll(self) -> Outcome | None:
        try:
            pid, status, usage = os.wait4(self.proc.pid, os.WNOHANG)
        except ChildProcessError:   # reaped elsewhere
            pid, status, usage = self.proc.pid, 0, None
        if pid == 0:
            self._watch()
            return None
        self.proc.returncode = os.waitstatus_to_exitcode(status)
        peak = usage.ru_maxrss / (1024 if sys.platform.startswith("linux") else 1024 * 1024) if usage else None
        self._kill(signal.SIGKILL)   # anything the child left in its group
        return self._outcome(self.proc.returncode, peak)

    def wait(self, interval: float = 0.2) -> Outcome:
        while (o := self.poll()) is None:
            time.sleep(interval)
        return o

    def _watch(self) -> None:
        now = time.monotonic()
        if self.kill_at is not None and now >= self.kill_at:
            self._kill(signal.SIGKILL)
            self.kill_at = None
        if self.reason is not None:
            return
        if self.timeout and self.elapsed > self.timeout:
            self.stop("timeout")
            self.kill_at = now + min(GRACE_SECONDS, max(2.0, self.timeout / 10))
        elif self.max_memory_mb:
            rss = _rss_mb(self.proc.pid)
            if rss is not None and rss > self.max_memory_mb:
                self.rss_at_kill = rss
                self.reason = "out-of-memory"
                self._kill(signal.SIGKILL)

    def _result(self) -> dict:
        try:
            return json.loads((self.folder / RESULT).read_text())
        except (OSError, ValueError):
            return {}

    def _outcome(self, rc: int, peak: float | None) -> Outcome:
        res, secs = self._result(), self.elapsed
        o = Outcome(OK, None, secs, peak, rc, res)
        if self.reason == "timeout":
            o.status, o.error = "timeout", f"still running after the {self.timeout:g} s timeout (--timeout); stopped"
        elif self.reason == "out-of-memory":
            o.status, o.error = "out-of-memory", (f"used {self.rss_at_kill:.0f} MB, over the {self.max_memory_mb:.0f} MB "
                                                  f"limit (--max-memory); killed")
        elif self.reason == "stopped":
            o.status, o.error = "stopped", "the batch was interrupted; rerun it to continue this object"
        elif rc == 0 and res.get("status") == OK:
            pass
        elif rc < 0:
            sig = -rc
            if sig == signal.SIGKILL:
                o.status, o.error = "killed", "killed by SIGKILL (out of memory? see the system log)"
            else:
                o.status, o.error = "crashed", f"the scan process crashed ({_signal_name(sig)}); see {LOG}"
        elif res.get("status") == "stopped":    # signalled by someone else: kept for the next run
            o.status, o.error = "stopped", "the scan was stopped by a signal; rerun the batch to continue it"
        elif res.get("status") == "error":
            o.status, o.error = "error", res.get("error") or f"failed (exit status {rc}); see {LOG}"
        else:
            o.status, o.error = "crashed", f"the scan process exited with status {rc} and no result; see {LOG}"
        return o
