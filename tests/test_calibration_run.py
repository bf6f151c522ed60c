"""``auto3r calibrate`` on the digital twin: real piper_sdk against the simulated arm on a virtual
CAN bus, real pyrealsense2 reading the simulated D435 that draws the board from where the arm
really is (its mount and joints off by the twin's errors). The fit recovers the true mount within
2 mm and 0.5 degrees and the board's true place within 2 mm; bad sequences are refused with one
line and write nothing."""
from __future__ import annotations

import importlib.util
import json
import math

import numpy as np
import pytest

pytestmark = pytest.mark.skipif(importlib.util.find_spec("pyrealsense2") is None or
                                importlib.util.find_spec("piper_sdk") is None,
                                reason="needs pyrealsense2 and piper_sdk")


def _run(argv, capsys):
    from auto3r.auto3r_addon.cli import run
    code = run(argv)
    out = capsys.readouterr()
    return code, out.out, out.err


def _angle(Ra, Rb):
    return math.degrees(math.acos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1)))


def test_twin_calibration_recovers_the_true_mount_and_board(tmp_path, capsys):
    from auto3r.auto3r_addon.live import TWIN_BOARD_ERROR, TWIN_ERRORS, _nominal_plus
    from auto3r.core.robot.calibrate import load
    from auto3r.core.robot.calibration_run import board_on_table
    from auto3r.core.robot.piper import CameraMount
    path = tmp_path / "new" / "camera.json"           # a folder not there yet is made
    code, out, err = _run(["calibrate", "--capture", "twin", "--out", str(path), "--views", "15", "--speed", "1",
                           "--board-at", "0.3 0.02 10"], capsys)
    assert code == 0, err
    cal = load(path)
    true = _nominal_plus(CameraMount.parse("0 0 10 0 0 0"), CameraMount.parse(TWIN_ERRORS["mount"]))
    d = np.linalg.inv(true.matrix) @ cal.mount.matrix
    assert np.linalg.norm(d[:3, 3]) * 1e3 < 2.0 and _angle(np.eye(3), d[:3, :3]) < 0.5, (str(cal.mount), str(true))
    dx, dy, dyaw = TWIN_BOARD_ERROR
    B = board_on_table(0.3 + dx * 1e-3, 0.02 + dy * 1e-3, 10 + dyaw)
    assert np.linalg.norm(cal.board_base[:3, 3] - B[:3, 3]) * 1e3 < 2.0
    assert _angle(cal.board_base[:3, :3], B[:3, :3]) < 0.5
    # the rough mount and board were further off than that: the fit found them
    assert np.linalg.norm(true.matrix[:3, 3] - CameraMount.parse("0 0 10 0 0 0").matrix[:3, 3]) * 1e3 > 2.5
    assert "--calibration" in out and len(cal.views_used) == 15
    doc = json.loads(path.read_text())
    assert doc["format"] == "auto3r-camera-calibration"


def test_a_board_out_of_reach_is_refused_with_one_line(tmp_path, capsys):
    path = tmp_path / "camera.json"
    code, out, err = _run(["calibrate", "--capture", "twin", "--out", str(path), "--board-at", "0.8 0 0"], capsys)
    assert code == 2 and not path.exists()
    assert err.count("\n") == 1 and "place the board nearer the arm" in err, err


def test_a_board_where_the_views_miss_it_is_refused(tmp_path, monkeypatch, capsys):
    """The board lies 25 cm from where --board-at says (12 cm off still calibrates: the views see it
    and the fit finds it): few views see it, and the fit refuses."""
    from auto3r.auto3r_addon import live
    monkeypatch.setattr(live, "TWIN_BOARD_ERROR", (250.0, 0.0, 0.0))
    path = tmp_path / "camera.json"
    code, out, err = _run(["calibrate", "--capture", "twin", "--out", str(path), "--views", "15", "--speed", "1"],
                          capsys)
    assert code == 2 and not path.exists()
    assert err.count("\n") == 1 and "the board was found in only" in err, err


def test_calibrate_arguments_are_checked_first(tmp_path, capsys):
    code, _, err = _run(["calibrate", "--capture", "twin", "--out", str(tmp_path / "c.json"), "--views", "5"], capsys)
    assert code == 2 and "--views must be 15 to 30" in err
    code, _, err = _run(["calibrate", "--capture", "twin", "--out", str(tmp_path / "c.json"), "--board-at", "a b"],
                        capsys)
    assert code == 2 and "--board-at must be" in err
    (tmp_path / "a_file").write_text("")
    code, _, err = _run(["calibrate", "--capture", "twin", "--out", str(tmp_path / "a_file" / "c.json")], capsys)
    assert code == 2 and err.count("\n") == 1 and "cannot make the folder for --out" in err, err
    code, out, _ = _run(["calibrate", "--board-image", str(tmp_path / "board.png")], capsys)
    from PIL import Image
    assert code == 0 and Image.open(tmp_path / "board.png").size[0] > 2000
