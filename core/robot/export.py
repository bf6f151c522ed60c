"""Export a planned robot scan for a real AgileX Piper (no bpy): ``trajectory.json`` (what the
replay script reads), ``trajectory.csv`` (one row per sample, for a look in a spreadsheet) and
``replay_piper.py`` (the standalone replay script, a copy of ``piper_replay.py``).

Joint angles are written in piper_sdk's JointCtrl units, integers of 0.001 degree, so the file
holds exactly what the replay sends; poses are in mm and degrees, as the SDK reports them.
"""
from __future__ import annotations

import csv
import io
import json
import math
import os
from pathlib import Path

import numpy as np

from ..fileio import atomic_write_text, to_jsonable
from .piper import (ACCELERATION_LIMIT, JOINT_MAX, JOINT_MIN, SDK_ANGLE_UNIT, VELOCITY_LIMIT, CameraMount,
                    from_sdk_units, rpy_from_matrix, to_sdk_units)
from .trajectory import RobotCapture, RobotMove, Trajectory

FORMAT = "auto3r-piper-trajectory"
VERSION = 1
JSON_NAME, CSV_NAME, SCRIPT_NAME = "trajectory.json", "trajectory.csv", "replay_piper.py"
REPLAY_SOURCE = Path(__file__).with_name("piper_replay.py")

UNITS = {
    "t": "s from the scan's start (samples.t, captures.time, moves.start/duration, robot_seconds)",
    "joints": "integers of 0.001 degree, joints 1..6 (piper_sdk JointCtrl / GetArmJointMsgs units)",
    "limits": "joint_min/joint_max 0.001 deg, velocity 0.001 deg/s, acceleration 0.001 deg/s^2",
    "position": "mm in the arm's base frame (DH frame 0: z up, origin at the mounting face)",
    "rpy_deg": "degrees, R = Rz(yaw) Ry(pitch) Rx(roll), as piper_sdk reports poses",
    "matrix": "4x4 camera-to-base, translation in mm; camera axes OpenCV (x right, y down, z forward)",
    "mount": "the camera's OpenCV frame in the flange frame: x/y/z mm, roll/pitch/yaw degrees (R = Rz Ry Rx)",
    "base_world": "4x4 pose of the arm's base frame in the Blender scene, scene units",
}
_KEYS = ("format", "version", "units", "rate_hz", "dt", "robot_seconds", "kinematics", "mount", "base_world",
         "limits", "samples", "captures", "moves")


def _sdk_list(v) -> list[int]:
    return [int(x) for x in to_sdk_units(v)]


def _pose_mm(T_m: np.ndarray) -> dict:
    T = np.array(T_m, np.float64)
    T[:3, 3] *= 1e3
    return {"position": [float(x) for x in T[:3, 3]],
            "rpy_deg": [math.degrees(a) for a in rpy_from_matrix(T[:3, :3])],
            "matrix": T.tolist()}


def _capture_sample(traj: Trajectory, c: RobotCapture) -> int:
    """The sample a capture lands on; ValueError if it is off the trajectory or its joints differ."""
    s = int(round(c.time / traj.dt))
    if not 0 <= s < len(traj.joints):
        raise ValueError(f"capture {c.name!r} at t = {c.time:.3f} s is off the trajectory "
                         f"(0 .. {traj.duration:.3f} s)")
    q = np.asarray(c.joints, np.float64)
    err = np.abs(q - traj.joints[s])
    if q.shape != (6,) or err.max() > 0.5 * SDK_ANGLE_UNIT:
        j = int(np.argmax(err)) if q.shape == (6,) else 0
        raise ValueError(f"capture {c.name!r} at t = {c.time:.3f} s: its joints differ from sample {s}'s "
                         f"(joint {j + 1} by {math.degrees(err.flat[j]):.4f} deg): the trajectory is "
                         f"inconsistent")
    if np.asarray(c.camera_base).shape != (4, 4) or not np.all(np.isfinite(c.camera_base)):
        raise ValueError(f"capture {c.name!r}: camera_base must be a finite 4x4 matrix")
    return s


def _json_text(x, ind: str = "") -> str:
    """JSON with flat lists (a joint row, a matrix row) on one line each."""
    inner = ind + " "
    if isinstance(x, dict):
        if not x:
            return "{}"
        return ("{\n" + ",\n".join(f"{inner}{json.dumps(k)}: {_json_text(v, inner)}" for k, v in x.items())
                + "\n" + ind + "}")
    if isinstance(x, list) and any(isinstance(v, (dict, list)) for v in x):
        return "[\n" + ",\n".join(inner + _json_text(v, inner) for v in x) + "\n" + ind + "]"
    return json.dumps(x, allow_nan=False)


