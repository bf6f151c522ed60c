"""The add-on UI in the real bpy module: every operator, the threaded scan driven by hand,
cancel, undo, live Gaussians, score colours, and bad input (each a clear report, no lost work)."""
from __future__ import annotations

import json
import math
import os
import sys
import threading
import time
import traceback

import numpy as np
import pytest

pytestmark = pytest.mark.blender


@pytest.fixture
def addon(blender):
    import auto3r
    auto3r.register()
    yield blender
    from auto3r.auto3r_addon import jobs
    jobs.cancel_all()
    auto3r.unregister()


def small(bpy, out, **kw):
    """A tiny scan budget: 32 px, 8 candidates, 6 views, 60 iterations, 4 samples."""
    s = bpy.context.scene.auto3r
    s.quality = 'CUSTOM'
    s.resolution, s.iterations, s.samples = 32, 60, 4
    s.views, s.candidates, s.eval_views, s.validation_views, s.live_every = 6, 8, 2, 2, 20
    s.method = 'RANDOM'
    s.output_dir = str(out)
    for k, v in kw.items():
        setattr(s, k, v)
    return s


def suzanne(bpy):
    from auto3r.auto3r_addon.scene import build_default_object
    return build_default_object()


def marker_material(bpy, i):
    return bpy.data.objects[f"Auto3R Marker {i:03d}"].material_slots[0].material.name


def user_scene_state(bpy):
    from auto3r.auto3r_addon import compat
    s = bpy.context.scene
    return (s.render.engine, s.render.resolution_x, s.render.film_transparent, s.world, s.camera,
            compat.scene_compositor(s) if compat.COMPOSITOR_NODE_GROUP else s.node_tree, len(bpy.data.scenes),
            s.render.compositor_device if hasattr(s.render, "compositor_device") else None)


# --- Place Candidates, undo, Clear --------------------------------------------------------------

def test_place_candidates_look_at_object_and_undo(addon, tmp_path):
    bpy = addon
    obj = suzanne(bpy)
    small(bpy, tmp_path)
    bpy.ops.ed.undo_push(message="init")  # the bpy module starts without an undo stack
    bpy.ops.ed.undo_push(message="before")
    assert bpy.ops.auto3r.place_candidates() == {'FINISHED'}
    from auto3r.auto3r_addon import candidates as C
    from auto3r.auto3r_addon.scene import object_bounds
    coll = bpy.data.collections[C.COLLECTION]
    assert coll.name in bpy.context.scene.collection.children
    cams = C.candidate_objects()   # active: the plan (fixed mode's 6 views) and the 8 candidates
    assert [int(c["auto3r_index"]) for c in cams] == list(range(14)) and coll["auto3r_plan"] == 6
    center, radius = object_bounds(obj)
    s = bpy.context.scene.auto3r
    assert s.radius == pytest.approx(coll["auto3r_distance"]) and s.radius > radius
    for c in cams:
        mw = np.array(c.matrix_world)
        to_center = center - mw[:3, 3]
        assert np.linalg.norm(to_center) == pytest.approx(s.radius, rel=1e-5)
        forward = -mw[:3, 2]  # Blender cameras look down their local -Z
        assert forward @ to_center / np.linalg.norm(to_center) > 0.9999
        marker = bpy.data.objects[f"Auto3R Marker {int(c['auto3r_index']):03d}"]
        assert marker.parent == c and marker.type == 'MESH'
        assert marker.material_slots[0].material.name == C.UNSCORED_MATERIAL
    assert bpy.context.active_object == obj  # the artist's selection is kept
    bpy.ops.ed.undo()
    assert C.COLLECTION not in bpy.data.collections
    assert not any(o.name.startswith(("Auto3R Cand", "Auto3R Marker")) for o in bpy.data.objects)
    assert [o.name for o in bpy.data.objects] == ["Suzanne"]


def test_hemisphere_layout_and_manual_radius(addon, tmp_path):
    bpy = addon
    obj = suzanne(bpy)
    small(bpy, tmp_path, layout='HEMISPHERE', auto_radius=False, radius=7.5, candidates=12)
    bpy.ops.auto3r.place_candidates()
    from auto3r.auto3r_addon import candidates as C
    from auto3r.auto3r_addon.scene import object_bounds
    center, _ = object_bounds(obj)
    pos = np.array([np.array(c.matrix_world)[:3, 3] for c in C.candidate_objects()])
    assert len(pos) == 6 + 12 and np.all(pos[:, 2] >= center[2] - 1e-6)
    np.testing.assert_allclose(np.linalg.norm(pos - center, axis=1), 7.5, rtol=1e-5)
    s = bpy.context.scene.auto3r
    s.radius = 0.5  # inside the object
    with pytest.raises(RuntimeError, match="inside the object"):
        bpy.ops.auto3r.place_candidates()
    assert len(C.candidate_objects()) == 6 + 12  # the previous candidates are untouched


