"""Nothing lost when two things touch one folder, or the disk fills: one writer per scan folder
(real processes: a running scan, a second one with --overwrite / --resume, a SIGKILL), the
panel refused a folder the CLI holds, and a full disk (a real small tmpfs) ending in one line
with a folder that resumes."""
from __future__ import annotations

import importlib.util
import json
import os
from pathlib import Path
import shutil
import signal
import subprocess
import sys
import time

import pytest

from auto3r.core.fileio import NoSpace, atomic_path, atomic_write_bytes
from auto3r.core.folderlock import LOCK_NAME, FolderBusy, FolderLock, read_holder
from test_cli import _command
from test_robustness import SMALL, Run

# a whole scan in a few seconds, with checkpoints along the way
TINY = ["--views", "5", "--initial-views", "3", "--candidates", "10", "--eval-views", "2", "--resolution", "32",
        "--iterations", "150", "--samples", "4", "--warmup", "30", "--init-points", "1000", "--checkpoint-every", "50"]
# a scan that runs long enough to be met by another (it is killed)
LONG = [*SMALL, "--iterations", "8000"]   # a progress line every 400 iterations
needs_bpy = pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="needs the bpy module")


def _auto3r(*args, tmp: Path, timeout: float = 240) -> subprocess.CompletedProcess:
    tmp.mkdir(exist_ok=True)
    env = {**os.environ, "NUMBA_NUM_THREADS": "1", "TMPDIR": str(tmp)}
    return subprocess.run(_command() + [str(a) for a in args], capture_output=True, text=True, timeout=timeout,
                          env=env)


def _one_line(r: subprocess.CompletedProcess) -> str:
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, (r.returncode, r.stderr)
    assert lines[0].startswith("auto3r: error: ") and "Traceback" not in r.stdout
    return lines[0]


# --- the lock itself --------------------------------------------------------------------------

def test_one_holder_per_folder_and_a_dead_holders_lock_is_taken_over(tmp_path):
    a = FolderLock(tmp_path / "s", "auto3r scan").acquire()
    assert read_holder(tmp_path / "s")["pid"] == os.getpid()
    with pytest.raises(FolderBusy, match=rf"in use by auto3r scan \(pid {os.getpid()} on "):
        FolderLock(tmp_path / "s").acquire()       # a second holder, even in the same process
    a.check()
    a.release()
    assert not (tmp_path / "s" / LOCK_NAME).exists()
    # a process that dies holding the lock (SIGKILL) leaves its file; the next holder takes it over
    code = (f"import os, sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); "
            f"from auto3r.core.folderlock import FolderLock; FolderLock({str(tmp_path / 's')!r}, 'doomed').acquire(); "
            f"print(os.getpid(), flush=True); import time; time.sleep(60)")
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    pid = int(p.stdout.readline())
    with pytest.raises(FolderBusy, match=f"doomed \\(pid {pid} "):
        FolderLock(tmp_path / "s").acquire()
    p.kill()
    p.wait()
    assert read_holder(tmp_path / "s")["pid"] == pid            # stale
    b = FolderLock(tmp_path / "s", "next").acquire()
    assert b.took_over["pid"] == pid and read_holder(tmp_path / "s")["what"] == "next"
    b.release()


def test_a_holder_knows_when_its_folder_was_taken_from_it(tmp_path):
    lock = FolderLock(tmp_path / "s").acquire()
    (tmp_path / "s" / LOCK_NAME).unlink()                      # e.g. the folder was deleted and made again
    with pytest.raises(Exception, match="removed or taken over by another process"):
        lock.check()
    lock.release()


# --- scans in real processes ------------------------------------------------------------------

@pytest.mark.blender
@needs_bpy
def test_overwrite_and_resume_are_refused_while_a_scan_runs_and_allowed_once_it_is_gone(tmp_path):
    out, tmp = tmp_path / "s", tmp_path / "tmp"
    a = Run("scan", "--out", out, *LONG, tmp=tmp)
    a.wait_for("train 400/")                       # running, its checkpoint and views on disk
    held = read_holder(out)
    assert held["pid"] == a.p.pid and held["what"] == "auto3r scan"
    before = sorted(p.name for p in (out / "checkpoint_views").iterdir())
    for flags in (["--out", out, "--overwrite", *SMALL], ["--resume", out], ["--out", out, *SMALL]):
        line = _one_line(_auto3r("scan", *flags, tmp=tmp))
        assert f"{out} is in use by auto3r scan (pid {a.p.pid} on " in line, line
    assert (out / "checkpoint.pt").is_file()       # nothing of A's was removed
    assert set(before) <= {p.name for p in (out / "checkpoint_views").iterdir()}
    a.p.kill()                                     # SIGKILL: the lock file stays, its flock does not
    a.finish()
    assert read_holder(out)["pid"] == a.p.pid
    r = _auto3r("scan", "--out", out, "--overwrite", *TINY, tmp=tmp)
    assert r.returncode == 0, r.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["iterations"] == 150 and not (out / LOCK_NAME).exists()


