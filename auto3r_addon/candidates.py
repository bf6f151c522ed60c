"""Candidate cameras in the artist's scene: placement, score colours, capture marks (main thread).

Each candidate is a camera object ``Auto3R Cand NNN`` in the collection ``Auto3R Candidates``,
looking at the target's centre, with a child marker mesh (a small cone pointing at the object)
whose material shows the candidate's state in the default Solid shading:

- grey: not scored at the last selection step (not yet, or, with a plan, its plan view's cell
  already has a view); blue -> red: the policy's score at the last selection step, normalised
  to [0, 1] over that step's candidates (``SCORE_LEVELS`` shared ramp materials);
- green with a yellow number: captured, numbered in capture order.

Custom properties on each camera object (for scripts): ``auto3r_index`` (candidate index),
``auto3r_score`` (last raw score), ``auto3r_score_norm`` (last normalised score),
``auto3r_score_history`` (raw score per selection step, NaN where it was not a candidate),
``auto3r_captured`` (bool) and ``auto3r_capture_order`` (1-based, 0 = not captured).

Objects are always looked up by name: undo replaces every Python reference to a datablock.
"""
from __future__ import annotations

import math

import bpy
import numpy as np

from . import compat
from ..core import viewpoints as VP
from ..core.cameras import Camera, look_at
from ..core.mathutil import srgb_to_linear

COLLECTION = "Auto3R Candidates"
CAMERA_PREFIX = "Auto3R Cand "
MARKER_PREFIX = "Auto3R Marker "
LABEL_PREFIX = "Auto3R Label "
MARKER_MESH = "Auto3R Marker"
CAMERA_DATA = "Auto3R Candidate Camera"
LENS_MM, SENSOR_MM = 50.0, 36.0          # the capturer's defaults (RenderSettings)
SCORE_LEVELS = 16
SCORE_MATERIAL = "Auto3R Score {:02d}"
UNSCORED_MATERIAL = "Auto3R Unscored"
CAPTURED_MATERIAL = "Auto3R Captured"
LABEL_MATERIAL = "Auto3R Label"
TAG = "auto3r_index"

# sRGB colours of the ramp (blue -> light grey -> red, like matplotlib's coolwarm), the marks.
RAMP_SRGB = ((0.23, 0.30, 0.75), (0.87, 0.87, 0.87), (0.71, 0.02, 0.15))
UNSCORED_SRGB = (0.45, 0.45, 0.45)
CAPTURED_SRGB = (0.10, 0.85, 0.20)
LABEL_SRGB = (1.00, 0.85, 0.10)


def _linear(c):
    return tuple(srgb_to_linear(v) for v in c)


def ramp_srgb(t: float) -> tuple:
    """Colour of a normalised score ``t`` in [0, 1] (sRGB)."""
    t = min(1.0, max(0.0, float(t))) * (len(RAMP_SRGB) - 1)
    i = min(int(t), len(RAMP_SRGB) - 2)
    f = t - i
    return tuple((1 - f) * a + f * b for a, b in zip(RAMP_SRGB[i], RAMP_SRGB[i + 1]))


def level_of(t: float) -> int:
    return min(SCORE_LEVELS - 1, max(0, int(math.floor(float(t) * SCORE_LEVELS))))


def _material(name: str, srgb) -> "bpy.types.Material":
    mat = bpy.data.materials.get(name)
    if mat is None:
        mat = compat.new_node_material(name)
        lin = (*_linear(srgb), 1.0)
        mat.diffuse_color = lin                      # Solid shading (Material colour)
        bsdf = next((n for n in mat.node_tree.nodes if n.type == 'BSDF_PRINCIPLED'), None)
        if bsdf is not None:                         # Material Preview / Rendered
            bsdf.inputs["Base Color"].default_value = lin
            if "Emission Color" in bsdf.inputs:
                bsdf.inputs["Emission Color"].default_value = lin
                bsdf.inputs["Emission Strength"].default_value = 0.5
    return mat


def score_material(t: float):
    lv = level_of(t)
    return _material(SCORE_MATERIAL.format(lv), ramp_srgb((lv + 0.5) / SCORE_LEVELS))


def _marker_mesh(size: float):
    """A cone with its base at the camera and its tip ``size`` along the view (-Z)."""
    mesh = bpy.data.meshes.get(MARKER_MESH)
    if mesh is not None:
        bpy.data.meshes.remove(mesh)
    import bmesh
    bm = bmesh.new()
    try:
        bmesh.ops.create_cone(bm, cap_ends=True, segments=12, radius1=0.45 * size, radius2=0.0,
                              depth=size)
        bmesh.ops.translate(bm, verts=bm.verts, vec=(0.0, 0.0, 0.5 * size))
        bmesh.ops.rotate(bm, verts=bm.verts, cent=(0, 0, 0),
                         matrix=__import__("mathutils").Matrix.Rotation(math.pi, 3, 'X'))
        mesh = bpy.data.meshes.new(MARKER_MESH)
        bm.to_mesh(mesh)
    finally:
        bm.free()
    mesh.materials.append(_material(UNSCORED_MATERIAL, UNSCORED_SRGB))
    return mesh


