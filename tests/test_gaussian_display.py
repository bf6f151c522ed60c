"""Gaussian objects that look like the asset: native splats on Blender 5.3+, the fallback before.

What Blender 5.3's ``wm.ply_import`` makes of our INRIA PLY in Blender's axes (checked with bpy 5.3.1):
a POINTCLOUD object, ``data.type == 'GAUSSIAN_SPLAT'``, no material or modifier, POINT attributes
``position`` (FLOAT_VECTOR), ``radiance:base`` (FLOAT4: f_dc_0..2, sigmoid(opacity)), ``scale``
(FLOAT_VECTOR, exp), ``rotation`` (QUATERNION, normalised, sign kept), ``radiance:sh_0..K-1``
(FLOAT_VECTOR, K = 0 / 3 / 8 / 15 for SH degree 0..3). 5.3.1's ``wm.ply_export`` writes such a
point cloud as a header with ``element vertex 0`` and only ``x y z`` (see the xfail below).

The render test compares a Cycles render (128 px, Standard view transform, transparent film over
white) of the add-on's Gaussian object with the core rasterizer's render of the same asset. The
asset is real scan data: the surface points of four of the committed Suzanne captures
(tests/data/replay_suzanne), one flat, camera-facing Gaussian per pixel with its colour.
The rasterizer applies Mip-Splatting's 2D mip filter (0.1 px^2 added to every projected
covariance, the opacity scaled by sqrt(det cov / det(cov + 0.1 I)), which keeps each Gaussian's
integral), close to what a true 3D Gaussian in Cycles looks like; INRIA's screen-space dilation
(``COV2D_BLUR``, 0.3 px^2, no compensation; ``render(antialias=False)``) made most of the gap.
Measured with the mip filter (bpy 5.3.1 / 5.0.1): native 31.9 dB, fallback 31.1 / 30.9 dB (with the
dilation: native 30.9, fallback 30.2-30.4 on 5.3.1 to 4.2.23). The second render test uses the demo
scan's own asset (``make demo``: 2719 Gaussians, 3000 iterations at 128 px, trained with the dilation
before the anti-aliasing filters, stored as tests/data/suzanne_demo_asset.spz): native 29.7 dB,
fallback 27.2 / 27.1 dB (with the dilation: 25.9, 24.7 / 24.7). bench/antialias.py measures assets
trained with and without the filters.
"""
from __future__ import annotations

import math
import time

import numpy as np
import pytest

from auto3r.core.assets.formats import GaussianAsset, SH_REST_COUNT, read_ply, sh_dc_from_rgb, write_ply
from auto3r.core.mathutil import logit

from conftest import DATA

pytestmark = pytest.mark.blender

REPLAY = DATA / "replay_suzanne"
MIN_PSNR = 25.0


def compat():
    from auto3r.auto3r_addon import compat as c
    return c


def native_only(bpy):
    if not compat().NATIVE_SPLATS:
        pytest.skip(f"native Gaussian splats need Blender 5.3+ (this is {bpy.app.version_string})")


def make_asset(n=40, degree=3, seed=7) -> GaussianAsset:
    rng = np.random.default_rng(seed)
    return GaussianAsset(rng.normal(size=(n, 3)), rng.uniform(-4, -1, size=(n, 3)), rng.normal(size=(n, 4)),
                         rng.normal(size=n), rng.normal(size=(n, 3)), rng.normal(size=(n, SH_REST_COUNT[degree], 3)))


def _quat_of(m: np.ndarray) -> np.ndarray:
    w = math.sqrt(max(0.0, 1 + m[0, 0] + m[1, 1] + m[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1 + m[0, 0] - m[1, 1] - m[2, 2])) / 2, m[2, 1] - m[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1 - m[0, 0] + m[1, 1] - m[2, 2])) / 2, m[0, 2] - m[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1 - m[0, 0] - m[1, 1] + m[2, 2])) / 2, m[1, 0] - m[0, 1])
    return np.array([w, x, y, z])


def scan_asset(views=(0, 5, 11, 17), seed=0) -> GaussianAsset:
    """Surface splats from real captures: per foreground pixel a Gaussian at its depth, 0.6 px wide,
    a quarter as thick along the view ray, with the pixel's colour and a random opacity."""
    from auto3r.core.assets.captures import load_views
    cands = load_views(REPLAY / "candidates")
    rng = np.random.default_rng(seed)
    parts = []
    for i in views:
        v = cands[i]
        cam = v.camera
        mask = (v.alpha > 0.5) & (v.depth > 0)
        px = v.depth[mask] / cam.fx
        n = int(mask.sum())
        sigma = np.stack([px * 0.6, px * 0.6, px * 0.15], 1) * rng.uniform(0.8, 1.25, (n, 3))
        parts.append((cam.backproject(v.depth, mask), np.log(sigma), np.tile(_quat_of(cam.c2w[:3, :3]), (n, 1)),
                      logit(rng.uniform(0.4, 0.95, n)), sh_dc_from_rgb(v.rgb[mask])))
    means, scales_log, quats, opacity_logit, sh_dc = (np.concatenate(x) for x in zip(*parts))
    return GaussianAsset(means, scales_log, quats, opacity_logit, sh_dc, np.zeros((len(means), 15, 3)))