def test_clear_removes_candidates(addon, tmp_path):
    bpy = addon
    suzanne(bpy)
    small(bpy, tmp_path)
    bpy.ops.auto3r.place_candidates()
    n_cam_data = len(bpy.data.cameras)
    assert bpy.ops.auto3r.clear() == {'FINISHED'}
    assert "Auto3R Candidates" not in bpy.data.collections
    assert [o.name for o in bpy.data.objects] == ["Suzanne"]
    assert len(bpy.data.cameras) == n_cam_data - 1 and "Auto3R Marker" not in bpy.data.meshes


# --- the blocking scan (blender --background, scripts) --------------------------------------

def test_blocking_scan_colours_marks_exports(addon, tmp_path):
    bpy = addon
    obj = suzanne(bpy)
    out = tmp_path / "scan"
    small(bpy, out)
    before = user_scene_state(bpy)
    assert bpy.ops.auto3r.start_scan(mode='BLOCKING') == {'FINISHED'}
    from auto3r.auto3r_addon import candidates as C, jobs
    from auto3r.auto3r_addon import compat
    from auto3r.auto3r_addon.gaussians_bpy import (POINTS_MODIFIER, gaussian_count, is_gaussian_object,
                                                   is_native_gaussian_object)
    job = jobs.last_job(bpy.context.scene.name)
    assert job.state == "DONE" and not job.running and jobs.current() is None
    assert job.mode == "blocking" and not job.thread.is_alive()  # auto = blocking headless
    s = bpy.context.scene.auto3r
    assert s.status.startswith("Done: 6 views") and s.progress == 1.0
    # the artist's scene is as it was: capture scene, world, camera and compositor are gone
    assert user_scene_state(bpy) == before
    assert "Auto3R Capture" not in bpy.data.scenes and "Auto3R_World" not in bpy.data.worlds
    assert "auto3r_scan_target" not in obj
    # outputs
    for f in ("asset.ply", "asset.splat", "metrics.json", "captures/transforms.json"):
        assert (out / f).is_file(), f
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["views"] == 6 and metrics["captured"] == job.captured and not metrics["cancelled"]
    # capture marks: captured in order, numbered
    assert len(job.captured) == 6 and len(set(job.captured)) == 6
    for order, i in enumerate(job.captured, 1):
        cam = bpy.data.objects[f"Auto3R Cand {i:03d}"]
        assert cam["auto3r_captured"] and cam["auto3r_capture_order"] == order
        assert marker_material(bpy, i) == C.CAPTURED_MATERIAL
        assert bpy.data.objects[f"Auto3R Label {i:03d}"].data.body == str(order)
    # score colours and history: 1 selection adding 2 views (4 initial views + 2 selected; active
    # mode's recipe: up to 4 views a selection)
    steps = metrics["steps"]
    assert len(steps) == 1 and steps[0]["batch"] == job.captured[4:]
    scored = {int(k) for k in steps[0]["scores"]}
    assert scored and scored.isdisjoint(job.captured[:4])   # scored, then 2 of them captured
    for i in set(range(14)) - set(job.captured):    # the plan's 6 views and the 8 candidates
        cam = bpy.data.objects[f"Auto3R Cand {i:03d}"]
        hist = list(cam["auto3r_score_history"])
        assert len(hist) == 1
        if i not in scored:                # its plan cell already had a view: out of play, grey
            assert math.isnan(hist[0]) and marker_material(bpy, i) == C.UNSCORED_MATERIAL
            continue
        assert hist == pytest.approx([st["scores"].get(str(i), st["scores"].get(i)) for st in steps])
        t = cam["auto3r_score_norm"]
        assert 0.0 <= t <= 1.0
        assert marker_material(bpy, i) == C.SCORE_MATERIAL.format(C.level_of(t))
    # the viewport colour of the ramp goes from blue to red
    lo = bpy.data.materials.get(C.SCORE_MATERIAL.format(0)) or C.score_material(0.0)
    hi = bpy.data.materials.get(C.SCORE_MATERIAL.format(C.SCORE_LEVELS - 1)) or C.score_material(1.0)
    assert lo.diffuse_color[2] > lo.diffuse_color[0] and hi.diffuse_color[0] > hi.diffuse_color[2]
    # the Gaussians stay in the scene with their attributes and the colour display
    g = bpy.data.objects[s.gaussians_object]
    assert is_gaussian_object(g) and g.name in bpy.context.scene.objects
    assert gaussian_count(g) == metrics["gaussians"]
    assert is_native_gaussian_object(g) == compat.NATIVE_SPLATS  # Blender 5.3's own splats
    assert compat.NATIVE_SPLATS or g.modifiers[POINTS_MODIFIER]
    assert job.live_updates >= 1
    # Export Gaussians (.ply and .splat) and Export Captures
    from auto3r.core.assets.formats import read_gaussians
    for name in ("export.ply", "export.splat"):
        assert bpy.ops.auto3r.export_gaussians(filepath=str(tmp_path / name)) == {'FINISHED'}
        a = read_gaussians(tmp_path / name)
        assert len(a) == gaussian_count(g)
    assert bpy.ops.auto3r.export_captures(directory=str(tmp_path / "caps")) == {'FINISHED'}
    tf = json.loads((tmp_path / "caps" / "transforms.json").read_text())
    assert len(tf["frames"]) == 6 and tf["w"] == tf["h"] == 32
    assert [f["auto3r_candidate"] for f in tf["frames"]] == job.captured
    for f, i in zip(tf["frames"], job.captured):
        assert (tmp_path / "caps" / f["file_path"]).is_file() and (tmp_path / "caps" / f["depth_file_path"]).is_file()
        # nerfstudio's transform_matrix is Blender's (OpenGL) camera-to-world
        np.testing.assert_allclose(f["transform_matrix"],
                                   np.array(bpy.data.objects[f"Auto3R Cand {i:03d}"].matrix_world), atol=1e-5)
    # Clear with the Gaussians
    assert bpy.ops.auto3r.clear(gaussians=True) == {'FINISHED'}
    assert [o.name for o in bpy.data.objects] == ["Suzanne"]


