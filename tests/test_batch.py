"""``auto3r batch`` end to end on real files: every object in its own process (the real bpy
module, real Cycles renders), a corrupt, an empty, a hanging, a crashing and a memory-hungry
object among good ones in five formats; a SIGKILL of the batch mid-object; reruns; Ray.

The hang, crash and memory objects are real files made to misbehave through the worker's
test hook (AUTO3R_BATCH_FAULT): a real SIGSEGV, a real endless loop, real allocations.
"""
from __future__ import annotations

import csv
import importlib.util
import json
import os
from pathlib import Path
import re
import shutil
import signal
import socket
import subprocess
import sys
import time

import pytest

from auto3r.core.batch.inputs import BatchInputError, Item, assign_names, expand_inputs, open_manifest

REPO = Path(__file__).resolve().parents[1]
AUTO3R = [sys.executable, "-m", "auto3r.auto3r_addon.cli"]
TINY = ["--quality", "preview", "--resolution", "32", "--samples", "2", "--iterations", "60", "--views", "3",
        "--initial-views", "2", "--candidates", "6", "--eval-views", "2", "--init-points", "300", "--warmup", "10",
        "--hdri", "studio", "--checkpoint-every", "20"]
FAULTS = "hang:hang,crash:crash,hog:memory"
TIMEOUT = "30"
EXPECTED = {"crate": "ok", "monkey": "ok", "cone": "ok", "other-cone": "ok", "shelf-Bottle": "ok",
            "broken": "error", "empty": "error", "hang": "timeout", "crash": "crashed", "hog": "out-of-memory"}
needs_bpy = pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="needs the bpy module")


# --- inputs and names (no Blender) -----------------------------------------------------------

def test_inputs_folders_globs_lists_and_blend_objects(tmp_path):
    (tmp_path / "a" / "deep").mkdir(parents=True)
    (tmp_path / "b").mkdir()
    for p in ("a/chair.obj", "a/deep/lamp.glb", "b/chair.obj", "b/notes.txt.bak", "a/chair.mtl", "b/scene.blend"):
        (tmp_path / p).write_bytes(b"x")
    (tmp_path / "a" / ".hidden.obj").write_bytes(b"x")
    (tmp_path / "lists").mkdir()
    (tmp_path / "lists" / "more.txt").write_text("# a comment\n../b/chair.obj\n\n../b/scene.blend:Table\nmissing.stl\n")
    items = expand_inputs([str(tmp_path / "a"), str(tmp_path / "b" / "*.obj"), "@" + str(tmp_path / "lists" / "more.txt")])
    keys = [i.key for i in items]
    assert keys == [str(tmp_path / "a/chair.obj"), str(tmp_path / "a/deep/lamp.glb"), str(tmp_path / "b/chair.obj"),
                    str(tmp_path / "b/scene.blend") + ":Table", str(tmp_path / "lists/missing.stl")]
    assert items[3].blend_object == "Table" and items[3].problem is None
    assert items[4].problem.startswith("file not found")       # a list's bad entry: an error row, not a stop
    names = assign_names(items, {})
    assert names[keys[0]] == "chair" and names[keys[2]] == "b-chair" and names[keys[3]] == "scene-Table"
    # names persist: a rerun with the files in another order keeps every name
    assert assign_names(list(reversed(items)), names) == names
    (tmp_path / "z.txt").write_text("a/chair.obj\n")
    assert [i.key for i in expand_inputs([str(tmp_path / "z.txt")])] == [keys[0]]
    for bad, msg in ([str(tmp_path / "nope.obj")], "not found"), ([str(tmp_path / "*.fbx")], "no mesh files match"), \
            ([], "no inputs"), (["@" + str(tmp_path / "none.txt")], "list file"):
        with pytest.raises(BatchInputError, match=msg):
            expand_inputs(bad)
    explicit = expand_inputs([str(tmp_path / "b" / "notes.txt.bak")])   # named explicitly: an error row
    assert "unsupported file type '.bak'" in explicit[0].problem


