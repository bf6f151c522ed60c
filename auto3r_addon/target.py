"""The panel's scan target: checks, candidate placement, and the ScanSetup of the placed cameras.

Candidate cameras are camera objects the artist may move; those left where Place Candidates put
them use their exact layout poses (Blender stores matrices in float32), so a panel scan sees the
very cameras an API scan computes for the same object and settings.

The Robot Arm layout is different: each candidate is a pose of the Piper arm (its joints were
solved for it), so the cameras cannot be moved by hand. Place Candidates computes the robot setup
through core (:meth:`ScanSetup.around`, the capture's D435 camera), builds the rig at its rest
pose, and keeps the whole setup on the candidate collection (``auto3r_robot_setup``, JSON of
:meth:`ScanSetup.state`) with what it was computed from (``auto3r_robot_key``: the object's
geometry, the camera model and the settings). The scan uses exactly that setup; a changed key
places the candidates again, a camera moved or deleted by hand is an error.
"""
from __future__ import annotations

import json
import math
from collections.abc import Callable

import bpy
import numpy as np

from ..core.cameras import Camera, look_at, opencv_from_opengl
from ..core.scan.config import Layout, ScanConfig
from ..core.viewpoints import candidate_directions
from ..core.scan.setup import ScanSetup, SetupError
from . import candidates as C
from .scene import object_geometry

ROBOT_SETUP = "auto3r_robot_setup"     # candidate collection: JSON of the robot ScanSetup's state()
ROBOT_KEY = "auto3r_robot_key"         # ... and of what it was computed from
ROBOT_FIELDS = ("robot_distance", "robot_height", "robot_mount", "robot_roll", "robot_speed")


class TargetError(RuntimeError):
    """The target cannot be scanned as it is; the message says what to do."""


def check_target(obj) -> None:
    """TargetError unless ``obj`` is a mesh object with a surface."""
    if obj is None:
        raise TargetError("no target: select a mesh object (or set Target in the Auto3R panel)")
    if obj.type != 'MESH':
        raise TargetError(f"{obj.name!r} is a {obj.type.lower()} object, not a mesh; select a mesh object")
    try:
        object_geometry(obj)
    except ValueError as e:
        raise TargetError(str(e)) from None
    if len(obj.data.polygons) == 0:
        raise TargetError(f"{obj.name!r} has no faces (points or wires only); a scan needs a surface mesh")


def place_candidates(scene, obj, config: ScanConfig, links_folder: str | None = None) -> list:
    """Candidate cameras around ``obj`` (replacing any previous ones); returns the camera objects.
    With the Robot Arm layout: the poses the arm reaches, and the rig (``links_folder``: the
    user's piper_description meshes, None: capsules). Nothing is replaced when it raises."""
    check_target(obj)
    geom = object_geometry(obj)
    if config.layout is Layout.ROBOT:
        return _place_robot(scene, obj, geom, config, links_folder)
    distance = config.distance or C.auto_distance(geom.radius)
    if distance <= geom.radius:
        raise TargetError(f"candidate radius {distance:.3g} is inside the object (bounding radius "
                          f"{geom.radius:.3g}); use a larger radius or Auto")
    # the layout's cameras: the candidates, or in fixed mode the views themselves (as the API's scan)
    objs = C.place(scene, geom.center, distance, config.pool_size, config.layout, object_radius=geom.radius,
                   plan=config.plan_size)
    bpy.data.collections[C.COLLECTION]["auto3r_target"] = obj.name
    C.clear_robot(keep_animated=True)     # a rest-pose rig belonged to robot candidates
    _set_report(scene, "")
    return objs


# --- the Robot Arm layout --------------------------------------------------------------------------

def robot_camera(config: ScanConfig) -> Callable[[np.ndarray], Camera]:
    """The capture's camera model for ``config`` (what ``CaptureStage.camera`` gives: the D435's
    4:3 intrinsics at the resolution) without building a capture scene."""
    from .capture import render_settings
    w, h, f, cx, cy = render_settings(config.resolved()).intrinsics

    def make(c2w) -> Camera:
        return Camera(int(w), int(h), float(f), float(f), float(cx), float(cy), np.asarray(c2w, dtype=np.float64))
    return make


