"""The Piper rig in Blender (real bpy): the bones reproduce the DH chain, the D435 follows the mount,
limits clamp, an animated trajectory replays its captures, user link meshes ride their URDF frames."""
from __future__ import annotations

import numpy as np
import pytest

from auto3r.core.cameras import Camera
from auto3r.core.robot.collision import LINKS, link_segments
from auto3r.core.robot.piper import JOINT_MAX, JOINT_MIN, CameraMount, camera_pose, link_frames
from auto3r.core.robot.trajectory import RobotCapture, Trajectory

pytestmark = pytest.mark.blender

MOUNT = CameraMount(5.0, -30.0, 25.0, 10.0, -15.0, 90.0)


def _rr():
    from auto3r.auto3r_addon import robot_rig
    return robot_rig


def _base_world() -> np.ndarray:
    c, s = np.cos(0.7), np.sin(0.7)
    m = np.eye(4)
    m[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    m[:3, 3] = (0.3, -0.2, 0.75)
    return m


def _random_joints(rng, n=None) -> np.ndarray:
    return rng.uniform(JOINT_MIN, JOINT_MAX, size=None if n is None else (n, 6))


def _close_frames(a, b, tol=1e-5):
    """Same rigid frames: translations within ``tol`` m, rotations within ``tol`` rad."""
    a, b = np.asarray(a), np.asarray(b)
    np.testing.assert_allclose(a[..., :3, 3], b[..., :3, 3], atol=tol, rtol=0)
    np.testing.assert_allclose(a[..., :3, :3], b[..., :3, :3], atol=tol, rtol=0)


def _world(obj) -> np.ndarray:
    return np.array(obj.matrix_world, np.float64)


def _world_vertices(obj) -> np.ndarray:
    co = np.empty(len(obj.data.vertices) * 3)
    obj.data.vertices.foreach_get("co", co)
    mw = _world(obj)
    return co.reshape(-1, 3) @ mw[:3, :3].T + mw[:3, 3]


def _segment_distance(p, a, b) -> np.ndarray:
    ab = b - a
    t = np.clip((p - a) @ ab / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)


def test_rig_builds(blender):
    rr = _rr()
    rig = rr.build_rig()
    arm = blender.data.objects[rig.armature]
    assert arm.type == "ARMATURE" and [b.name for b in arm.data.bones] == list(rr.BONES)
    assert [b.parent.name if b.parent else None for b in arm.data.bones] == [None] + list(rr.BONES[:-1])
    assert rig.collection == rr.COLLECTION and rig.collection in blender.context.scene.collection.children
    cam = blender.data.objects[rig.camera]
    assert cam.type == "CAMERA" and cam.name == "Piper_D435" and cam.parent_bone == "link6"
    assert cam.data.clip_start == pytest.approx(0.01)
    assert set(rig.links) == set(rr.URDF_LINKS) and rig.missing_links == []
    for i, bone in enumerate(rr.BONES):
        con = arm.pose.bones[bone].constraints["Joint limit"]
        assert con.type == "LIMIT_ROTATION" and con.owner_space == "LOCAL"
        assert (con.min_z, con.max_z) == pytest.approx((JOINT_MIN[i], JOINT_MAX[i]), abs=1e-6)
        assert tuple(arm.pose.bones[bone].lock_rotation) == (True, True, False)
    # the D435 colour intrinsics, read back the way a capture reads a Blender camera
    back = Camera.from_blender(np.eye(4), cam.data.lens, cam.data.sensor_width, 640, 480, cam.data.sensor_height,
                               cam.data.sensor_fit, cam.data.shift_x, cam.data.shift_y)
    assert (back.fx, back.cx, back.cy) == pytest.approx((611.5, 314.3, 237.8), abs=1e-3)


def test_custom_intrinsics(blender):
    rr = _rr()
    intr = Camera(848, 636, 600.0, 600.0, 430.2, 310.7)
    rig = rr.build_rig(camera=intr)
    cam = blender.data.objects[rig.camera].data
    back = Camera.from_blender(np.eye(4), cam.lens, cam.sensor_width, 848, 636, cam.sensor_height,
                               cam.sensor_fit, cam.shift_x, cam.shift_y)
    assert (back.fx, back.cx, back.cy) == pytest.approx((600.0, 430.2, 310.7), abs=1e-3)
    assert rr.rig_camera(rig).K == pytest.approx(intr.K)


def test_bones_reproduce_the_dh_chain(blender):
    rr = _rr()
    base = _base_world()
    rig = rr.build_rig(base_world=base, mount=MOUNT)
    rng = np.random.default_rng(3)
    for q in _random_joints(rng, 8):
        rr.set_joints(rig, q)
        _close_frames(rr.evaluated_bone_frames(rig), base @ link_frames(q))
        np.testing.assert_allclose(rr.evaluated_joints(rig), q, atol=1e-5, rtol=0)
        _close_frames(rr.camera_world(rig), base @ camera_pose(q, MOUNT))


def test_procedural_links_follow_the_capsules(blender):
    rr = _rr()
    base = _base_world()
    rig = rr.build_rig(base_world=base, mount=MOUNT)
    q = _random_joints(np.random.default_rng(4))
    rr.set_joints(rig, q)
    starts, ends, radii = link_segments(q, MOUNT)
    s_w = starts @ base[:3, :3].T + base[:3, 3]
    e_w = ends @ base[:3, :3].T + base[:3, 3]
    for k, (label, frame, _) in enumerate(LINKS):
        obj = blender.data.objects[f"Piper_{label}"]
        assert obj.name in rig.links[rr.URDF_LINKS[frame]]
        v = _world_vertices(obj)
        if label == "camera":   # the D435 box, 90 x 25 x 25 mm about the camera centre
            c2w = base @ camera_pose(q, MOUNT)
            local = (v - c2w[:3, 3]) @ c2w[:3, :3]
            np.testing.assert_allclose(np.abs(local), np.broadcast_to([0.045, 0.0125, 0.0125], local.shape),
                                       atol=1e-5)
        else:                   # every vertex lies on the capsule's surface
            np.testing.assert_allclose(_segment_distance(v, s_w[k], e_w[k]), radii[k], atol=1e-5)
        # convex and facing outward: every face's normal points away from the centre
        n = len(obj.data.polygons)
        normals, centres = np.empty(3 * n), np.empty(3 * n)
        obj.data.polygons.foreach_get("normal", normals)
        obj.data.polygons.foreach_get("center", centres)
        co = np.empty(3 * len(obj.data.vertices))
        obj.data.vertices.foreach_get("co", co)
        out = ((centres.reshape(-1, 3) - co.reshape(-1, 3).mean(0)) * normals.reshape(-1, 3)).sum(1)
        assert (out > 0).all(), label


def test_limit_rotation_clamps(blender):
    rr = _rr()
    rig = rr.build_rig()
    q = np.array([3.0, -0.4, 0.5, 1.0, -1.5, 2.5])
    rr.set_joints(rig, q)
    np.testing.assert_allclose(rr.evaluated_joints(rig), np.clip(q, JOINT_MIN, JOINT_MAX), atol=1e-5)
    assert rr.evaluated_joints(rig)[3] == pytest.approx(1.0, abs=1e-5)   # within limits: untouched


def _trajectory(rng, base, mount, seconds=1.0) -> Trajectory:
    """Smooth cosine blends between three random poses, a capture at each pose and one mid-way."""
    poses = _random_joints(rng, 3)
    n = int(seconds * 50)
    t = 0.5 - 0.5 * np.cos(np.pi * np.linspace(0.0, 1.0, n))[:, None]
    joints = np.concatenate([poses[0] + t * (poses[1] - poses[0]), poses[1] + t[1:] * (poses[2] - poses[1])])
    dt = 1.0 / 50
    captures = [RobotCapture(i * dt, f"cand_{k:03d}", joints[i].copy(), camera_pose(joints[i], mount))
                for k, i in enumerate((0, n // 2 + 3, len(joints) - 1))]
    return Trajectory(dt=dt, joints=joints, captures=captures, mount=mount, base_world=base)


def test_animation_replays_the_captures(blender):
    rr = _rr()
    base = _base_world()
    rig = rr.build_rig(base_world=base, mount=MOUNT)
    traj = _trajectory(np.random.default_rng(5), base, MOUNT)
    frames = rr.animate(rig, traj)
    scene = blender.context.scene
    assert scene.render.fps / scene.render.fps_base == pytest.approx(50.0)
    assert (scene.frame_start, scene.frame_end) == (1, len(traj.joints))
    assert frames == [round(c.time / traj.dt) + 1 for c in traj.captures]
    markers = {m.name: m.frame for m in scene.timeline_markers}
    assert markers == {c.name: f for c, f in zip(traj.captures, frames)}
    for cap in traj.captures:
        scene.frame_set(markers[cap.name])
        np.testing.assert_allclose(rr.evaluated_joints(rig), cap.joints, atol=1e-5, rtol=0)
        _close_frames(rr.camera_world(rig), base @ cap.camera_base)
    # every sample sits at its own frame, the path passes through every camera centre
    for i in (7, 33, 61):
        scene.frame_set(1 + i)
        np.testing.assert_allclose(rr.evaluated_joints(rig), traj.joints[i], atol=1e-5, rtol=0)
    scene.frame_set(1 + 20, subframe=0.5)   # LINEAR keys: half-way between two samples
    np.testing.assert_allclose(rr.evaluated_joints(rig), (traj.joints[20] + traj.joints[21]) / 2, atol=1e-5)
    path = blender.data.objects[rig.camera_path]
    pts = np.empty(len(traj.joints) * 4)
    path.data.splines[0].points.foreach_get("co", pts)
    centres = (base @ camera_pose(traj.joints, MOUNT))[:, :3, 3]
    np.testing.assert_allclose(pts.reshape(-1, 4)[:, :3], centres, atol=1e-5)
    assert path.data.bevel_depth > 0
    # animating again replaces the action, the markers and the path
    rr.animate(rig, traj)
    assert len(scene.timeline_markers) == len(traj.captures)
    assert [a.name for a in blender.data.actions] == ["Piper_Action"]
    assert "Piper_CameraPath.001" not in blender.data.objects


def test_animate_checks_the_plan_matches_the_rig(blender):
    rr = _rr()
    rig = rr.build_rig(base_world=_base_world(), mount=MOUNT)
    traj = _trajectory(np.random.default_rng(6), _base_world(), CameraMount())
    with pytest.raises(ValueError, match="mount"):
        rr.animate(rig, traj)
    traj = _trajectory(np.random.default_rng(6), np.eye(4), MOUNT)
    with pytest.raises(ValueError, match="base"):
        rr.animate(rig, traj)


def test_rebuilding_leaves_one_rig(blender):
    rr = _rr()
    rr.build_rig(base_world=_base_world(), mount=MOUNT)
    n_objects, n_meshes = len(blender.data.objects), len(blender.data.meshes)
    n_materials = len(blender.data.materials)
    rig = rr.build_rig(mount=MOUNT)
    assert (len(blender.data.objects), len(blender.data.meshes)) == (n_objects, n_meshes)
    rr.animate(rig, _trajectory(np.random.default_rng(2), np.eye(4), MOUNT))
    rig = rr.build_rig(mount=MOUNT)   # the animation's action, path and markers go too
    assert (len(blender.data.objects), len(blender.data.meshes)) == (n_objects, n_meshes)
    assert not blender.data.actions and not blender.context.scene.timeline_markers
    assert len(blender.data.materials) == n_materials + 2   # the path's and the captures' colours, once
    assert len(blender.data.armatures) == 1 and rig.armature == "Piper"
    assert not [o.name for o in blender.data.objects if "." in o.name]
    _close_frames(np.array(blender.data.objects[rig.armature].matrix_world), np.eye(4))
    # another name is another rig in the same collection
    other = rr.build_rig(name="Piper2")
    assert len(blender.data.armatures) == 2 and other.collection == rig.collection


def _xyz(p) -> str:
    return " ".join(f"{float(x):.9g}" for x in p)


def _write_box(path, lo, hi, kind):
    """A closed box mesh as ASCII STL or OBJ (no normals: importers recompute them)."""
    c = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    if kind == "stl":
        lines = ["solid box"]
        for a, b, cc, d in quads:
            for tri in ((a, b, cc), (a, cc, d)):
                lines += ["facet normal 0 0 0", "outer loop", *(f"vertex {_xyz(c[i])}" for i in tri),
                          "endloop", "endfacet"]
        lines.append("endsolid box")
    else:
        lines = [f"v {_xyz(p)}" for p in c] + [f"f {' '.join(str(i + 1) for i in q)}" for q in quads]
    path.write_text("\n".join(lines) + "\n")


def test_user_link_meshes(blender, tmp_path):
    rr = _rr()
    boxes = {"base_link": ((-0.05, -0.05, 0.0), (0.05, 0.05, 0.1)),
             "link1": ((-0.04, -0.03, -0.02), (0.04, 0.03, 0.06)),
             "link2": ((0.0, -0.02, -0.03), (0.28, 0.02, 0.05))}
    _write_box(tmp_path / "base_link.STL", *boxes["base_link"], "stl")
    _write_box(tmp_path / "link1.stl", *boxes["link1"], "stl")
    _write_box(tmp_path / "Link2.OBJ", *boxes["link2"], "obj")
    (tmp_path / "link3.dae").write_text("not a mesh we read")
    base = _base_world()
    rig = rr.build_rig(base_world=base, mount=MOUNT, links_folder=str(tmp_path))
    assert rig.missing_links == ["link3", "link4", "link5", "link6"]
    assert rig.links["base_link"] == ["Piper_base_link"] and rig.links["link2"] == ["Piper_link2"]
    # procedural geometry for the rest, none for the links given
    for label in ("elbow", "forearm", "wrist", "camera"):
        assert f"Piper_{label}" in blender.data.objects
    for label in ("base", "shoulder", "upper_arm"):
        assert f"Piper_{label}" not in blender.data.objects
    C = rr.urdf_from_dh()
    rng = np.random.default_rng(7)
    for q in [np.zeros(6)] + list(_random_joints(rng, 4)):
        rr.set_joints(rig, q)
        urdf, dh = rr.urdf_link_frames(q), link_frames(q)
        for i, link in enumerate(("base_link", "link1", "link2")):
            obj = blender.data.objects[f"Piper_{link}"]
            _close_frames(_world(obj), base @ dh[i] @ C[i])
            _close_frames(_world(obj), base @ urdf[i], tol=5e-4)   # the URDF's rpy are rounded to 1e-4
            # the file's own coordinates, no axis conversion
            co = np.empty(len(obj.data.vertices) * 3)
            obj.data.vertices.foreach_get("co", co)
            co = co.reshape(-1, 3)
            np.testing.assert_allclose([co.min(0), co.max(0)], boxes[link], atol=1e-6)


def test_urdf_frames_match_the_dh_chain():
    """URDF link frame i and DH frame i turn about the same axis: C_i is constant in q."""
    from auto3r.core.robot.piper import flange_pose
    rr = pytest.importorskip("auto3r.auto3r_addon.robot_rig")
    C = rr.urdf_from_dh()
    for q in _random_joints(np.random.default_rng(8), 50):
        _close_frames(link_frames(q) @ C, rr.urdf_link_frames(q), tol=5e-4)
    np.testing.assert_allclose(C[:, :3, :3], np.broadcast_to(np.eye(3), (7, 3, 3)), atol=2e-4)
    flange = rr.urdf_link_frames(np.zeros(6))[6]
    assert np.linalg.norm(flange[:3, 3] - flange_pose(np.zeros(6))[:3, 3]) < 1e-4


def test_links_folder_without_links(blender, tmp_path):
    rr = _rr()
    (tmp_path / "gripper.STL").write_text("solid x\nendsolid x\n")
    with pytest.raises(ValueError, match=r"base_link, link1, link2, link3, link4, link5, link6"):
        rr.build_rig(links_folder=str(tmp_path))
    with pytest.raises(ValueError, match="not a folder"):
        rr.build_rig(links_folder=str(tmp_path / "nowhere"))
    assert rr.COLLECTION not in blender.data.collections   # nothing half-built


def test_long_animation_is_quick(blender):
    import time
    rr = _rr()
    rig = rr.build_rig()
    rng = np.random.default_rng(10)
    t = 0.5 - 0.5 * np.cos(np.linspace(0.0, 40 * np.pi, 15000))[:, None]   # 5 minutes at 50 Hz
    a, b = _random_joints(rng, 2)
    traj = Trajectory(joints=a + t * (b - a))
    start = time.perf_counter()
    rr.animate(rig, traj)
    assert time.perf_counter() - start < 2.0
    blender.context.scene.frame_set(12346)
    np.testing.assert_allclose(rr.evaluated_joints(rig), traj.joints[12345], atol=1e-5)


def test_link_mesh_without_faces(blender, tmp_path):
    rr = _rr()
    (tmp_path / "link1.stl").write_text("solid x\nendsolid x\n")
    with pytest.raises(ValueError, match="link1.stl"):
        rr.build_rig(links_folder=str(tmp_path))
    assert not [o for o in blender.data.objects if o.get(rr.TAG)] and not blender.data.armatures


def test_workbench_render(blender, tmp_path):
    from PIL import Image
    rr = _rr()
    base = _base_world()
    rig = rr.build_rig(base_world=base, mount=MOUNT)
    traj = _trajectory(np.random.default_rng(9), base, MOUNT)
    rr.animate(rig, traj)
    blender.context.scene.frame_set(30)
    scene = blender.context.scene
    engine, n_objects = scene.render.engine, len(blender.data.objects)
    out = rr.render_rig_workbench(tmp_path / "rig.png", resolution=(160, 120))
    assert out.stat().st_size > 0
    img = Image.open(out)
    assert img.size == (160, 120)
    px = np.asarray(img.convert("RGB"), np.float64)
    assert px.reshape(-1, 3).std(0).max() > 10   # something was drawn, not a flat background
    assert scene.render.engine == engine and len(blender.data.objects) == n_objects