def test_manifest_keeps_names_and_refuses_other_settings(tmp_path):
    out = tmp_path / "out"
    items = [Item(str(tmp_path / "x" / "a.obj")), Item(str(tmp_path / "y" / "a.obj"))]
    m = open_manifest(out, {"views": 20}, items)
    assert sorted(m["objects"].values()) == ["a", "y-a"]
    m2 = open_manifest(out, {"views": 20}, items[::-1] + [Item(str(tmp_path / "z" / "a.obj"))])
    assert m2["objects"][items[0].key] == "a" and m2["objects"][str(tmp_path / "z" / "a.obj")] == "z-a"
    with pytest.raises(BatchInputError, match="other scan settings .*views 20 there, 12 now"):
        open_manifest(out, {"views": 12}, items)
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "thesis.tex").write_text("x")
    with pytest.raises(BatchInputError, match="not empty and holds no batch"):
        open_manifest(tmp_path / "busy", {"views": 20}, items)


# --- the batch end to end ----------------------------------------------------------------------

@pytest.fixture(scope="module")
def fixtures(tmp_path_factory):
    root = tmp_path_factory.mktemp("batch_inputs")
    subprocess.run([sys.executable, str(REPO / "tests" / "batch_fixtures.py"), str(root)], check=True,
                   capture_output=True, timeout=300)
    for src, dst in (("props/cone.stl", "bad/hang.stl"), ("props/ring.ply", "bad/crash.ply"),
                     ("props/cone.stl", "bad/hog.stl")):
        shutil.copy(root / src, root / dst)
    (root / "props" / "ring.ply").unlink()      # ring.ply only as the crashing object
    (root / "props" / "gem.glb").rename(root / "gem.glb")   # the GLB: the bad one is enough here
    return root


def _inputs(root: Path) -> list[str]:
    # the bad ones first: the hang's timeout then overlaps the good scans
    return [str(root / "bad"), str(root / "props"), str(root / "other" / "cone.stl"),
            str(root / "shelf.blend") + ":Bottle"]


def _batch(inputs, out, *extra, faults=FAULTS, timeout=600, wait=True, cwd=None):
    env = {**os.environ, "AUTO3R_BATCH_FAULT": faults, "PYTHONNOUSERSITE": "1"}
    cmd = AUTO3R + ["batch", *inputs, "--out", str(out), "--timeout", TIMEOUT, "--max-memory", "2500", *TINY, *extra]
    if not wait:
        return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True,
                                cwd=cwd)
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout, cwd=cwd)


def _rows(out: Path) -> dict:
    with open(out / "summary.csv") as f:
        return {r["name"]: r for r in csv.DictReader(f)}


def _workers_of(out: Path) -> list[int]:
    """Processes still running a scan of this batch (their command line names its folder)."""
    pids = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                if str(out) in (p / "cmdline").read_bytes().decode(errors="replace"):
                    pids.append(int(p.name))
            except OSError:
                pass
    return pids


def _check_complete(out: Path) -> None:
    """Every object finished with its expected status, its files whole, nothing half-written."""
    from auto3r.core.assets.formats import read_ply
    rows = _rows(out)
    assert {n: r["status"] for n, r in rows.items()} == EXPECTED
    for name, status in EXPECTED.items():
        folder = out / "objects" / name
        marker = json.loads((folder / "done.json").read_text())
        assert marker["status"] == status
        if status == "ok":
            metrics = json.loads((folder / "metrics.json").read_text())
            assert len(read_ply(folder / "asset.ply").means) == metrics["gaussians"] == int(rows[name]["gaussians"])
            assert all((folder / f).exists() for f in metrics["files"] + ["thumb_gt.png", "thumb_recon.png", "log.txt"])
            assert float(rows[name]["psnr_mean"]) == pytest.approx(metrics["psnr_mean"], abs=1e-4)
        else:
            assert rows[name]["error"]
    assert "no mesh" in rows["empty"]["error"] and "broken.glb" in rows["broken"]["error"]
    assert "SIGSEGV" in rows["crash"]["error"] and "30 s timeout" in rows["hang"]["error"]
    assert "2500 MB limit" in rows["hog"]["error"]
    assert not [p for p in out.rglob("*") if ".tmp" in p.name or p.name in (".result.json", ".job.json")]


