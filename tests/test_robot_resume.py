"""A robot-layout scan stopped part way and resumed plans the same trajectory as one run
through, in one-view-per-move and path mode (no bpy).

The capture source renders a trained Gaussian asset (tests/data/suzanne_demo_asset.spz, scaled
to 12 cm) with the core rasterizer at each requested camera: a real renderer at any pose, so
path mode's frames along the moves are real views too.
"""
from __future__ import annotations

import copy
from dataclasses import replace
import math

import numpy as np
import pytest
import torch

from auto3r.core.assets.captures import View
from auto3r.core.assets.formats import read_gaussians
from auto3r.core.cameras import Camera
from auto3r.core.render import render
from auto3r.core.robot.piper import d435_intrinsics
from auto3r.core.scan import ObjectGeometry, ScanConfig, ScanSetup, run_scan
from auto3r.core.scan.checkpoint import ScanStore
from auto3r.core.training.gaussians import Gaussians

from conftest import DATA

RADIUS = 0.06


@pytest.fixture(scope="module", autouse=True)
def _one_torch_thread(one_torch_thread):
    yield


@pytest.fixture(scope="module")
def source():
    a = read_gaussians(DATA / "suzanne_demo_asset.spz")
    c = 0.5 * (a.means.min(0) + a.means.max(0))
    s = RADIUS / float(np.linalg.norm(a.means - c, axis=1).max())
    a = replace(a, means=(a.means - c) * s + [0.0, 0.0, RADIUS], scales_log=a.scales_log + math.log(s))
    g = Gaussians.from_asset(a)
    lo, hi = a.means.min(0), a.means.max(0)
    return g, ObjectGeometry(0.5 * (lo + hi), RADIUS, lo, hi)


def _capture(g, setup):
    def capture(pool, i):
        cam = setup.world_camera(pool, i)
        with torch.no_grad():
            r = render(g.means, g.quats, g.scales, g.opacities, cam, sh=g.sh, sh_degree=3, background=(0, 0, 0))
        alpha = r.alpha.clamp(0, 1).numpy()
        a = np.maximum(alpha, 1e-6)[..., None]
        rgb = np.clip(r.color.numpy() / a, 0, 1)
        depth = np.where(alpha > 0.5, r.depth.numpy() / a[..., 0], 0.0)
        return View(cam, rgb, alpha, depth)
    return capture


def _setup(config, geometry):
    w, h, f, cx, cy = d435_intrinsics(config.resolved().resolution)
    return ScanSetup.around(config, geometry, lambda c2w: Camera(w, h, f, f, cx, cy, c2w))


CONFIG = dict(layout="robot", resolution=32, iterations=160, warmup=20, views=6, initial_views=3, candidates=12,
              eval_views=2, init_points=500, policy="coverage", travel=1.0, checkpoint_every=20)


@pytest.fixture(scope="module")
def robot_setup(source):
    return _setup(ScanConfig(**CONFIG), source[1])   # the layout's IK takes seconds: once


@pytest.mark.parametrize("path_frames", [0, 2])
def test_a_stopped_robot_scan_resumes_to_the_same_trajectory(tmp_path, source, robot_setup, path_frames):
    g, geometry = source
    config = ScanConfig(**CONFIG, path_frames=path_frames)
    setup = copy.deepcopy(robot_setup)
    whole = run_scan(config, setup, _capture(g, setup))
    assert whole.trajectory is not None and whole.metrics["moves"] == 6

    selections = []
    store = ScanStore(tmp_path)
    setup2 = copy.deepcopy(robot_setup)
    part = run_scan(config, setup2, _capture(g, setup2), progress=lambda i: selections.append(i)
                    if i["stage"] == "select" else None, should_stop=lambda: len(selections) >= 2, store=store)
    assert part.cancelled and len(part.trajectory.moves) < 6
    setup3 = ScanSetup.from_state(store.load()["setup"])
    done = run_scan(config, setup3, _capture(g, setup3), store=store, resume=store.load())
    a, b = whole.trajectory, done.trajectory
    assert done.captured == whole.captured and done.view_names == whole.view_names
    assert a.joints.shape == b.joints.shape and np.array_equal(a.joints, b.joints)
    assert [c.name for c in a.captures] == [c.name for c in b.captures]
    assert done.metrics["robot_seconds"] == pytest.approx(whole.metrics["robot_seconds"], abs=1e-9)
    if path_frames:
        assert any(n.startswith("path_") for n in done.view_names)


def test_the_planned_tour_is_the_fastest_order_found(robot_setup):
    """Fixed mode on the robot visits its views in a planned tour: no 2-opt reversal or swap of
    two views shortens it, it is no slower than the index order, and it visits every view once."""
    from auto3r.core.scan.robot_scan import RobotScan
    rs = RobotScan(ScanConfig(**CONFIG), robot_setup)
    views = list(range(len(robot_setup.candidates)))
    order = rs.tour(views)
    assert sorted(order) == views

    def seconds(o):
        path = [rs.robot.home] + [rs.robot.joints[i] for i in o]
        return sum(rs.planner.move_time(a, b) for a, b in zip(path[:-1], path[1:]))
    best = seconds(order)
    assert best <= seconds(views) + 1e-9
    for i in range(len(order)):
        for j in range(i + 1, len(order)):
            assert seconds(order[:i] + order[i:j + 1][::-1] + order[j + 1:]) >= best - 1e-9


def test_a_fixed_robot_scan_takes_the_tour(source, robot_setup):
    g, _ = source
    config = ScanConfig(**{**CONFIG, "mode": "fixed", "policy": "auto3r", "travel": 0.0})
    setup = copy.deepcopy(robot_setup)
    from auto3r.core.scan.robot_scan import RobotScan
    want = RobotScan(config, setup).tour(list(range(len(setup.candidates))))
    res = run_scan(config, setup, _capture(g, setup))
    assert res.captured == want and res.metrics["moves"] == len(want)
