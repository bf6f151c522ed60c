"""The Piper arm's core (no bpy): forward kinematics against piper_sdk, inverse kinematics round
trips and roll limits, collision-free planned trajectories within the joint, velocity and
acceleration limits (also in the SDK's 0.001-degree integers), mount and workspace errors, and
the robot settings' validation."""
from __future__ import annotations

import math

import numpy as np
import pytest

from auto3r.core.cameras import look_at
from auto3r.core.robot.collision import Obstacles
from auto3r.core.robot.ik import IKError, camera_roll, ik_solutions, nearest, solve_ik
from auto3r.core.robot.workspace import HOME, WorkspaceError, place_base, robot_candidates
from auto3r.core.robot.piper import (ACCELERATION_LIMIT, CHECK_POSE_FLANGE_MM, JOINT_MAX, JOINT_MIN,
                                     VELOCITY_LIMIT, CameraMount, MountError, camera_pose, flange_pose,
                                     from_sdk_units, matrix_from_rpy, rpy_from_matrix, to_sdk_units,
                                     within_limits)
from auto3r.core.robot.planning import PLAN_MARGIN, Planner, PlanningError, TrajectoryBuilder, limits, segment_free
from auto3r.core.scan.config import ConfigError, ScanConfig

MOUNT = CameraMount(15.0, -20.0, 30.0, 5.0, 10.0, 90.0)   # off-axis, tilted, turned: not the default

# the workspace of a robot scan of a 0.12 m object (radius 0.06) 0.3 m in front of the arm
OBJ_CENTER = np.zeros(3)
OBJ_HALF = np.array([0.05, 0.04, 0.035])
OBJ_RADIUS = 0.06
CAMERA_DISTANCE = 0.18


def _angle_deg(a, b) -> np.ndarray:
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip((a * b).sum(-1), -1.0, 1.0)))


def _candidates(n=24, **kw):
    args = dict(center=OBJ_CENTER, radius=OBJ_RADIUS, vert_min=-OBJ_HALF, vert_max=OBJ_HALF,
                camera_distance=CAMERA_DISTANCE, n_candidates=n, distance=0.3, height=0.0, mount=CameraMount())
    args.update(kw)
    return robot_candidates(**args)


@pytest.fixture(scope="module")
def workspace():
    poses, robot = _candidates()
    return poses, robot


# --- forward kinematics ----------------------------------------------------------------------

def test_fk_at_the_check_pose():
    T = flange_pose(np.zeros(6))
    np.testing.assert_allclose(T[:3, 3] * 1e3, [56.128, 0.0, 213.266], atol=1e-3)
    np.testing.assert_allclose(T[:3, 3] * 1e3, CHECK_POSE_FLANGE_MM, atol=1e-3)
    roll, pitch, yaw = np.degrees(rpy_from_matrix(T[:3, :3]))
    assert (roll, pitch, yaw) == pytest.approx((0.0, 85.0, 0.0), abs=1e-6)
    # batched and single agree; rpy round trip
    Q = np.zeros((3, 6))
    np.testing.assert_allclose(flange_pose(Q), np.broadcast_to(T, (3, 4, 4)), atol=0)
    np.testing.assert_allclose(matrix_from_rpy(*rpy_from_matrix(T[:3, :3])), T[:3, :3], atol=1e-12)


def test_fk_matches_piper_sdk():
    sdk = pytest.importorskip("piper_sdk")
    fk = sdk.C_PiperForwardKinematics()
    rng = np.random.default_rng(11)
    Q = rng.uniform(JOINT_MIN, JOINT_MAX, (250, 6))
    Q[:6] = np.where(np.eye(6, dtype=bool), JOINT_MAX, 0.0)     # each joint at a limit too
    ours = flange_pose(Q)
    for q, T in zip(Q, ours):
        x, y, z, rx, ry, rz = fk.CalFK([float(v) for v in q])[-1]
        np.testing.assert_allclose(T[:3, 3] * 1e3, [x, y, z], atol=0.01, rtol=0, err_msg=str(q))
        R = matrix_from_rpy(*np.radians([rx, ry, rz]))       # R = Rz Ry Rx
        np.testing.assert_allclose(T[:3, :3], R, atol=1e-6, rtol=0, err_msg=str(q))