@pytest.mark.blender
@needs_bpy
def test_the_panel_is_refused_a_folder_a_cli_scan_holds(tmp_path):
    import bpy
    import auto3r
    from auto3r.auto3r_addon.scene import build_default_object
    out, tmp = tmp_path / "s", tmp_path / "tmp"
    a = Run("scan", "--out", out, *LONG, tmp=tmp)
    try:
        a.wait_for("train 400/")
        bpy.ops.wm.read_factory_settings(use_empty=True)
        auto3r.register()
        try:
            obj = build_default_object()
            bpy.context.view_layer.objects.active = obj
            s = bpy.context.scene.auto3r
            s.quality, s.resolution, s.iterations, s.samples = "CUSTOM", 32, 30, 4
            s.views, s.candidates, s.eval_views, s.output_dir, s.overwrite = 4, 6, 0, str(out), True
            with pytest.raises(RuntimeError, match=f"in use by auto3r scan \\(pid {a.p.pid} "):
                bpy.ops.auto3r.start_scan(mode='BLOCKING')
        finally:
            auto3r.unregister()
            bpy.ops.wm.read_factory_settings(use_empty=True)
        assert read_holder(out)["pid"] == a.p.pid and (out / "checkpoint.pt").is_file()
    finally:
        a.p.kill()
        a.finish()


# --- a full disk ------------------------------------------------------------------------------

def test_writes_that_run_out_of_space_say_so_and_keep_the_old_file(tmp_path):
    if not _can_mount():
        pytest.skip("cannot mount a tmpfs here (needs root or user namespaces)")
    code = (f"import sys; from pathlib import Path; from auto3r.core.fileio import atomic_write_bytes, NoSpace\n"
            f"d = Path(sys.argv[1]); atomic_write_bytes(d / 'a.bin', b'old' * 100)\n"
            f"try:\n    atomic_write_bytes(d / 'a.bin', b'x' * 3_000_000)\n"
            f"except NoSpace as e:\n    print('NOSPACE', e.needed, e.free > 0, e)\n")
    r = _in_tmpfs(tmp_path, "1m", f"{sys.executable} -c {_q(code)} $T")
    assert "NOSPACE 3000000 True no space left on the disk of" in r.stdout, r.stdout + r.stderr
    assert "writing a.bin needs 2.9 MB" in r.stdout and "OLD_KEPT" in r.stdout and "LEFT 0" in r.stdout


@pytest.mark.blender
@needs_bpy
def test_a_full_disk_ends_the_scan_with_one_line_and_a_folder_that_resumes(tmp_path):
    if not _can_mount():
        pytest.skip("cannot mount a tmpfs here (needs root or user namespaces)")
    tiny = TINY
    ref, tmp = tmp_path / "ref", tmp_path / "tmp"
    assert _auto3r("scan", "--out", ref, *tiny, tmp=tmp).returncode == 0
    total = sum(p.stat().st_size for p in ref.rglob("*") if p.is_file())
    final = sum(p.stat().st_size for p in ref.rglob("*") if p.is_file()
                and p.relative_to(ref).parts[0] in ("asset.ply", "asset.splat", "asset.spz", "compare.png",
                                                     "captures", "metrics.json"))
    size_kb = (total - final // 2) // 1024             # room for the scan, not for all of its outputs
    cmd = " ".join(_q(str(a)) for a in _command() + ["scan", "--out", "$T/s", *tiny])
    r = _in_tmpfs(tmp_path, f"{size_kb}k", f"env NUMBA_NUM_THREADS=1 TMPDIR={_q(str(tmp))} {cmd}; "
                  f"echo RC=$?; cp -a $T/s {_q(str(tmp_path / 'kept'))}")
    assert "RC=2" in r.stdout, r.stdout + r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("auto3r:")]
    assert len(lines) == 1 and lines[0].startswith("auto3r: error: no space left on the disk of "), r.stderr
    assert "/s" in lines[0] and ("needs" in lines[0]) and "auto3r scan --resume" in lines[0], lines[0]
    print(lines[0])
    kept = tmp_path / "kept"
    assert (kept / "checkpoint.pt").is_file() and not (kept / "metrics.json").exists()
    r = _auto3r("scan", "--resume", kept, tmp=tmp)       # with room again: it finishes
    assert r.returncode == 0, r.stderr
    m = json.loads((kept / "metrics.json").read_text())
    assert m["iterations"] == 150 and m["psnr_mean"] > 15


def _q(s: str) -> str:
    return "'" + s.replace("'", "'\\''") + "'" if not s.startswith("$T") else s


def _can_mount() -> bool:
    if shutil.which("unshare") is None and os.geteuid() != 0:
        return False
    r = subprocess.run(["unshare", "-rm", "sh", "-c", "mount -t tmpfs -o size=64k tmpfs /mnt"],
                       capture_output=True, timeout=30)
    return r.returncode == 0


def _in_tmpfs(tmp_path: Path, size: str, script: str) -> subprocess.CompletedProcess:
    """``script`` (sh) with $T a fresh tmpfs of ``size``, private to it (a user and mount namespace)."""
    mnt = tmp_path / "mnt"
    mnt.mkdir(exist_ok=True)
    body = (f"mount -t tmpfs -o size={size} tmpfs {_q(str(mnt))} && T={_q(str(mnt))} && {script}; "
            f"test -f $T/a.bin && grep -q old $T/a.bin && echo OLD_KEPT; "
            f"echo LEFT $(ls -A $T | grep -c '\\.tmp$')")
    return subprocess.run(["unshare", "-rm", "sh", "-c", body], capture_output=True, text=True, timeout=600)
