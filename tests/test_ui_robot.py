"""The add-on UI with the Robot Arm layout in the real bpy module: Place Candidates computes the
arm's reachable poses and builds the rig at rest, the scan (the blocking one, and the timer's,
driven by hand) uses exactly that setup, renders path mode's frames through the queue and leaves
the rig animated through the scan; workspace errors are reports that lose nothing."""
from __future__ import annotations

import json
import re
import time

import numpy as np
import pytest


@pytest.fixture(scope="module", autouse=True)
def _one_torch_thread(one_torch_thread):
    yield


pytestmark = pytest.mark.blender

SIZE = 0.12   # m: the object's bounding sphere (the Piper reaches objects up to 0.4 m wide)


@pytest.fixture
def addon(blender):
    import auto3r
    auto3r.register()
    yield blender
    from auto3r.auto3r_addon import jobs
    jobs.cancel_all()
    auto3r.unregister()


def small_object(bpy):
    """The built-in Suzanne, scaled to SIZE (a desk object in metres)."""
    from auto3r.auto3r_addon.scene import build_default_object, scale_to_size
    obj = build_default_object()
    scale_to_size(obj, SIZE)
    return obj


def robot_settings(bpy, out, **kw):
    """Robot Arm layout and a tiny scan: 32 px wide (4:3), 8 candidates, 6 views, 60 iterations."""
    s = bpy.context.scene.auto3r
    s.layout = 'ROBOT'
    s.quality = 'CUSTOM'
    s.resolution, s.iterations, s.samples = 32, 60, 4
    s.views, s.candidates, s.eval_views, s.live_every = 6, 8, 1, 20
    s.method = 'RANDOM'
    s.output_dir = str(out)
    for k, v in kw.items():
        setattr(s, k, v)
    return s


def gl_matrix(obj) -> np.ndarray:
    return np.array(obj.matrix_world, np.float64)


def stored_setup(bpy):
    from auto3r.auto3r_addon import candidates as C
    from auto3r.auto3r_addon.target import ROBOT_SETUP
    from auto3r.core.scan.setup import ScanSetup
    return ScanSetup.from_state(json.loads(bpy.data.collections[C.COLLECTION][ROBOT_SETUP]))


def test_settings_convert_and_draw(addon, tmp_path):
    bpy = addon
    from auto3r.auto3r_addon.settings import SETTING_LABELS, config_from_settings
    from auto3r.core.scan.config import Layout, ScanConfig
    from test_ui_scan import draw_panel
    s = bpy.context.scene.auto3r
    d = ScanConfig()
    # defaults are ScanConfig's, and a sphere scan never sees the (hidden) robot settings
    s.robot_speed, s.travel = 0.0, 5.0
    config, _ = config_from_settings(s)
    assert (config.robot_speed, config.travel) == (d.robot_speed, d.travel)
    s.robot_speed, s.travel = d.robot_speed, d.travel
    log = draw_panel(bpy)
    assert ("prop", "robot_distance") not in log
    robot_settings(bpy, tmp_path, robot_distance=0.3, robot_height=0.05, robot_mount="0 0 20 0 0 0",
                   travel=4.0, robot_budget=60.0, path_frames=3, path_candidates=5)
    config, _ = config_from_settings(s)
    assert config.layout is Layout.ROBOT
    assert (config.robot_distance, config.robot_height, config.robot_mount, config.robot_roll, config.robot_speed,
            config.travel, config.robot_budget, config.path_frames, config.path_candidates) \
        == (0.3, 0.05, "0 0 20 0 0 0", 180.0, 0.5, 4.0, 60.0, 3, 5)   # as typed (the properties are float32)
    s.robot_roll = np.radians(30.0)
    assert config_from_settings(s)[0].robot_roll == 30.0
    log = draw_panel(bpy)
    for name in ("robot_distance", "robot_height", "robot_mount", "robot_roll", "robot_speed", "travel",
                 "robot_budget", "path_frames", "path_candidates", "robot_links"):
        assert ("prop", name) in log, name
    assert ("label", "Robot Arm") in log
    # bad values are named in the panel's words
    for field in ("robot_mount", "robot_speed", "path_frames"):
        assert field in SETTING_LABELS
    s.robot_mount = "0 0 -5"
    with pytest.raises(ValueError, match="Camera Mount: .*inside the flange"):
        config_from_settings(s)
    s.robot_mount, s.robot_speed = d.robot_mount, 0.0
    with pytest.raises(ValueError, match="Arm Speed must be more than 0"):
        config_from_settings(s)


