"""Assets open upright and in place: the axis policy (core.assets.formats.FILE_AXES) and the
object's transform, through Blender's own importers and the add-on's.

Measured with bpy 5.3.1: ``wm.spz_import`` reads an .spz in SPZ's RUB axes into Blender's Z-up,
turning positions, each splat's rotation and the SH bands, and the glTF importer does the same
for a KHR_gaussian_splatting ``.glb`` (a native Gaussian point cloud); ``wm.ply_import`` reads a PLY's values
as they are (so a PLY for Blender is written ``axes="blender"``; the default 3DGS-convention PLY
comes in y-down, as every 3DGS PLY does there). Before 5.3 there is no SPZ importer and the PLY
importer makes a point mesh of the raw values (tests/test_blender_ply.py).
"""
from __future__ import annotations

import numpy as np
import pytest

from auto3r.core.assets.formats import FILE_AXES, GAUSSIAN_SUFFIXES, SH_REST_COUNT, GaussianAsset, read_gaussians
from auto3r.core.assets.gltf import decode_glb
from auto3r.core.assets.spz import decode_spz
from auto3r.core.assets.transform import AXES, sh_basis, to_axes, transform_asset

pytestmark = pytest.mark.blender

# what each format keeps (core/assets/*.py): position, the splat's covariance (relative Frobenius
# error: its orientation and size together, which is all a Gaussian has), log scale, band-1 colour
# direction; a .splat keeps no SH
TOLERANCE = {".ply": (1e-5, 1e-4, 1e-5, 1e-5), ".compressed.ply": (0.02, 0.05, 0.01, 0.02),
             ".splat": (1e-5, 0.05, 1e-5, None), ".spz": (1e-3, 0.15, 0.04, 0.05),
             ".sog": (0.01, 0.2, 0.05, 0.08), ".glb": (1e-5, 1e-4, 1e-5, 1e-5)}


@pytest.fixture
def addon(blender):
    import auto3r
    auto3r.register()
    yield blender
    auto3r.unregister()


def make_asset(n=150, degree=1, seed=4) -> GaussianAsset:
    rng = np.random.default_rng(seed)
    return GaussianAsset(rng.uniform(-1, 1, size=(n, 3)), rng.uniform(-4, -2, size=(n, 3)), rng.normal(size=(n, 4)),
                         rng.uniform(0, 3, size=n), rng.normal(scale=0.5, size=(n, 3)),
                         rng.uniform(-0.2, 0.2, size=(n, SH_REST_COUNT[degree], 3)))


def band1_direction(a: GaussianAsset) -> np.ndarray:
    """(N, 3 channels, 3) the direction in which each splat's band-1 colour grows, through the
    renderer's own SH basis: colour(d) - colour(-d) = 2 g . d."""
    e = np.eye(3)
    b = sh_basis(np.concatenate([e, -e]), 1)
    g = (b[:3] - b[3:]) / 2                                   # (3 directions, 3 coefficients)
    return np.einsum("ik,nkc->nci", g, a.sh_rest[:, :3].astype(np.float64))


def covariances(a: GaussianAsset) -> np.ndarray:
    w, x, y, z = a.quats_normalized.astype(np.float64).T
    r = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                  2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                  2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], 1).reshape(-1, 3, 3)
    return np.einsum("nij,nj,nkj->nik", r, a.scales.astype(np.float64) ** 2, r)


