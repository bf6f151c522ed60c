"""Calibrate Camera in the real bpy module, on the digital twin (real piper_sdk against the simulated
arm on a virtual CAN bus, real pyrealsense2 reading the simulated D435 that draws the board): the
operator writes the calibration file the scan reads, with the twin's true mount recovered; bad
settings are refused with one line before anything moves or is written; cancel stops the worker
mid-run, holds the arm and writes nothing; Use Calibration gives the scan the file's absolute path."""
from __future__ import annotations

import importlib.util
import math
import os
import threading
import time

import numpy as np
import pytest

pytestmark = [pytest.mark.blender,
              pytest.mark.skipif(importlib.util.find_spec("pyrealsense2") is None or
                                 importlib.util.find_spec("piper_sdk") is None,
                                 reason="needs pyrealsense2 and piper_sdk")]


@pytest.fixture
def addon(blender):
    import auto3r
    auto3r.register()
    yield blender
    from auto3r.auto3r_addon import calibration_job as CJ
    job = CJ.last()
    CJ.cancel_all()
    if job is not None and job._timer is not None and blender.app.timers.is_registered(job._timer):
        blender.app.timers.unregister(job._timer)   # the bpy module runs no timers: tests pump by hand
    auto3r.unregister()


def twin_settings(bpy, path, **kw):
    """The twin, 15 views, the arm at full speed (a quick run), the robot layout (the panel's box)."""
    s = bpy.context.scene.auto3r
    s.layout = 'ROBOT'
    s.calibration_source = 'TWIN'
    s.calibration_views = 15
    s.robot_speed = 1.0
    s.calibration_file = str(path)
    for k, v in kw.items():
        setattr(s, k, v)
    return s


def calibration_threads() -> list:
    return [t for t in threading.enumerate() if t.name == "auto3r-calibrate" and t.is_alive()]


def _angle(R) -> float:
    return math.degrees(math.acos(np.clip((np.trace(R) - 1) / 2, -1, 1)))


def test_twin_calibration_writes_the_file_a_scan_reads(addon, tmp_path):
    bpy = addon
    from auto3r.auto3r_addon import calibration_job as CJ
    from auto3r.auto3r_addon.live import TWIN_ERRORS, _nominal_plus
    from auto3r.core.robot.calibrate import load
    from auto3r.core.robot.piper import CameraMount
    from test_ui_scan import draw_panel
    path = tmp_path / "cal" / "camera.json"          # its folder does not exist yet
    s = twin_settings(bpy, path, board_at="0.3 0.02 10")
    log = draw_panel(bpy)
    for name in ("calibration_source", "board_at", "calibration_views", "calibration_file", "use_calibration"):
        assert ("prop", name) in log, name
    assert ("operator", "auto3r.calibrate_camera") in log and ("operator", "auto3r.save_board_image") in log
    assert ("operator", "auto3r.cancel_calibration") not in log
    t0 = time.perf_counter()
    assert bpy.ops.auto3r.calibrate_camera() == {'FINISHED'}     # blocking in the bpy module (background)
    seconds = time.perf_counter() - t0
    cal = load(path)
    true = _nominal_plus(CameraMount.parse(s.robot_mount), CameraMount.parse(TWIN_ERRORS["mount"]))
    d = np.linalg.inv(true.matrix) @ cal.mount.matrix
    assert np.linalg.norm(d[:3, 3]) * 1e3 < 2.0 and _angle(d[:3, :3]) < 0.5, (str(cal.mount), str(true))
    assert len(cal.views_used) == 15 and cal.intrinsics["width"] == 640
    job = CJ.last()
    assert job.state == "DONE" and job.views_done == 15 and len(job.lines) == 15
    assert job.lines[0].startswith("view 1/15: ") and CJ.current() is None and not calibration_threads()
    # the status line says the residual, as the file has it
    report = s.calibration_report
    assert report.startswith(f"Residual {cal.rms_position_mm:.2f} mm / {cal.rms_rotation_deg:.2f}°"), report
    assert str(path) in report and "15 views" in report
    assert job.result["mount_error"][0] < 2.0 and "twin:" in job.message and "wrote" in job.message
    assert ("label", report) in draw_panel(bpy)
    assert seconds < 60, seconds


def _refused(bpy, path, *how):
    """Calibrate Camera with the current settings: its one-line error (RuntimeError from bpy.ops)."""
    from auto3r.auto3r_addon import calibration_job as CJ
    with pytest.raises(RuntimeError) as e:
        bpy.ops.auto3r.calibrate_camera(*how)
    message = str(e.value).strip()
    assert message.startswith("Error: ") and "\n" not in message, message
    assert CJ.current() is None and not calibration_threads()
    assert not os.path.exists(path)
    assert bpy.context.scene.auto3r.calibration_report == message
    return message