def capture_camera(px=128):
    from auto3r.core.assets.captures import load_views
    return load_views(REPLAY / "test")[0].camera.scaled(px, px)


def rasterize(asset: GaussianAsset, cam) -> np.ndarray:
    import torch
    from auto3r.core.render import Backend, render
    t = lambda x: torch.from_numpy(np.ascontiguousarray(x, np.float32))
    sh = np.concatenate([asset.sh_dc[:, None], asset.sh_rest], 1)
    r = render(t(asset.means), t(asset.quats_normalized), t(asset.scales), t(asset.opacity), cam, sh=t(sh),
               sh_degree=asset.sh_degree, background=(1.0, 1.0, 1.0), backend=Backend.TORCH)
    return r.color.clamp(0, 1).numpy().astype(np.float64)


def cycles_render(bpy, cam, path, samples=32, denoise=False) -> tuple[np.ndarray, float]:
    """Cycles (CPU) at ``cam``: Standard view transform, transparent film composited over white."""
    from mathutils import Matrix
    from PIL import Image
    s = bpy.context.scene
    s.render.engine = 'CYCLES'
    s.cycles.device = 'CPU'
    s.cycles.samples = samples
    s.cycles.use_denoising = denoise
    s.cycles.seed = 0
    s.render.film_transparent = True
    s.view_settings.view_transform = 'Standard'
    s.view_settings.look = 'None'
    s.render.resolution_x, s.render.resolution_y, s.render.resolution_percentage = cam.width, cam.height, 100
    s.render.image_settings.file_format = 'PNG'
    s.render.image_settings.color_mode = 'RGBA'
    data = bpy.data.cameras.new("cam")
    obj = bpy.data.objects.new("cam", data)
    s.collection.objects.link(obj)
    data.sensor_fit, data.sensor_width = 'AUTO', 36.0
    data.lens = cam.fx * 36.0 / max(cam.width, cam.height)
    data.clip_start, data.clip_end = 0.01, 100.0
    obj.matrix_world = Matrix(cam.blender_matrix_world().tolist())
    s.camera = obj
    s.render.filepath = str(path)
    t = time.perf_counter()
    bpy.ops.render.render(write_still=True)
    seconds = time.perf_counter() - t
    im = np.asarray(Image.open(path))
    im = im.astype(np.float64) / np.iinfo(im.dtype).max
    return im[..., :3] * im[..., 3:] + (1 - im[..., 3:]), seconds


def psnr(a, b) -> float:
    return float(10 * np.log10(1.0 / np.mean((a - b) ** 2)))


def attributes(data) -> dict:
    return {a.name: (a.data_type, a.domain) for a in data.attributes if not a.name.startswith(".")}


def values(data, name) -> np.ndarray:
    at = data.attributes[name]
    width, key = {"FLOAT": (1, "value"), "FLOAT_VECTOR": (3, "vector"), "FLOAT4": (4, "vector"),
                  "QUATERNION": (4, "value")}[at.data_type]
    out = np.empty(len(at.data) * width, np.float32)
    at.data.foreach_get(key, out)
    return out.reshape(-1, width) if width > 1 else out


def assert_same_asset(b: GaussianAsset, a: GaussianAsset):
    assert b.sh_degree == a.sh_degree and len(b) == len(a)
    np.testing.assert_array_equal(b.means, a.means)
    np.testing.assert_array_equal(b.sh_dc, a.sh_dc)
    np.testing.assert_array_equal(b.sh_rest, a.sh_rest)
    np.testing.assert_allclose(b.opacity, a.opacity, rtol=1e-5)
    np.testing.assert_allclose(b.scales_log, a.scales_log, atol=1e-5)
    np.testing.assert_allclose(b.quats_normalized, a.quats_normalized, atol=1e-6)


def import_with_blender(bpy, path):
    assert bpy.ops.wm.ply_import(filepath=str(path)) == {"FINISHED"}
    objects = list(bpy.context.selected_objects)
    assert len(objects) == 1
    return objects[0]


# --- 5.3+: native point clouds ----------------------------------------------------------------

