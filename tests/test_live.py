"""Live capture through the digital twin, end to end (real bpy and Cycles, real piper_sdk on a
virtual CAN bus, real pyrealsense2 software device, real training, through ``api.scan``): the
views posed from the joints the arm reached, the mask from depth against Blender's silhouette,
the recording replayed to the same asset bit for bit, and a replay that does not match refused."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from auto3r.core.robot.piper import CameraMount, camera_pose
from auto3r.core.scan.config import ConfigError, ScanConfig


@pytest.fixture(scope="module", autouse=True)
def _one_torch_thread(one_torch_thread):
    yield


pytestmark = [pytest.mark.blender,
              pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="needs the bpy module"),
              pytest.mark.skipif(importlib.util.find_spec("pyrealsense2") is None, reason="needs pyrealsense2")]

TINY = dict(layout="robot", object_size=0.10, robot_distance=0.35, distance=0.255, quality="preview",
            resolution=48, samples=4, iterations=200, warmup=50, views=4, candidates=8, eval_views=2,
            init_points=800, checkpoint_every=0, robot_speed=1.0)   # the arm at full speed: quicker


def _scan(out: Path, **kw) -> dict:
    import bpy
    from auto3r.auto3r_addon import api
    bpy.ops.wm.read_factory_settings(use_empty=True)
    api.scan(ScanConfig(**{**TINY, **kw}), out=out, progress=None)
    return json.loads((out / "metrics.json").read_text())


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    root = tmp_path_factory.mktemp("live")
    twin = _scan(root / "twin", capture="twin", pose_refine="on")     # the experimental refinement too
    blender = _scan(root / "blender")
    return root, twin, blender


def _alpha(folder: Path, name: str) -> np.ndarray:
    from PIL import Image
    return np.asarray(Image.open(folder / "captures" / "train" / f"{name}.png"))[..., 3] / 255.0


def test_twin_scan_poses_views_from_the_joints_reached(scans):
    root, twin, blender = scans
    assert twin["completed"] and twin["views"] == blender["views"] == 4
    log = json.loads((root / "twin" / "recording" / "captures.json").read_text())["captures"]
    assert len(log) == 4 and len({c["name"] for c in log}) == 4
    planned = np.array([c["planned"] for c in log])
    reached = np.array([c["reached"] for c in log])
    err = np.degrees(np.abs(planned - reached))
    assert 0 < err.max() < 0.2, err                   # the twin's joints report with noise
    setup = json.loads((root / "twin" / "metrics.json").read_text())["setup"]["robot"]
    base = np.array(setup["base_world"])
    views = json.loads((root / "twin" / "captures" / "train" / "cameras.json").read_text())["views"]
    cams = {v["name"]: v["camera"] for v in views}
    mount = CameraMount.parse(TINY.get("robot_mount", "0 0 10 0 0 0"))
    for c in log:
        want = base @ camera_pose(np.array(c["reached"]), mount)
        plan = base @ camera_pose(np.array(c["planned"]), mount)
        got = np.array(cams[c["name"]]["c2w"])     # world units (metres), as captured
        assert np.allclose(got[:3, 3], want[:3, 3], atol=1e-6), c["name"]
        assert not np.allclose(got[:3, 3], plan[:3, 3], atol=1e-7), "posed from the plan, not the arm"
    assert twin["pose_refinement"]["views"] == 4
    assert twin["pose_refinement"]["translation_max_mm"] < 10


def test_depth_mask_matches_the_silhouette(scans):
    root, twin, blender = scans
    for name in [c["name"] for c in json.loads((root / "twin" / "recording" / "captures.json").read_text())["captures"]]:
        a, b = _alpha(root / "twin", name) > 0.5, _alpha(root / "blender", name) > 0.5
        iou = (a & b).sum() / max(1, (a | b).sum())
        assert iou > 0.75, (name, iou)


def test_recording_replays_to_the_same_asset_bit_for_bit(scans, tmp_path):
    root, twin, _ = scans
    m = _scan(tmp_path / "replay", capture="replay", recording=str(root / "twin" / "recording"), pose_refine="on")
    assert (tmp_path / "replay" / "asset.ply").read_bytes() == (root / "twin" / "asset.ply").read_bytes()
    assert m["psnr_mean"] == twin["psnr_mean"]


def test_a_replay_with_other_settings_is_refused(scans, tmp_path):
    from auto3r.core.scan.protocol import ScanFailed
    root, _, _ = scans
    with pytest.raises(ScanFailed, match="replay it with the settings it was recorded with"):
        _scan(tmp_path / "other", capture="replay", recording=str(root / "twin" / "recording"), views=3)


def test_path_mode_grabs_frames_while_the_arm_moves_and_replays(tmp_path):
    """Path mode live: a path's frames on the way are grabbed while the arm streams its move and
    posed from the joint feedback at each frame's own timestamp (the first is due a third of the
    way: the arm is neither where it set off nor at the candidate); the recording replays bit for
    bit. (The twin's Cycles render takes long on a busy machine, so a later frame may come late:
    it is posed where the arm then was.)"""
    out = tmp_path / "path"
    kw = dict(path_frames=3, views=2, initial_views=1)
    m = _scan(out, capture="twin", **kw)
    assert m["completed"]
    log = json.loads((out / "recording" / "captures.json").read_text())["captures"]
    assert [c["name"][:5] for c in log] == ["cand_", "path_", "path_", "cand_"]
    views = json.loads((out / "captures" / "train" / "cameras.json").read_text())["views"]
    cams = {v["name"]: np.array(v["camera"]["c2w"]) for v in views}
    base = np.array(m["setup"]["robot"]["base_world"])
    mount = CameraMount.parse("0 0 10 0 0 0")
    for c in log:
        assert np.allclose(cams[c["name"]][:3, 3], (base @ camera_pose(np.array(c["reached"]), mount))[:3, 3],
                           atol=1e-6), c["name"]
    start, first, end = (np.array(log[k]["reached"]) for k in (0, 1, 3))
    assert np.degrees(min(np.abs(first - start).max(), np.abs(first - end).max())) > 1.0    # moving
    assert np.abs(first - np.array(log[1]["planned"])).max() < 0.5 * np.abs(end - start).max()  # near its plan
    assert [c["timestamp"] for c in log] == sorted(c["timestamp"] for c in log)
    r = _scan(tmp_path / "replay", capture="replay", recording=str(out / "recording"), **kw)
    assert (tmp_path / "replay" / "asset.ply").read_bytes() == (out / "asset.ply").read_bytes()
    assert r["psnr_mean"] == m["psnr_mean"]


def test_live_capture_needs_the_robot_and_a_recording():
    with pytest.raises(ConfigError, match="set layout to robot"):
        ScanConfig(capture="twin").validate()
    with pytest.raises(ConfigError, match="needs recording"):
        ScanConfig(layout="robot", capture="replay").validate()
    with pytest.raises(ConfigError, match="eval_views"):
        ScanConfig(layout="robot", capture="realsense").validate()
    ScanConfig(layout="robot", capture="twin", path_frames=2, mode="active").validate()   # path mode live


def test_a_scan_reads_the_calibration_file(tmp_path):
    """A twin scan with --calibration: the views are posed with the calibrated mount and the object
    stands where the board's centre was (the file as auto3r calibrate writes it; the calibration
    itself is tested on the twin in test_calibration_run.py)."""
    from auto3r.core.robot.calibrate import Calibration, load, save
    from auto3r.core.robot.calibration_run import board_on_table
    from auto3r.core.robot.piper import d435_intrinsics
    mount = CameraMount(2.05, -1.33, 10.45, 0.31, -0.24, 0.24)
    cal = Calibration(mount, board_on_table(0.34, 0.012, 8.0), np.full(15, 0.2), np.full(15, 0.05), list(range(15)),
                      0.4, "PARK")
    path = save(tmp_path / "camera.json", cal, d435_intrinsics(640))
    cal = load(path)
    m = _scan(tmp_path / "scan", capture="twin", calibration=str(path), views=3)
    r = m["setup"]["robot"]
    assert r["mount"] == str(cal.mount)
    base = np.array(r["base_world"])
    centre = np.linalg.inv(base) @ np.append(m["setup"]["center"], 1.0)
    assert np.allclose(centre[:2], cal.board_center[:2], atol=1e-6), (centre, cal.board_center)
    assert abs(cal.board_center[1] - 0.012) < 1e-9       # off the arm's axis: the lateral place is used


def test_a_lost_camera_stops_with_one_line_and_the_scan_resumes(tmp_path, monkeypatch):
    """The camera's USB link dies after the second frame: the scan stops with one line naming
    what to do, keeps the two views, and resumes (the link back) to a finished scan, whose second
    part is recorded beside the first."""
    import bpy
    from auto3r.auto3r_addon import api
    from auto3r.core.robot.twin_camera import CameraTwin
    from auto3r.core.scan.protocol import ScanFailed
    push = CameraTwin.push

    def dying(self):
        if self.frame_number >= 2:
            self.unplug()
        return push(self)
    monkeypatch.setattr(CameraTwin, "push", dying)
    out = tmp_path / "scan"
    bpy.ops.wm.read_factory_settings(use_empty=True)
    with pytest.raises(ScanFailed) as e:
        api.scan(ScanConfig(**{**TINY, "capture": "twin"}), out=out, progress=None)
    msg = str(e.value)
    assert "\n" not in msg and "camera" in msg and f"auto3r scan --resume {out}" in msg, msg
    assert len(list((out / "checkpoint_views").glob("cand_*.npz"))) == 2
    monkeypatch.setattr(CameraTwin, "push", push)
    m = api.resume(out, progress=None)
    assert m["completed"] and m["views"] == 4
    first = json.loads((out / "recording" / "captures.json").read_text())["captures"]
    rest = json.loads((out / "recording" / "resume_1" / "captures.json").read_text())["captures"]
    assert len(first) == 2 and len(rest) == 2 and {c["name"] for c in first}.isdisjoint(c["name"] for c in rest)