def test_robot_camera_is_the_capture_camera(addon):
    """Place Candidates computes the poses with the capture's camera model, without a capture scene."""
    bpy = addon
    from auto3r.auto3r_addon.capture import CaptureStage, render_settings
    from auto3r.auto3r_addon.settings import config_from_settings
    from auto3r.auto3r_addon.target import robot_camera
    obj = small_object(bpy)
    config = config_from_settings(robot_settings(bpy, "/tmp"))[0].resolved()
    T = np.eye(4)
    T[:3, 3] = (0.1, 0.2, 0.3)
    with CaptureStage(obj, render_settings(config)) as stage:
        assert robot_camera(config)(T).to_dict() == stage.camera(T).to_dict()
    cam = robot_camera(config)(T)
    assert (cam.width, cam.height) == (32, 24)   # the D435's 4:3


def test_place_then_blocking_path_scan_animates_the_arm(addon, tmp_path):
    bpy = addon
    from auto3r.auto3r_addon import candidates as C
    from auto3r.auto3r_addon import jobs
    from auto3r.auto3r_addon.target import ROBOT_SETUP
    from auto3r.core.cameras import opencv_from_opengl
    from auto3r.core.robot.export import read_trajectory
    from auto3r.core.robot.piper import camera_pose
    from test_ui_scan import draw_panel
    obj = small_object(bpy)
    out = tmp_path / "scan"
    s = robot_settings(bpy, out, path_frames=2)
    t0 = time.perf_counter()
    assert bpy.ops.auto3r.place_candidates() == {'FINISHED'}
    t_place = time.perf_counter() - t0
    # the pool report, the cameras at the arm's reachable poses, the rig at rest
    m = re.fullmatch(r"(\d+) of (\d+) lattice poses reachable; (\d+) candidates", s.robot_report)
    assert m, s.robot_report
    reachable, lattice, n = map(int, m.groups())
    assert n == 8 and reachable >= n and lattice > reachable
    assert ("label", s.robot_report) in draw_panel(bpy)
    coll = bpy.data.collections[C.COLLECTION]
    assert coll["auto3r_layout"] == "robot" and ROBOT_SETUP in coll
    setup = stored_setup(bpy)
    robot = setup.robot
    assert (robot.reachable, robot.lattice, len(robot.joints)) == (reachable, lattice, n)
    cams = C.candidate_objects()
    assert [int(c[C.TAG]) for c in cams] == list(range(n))
    world = robot.base_world @ camera_pose(robot.joints, robot.mount)   # the FK of each candidate's joints
    for cam, T in zip(cams, world):
        placed = opencv_from_opengl(gl_matrix(cam))
        np.testing.assert_allclose(placed[:3, 3], T[:3, 3], atol=1e-6)
        np.testing.assert_allclose(placed[:3, :3], T[:3, :3], atol=1e-5)
    assert C.robot_rigs() == ["Piper"] and not C.rig_animated("Piper")
    arm = bpy.data.objects["Piper"]
    np.testing.assert_allclose(gl_matrix(arm), robot.base_world, atol=1e-6)
    assert [tuple(arm.pose.bones[f"link{i}"].rotation_euler) for i in range(1, 7)] == [(0.0, 0.0, 0.0)] * 6
    assert {"Piper_D435", "Piper_Table"} <= set(bpy.data.objects.keys())
    assert bpy.context.active_object == obj
    # the scan (blocking: the worker thread, the main thread serving its queue), path mode
    t0 = time.perf_counter()
    assert bpy.ops.auto3r.start_scan(mode='BLOCKING') == {'FINISHED'}
    t_scan = time.perf_counter() - t0
    job = jobs.last_job(bpy.context.scene.name)
    assert job.state == "DONE", job.message
    assert job.mode == "blocking" and len(job.captured) == 6 and len(job.path_views) == 2
    assert sorted(job.train_indices) == [-1, -1] + sorted(job.captured) and len(job.train_views) == 8
    assert "robot" in s.status and "s over" in s.status, s.status
    # the same setup Place Candidates made: the scan's candidates are the placed poses
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["setup"]["robot"]["base_world"] == robot.base_world.tolist()
    assert metrics["robot_seconds"] == pytest.approx(job.robot.seconds) and metrics["frames"] == 8
    traj = read_trajectory(out / "robot" / "trajectory.json")
    names = [c.name for c in traj.captures]
    assert sorted(n for n in names if n.startswith("cand_")) == sorted(f"cand_{i:03d}" for i in job.captured)
    assert len([n for n in names if n.startswith("path_")]) == 2
    for f in ("trajectory.csv", "replay_piper.py"):
        assert (out / "robot" / f).is_file()
    # the animated rig in the artist's scene: Play shows the arm moving through the scan
    assert C.rig_animated("Piper") and job.rig_name == "Piper"
    arm = bpy.data.objects["Piper"]
    assert arm.animation_data.action.name == "Piper_Action"
    scene = bpy.context.scene
    markers = {mk.name: mk.frame for mk in scene.timeline_markers}
    assert sorted(markers) == sorted(names)
    assert scene.frame_end == len(traj.joints) and "Piper_CameraPath" in bpy.data.objects
    for i in job.captured[:3]:
        scene.frame_set(markers[f"cand_{i:03d}"])
        np.testing.assert_allclose(gl_matrix(bpy.data.objects["Piper_D435"]),
                                   gl_matrix(bpy.data.objects[f"Auto3R Cand {i:03d}"]), atol=2e-4)
    # Clear removes the candidates and the arm
    assert bpy.ops.auto3r.clear() == {'FINISHED'}
    assert C.robot_rigs() == [] and "Auto3R Robot" not in bpy.data.collections
    assert s.robot_report == "" and not scene.timeline_markers
    # the setup Place Candidates kept is the one the API computes: the same scan, bit for bit
    from dataclasses import replace

    from auto3r.auto3r_addon import api
    from auto3r.auto3r_addon.settings import config_from_settings
    config = replace(config_from_settings(s)[0], object_size=SIZE)
    t0 = time.perf_counter()
    api.scan(config, str(tmp_path / "api"), "suzanne", progress=None)    # resets the scene
    t_api = time.perf_counter() - t0
    for rel in ("robot/trajectory.csv", "captures/train/cameras.json", "captures/eval/cameras.json", "asset.ply"):
        assert (tmp_path / "api" / rel).read_bytes() == (out / rel).read_bytes(), rel
    api_metrics = json.loads((tmp_path / "api" / "metrics.json").read_text())
    assert api_metrics["setup"] == metrics["setup"] and api_metrics["captured"] == metrics["captured"]
    print(f"\nplace {t_place:.1f} s, panel scan {t_scan:.1f} s, API scan {t_api:.1f} s")