def test_inline_mode_runs_the_same_worker_on_the_main_thread(addon, tmp_path):
    bpy = addon
    obj = suzanne(bpy)
    from auto3r.auto3r_addon import jobs
    from auto3r.auto3r_addon.settings import config_from_settings
    config, out = config_from_settings(small(bpy, tmp_path / "scan", views=5, eval_views=0, iterations=20))
    job = jobs.start_scan(bpy.context.scene, obj, config, out, mode="inline")
    assert job.state == "DONE" and job.thread is None and len(job.captured) == 5
    assert (tmp_path / "scan" / "asset.splat").is_file()


def test_gaussians_stay_in_the_blend(addon, tmp_path):
    bpy = addon
    from auto3r.auto3r_addon import compat
    from auto3r.auto3r_addon.gaussians_bpy import gaussian_count
    suzanne(bpy)
    small(bpy, tmp_path / "scan", views=4, candidates=4, eval_views=0)
    bpy.ops.auto3r.start_scan(mode='BLOCKING')
    name = bpy.context.scene.auto3r.gaussians_object
    n = gaussian_count(bpy.data.objects[name])
    path = tmp_path / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=str(path))
    obj = bpy.data.objects[name]
    assert gaussian_count(obj) == n and ("radiance:base" if compat.NATIVE_SPLATS else "opacity") in obj.data.attributes
    assert bpy.context.scene.auto3r.gaussians_object == name
    assert len([o for o in bpy.data.objects if o.name.startswith("Auto3R Cand")]) == 4 + 4   # the plan and the 4


# --- the threaded scan, driven by hand ----------------------------------------------------------

def pump_until(job, cond, timeout=120.0):
    t0 = time.perf_counter()
    while not cond():
        job.pump()
        assert time.perf_counter() - t0 < timeout, "timed out"
        time.sleep(0.005)


def test_threaded_scan_by_hand(addon, tmp_path):
    bpy = addon
    suzanne(bpy)
    small(bpy, tmp_path / "scan", iterations=120)
    from auto3r.auto3r_addon import compat, jobs
    assert bpy.ops.auto3r.start_scan(mode='BACKGROUND') == {'FINISHED'}
    job = jobs.current()
    assert job is not None and job.threaded and job.thread.is_alive()
    assert bpy.app.timers.is_registered(job._timer)
    # the worker cannot get a single view without the main thread rendering it
    t0 = time.perf_counter()
    while job.requests.qsize() == 0 and time.perf_counter() - t0 < 20:
        time.sleep(0.01)
    time.sleep(0.2)
    assert job.captured == [] and job.requests.qsize() == 1
    seen_live = []
    pump_until(job, lambda: (seen_live.append(job.live_updates) or not job.running))
    assert job.state == "DONE" and len(job.captured) == 6
    assert max(seen_live) >= 1 and seen_live[0] == 0
    assert job.live_updates >= 3  # 120 iterations, every 20
    assert job._tick() is None  # the timer callback ends itself once the job is done
    job.thread.join(timeout=5)
    assert not job.thread.is_alive()
    assert bpy.context.scene.auto3r.progress == 1.0
    assert (tmp_path / "scan" / "asset.ply").is_file()
    g = bpy.context.scene.auto3r.gaussians_object
    assert bpy.data.objects[g].data.name == g  # live updates replace the mesh, keeping its name
    datas = bpy.data.pointclouds if compat.NATIVE_SPLATS else bpy.data.meshes
    assert len([m for m in datas if m.name.startswith(g)]) == 1


class LayoutRecorder:
    """Headless Blender has no region to draw a panel into, so ``draw`` gets this recorder: it
    checks every property and operator the panel names really exists and records the text."""

    def __init__(self, bpy, log):
        self.bpy, self.log = bpy, log

    def __getattr__(self, name):  # row(), column(), box(), separator() ... -> a nested recorder
        return lambda *a, **kw: LayoutRecorder(self.bpy, self.log)

    def __setattr__(self, name, value):
        object.__setattr__(self, name, value)

    def prop(self, data, name, **kw):
        assert name in data.bl_rna.properties, name
        self.log.append(("prop", name))

    def operator(self, idname, **kw):
        mod, op = idname.split(".")
        assert op in dir(getattr(self.bpy.ops, mod)), idname
        self.log.append(("operator", idname))

    def label(self, text="", **kw):
        self.log.append(("label", text))

    def progress(self, factor=0.0, text="", **kw):
        assert 0.0 <= factor <= 1.0
        self.log.append(("progress", text))