@pytest.fixture(scope="module")
def local_batch(fixtures, tmp_path_factory):
    """A batch killed with SIGKILL mid-object, then rerun to its end (2 workers)."""
    out = tmp_path_factory.mktemp("batch") / "out"
    proc = _batch(_inputs(fixtures), out, "--workers", "2", wait=False)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:   # kill once some objects are done and others are being scanned
        done = list(out.glob("objects/*/done.json"))
        busy = [p for p in out.glob("objects/*/log.txt") if not (p.parent / "done.json").exists()
                and p.parent.name in ("crate", "monkey", "cone", "other-cone", "shelf-Bottle")]
        if len(done) >= 3 and busy:
            break
        assert proc.poll() is None, proc.stdout.read().decode()
        time.sleep(0.2)
    else:
        pytest.fail("the batch finished no object in 300 s")
    os.killpg(proc.pid, signal.SIGKILL)   # the driver and everything in its group
    proc.wait()
    time.sleep(0.5)
    assert not _workers_of(out), "a scan outlived its killed batch"
    finished_before = {p.parent.name for p in out.glob("objects/*/done.json")}
    assert EXPECTED.keys() - finished_before, "nothing was in flight"
    r = _batch(_inputs(fixtures), out, "--workers", "2")
    assert r.returncode == 3, r.stdout + r.stderr          # 3: the batch ended, some objects failed
    assert f"{len(finished_before)} already finished" in r.stderr
    return out, finished_before


@needs_bpy
@pytest.mark.slow
def test_batch_isolates_failures_survives_sigkill_and_resumes(local_batch, fixtures):
    out, finished_before = local_batch
    _check_complete(out)
    for name in finished_before:    # finished before the kill: not scanned again
        assert json.loads((out / "objects" / name / "done.json").read_text())["attempts"] == 1
    report = (out / "report.html").read_text()
    assert "http://" not in report and "https://" not in report          # self-contained
    assert report.count('src="data:image/png;base64,') == 2 * 5
    # a rerun does no work: no object's log or marker changes
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("objects/*/*") if p.name in ("done.json", "log.txt")}
    r = _batch(_inputs(fixtures), out, "--workers", "2", timeout=120)
    assert r.returncode == 3 and "0 to do, 10 already finished" in r.stderr
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    r = _batch(_inputs(fixtures), out, "--dry-run", timeout=120)
    plans = dict(line.split()[:2] for line in r.stdout.splitlines())
    assert r.returncode == 0 and plans.keys() == EXPECTED.keys() and set(plans.values()) == {"done"}