def test_threaded_scan_places_itself_and_cancel_keeps_the_arm(addon, tmp_path):
    """Start Scan with nothing placed places the robot candidates itself; the timer's scan,
    driven by hand and cancelled, still animates the arm through the views it took."""
    bpy = addon
    from auto3r.auto3r_addon import candidates as C
    from auto3r.auto3r_addon import jobs
    from test_ui_scan import pump_until
    small_object(bpy)
    out = tmp_path / "scan"
    s = robot_settings(bpy, out, iterations=400)   # progress every 20 iterations
    assert bpy.ops.auto3r.start_scan(mode='BACKGROUND') == {'FINISHED'}
    job = jobs.current()
    assert job is not None and job.threaded and job.setup.robot is not None
    assert len(C.candidate_objects()) == 8 and C.robot_rigs() == ["Piper"] and s.robot_report
    pump_until(job, lambda: len(job.captured) >= 4 and job.progress.get("iteration", 0) >= 20, timeout=180)
    assert bpy.ops.auto3r.cancel_scan() == {'FINISHED'}
    assert job.state == "CANCELLED" and not job.running
    assert s.status.startswith("Cancelled") and "robot" in s.status
    assert (out / "robot" / "trajectory.json").is_file()
    markers = sorted(m.name for m in bpy.context.scene.timeline_markers)
    assert markers == sorted(f"cand_{i:03d}" for i in job.captured)
    assert C.rig_animated("Piper")


