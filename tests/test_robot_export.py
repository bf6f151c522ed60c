"""The Piper trajectory export and its standalone replay script: write -> read back, the JSON and
CSV contents, and the written replay_piper.py's dry run (a subprocess, piper_sdk's own FK)."""
from __future__ import annotations

import csv
import importlib.util
import json
import math
import os
from pathlib import Path
import subprocess
import sys

import numpy as np
import pytest

from auto3r.core.robot.export import read_trajectory, write_trajectory
from auto3r.core.robot.piper import (ACCELERATION_LIMIT, JOINT_MAX, JOINT_MIN, SDK_ANGLE_UNIT, VELOCITY_LIMIT,
                                     CameraMount, camera_pose, flange_pose, rpy_from_matrix, to_sdk_units)
from auto3r.core.robot.trajectory import RobotCapture, RobotMove, Trajectory

MOUNT = CameraMount(25.0, -12.0, 30.0, 3.0, -15.0, 90.0)
DWELL = 5
# flange pitch 89.8 deg: piper_sdk's CalFK reports exactly 90 there (its singular branch)
Q_SINGULAR = np.array([0.3, 0.9, -0.6, 0.0, math.radians(-12.388), 0.0])


def blend(a, b, dt):
    """Cosine blend a -> b peaking at 70% of the velocity and acceleration limits."""
    d = np.abs(b - a)
    T = max(np.max(math.pi * d / (2 * 0.7 * VELOCITY_LIMIT)), np.max(math.pi * np.sqrt(d / (2 * 0.7 * ACCELERATION_LIMIT))))
    n = max(2, math.ceil(T / dt))
    s = (1 - np.cos(math.pi * np.arange(1, n + 1) / n)) / 2
    return a + (b - a) * s[:, None]


def synthetic(n_views=6, seed=3, base_world=None) -> Trajectory:
    rng = np.random.default_rng(seed)
    margin = 0.1 * (JOINT_MAX - JOINT_MIN)
    views = [rng.uniform(JOINT_MIN + margin, JOINT_MAX - margin) for _ in range(n_views)]
    views.insert(3, Q_SINGULAR)
    traj = Trajectory(mount=MOUNT, base_world=base_world if base_world is not None else np.eye(4))
    rows = []
    for k, v in enumerate(views):
        if k:
            start = len(rows) * traj.dt
            seg = blend(rows[-1], v, traj.dt)
            rows.extend(seg)
            traj.moves.append(RobotMove(start=start, duration=len(seg) * traj.dt, to_view=f"cand_{k:03d}"))
        rows.extend([v] * DWELL)
        s = len(rows) - DWELL + DWELL // 2
        traj.captures.append(RobotCapture(time=s * traj.dt, name=f"cand_{k:03d}", joints=v.copy(),
                                          camera_base=camera_pose(v, MOUNT)))
    traj.joints = np.array(rows)
    return traj


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    out = tmp_path_factory.mktemp("robot")
    bw = np.eye(4)
    bw[:3, 3] = [0.4, -0.2, 0.75]
    traj = synthetic(base_world=bw)
    paths = write_trajectory(traj, out, extra={"scan": {"method": "auto3r", "views": 7}})
    return traj, out, paths


def replay(script, path, *args, env=None):
    r = subprocess.run([sys.executable, str(script), str(path), "--dry-run", *args], capture_output=True,
                       text=True, timeout=60, env=env)
    return r.returncode, r.stdout, r.stderr


def corrupt(out, tmp_path, edit):
    doc = json.loads((out / "trajectory.json").read_text())
    edit(doc)
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(doc))
    return p


def test_synthetic_trajectory_is_realistic():
    traj = synthetic()
    q, dt = traj.joints, traj.dt
    assert np.all((q >= JOINT_MIN) & (q <= JOINT_MAX))
    assert np.all(np.abs(np.diff(q, axis=0)) / dt <= VELOCITY_LIMIT)
    assert np.all(np.abs(np.diff(q, 2, axis=0)) / dt ** 2 <= ACCELERATION_LIMIT)
    assert math.degrees(rpy_from_matrix(flange_pose(Q_SINGULAR)[:3, :3])[1]) == pytest.approx(89.8, abs=0.05)
    from piper_sdk import C_PiperForwardKinematics
    assert C_PiperForwardKinematics().CalFK(list(Q_SINGULAR))[-1][4] == 90.0        # its singular branch


