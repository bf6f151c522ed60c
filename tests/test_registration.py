"""Registering the add-on in the bpy module, and the Gaussian import operator."""
from __future__ import annotations

import numpy as np
import pytest

from auto3r.core.assets.formats import GaussianAsset, SH_REST_COUNT, sh_dc_from_rgb, write_ply, write_splat

pytestmark = pytest.mark.blender


def make_asset(n=25, degree=1, seed=5):
    rng = np.random.default_rng(seed)
    return GaussianAsset(rng.normal(size=(n, 3)), rng.uniform(-4, 0, size=(n, 3)),
                         rng.normal(size=(n, 4)), rng.normal(size=n),
                         sh_dc_from_rgb(rng.uniform(0, 1, size=(n, 3))),
                         rng.normal(size=(n, SH_REST_COUNT[degree], 3)))


OPERATORS = ("import_gaussians", "export_gaussians", "export_captures", "place_candidates", "start_scan",
             "cancel_scan", "clear")


def operator_exists(bpy) -> bool:
    return hasattr(bpy.types, "AUTO3R_OT_import_gaussians") and "import_gaussians" in dir(bpy.ops.auto3r)


def all_operators(bpy) -> list:
    return [op for op in OPERATORS if op in dir(bpy.ops.auto3r) and hasattr(bpy.types, f"AUTO3R_OT_{op}")]


@pytest.fixture
def addon(blender):
    import auto3r
    auto3r.register()
    yield blender
    auto3r.unregister()


def test_register_unregister_twice(blender):
    import auto3r
    bpy = blender
    for _ in range(2):
        auto3r.register()
        assert operator_exists(bpy)
        assert all_operators(bpy) == list(OPERATORS)
        assert hasattr(bpy.types, "AUTO3R_PT_main")
        assert bpy.types.AUTO3R_PT_main.bl_category == "Auto3R"
        s = bpy.context.scene.auto3r
        assert (s.output_dir, s.views, s.resolution, s.iterations, s.samples, s.seed, s.eval_views) \
            == ("//auto3r_scan", 40, 128, 3000, 32, 0, 16)  # ScanConfig's Standard preset
        assert (s.layout, s.candidates, s.auto_radius, s.quality) == ("SPHERE", 64, True, "STANDARD")
        assert s.method in ("AUTO3R", "COVERAGE")  # Auto3R once its policy exists
        assert bpy.types.Scene.bl_rna.properties["auto3r"].fixed_type.identifier == "AUTO3R_PG_settings"
        auto3r.unregister()
        assert not operator_exists(bpy)
        assert all_operators(bpy) == []
        assert not hasattr(bpy.types, "AUTO3R_PT_main")
        assert not hasattr(bpy.types, "AUTO3R_PG_settings")
        assert "auto3r" not in bpy.types.Scene.bl_rna.properties


def test_register_twice_fails_loudly(blender):
    import auto3r
    auto3r.register()
    try:
        with pytest.raises(Exception):
            auto3r.register()  # errors are not swallowed
    finally:
        auto3r.unregister()


def read_attr(data, name, width, key):
    n = len(data.points) if hasattr(data, "points") else len(data.vertices)
    out = np.empty(n * width, np.float32)
    data.attributes[name].data.foreach_get(key, out)
    return out.reshape(-1, width) if width > 1 else out


def test_import_operator_creates_gaussian_object(addon, tmp_path):
    bpy = addon
    a = make_asset(25, degree=1)
    path = write_ply(tmp_path / "thing.ply", a)
    assert bpy.ops.auto3r.import_gaussians(filepath=str(path)) == {"FINISHED"}
    obj = bpy.data.objects["thing"]
    assert bpy.context.view_layer.objects.active == obj
    from auto3r.auto3r_addon import compat
    from auto3r.auto3r_addon.gaussians_bpy import gaussian_asset_from_object
    if compat.NATIVE_SPLATS:  # Blender 5.3's own splats (tests/test_gaussian_display.py checks them)
        assert obj.type == 'POINTCLOUD' and len(obj.data.points) == 25
        np.testing.assert_allclose(read_attr(obj.data, "radiance:base", 4, "vector"),
                                   np.concatenate([a.sh_dc, a.opacity[:, None]], 1), rtol=1e-6)
    else:
        _check_point_mesh(obj.data, a)
    b = gaussian_asset_from_object(obj)
    assert b.sh_degree == 1
    np.testing.assert_array_equal(b.means, a.means)
    np.testing.assert_array_equal(b.sh_dc, a.sh_dc)
    np.testing.assert_array_equal(b.sh_rest, a.sh_rest)
    np.testing.assert_allclose(b.opacity, a.opacity, rtol=1e-5)
    np.testing.assert_allclose(b.scales_log, a.scales_log, atol=1e-5)