def test_bad_settings_are_refused_with_one_line_and_nothing_written(addon, tmp_path):
    bpy = addon
    path = tmp_path / "camera.json"
    s = twin_settings(bpy, path, calibration_views=5)
    assert s.calibration_views == 5      # the property lets it be typed: the check says why not
    assert "Views must be 15 to 30, not 5" in _refused(bpy, path)
    assert "Views must be 15 to 30, not 5" in _refused(bpy, path, 'INVOKE_DEFAULT')   # the button's way in
    s.calibration_views = 31
    assert "Views must be 15 to 30, not 31" in _refused(bpy, path)
    s.calibration_views, s.board_at = 15, "a b"
    assert "Board At must be 'X Y YAW' (m, m, degrees), not 'a b'" in _refused(bpy, path)
    s.board_at, s.robot_mount = "0.3 0 0", "0 0 -5"
    assert "Camera Mount: " in _refused(bpy, path) and "inside the flange" in s.calibration_report
    s.robot_mount, s.calibration_file = "0 0 10 0 0 0", ""
    assert "Calibration File is empty" in _refused(bpy, path)
    s.calibration_file = str(tmp_path)
    assert "is a folder" in _refused(bpy, path)
    blocker = tmp_path / "not_a_folder"
    blocker.write_text("a file")
    s.calibration_file = str(blocker / "camera.json")
    assert "choose another Calibration File" in _refused(bpy, blocker / "camera.json")
    s.calibration_file, s.robot_speed = str(path), 0.0
    assert "Arm Speed must be more than 0" in _refused(bpy, path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["not_a_folder"]


def test_cancel_mid_run_stops_holds_the_arm_and_writes_nothing(addon, tmp_path, monkeypatch):
    bpy = addon
    from auto3r.auto3r_addon import calibration_job as CJ
    from auto3r.core.robot.arm import PiperArm
    from test_ui_scan import draw_panel
    held = []
    hold = PiperArm.hold
    monkeypatch.setattr(PiperArm, "hold", lambda self: held.append(self.can_name) or hold(self))
    path = tmp_path / "camera.json"
    s = twin_settings(bpy, path, calibration_views=20)
    assert bpy.ops.auto3r.calibrate_camera(mode='BACKGROUND') == {'FINISHED'}   # returns at once
    job = CJ.current()
    assert job is not None and job.running and bpy.app.timers.is_registered(job._timer)
    assert s.calibration_report.startswith("Calibrating (twin): ")
    log = draw_panel(bpy)
    assert ("operator", "auto3r.cancel_calibration") in log and ("operator", "auto3r.calibrate_camera") not in log
    with pytest.raises(RuntimeError, match="A camera calibration is running: cancel it first"):
        bpy.ops.auto3r.calibrate_camera(mode='BACKGROUND')   # poll refuses a second one
    end = time.perf_counter() + 40
    while job.views_done < 2 and time.perf_counter() < end:   # the timer's pump, by hand
        assert job._tick() == CJ.POLL_S, job.message
        time.sleep(0.05)
    assert job.views_done >= 2 and s.calibration_report.startswith("Calibrating (twin): view ")
    t0 = time.perf_counter()
    assert bpy.ops.auto3r.cancel_calibration() == {'FINISHED'}
    assert time.perf_counter() - t0 < 3.0
    assert job.state == "CANCELLED" and not job.running and CJ.current() is None and not calibration_threads()
    assert job.views_done < 20 and held, (job.views_done, held)
    assert "cancelled after" in s.calibration_report and "nothing was written" in s.calibration_report
    assert job._tick() is None                            # the timer ends itself
    assert not path.exists() and list(tmp_path.iterdir()) == []
    assert ("operator", "auto3r.calibrate_camera") in draw_panel(bpy)
    with pytest.raises(RuntimeError, match="No camera calibration is running"):
        bpy.ops.auto3r.cancel_calibration()


def test_use_calibration_gives_the_scan_the_absolute_path(addon, tmp_path, monkeypatch):
    bpy = addon
    import tempfile
    from auto3r.auto3r_addon.settings import config_from_settings
    from auto3r.core.scan.config import ConfigError
    s = bpy.context.scene.auto3r
    assert (s.calibration_file, s.calibration_source, s.board_at, s.calibration_views, s.use_calibration) \
        == ("//camera_calibration.json", "REALSENSE", "0.3 0 0", 20, False)
    s.layout = 'ROBOT'
    assert config_from_settings(s)[0].calibration == ""               # off: the Camera Mount as typed
    s.use_calibration = True
    # an unsaved file's '//' is the temporary folder, as the Output Folder's
    assert config_from_settings(s)[0].calibration == os.path.join(tempfile.gettempdir(), "camera_calibration.json")
    s.calibration_file = str(tmp_path / "sub" / ".." / "camera.json")
    assert config_from_settings(s)[0].calibration == str(tmp_path / "camera.json")
    monkeypatch.chdir(tmp_path)
    s.calibration_file = "rel.json"
    assert config_from_settings(s)[0].calibration == str(tmp_path / "rel.json")
    s.calibration_file = " "
    with pytest.raises(ConfigError, match="Use Calibration needs a Calibration File"):
        config_from_settings(s)
    s.layout = 'SPHERE'                                              # hidden robot settings never refuse a sphere
    assert config_from_settings(s)[0].calibration == ""


def test_save_board_image(addon, tmp_path):
    bpy = addon
    from PIL import Image
    assert bpy.ops.auto3r.save_board_image(filepath=str(tmp_path / "board.png")) == {'FINISHED'}
    img = Image.open(tmp_path / "board.png")
    assert img.size[0] > 2000 and img.size[0] > img.size[1]           # A4 landscape at 10 px/mm
    assert bpy.ops.auto3r.save_board_image(filepath=str(tmp_path / "sub" / "board")) == {'FINISHED'}
    assert (tmp_path / "sub" / "board.png").read_bytes() == (tmp_path / "board.png").read_bytes()
    (tmp_path / "dir.png").mkdir()
    with pytest.raises(RuntimeError, match="is a folder"):
        bpy.ops.auto3r.save_board_image(filepath=str(tmp_path / "dir.png"))
