"""Scale-independent scans and strict inputs through the real bpy module: an object at 1e-4 and
1e4 units scans like the same object at unit size and comes back at its own scale and place;
bad API arguments name the option before any work; the add-on's import / export paths."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from auto3r.core.scan import ConfigError, ScanConfig, ScanMode

pytestmark = pytest.mark.blender

TINY = dict(mode=ScanMode.FIXED, views=6, eval_views=4, resolution=32, iterations=300, samples=4,
            init_points=2000, eval_each_step=False)


def _suzanne_at(bpy, scale: float, location=(0.0, 0.0, 0.0)):
    from auto3r.auto3r_addon.scene import build_default_object
    bpy.ops.wm.read_factory_settings(use_empty=True)
    obj = build_default_object()
    obj.scale = (scale, scale, scale)
    obj.location = location
    bpy.context.view_layer.update()
    return obj


def _scan(bpy, tmp_path, scale, location=(0.0, 0.0, 0.0)):
    from auto3r.auto3r_addon import api
    from auto3r.auto3r_addon.scene import object_geometry
    obj = _suzanne_at(bpy, scale, location)
    geom = object_geometry(obj)
    out = tmp_path / f"scale_{scale:g}"
    metrics = api.scan(ScanConfig(**TINY), out, obj, progress=None)
    return metrics, geom, out


@pytest.fixture(scope="module")
def unit_scan(tmp_path_factory):
    bpy = pytest.importorskip("bpy")
    return _scan(bpy, tmp_path_factory.mktemp("unit"), 1.0)


@pytest.mark.parametrize("scale, location", [(1e-4, (3e-4, -2e-4, 1e-4)), (1e4, (3e4, -2e4, 1e4)),
                                             (400.0, (0.0, 0.0, 0.0))], ids=["1e-4", "1e4", "400-mm"])
def test_any_scale_scans_like_unit_size(blender, tmp_path, unit_scan, scale, location):
    from auto3r.core.assets.formats import read_ply
    m1, g1, out1 = unit_scan
    m, g, out = _scan(blender, tmp_path, scale, location)
    # the same quality: the scan trains in the object's normalised frame
    assert m["psnr_mean"] == pytest.approx(m1["psnr_mean"], abs=0.3), (m["psnr_mean"], m1["psnr_mean"])
    assert m["gaussians"] == pytest.approx(m1["gaussians"], rel=0.1)
    # the asset comes back at the object's own scale and place
    a, a1 = read_ply(out / "asset.ply"), read_ply(out1 / "asset.ply")
    for q in (10, 50, 90):  # where the Gaussians lie, in object radii from its centre
        np.testing.assert_allclose((np.percentile(a.means, q, 0) - g.center) / g.radius,
                                   (np.percentile(a1.means, q, 0) - g1.center) / g1.radius, atol=0.1)
    assert np.median(a.scales_log) - np.median(a1.scales_log) == pytest.approx(math.log(scale), abs=0.1)
    inside = np.all(np.abs(a.means - g.center) < 1.5 * g.radius, axis=1).mean()
    assert inside > 0.95
    # the report and the cameras are in world units too
    setup = m["setup"]
    assert setup["radius"] == pytest.approx(g.radius, rel=1e-9)
    assert setup["frame"]["scale"] == pytest.approx(g.radius, rel=1e-9)
    np.testing.assert_allclose(setup["center"], g.center, rtol=1e-9, atol=1e-12 * scale)
    cams = json.loads((out / "captures/train/cameras.json").read_text())["views"]
    d = [np.linalg.norm(np.array(v["camera"]["c2w"])[:3, 3] - g.center) for v in cams]
    np.testing.assert_allclose(d, setup["distance"], rtol=1e-6)
    assert all(v["camera"]["far"] > 2 * setup["distance"] and v["camera"]["near"] < 0.5 * setup["distance"]
               for v in cams)
    depth = np.load(out / "captures/train" / cams[0]["depth"])
    hit = depth[depth > 0]
    assert hit.size and setup["distance"] - g.radius <= hit.min() and hit.max() <= setup["distance"] + g.radius


# --- strict inputs -------------------------------------------------------------------------------

@pytest.mark.parametrize("kw, name", [
    (dict(views="5"), "views"), (dict(views=2.5), "views"), (dict(seed="x"), "seed"), (dict(views=True), "views"),
    (dict(resolution=100000), "resolution"), (dict(candidates=10**6), "candidates"),
    (dict(iterations=10**8), "iterations"), (dict(max_gaussians=10**9), "max_gaussians"),
    (dict(mode=3), "mode"), (dict(distance=float("inf")), "distance"), (dict(hdri=None), "hdri"),
    (dict(samples=0), "samples"), (dict(colour="red"), "colour")])
def test_bad_settings_name_the_option_before_any_work(blender, tmp_path, kw, name):
    from auto3r.auto3r_addon import api
    with pytest.raises(ConfigError) as e:
        api.scan(ScanConfig(**kw), tmp_path / "out", progress=None)
    assert name in str(e.value)
    assert not (tmp_path / "out").exists()


def test_bad_api_arguments_give_one_clear_error(blender, tmp_path):
    from auto3r.auto3r_addon import api
    from auto3r.core.fileio import OutputError
    cases = [(dict(config=ScanConfig(), out=None), "out must be a folder path"),
             (dict(config=ScanConfig(), out=""), "out must be a folder path"),
             (dict(config={"views": 5}, out=tmp_path / "a"), "config must be a ScanConfig"),
             (dict(config=ScanConfig(), out=tmp_path / "b", object=None), "object must be 'suzanne'"),
             (dict(config=ScanConfig(), out=tmp_path / "c", object=tmp_path / "missing.obj"), "not found"),
             (dict(config=ScanConfig(), out=tmp_path / "d", object=tmp_path / "model.3ds"), "unsupported file type")]
    for kw, text in cases:
        with pytest.raises(ValueError, match=text):
            api.scan(progress=None, **kw)
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputError, match="not a folder"):
        api.scan(ScanConfig(), tmp_path / "file", progress=None)
    with pytest.raises(ValueError, match="nothing to resume"):
        api.resume(tmp_path, progress=None)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


# --- the add-on's import / export ----------------------------------------------------------------

@pytest.fixture
def addon(blender):
    import auto3r
    auto3r.register()
    yield blender
    auto3r.unregister()


def _asset(n, seed=0):
    from auto3r.core.assets.formats import GaussianAsset
    rng = np.random.default_rng(seed)
    return GaussianAsset(rng.normal(size=(n, 3)), rng.uniform(-4, -2, (n, 3)), rng.normal(size=(n, 4)),
                         rng.normal(size=n), rng.normal(size=(n, 3)))


def test_export_paths_empty_folder_and_missing_folder(addon, tmp_path):
    bpy = addon
    from auto3r.core.assets.formats import read_ply, write_ply
    bpy.ops.auto3r.import_gaussians(filepath=str(write_ply(tmp_path / "thing.ply", _asset(12))))
    with pytest.raises(RuntimeError, match="no file chosen"):
        bpy.ops.auto3r.export_gaussians(filepath="")
    folder = tmp_path / "exports"
    folder.mkdir()
    assert bpy.ops.auto3r.export_gaussians(filepath=str(folder)) == {'FINISHED'}
    assert [p.name for p in folder.iterdir()] == ["thing.ply"] and len(read_ply(folder / "thing.ply")) == 12
    assert not (tmp_path / "exports.ply").exists()
    with pytest.raises(RuntimeError, match="does not exist"):
        bpy.ops.auto3r.export_gaussians(filepath=str(tmp_path / "nowhere" / "x.ply"))
    with pytest.raises(RuntimeError, match="no file chosen"):
        bpy.ops.auto3r.import_gaussians(filepath="")
    with pytest.raises(RuntimeError, match="is a folder"):
        bpy.ops.auto3r.import_gaussians(filepath=str(folder))


def test_import_drops_nan_gaussians_and_refuses_empty_files(addon, tmp_path):
    bpy = addon
    from auto3r.core.assets.formats import GaussianAsset, write_ply
    a = _asset(20)
    a.means[3, 0] = np.nan
    a.scales_log[7, 2] = np.inf
    a.sh_dc[11, 1] = -np.inf
    path = write_ply(tmp_path / "bad.ply", a)
    n = len(bpy.data.objects)
    bpy.ops.auto3r.import_gaussians(filepath=str(path))      # a WARNING report does not raise
    obj = bpy.context.active_object
    from auto3r.auto3r_addon.gaussians_bpy import gaussian_count
    assert len(bpy.data.objects) == n + 1 and gaussian_count(obj) == 17
    empty = write_ply(tmp_path / "empty.ply", GaussianAsset(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 4)),
                                                             np.zeros(0), np.zeros((0, 3))))
    with pytest.raises(RuntimeError, match="holds no usable Gaussians"):
        bpy.ops.auto3r.import_gaussians(filepath=str(empty))
    all_bad = _asset(4)
    all_bad.opacity_logit[:] = np.nan
    with pytest.raises(RuntimeError, match="all 4 have NaN/inf"):
        bpy.ops.auto3r.import_gaussians(filepath=str(write_ply(tmp_path / "nan.ply", all_bad)))
    assert len(bpy.data.objects) == n + 1


def test_panel_rerun_is_refused_unless_overwrite(addon, tmp_path):
    from auto3r.auto3r_addon import jobs
    from auto3r.auto3r_addon.scene import build_default_object
    obj = build_default_object()
    out = tmp_path / "scan"
    out.mkdir()
    (out / "metrics.json").write_text("{}")
    config = ScanConfig(**TINY)
    with pytest.raises(jobs.ScanError, match="already holds a scan .*tick Overwrite"):
        jobs.start_scan(addon.context.scene, obj, config, str(out), mode="blocking")
    assert (out / "metrics.json").read_text() == "{}"
    job = jobs.start_scan(addon.context.scene, obj, config, str(out), mode="blocking", overwrite=True)
    assert job.state == "DONE", job.message
    assert json.loads((out / "metrics.json").read_text())["completed"] is True
