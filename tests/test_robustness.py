"""A scan that survives its user: Ctrl-C / SIGTERM / SIGKILL then --resume, reruns into a used
folder, strict inputs, nothing left in the temporary folders. Real CLI processes (real bpy,
Cycles, training); each stop is checked against an uninterrupted scan of the same settings."""
from __future__ import annotations

import importlib.util
import json
import os
from pathlib import Path
import queue
import signal
import subprocess
import threading
import time

import pytest

from test_cli import _command

pytestmark = [pytest.mark.blender,
              pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="needs the bpy module")]

# long enough to be stopped mid-training (400 iterations, a progress line every 20)
ITERATIONS = 400
SMALL = ["--views", "6", "--initial-views", "3", "--candidates", "12", "--eval-views", "4", "--resolution", "32",
         "--iterations", str(ITERATIONS), "--samples", "4", "--warmup", "60", "--init-points", "2000",
         "--checkpoint-every", "100"]


class Run:
    """An ``auto3r`` process whose output is read line by line while it runs."""

    def __init__(self, *args, tmp: Path):
        tmp.mkdir(exist_ok=True)
        env = {**os.environ, "NUMBA_NUM_THREADS": "1", "TMPDIR": str(tmp)}
        self.p = subprocess.Popen(_command() + [str(a) for a in args], stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True, env=env)
        self.lines: list[str] = []
        self._q: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.p.stdout:
            self._q.put(line)
        self._q.put(None)

    def wait_for(self, text: str, timeout: float = 180) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self._q.get(timeout=1)
            except queue.Empty:
                continue
            if line is None:
                raise AssertionError(f"ended before {text!r}:\n{''.join(self.lines)}")
            self.lines.append(line)
            if text in line:
                return
        raise AssertionError(f"no {text!r} in {timeout} s:\n{''.join(self.lines)}")

    def finish(self, timeout: float = 240) -> int:
        rc = self.p.wait(timeout=timeout)
        while (line := self._q.get(timeout=10)) is not None:
            self.lines.append(line)
        return rc

    @property
    def output(self) -> str:
        return "".join(self.lines)


def _run(*args, tmp: Path) -> Run:
    r = Run(*args, tmp=tmp)
    r.finish()
    return r


def _metrics(out: Path) -> dict:
    return json.loads((out / "metrics.json").read_text())


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    return True


