"""Blender side of capturing views: scene set-up, mesh import, Cycles capture (real bpy)."""
from __future__ import annotations

import os

import numpy as np

from auto3r.core.scan.setup import check_outside
import pytest

pytestmark = pytest.mark.blender

CENTER = np.array([0.4, -0.3, 0.7])
RADIUS = 1.0
RES = 64


def _modules():
    from auto3r.auto3r_addon import capture, scene
    return scene, capture


def _analytic_coverage(cam, center, radius, ss=8):
    """Fraction of each pixel covered by the projected sphere (ss x ss supersampling)."""
    big = cam.scaled(cam.width * ss, cam.height * ss)
    rays = big.pixel_rays() @ big.c2w[:3, :3].T
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    oc = center - big.center
    t = rays @ oc
    hit = ((oc @ oc) - t ** 2 < radius ** 2) & (t > 0)
    return hit.astype(np.float64).reshape(cam.height, ss, cam.width, ss).mean((1, 3))


def _centroid(weights):
    vv, uu = np.mgrid[0:weights.shape[0], 0:weights.shape[1]] + 0.5
    return np.array([(weights * uu).sum(), (weights * vv).sum()]) / weights.sum()


def _sphere_poses():
    from auto3r.core.cameras import look_at
    poses = []
    for eye, off in [((4.0, -3.0, 2.5), 0.0), ((-3.0, -2.0, -1.5), 0.8), ((1.0, 5.0, 0.5), -0.5)]:
        eye = CENTER + np.array(eye)
        c2w = look_at(eye, CENTER)
        # aim off-centre so a flipped image axis or a wrong principal point would show
        poses.append(look_at(eye, CENTER + off * c2w[:3, 0] + 0.3 * off * c2w[:3, 1]))
    return poses


def test_sphere_depth_mask_and_view_format(blender, tmp_path):
    bpy = blender
    scene_mod, cap = _modules()
    bpy.ops.mesh.primitive_uv_sphere_add(radius=RADIUS, location=CENTER.tolist(), segments=96,
                                         ring_count=48)
    sphere = bpy.context.active_object
    center, radius = scene_mod.object_bounds(sphere)
    np.testing.assert_allclose(center, CENTER, atol=1e-5)
    assert radius == pytest.approx(RADIUS, rel=1e-4)

    settings = cap.RenderSettings(resolution=RES, samples=8)
    capturer = cap.BlenderCapturer(bpy.context.scene, settings, workdir=tmp_path / "work")
    assert bpy.context.scene.camera.name == cap.CAMERA_NAME
    n_images = None
    for i, c2w in enumerate(_sphere_poses()):
        cam = capturer.camera(c2w)
        assert (cam.width, cam.height) == (RES, RES)
        assert cam.fx == pytest.approx(50.0 / 36.0 * RES)
        check_outside(cam.center, center, radius)
        view = capturer.capture(cam, name=f"s{i}")
        if n_images is None:  # the first render adds the 'Render Result' image
            n_images = len(bpy.data.images)
        assert view.name == f"s{i}"
        assert view.rgb.shape == (RES, RES, 3) and view.rgb.dtype == np.float32
        assert view.alpha.shape == (RES, RES) and view.alpha.dtype == np.float32
        assert view.depth.shape == (RES, RES) and view.depth.dtype == np.float32
        assert 0.0 <= view.rgb.min() and view.rgb.max() <= 1.0
        assert 0.0 <= view.alpha.min() and view.alpha.max() <= 1.0
        assert view.alpha[0, 0] == 0.0 and view.depth[0, 0] == 0.0   # transparent background
        assert np.all(view.depth[view.alpha == 0] == 0)
        # depth: back-projected object pixels lie on the sphere
        mask = view.alpha > 0.99
        assert mask.sum() > 300
        pts = cam.backproject(view.depth, mask)
        err = np.abs(np.linalg.norm(pts - CENTER, axis=1) - RADIUS)
        assert np.median(err) < 0.01 * RADIUS, np.median(err)
        assert err.max() < 0.03 * RADIUS, err.max()
        # mask: matches the analytically projected sphere, same centroid
        cov = _analytic_coverage(cam, CENTER, RADIUS)
        np.testing.assert_allclose(_centroid(view.alpha), _centroid(cov), atol=0.5)
        assert np.abs(view.alpha - cov).mean() < 0.01
        assert view.alpha.sum() == pytest.approx(cov.sum(), rel=0.02)
        if i == 0:  # looking straight at the centre: the silhouette is centred on its projection
            uv, _ = cam.project(CENTER[None])
            np.testing.assert_allclose(_centroid(view.alpha), uv[0], atol=0.5)
        # lit by the HDRI, not black
        assert view.rgb[mask].mean() > 0.05
    # a non-square camera with an off-centre principal point (Blender lens shift)
    from auto3r.core.cameras import Camera
    c2w = _sphere_poses()[1]
    cam = Camera(72, 48, 80.0, 80.0, 33.0, 27.5, c2w)
    view = capturer.capture(cam)
    assert view.rgb.shape == (48, 72, 3)
    cov = _analytic_coverage(cam, CENTER, RADIUS)
    np.testing.assert_allclose(_centroid(view.alpha), _centroid(cov), atol=0.5)
    assert np.abs(view.alpha - cov).mean() < 0.01
    pts = cam.backproject(view.depth, view.alpha > 0.99)
    assert np.abs(np.linalg.norm(pts - CENTER, axis=1) - RADIUS).max() < 0.03 * RADIUS
    # no leaked image datablocks or files
    assert len(bpy.data.images) == n_images
    assert os.listdir(capturer._outdir) == []
    capturer.close()
    assert cap.CAMERA_NAME not in bpy.data.objects