def test_round_trip(written):
    traj, out, paths = written
    assert [Path(p).name for p in paths] == ["trajectory.json", "trajectory.csv", "replay_piper.py"]
    assert not [p.name for p in out.iterdir() if p.name.startswith(".")]     # no temporary files left
    back = read_trajectory(out / "trajectory.json")
    assert back.dt == traj.dt and back.mount == traj.mount
    assert np.abs(back.joints - traj.joints).max() <= 0.5 * SDK_ANGLE_UNIT + 1e-12
    np.testing.assert_array_equal(back.base_world, traj.base_world)
    assert [(c.name, c.time) for c in back.captures] == [(c.name, c.time) for c in traj.captures]
    for a, b in zip(back.captures, traj.captures):
        assert np.abs(a.joints - b.joints).max() <= 0.5 * SDK_ANGLE_UNIT + 1e-12
        np.testing.assert_allclose(a.camera_base, b.camera_base, atol=1e-12)
    assert back.moves == traj.moves
    assert read_trajectory(out).duration == traj.duration      # a folder reads its trajectory.json


def test_json_contents(written):
    traj, out, _ = written
    doc = json.loads((out / "trajectory.json").read_text())
    assert doc["format"] == "auto3r-piper-trajectory" and doc["version"] == 1
    assert doc["rate_hz"] == 50.0 and doc["dt"] == 0.02
    assert doc["robot_seconds"] == pytest.approx((len(traj.joints) - 1) * 0.02)
    assert {"t", "joints", "limits", "position", "rpy_deg", "matrix", "mount", "base_world"} <= set(doc["units"])
    assert "0.001 deg" in doc["units"]["joints"] and "mm" in doc["units"]["position"]
    assert doc["scan"] == {"method": "auto3r", "views": 7}                   # extra merged in
    assert doc["mount"]["text"] == str(MOUNT) and doc["mount"]["camera_to_flange_mm"][0][3] == 25.0
    lim = doc["limits"]
    assert lim["joint_min"] == to_sdk_units(JOINT_MIN).tolist() and lim["velocity"] == [171887] * 6
    assert lim["acceleration"] == to_sdk_units(ACCELERATION_LIMIT).tolist()
    q = doc["samples"]["joints"]
    assert len(q) == len(doc["samples"]["t"]) == len(traj.joints) and all(isinstance(v, int) for v in q[7])
    assert q == to_sdk_units(traj.joints).tolist()
    assert doc["samples"]["t"][:3] == [0.0, 0.02, 0.04]
    assert len(doc["captures"]) == len(traj.captures) == 7
    for c, tc in zip(doc["captures"], traj.captures):
        assert c["sample"] == round(tc.time / 0.02) and c["joints"] == q[c["sample"]]
        p = c["camera_base_mm"]
        np.testing.assert_allclose(p["position"], tc.camera_base[:3, 3] * 1e3)
        np.testing.assert_allclose(np.array(p["matrix"])[:3, 3], p["position"])
        np.testing.assert_allclose(np.radians(p["rpy_deg"]), rpy_from_matrix(tc.camera_base[:3, :3]))
    assert [m["to_view"] for m in doc["moves"]] == [f"cand_{k:03d}" for k in range(1, 7)]


def test_csv_contents(written):
    traj, out, _ = written
    doc = json.loads((out / "trajectory.json").read_text())
    with open(out / "trajectory.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["t_s", "j1", "j2", "j3", "j4", "j5", "j6", "capture", "cam_x_mm", "cam_y_mm",
                             "cam_z_mm", "cam_roll_deg", "cam_pitch_deg", "cam_yaw_deg"]
    assert len(rows) == len(traj.joints)
    assert [[int(r[f"j{j}"]) for j in range(1, 7)] for r in rows] == doc["samples"]["joints"]
    marked = [(i, r["capture"]) for i, r in enumerate(rows) if r["capture"]]
    assert marked == [(c["sample"], c["name"]) for c in doc["captures"]]
    for c in doc["captures"]:
        r = rows[c["sample"]]
        assert float(r["t_s"]) == pytest.approx(c["sample"] * 0.02)
        got = [float(r[k]) for k in ("cam_x_mm", "cam_y_mm", "cam_z_mm", "cam_roll_deg", "cam_pitch_deg", "cam_yaw_deg")]
        np.testing.assert_allclose(got, c["camera_base_mm"]["position"] + c["camera_base_mm"]["rpy_deg"], atol=1e-4)
    assert all(r["cam_x_mm"] == "" for r in rows if not r["capture"])