def draw_panel(bpy):
    log = []
    panel = type("P", (), {})()
    panel.layout = LayoutRecorder(bpy, log)
    bpy.types.AUTO3R_PT_main.draw(panel, bpy.context)
    return log


def test_panel_draws_settings_progress_and_legend(addon, tmp_path):
    bpy = addon
    suzanne(bpy)
    small(bpy, tmp_path / "scan", iterations=120)
    from auto3r.auto3r_addon import jobs
    bpy.ops.auto3r.start_scan(mode='BACKGROUND')
    job = jobs.current()
    pump_until(job, lambda: job.progress.get("step", 0) >= 1 or not job.running)
    assert 0.0 < job.fraction() < 1.0
    assert job.elapsed() > 0 and (job.remaining() is None or job.remaining() >= 0)
    assert "views" in job.status_line() and job.score_range[0] <= job.score_range[1]
    assert 0.0 < bpy.context.scene.auto3r.progress < 1.0
    log = draw_panel(bpy)
    assert ("operator", "auto3r.cancel_scan") in log and ("operator", "auto3r.start_scan") not in log
    assert any(k == "progress" and "Iteration" in t for k, t in log)
    assert any(k == "label" and t.startswith("Step 1") for k, t in log)
    assert any(k == "label" and "Remaining" in t for k, t in log)
    assert ("label", "Candidate score (per step)") in log
    job.cancel()
    log = draw_panel(bpy)
    assert ("operator", "auto3r.start_scan") in log and ("operator", "auto3r.cancel_scan") not in log
    for name in ("target", "layout", "candidates", "radius", "views", "quality", "selection", "method", "output_dir"):
        assert ("prop", name) in log
    assert ("label", "Auto: 6 views, chosen by random") in log      # what Automatic comes to, said
    bpy.context.scene.auto3r.method, bpy.context.scene.auto3r.views = 'AUTO3R', 20
    assert ("label", "Auto: 20 well-spread views") in draw_panel(bpy)
    for op in ("place_candidates", "export_gaussians", "export_captures", "import_gaussians", "clear"):
        assert ("operator", "auto3r." + op) in log
    assert any(k == "label" and t.startswith("Cancelled") for k, t in log)


def test_panel_shows_the_estimate_and_why_the_views_stopped(addon, tmp_path):
    bpy = addon
    suzanne(bpy)
    out = tmp_path / "scan"
    # any estimate is above 1 dB; 64 px and 20 views: what the shipped calibration covers
    small(bpy, out, iterations=400, method='COVERAGE', stop_at=1.0, resolution=64, views=20, candidates=24)
    for name in ("stop_at", "stop_gain"):
        assert ("prop", name) in draw_panel(bpy)
    from auto3r.auto3r_addon import jobs
    bpy.ops.auto3r.start_scan(mode='BACKGROUND')
    job = jobs.current()
    pump_until(job, lambda: job.progress.get("stopped") or not job.running)
    assert job.running, "the scan ended before the panel could show the stop"
    log = draw_panel(bpy)
    assert ("prop", "validation_views") in log
    assert any(k == "label" and t.startswith("Estimated PSNR") and t.endswith(" dB (on 2 validation views)")
               for k, t in log), log
    assert any(k == "label" and t.startswith("Views stopped: the predicted PSNR") for k, t in log)
    pump_until(job, lambda: not job.running)
    assert job.state == "DONE", job.message
    status = bpy.context.scene.auto3r.status
    assert status.startswith("Done: 4 views") and "predicted" in status and "views stopped early" in status
    m = json.loads((out / "metrics.json").read_text())
    assert m["views"] == 4 and m["iterations"] == 400 and "reached the target 1 dB" in m["stopped_early"]
    assert m["predicted_psnr_mean"] > 1.0
    assert m["estimate_source"] == "validation" and m["validation_views"] == 2
    # without validation views the uncertainty model predicts: at 32 px its estimate is rough, so the
    # stop rule is refused with one line, and without it the panel says so beside the number
    small(bpy, tmp_path / "rough", iterations=200, method='COVERAGE', stop_at=1.0, validation_views=0)
    with pytest.raises(RuntimeError, match="calibrated for 64-128 px views only, not 32 px"):
        bpy.ops.auto3r.start_scan(mode='BLOCKING')
    small(bpy, tmp_path / "rough", iterations=200, method='COVERAGE', stop_at=0.0, views=5, overwrite=True,
          validation_views=0)
    bpy.ops.auto3r.start_scan(mode='BACKGROUND')
    job = jobs.current()
    pump_until(job, lambda: job.progress.get("predicted_psnr") is not None or not job.running)
    assert any(k == "label" and t.startswith("Predicted PSNR") and t.endswith("(rough: not calibrated for this "
                                                                                 "layout, size or view count)")
               for k, t in draw_panel(bpy)), draw_panel(bpy)
    pump_until(job, lambda: not job.running)
    assert job.state == "DONE", job.message