def _intrinsics(cam: Camera) -> list:
    return [int(cam.width), int(cam.height), float(cam.fx), float(cam.fy), float(cam.cx), float(cam.cy)]


def robot_key(obj, config: ScanConfig, make_camera=None) -> str:
    """What a robot setup is computed from: the target and its geometry, the camera model, the
    pool and the arm's settings (JSON; floats exactly)."""
    config = config.resolved()
    g = object_geometry(obj)
    cam = (make_camera or robot_camera(config))(np.eye(4))
    return json.dumps({"target": obj.name, "center": [float(v) for v in g.center], "radius": float(g.radius),
                       "vert_min": [float(v) for v in g.vert_min], "vert_max": [float(v) for v in g.vert_max],
                       "camera": _intrinsics(cam), "pool": config.pool_size, "distance": float(config.distance),
                       "eval_views": config.eval_views, "validation_views": config.validation_count,
                       **{k: getattr(config, k) for k in ROBOT_FIELDS}}, sort_keys=True)


def robot_report(setup: ScanSetup) -> str:
    r = setup.robot
    return f"{r.reachable} of {r.lattice} lattice poses reachable; {len(setup.candidates)} candidates"


def _set_report(scene, text: str) -> None:
    s = getattr(scene, "auto3r", None)
    if s is not None:
        s.robot_report = text


def _place_robot(scene, obj, geom, config: ScanConfig, links_folder: str | None) -> list:
    from .robot_rig import build_rig
    from .robot_scene import table_of
    config = config.resolved()
    make_camera = robot_camera(config)
    try:  # WorkspaceError (too large, out of reach, into the table), a camera inside the object
        setup = ScanSetup.around(config, geom, make_camera)
    except ValueError as e:
        raise TargetError(str(e)) from None
    robot = setup.robot
    size, mid = table_of(robot, geom.center)
    # the rig first: a bad Links Folder fails before the previous candidates are replaced
    build_rig(scene, robot.base_world, robot.mount, setup.candidates[0], links_folder, table_size=size,
              table_center=mid)
    poses = [setup.frame.camera_to_world(c).c2w for c in setup.candidates]
    objs = C.place(scene, geom.center, setup.world_distance, len(poses), config.layout,
                   object_radius=geom.radius, poses=poses, camera=setup.candidates[0])
    coll = bpy.data.collections[C.COLLECTION]
    coll["auto3r_target"] = obj.name
    coll[ROBOT_SETUP] = json.dumps(setup.state())
    coll[ROBOT_KEY] = robot_key(obj, config, make_camera)
    _set_report(scene, robot_report(setup))
    return objs


def _pose_moved(placed: np.ndarray, exact: np.ndarray, distance: float) -> bool:
    rot = placed[:3, :3] / np.linalg.norm(placed[:3, :3], axis=0)     # any object scale
    tol = 1e-5 * distance + 1e-6 * float(np.abs(exact[:3, 3]).max())   # float32 matrices
    return not (np.allclose(rot, exact[:3, :3], rtol=0, atol=1e-5)
                and np.allclose(placed[:3, 3], exact[:3, 3], rtol=0, atol=tol))


