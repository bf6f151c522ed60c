"""Blender's own PLY importer reads the 3DGS PLY that core.assets.formats writes.

What Blender 5.0's ``wm.ply_import`` keeps (checked with bpy 5.0.1), for a PLY written in Blender's
axes (``axes="blender"``): one vertex per Gaussian, no edges or faces, positions unchanged, every non-standard float property as a FLOAT
attribute on the POINT domain under its own name (f_dc_0.., f_rest_0.., opacity, scale_0..,
rot_0..), and nx ny nz as a FLOAT_VECTOR POINT attribute named ``normal``. The same holds in 4.2
and 4.5. From 5.3 the importer makes native Gaussian splats instead (tests/test_gaussian_display.py).
"""
from __future__ import annotations

import numpy as np
import pytest

from auto3r.core.assets.formats import GaussianAsset, SH_REST_COUNT, ply_property_names, write_ply

pytestmark = pytest.mark.blender


@pytest.fixture(autouse=True)
def _before_native_splats(blender):
    from auto3r.auto3r_addon import compat
    if compat.NATIVE_SPLATS:
        pytest.skip("Blender 5.3+ imports 3DGS PLYs as native splats: see test_gaussian_display.py")


def make_asset(n, degree, seed=3):
    rng = np.random.default_rng(seed)
    return GaussianAsset(rng.normal(size=(n, 3)), rng.uniform(-4, 0, size=(n, 3)),
                         rng.normal(size=(n, 4)), rng.normal(size=n), rng.normal(size=(n, 3)),
                         rng.normal(size=(n, SH_REST_COUNT[degree], 3)))


def attribute_values(mesh, name, n):
    attr = mesh.attributes[name]
    width = {"FLOAT": 1, "FLOAT_VECTOR": 3}[attr.data_type]
    buf = np.empty(n * width, np.float32)
    attr.data.foreach_get("vector" if width == 3 else "value", buf)
    return buf.reshape(n, width) if width > 1 else buf


@pytest.mark.parametrize("degree", [0, 2])
def test_blender_ply_importer_keeps_gaussian_attributes(blender, tmp_path, degree):
    bpy = blender
    n = 37
    a = make_asset(n, degree)
    path = write_ply(tmp_path / "splat.ply", a, axes="blender")   # Z up: as Blender's importer keeps it

    assert bpy.ops.wm.ply_import(filepath=str(path)) == {"FINISHED"}
    objects = list(bpy.context.selected_objects)
    assert len(objects) == 1
    mesh = objects[0].data
    assert len(mesh.vertices) == n and len(mesh.edges) == 0 and len(mesh.polygons) == 0

    co = np.empty(n * 3, np.float32)
    mesh.vertices.foreach_get("co", co)
    np.testing.assert_array_equal(co.reshape(n, 3), a.means)

    expected = {"opacity": a.opacity_logit}
    for i in range(3):
        expected[f"f_dc_{i}"] = a.sh_dc[:, i]
        expected[f"scale_{i}"] = a.scales_log[:, i]
    for i in range(4):
        expected[f"rot_{i}"] = a.quats[:, i]
    k = SH_REST_COUNT[degree]
    for c in range(3):
        for j in range(k):
            expected[f"f_rest_{c * k + j}"] = a.sh_rest[:, j, c]
    assert set(expected) == set(ply_property_names(degree)) - {"x", "y", "z", "nx", "ny", "nz"}

    for name, values in expected.items():
        assert name in mesh.attributes, f"Blender dropped PLY property {name}"
        attr = mesh.attributes[name]
        assert (attr.data_type, attr.domain) == ("FLOAT", "POINT"), name
        np.testing.assert_array_equal(attribute_values(mesh, name, n), values, err_msg=name)

    # the zero normals come through as a vector attribute "normal" in Blender 5.0
    if "normal" in mesh.attributes:
        np.testing.assert_array_equal(attribute_values(mesh, "normal", n), 0)


@pytest.mark.parametrize("degree", [1, 3])
def test_add_on_reads_and_exports_what_blenders_importer_made(blender, tmp_path, degree):
    """The raw point mesh of Blender's own PLY importer is a Gaussian object for the add-on:
    Export writes the same Gaussians back (bit for bit: the importer keeps the raw values)."""
    import auto3r
    from auto3r.auto3r_addon.gaussians_bpy import gaussian_asset_from_object, is_gaussian_object
    from auto3r.core.assets.formats import read_ply
    bpy = blender
    a = make_asset(23, degree)
    assert bpy.ops.wm.ply_import(filepath=str(write_ply(tmp_path / "in.ply", a, axes="blender"))) == {"FINISHED"}
    obj = bpy.context.selected_objects[0]
    assert is_gaussian_object(obj)
    b = gaussian_asset_from_object(obj)
    for field in ("means", "scales_log", "quats", "opacity_logit", "sh_dc", "sh_rest"):
        np.testing.assert_array_equal(getattr(b, field), getattr(a, field), err_msg=field)
    auto3r.register()
    try:
        bpy.context.view_layer.objects.active = obj
        assert bpy.ops.auto3r.export_gaussians(filepath=str(tmp_path / "out.ply"), axes='blender') == {"FINISHED"}
    finally:
        auto3r.unregister()
    c = read_ply(tmp_path / "out.ply")
    np.testing.assert_array_equal(c.sh_rest, a.sh_rest)
    np.testing.assert_array_equal(c.means, a.means)