def test_sdk_units_round_trip():
    rng = np.random.default_rng(2)
    Q = rng.uniform(JOINT_MIN, JOINT_MAX, (50, 6))
    ticks = to_sdk_units(Q)
    assert ticks.dtype.kind == "i"
    np.testing.assert_allclose(from_sdk_units(ticks), Q, atol=math.radians(0.0005) + 1e-12, rtol=0)
    assert to_sdk_units([math.radians(90.0)] * 6).tolist() == [90000] * 6


# --- inverse kinematics ----------------------------------------------------------------------

def test_ik_round_trip_on_random_reachable_poses():
    rng = np.random.default_rng(5)
    Q = rng.uniform(JOINT_MIN, JOINT_MAX, (80, 6))
    C = camera_pose(Q, MOUNT)
    sols, ok = ik_solutions(C[:, :3, 3], C[:, :3, 2], MOUNT, HOME)
    q, found = nearest(sols, ok, HOME)
    assert found.all(), f"{(~found).sum()} of {len(found)} reachable targets unsolved: {Q[~found]}"
    assert within_limits(q).all()
    got = camera_pose(q, MOUNT)
    assert np.linalg.norm(got[:, :3, 3] - C[:, :3, 3], axis=-1).max() < 1e-3
    assert _angle_deg(got[:, :3, 2], C[:, :3, 2]).max() < 0.5
    # every solution the mask calls valid is valid
    allp = camera_pose(sols[ok], MOUNT)
    tgt = np.broadcast_to(C[:, None], sols.shape[:2] + (4, 4))[ok]
    assert np.linalg.norm(allp[:, :3, 3] - tgt[:, :3, 3], axis=-1).max() < 1e-3
    assert _angle_deg(allp[:, :3, 2], tgt[:, :3, 2]).max() < 0.5
    assert within_limits(sols[ok]).all()


def test_solve_ik_round_trip_near_the_current_joints():
    rng = np.random.default_rng(6)
    for _ in range(8):
        q_true = rng.uniform(JOINT_MIN, JOINT_MAX)
        T = camera_pose(q_true, MOUNT)
        q_near = np.clip(q_true + rng.normal(0, 0.05, 6), JOINT_MIN, JOINT_MAX)
        q = solve_ik(T[:3, 3], T[:3, 2], q_near, MOUNT)
        assert within_limits(q)
        got = camera_pose(q, MOUNT)
        assert np.linalg.norm(got[:3, 3] - T[:3, 3]) < 1e-3
        assert _angle_deg(got[:3, 2], T[:3, 2]) < 0.5
        assert np.abs(q - q_near).max() < 0.5     # the branch next to the current joints


def test_camera_roll_of_an_upright_camera_is_zero():
    for eye in ([0.3, 0.2, 0.3], [0.1, -0.3, 0.05], [0.25, 0.0, 0.4]):
        c2w = look_at(np.array(eye), np.array([0.3, 0.0, 0.05]))
        assert abs(float(camera_roll(c2w))) < 1e-9
        tilt = np.eye(4)
        tilt[:3, :3] = matrix_from_rpy(0.0, 0.0, math.radians(20.0))   # about the optical axis (z)
        assert math.degrees(float(camera_roll(c2w @ tilt))) == pytest.approx(20.0, abs=1e-6)


@pytest.mark.parametrize("limit", [0.0, 30.0])
def test_roll_limit(workspace, limit):
    poses, robot = workspace
    Cb = np.array([robot.to_base(T) for T in poses])
    sols, ok = ik_solutions(Cb[:, :3, 3], Cb[:, :3, 2], robot.mount, HOME, roll_limit_deg=limit)
    q, found = nearest(sols, ok, HOME)
    assert found.sum() >= len(found) // 3, f"only {found.sum()} of {len(found)} poses solved at roll {limit}"
    roll = np.degrees(np.abs(camera_roll(camera_pose(sols[ok], robot.mount))))
    assert roll.max() <= max(limit, 0.0) + 0.5, roll.max()
    got = camera_pose(q[found], robot.mount)
    assert np.linalg.norm(got[:, :3, 3] - Cb[found, :3, 3], axis=-1).max() < 1e-3
    assert _angle_deg(got[:, :3, 2], Cb[found, :3, 2]).max() < 0.5
    # the public solver keeps the same range
    i = int(np.flatnonzero(found)[0])
    q1 = solve_ik(Cb[i, :3, 3], Cb[i, :3, 2], HOME, robot.mount, roll_limit_deg=limit)
    assert math.degrees(abs(float(camera_roll(camera_pose(q1, robot.mount))))) <= limit + 0.5


