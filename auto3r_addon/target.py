"""The panel's scan target: checks, candidate placement, and the ScanSetup of the placed cameras.

Candidate cameras are camera objects the artist may move; those left where Place Candidates put
them use their exact layout poses (Blender stores matrices in float32), so a panel scan sees the
very cameras an API scan computes for the same object and settings.
"""
from __future__ import annotations

import math

import bpy
import numpy as np

from ..core.cameras import look_at, opencv_from_opengl
from ..core.scan.config import ScanConfig
from ..core.scan.layouts import candidate_directions
from ..core.scan.setup import ScanSetup, SetupError
from . import candidates as C
from .scene import object_geometry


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


def place_candidates(scene, obj, config: ScanConfig) -> list:
    """Candidate cameras around ``obj`` (replacing any previous ones); returns the camera objects."""
    check_target(obj)
    geom = object_geometry(obj)
    distance = config.distance or C.auto_distance(geom.radius)
    if distance <= geom.radius:
        raise TargetError(f"candidate radius {distance:.3g} is inside the object (bounding radius "
                          f"{geom.radius:.3g}); use a larger radius or Auto")
    objs = C.place(scene, geom.center, distance, config.candidates, config.layout, object_radius=geom.radius)
    bpy.data.collections[C.COLLECTION]["auto3r_target"] = obj.name
    return objs


def needs_placing(objs, obj, config: ScanConfig) -> bool:
    """Place (again) unless the existing candidates match the target, count, layout and radius.
    Cameras the artist moved by hand are kept."""
    coll = bpy.data.collections.get(C.COLLECTION)
    if not objs or coll is None or len(objs) != config.candidates:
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
        layout = (center, dist, candidate_directions(int(coll["auto3r_count"]), coll["auto3r_layout"]))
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
    poses, distance = candidate_poses(objs)
    try:
        return ScanSetup.around(config, object_geometry(obj), make_camera,
                                candidates=[make_camera(p) for p in poses], distance=distance)
    except SetupError as e:
        raise TargetError(f"{e}; place the candidates again") from None