@pytest.mark.parametrize("degree", [0, 1, 3])
def test_blender_importer_reads_our_ply(blender, tmp_path, degree):
    """5.3's own importer keeps every Gaussian value of our asset.ply, and our reader reads its object."""
    from auto3r.auto3r_addon.gaussians_bpy import gaussian_asset_from_object, is_gaussian_object
    bpy = blender
    native_only(bpy)
    a = make_asset(degree=degree)
    obj = import_with_blender(bpy, write_ply(tmp_path / "asset.ply", a, axes="blender"))  # Z up: read as it is
    pc = obj.data
    assert obj.type == 'POINTCLOUD' and pc.type == 'GAUSSIAN_SPLAT' and len(pc.points) == len(a)
    k = SH_REST_COUNT[degree]
    want = {"position": ("FLOAT_VECTOR", "POINT"), "radiance:base": ("FLOAT4", "POINT"),
            "scale": ("FLOAT_VECTOR", "POINT"), "rotation": ("QUATERNION", "POINT"),
            **{f"radiance:sh_{j}": ("FLOAT_VECTOR", "POINT") for j in range(k)}}
    assert attributes(pc) == want
    np.testing.assert_array_equal(values(pc, "position"), a.means)
    base = values(pc, "radiance:base")
    np.testing.assert_array_equal(base[:, :3], a.sh_dc)
    np.testing.assert_allclose(base[:, 3], a.opacity, rtol=1e-6)
    np.testing.assert_allclose(values(pc, "scale"), a.scales, rtol=1e-6)
    np.testing.assert_allclose(values(pc, "rotation"), a.quats_normalized, atol=1e-6)
    for j in range(k):
        np.testing.assert_array_equal(values(pc, f"radiance:sh_{j}"), a.sh_rest[:, j])
    assert is_gaussian_object(obj)
    assert_same_asset(gaussian_asset_from_object(obj), a)


def test_native_object_is_what_blender_imports(blender, tmp_path):
    """On 5.3 the add-on's Gaussian object is the importer's kind, attribute for attribute, and
    both export the same file."""
    from auto3r.auto3r_addon.gaussians_bpy import create_gaussian_object, gaussian_asset_from_object
    bpy = blender
    native_only(bpy)
    a = make_asset(degree=2)
    ours = create_gaussian_object(a, "ours")
    theirs = import_with_blender(bpy, write_ply(tmp_path / "asset.ply", a, axes="blender"))
    assert ours.type == 'POINTCLOUD' and ours.data.type == 'GAUSSIAN_SPLAT'
    assert len(ours.modifiers) == 0 and len(ours.data.materials) == len(theirs.data.materials) == 0
    assert attributes(ours.data) == attributes(theirs.data)
    for name in attributes(theirs.data):  # sigmoid, exp and normalising differ by an ulp or so
        np.testing.assert_allclose(values(ours.data, name), values(theirs.data, name), rtol=1e-6, atol=1e-7,
                                   err_msg=name)
    e1, e2 = gaussian_asset_from_object(ours), gaussian_asset_from_object(theirs)
    assert_same_asset(e1, e2)
    assert_same_asset(read_ply(write_ply(tmp_path / "ours.ply", e1)), read_ply(write_ply(tmp_path / "theirs.ply", e2)))


def test_blender_exporter_output_reads_back(blender, tmp_path):
    bpy = blender
    native_only(bpy)
    from auto3r.auto3r_addon.gaussians_bpy import create_gaussian_object
    a = make_asset(degree=3)
    obj = create_gaussian_object(a, "ours")
    obj.select_set(True)
    path = tmp_path / "blender.ply"
    assert bpy.ops.wm.ply_export(filepath=str(path), export_selected_objects=True,
                                 export_attributes=True) == {"FINISHED"}
    data = path.read_bytes()
    header = data[:data.find(b"end_header")].decode("ascii", "replace")
    if f"element vertex {len(a)}" not in header:
        pytest.xfail(f"Blender {bpy.app.version_string}'s wm.ply_export writes no Gaussians for a "
                     f"GAUSSIAN_SPLAT point cloud; its header: {header!r}")
    b = read_ply(path, axes="blender")     # Blender writes its own axes
    assert_same_asset(b, a)


# --- every version: the object round-trips, and renders like the asset ------------------------

@pytest.mark.parametrize("native", [True, False])
def test_gaussian_object_round_trips(blender, native):
    from auto3r.auto3r_addon.gaussians_bpy import (create_gaussian_object, gaussian_asset_from_object,
                                                   gaussian_count, is_gaussian_object, update_gaussian_object)
    bpy = blender
    if native:
        native_only(bpy)
    a, b = make_asset(degree=3), make_asset(n=15, degree=1, seed=2)
    obj = create_gaussian_object(a, "g", native=native)
    assert obj.type == ('POINTCLOUD' if native else 'MESH') and is_gaussian_object(obj)
    assert gaussian_count(obj) == len(a)
    assert_same_asset(gaussian_asset_from_object(obj), a)
    update_gaussian_object(obj, b)  # a live update keeps the object's kind and display
    assert obj.type == ('POINTCLOUD' if native else 'MESH') and obj.data.name == "g"
    assert_same_asset(gaussian_asset_from_object(obj), b)
    assert len(obj.modifiers) == (0 if native else 1)