def trajectory_document(traj: Trajectory, extra: dict | None = None) -> dict:
    """The trajectory.json content (plain Python). ValueError on an inconsistent trajectory."""
    q = np.asarray(traj.joints, np.float64)
    if q.ndim != 2 or q.shape[1] != 6 or len(q) == 0:
        raise ValueError(f"a trajectory needs joints of shape (T, 6) with T >= 1, got {q.shape}")
    if not (traj.dt > 0 and np.all(np.isfinite(q))):
        raise ValueError("the trajectory has a non-positive dt or non-finite joints")
    ticks = to_sdk_units(q)
    m = traj.mount
    mount = {"x_mm": m.x_mm, "y_mm": m.y_mm, "z_mm": m.z_mm, "roll_deg": m.roll_deg,
             "pitch_deg": m.pitch_deg, "yaw_deg": m.yaw_deg, "text": str(m),
             "camera_to_flange_mm": _pose_mm(m.matrix)["matrix"]}
    captures = []
    for c in traj.captures:
        s = _capture_sample(traj, c)
        captures.append({"time": float(c.time), "sample": s, "name": str(c.name),
                         "joints": [int(v) for v in ticks[s]], "camera_base_mm": _pose_mm(c.camera_base)})
    doc = {
        "format": FORMAT, "version": VERSION, "units": UNITS,
        "rate_hz": 1.0 / traj.dt, "dt": float(traj.dt), "robot_seconds": float(traj.duration),
        "kinematics": {"model": "AgileX Piper, modified DH as piper_sdk", "dh_is_offset": 1},
        "mount": mount,
        "base_world": np.asarray(traj.base_world, np.float64).tolist(),
        "limits": {"joint_min": _sdk_list(JOINT_MIN), "joint_max": _sdk_list(JOINT_MAX),
                   "velocity": _sdk_list(VELOCITY_LIMIT), "acceleration": _sdk_list(ACCELERATION_LIMIT)},
        "samples": {"t": [round(i * traj.dt, 9) for i in range(len(q))], "joints": ticks.tolist()},
        "captures": captures,
        "moves": [{"start": float(mv.start), "duration": float(mv.duration), "to_view": str(mv.to_view),
                   "waypoints": int(mv.waypoints)} for mv in traj.moves],
    }
    for k, v in (extra or {}).items():
        if k in _KEYS:
            raise ValueError(f"extra key {k!r} would replace the trajectory's own {k!r}")
        doc[str(k)] = to_jsonable(v)
    return doc


def _csv_text(doc: dict) -> str:
    by_sample: dict[int, list[dict]] = {}
    for c in doc["captures"]:
        by_sample.setdefault(c["sample"], []).append(c)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["t_s", "j1", "j2", "j3", "j4", "j5", "j6", "capture", "cam_x_mm", "cam_y_mm", "cam_z_mm",
                "cam_roll_deg", "cam_pitch_deg", "cam_yaw_deg"])
    for i, (t, row) in enumerate(zip(doc["samples"]["t"], doc["samples"]["joints"])):
        caps = by_sample.get(i)
        if caps:   # several captures on one sample share its joints, so its pose: names joined by ';'
            p = caps[0]["camera_base_mm"]
            cam = [f"{v:.4f}" for v in p["position"] + p["rpy_deg"]]
            name = ";".join(c["name"] for c in caps)
        else:
            cam, name = [""] * 6, ""
        w.writerow([f"{t:.3f}", *row, name, *cam])
    return buf.getvalue()


def write_trajectory(traj: Trajectory, out_dir: str | os.PathLike, extra: dict | None = None) -> list[str]:
    """Write trajectory.json, trajectory.csv and replay_piper.py into ``out_dir`` (atomically);
    returns their paths. ValueError if a capture's joints are not its sample's."""
    doc = trajectory_document(traj, extra)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [atomic_write_text(out / JSON_NAME, _json_text(doc) + "\n"),
             atomic_write_text(out / CSV_NAME, _csv_text(doc)),
             atomic_write_text(out / SCRIPT_NAME, REPLAY_SOURCE.read_text(encoding="utf-8"))]
    os.chmod(paths[2], os.stat(paths[2]).st_mode | 0o111)
    return [str(p) for p in paths]


def read_trajectory(path: str | os.PathLike) -> Trajectory:
    """The Trajectory in a trajectory.json (or a folder holding one); joints as quantised there."""
    p = Path(path)
    if p.is_dir():
        p = p / JSON_NAME
    doc = json.loads(p.read_text(encoding="utf-8"))
    if not isinstance(doc, dict) or doc.get("format") != FORMAT or doc.get("version") != VERSION:
        raise ValueError(f"{p} is not an {FORMAT} version {VERSION} file")
    m = doc["mount"]
    mount = CameraMount(m["x_mm"], m["y_mm"], m["z_mm"], m["roll_deg"], m["pitch_deg"], m["yaw_deg"])
    captures = []
    for c in doc["captures"]:
        T = np.array(c["camera_base_mm"]["matrix"], np.float64)
        T[:3, 3] *= 1e-3
        captures.append(RobotCapture(time=float(c["time"]), name=c["name"], joints=from_sdk_units(c["joints"]),
                                     camera_base=T))
    moves = [RobotMove(start=float(mv["start"]), duration=float(mv["duration"]), to_view=mv["to_view"],
                       waypoints=int(mv["waypoints"])) for mv in doc["moves"]]
    return Trajectory(dt=float(doc["dt"]), joints=from_sdk_units(np.array(doc["samples"]["joints"]).reshape(-1, 6)),
                      captures=captures, moves=moves, mount=mount,
                      base_world=np.array(doc["base_world"], np.float64))