def auto_distance(radius: float, lens_mm: float = LENS_MM, sensor_mm: float = SENSOR_MM) -> float:
    """Camera distance at which the bounding sphere fills the (square) view with a margin."""
    fov = math.degrees(2 * math.atan(sensor_mm / (2 * lens_mm)))
    return VP.fit_distance(radius, fov)


def collection(scene=None):
    return bpy.data.collections.get(COLLECTION)


def candidate_objects(scene=None) -> list:
    """Candidate camera objects of the collection, sorted by candidate index."""
    coll = bpy.data.collections.get(COLLECTION)
    if coll is None:
        return []
    cams = [o for o in coll.objects if o.type == 'CAMERA' and TAG in o]
    return sorted(cams, key=lambda o: int(o[TAG]))


def remove_objects(objs) -> None:
    """Delete objects, then their data once unused, each kind in one ``batch_remove``
    (safer than removing parents and children one by one)."""
    objs = [o for o in objs if o is not None]
    datas = {d for d in (o.data for o in objs) if d is not None}
    if objs:
        bpy.data.batch_remove(objs)
    unused = [d for d in datas if d.users == 0]
    if unused:
        bpy.data.batch_remove(unused)


def clear(scene=None) -> int:
    """Delete the candidate collection with its cameras, markers and labels; returns how many objects."""
    coll = bpy.data.collections.get(COLLECTION)
    if coll is None:
        return 0
    objs = list(coll.all_objects)
    remove_objects(objs)
    bpy.data.batch_remove([coll])
    return len(objs)


def place(scene, center, distance: float, count: int, layout="sphere",
          object_radius: float | None = None, poses=None, camera: Camera | None = None, plan: int = 0) -> list:
    """Replace the candidate collection by ``count`` cameras at ``distance`` from ``center`` (the
    first ``plan`` of them the plan: ScanConfig.plan_size), or by one camera per pose of ``poses``
    (OpenCV camera-to-world, e.g. the robot's reachable poses; ``camera``: their intrinsics, for
    the lens shown)."""
    if poses is not None:
        count, plan = len(poses), 0
    if count < 1:
        raise ValueError("need at least one candidate camera")
    if not (distance > 0 and math.isfinite(distance)):
        raise ValueError(f"candidate radius must be positive, got {distance}")
    clear(scene)
    center = np.asarray(center, np.float64)
    coll = bpy.data.collections.new(COLLECTION)
    scene.collection.children.link(coll)
    size = 0.12 * (object_radius if object_radius else distance / 3)
    cam_data = bpy.data.cameras.get(CAMERA_DATA) or bpy.data.cameras.new(CAMERA_DATA)
    if camera is not None:  # e.g. the D435's 4:3 image: its horizontal field of view
        cam_data.lens, cam_data.sensor_width = camera.fx * SENSOR_MM / camera.width, SENSOR_MM
        cam_data.sensor_fit = 'HORIZONTAL'
    else:
        cam_data.lens, cam_data.sensor_width, cam_data.sensor_fit = LENS_MM, SENSOR_MM, 'AUTO'
    cam_data.display_size = size
    marker_mesh = _marker_mesh(size)
    from mathutils import Matrix
    if poses is None:
        poses = [look_at(center + distance * d, center) for d in VP.candidate_directions(count, layout, plan)]
    objs = []
    for i, c2w in enumerate(poses):
        cam = bpy.data.objects.new(f"{CAMERA_PREFIX}{i:03d}", cam_data)
        coll.objects.link(cam)
        cam.matrix_world = Matrix(Camera(8, 8, 8, 8, 4, 4, np.asarray(c2w, np.float64)).blender_matrix_world().tolist())
        cam[TAG] = i
        cam["auto3r_score"] = float("nan")
        cam["auto3r_score_norm"] = float("nan")
        cam["auto3r_score_history"] = []
        cam["auto3r_captured"] = False
        cam["auto3r_capture_order"] = 0
        marker = bpy.data.objects.new(f"{MARKER_PREFIX}{i:03d}", marker_mesh)
        coll.objects.link(marker)
        marker.parent = cam
        marker.hide_select = True
        marker.material_slots[0].link = 'OBJECT'
        marker.material_slots[0].material = _material(UNSCORED_MATERIAL, UNSCORED_SRGB)
        marker.color = (*_linear(UNSCORED_SRGB), 1.0)
        objs.append(cam)
    coll["auto3r_center"] = center.tolist()
    coll["auto3r_distance"] = float(distance)
    coll["auto3r_layout"] = str(getattr(layout, "value", layout))
    coll["auto3r_count"] = int(count)
    coll["auto3r_plan"] = int(plan)
    return objs


def robot_rigs() -> list[str]:
    """Names of the robot rigs in the file (Place Candidates with the Robot Arm layout, a robot scan)."""
    from .robot_rig import TAG as RIG_TAG
    return sorted({o[RIG_TAG] for o in bpy.data.objects if o.type == 'ARMATURE' and RIG_TAG in o})