@needs_bpy
@pytest.mark.slow
def test_retry_failed_rescans_only_the_failures(local_batch, fixtures, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(local_batch[0], out)
    ok_before = {n: (out / "objects" / n / "done.json").read_text() for n, s in EXPECTED.items() if s == "ok"}
    r = _batch(_inputs(fixtures), out, "--workers", "2", "--retry-failed", faults="", timeout=300)
    assert r.returncode == 3, r.stdout + r.stderr     # the corrupt and the empty file still fail
    assert "5 to do, 5 already finished" in r.stderr
    rows = _rows(out)
    assert {n: r["status"] for n, r in rows.items() if r["status"] != "ok"} == {"broken": "error", "empty": "error"}
    assert all((out / "objects" / n / "done.json").read_text() == t for n, t in ok_before.items())
    assert json.loads((out / "objects" / "crash" / "done.json").read_text())["attempts"] == 2


@needs_bpy
def test_batch_bad_input_is_one_line_and_exit_2(tmp_path, fixtures):
    r = _batch([str(tmp_path / "nothing_here.obj")], tmp_path / "o", timeout=120)
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "not found" in r.stderr
    r = _batch([str(fixtures / "gem.glb")], tmp_path / "o2", "--views", "0", timeout=120)
    assert r.returncode == 2 and "--views must be at least 1" in r.stderr
    assert not (tmp_path / "o2" / "batch.json").exists()
    r = _batch([str(fixtures / "gem.glb")], tmp_path / "o4", "--ray", f"127.0.0.1:{_free_port()}", timeout=120)
    assert r.returncode == 2 and "cannot reach the Ray cluster" in r.stderr and not (tmp_path / "o4").exists()
    # the same command line through blender_cli.py (what `blender --background --python` runs)
    r = subprocess.run([sys.executable, str(REPO / "blender_cli.py"), "--", "batch", str(tmp_path / "none.glb"),
                        "--out", str(tmp_path / "o3")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.startswith("auto3r: error: input") and "not found" in r.stderr


@needs_bpy
def test_two_batches_into_one_folder_one_waits_for_the_other(fixtures, tmp_path):
    from auto3r.core.folderlock import LOCK_NAME, read_holder
    out, inputs, longer = tmp_path / "out", [str(fixtures / "props" / "crate.obj")], ["--iterations", "200"]
    a = _batch(inputs, out, *longer, wait=False)
    deadline = time.monotonic() + 120
    while read_holder(out).get("pid") != a.pid:      # A holds its folder before it scans anything
        assert a.poll() is None and time.monotonic() < deadline, a.stdout.read().decode()
        time.sleep(0.05)
    b = _batch(inputs, out, *longer, timeout=120)
    assert a.poll() is None, "batch A ended before B was refused: give A more iterations"
    assert b.returncode == 2 and b.stderr.count("\n") == 1, b.stdout + b.stderr
    assert b.stderr.startswith(f"auto3r: error: {out} is in use by auto3r batch (pid {a.pid} on "), b.stderr
    assert a.wait(timeout=300) == 0, a.stdout.read().decode()
    assert not (out / LOCK_NAME).exists()
    b = _batch(inputs, out, *longer, timeout=120)    # A is gone: B runs, and finds A's object finished
    assert b.returncode == 0 and "1 objects in" in b.stderr and "0 to do, 1 already finished" in b.stderr, b.stderr
    assert json.loads((out / "objects" / "crate" / "done.json").read_text())["attempts"] == 1


@needs_bpy
def test_a_batch_inside_its_input_folder_has_only_the_user_s_objects(fixtures, tmp_path):
    """``auto3r batch props --out props/out`` twice, props holding a link back to itself."""
    props = tmp_path / "props"
    props.mkdir()
    for f in ("crate.obj", "crate.mtl", "crate_checker.png", "cone.stl"):
        shutil.copy(fixtures / "props" / f, props / f)
    (props / "again").symlink_to(".")
    runs = []
    for _ in range(2):
        r = _batch(["props"], "props/out", cwd=tmp_path, timeout=300)
        assert r.returncode == 0, r.stdout + r.stderr
        runs.append((r.stderr, _rows(props / "out")))
    assert list(runs[0][1]) == list(runs[1][1]) == ["cone", "crate"]
    assert {n: r["source"] for n, r in runs[1][1].items()} == {"cone": str(props / "cone.stl"),
                                                                "crate": str(props / "crate.obj")}
    assert "0 to do, 2 already finished" in runs[1][0]
    assert [line for line in runs[1][0].splitlines() if "skipped" in line] == [
        "[auto3r] skipped props/again (the same folder as props, searched already)",
        "[auto3r] skipped props/out (this batch's output)"]
    assert len(json.loads((props / "out" / "batch.json").read_text())["objects"]) == 2


def test_progress_line_counts_failures_and_eta():
    import io
    from auto3r.core.batch.driver import Progress
    from auto3r.core.batch.runner import Outcome
    stream = io.StringIO()
    p = Progress(total=4, skipped=2, workers=2, stream=stream)
    p.finished("duck", Outcome("ok", None, 100.0, result={"metrics": {"psnr_mean": 27.25}}), ["bunny"])
    p.finished("bad", Outcome("error", "broken.glb: not a glTF", 20.0), ["bunny"])
    lines = stream.getvalue().splitlines()
    assert lines[0].startswith("[auto3r] batch 3/6: duck ok, PSNR 27.25 dB (100 s); ETA 2.5 min")
    assert lines[1].startswith("[auto3r] batch 4/6: bad error: broken.glb: not a glTF (20 s)")
    assert p.line(["bunny", "lamp"]) == "[################........] 4/6 objects, 1 failed  now: bunny, lamp  ETA 60 s"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def ray_cluster():
    pytest.importorskip("ray")
    ray_cli = str(Path(sys.executable).parent / "ray")
    port = _free_port()
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    subprocess.run([ray_cli, "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}", "--num-cpus=2",
                    "--include-dashboard=false", "--disable-usage-stats"], check=True, capture_output=True,
                   timeout=180, env=env)
    try:
        yield f"127.0.0.1:{port}"
    finally:
        subprocess.run([ray_cli, "stop", "--force"], capture_output=True, timeout=120)


def _comparable(out: Path) -> dict:
    keep = ("source", "status", "error", "psnr_mean", "psnr_worst5", "ssim_mean", "gaussians", "views",
            "iterations", "asset_ply_bytes", "asset_splat_bytes", "asset_spz_bytes")
    rows = {n: {k: r[k] for k in keep} for n, r in _rows(out).items()}
    for r in rows.values():   # the memory an out-of-memory object had reached when it was stopped varies
        r["error"] = re.sub(r"used \d+ MB", "used N MB", r["error"])
    return rows


def _report_shape(out: Path) -> list:
    html = (out / "report.html").read_text()
    return re.findall(r'<tr id="([^"]+)">.*?class="status \w+">([^<]+)<', html)


# on Ray: a good mesh file, a .blend object, a crash, a memory hog, a corrupt and an empty file (the
# hang's timeout is the same ObjectRun code inside a Ray task as locally, and costs 30 s)
RAY_SUBSET = ("crate", "shelf-Bottle", "crash", "hog", "broken", "empty")


@needs_bpy
@pytest.mark.slow
def test_batch_on_a_local_ray_cluster_matches(local_batch, fixtures, ray_cluster, tmp_path):
    out = tmp_path / "ray"
    inputs = [str(fixtures / f) for f in ("props/crate.obj", "bad/crash.ply", "bad/hog.stl", "bad/broken.glb",
                                          "bad/empty.obj")] + [str(fixtures / "shelf.blend") + ":Bottle"]
    r = _batch(inputs, out, "--ray", ray_cluster, "--workers", "2", "--ray-transfer", "return")
    assert r.returncode == 3, r.stdout + r.stderr
    local = local_batch[0]
    assert _comparable(out) == {n: row for n, row in _comparable(local).items() if n in RAY_SUBSET}
    assert {n: json.loads((out / "objects" / n / "done.json").read_text())["status"] for n in RAY_SUBSET} == \
        {n: EXPECTED[n] for n in RAY_SUBSET}
    assert sorted(_report_shape(out)) == sorted(t for t in _report_shape(local) if t[0] in RAY_SUBSET)
    for name in RAY_SUBSET:   # the same scans, bit for bit
        if EXPECTED[name] == "ok":
            assert (out / "objects" / name / "asset.ply").read_bytes() == (local / "objects" / name / "asset.ply").read_bytes()
    files = lambda root, n: sorted(str(p.relative_to(root)) for p in (root / "objects" / n).rglob("*"))
    assert files(out, "crate") == files(local, "crate")   # a returned folder is the whole folder
    assert not [p for p in out.rglob("*") if ".tmp" in p.name or p.name in (".result.json", ".job.json")]


@needs_bpy
@pytest.mark.slow
def test_sigterm_stops_the_batch_and_a_rerun_continues_from_the_checkpoints(fixtures, tmp_path):
    out = tmp_path / "out"
    inputs = [str(fixtures / "props" / "crate.obj")]
    longer = ["--iterations", "400"]       # after TINY: long enough to stop mid-training
    proc = _batch(inputs, out, *longer, wait=False)
    logs = [out / "objects" / "crate" / "log.txt"]
    deadline = time.monotonic() + 240
    while not all(p.exists() and "train 100/400" in p.read_text() for p in logs):
        assert proc.poll() is None and time.monotonic() < deadline, proc.stdout.read().decode()
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    text = proc.communicate(timeout=60)[0].decode()
    assert proc.returncode == 143, text
    assert "rerun the same command to continue" in text
    folder = out / "objects" / "crate"    # stopped, not failed: no marker, the checkpoint kept
    assert not (folder / "done.json").exists() and (folder / "checkpoint.pt").exists()
    assert _rows(out)["crate"]["status"] == "pending"
    r = _batch(inputs, out, *longer, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    marker = json.loads((folder / "done.json").read_text())
    assert (marker["status"], marker["how"]) == ("ok", "resumed")
    assert "resuming at iteration" in (folder / "log.txt").read_text()