def _check_point_mesh(mesh, a):
    assert (len(mesh.vertices), len(mesh.edges), len(mesh.polygons)) == (25, 0, 0)
    co = np.empty(75, np.float32)
    mesh.vertices.foreach_get("co", co)
    np.testing.assert_array_equal(co.reshape(25, 3), a.means)

    col = mesh.color_attributes["Col"]
    assert (col.data_type, col.domain) == ("FLOAT_COLOR", "POINT")
    assert mesh.color_attributes.active_color_name == "Col"
    np.testing.assert_allclose(read_attr(mesh, "Col", 4, "color_srgb"),
                               np.concatenate([a.rgb, a.opacity[:, None]], 1), atol=2e-4)
    kinds = {at.name: (at.data_type, at.domain) for at in mesh.attributes}
    assert kinds["opacity"] == ("FLOAT", "POINT")
    assert kinds["scale"] == ("FLOAT_VECTOR", "POINT")
    assert kinds["rotation"] == ("QUATERNION", "POINT")
    np.testing.assert_allclose(read_attr(mesh, "opacity", 1, "value"), a.opacity, rtol=1e-6)
    np.testing.assert_allclose(read_attr(mesh, "scale", 3, "vector"), a.scales, rtol=1e-6)
    np.testing.assert_allclose(read_attr(mesh, "rotation", 4, "value"), a.quats_normalized, atol=1e-6)


def test_import_operator_reads_splat(addon, tmp_path):
    bpy = addon
    path = write_splat(tmp_path / "s.splat", make_asset(10, degree=0))
    assert bpy.ops.auto3r.import_gaussians(filepath=str(path)) == {"FINISHED"}
    from auto3r.auto3r_addon.gaussians_bpy import gaussian_count
    assert gaussian_count(bpy.data.objects["s"]) == 10


def test_operator_matches_python_api(addon, tmp_path):
    from auto3r.auto3r_addon.gaussians_bpy import create_gaussian_object
    from auto3r.core.assets.formats import read_ply
    bpy = addon
    path = write_ply(tmp_path / "same.ply", make_asset(12, degree=2))
    bpy.ops.auto3r.import_gaussians(filepath=str(path))
    api = create_gaussian_object(read_ply(path), "api")
    op = bpy.data.objects["same"]
    assert sorted(a.name for a in op.data.attributes) == sorted(a.name for a in api.data.attributes)
    for at in op.data.attributes:
        if at.name.startswith("."):
            continue
        w, key = {"FLOAT": (1, "value"), "FLOAT_VECTOR": (3, "vector"), "QUATERNION": (4, "value"),
                  "FLOAT_COLOR": (4, "color"), "INT": (1, "value"), "FLOAT4": (4, "vector")}[at.data_type]
        np.testing.assert_array_equal(read_attr(op.data, at.name, w, key),
                                      read_attr(api.data, at.name, w, key), err_msg=at.name)


@pytest.mark.parametrize("content", [
    b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
    b"element face 0\nproperty list uchar int vertex_indices\nend_header\n" + bytes(24),  # no z
    b"this is not a ply at all",
    None,  # missing file
])
def test_import_operator_reports_malformed_file(addon, tmp_path, content):
    bpy = addon
    path = tmp_path / "bad.ply"
    if content is not None:
        path.write_bytes(content)
    n_objects, n_meshes = len(bpy.data.objects), len(bpy.data.meshes) + len(bpy.data.pointclouds)
    # an operator that reports ERROR raises RuntimeError when called from Python
    with pytest.raises(RuntimeError) as e:
        bpy.ops.auto3r.import_gaussians(filepath=str(path))
    assert str(path) in str(e.value)
    assert (len(bpy.data.objects), len(bpy.data.meshes) + len(bpy.data.pointclouds)) == (n_objects, n_meshes)