def assert_placed(b: GaussianAsset, a: GaussianAsset, suffix: str):
    """``b`` holds ``a``'s splats (in any order) where ``a`` has them, within ``suffix``'s quantisation:
    the same positions, the same Gaussians (covariances; an importer may order a splat's axes
    differently) and the same view-dependent colour."""
    from scipy.spatial import cKDTree
    pos, cov, scale, sh = TOLERANCE[suffix]
    dist, idx = cKDTree(a.means).query(b.means)
    assert len(b) == len(a) and len(np.unique(idx)) == len(a) and dist.max() <= pos * 4, dist.max()
    a = GaussianAsset(a.means[idx], a.scales_log[idx], a.quats[idx], a.opacity_logit[idx], a.sh_dc[idx],
                      a.sh_rest[idx])
    assert np.abs(b.means - a.means).max() <= pos
    ca, cb = covariances(a), covariances(b)
    rel = np.linalg.norm(cb - ca, axis=(1, 2)) / np.linalg.norm(ca, axis=(1, 2))
    assert rel.max() <= cov, f"a splat turned or changed size: {rel.max():.3g}"
    assert np.abs(np.sort(b.scales_log, 1) - np.sort(a.scales_log, 1)).max() <= scale
    if sh is not None:
        assert np.abs(band1_direction(b) - band1_direction(a)).max() <= sh, "the view-dependent colour turned"


def placed_object(bpy, asset: GaussianAsset):
    """A Gaussian object moved, turned and scaled 2x on a turned, moved parent; -> (object, its
    Gaussians where the scene shows them)."""
    from mathutils import Euler
    from auto3r.auto3r_addon.gaussians_bpy import create_gaussian_object
    obj = create_gaussian_object(asset, "placed")
    parent = bpy.data.objects.new("parent", None)
    bpy.context.scene.collection.objects.link(parent)
    parent.location, parent.rotation_euler = (0.0, 2.0, 1.0), Euler((0.4, 0.0, 0.3))
    obj.parent = parent
    obj.location, obj.rotation_euler, obj.scale = (10.0, 0.0, 0.0), Euler((0.0, 0.7, 1.5707963)), (2.0, 2.0, 2.0)
    bpy.context.view_layer.update()
    for o in bpy.context.selected_objects:
        o.select_set(False)
    obj.select_set(True)
    bpy.context.view_layer.objects.active = obj
    return obj, transform_asset(asset, np.array(obj.matrix_world))


def imported(bpy, op, path):
    from auto3r.auto3r_addon.gaussians_bpy import gaussian_asset_in_world
    before = set(bpy.data.objects)
    assert op(filepath=str(path)) == {"FINISHED"}
    (obj,) = set(bpy.data.objects) - before
    return gaussian_asset_in_world(obj)


def test_the_policy_is_stated_once():
    assert set(FILE_AXES) == set(GAUSSIAN_SUFFIXES)
    assert FILE_AXES[".spz"] == FILE_AXES[".glb"] == "rub"
    assert {FILE_AXES[s] for s in GAUSSIAN_SUFFIXES if s not in (".spz", ".glb")} == {"3dgs"}
    up = np.array([0.0, 0.0, 1.0])
    assert np.allclose(AXES["rub"] @ up, [0, 1, 0]) and np.allclose(AXES["3dgs"] @ up, [0, -1, 0])  # y up / y down


@pytest.mark.parametrize("suffix", GAUSSIAN_SUFFIXES)
def test_export_then_import_is_where_the_object_was(addon, tmp_path, suffix):
    """Every format: Export Gaussians writes the placed object's world Gaussians in the format's
    axes; Import Gaussians brings them back at the same place (an object at the world origin), and
    exporting that again gives the same file's Gaussians: a round trip is the identity."""
    bpy = addon
    degree = 0 if suffix == ".splat" else 1
    obj, world = placed_object(bpy, make_asset(degree=degree))
    path = tmp_path / f"placed{suffix}"
    assert bpy.ops.auto3r.export_gaussians(filepath=str(path)) == {"FINISHED"}
    raw = ({".spz": decode_spz, ".glb": decode_glb}[suffix](path.read_bytes()) if suffix in (".spz", ".glb")
           else read_gaussians(path, "blender"))                                    # as stored
    assert_placed(raw, to_axes(world, FILE_AXES[suffix]), suffix)                 # in the format's axes
    back = imported(bpy, bpy.ops.auto3r.import_gaussians, path)
    assert_placed(back, world, suffix)
    again = tmp_path / f"again{suffix}"
    assert bpy.ops.auto3r.export_gaussians(filepath=str(again)) == {"FINISHED"}
    assert_placed(read_gaussians(again), read_gaussians(path), suffix)


