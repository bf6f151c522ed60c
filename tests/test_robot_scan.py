"""Robot-layout scans end to end (real bpy, real Cycles, real training, through ``api.scan``):
the trajectory export and its replay dry run, the captures equal to the planned camera poses,
the saved scan.blend replaying the plan, travel-aware selection, path mode, a pool smaller than the
views asked for, and bad input (the API and the command line)."""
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

from auto3r.core.robot.piper import CameraMount, camera_pose, from_sdk_units
from auto3r.core.scan.config import ConfigError, ScanConfig


@pytest.fixture(scope="module", autouse=True)
def _one_torch_thread(one_torch_thread):
    yield


pytestmark = [pytest.mark.blender,
              pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="needs the bpy module")]

# tiny settings: ~10 s a scan on 2 cores
TINY = dict(layout="robot", object_size=0.12, quality="preview", resolution=48, samples=4, iterations=300,
            warmup=50, views=6, initial_views=3, candidates=12, eval_views=4, init_points=1000,
            checkpoint_every=0)
TAU = 1.5       # the main scan is travel-aware: a view 1.5 robot seconds away counts half
ROBOT_FILES = ("trajectory.json", "trajectory.csv", "replay_piper.py", "scan.blend")


def _scan(out: Path, **kw) -> dict:
    import bpy
    from auto3r.auto3r_addon import api
    bpy.ops.wm.read_factory_settings(use_empty=True)
    returned = api.scan(ScanConfig(**{**TINY, **kw}), out=out, progress=None)
    m = json.loads((out / "metrics.json").read_text())     # as written (JSON keys are text)
    assert m["robot_seconds"] == returned["robot_seconds"] and m["moves"] == returned["moves"]
    return m


@pytest.fixture(scope="module")
def main_scan(tmp_path_factory):
    pytest.importorskip("bpy")
    out = tmp_path_factory.mktemp("robot_scan") / "scan"
    return out, _scan(out, travel=TAU)


@pytest.fixture(scope="module")
def path_scan(tmp_path_factory):
    pytest.importorskip("bpy")
    out = tmp_path_factory.mktemp("robot_path") / "scan"
    return out, _scan(out, path_frames=2, path_candidates=3, views=5)


def _json(p: Path) -> dict:
    return json.loads(p.read_text())


def _train_cameras(out: Path) -> dict[str, dict]:
    return {v["name"]: v for v in _json(out / "captures" / "train" / "cameras.json")["views"]}


def _capture_world(doc: dict, cap: dict) -> np.ndarray:
    """A trajectory.json capture's planned camera pose in the scene (OpenCV c2w, metres)."""
    T = np.array(cap["camera_base_mm"]["matrix"], np.float64)
    T[:3, 3] *= 1e-3
    return np.array(doc["base_world"], np.float64) @ T


def _check_robot_outputs(out: Path, m: dict) -> dict:
    for name in ROBOT_FILES:
        p = out / "robot" / name
        assert p.is_file() and p.stat().st_size > 0, name
    assert m["robot_seconds"] > 0 and isinstance(m["moves"], int) and m["moves"] >= 1
    assert m["completed"] is True and m["config"]["layout"] == "robot"
    doc = _json(out / "robot" / "trajectory.json")
    assert doc["robot_seconds"] == pytest.approx(m["robot_seconds"], abs=1e-6)
    assert len(doc["moves"]) == m["moves"]
    assert len(doc["samples"]["joints"]) == round(doc["robot_seconds"] / doc["dt"]) + 1
    # every training view is a capture of the arm, at the pose the plan expects
    cams = _train_cameras(out)
    caps = {c["name"]: c for c in doc["captures"]}
    assert set(caps) == set(cams) and len(caps) == len(doc["captures"])
    mount = CameraMount(*(doc["mount"][k] for k in ("x_mm", "y_mm", "z_mm", "roll_deg", "pitch_deg", "yaw_deg")))
    for name, c in caps.items():
        view = cams[name]["camera"]
        c2w = np.array(view["c2w"], np.float64)
        np.testing.assert_allclose(_capture_world(doc, c), c2w, rtol=1e-6, atol=1e-6, err_msg=name)
        # the capture's joints (SDK units) give that pose through the mount: the plan is consistent
        q = from_sdk_units(c["joints"])
        np.testing.assert_allclose(np.array(doc["base_world"]) @ camera_pose(q, mount), c2w, atol=1e-4,
                                   err_msg=name)
        assert doc["samples"]["joints"][c["sample"]] == c["joints"]
        # the D435's 4:3 image at the scan's width
        assert (view["width"], view["height"]) == (48, 36), name
        from PIL import Image
        with Image.open(out / "captures" / "train" / cams[name]["image"]) as im:
            assert im.size == (48, 36)
    return doc