def test_default_object_has_colour(blender, tmp_path):
    bpy = blender
    scene_mod, cap = _modules()
    from auto3r.core.cameras import look_at
    obj = scene_mod.build_default_object()
    assert obj.type == "MESH" and obj.name == "Suzanne"
    assert len(obj.data.polygons) > 5000          # subdivided (level 2)
    assert all(p.use_smooth for p in obj.data.polygons[:50])
    assert obj.active_material is not None
    center, radius = scene_mod.object_bounds(obj)
    assert 1.0 < radius < 2.0
    with cap.BlenderCapturer(bpy.context.scene, cap.RenderSettings(resolution=RES, samples=8)) as c:
        views = []
        for eye in ([0.0, -4.5, 0.5], [3.5, 2.5, 1.5]):
            cam = c.camera(look_at(center + np.array(eye), center))
            check_outside(cam.center, center, radius)
            views.append(c.capture(cam))
        again = c.capture(cam)
        workdir = c.workdir
        # rgb is what a PNG render with the Standard view transform holds (8-bit here)
        from PIL import Image
        scene = bpy.context.scene
        scene.render.image_settings.file_format = "PNG"
        scene.render.image_settings.color_mode = "RGBA"
        scene.render.image_settings.color_depth = "8"
        scene.render.filepath = str(tmp_path / "direct.png")
        bpy.ops.render.render(write_still=True)
        direct = np.asarray(Image.open(tmp_path / "direct.png").convert("RGBA"), np.float32) / 255
        np.testing.assert_allclose(direct[..., 3], again.alpha, atol=1.01 / 255)
        seen = again.alpha > 0.05
        np.testing.assert_allclose(direct[..., :3][seen], again.rgb[seen], atol=1.01 / 255)
    assert not os.path.exists(workdir)  # the capturer's own temp folder is gone
    np.testing.assert_array_equal(again.rgb, views[1].rgb)  # deterministic (fixed seed)
    for v in views:
        m = v.alpha > 0.99
        assert m.mean() > 0.1
        px = v.rgb[m]
        assert px.std(0).min() > 0.05                     # real colour variation
        dominant = px.argmax(1)
        for ch in range(3):                               # red, green and blue regions
            assert (dominant == ch).mean() > 0.03, (ch, np.bincount(dominant, minlength=3))


def test_denoised_captures_come_nearer_the_clean_render(blender):
    """denoise on: OpenImageDenoise with its guides denoised together, deterministic, and nearer a
    many-sample render than the same samples without it."""
    bpy = blender
    scene_mod, cap = _modules()
    from auto3r.core.cameras import look_at
    from auto3r.core.metrics import psnr
    obj = scene_mod.build_default_object()
    center, _ = scene_mod.object_bounds(obj)
    shots = {}
    for samples, denoise in ((128, True), (8, False), (8, True)):
        with cap.BlenderCapturer(bpy.context.scene, cap.RenderSettings(resolution=48, samples=samples,
                                                                      denoise=denoise)) as c:
            cy = c.scene.cycles
            assert cy.use_denoising == denoise and (not denoise or cy.denoising_prefilter == "FAST")
            cam = c.camera(look_at(center + np.array([0.0, -4.5, 0.5]), center))
            shots[samples, denoise] = [c.capture(cam).composite((1, 1, 1)) for _ in range(2 if denoise else 1)]
    clean = shots[128, True][0]
    np.testing.assert_array_equal(*shots[8, True])
    assert psnr(shots[8, True][0], clean) > psnr(shots[8, False][0], clean) + 2