def test_dry_run_passes(written):
    traj, out, _ = written
    rc, so, se = replay(out / "replay_piper.py", out / "trajectory.json")
    assert rc == 0, so + se
    assert f"{len(traj.joints)} samples at 50 Hz" in so and "7 captures" in so and "dry run OK" in so
    assert se == ""
    worst = float(so.split("worst ")[1].split(" mm")[0])
    assert worst < 0.02                       # 0.001-degree quantisation only, near the singular pitch too


def test_dry_run_capture_moved(written, tmp_path):
    _, out, _ = written

    def move(doc):
        p = doc["captures"][2]["camera_base_mm"]
        p["position"][0] += 2.0
        p["matrix"][0][3] += 2.0
    rc, so, se = replay(out / "replay_piper.py", corrupt(out, tmp_path, move))
    assert rc == 1, so + se
    lines = se.strip().splitlines()
    assert len(lines) == 2 and "capture cand_002" in lines[0] and "the camera is 2.00" in lines[0]
    assert "nothing sent" in lines[-1]


def test_dry_run_velocity_jump(written, tmp_path):
    traj, out, _ = written
    i = len(traj.joints) // 2 + 3
    doc = json.loads((out / "trajectory.json").read_text())
    assert doc["samples"]["joints"][i] != doc["samples"]["joints"][i - 1]          # mid-move

    def jump(doc):
        row = doc["samples"]["joints"][i]
        row[3] += 8000 if row[3] < 0 else -8000                                    # 8 deg in 20 ms: 400 deg/s
    rc, so, se = replay(out / "replay_piper.py", corrupt(out, tmp_path, jump))
    assert rc == 1, so + se
    problems = [l for l in se.splitlines() if l.startswith("problem:")]
    assert problems and len(problems) <= 8
    assert any(f"sample {i} " in l and "joint 4 moves at" in l and "over its limit 171.9 deg/s" in l for l in problems)


def test_dry_run_joint_range(written, tmp_path):
    _, out, _ = written

    def past(doc):
        doc["samples"]["joints"][-1][2] = 1000       # joint 3 at +1 deg, its range is -170 .. 0
        doc["samples"]["joints"][-2][2] = 1000
        doc["samples"]["joints"][-3][2] = 1000
    doc = json.loads((out / "trajectory.json").read_text())
    n = len(doc["samples"]["joints"])
    rc, so, se = replay(out / "replay_piper.py", corrupt(out, tmp_path, past))
    assert rc == 1 and f"sample {n - 1} " in se and "joint 3 at 1.000 deg is outside its range" in se


@pytest.mark.parametrize("what", ["missing", "not json", "format", "version", "truncated"])
def test_not_a_trajectory(written, tmp_path, what):
    _, out, _ = written
    p = tmp_path / "t.json"
    doc = json.loads((out / "trajectory.json").read_text())
    if what == "not json":
        p.write_text("hello, robot")
    elif what == "format":
        p.write_text(json.dumps({"format": "something-else", "version": 1}))
    elif what == "version":
        doc["version"] = 2
        p.write_text(json.dumps(doc))
    elif what == "truncated":
        del doc["samples"]["t"]
        p.write_text(json.dumps(doc))
    rc, so, se = replay(out / "replay_piper.py", p)
    assert rc == 2 and so == ""
    assert len(se.strip().splitlines()) == 1 and "is not an Auto3R Piper trajectory" in se, se


def test_missing_sdk_is_one_line(written, tmp_path):
    _, out, _ = written
    fake = tmp_path / "piper_sdk"
    fake.mkdir()
    (fake / "__init__.py").write_text("raise ImportError(\"No module named 'can'\")\n")
    env = dict(os.environ, PYTHONPATH=str(tmp_path))
    rc, so, se = replay(out / "replay_piper.py", out / "trajectory.json", env=env)
    assert rc == 3 and se.strip().splitlines() == [se.strip()] and "pip install piper_sdk python-can" in se