def test_workspace_errors_lose_nothing_and_sphere_works(addon, tmp_path):
    bpy = addon
    from auto3r.auto3r_addon import candidates as C
    obj = small_object(bpy)
    s = robot_settings(bpy, tmp_path / "scan")
    bpy.ops.ed.undo_push(message="init")     # the bpy module starts without an undo stack
    bpy.ops.ed.undo_push(message="before")
    assert bpy.ops.auto3r.place_candidates() == {'FINISHED'}
    bpy.ops.ed.undo_push(message="robot placed")   # operators called from Python push no undo step
    report = s.robot_report
    placed = {c.name: gl_matrix(c) for c in C.candidate_objects()}
    base = gl_matrix(bpy.data.objects["Piper"])

    def unchanged():
        now = {c.name: gl_matrix(c) for c in C.candidate_objects()}
        assert now.keys() == placed.keys()
        for name, m in placed.items():
            np.testing.assert_array_equal(now[name], m)
        np.testing.assert_array_equal(gl_matrix(bpy.data.objects["Piper"]), base)
        assert s.robot_report == report and "Auto3R Capture" not in bpy.data.scenes

    # an object too large for the arm's workspace
    bpy.ops.mesh.primitive_cube_add(size=1.0)
    s.target = bpy.context.active_object
    with pytest.raises(RuntimeError, match="too large for the Piper's workspace"):
        bpy.ops.auto3r.place_candidates()
    with pytest.raises(RuntimeError, match="too large"):
        bpy.ops.auto3r.start_scan(mode='BLOCKING')
    s.target = obj
    unchanged()
    # into the table, out of reach, the camera inside the flange
    for kw, match in (({"robot_height": -0.05}, "into the table"),
                      ({"robot_distance": 0.9}, "out of reach"),
                      ({"robot_mount": "0 0 -5"}, "Camera Mount: .*inside the flange")):
        saved = {k: getattr(s, k) for k in kw}
        for k, v in kw.items():
            setattr(s, k, v)
        with pytest.raises(RuntimeError, match=match):
            bpy.ops.auto3r.place_candidates()
        for k, v in saved.items():
            setattr(s, k, v)
        unchanged()
    # a candidate moved by hand: the arm's joints belong to the poses
    cam = bpy.data.objects["Auto3R Cand 003"]
    cam.location.x += 0.01
    with pytest.raises(RuntimeError, match="'Auto3R Cand 003' was moved.*Place Candidates again"):
        bpy.ops.auto3r.start_scan(mode='BLOCKING')
    assert "Auto3R Capture" not in bpy.data.scenes
    cam.location.x -= 0.01
    # back to the sphere: its candidates, the rest-pose rig and the pool report go
    s.layout = 'SPHERE'
    assert bpy.ops.auto3r.place_candidates() == {'FINISHED'}
    coll = bpy.data.collections[C.COLLECTION]
    assert coll["auto3r_layout"] == "sphere" and len(C.candidate_objects()) == 6 + 8   # the plan and the 8
    center = np.array(coll["auto3r_center"])
    pos = np.array([gl_matrix(c)[:3, 3] for c in C.candidate_objects()])
    np.testing.assert_allclose(np.linalg.norm(pos - center, axis=1), coll["auto3r_distance"], rtol=1e-5)
    assert C.robot_rigs() == [] and s.robot_report == ""
    # undo: the robot placement again (its rig and report), then nothing
    bpy.ops.ed.undo_push(message="sphere placed")
    bpy.ops.ed.undo()
    assert bpy.context.scene.auto3r.robot_report == report
    assert bpy.data.collections[C.COLLECTION]["auto3r_layout"] == "robot"
    assert "Piper" in bpy.data.objects and len(C.candidate_objects()) == len(placed)
    bpy.ops.ed.undo()
    assert C.COLLECTION not in bpy.data.collections and "Piper" not in bpy.data.objects