def test_render_settings_and_camera_errors(blender):
    bpy = blender
    _, cap = _modules()
    from auto3r.core.cameras import Camera, look_at
    with pytest.raises(ValueError, match="HDRI"):
        cap.RenderSettings(hdri="moon").validate()
    for name in cap.HDRI_NAMES:
        assert os.path.isfile(cap.hdri_path(name))
    c = cap.BlenderCapturer(bpy.context.scene, cap.RenderSettings(resolution=32, samples=1,
                                                                  hdri="studio"))
    c2w = look_at([0, -5, 0], [0, 0, 0])
    with pytest.raises(ValueError, match="square pixels"):
        c.capture(Camera(32, 32, 40.0, 44.0, 16, 16, c2w))
    with pytest.raises(ValueError, match="principal point"):
        c.capture(Camera(32, 32, 40.0, 40.0, 60, 16, c2w))
    # world: HDRI strength and rotation reach the render
    bpy.ops.mesh.primitive_uv_sphere_add(radius=1.0)
    cam = c.camera(c2w)
    lit = c.capture(cam)
    c.close()
    rotated = cap.BlenderCapturer(bpy.context.scene, cap.RenderSettings(
        resolution=32, samples=1, hdri="studio", hdri_rotation_deg=120.0)).capture(cam)
    dark = cap.BlenderCapturer(bpy.context.scene, cap.RenderSettings(
        resolution=32, samples=1, hdri="studio", hdri_strength=0.0)).capture(cam)
    m = lit.alpha > 0.99
    assert lit.rgb[m].mean() > 0.1
    assert np.abs(rotated.rgb[m] - lit.rgb[m]).mean() > 0.01
    assert dark.rgb[m].max() < 0.01
    np.testing.assert_array_equal(dark.alpha > 0.99, m)
    # camera inside / outside the bounding sphere
    center = np.array([1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="inside the object's bounding sphere"):
        check_outside(Camera.from_fov(look_at(center + [0.5, 0, 0], center), 8, 8, 50).center, center, 1.0)
    with pytest.raises(ValueError, match="further away"):
        check_outside(center + [0, 0, 0.99], center, 1.0)
    check_outside(center + [0, 0, 1.5], center, 1.0)


# --- import ---------------------------------------------------------------------------------

def _box(center=(1.0, 2.0, 3.0), extents=(1.0, 2.0, 3.0)):
    import trimesh
    box = trimesh.creation.box(extents=extents)
    box.apply_translation(center)
    return box


@pytest.mark.parametrize("ext", ["obj", "stl", "ply", "off"])
def test_import_mesh_formats(blender, tmp_path, ext):
    bpy = blender
    scene_mod, _ = _modules()
    path = tmp_path / f"box.{ext}"
    _box().export(path)
    obj = scene_mod.import_mesh(path)
    assert obj.type == "MESH"
    assert [o.name for o in bpy.context.scene.objects] == [obj.name]
    assert len(obj.data.vertices) >= 8 and len(obj.data.polygons) >= 6
    center, radius = scene_mod.object_bounds(obj)
    assert radius == pytest.approx(np.sqrt(0.5 ** 2 + 1 ** 2 + 1.5 ** 2), rel=1e-5)
    # OBJ is Y-up: Blender's importer turns (x, y, z) into (x, -z, y); STL/PLY/OFF keep axes
    expected = [1.0, -3.0, 2.0] if ext == "obj" else [1.0, 2.0, 3.0]
    np.testing.assert_allclose(center, expected, atol=1e-5)


def test_import_textured_obj(blender, tmp_path):
    scene_mod, _ = _modules()
    import trimesh
    from PIL import Image
    box = _box()
    rng = np.random.default_rng(0)
    tex = Image.fromarray((rng.uniform(size=(8, 8, 3)) * 255).astype(np.uint8))
    box.visual = trimesh.visual.TextureVisuals(uv=rng.uniform(size=(len(box.vertices), 2)), image=tex)
    box.export(tmp_path / "textured.obj")          # writes the .mtl and the .png beside it
    obj = scene_mod.import_mesh(tmp_path / "textured.obj")
    mat = obj.active_material
    assert mat is not None
    images = [n.image for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeTexImage"]
    assert images and images[0] is not None and images[0].size[0] == 8


def test_import_joins_meshes_and_drops_helpers(blender, tmp_path):
    bpy = blender
    scene_mod, _ = _modules()
    import trimesh
    sc = trimesh.Scene()
    sc.add_geometry(_box((0, 0, 0), (1, 1, 1)), node_name="a")
    sc.add_geometry(_box((3, 0, 0), (1, 1, 1)), node_name="b")
    path = tmp_path / "two.glb"
    sc.export(path)
    obj = scene_mod.import_mesh(path)
    objs = list(bpy.context.scene.objects)
    assert objs == [obj] and obj.type == "MESH"
    assert len(obj.data.vertices) >= 16
    center, radius = scene_mod.object_bounds(obj)
    assert radius == pytest.approx(np.sqrt(2.0 ** 2 + 0.5 ** 2 + 0.5 ** 2), rel=1e-5)
    # two OBJ objects in one file -> one joined mesh
    text = ("o first\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"
            "o second\nv 0 0 2\nv 1 0 2\nv 0 1 2\nf 4 5 6\n")
    (tmp_path / "two.obj").write_text(text)
    joined = scene_mod.import_mesh(tmp_path / "two.obj")
    assert len(joined.data.polygons) == 2
    assert [o for o in bpy.context.scene.objects if o.type == "MESH"] == [obj, joined]


def test_import_joins_meshes_under_an_empty(blender, tmp_path):
    """A glTF whose meshes hang under a transform node (an empty in Blender, as CAD exports have):
    one joined mesh, the empty gone, the parent's offset kept (it crashed before)."""
    bpy = blender
    scene_mod, _ = _modules()
    import trimesh
    sc = trimesh.Scene()
    sc.graph.update(frame_from="world", frame_to="group", matrix=trimesh.transformations.translation_matrix([0, 1, 0]))
    sc.add_geometry(_box((0, 0, 0), (1, 1, 1)), node_name="a", parent_node_name="group")
    sc.add_geometry(_box((3, 0, 0), (1, 1, 1)), node_name="b", parent_node_name="group")
    sc.export(tmp_path / "nested.glb")
    obj = scene_mod.import_mesh(tmp_path / "nested.glb")
    assert list(bpy.context.scene.objects) == [obj] and obj.type == "MESH" and len(obj.data.vertices) >= 16
    center, _ = scene_mod.object_bounds(obj)
    np.testing.assert_allclose(center, [1.5, 0.0, 1.0], atol=1e-5)   # glTF's +y up is Blender's +z


def test_import_errors(blender, tmp_path):
    bpy = blender
    scene_mod, _ = _modules()
    with pytest.raises(ValueError, match="not found"):
        scene_mod.import_mesh(tmp_path / "missing.obj")
    (tmp_path / "model.3ds").write_bytes(b"not really")
    with pytest.raises(ValueError, match=r"unsupported.*\.obj.*\.glb.*\.ply.*\.stl"):
        scene_mod.import_mesh(tmp_path / "model.3ds")
    (tmp_path / "nothing.obj").write_text("# no geometry at all\n")
    with pytest.raises(ValueError, match="no mesh|empty mesh"):
        scene_mod.import_mesh(tmp_path / "nothing.obj")
    (tmp_path / "points.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(ValueError, match="no mesh|empty mesh"):
        scene_mod.import_mesh(tmp_path / "points.obj")
    (tmp_path / "dot.obj").write_text("v 1 1 1\nv 1 1 1\nv 1 1 1\nf 1 2 3\n")
    with pytest.raises(ValueError, match="zero size|empty mesh|no mesh"):
        scene_mod.import_mesh(tmp_path / "dot.obj")
    (tmp_path / "broken.ply").write_text("this is not a ply file\n")
    with pytest.raises(ValueError, match="could not import 'broken.ply'"):
        scene_mod.import_mesh(tmp_path / "broken.ply")
    for name, text, match in (
            ("short.off", "OFF\n4 2 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 2\n", "'short.off' is cut short.*1 of 2 faces"),
            ("bad.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n", "face index out of range"),
            ("notoff.off", "ply\nformat ascii 1.0\n", "does not start with an OFF header")):
        (tmp_path / name).write_text(text)
        with pytest.raises(ValueError, match=match):
            scene_mod.import_mesh(tmp_path / name)
    # failed imports leave nothing behind
    assert len(bpy.context.scene.objects) == 0
    assert len(bpy.data.meshes) == 0
    # object_bounds on an empty mesh
    empty = bpy.data.objects.new("empty", bpy.data.meshes.new("empty"))
    bpy.context.scene.collection.objects.link(empty)
    with pytest.raises(ValueError, match="no vertices"):
        scene_mod.object_bounds(empty)
