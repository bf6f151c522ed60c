"""One object of a batch, in a process of its own (started by core.batch.runner).

Reads the job file, continues the object's scan from its checkpoint if a killed or timed-out
run left one (or keeps a scan that finished before its marker was written), else scans it
afresh; writes the thumbnails and ``.result.json``. Exit status 0 ok, 2 the object cannot be
scanned (its message in the result), 1 unexpected (the traceback in log.txt).
"""
from __future__ import annotations

import json
import os
from pathlib import Path
import sys
import time
import traceback


def _threads() -> None:
    n = int(os.environ.get("AUTO3R_THREADS", "0") or 0)
    if n > 0:
        import torch
        torch.set_num_threads(n)
        try:
            torch.set_num_interop_threads(1)
        except RuntimeError:
            pass


def _fault(name: str) -> None:
    """Test hook: make this object hang, crash or run out of memory on purpose."""
    from ..core.batch.runner import FAULT_ENV
    faults = dict(f.split(":", 1) for f in os.environ.get(FAULT_ENV, "").split(",") if ":" in f)
    kind = faults.get(name)
    if kind == "hang":
        print("[auto3r] test fault: hanging", flush=True)
        while True:
            time.sleep(1)
    elif kind == "crash":
        print("[auto3r] test fault: crashing", flush=True)
        import ctypes
        ctypes.string_at(0)                # a real SIGSEGV
    elif kind == "memory":
        print("[auto3r] test fault: using memory until stopped", flush=True)
        hog = []
        while True:
            hog.append(bytearray(b"x" * (64 << 20)))
            time.sleep(0.05)


def _finished_metrics(out: Path) -> dict | None:
    """metrics.json of a scan that completed before its batch marker was written."""
    from ..core.scan.checkpoint import ResumeError, ScanStore
    try:
        st = ScanStore(out).load()
    except ResumeError:
        return None
    if not st.get("completed"):
        return None
    try:
        m = json.loads((out / "metrics.json").read_text())
    except (OSError, ValueError):
        return None
    return m if all((out / f).exists() for f in m.get("files", [])) else None


def run(job: dict) -> dict:
    from . import api
    from ..core.batch.report import THUMB_GT, THUMB_RECON, write_thumbnails
    from ..core.scan.checkpoint import ResumeError, check_resumable
    from ..core.scan.config import ScanConfig
    from ..core.stopsignals import StopSignals
    out = Path(job["folder"])
    metrics, how = (None if job.get("fresh") else _finished_metrics(out)), "kept"
    if metrics is None:
        for t in (THUMB_GT, THUMB_RECON):
            (out / t).unlink(missing_ok=True)
        how = "scanned"
        if not job.get("fresh"):
            try:
                check_resumable(out)
                how = "resumed"
            except ResumeError:
                pass
        with StopSignals() as stop:
            if how == "resumed":
                print(f"[auto3r] batch: continuing the scan in {out} from its checkpoint", flush=True)
                try:
                    metrics = api.resume(out, should_stop=stop.should_stop)
                except ResumeError as e:    # e.g. the source file changed since: start again
                    print(f"[auto3r] batch: cannot continue ({e}); scanning afresh", flush=True)
                    how = "scanned"
            if how == "scanned":
                metrics = api.scan(ScanConfig.from_dict(job["config"]), out, job["object"],
                                   should_stop=stop.should_stop, overwrite=True)
        if stop.signum is not None:
            return {"status": "stopped", "error": f"stopped by signal {stop.signum}; the checkpoint is kept"}
    thumbs = write_thumbnails(out)
    keep = ("psnr_mean", "psnr_worst5", "ssim_mean", "gaussians", "views", "iterations", "total_seconds")
    return {"status": "ok", "how": how, "thumbnails": thumbs, "metrics": {k: metrics.get(k) for k in keep}}


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print("usage: batch-worker JOB.json", file=sys.stderr)
        return 2
    job_path = Path(argv[0])
    job = json.loads(job_path.read_text())
    out = Path(job["folder"])
    from ..core.fileio import OutputError, atomic_write_text
    from ..core.batch.runner import RESULT
    _threads()
    code = 0
    try:
        _fault(out.name)
        result = run(job)
        code = 0 if result["status"] == "ok" else 3
    except (ValueError, OSError, OutputError) as e:   # the object: its message for the report
        result, code = {"status": "error", "error": str(e)}, 2
        print(f"auto3r: error: {e}", file=sys.stderr, flush=True)
    except Exception as e:
        from ..core.scan.protocol import ScanFailed
        from ..core.training import TrainingDiverged
        if isinstance(e, (ScanFailed, TrainingDiverged)):
            result, code = {"status": "error", "error": str(e)}, 2
        else:
            traceback.print_exc()
            result, code = {"status": "error", "error": f"unexpected {type(e).__name__}: {e}"}, 1
    atomic_write_text(out / RESULT, json.dumps(result, indent=1))
    return code