def test_inconsistent_capture_joints(tmp_path):
    traj = synthetic(n_views=3)
    traj.captures[1].joints = traj.captures[1].joints + np.radians([0, 0, 0.01, 0, 0, 0])
    with pytest.raises(ValueError, match="cand_001.*joints differ"):
        write_trajectory(traj, tmp_path)
    traj = synthetic(n_views=3)
    traj.captures[0].time = 1e3
    with pytest.raises(ValueError, match="off the trajectory"):
        write_trajectory(traj, tmp_path)
    assert not list(tmp_path.iterdir())
    with pytest.raises(ValueError, match="replace"):
        write_trajectory(synthetic(n_views=2), tmp_path, extra={"samples": []})


class FakeArm:
    """A stand-in for C_PiperInterface_V2 (CAN only): it records the targets it is sent and its
    joint feedback follows them at once."""
    instances: list = []
    start = [0, 1000, -1000, 0, 0, 0]

    def __init__(self, can):
        self.can, self.sent, self.speeds, self.enable_calls = can, [], set(), 0
        self.pos = list(self.start)
        FakeArm.instances.append(self)

    def ConnectPort(self):
        pass

    def EnablePiper(self):
        self.enable_calls += 1
        return self.enable_calls > 2

    def GetArmStatus(self):
        return type("S", (), {"arm_status": type("A", (), {"arm_status": 0})()})()

    def GetArmJointMsgs(self):
        js = type("J", (), {f"joint_{j + 1}": v for j, v in enumerate(self.pos)})()
        return type("M", (), {"time_stamp": 1.0, "joint_state": js})()

    def MotionCtrl_2(self, ctrl, move, speed, mit):
        assert (ctrl, move, mit) == (0x01, 0x01, 0x00)
        self.speeds.add(speed)

    def JointCtrl(self, *row):
        assert len(row) == 6 and all(isinstance(v, int) for v in row)
        self.sent.append(list(row))
        self.pos = list(row)


def test_real_run_streams_checked_samples(tmp_path, capsys):
    """The real run's stream against a fake CAN arm: a short trajectory, sent in order."""
    rng = np.random.default_rng(0)
    a = rng.uniform(JOINT_MIN + 0.5, JOINT_MAX - 0.5)
    q = [a] * 3 + list(blend(a, a + 0.15, 0.02)) + [a + 0.15] * 3
    traj = Trajectory(joints=np.array(q), mount=MOUNT, captures=[
        RobotCapture(time=0.02, name="first", joints=a, camera_base=camera_pose(a, MOUNT)),
        RobotCapture(time=(len(q) - 2) * 0.02, name="last", joints=a + 0.15, camera_base=camera_pose(a + 0.15, MOUNT))])
    write_trajectory(traj, tmp_path)
    spec = importlib.util.spec_from_file_location("replay_piper_under_test", tmp_path / "replay_piper.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    FakeArm.instances.clear()
    FakeArm.start = to_sdk_units(a - 0.05).tolist()                             # 3 deg from the first sample
    rc = mod.main([str(tmp_path / "trajectory.json"), "--yes", "--can", "can7", "--speed", "40"], make_arm=FakeArm)
    so = capsys.readouterr().out
    assert rc == 0, so
    arm, = FakeArm.instances
    assert arm.can == "can7" and arm.speeds == {40} and arm.enable_calls == 3
    ticks = to_sdk_units(np.array(q)).tolist()
    sent = np.array(arm.sent)
    k = next(i for i, r in enumerate(arm.sent) if r == ticks[0])                 # the first move ends at sample 0
    first = np.abs(np.diff(sent[:k + 1], axis=0)).max() / 1000 / 0.02            # deg/s, the 50 Hz first move
    assert first <= 10.5
    stream = sent[k:]
    assert stream[-1].tolist() == ticks[-1] and ticks[1] in stream.tolist() and ticks[-2] in stream.tolist()
    assert np.all(np.diff(stream, axis=0) >= 0)                                  # one way, as the plan
    step = np.abs(np.diff(stream, axis=0)).max()
    assert step <= to_sdk_units(VELOCITY_LIMIT).max() * 2 / 200 + 2              # no jumps: two 200 Hz periods at most
    lo, hi = to_sdk_units(JOINT_MIN), to_sdk_units(JOINT_MAX)
    assert np.all((sent >= lo) & (sent <= hi))
    assert so.index("capture first") < so.index("capture last") < so.index("done:")