def test_cancel_mid_scan_keeps_partial_asset(addon, tmp_path):
    bpy = addon
    obj = suzanne(bpy)
    out = tmp_path / "scan"
    small(bpy, out, iterations=3000, views=6)
    from auto3r.auto3r_addon import jobs
    before = user_scene_state(bpy)
    bpy.ops.auto3r.start_scan(mode='BACKGROUND')
    job = jobs.current()
    pump_until(job, lambda: job.progress.get("iteration", 0) >= 40)
    t0 = time.perf_counter()
    assert bpy.ops.auto3r.cancel_scan() == {'FINISHED'}
    assert time.perf_counter() - t0 < 2.0
    assert not job.running and job.state == "CANCELLED" and jobs.current() is None
    assert not job.thread.is_alive()
    assert job.progress["iteration"] < 3000
    # consistent scene, partial asset kept (file and object)
    assert user_scene_state(bpy) == before and "auto3r_scan_target" not in obj
    assert (out / "asset.ply").is_file()
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["cancelled"] and metrics["iterations"] < 3000
    assert bpy.data.objects[bpy.context.scene.auto3r.gaussians_object]
    assert bpy.context.scene.auto3r.status.startswith("Cancelled")
    # and a new scan can start right away
    small(bpy, tmp_path / "again", views=4, candidates=8, eval_views=0)
    assert bpy.ops.auto3r.start_scan(mode='BLOCKING') == {'FINISHED'}


def test_undo_during_a_scan(addon, tmp_path):
    """Undo re-creates every datablock mid-scan: the capture scene is rebuilt, the scan goes on."""
    bpy = addon
    suzanne(bpy)
    small(bpy, tmp_path / "scan", iterations=120)
    bpy.ops.ed.undo_push(message="init")
    bpy.ops.ed.undo_push(message="before")
    bpy.ops.auto3r.place_candidates()
    from auto3r.auto3r_addon import jobs
    bpy.ops.auto3r.start_scan(mode='BACKGROUND')
    job = jobs.current()
    pump_until(job, lambda: len(job.captured) >= 2)
    stage = job._capture_stage
    bpy.ops.ed.undo()  # back to before Place Candidates: the candidates and capture scene go
    assert "Auto3R Candidates" not in bpy.data.collections
    assert job._capture_stage is not stage and "Auto3R Capture" in bpy.data.scenes  # rebuilt
    pump_until(job, lambda: not job.running)
    assert job.state == "DONE", job.message
    assert len(job.captured) == 6 and "Auto3R Capture" not in bpy.data.scenes
    assert bpy.data.objects[bpy.context.scene.auto3r.gaussians_object]


def test_cancel_while_worker_waits_for_a_capture(addon, tmp_path):
    bpy = addon
    suzanne(bpy)
    small(bpy, tmp_path / "scan")
    from auto3r.auto3r_addon import jobs
    bpy.ops.auto3r.start_scan(mode='BACKGROUND')
    job = jobs.current()
    pump_until(job, lambda: job.requests.qsize() >= 1)  # nobody serves it: the worker waits
    t0 = time.perf_counter()
    assert job.cancel(wait=2.0)
    assert time.perf_counter() - t0 < 2.0
    assert job.state == "CANCELLED" and "Auto3R Capture" not in bpy.data.scenes


# --- the worker never touches bpy -----------------------------------------------------------------

class BpyGuard:
    """Stands in for the ``bpy`` module in every auto3r module: raises (and records) on any
    access from a thread other than the main one."""

    def __init__(self, real):
        object.__setattr__(self, "_real", real)
        object.__setattr__(self, "violations", [])

    def __getattr__(self, name):
        if threading.current_thread() is not threading.main_thread():
            self.violations.append((name, "".join(traceback.format_stack(limit=6))))
            raise RuntimeError(f"bpy.{name} used from worker thread {threading.current_thread().name}")
        return getattr(object.__getattribute__(self, "_real"), name)


def _guard(bpy, monkeypatch):
    """Guard the bpy name in every loaded auto3r module, plus a profiler catching any C call on a
    bpy struct (a datablock reference smuggled into the worker) from a non-main thread."""
    guard = BpyGuard(bpy)
    for name, mod in list(sys.modules.items()):
        if name.startswith("auto3r") and getattr(mod, "bpy", None) is bpy:
            monkeypatch.setattr(mod, "bpy", guard)
    struct_types = (bpy.types.bpy_struct, bpy.types.bpy_prop_collection)

    def profiler(frame, event, arg):
        if event == "c_call" and threading.current_thread() is not threading.main_thread():
            owner = getattr(arg, "__self__", None)
            if isinstance(owner, struct_types) or getattr(owner, "__name__", "").startswith("bpy"):
                guard.violations.append((f"c_call {arg!r}", "".join(traceback.format_stack(frame, limit=6))))
        elif event == "call" and threading.current_thread() is not threading.main_thread():
            mod = frame.f_globals.get("__name__", "")
            if mod == "bpy" or mod.startswith(("bpy.", "bpy_", "_bpy")):
                guard.violations.append((f"call {mod}", "".join(traceback.format_stack(frame, limit=6))))

    threading.setprofile(profiler)
    return guard