def rig_animated(name: str) -> bool:
    """Whether rig ``name``'s armature has an action (a robot scan animated it)."""
    from .robot_rig import TAG as RIG_TAG
    arm = next((o for o in bpy.data.objects if o.type == 'ARMATURE' and o.get(RIG_TAG) == name), None)
    return bool(arm is not None and arm.animation_data is not None and arm.animation_data.action is not None)


def clear_robot(keep_animated: bool = False) -> int:
    """Delete the robot rigs (their objects, actions and timeline markers); ``keep_animated``
    keeps a rig a robot scan animated (a result, not a placement). Returns how many rigs."""
    from . import robot_rig
    gone = [n for n in robot_rigs() if not (keep_animated and rig_animated(n))]
    for name in gone:
        robot_rig.remove_rig(name)
    coll = bpy.data.collections.get(robot_rig.COLLECTION)
    if coll is not None and not coll.all_objects and not coll.children:
        bpy.data.collections.remove(coll)
    return len(gone)


def _marker(i: int):
    return bpy.data.objects.get(f"{MARKER_PREFIX}{i:03d}")


def _camera(i: int):
    o = bpy.data.objects.get(f"{CAMERA_PREFIX}{i:03d}")
    if o is not None and TAG in o and int(o[TAG]) == i:
        return o
    return next((c for c in candidate_objects() if int(c[TAG]) == i), None)


def _set_marker(i: int, material, srgb) -> None:
    m = _marker(i)
    if m is None or len(m.material_slots) == 0:
        return
    m.material_slots[0].link = 'OBJECT'
    m.material_slots[0].material = material
    m.color = (*_linear(srgb), 1.0)


def apply_scores(step: int, scores: dict) -> tuple[float, float]:
    """Recolour candidates by ``scores`` (candidate index -> raw score) of selection ``step``.

    Scores are normalised over this step's finite values; returns (min, max) raw score.
    Candidates that no longer exist (deleted by the user) are skipped.
    """
    vals = np.array([v for v in scores.values() if math.isfinite(v)], np.float64)
    lo, hi = (float(vals.min()), float(vals.max())) if len(vals) else (0.0, 0.0)
    span = hi - lo
    for cam in candidate_objects():
        i = int(cam[TAG])
        hist = list(cam.get("auto3r_score_history", []))
        hist = hist + [float("nan")] * max(0, step - len(hist))
        raw = scores.get(i)
        if raw is None:                # out of play this step (its plan cell is taken)
            hist.append(float("nan"))
            cam["auto3r_score_history"] = hist[:step + 1]
            if not cam.get("auto3r_captured"):
                _set_marker(i, _material(UNSCORED_MATERIAL, UNSCORED_SRGB), UNSCORED_SRGB)
            continue
        t = 0.5 if span <= 0 or not math.isfinite(raw) else (raw - lo) / span
        hist.append(float(raw))
        cam["auto3r_score_history"] = hist[:step + 1]
        cam["auto3r_score"] = float(raw)
        cam["auto3r_score_norm"] = float(t)
        if not cam.get("auto3r_captured"):
            _set_marker(i, score_material(t), ramp_srgb(t))
    return lo, hi


def mark_captured(i: int, order: int) -> None:
    """Mark candidate ``i`` as the ``order``-th capture (1-based): green marker, number label."""
    cam = _camera(i)
    if cam is None:
        return
    cam["auto3r_captured"] = True
    cam["auto3r_capture_order"] = int(order)
    _set_marker(i, _material(CAPTURED_MATERIAL, CAPTURED_SRGB), CAPTURED_SRGB)
    coll = bpy.data.collections.get(COLLECTION)
    name = f"{LABEL_PREFIX}{i:03d}"
    label = bpy.data.objects.get(name)
    if label is None:
        curve = bpy.data.curves.new(name, 'FONT')
        label = bpy.data.objects.new(name, curve)
        (coll or bpy.context.scene.collection).objects.link(label)
        label.parent = cam
        label.hide_select = True
        curve.materials.append(_material(LABEL_MATERIAL, LABEL_SRGB))
    size = cam.data.display_size if cam.data else 0.1
    label.data.body = str(order)
    label.data.size = 1.6 * size
    label.data.align_x, label.data.align_y = 'CENTER', 'CENTER'
    label.location = (0.0, 1.3 * size, 0.0)


def reset_marks() -> None:
    """Back to unscored and uncaptured (before a new scan); removes the number labels."""
    for cam in candidate_objects():
        i = int(cam[TAG])
        cam["auto3r_score"] = cam["auto3r_score_norm"] = float("nan")
        cam["auto3r_score_history"] = []
        cam["auto3r_captured"] = False
        cam["auto3r_capture_order"] = 0
        _set_marker(i, _material(UNSCORED_MATERIAL, UNSCORED_SRGB), UNSCORED_SRGB)
        remove_objects([bpy.data.objects.get(f"{LABEL_PREFIX}{i:03d}")])