def robot_scan_setup(obj, objs, config: ScanConfig, make_camera) -> ScanSetup:
    """The robot setup Place Candidates computed, exactly, after checking it still holds: the
    object, settings and camera model unchanged, every candidate camera where it was put."""
    from ..core.robot.piper import CameraMount
    again = "press Place Candidates again"
    coll = bpy.data.collections.get(C.COLLECTION)
    if coll is None or coll.get("auto3r_layout") != Layout.ROBOT.value or ROBOT_SETUP not in coll:
        raise TargetError(f"no robot candidates are placed: {again} with the Robot Arm layout")
    if coll.get(ROBOT_KEY) != robot_key(obj, config, make_camera):
        raise TargetError(f"the object, its capture camera or the Robot Arm settings changed since the "
                          f"candidates were placed: {again}")
    setup = ScanSetup.from_state(json.loads(coll[ROBOT_SETUP]))
    if _intrinsics(make_camera(np.eye(4))) != _intrinsics(setup.candidates[0]):
        raise TargetError(f"the capture camera differs from the one the robot poses were computed for: {again}")
    world = [setup.frame.camera_to_world(c).c2w for c in setup.candidates]
    indices = [int(o[C.TAG]) for o in objs]
    if indices != list(range(len(world))):
        missing = [f"{C.CAMERA_PREFIX}{i:03d}" for i in range(len(world)) if i not in indices]
        what = (f"{', '.join(missing[:3])}{' ...' if len(missing) > 3 else ''} deleted" if missing
                else "copied")
        raise TargetError(f"robot candidate cameras were {what}: with the Robot Arm layout every candidate is "
                          f"a pose of the arm; undo that or {again}")
    for o, exact in zip(objs, world):
        if _pose_moved(opencv_from_opengl(np.array(o.matrix_world, np.float64)), exact, setup.world_distance):
            raise TargetError(f"the candidate camera {o.name!r} was moved: with the Robot Arm layout every "
                              f"candidate is a pose of the arm (its joints were solved for it), so the cameras "
                              f"cannot be moved by hand; undo the move or {again}")
    setup.robot.mount = CameraMount.parse(config.robot_mount)   # the state keeps it to 6 digits only
    return setup


def needs_placing(objs, obj, config: ScanConfig) -> bool:
    """Place (again) unless the existing candidates match the target, count, layout and radius.
    Cameras the artist moved by hand are kept. Robot candidates are placed again whenever what
    they were computed from changed (the object, the camera model, the settings)."""
    coll = bpy.data.collections.get(C.COLLECTION)
    if config.layout is Layout.ROBOT:
        return (not objs or coll is None or coll.get("auto3r_layout") != Layout.ROBOT.value
                or coll.get(ROBOT_KEY) != robot_key(obj, config))
    if not objs or coll is None or len(objs) != config.pool_size or coll.get("auto3r_plan", 0) != config.plan_size:
        return True
    if coll.get("auto3r_target") != obj.name or coll.get("auto3r_layout") != config.layout.value:
        return True
    return bool(config.distance) and not math.isclose(coll.get("auto3r_distance", 0.0), config.distance,
                                                      rel_tol=1e-6)


def candidate_poses(objs) -> tuple[list[np.ndarray], float | None]:
    """(OpenCV camera-to-world per candidate object, the layout distance if none was moved)."""
    coll = bpy.data.collections.get(C.COLLECTION)
    layout = None
    if coll is not None and {"auto3r_center", "auto3r_distance", "auto3r_layout", "auto3r_count"} <= set(coll.keys()):
        center, dist = np.array(coll["auto3r_center"], np.float64), float(coll["auto3r_distance"])
        layout = (center, dist, candidate_directions(int(coll["auto3r_count"]), coll["auto3r_layout"],
                                                    int(coll.get("auto3r_plan", 0))))
    poses, moved = [], layout is None
    for o in objs:
        placed = opencv_from_opengl(np.array(o.matrix_world, np.float64))
        i = int(o[C.TAG])
        if layout is not None and i < len(layout[2]):
            exact = look_at(layout[0] + layout[1] * layout[2][i], layout[0])
            if (np.allclose(placed[:3, :3], exact[:3, :3], rtol=0, atol=1e-5)      # any object scale
                    and np.allclose(placed[:3, 3], exact[:3, 3], rtol=0, atol=1e-5 * layout[1])):
                poses.append(exact)
                continue
        moved = True
        poses.append(placed)
    return poses, (None if moved else layout[1])


def scan_setup(obj, objs, config: ScanConfig, make_camera) -> ScanSetup:
    """The ScanSetup of the candidate objects ``objs`` around ``obj``."""
    if config.layout is Layout.ROBOT:
        return robot_scan_setup(obj, objs, config, make_camera)
    poses, distance = candidate_poses(objs)
    try:
        return ScanSetup.around(config, object_geometry(obj), make_camera,
                                candidates=[make_camera(p) for p in poses], distance=distance)
    except SetupError as e:
        raise TargetError(f"{e}; place the candidates again") from None