def _run_guarded_scan(bpy, tmp_path, monkeypatch, tamper=None):
    from auto3r.auto3r_addon import jobs
    suzanne(bpy)
    from auto3r.auto3r_addon.settings import config_from_settings
    s = small(bpy, tmp_path / "scan", iterations=40, views=5, candidates=6, eval_views=1)
    config, out = config_from_settings(s)
    job = jobs.ScanJob(bpy.context.scene, bpy.data.objects["Suzanne"], config, out, s.live_every)
    if tamper is not None:
        tamper(job)
    guard = _guard(bpy, monkeypatch)
    try:
        job.start("background")
        pump_until(job, lambda: not job.running)
        job.thread.join(5)
    finally:
        threading.setprofile(None)
    return job, guard


def test_worker_never_touches_bpy(addon, tmp_path, monkeypatch):
    job, guard = _run_guarded_scan(addon, tmp_path, monkeypatch)
    assert guard.violations == [], guard.violations[0][1]
    assert job.state == "DONE", job.message
    assert len(job.captured) == 5 and job.live_updates >= 1


def test_bpy_guard_catches_a_worker_that_touches_bpy(addon, tmp_path, monkeypatch):
    """The guard is real: a worker whose progress callback reads bpy.data is caught."""
    bpy = addon
    from auto3r.auto3r_addon import jobs

    def tamper(job):
        post = job._post

        def bad_post(kind, payload=None):
            if kind == "progress":
                jobs.bpy.data.objects.get("Suzanne")  # jobs.bpy is the guard once installed
            post(kind, payload)
        job._post = bad_post

    job, guard = _run_guarded_scan(bpy, tmp_path, monkeypatch, tamper)
    assert guard.violations and guard.violations[0][0] == "data"
    assert job.state == "ERROR" and "worker thread" in job.message


def test_bpy_guard_catches_a_datablock_used_in_the_worker(addon, tmp_path, monkeypatch):
    """...and so is a datablock reference smuggled into the worker (caught by the profiler)."""
    bpy = addon

    def tamper(job):
        obj = bpy.data.objects[job.target_name]
        post = job._post

        def bad_post(kind, payload=None):
            if kind == "progress":
                obj.keys()
            post(kind, payload)
        job._post = bad_post

    job, guard = _run_guarded_scan(bpy, tmp_path, monkeypatch, tamper)
    assert any(v[0].startswith("c_call") for v in guard.violations), guard.violations


# --- bad input ----------------------------------------------------------------------------------

def test_no_active_object_and_non_mesh(addon, tmp_path):
    bpy = addon
    small(bpy, tmp_path)
    with pytest.raises(RuntimeError, match="No target"):
        bpy.ops.auto3r.start_scan(mode='BLOCKING')
    with pytest.raises(RuntimeError, match="No target"):
        bpy.ops.auto3r.place_candidates()
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    bpy.context.scene.collection.objects.link(cam)
    bpy.context.view_layer.objects.active = cam
    with pytest.raises(RuntimeError, match="not a mesh"):
        bpy.ops.auto3r.start_scan(mode='BLOCKING')
    empty = bpy.data.objects.new("Empty", None)
    bpy.context.scene.collection.objects.link(empty)
    bpy.context.view_layer.objects.active = empty
    with pytest.raises(RuntimeError, match="not a mesh"):
        bpy.ops.auto3r.place_candidates()
    assert [o.name for o in bpy.data.objects] == ["Cam", "Empty"]


def test_empty_mesh_and_point_cloud_mesh(addon, tmp_path):
    bpy = addon
    small(bpy, tmp_path)
    mesh = bpy.data.meshes.new("Nothing")
    obj = bpy.data.objects.new("Nothing", mesh)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    with pytest.raises(RuntimeError, match="no vertices"):
        bpy.ops.auto3r.start_scan(mode='BLOCKING')
    with pytest.raises(RuntimeError, match="no vertices"):
        bpy.ops.auto3r.place_candidates()
    mesh.vertices.add(3)
    mesh.vertices.foreach_set("co", [0, 0, 0, 1, 0, 0, 0, 1, 0])
    mesh.update()  # Blender 4.2 evaluates the old (empty) mesh until told
    with pytest.raises(RuntimeError, match="no faces"):
        bpy.ops.auto3r.start_scan(mode='BLOCKING')
    assert "Auto3R Candidates" not in bpy.data.collections and "Auto3R Capture" not in bpy.data.scenes


def test_unwritable_output_folder(addon, tmp_path):
    bpy = addon
    suzanne(bpy)
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    small(bpy, blocker / "out")
    with pytest.raises(RuntimeError, match="Output Folder"):
        bpy.ops.auto3r.start_scan(mode='BLOCKING')
    ro = tmp_path / "ro"
    ro.mkdir()
    os.chmod(ro, 0o500)
    try:
        if os.access(ro, os.W_OK):
            pytest.skip("running as root: permissions are not enforced")
        small(bpy, ro)
        with pytest.raises(RuntimeError, match="not writable"):
            bpy.ops.auto3r.start_scan(mode='BLOCKING')
    finally:
        os.chmod(ro, 0o700)
    assert "Auto3R Capture" not in bpy.data.scenes
    from auto3r.auto3r_addon import jobs
    assert jobs.current() is None


