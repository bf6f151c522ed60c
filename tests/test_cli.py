"""The ``auto3r`` command line end to end: real bpy (Cycles) in a subprocess, real training."""
from __future__ import annotations

import importlib.util
import json
import math
import os
from pathlib import Path
import subprocess
import sys

import numpy as np
import pytest

pytestmark = [pytest.mark.blender,
              pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="needs the bpy module")]

TINY = ["--views", "4", "--eval-views", "2", "--validation-views", "2", "--resolution", "32", "--iterations", "60",
        "--samples", "4"]
OUTPUTS = ("asset.ply", "asset.splat", "asset.spz", "captures/train/cameras.json", "captures/eval/cameras.json",
           "captures/transforms.json", "metrics.json", "compare.png")


def _command() -> list[str]:
    script = Path(sys.executable).with_name("auto3r")
    if script.is_file() and os.access(script, os.X_OK):
        return [str(script)]
    return [sys.executable, "-m", "auto3r.auto3r_addon.cli"]


def auto3r(*args, cwd=None, timeout=240) -> subprocess.CompletedProcess:
    # one numba thread: on a shared 2-core machine oversubscribed numba threads are several times
    # slower (results do not depend on the thread count; see test_train.py)
    env = {**os.environ, "NUMBA_NUM_THREADS": "1"}
    return subprocess.run(_command() + [str(a) for a in args], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd, env=env)


def _check_scan(out: Path, views: int, eval_views: int, iterations: int) -> dict:
    for rel in OUTPUTS + ("checkpoint.pt",):
        assert (out / rel).is_file() and (out / rel).stat().st_size > 0, rel
    assert len(list((out / "captures" / "train").glob("*.png"))) == views
    assert len(list((out / "captures" / "eval").glob("*.png"))) == eval_views
    assert [p for p in out.rglob("*") if p.name.startswith(".") or p.name.endswith(".tmp")] == []
    m = json.loads((out / "metrics.json").read_text())
    for key in ("psnr_mean", "psnr_worst5", "ssim_mean", "ssim_worst5", "seconds"):
        assert isinstance(m[key], float) and math.isfinite(m[key]), (key, m.get(key))
    assert m["iterations"] == iterations and m["views"] == views and m["n_eval_views"] == eval_views
    assert m["completed"] is True and m["nan_recoveries"] == 0
    assert isinstance(m["gaussians"], int) and m["gaussians"] > 0
    assert 0 < m["ssim_mean"] <= 1 and m["psnr_worst5"] <= m["psnr_mean"]
    from auto3r.core.assets.formats import read_ply, read_splat
    assert read_ply(out / "asset.ply").means.shape == (m["gaussians"], 3)
    assert read_splat(out / "asset.splat").means.shape == (m["gaussians"], 3)
    from auto3r.core.assets.spz import read_spz
    np.testing.assert_allclose(read_spz(out / "asset.spz").means, read_ply(out / "asset.ply").means, atol=1e-3)
    from PIL import Image
    with Image.open(out / "compare.png") as im:
        assert im.mode == "RGB" and im.size[0] > 0
    return m


