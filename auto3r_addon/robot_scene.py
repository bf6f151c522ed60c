"""A robot scan's scene: the rigged arm placed around the object, animated through the planned
scan (press Play), saved as ``OUT/robot/scan.blend`` beside the trajectory."""
from __future__ import annotations

import os
from pathlib import Path

import bpy
import numpy as np

from ..core.fileio import atomic_path
from .robot_rig import animate, build_rig


def table_of(robot, center) -> tuple[tuple[float, float], tuple[float, float]]:
    """A table (size, centre in the base frame) under the arm and the object."""
    c = np.linalg.inv(robot.base_world) @ np.append(np.asarray(center, np.float64), 1.0)
    x0, x1 = -0.2, max(0.4, c[0] + 0.35)
    half_y = max(0.35, abs(c[1]) + 0.3)
    return (x1 - x0, 2 * half_y), (0.5 * (x0 + x1), 0.0)


def add_robot(result, scene=None, links_folder: str | None = None):
    """Build the rig for ``result``'s robot setup in ``scene`` and animate the scan; the Rig."""
    setup, traj = result.setup, result.trajectory
    robot = setup.robot
    center = setup.frame.point_to_world(setup.center)
    size, mid = table_of(robot, center)
    rig = build_rig(scene, robot.base_world, robot.mount, setup.candidates[0], links_folder,
                    table_size=size, table_center=mid)
    animate(rig, traj, scene)
    return rig


def robot_scene(result, out, links_folder: str | None = None) -> Path:
    """Add the animated arm to the current scene and save the file to ``out/robot/scan.blend``
    (a copy: the session's own file is left as it is)."""
    scene = bpy.context.scene
    add_robot(result, scene, links_folder)
    scene.frame_set(scene.frame_start)
    path = Path(out) / "robot" / "scan.blend"
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, suffix=".blend") as tmp:
        Path(tmp).unlink(missing_ok=True)    # else Blender keeps the empty file as a .blend1 backup
        bpy.ops.wm.save_as_mainfile(filepath=os.fspath(tmp), copy=True, check_existing=False)
    for backup in path.parent.glob("*.blend1"):
        backup.unlink(missing_ok=True)
    return path