def test_ik_error_for_an_unreachable_pose():
    with pytest.raises(IKError) as e:
        solve_ik(np.array([1.5, 0.0, 0.2]), np.array([1.0, 0.0, 0.0]))
    msg = str(e.value)
    assert "out of the arm's reach" in msg and "1500" in msg and "mm" in msg, msg
    assert isinstance(e.value, ValueError)


# --- planning --------------------------------------------------------------------------------

def test_limits_scale_with_speed():
    v, a = limits(0.5)
    np.testing.assert_allclose(v, VELOCITY_LIMIT * 0.5 * PLAN_MARGIN)
    np.testing.assert_allclose(a, ACCELERATION_LIMIT * 0.5 * PLAN_MARGIN)


def _colliding_pairs(robot) -> list[tuple[int, int]]:
    J, n = robot.joints, len(robot.joints)
    return [(i, j) for i in range(n) for j in range(i + 1, n)
            if not segment_free(J[i], J[j], robot.obstacles, robot.mount)]


def _check_trajectory(traj, robot, speed):
    obstacles, mount = robot.obstacles, robot.mount
    q, dt = np.asarray(traj.joints), traj.dt
    assert q.ndim == 2 and q.shape[1] == 6 and len(q) > 10
    # joint limits, in radians and in the SDK's integers (what the replay compares)
    assert within_limits(q).all()
    ticks = to_sdk_units(q)
    assert (ticks >= to_sdk_units(JOINT_MIN)).all() and (ticks <= to_sdk_units(JOINT_MAX)).all()
    # velocity and acceleration on the sample grid, before and after rounding to SDK units
    for label, path in (("radians", q), ("SDK units", from_sdk_units(ticks))):
        v = np.abs(np.diff(path, axis=0)) / dt
        a = np.abs(np.diff(path, 2, axis=0)) / dt ** 2
        assert (v <= VELOCITY_LIMIT * speed).all(), (label, (v / (VELOCITY_LIMIT * speed)).max())
        assert (a <= ACCELERATION_LIMIT * speed).all(), (label, (a / (ACCELERATION_LIMIT * speed)).max())
    # collision-free at every sample and densely between them
    assert obstacles.clearance(q, mount).min() >= 0.0
    s = np.linspace(0.0, 1.0, 9)[1:-1, None, None]
    dense = (q[:-1][None] + s * (q[1:] - q[:-1])[None]).reshape(-1, 6)
    assert obstacles.clearance(dense, mount).min() >= 0.0
    # every capture lies on a sample, with the camera pose of that sample's joints
    for c in traj.captures:
        k = c.time / dt
        assert abs(k - round(k)) < 1e-6, (c.name, c.time)
        k = int(round(k))
        assert 0 <= k < len(q)
        np.testing.assert_array_equal(c.joints, q[k])
        np.testing.assert_allclose(c.camera_base, camera_pose(q[k], mount), atol=1e-12)
    # the moves: in order, on the timeline, each as long as its motion
    starts = [m.start for m in traj.moves]
    assert starts == sorted(starts) and traj.moves[-1].start + traj.moves[-1].duration <= traj.duration + 1e-9


def _roadmap_planner(robot, speed) -> Planner:
    """The planner a robot scan uses: the rest pose and every candidate as roadmap nodes."""
    return Planner(robot.obstacles, robot.mount, speed, robot.roll_limit_deg,
                   nodes=np.concatenate([robot.home[None], robot.joints]))


def _visit(builder, planner, robot, idx, name, path_capture=False):
    """Plan a move to candidate ``idx`` and capture there; True when the straight line collided."""
    J = robot.joints
    straight = segment_free(builder.q, J[idx], robot.obstacles, robot.mount)
    move = planner.plan(builder.q, J[idx])
    assert (move.waypoints == 2) if straight else (move.waypoints > 2)
    np.testing.assert_allclose(move.segments[0].q0, builder.q, atol=1e-12)
    np.testing.assert_allclose(move.end, J[idx], atol=1e-12)
    builder.add_move(move, name)
    if path_capture:     # a capture while moving (path mode): a few samples before the view
        builder.capture(name + "_path", 4)
    builder.capture_here(name)
    return not straight