def test_too_few_iterations_for_the_budget(addon, tmp_path):
    bpy = addon
    suzanne(bpy)
    small(bpy, tmp_path, iterations=2, views=6)
    with pytest.raises(RuntimeError, match="too few"):
        bpy.ops.auto3r.start_scan(mode='BLOCKING')
    from auto3r.auto3r_addon.settings import config_from_settings
    config, _ = config_from_settings(small(bpy, tmp_path, views=20, candidates=8))
    assert config.validate().pool_size == 28     # fixed mode's 20 views are in the pool: enough for the budget


def test_second_start_while_running(addon, tmp_path):
    bpy = addon
    suzanne(bpy)
    small(bpy, tmp_path / "scan", iterations=3000)
    from auto3r.auto3r_addon import jobs
    bpy.ops.auto3r.start_scan(mode='BACKGROUND')
    job = jobs.current()
    with pytest.raises(RuntimeError, match="already running"):
        bpy.ops.auto3r.start_scan(mode='BLOCKING')
    with pytest.raises(jobs.ScanError, match="already running"):
        from auto3r.auto3r_addon.settings import config_from_settings
        jobs.start_scan(bpy.context.scene, bpy.data.objects["Suzanne"],
                        *config_from_settings(bpy.context.scene.auto3r)[:2])
    with pytest.raises(RuntimeError, match="running"):
        bpy.ops.auto3r.place_candidates()
    with pytest.raises(RuntimeError, match="running"):
        bpy.ops.auto3r.clear()
    assert jobs.current() is job and job.running  # the first scan is untouched
    job.cancel()
    with pytest.raises(RuntimeError, match="No scan is running"):
        bpy.ops.auto3r.cancel_scan()


def test_target_deleted_during_scan(addon, tmp_path):
    bpy = addon
    obj = suzanne(bpy)
    out = tmp_path / "scan"
    small(bpy, out, iterations=3000)
    from auto3r.auto3r_addon import jobs
    bpy.ops.auto3r.start_scan(mode='BACKGROUND')
    job = jobs.current()
    pump_until(job, lambda: job.progress.get("iteration", 0) >= 10)  # 4 initial views; next at 40
    bpy.data.objects.remove(obj)  # the artist deletes it
    pump_until(job, lambda: not job.running)
    assert job.state == "ERROR" and "deleted during the scan" in job.message
    assert bpy.context.scene.auto3r.status.startswith("Error: the target object 'Suzanne' was deleted")
    assert (out / "asset.ply").is_file()  # no lost work: the partial asset is written
    assert bpy.data.objects[bpy.context.scene.auto3r.gaussians_object]
    assert "Auto3R Capture" not in bpy.data.scenes and jobs.current() is None


def test_target_unlinked_from_scene_during_scan(addon, tmp_path):
    """Delete in the viewport only unlinks; the capture scene must not keep scanning it."""
    bpy = addon
    obj = suzanne(bpy)
    small(bpy, tmp_path / "scan", iterations=120)
    from auto3r.auto3r_addon import jobs
    bpy.ops.auto3r.start_scan(mode='BACKGROUND')
    job = jobs.current()
    pump_until(job, lambda: len(job.captured) >= 1)
    bpy.context.scene.collection.objects.unlink(obj)
    pump_until(job, lambda: not job.running)
    assert job.state == "ERROR" and "deleted" in job.message


def test_target_renamed_during_scan(addon, tmp_path):
    bpy = addon
    obj = suzanne(bpy)
    small(bpy, tmp_path / "scan", iterations=120)
    from auto3r.auto3r_addon import jobs
    bpy.ops.auto3r.start_scan(mode='BACKGROUND')
    job = jobs.current()
    pump_until(job, lambda: len(job.captured) >= 2)
    obj.name = "Monkey"
    pump_until(job, lambda: not job.running)
    assert job.state == "DONE", job.message
    assert len(job.captured) == 6 and job.target_name == "Monkey"


def test_import_foreign_ply_reports(addon, tmp_path):
    """A mesh PLY (not 3DGS) and a truncated 3DGS PLY: clear errors, nothing created."""
    bpy = addon
    mesh_ply = tmp_path / "mesh.ply"
    mesh_ply.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                         b"property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n"
                         b"element face 1\nproperty list uchar int vertex_indices\nend_header\n"
                         b"0 0 0 255 0 0\n1 0 0 0 255 0\n0 1 0 0 0 255\n3 0 1 2\n")
    from auto3r.core.assets.formats import write_ply
    from test_registration import make_asset
    good = write_ply(tmp_path / "good.ply", make_asset(20, degree=1))
    truncated = tmp_path / "truncated.ply"
    truncated.write_bytes(good.read_bytes()[:-100])
    n = len(bpy.data.objects), len(bpy.data.meshes)
    for path in (mesh_ply, truncated):
        with pytest.raises(RuntimeError) as e:
            bpy.ops.auto3r.import_gaussians(filepath=str(path))
        assert path.name in str(e.value)
    assert (len(bpy.data.objects), len(bpy.data.meshes)) == n