def test_gaussian_object_draws_in_colour(blender, tmp_path):
    """Loose vertices are invisible in Object mode: the display modifier turns each visible
    Gaussian into a small icosphere whose palette material shows its colour in Solid mode."""
    from auto3r.auto3r_addon.gaussians_bpy import MIN_DRAW_OPACITY, POINTS_MODIFIER, create_gaussian_object, palette_index
    bpy = blender
    a = make_asset(9, degree=0)
    obj = create_gaussian_object(a, "pts", native=False)  # the 4.2-5.2 display (5.3+ draws its own splats)
    assert obj.name in bpy.context.scene.collection.objects
    assert obj.modifiers[POINTS_MODIFIER].type == 'NODES'
    visible = a.opacity > MIN_DRAW_OPACITY
    evaluated = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    mesh = evaluated.to_mesh()
    try:
        assert len(mesh.polygons) == 20 * visible.sum()  # one icosahedron per visible Gaussian
        index = np.empty(len(mesh.polygons), np.int32)
        mesh.polygons.foreach_get("material_index", index)
        np.testing.assert_array_equal(np.unique(index), np.unique(palette_index(a.rgb[visible])))
        assert mesh.materials[int(index[0])].name.startswith("Auto3R Gaussian Palette")
        assert mesh.color_attributes.active_color_name == "Col"
    finally:
        evaluated.to_mesh_clear()
    bare = create_gaussian_object(a, "bare", display_points=False, native=False)
    assert len(bare.modifiers) == 0


@pytest.mark.parametrize("shading", ["MATERIAL", "VERTEX"])
def test_gaussians_show_their_colour_in_solid_shading(blender, tmp_path, shading):
    """Workbench (the Solid viewport's engine) draws a red asset red and a blue one blue."""
    from PIL import Image
    from auto3r.auto3r_addon.gaussians_bpy import create_gaussian_object
    bpy = blender
    rng = np.random.default_rng(1)
    n = 400
    for name, rgb, x in (("red", (0.9, 0.1, 0.1), -1.0), ("blue", (0.1, 0.2, 0.9), 1.0)):
        means = rng.normal(scale=0.3, size=(n, 3)) + [x, 0, 0]
        create_gaussian_object(GaussianAsset(means, np.full((n, 3), -3.0), np.tile([1.0, 0, 0, 0], (n, 1)),
                                             np.full(n, 4.0), sh_dc_from_rgb(np.tile(rgb, (n, 1)))), name)
    cam = bpy.data.objects.new("cam", bpy.data.cameras.new("cam"))
    bpy.context.scene.collection.objects.link(cam)
    cam.location, cam.rotation_euler = (0, -6, 0), (np.pi / 2, 0, 0)
    s = bpy.context.scene
    s.camera = cam
    s.render.engine = 'BLENDER_WORKBENCH'
    s.render.resolution_x, s.render.resolution_y = 64, 32
    s.display.shading.light = 'FLAT'
    s.display.shading.color_type = shading
    s.render.filepath = str(tmp_path / "wb.png")
    bpy.ops.render.render(write_still=True)
    img = np.asarray(Image.open(tmp_path / "wb.png").convert("RGB"), np.float64)
    left, right = img[8:24, 8:24].reshape(-1, 3), img[8:24, 40:56].reshape(-1, 3)
    assert left.mean(0)[0] > left.mean(0)[2] + 60   # red on the left
    assert right.mean(0)[2] > right.mean(0)[0] + 60  # blue on the right


def test_register_does_not_import_torch():
    """Enabling the extension stays quick: torch and numba load when a scan starts."""
    import subprocess
    import sys
    code = ("import sys, os, bpy, auto3r\nauto3r.register()\n"
            "print('HEAVY', sorted(m for m in ('torch', 'numba') if m in sys.modules))\n"
            "sys.stdout.flush(); os._exit(0)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    line = [l for l in out.stdout.splitlines() if l.startswith("HEAVY")]
    assert line, out.stdout + out.stderr
    assert line[-1] == "HEAVY []"