@pytest.mark.parametrize("speed", [0.2, 0.5, 1.0])
def test_planned_trajectory_is_collision_free_and_within_limits(workspace, speed):
    poses, robot = workspace
    J = robot.joints
    assert len(J) >= 12 and robot.obstacles.free(J, robot.mount).all()
    pairs = _colliding_pairs(robot)
    assert pairs, "no candidate pair whose straight joint move collides: the detour goes unexercised"
    planner = _roadmap_planner(robot, speed)
    rng = np.random.default_rng(3)
    # random candidates, then both ends of colliding pairs back to back (the detour)
    order = [int(i) for i in rng.permutation(len(J))[:6]]
    for i, j in pairs[:3]:
        order += [i, j]
    order = [v for k, v in enumerate(order) if not (k and order[k - 1] == v)]
    builder = TrajectoryBuilder(robot.home, robot.mount, robot.base_world)
    detours = sum(_visit(builder, planner, robot, idx, f"cand_{idx:03d}_{k}", k % 3 == 2)
                  for k, idx in enumerate(order))
    assert detours >= 1
    traj = builder.build()
    assert len(traj.moves) == len(order) and any(m.waypoints > 2 for m in traj.moves)
    assert len(traj.captures) == len(order) + len(order[2::3])
    _check_trajectory(traj, robot, speed)
    i, j = pairs[0]
    assert planner.move_time(J[i], J[j]) == pytest.approx(planner.plan(J[i], J[j]).duration)
    assert planner.move_time(J[i], J[j]) > planner.straight_time(J[i], J[j])


def test_arc_detours_are_collision_free_and_within_limits(workspace):
    """Without roadmap nodes a colliding straight move detours on arcs around the object."""
    _, robot = workspace
    speed = 0.5
    roadmap, arcs = _roadmap_planner(robot, speed), Planner(robot.obstacles, robot.mount, speed)
    builder = TrajectoryBuilder(robot.home, robot.mount, robot.base_world)
    taken = 0
    for i, j in _colliding_pairs(robot):
        try:
            move = arcs.plan(robot.joints[i], robot.joints[j])
        except PlanningError:
            continue
        assert move.waypoints > 2
        _visit(builder, roadmap, robot, i, f"cand_{i:03d}")
        builder.add_move(move, f"cand_{j:03d}")
        builder.capture_here(f"cand_{j:03d}")
        taken += 1
        if taken == 2:
            break
    assert taken >= 1, "no colliding pair has an arc detour"
    _check_trajectory(builder.build(), robot, speed)


def test_planning_refuses_a_pose_in_collision(workspace):
    _, robot = workspace
    planner = Planner(robot.obstacles, robot.mount, 0.5)
    rng = np.random.default_rng(4)
    Q = rng.uniform(JOINT_MIN, JOINT_MAX, (200, 6))
    bad = Q[~robot.obstacles.free(Q, robot.mount)][0]      # e.g. a link through the table
    with pytest.raises(PlanningError, match="goal pose touches"):
        planner.plan(robot.joints[0], bad)
    with pytest.raises(PlanningError, match="start pose touches"):
        planner.plan(bad, robot.joints[0])
    assert planner.move_time(robot.joints[0], bad) == math.inf


# --- the mount -------------------------------------------------------------------------------

def test_mount_parse_and_default():
    m = CameraMount.parse("1, 2 3 4 5 6")
    assert (m.x_mm, m.y_mm, m.z_mm, m.roll_deg, m.pitch_deg, m.yaw_deg) == (1, 2, 3, 4, 5, 6)
    assert CameraMount.parse(str(MOUNT)) == MOUNT
    assert CameraMount.parse("0 0 10") == CameraMount()
    assert CameraMount().check() == CameraMount()
    np.testing.assert_allclose(CameraMount().matrix[:3, 3], [0, 0, 0.01])


@pytest.mark.parametrize("text, fragment", [
    ("0 0 -5 0 0 0", "inside the flange"),
    ("0 0 0", "inside the flange"),
    ("0 0 20 0 180 0", "points the camera back"),
    ("0 0 20 120 0 0", "points the camera back"),
    ("0 0 400", "within 300 mm"),
])
def test_mount_errors(text, fragment):
    with pytest.raises(MountError) as e:
        CameraMount.parse(text).check()
    assert fragment in str(e.value), str(e.value)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("text", ["a b c", "0 0 10 0 0 0 7", "0 0 nan", "10 mm"])
def test_mount_parse_errors(text):
    with pytest.raises(MountError) as e:
        CameraMount.parse(text)
    msg = str(e.value)
    assert "x y z roll pitch yaw" in msg and repr(text) in msg, msg


# --- the workspace ---------------------------------------------------------------------------