def _dry_run(out: Path) -> subprocess.CompletedProcess:
    r = subprocess.run([sys.executable, str(out / "robot" / "replay_piper.py"), str(out / "robot" / "trajectory.json"),
                        "--dry-run"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, (r.stdout[-3000:], r.stderr[-3000:])
    assert "dry run OK" in r.stdout
    return r


# --- one robot scan --------------------------------------------------------------------------

def test_robot_scan_outputs(main_scan):
    out, m = main_scan
    doc = _check_robot_outputs(out, m)
    assert m["views"] == 6 and len(m["captured"]) == 6 and m["moves"] == 6
    assert [c["name"] for c in doc["captures"]] == [f"cand_{i:03d}" for i in m["captured"]]
    assert len(doc["captures"]) == len(doc["moves"]) == 6
    assert m["setup"]["robot"]["candidates"] == 12 and m["setup"]["robot"]["reachable"] >= 12
    assert "notes" not in m
    # every selection step knows each candidate's move time
    assert len(m["steps"]) == 3
    for s in m["steps"]:
        assert s["selected"] in m["captured"] and set(s["move_seconds"]) == set(s["scores"])
        assert math.isfinite(s["move_seconds"][str(s["selected"])])


def test_replay_dry_run(main_scan):
    out, _ = main_scan
    _dry_run(out)


def _rig(bpy):
    from auto3r.auto3r_addon import robot_rig as rr
    coll = bpy.data.collections.get(rr.COLLECTION)
    assert coll is not None, "no 'Auto3R Robot' collection in scan.blend"
    arms = [o for o in coll.all_objects if o.type == "ARMATURE"]
    assert len(arms) == 1, [o.name for o in coll.all_objects]
    arm = arms[0]
    cams = [o for o in coll.all_objects if o.type == "CAMERA" and o.parent == arm]
    assert len(cams) == 1 and cams[0].parent_bone == "link6"
    scene = bpy.context.scene
    return rr.Rig(name=arm.name, scene=scene.name, collection=coll.name, armature=arm.name, camera=cams[0].name,
                  table="", mount=CameraMount.parse(arm["auto3r_mount"]), intrinsics=rr.D435_COLOR), arm, scene


@pytest.mark.parametrize("which", ["main_scan", "path_scan"])
def test_scan_blend_replays_the_plan(which, request):
    import bpy
    from auto3r.auto3r_addon import robot_rig as rr
    out, m = request.getfixturevalue(which)
    doc = _json(out / "robot" / "trajectory.json")
    cams = _train_cameras(out)
    bpy.ops.wm.open_mainfile(filepath=str(out / "robot" / "scan.blend"))
    try:
        rig, arm, scene = _rig(bpy)
        assert arm.animation_data is not None and arm.animation_data.action is not None
        n = len(doc["samples"]["joints"])
        assert scene.frame_start <= 1 and scene.frame_end >= n
        assert scene.render.fps / scene.render.fps_base == pytest.approx(doc["rate_hz"])
        np.testing.assert_allclose(np.array(arm.matrix_world), doc["base_world"], atol=1e-6)
        markers = sorted(scene.timeline_markers, key=lambda mk: mk.frame)
        assert len(markers) == len(doc["captures"]) > 0
        by_name = {c["name"]: c for c in doc["captures"]}
        for mk in markers:
            cap = by_name[mk.name]
            assert mk.frame == cap["sample"] + 1
            scene.frame_set(mk.frame)
            np.testing.assert_allclose(rr.evaluated_joints(rig), from_sdk_units(cap["joints"]), atol=1e-4,
                                       err_msg=mk.name)
            np.testing.assert_allclose(rr.camera_world(rig), np.array(cams[mk.name]["camera"]["c2w"]), atol=1e-4,
                                       err_msg=mk.name)
        # between captures the rig follows the samples too
        mid = n // 2
        scene.frame_set(mid + 1)
        np.testing.assert_allclose(rr.evaluated_joints(rig), from_sdk_units(doc["samples"]["joints"][mid]), atol=1e-4)
    finally:
        bpy.ops.wm.read_factory_settings(use_empty=True)


# --- travel-aware and path-mode scans ---------------------------------------------------------

def test_travel_aware_selection(main_scan):
    out, m = main_scan
    assert m["config"]["travel"] == TAU and len(m["steps"]) == 3
    for s in m["steps"]:   # each choice is the argmax of the normalised score over 1 + t / tau
        idx = sorted(int(k) for k in s["scores"])
        scores = np.array([s["scores"][str(i)] for i in idx], np.float64)
        t = np.array([s["move_seconds"][str(i)] for i in idx], np.float64)
        fin = np.isfinite(scores)
        norm = np.where(fin, (scores - scores[fin].min()) / max(np.ptp(scores[fin]), 1e-12) + 1e-6, -np.inf)
        adjusted = np.where(np.isfinite(t), norm / (1 + t / TAU), -np.inf)
        assert s["selected"] == idx[int(np.argmax(adjusted))], s
        assert s["move_seconds"][str(s["selected"])] > 0


def test_path_mode_scan(path_scan):
    out, m = path_scan
    doc = _check_robot_outputs(out, m)
    names = [v for v in _train_cameras(out)]
    path_names = [n for n in names if n.startswith("path_")]
    steps = len(m["steps"])
    assert steps == 2 and len(path_names) == steps     # one frame along each path, the last at the view
    assert m["frames"] == len(names) == m["views"] + len(path_names)
    assert len(doc["captures"]) > len(doc["moves"]) and len(doc["moves"]) == m["views"]
    caps = {c["name"]: c for c in doc["captures"]}
    for s in m["steps"]:
        assert len(s["path_frames"]) == 2 and s["path_frames"][-1] == f"cand_{s['selected']:03d}"
        # the path frame is captured while the arm moves to the view, before it arrives
        first, last = (caps[n] for n in s["path_frames"])
        assert first["time"] < last["time"] and first["joints"] != last["joints"]
    _dry_run(out)


def test_path_mode_selection_counts_the_frames_already_taken(tmp_path):
    """Each path's selection sees every view the scan took: the captured candidates and the frames
    along the paths before it (the photo and visibility terms use them, like the trainer)."""
    from auto3r.core.scan import policies as P
    from auto3r.core.scan.policies.coverage import CoveragePolicy
    seen = []

    class Recording(CoveragePolicy):
        def score(self, ctx):
            seen.append([ctx.candidates[j].center.copy() for j in ctx.captured])
            return super().score(ctx)

    P.register("test-recording")(Recording)
    try:
        m = _scan(tmp_path / "scan", policy="test-recording", path_frames=2, path_candidates=3, views=5,
                  iterations=120, warmup=20)
    finally:
        P.registry._REGISTRY.pop("test-recording", None)
    assert m["views"] == 5 and [len(s) for s in seen] == [3, 5]    # then 4 views and the first path's frame
    last = np.array(seen[1])
    assert np.linalg.norm(last[:, None] - last[None], axis=-1)[np.triu_indices(5, 1)].min() > 1e-6


def test_views_beyond_the_reachable_pool_proceed_with_a_note(tmp_path):
    out = tmp_path / "scan"
    # 0.85 m out the arm reaches only a few poses around the object: fewer than the views asked for
    m = _scan(out, robot_distance=0.85, views=5, initial_views=2, candidates=8, iterations=60, warmup=10)
    pool = m["setup"]["robot"]["candidates"]
    assert 1 <= pool < 5, f"the pool has {pool} poses: the test needs fewer than 5"
    assert m["completed"] is True and m["views"] == pool == len(m["captured"])
    notes = m.get("notes")
    assert notes and any(f"takes those {pool} views instead of 5" in n for n in notes), notes
    _check_robot_outputs(out, m)


# --- bad input -------------------------------------------------------------------------------

@pytest.mark.parametrize("kw, error, fragments", [
    ({"object_size": 1.0}, ValueError, ["too large", "radius"]),
    ({"robot_distance": 1.5}, ValueError, ["out of reach", "1500 mm"]),
    ({"robot_height": -0.05}, ValueError, ["into the table", "50 mm"]),
    ({"robot_mount": "0 0 -5 0 0 0"}, ConfigError, ["robot_mount", "inside the flange"]),
])
def test_bad_robot_input(blender, tmp_path, kw, error, fragments):
    from auto3r.auto3r_addon import api
    out = tmp_path / "scan"
    with pytest.raises(error) as e:
        api.scan(ScanConfig(**{**TINY, **kw}), out=out, progress=None)
    msg = str(e.value)
    assert all(f in msg for f in fragments) and "\n" not in msg, msg
    assert not out.exists() or list(out.rglob("*")) == [], sorted(map(str, out.rglob("*")))


def _cli() -> list[str]:
    script = Path(sys.executable).with_name("auto3r")
    if script.is_file() and os.access(script, os.X_OK):
        return [str(script)]
    return [sys.executable, "-m", "auto3r.auto3r_addon.cli"]


@pytest.mark.parametrize("args, fragment", [(["--robot-distance", "1.5"], "out of reach"),
                                            (["--robot-mount", "0 0 -5 0 0 0"], "--robot-mount")])
def test_cli_bad_robot_input(tmp_path, args, fragment):
    out = tmp_path / "scan"
    env = {**os.environ, "NUMBA_NUM_THREADS": "1"}
    r = subprocess.run(_cli() + ["scan", "--out", str(out), "--layout", "robot", "--object-size", "0.12",
                                 "--resolution", "32", "--views", "4", "--candidates", "8", "--eval-views", "2",
                                 "--iterations", "100", *args], capture_output=True, text=True, timeout=240,
                       cwd=tmp_path, env=env)
    assert r.returncode == 2, (r.returncode, r.stdout[-2000:], r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("auto3r: error: ") and fragment in lines[0], lines[0]
    assert "Traceback" not in r.stdout
    assert not out.exists() or list(out.rglob("*")) == []