def _leftovers(tmp: Path) -> list[str]:
    """What the runs left in their TMPDIR and in /dev/shm (torch's per-user cache folder,
    created once and reused by every later run, is not a leftover). The runs have ended, so a
    capture folder whose owner (auto3r_capture_PID_...) still lives is another process's."""
    shm = Path("/dev/shm")
    mine = [p.name for p in tmp.iterdir() if not p.name.startswith("torchinductor_")] if tmp.is_dir() else []
    ours = [p.name for p in shm.glob("auto3r_capture_*") if not _alive(int(p.name.split("_")[2]))] if shm.is_dir() else []
    return mine + ours


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted scan every stopped-and-resumed one is compared with."""
    base = tmp_path_factory.mktemp("reference")
    r = _run("scan", "--out", base / "scan", *SMALL, tmp=base / "tmp")
    assert r.p.returncode == 0, r.output
    assert _leftovers(base / "tmp") == []
    return base / "scan"


def _same_scan(out: Path, reference: Path) -> None:
    a, b = _metrics(out), _metrics(reference)
    assert a["completed"] and a["iterations"] == ITERATIONS and a["captured"] == b["captured"]
    assert a["psnr_mean"] == pytest.approx(b["psnr_mean"], abs=1e-6)
    assert (out / "asset.ply").read_bytes() == (reference / "asset.ply").read_bytes()


@pytest.mark.parametrize("sig, stage, resume", [(signal.SIGINT, "capture", True), (signal.SIGTERM, "train", True),
                                               (signal.SIGTERM, "capture", False), (signal.SIGINT, "train", False)],
                         ids=["SIGINT-capture", "SIGTERM-train", "SIGTERM-capture", "SIGINT-train"])
def test_a_signal_stops_keeps_the_work_and_resume_finishes_the_scan(tmp_path, reference, sig, stage, resume):
    out, tmp = tmp_path / "scan", tmp_path / "tmp"
    r = Run("scan", "--out", out, *SMALL, tmp=tmp)
    # "object ..." comes just before the held-out views are rendered; "train 120/..." mid-training
    r.wait_for("[auto3r] object" if stage == "capture" else f"train 120/{ITERATIONS}")
    t0 = time.monotonic()
    r.p.send_signal(sig)
    rc = r.finish()
    assert rc == 128 + sig, r.output
    assert time.monotonic() - t0 < 10
    assert f"stopped by {sig.name}; the partial scan is in {out}" in r.output
    assert f"auto3r scan --resume {out}" in r.output
    m = _metrics(out)
    assert m["cancelled"] is True and m["completed"] is False
    assert (out / "checkpoint.pt").is_file()
    if stage == "train":
        assert 120 <= m["iterations"] < ITERATIONS and (out / "asset.ply").is_file() and m["gaussians"] > 0
    else:
        assert m["iterations"] == 0 and not (out / "asset.ply").exists()
    assert _leftovers(tmp) == []
    if not resume:   # the other two combinations resume (each resume costs a process)
        return
    resumed = _run("scan", "--resume", out, tmp=tmp)
    assert resumed.p.returncode == 0, resumed.output
    assert "resuming at iteration" in resumed.output
    _same_scan(out, reference)
    assert _metrics(out)["resumed"] == 1
    assert _leftovers(tmp) == []


def test_sigkill_then_resume_loses_at_most_the_last_checkpoint_interval(tmp_path, reference):
    out, tmp = tmp_path / "scan", tmp_path / "tmp"
    r = Run("scan", "--out", out, *SMALL, tmp=tmp)
    r.wait_for(f"train 240/{ITERATIONS}")
    r.p.kill()
    r.finish()
    assert not (out / "metrics.json").exists()
    resumed = _run("scan", "--resume", out, tmp=tmp)
    assert resumed.p.returncode == 0, resumed.output
    start = int(resumed.output.split("resuming at iteration ")[1].split()[0])
    assert 200 <= start <= 240        # the checkpoint of iteration 200 (checkpoint every 100)
    _same_scan(out, reference)
    assert _leftovers(tmp) == []      # the killed process's temporary folders were swept


def test_a_signal_during_a_long_render_still_exits_in_seconds(tmp_path):
    """A render holds the main thread in C code: the watchdog keeps the checkpoint, cleans the
    temporary files and exits after its grace period."""
    out, tmp = tmp_path / "scan", tmp_path / "tmp"
    r = Run("scan", "--out", out, "--resolution", "2048", "--samples", "256", "--eval-views", "2", tmp=tmp)
    r.wait_for("[auto3r] object")
    time.sleep(1.0)
    t0 = time.monotonic()
    r.p.send_signal(signal.SIGTERM)
    rc = r.finish(timeout=60)
    assert rc == 143, r.output
    assert time.monotonic() - t0 < 15
    assert "stopped by SIGTERM" in r.output
    assert (out / "checkpoint.pt").is_file()
    assert _leftovers(tmp) == []


def test_rerun_is_refused_and_overwrite_clears_only_the_old_scan(tmp_path, reference):
    out, tmp = tmp_path / "scan", tmp_path / "tmp"
    import shutil
    shutil.copytree(reference, out)
    (out / "captures" / "train" / "cand_999.png").write_bytes(b"stale")   # an older scan's view
    (out / "notes.txt").write_text("mine")                                  # the user's own file
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*")}
    r = _run("scan", "--out", out, *SMALL, tmp=tmp)
    assert r.p.returncode == 2
    assert r.output.strip() == (f"auto3r: error: {out} already holds a scan (asset.ply, asset.splat, asset.spz); "
                                f"pass --overwrite to replace it, --resume to continue it, or choose another --out")
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*")} == before     # nothing touched
    r = _run("scan", "--out", out, *SMALL, "--overwrite", tmp=tmp)
    assert r.p.returncode == 0, r.output
    assert not (out / "captures" / "train" / "cand_999.png").exists()
    assert (out / "notes.txt").read_text() == "mine"
    listed = {v["image"] for v in json.loads((out / "captures/train/cameras.json").read_text())["views"]}
    assert {p.name for p in (out / "captures" / "train").glob("*.png")} == listed
    _same_scan(out, reference)
    done = _run("scan", "--resume", out, tmp=tmp)
    assert done.p.returncode == 2 and "is complete; nothing to resume" in done.output
    bad = _run("scan", "--resume", out, "--views", "9", tmp=tmp)
    assert bad.p.returncode == 2 and "drop --views" in bad.output
    assert _leftovers(tmp) == []