def test_workspace_candidates(workspace):
    poses, robot = workspace
    assert len(poses) == len(robot.joints) <= 24 and robot.reachable >= len(poses)
    assert robot.lattice > robot.reachable
    for T, q in zip(poses, robot.joints):   # the scene pose is the base frame's camera pose, placed
        np.testing.assert_allclose(T, robot.base_world @ camera_pose(q, robot.mount), atol=1e-12)
        # the camera looks at the object's centre
        np.testing.assert_allclose(_angle_deg(T[:3, 2], OBJ_CENTER - T[:3, 3]), 0.0, atol=0.5)
    assert within_limits(robot.joints).all() and robot.obstacles.free(robot.joints, robot.mount).all()
    # the base is 0.3 m behind the object's centre along x, the object on the table
    np.testing.assert_allclose(robot.base_world[:3, 3], [-0.3, 0.0, -OBJ_HALF[2]], atol=1e-12)
    assert robot.box_min[2] == pytest.approx(0.0, abs=1e-12)
    assert isinstance(robot.obstacles, Obstacles)


@pytest.mark.parametrize("kw, fragments", [
    ({"radius": 0.25}, ["too large", "0.2 m radius"]),
    ({"distance": 1.5}, ["out of reach", "1500 mm"]),
    ({"height": -0.05}, ["into the table", "50 mm"]),
    ({"distance": 0.05}, ["overlaps", "base"]),
    ({"distance": float("nan")}, ["finite"]),
])
def test_workspace_errors(kw, fragments):
    with pytest.raises(WorkspaceError) as e:
        _candidates(n=8, **kw)
    msg = str(e.value)
    assert all(f in msg for f in fragments), msg
    assert "\n" not in msg and isinstance(e.value, ValueError)


def test_workspace_mount_checked_first():
    with pytest.raises(MountError, match="inside the flange"):
        _candidates(n=8, mount=CameraMount(0, 0, -5))


def test_place_base():
    T = place_base([0.1, 0.2, 0.5], [0.0, 0.1, 0.4], [0.2, 0.3, 0.6], 0.35, 0.05)
    np.testing.assert_allclose(T[:3, 3], [0.1 - 0.35, 0.2, 0.4 - 0.05])
    np.testing.assert_allclose(T[:3, :3], np.eye(3))


# --- the settings ----------------------------------------------------------------------------

def test_robot_settings_validate():
    ScanConfig(layout="robot", travel=3.0, robot_budget=60.0, path_frames=2, robot_roll=0.0,
               robot_mount="10 0 25 0 -10 90").validate()


@pytest.mark.parametrize("kw", [{"travel": 2.0}, {"robot_budget": 30.0}, {"path_frames": 2}])
def test_robot_only_settings_need_the_robot_layout(kw):
    with pytest.raises(ConfigError) as e:
        ScanConfig(**kw).validate()
    assert "layout" in e.value.settings and "layout" in str(e.value) and "robot" in str(e.value)
    assert e.value.render({"layout": "--layout"}).count("--layout") == 1


@pytest.mark.parametrize("mount, fragment", [("0 0 -5 0 0 0", "inside the flange"),
                                              ("x y z", "x y z roll pitch yaw"),
                                              ("0 0 20 0 180 0", "points the camera back")])
def test_bad_robot_mount_setting(mount, fragment):
    with pytest.raises(ConfigError) as e:
        ScanConfig(layout="robot", robot_mount=mount).validate()
    assert e.value.settings[0] == "robot_mount" and fragment in str(e.value), str(e.value)
    assert str(e.value).startswith("robot_mount")


@pytest.mark.parametrize("kw, setting", [({"robot_speed": 0.0}, "robot_speed"), ({"robot_speed": 1.5}, "robot_speed"),
                                         ({"robot_roll": 200.0}, "robot_roll"),
                                         ({"robot_distance": 0.0}, "robot_distance"),
                                         ({"travel": -1.0}, "travel"), ({"path_frames": 20}, "path_frames"),
                                         ({"robot_speed": float("nan")}, "robot_speed")])
def test_bad_robot_numbers(kw, setting):
    with pytest.raises(ConfigError) as e:
        ScanConfig(layout="robot", **kw).validate()
    assert setting in e.value.settings and setting in str(e.value), str(e.value)


def test_path_mode_needs_active_mode():
    with pytest.raises(ConfigError) as e:
        ScanConfig(layout="robot", mode="fixed", path_frames=2).validate()
    assert "mode" in e.value.settings