def test_export_without_gaussians_reports(addon, tmp_path):
    bpy = addon
    with pytest.raises(RuntimeError, match="No Gaussian object"):
        bpy.ops.auto3r.export_gaussians(filepath=str(tmp_path / "x.ply"))
    with pytest.raises(RuntimeError, match="No captured views"):
        bpy.ops.auto3r.export_captures(directory=str(tmp_path))


def test_export_imported_gaussians_to_unwritable_path(addon, tmp_path):
    bpy = addon
    from auto3r.core.assets.formats import read_ply, write_ply
    from test_registration import make_asset
    a = make_asset(15, degree=2)
    bpy.ops.auto3r.import_gaussians(filepath=str(write_ply(tmp_path / "in.ply", a)))
    assert bpy.ops.auto3r.export_gaussians(filepath=str(tmp_path / "out")) == {'FINISHED'}  # .ply added
    b = read_ply(tmp_path / "out.ply")
    np.testing.assert_array_equal(b.means, a.means)
    np.testing.assert_allclose(b.sh_rest, a.sh_rest, atol=1e-6)   # turned to the file's axes and back
    (tmp_path / "blocker").write_text("x")
    with pytest.raises(RuntimeError, match="could not export"):
        bpy.ops.auto3r.export_gaussians(filepath=str(tmp_path / "blocker" / "x.ply"))


def test_export_writes_the_gaussians_where_the_object_is(addon, tmp_path):
    bpy = addon
    from mathutils import Euler, Matrix
    from auto3r.core.assets.formats import read_ply, write_ply
    from auto3r.core.assets.transform import transform_asset
    from test_registration import make_asset
    a = make_asset(40, degree=3)
    bpy.ops.auto3r.import_gaussians(filepath=str(write_ply(tmp_path / "in.ply", a)))
    obj = bpy.context.view_layer.objects.active
    parent = bpy.data.objects.new("parent", None)
    bpy.context.scene.collection.objects.link(parent)
    parent.location = (0.0, 0.0, 1.0)
    obj.parent = parent
    obj.location, obj.rotation_euler, obj.scale = (10.0, 0.0, 0.0), Euler((0.0, 0.0, 1.5707963)), (2.0, 2.0, 2.0)
    bpy.context.view_layer.update()
    assert bpy.ops.auto3r.export_gaussians(filepath=str(tmp_path / "moved.ply")) == {'FINISHED'}
    b = read_ply(tmp_path / "moved.ply")
    want = transform_asset(a, np.array(obj.matrix_world))
    np.testing.assert_allclose(b.means, want.means, atol=1e-4)
    np.testing.assert_allclose(b.means[:, 2], 2.0 * a.means[:, 2] + 1.0, atol=1e-4)   # scaled, on its parent
    np.testing.assert_allclose(b.scales_log, a.scales_log + np.log(2.0), atol=1e-5)
    np.testing.assert_allclose(b.sh_rest, want.sh_rest, atol=1e-5)
    assert not np.allclose(b.sh_rest, a.sh_rest, atol=1e-3)                            # the SH turned too
    # a stretched object cannot be exported exactly: refused in one line, nothing written
    obj.scale = (1.0, 3.0, 1.0)
    bpy.context.view_layer.update()
    with pytest.raises(RuntimeError, match="scale is not uniform.*apply the scale"):
        bpy.ops.auto3r.export_gaussians(filepath=str(tmp_path / "stretched.ply"))
    assert not (tmp_path / "stretched.ply").exists()
    obj.parent, obj.matrix_world = None, Matrix.Identity(4)
    bpy.context.view_layer.update()
    assert bpy.ops.auto3r.export_gaussians(filepath=str(tmp_path / "back.ply")) == {'FINISHED'}
    np.testing.assert_array_equal(read_ply(tmp_path / "back.ply").means, a.means)   # in place: bit for bit


def test_the_method_menu_offers_the_five_shipped_policies(addon, tmp_path):
    bpy = addon
    from auto3r.auto3r_addon.settings import config_from_settings
    from auto3r.core.scan.policies import get_policy
    from auto3r.core.scan.policies.registry import SHIPPED
    s = bpy.context.scene.auto3r
    items = s.bl_rna.properties["method"].enum_items
    assert s.method == "AUTO3R"                               # the default is the CLI's and the API's
    policies = {}
    for item in items:
        s.method = item.identifier
        config, _ = config_from_settings(s)
        policies[item.identifier] = config.policy
        assert type(get_policy(config.policy)).name == config.policy   # a real policy, no fallback
    assert sorted(policies.values()) == sorted(SHIPPED)
    assert [i.name for i in items] == ["Auto3R", "Auto3R (paper)", "Coverage", "FisherRF", "Random"]
    assert items["AUTO3R"].value == 0 and items["COVERAGE"].value == 3   # stable numbers: .blend files keep them
    s.method = "AUTO3R"