def test_tiny_scan_of_the_default_object(tmp_path):
    out = tmp_path / "scan"
    r = auto3r("scan", "--out", out, *TINY, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "error" not in r.stderr.lower(), r.stderr
    assert "PSNR" in r.stdout
    m = _check_scan(out, views=4, eval_views=2, iterations=60)
    assert m["object"] == "suzanne" and m["psnr_mean"] > 10


def test_scan_of_a_mesh_file(tmp_path):
    ext = ".stl"  # the OBJ importer is exercised by the bad-input cases below
    import trimesh
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    mesh.apply_translation([0.3, -0.2, 0.1])
    path = tmp_path / f"ball{ext}"
    mesh.export(path)
    out = tmp_path / "scan"
    r = auto3r("scan", "--out", out, "--object", path, "--views", "4", "--eval-views", "1",
               "--resolution", "32", "--iterations", "20", "--samples", "2", "--init-points", "500",
               cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    m = _check_scan(out, views=4, eval_views=1, iterations=20)
    assert m["object"] == str(path)
    assert m["setup"]["radius"] == pytest.approx(0.5, rel=0.02)
    assert m["setup"]["distance"] > m["setup"]["radius"] and m["gaussians"] > 0
    assert m["config"]["init_points"] == 500 and m["format_version"] == 1


# --- bad input: exit status 2, one "auto3r: error:" line, nothing written -----------------------

def _bad_cases(tmp: Path) -> dict:
    (tmp / "model.3ds").write_bytes(b"Kaydara FBX Binary  \x00")
    (tmp / "points.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")  # vertices, no faces
    (tmp / "empty.obj").write_text("")
    (tmp / "a_file").write_text("not a folder\n")
    return {
        "missing mesh": (["--object", tmp / "no_such_mesh.obj"], "not found"),
        "unsupported extension": (["--object", tmp / "model.3ds"], "unsupported file type"),
        "mesh without faces": (["--object", tmp / "points.obj"], "empty mesh"),
        "empty obj file": (["--object", tmp / "empty.obj"], "no mesh"),
        "out under a file": (["--out", tmp / "a_file" / "scan"], "output folder"),
        "out under /proc": (["--out", "/proc/auto3r-no-such-dir/scan"], "output folder"),
        "camera inside the object": (["--distance", "0.5"], "inside the object"),
        "zero views": (["--views", "0"], "--views"),
    }


CASE_IDS = ["missing mesh", "unsupported extension", "mesh without faces", "empty obj file",
            "out under a file", "out under /proc", "camera inside the object", "zero views"]


@pytest.mark.parametrize("case", CASE_IDS)
def test_bad_input_fails_cleanly(tmp_path, case):
    args, fragment = _bad_cases(tmp_path)[case]
    before = sorted(p.name for p in tmp_path.iterdir())
    out = tmp_path / "scan"
    if "--out" not in args:
        args = ["--out", out] + args
    # tiny settings first, so the case's own option wins where it repeats one
    r = auto3r("scan", *TINY, *args, cwd=tmp_path)
    assert r.returncode == 2, (r.returncode, r.stdout[-2000:], r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("auto3r: error: ") and fragment in lines[0], lines[0]
    assert "Traceback" not in r.stdout
    # nothing half-written: the output folder holds no file (it may exist, empty)
    assert not out.exists() or list(out.rglob("*")) == [], sorted(map(str, out.rglob("*")))
    assert sorted(p.name for p in tmp_path.iterdir() if p.name != "scan") == before


@pytest.mark.parametrize("policy", ["default", "active", "auto3r-paper", "fisherrf", "fixed"])
def test_active_and_fixed_scans(tmp_path, policy):
    """The default (auto) is fixed views on the sphere; --mode active selects with auto3r; naming
    a policy selects with it."""
    out = tmp_path / "scan"
    mode = {"fixed": ["--mode", "fixed"], "default": [], "active": ["--mode", "active"]}.get(policy, ["--policy", policy])
    r = auto3r("scan", "--out", out, *mode, "--views", "6", "--candidates", "10",
               "--eval-views", "2", "--resolution", "32", "--iterations", "200", "--samples", "4",
               "--init-points", "800", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    m = _check_scan(out, views=6, eval_views=2, iterations=200)
    if policy in ("fixed", "default"):
        assert m["steps"] == [] and m["captured"] == list(range(6)) and m["config"]["mode"] == "fixed"
        assert "well-spread views (fixed mode)" in r.stdout
        return
    assert m["config"]["mode"] == "active"
    assert m["config"]["policy"] == ("auto3r" if policy == "active" else policy)
    # the measured recipe: chosen on a provisional reconstruction of half the budget, 4 views a selection
    assert m["config"]["select_iterations"] == 100 and m["config"]["views_per_step"] == 4
    assert len(m["steps"]) == 1 and len(m["captured"]) == 6 == len(set(m["captured"]))
    for s in m["steps"]:
        assert s["selected"] == s["batch"][0] and s["batch"] == m["captured"][4:] and s["selection_ms"] > 0
        assert math.isfinite(s["psnr_mean"]) and math.isfinite(s["psnr_worst5"])
        # the pool: fixed mode's 6 views and the 10 candidates; offered: those in a plan view's open cell
        assert 0 < len(s["scores"]) <= 6 + 10 - s["views"]
    assert set(m["captured"][:4]) <= set(range(6))          # the first views are the plan's
    assert f"selected candidates {m['captured'][4]}, {m['captured'][5]} at iteration" in r.stdout


@pytest.mark.parametrize("content", [b"", b"garbage, not torch"])
def test_bad_uq_weights_are_a_clear_error_before_any_work(tmp_path, content):
    w = tmp_path / "weights.pt"
    if content:
        w.write_bytes(content)
    r = auto3r("scan", "--out", tmp_path / "scan", "--uq-weights", w, *TINY, cwd=tmp_path)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("auto3r: error:") and "weights" in lines[0]
    assert "uq-train" in lines[0]
    assert not (tmp_path / "scan" / "metrics.json").exists()


def test_old_policy_names_warn_in_one_line_and_research_variants_are_refused(tmp_path):
    # an old name is accepted with one warning line; the scan goes on (here to a missing mesh's error)
    r = auto3r("scan", "--out", tmp_path / "scan", "--policy", "auto3r-photo", "--object", tmp_path / "no.obj",
               *TINY, cwd=tmp_path)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 2, r.stderr
    assert lines[0].startswith("auto3r: warning: policy 'auto3r-photo' is deprecated") and "--policy auto3r" in lines[0]
    assert lines[1].startswith("auto3r: error:") and "no.obj" in lines[1]
    r = auto3r("scan", "--out", tmp_path / "scan", "--policy", "auto3r-gain", *TINY, cwd=tmp_path)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "research variant" in lines[0] and "auto3r-paper" in lines[0]
    assert not (tmp_path / "scan").exists()


def test_a_stop_rule_off_the_calibration_is_refused_before_any_work(tmp_path):
    r = auto3r("scan", "--out", tmp_path / "scan", "--stop-at", "30", *TINY, "--validation-views", "0",
               cwd=tmp_path)     # 32 px, the uncertainty model's estimate
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "calibrated for 64-128 px views only, not 32 px" in lines[0]
    assert "[auto3r] object" not in r.stdout and not (tmp_path / "scan").exists()


def test_unknown_policy_is_a_clear_error(tmp_path):
    r = auto3r("scan", "--out", tmp_path / "scan", "--policy", "oracle", *TINY, cwd=tmp_path)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("auto3r: error:") and "policy" in lines[0]
