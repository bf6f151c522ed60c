"""core.cameras: conventions, projections and serialisation (pure numpy; one bpy test)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from auto3r.core.cameras import Camera, distance_to_fit, focal_from_lens, look_at, opencv_from_opengl, opengl_from_opencv


def _random_pose(rng) -> np.ndarray:
    eye = rng.normal(size=3) * 3
    target = rng.normal(size=3) * 0.3
    return look_at(eye, target)


def _camera(rng, width=64, height=48, fov=50.0) -> Camera:
    return Camera.from_fov(_random_pose(rng), width, height, fov)


# --- look_at --------------------------------------------------------------------------------

def test_look_at_axes_are_opencv():
    eye, target = np.array([3.0, -4.0, 2.0]), np.array([0.5, 0.2, -0.3])
    c2w = look_at(eye, target)
    R = c2w[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    fwd = (target - eye) / np.linalg.norm(target - eye)
    np.testing.assert_allclose(c2w[:3, 2], fwd, atol=1e-12)       # z forward
    np.testing.assert_allclose(c2w[:3, 3], eye)
    assert c2w[:3, 0][2] == pytest.approx(0.0, abs=1e-12)           # x right stays horizontal
    assert c2w[:3, 1][2] < 0                                       # y points down (world z up)
    cam = Camera.from_fov(c2w, 32, 32, 60)
    uv, z = cam.project(target[None])
    np.testing.assert_allclose(uv[0], [16, 16], atol=1e-9)
    assert z[0] == pytest.approx(np.linalg.norm(target - eye))
    # a point above the target appears higher in the image (smaller v)
    uv_up, _ = cam.project((target + [0, 0, 0.1])[None])
    assert uv_up[0, 1] < 16


def test_look_at_straight_down_and_degenerate():
    c2w = look_at([0, 0, 5.0], [0, 0, 0])
    R = c2w[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    np.testing.assert_allclose(c2w[:3, 2], [0, 0, -1], atol=1e-12)
    with pytest.raises(ValueError):
        look_at([1, 2, 3], [1, 2, 3])


# --- OpenGL <-> OpenCV ----------------------------------------------------------------------

def test_opengl_opencv_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(5):
        cv = _random_pose(rng)
        gl = opengl_from_opencv(cv)
        np.testing.assert_allclose(opencv_from_opengl(gl), cv, atol=1e-12)
        np.testing.assert_allclose(gl[:3, 3], cv[:3, 3])
        # Blender cameras look down their local -z and have y up
        np.testing.assert_allclose(-gl[:3, 2], cv[:3, 2], atol=1e-12)
        np.testing.assert_allclose(gl[:3, 1], -cv[:3, 1], atol=1e-12)
        cam = Camera(10, 10, 8, 8, 5, 5, cv)
        np.testing.assert_allclose(cam.blender_matrix_world(), gl)


# --- projections ----------------------------------------------------------------------------

def test_pixel_rays_backproject_project_consistency():
    rng = np.random.default_rng(1)
    cam = Camera(40, 30, 35.0, 35.0, 19.0, 16.5, _random_pose(rng))
    depth = rng.uniform(1.0, 5.0, size=(30, 40))
    rays = cam.pixel_rays()
    assert rays.shape == (30, 40, 3)
    np.testing.assert_allclose(rays[..., 2], 1.0)
    pts = cam.backproject(depth)
    assert pts.shape == (30 * 40, 3)
    uv, z = cam.project(pts)
    vv, uu = np.mgrid[0:30, 0:40]
    np.testing.assert_allclose(uv[:, 0], (uu + 0.5).ravel(), atol=1e-9)
    np.testing.assert_allclose(uv[:, 1], (vv + 0.5).ravel(), atol=1e-9)
    np.testing.assert_allclose(z, depth.ravel(), rtol=1e-12)
    # masks and default mask (background depth 0 / 1e10 / inf excluded)
    depth[0, 0], depth[1, 1], depth[2, 2] = 0.0, 1e10, np.inf
    assert len(cam.backproject(depth)) == 30 * 40 - 3
    mask = np.zeros((30, 40), bool)
    mask[5, 7] = True
    np.testing.assert_allclose(cam.backproject(depth, mask)[0], pts[5 * 40 + 7])
    with pytest.raises(ValueError):
        cam.backproject(np.ones((40, 30)))


def test_fov_scaled_and_distance_to_fit():
    c2w = look_at([0, -3, 0], [0, 0, 0])
    cam = Camera.from_fov(c2w, 100, 50, 90.0)
    assert cam.fx == pytest.approx(50.0)
    assert math.degrees(cam.fov_x) == pytest.approx(90.0)
    half = cam.scaled(50, 25)
    assert (half.fx, half.cx, half.cy) == pytest.approx((25.0, 25.0, 12.5))
    pt = np.array([[0.3, 0.2, -0.1]])
    np.testing.assert_allclose(half.project(pt)[0], cam.project(pt)[0] / 2, atol=1e-9)
    d = distance_to_fit(1.0, math.radians(60), margin=1.0)
    assert d == pytest.approx(2.0)
    with pytest.raises(ValueError):
        distance_to_fit(0.0, 1.0)


def test_camera_validation():
    with pytest.raises(ValueError):
        Camera(0, 10, 1, 1, 0, 0)
    bad = np.eye(4)
    bad[0, 3] = np.nan
    with pytest.raises(ValueError):
        Camera(10, 10, 1, 1, 5, 5, bad)


def test_dict_round_trip_through_json():
    rng = np.random.default_rng(3)
    cam = Camera(33, 21, 30.5, 30.5, 16.0, 11.0, _random_pose(rng), near=0.05, far=50.0)
    back = Camera.from_dict(json.loads(json.dumps(cam.to_dict())))
    assert (back.width, back.height) == (33, 21)
    assert (back.fx, back.fy, back.cx, back.cy, back.near, back.far) == pytest.approx(
        (cam.fx, cam.fy, cam.cx, cam.cy, cam.near, cam.far))
    np.testing.assert_allclose(back.c2w, cam.c2w)
    d = cam.to_dict()
    del d["near"], d["far"]
    assert Camera.from_dict(d).near == 0.01


def test_focal_from_lens_sensor_fit():
    assert focal_from_lens(50, 36, 24, "AUTO", 200, 100) == pytest.approx((50 / 36 * 200,) * 2)
    assert focal_from_lens(50, 36, 24, "AUTO", 100, 200) == pytest.approx((50 / 36 * 200,) * 2)
    assert focal_from_lens(50, 36, 24, "HORIZONTAL", 100, 200) == pytest.approx((50 / 36 * 100,) * 2)
    assert focal_from_lens(50, 36, 24, "VERTICAL", 100, 200) == pytest.approx((50 / 24 * 200,) * 2)
    with pytest.raises(ValueError):
        focal_from_lens(50, 36, 24, "DIAGONAL", 10, 10)


# --- against Blender's own projection ------------------------------------------------------

@pytest.mark.blender
def test_from_blender_matches_world_to_camera_view(blender):
    bpy = blender
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Matrix, Vector

    rng = np.random.default_rng(4)
    scene = bpy.context.scene
    data = bpy.data.cameras.new("cam")
    obj = bpy.data.objects.new("cam", data)
    scene.collection.objects.link(obj)
    scene.camera = obj
    cases = [(160, 90, 0.0, 0.0), (90, 160, 0.0, 0.0), (128, 128, 0.0, 0.0), (120, 80, 0.1, -0.05),
             (70, 100, -0.08, 0.12)]
    for width, height, shift_x, shift_y in cases:
        scene.render.resolution_x, scene.render.resolution_y = width, height
        scene.render.resolution_percentage = 100
        data.sensor_fit = "AUTO"
        data.lens = float(rng.uniform(25, 80))
        data.sensor_width = float(rng.uniform(24, 40))
        data.shift_x, data.shift_y = shift_x, shift_y
        target = rng.normal(size=3) * 0.2
        c2w_gl = opengl_from_opencv(look_at(rng.normal(size=3) * 4, target))
        obj.matrix_world = Matrix(c2w_gl.tolist())
        bpy.context.view_layer.update()
        cam = Camera.from_blender(np.array(obj.matrix_world), data.lens, data.sensor_width, width,
                                  height, data.sensor_height, data.sensor_fit, data.shift_x,
                                  data.shift_y)
        pts = target + rng.normal(size=(50, 3)) * 0.8
        uv, z = cam.project(pts)
        ref = np.array([tuple(world_to_camera_view(scene, obj, Vector(p.tolist()))) for p in pts])
        ref_uv = np.stack([ref[:, 0] * width, (1.0 - ref[:, 1]) * height], 1)
        front = z > 0.1
        assert front.sum() > 25
        np.testing.assert_allclose(uv[front], ref_uv[front], atol=1e-3,
                                   err_msg=f"{width}x{height} shift=({shift_x}, {shift_y})")
        np.testing.assert_allclose(z, ref[:, 2], rtol=1e-5, atol=1e-5)