def test_default_kind_follows_the_version(blender):
    from auto3r.auto3r_addon.gaussians_bpy import create_gaussian_object
    obj = create_gaussian_object(make_asset(), "g")
    assert obj.type == ('POINTCLOUD' if compat().NATIVE_SPLATS else 'MESH')


def test_fallback_splats_are_oriented_ellipsoids(blender):
    """Each drawn splat is the unit icosahedron mapped by mean + R(q) S (3DGS's covariance R S S^T R^T),
    and carries the unit-space position and inverse map the splat shader needs."""
    from auto3r.auto3r_addon.gaussians_bpy import create_gaussian_object
    from auto3r.auto3r_addon.splat_display import SPLAT_EXTENT
    bpy = blender
    rng = np.random.default_rng(4)
    n = 4
    a = GaussianAsset(np.arange(n)[:, None] * [10.0, 0, 0], np.log(rng.uniform(0.05, 0.5, (n, 3))),
                      rng.normal(size=(n, 4)), np.full(n, 2.0), rng.normal(size=(n, 3)))
    obj = create_gaussian_object(a, "g", native=False)
    evaluated = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    mesh = evaluated.to_mesh()
    try:
        get = lambda name: values(mesh, name)
        pos, p = get("position"), get("splat_p")
        rows = np.stack([get(f"splat_m{i}") for i in range(3)], 1)
    finally:
        evaluated.to_mesh_clear()
    drawn = np.linalg.norm(p, axis=1) > 1e-6  # the input's own (undrawn) points have none
    assert drawn.sum() == 12 * n
    np.testing.assert_allclose(np.linalg.norm(p[drawn], axis=1), SPLAT_EXTENT, rtol=1e-4)
    owner = np.rint(pos[drawn, 0] / 10).astype(int)
    w, x, y, z = a.quats_normalized[owner].T.astype(np.float64)
    R = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                  2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                  2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], 1).reshape(-1, 3, 3)
    M = R * a.scales[owner][:, None, :]
    np.testing.assert_allclose(pos[drawn], a.means[owner] + np.einsum("nij,nj->ni", M, p[drawn]), atol=1e-4)
    np.testing.assert_allclose(np.einsum("nij,njk->nik", rows[drawn], M), np.broadcast_to(np.eye(3), M.shape),
                               atol=1e-4)


@pytest.mark.parametrize("native", [True, False])
def test_cycles_render_matches_rasterizer(blender, tmp_path, native, record_property):
    from auto3r.auto3r_addon.gaussians_bpy import configure_cycles, create_gaussian_object
    bpy = blender
    if native:
        native_only(bpy)
    asset = scan_asset()
    cam = capture_camera()
    ref = rasterize(asset, cam)
    t = time.perf_counter()
    create_gaussian_object(asset, "scan", native=native)
    made = time.perf_counter() - t
    if not native:
        configure_cycles(bpy.context.scene)
    img, seconds = cycles_render(bpy, cam, tmp_path / "cycles.png")
    value = psnr(img, ref)
    kind = "native" if native else "fallback"
    print(f"\nBlender {bpy.app.version_string} {kind}: {len(asset)} Gaussians, PSNR {value:.2f} dB vs the core "
          f"rasterizer, object {made * 1000:.0f} ms, Cycles 32 spp {seconds:.1f} s")
    record_property("psnr", value)
    assert value >= MIN_PSNR


DEMO_ASSET = DATA / "suzanne_demo_asset.spz"
MIN_PSNR_TRAINED = {True: 28.0, False: 26.0}  # native; fallback (see the module doc)


@pytest.mark.parametrize("native", [True, False])
def test_cycles_render_of_a_trained_asset(blender, tmp_path, native, record_property):
    from auto3r.auto3r_addon.gaussians_bpy import configure_cycles, create_gaussian_object
    from auto3r.core.assets.formats import read_gaussians
    bpy = blender
    if native:
        native_only(bpy)
    asset = read_gaussians(DEMO_ASSET)
    cam = capture_camera()
    ref = rasterize(asset, cam)
    create_gaussian_object(asset, "demo", native=native)
    if not native:
        configure_cycles(bpy.context.scene)
    img, seconds = cycles_render(bpy, cam, tmp_path / "cycles.png")
    value = psnr(img, ref)
    print(f"\nBlender {bpy.app.version_string} {'native' if native else 'fallback'}: trained asset, "
          f"{len(asset)} Gaussians, PSNR {value:.2f} dB vs the core rasterizer, Cycles {seconds:.1f} s")
    record_property("psnr", value)
    assert value >= MIN_PSNR_TRAINED[native]