@pytest.mark.parametrize("suffix, importer", [(".spz", "wm.spz_import"), (".glb", "import_scene.gltf")])
def test_blenders_importers_put_our_file_where_the_object_was(addon, tmp_path, suffix, importer):
    """Blender 5.3 reads an .spz (wm.spz_import) and a KHR_gaussian_splatting .glb (its glTF
    importer) as native splats: every splat where the placed object had it, turned with it, its
    view-dependent colour too. Before 5.3 the glTF importer makes a mesh of the positions: they at
    least land in place."""
    from auto3r.auto3r_addon.gaussians_bpy import is_gaussian_object
    bpy = addon
    module, name = importer.split(".")
    if name not in dir(getattr(bpy.ops, module)):
        pytest.skip(f"Blender {bpy.app.version_string} has no {importer} (5.3 has)")
    obj, world = placed_object(bpy, make_asset())
    assert bpy.ops.auto3r.export_gaussians(filepath=str(tmp_path / f"a{suffix}")) == {"FINISHED"}
    before = set(bpy.data.objects)
    assert getattr(getattr(bpy.ops, module), name)(filepath=str(tmp_path / f"a{suffix}")) == {"FINISHED"}
    (new,) = set(bpy.data.objects) - before
    if is_gaussian_object(new):
        from auto3r.auto3r_addon.gaussians_bpy import gaussian_asset_in_world
        assert_placed(gaussian_asset_in_world(new), world, suffix)
    else:
        from scipy.spatial import cKDTree
        assert suffix == ".glb" and bpy.app.version < (5, 3, 0), f"{importer} made no Gaussian object"
        co = np.empty(len(new.data.vertices) * 3, np.float32)
        new.data.vertices.foreach_get("co", co)
        m = np.array(new.matrix_world)
        dist, _ = cKDTree(world.means).query(co.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3])
        assert len(co) == 3 * len(world) and dist.max() <= 1e-4


def test_blenders_ply_importer_reads_the_ply_axes_we_say(addon, tmp_path):
    """Blender's PLY importer takes a PLY's values as they are: the Z-up option puts the asset where
    the object was; the default (the 3DGS convention, for web viewers) comes in y-down there, and
    the add-on's importer reads it back in place."""
    bpy = addon
    obj, world = placed_object(bpy, make_asset())
    assert bpy.ops.auto3r.export_gaussians(filepath=str(tmp_path / "z.ply"), axes='blender') == {"FINISHED"}
    assert bpy.ops.auto3r.export_gaussians(filepath=str(tmp_path / "y.ply")) == {"FINISHED"}
    assert_placed(imported(bpy, bpy.ops.wm.ply_import, tmp_path / "z.ply"), world, ".ply")
    assert_placed(imported(bpy, bpy.ops.wm.ply_import, tmp_path / "y.ply"), to_axes(world, "3dgs"), ".ply")
    assert_placed(imported(bpy, bpy.ops.auto3r.import_gaussians, tmp_path / "y.ply"), world, ".ply")


@pytest.mark.parametrize("scale, words", [((1.0, 3.0, 1.0), "scale is not uniform"), ((-1.0, 1.0, 1.0), "mirrored")])
def test_stretched_or_mirrored_objects_are_refused(addon, tmp_path, scale, words):
    bpy = addon
    obj, _ = placed_object(bpy, make_asset())
    obj.scale = scale
    bpy.context.view_layer.update()
    for suffix in (".ply", ".spz"):
        with pytest.raises(RuntimeError, match=words) as e:
            bpy.ops.auto3r.export_gaussians(filepath=str(tmp_path / f"x{suffix}"))
        assert str(e.value).count("\n") <= 1
    assert list(tmp_path.iterdir()) == []


def test_an_spz_cannot_be_asked_for_other_axes(addon, tmp_path):
    bpy = addon
    placed_object(bpy, make_asset())
    with pytest.raises(RuntimeError, match="always in RUB"):
        bpy.ops.auto3r.export_gaussians(filepath=str(tmp_path / "a.spz"), axes='blender')
    assert list(tmp_path.iterdir()) == []
