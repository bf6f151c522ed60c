"""The AgileX Piper arm with a wrist RealSense D435 as a Blender rig (the bpy side of core/robot).

An armature of six revolute bones ``link1``..``link6``: bone i's rest matrix is the arm's
modified-DH frame i at q = 0 (its z axis the joint axis) and bone i is parented to bone i-1, so
the pose ``rotation_euler = (0, 0, q_i)`` reproduces ``piper.link_frames(q)`` exactly, since
T_i(q) = T_{i-1}(q) [T_{i-1}(0)^-1 T_i(0)] RotZ(q_i). Limit Rotation constraints hold the joint
limits. Each link is drawn as the collision capsule it rides on (what is drawn is what is
checked) or as the user's own ``piper_description`` mesh; the D435 camera object rides on
link6 through the mount. The armature object's world matrix is the robot base frame in the scene.

Every name the rig creates starts with its ``name``; everything it creates is tagged with the
custom property ``auto3r_rig`` so a rebuild replaces it.
"""
from __future__ import annotations

from dataclasses import dataclass, field
import math
import os
from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix

from . import compat
from .scene import principled_material
from ..core.cameras import Camera, look_at, opencv_from_opengl, opengl_from_opencv
from ..core.robot.collision import CAMERA_HALF_WIDTH, LINKS, link_segments
from ..core.robot.piper import (JOINT_MAX, JOINT_MIN, CameraMount, camera_pose, d435_intrinsics, link_frames,
                                matrix_from_rpy)
from ..core.robot.trajectory import Trajectory

COLLECTION = "Auto3R Robot"
TAG = "auto3r_rig"
BONES = tuple(f"link{i}" for i in range(1, 7))
URDF_LINKS = ("base_link",) + BONES            # piper_description's mesh names, link frame i = [i]
MESH_EXTENSIONS = (".stl", ".obj")             # in order of preference when a folder has both
BONE_LENGTH = 0.05                             # m, display only (children attach through its tail)
D435_SIZE = (2 * CAMERA_HALF_WIDTH, 0.025, 0.025)   # m, along the camera's x, y, z
# the D435 colour stream at 640x480 (4:3)
_W, _H, _F, _CX, _CY = d435_intrinsics(640)
D435_COLOR = Camera(_W, _H, _F, _F, _CX, _CY)
SENSOR_WIDTH_MM = 36.0
MM_HEURISTIC_EXTENT = 2.0                      # m: a link mesh larger than this was exported in mm

# piper_description's joint origins (the newer layout): (xyz m, rpy rad, R = Rz Ry Rx); all axes z
URDF_JOINTS = (((0.0, 0.0, 0.123), (0.0, 0.0, 0.0)),
               ((0.0, 0.0, 0.0), (1.5708, -0.1359, -3.1416)),
               ((0.28503, 0.0, 0.0), (0.0, 0.0, -1.7939)),
               ((-0.021984, -0.25075, 0.0), (1.5708, 0.0, 0.0)),
               ((0.0, 0.0, 0.0), (-1.5708, 0.0, 0.0)),
               ((8.8259e-5, -0.091, 0.0), (1.5708, 0.0, 0.0)))

# linear RGB: the Piper's near-black links and silver joint covers, the D435's dark grey
COLORS = {"link": (0.035, 0.035, 0.04), "joint": (0.55, 0.56, 0.58), "d435": (0.10, 0.10, 0.11),
          "table": (0.42, 0.28, 0.16), "path": (1.0, 0.32, 0.03), "capture": (0.05, 0.45, 1.0)}
_CAPSULE_COLOR = {"base": "link", "shoulder": "joint", "upper_arm": "link", "elbow": "joint",
                  "forearm": "link", "wrist": "joint", "camera": "d435"}


@dataclass
class Rig:
    """Names of what :func:`build_rig` made (look objects up with ``bpy.data.objects[...]``)."""
    name: str
    scene: str
    collection: str
    armature: str
    camera: str                                 # the D435 camera object (rides on link6)
    table: str
    mount: CameraMount
    intrinsics: Camera                          # the D435's intrinsics (its c2w is unused)
    links: dict[str, list[str]] = field(default_factory=dict)   # link frame name -> mesh objects
    missing_links: list[str] = field(default_factory=list)      # URDF links not in links_folder
    camera_path: str | None = None              # the curve :func:`animate` draws


# --- pure kinematics (numpy) -----------------------------------------------------------------

def _rot_z(a: float) -> np.ndarray:
    m = np.eye(4)
    c, s = math.cos(a), math.sin(a)
    m[:2, :2] = [[c, -s], [s, c]]
    return m


def urdf_link_frames(q) -> np.ndarray:
    """piper_description's link frames base_link, link1..link6 in the base frame at joints ``q``
    (6,), shape (7, 4, 4)."""
    q = np.asarray(q, np.float64).reshape(6)
    out, T = [np.eye(4)], np.eye(4)
    for (xyz, rpy), qi in zip(URDF_JOINTS, q):
        origin = np.eye(4)
        origin[:3, :3], origin[:3, 3] = matrix_from_rpy(*rpy), xyz
        T = T @ origin @ _rot_z(qi)
        out.append(T)
    return np.array(out)


def urdf_from_dh() -> np.ndarray:
    """C_i = T_dh_i(0)^-1 T_urdf_i(0), (7, 4, 4): URDF link frame i in DH frame i. Both rotate about
    the same axis, so T_urdf_i(q) = T_dh_i(q) C_i for every q (to the URDF's 4-5 digit rounding)."""
    return np.linalg.inv(link_frames(np.zeros(6))) @ urdf_link_frames(np.zeros(6))


def _check_joints(q) -> np.ndarray:
    q = np.asarray(q, np.float64)
    if q.shape != (6,) or not np.all(np.isfinite(q)):
        raise ValueError(f"the Piper takes 6 finite joint angles (rad), got {np.array2string(q)}")
    return q


def _check_matrix(m, what: str) -> np.ndarray:
    m = np.asarray(m, np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise ValueError(f"{what} must be a finite 4x4 matrix, got shape {m.shape}")
    return m


# --- small Blender helpers -------------------------------------------------------------------

def _m(a) -> Matrix:
    return Matrix(np.asarray(a, np.float64).tolist())


def _np(m) -> np.ndarray:
    return np.array(m, np.float64)


def _collection(scene):
    coll = bpy.data.collections.get(COLLECTION)
    if coll is None:
        coll = bpy.data.collections.new(COLLECTION)
    if coll.name not in scene.collection.children:
        scene.collection.children.link(coll)
    return coll


def _tag(idblock, name: str):
    idblock[TAG] = name
    return idblock


def _new_object(name: str, data, coll, rig_name: str):
    obj = bpy.data.objects.new(name, data)
    coll.objects.link(obj)
    return _tag(obj, rig_name)


def _material(key: str):
    """The shared rig material for ``key`` (re-coloured, never duplicated)."""
    name = f"Auto3R Piper {key.capitalize()}"
    mat = bpy.data.materials.get(name)
    if mat is None:
        mat, _, _, bsdf = principled_material(name)
    else:
        bsdf = next((n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED"), None)
    rgb = COLORS[key]
    mat.diffuse_color = (*rgb, 1.0)          # what Workbench and the Solid viewport draw
    if bsdf is not None:
        bsdf.inputs["Base Color"].default_value = (*rgb, 1.0)
        bsdf.inputs["Roughness"].default_value = 0.6 if key == "table" else 0.35
        bsdf.inputs["Metallic"].default_value = 0.8 if key == "joint" else 0.0
    return mat


def remove_rig(name: str) -> None:
    """Remove every object, action and orphaned data block tagged as rig ``name``."""
    for obj in [o for o in bpy.data.objects if o.get(TAG) == name]:
        if obj.type == "ARMATURE":
            for scene in bpy.data.scenes:
                _remove_markers(scene, obj)
        bpy.data.objects.remove(obj, do_unlink=True)
    for blocks in (bpy.data.meshes, bpy.data.armatures, bpy.data.cameras, bpy.data.curves):
        for data in [d for d in blocks if d.get(TAG) == name and d.users == 0]:
            blocks.remove(data)
    for action in [a for a in bpy.data.actions if a.get(TAG) == name]:
        bpy.data.actions.remove(action)


def _mesh(name: str, verts, faces, smooth: bool = True):
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(np.asarray(verts, np.float64).tolist(), [], faces)
    mesh.update()
    if smooth and len(mesh.polygons):
        mesh.polygons.foreach_set("use_smooth", np.ones(len(mesh.polygons), dtype=bool))
    return mesh


def _capsule(p0, p1, r: float, segments: int = 16, rings: int = 4, flat_start: bool = False):
    """Vertices and faces of a low-poly capsule from ``p0`` to ``p1`` (every vertex at distance
    ``r`` from the segment); ``flat_start``: a flat disc at ``p0`` instead of a half sphere."""
    p0, p1 = np.asarray(p0, np.float64), np.asarray(p1, np.float64)
    d = p1 - p0
    n = np.linalg.norm(d)
    d = d / n if n > 1e-9 else np.array([0.0, 0.0, 1.0])
    u = np.cross(d, [1.0, 0.0, 0.0] if abs(d[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(d, u)
    th = 2 * np.pi * np.arange(segments) / segments
    circle = np.cos(th)[:, None] * u + np.sin(th)[:, None] * v          # counter-clockwise about d
    # (centre, along-d offset, radius) of each ring from the start pole to the end pole
    phis = np.pi / 2 * np.arange(1, rings + 1) / rings
    start = [(p0, 0.0, r)] if flat_start else [(p0, -r * math.cos(f), r * math.sin(f)) for f in phis]
    end = [(p1, r * math.cos(f), r * math.sin(f)) for f in phis[::-1]]
    verts = [c + a * d + rad * circle for c, a, rad in start + end]
    verts = np.concatenate(verts)
    faces, k = [], segments
    n_rings = len(start) + len(end)
    for ring in range(n_rings - 1):
        a, b = ring * k, (ring + 1) * k
        faces += [(a + j, a + (j + 1) % k, b + (j + 1) % k, b + j) for j in range(k)]
    last = (n_rings - 1) * k
    poles = []
    if flat_start:
        faces.append(tuple(range(k - 1, -1, -1)))
    else:
        poles.append(p0 - r * d)
        pole = len(verts)
        faces += [(pole, (j + 1) % k, j) for j in range(k)]
    poles.append(p1 + r * d)
    pole = len(verts) + len(poles) - 1
    faces += [(last + j, last + (j + 1) % k, pole) for j in range(k)]
    return np.concatenate([verts, np.array(poles)]), faces


def _box(matrix, size):
    """Vertices and faces of a box of ``size`` centred on ``matrix``'s origin, along its axes."""
    s = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * (np.asarray(size) / 2)
    verts = s @ np.asarray(matrix)[:3, :3].T + np.asarray(matrix)[:3, 3]
    faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    return verts, faces


def _attach(obj, arm, frame: int, local) -> None:
    """Make ``obj`` ride on link frame ``frame`` (0: the base = the armature object) at ``local``
    (4x4, in that frame). A bone child hangs from the bone's tail: the parent inverse undoes it."""
    obj.parent = arm
    if frame == 0:
        obj.parent_type = "OBJECT"
        obj.matrix_parent_inverse = Matrix.Identity(4)
    else:
        obj.parent_type = "BONE"
        obj.parent_bone = BONES[frame - 1]
        obj.matrix_parent_inverse = Matrix.Translation((0.0, -arm.data.bones[BONES[frame - 1]].length, 0.0))
    obj.matrix_basis = _m(local)


# --- the rig ---------------------------------------------------------------------------------

def _build_armature(name: str, coll, scene, base_world) -> bpy.types.Object:
    arm_data = _tag(bpy.data.armatures.new(f"{name}_Armature"), name)
    arm_data.display_type = "STICK"
    arm = _new_object(name, arm_data, coll, name)
    arm.show_in_front = True
    arm.matrix_world = _m(base_world)
    rest = link_frames(np.zeros(6))
    view_layer = scene.view_layers[0] if scene != bpy.context.scene else bpy.context.view_layer
    previous = view_layer.objects.active
    if bpy.context.mode != "OBJECT":
        bpy.ops.object.mode_set(mode="OBJECT")
    view_layer.objects.active = arm
    with bpy.context.temp_override(scene=scene, view_layer=view_layer, active_object=arm, object=arm):
        bpy.ops.object.mode_set(mode="EDIT")
        try:
            parent = None
            for i, bone in enumerate(BONES, start=1):
                eb = arm_data.edit_bones.new(bone)
                eb.head, eb.tail = (0.0, 0.0, 0.0), (0.0, BONE_LENGTH, 0.0)
                eb.matrix = _m(rest[i])              # head at the origin, y along the frame's y, exact roll
                eb.parent, eb.use_connect = parent, False
                parent = eb
        finally:
            bpy.ops.object.mode_set(mode="OBJECT")
    view_layer.objects.active = previous
    for i, bone in enumerate(BONES):
        pb = arm.pose.bones[bone]
        pb.rotation_mode = "XYZ"
        pb.lock_location = pb.lock_scale = (True, True, True)
        pb.lock_rotation = (True, True, False)
        pb.lock_ik_x = pb.lock_ik_y = True
        pb.use_ik_limit_z = True
        pb.ik_min_z, pb.ik_max_z = float(JOINT_MIN[i]), float(JOINT_MAX[i])
        con = pb.constraints.new("LIMIT_ROTATION")
        con.name = "Joint limit"
        con.owner_space = "LOCAL"
        con.use_limit_x = con.use_limit_y = con.use_limit_z = True
        con.min_x = con.max_x = con.min_y = con.max_y = 0.0
        con.min_z, con.max_z = float(JOINT_MIN[i]), float(JOINT_MAX[i])
    return arm


def _procedural_links(name, coll, arm, mount, frames) -> dict[str, list[str]]:
    """A mesh per collision capsule riding on one of ``frames`` (link frame indices)."""
    starts, ends, radii = link_segments(np.zeros(6), mount)
    rest = link_frames(np.zeros(6))
    made = {}
    for (label, frame, _), p0, p1, r in zip(LINKS, starts, ends, radii):
        if frame not in frames:
            continue
        inv = np.linalg.inv(rest[frame])
        if label == "camera":        # the D435 body: a box along the camera's x axis
            verts, faces = _box(inv @ rest[6] @ mount.matrix, D435_SIZE)
        else:
            a, b = (inv[:3, :3] @ p + inv[:3, 3] for p in (p0, p1))
            verts, faces = _capsule(a, b, float(r), flat_start=(label == "base"))
        obj_name = f"{name}_{label}"
        obj = _new_object(obj_name, _tag(_mesh(obj_name, verts, faces, smooth=label != "camera"), name),
                          coll, name)
        obj.data.materials.append(_material(_CAPSULE_COLOR[label]))
        _attach(obj, arm, frame, np.eye(4))
        made.setdefault(URDF_LINKS[frame], []).append(obj.name)
    return made


def _find_link_files(folder: str) -> dict[str, Path]:
    path = Path(os.fspath(folder)).expanduser()
    if not path.is_dir():
        raise ValueError(f"the links folder {str(path)!r} is not a folder; give the folder of "
                         f"piper_description's meshes")
    by_name = {}
    for f in sorted(path.iterdir()):
        ext = f.suffix.lower()
        if f.is_file() and f.stem.lower() in URDF_LINKS and ext in MESH_EXTENSIONS:
            best = by_name.get(f.stem.lower())
            if best is None or MESH_EXTENSIONS.index(ext) < MESH_EXTENSIONS.index(best.suffix.lower()):
                by_name[f.stem.lower()] = f
    if not by_name:
        raise ValueError(f"no link meshes in {str(path)!r}: expected piper_description's files "
                         f"{', '.join(URDF_LINKS)} as .STL or .obj (any case), e.g. base_link.STL")
    return by_name


def _import_link(path: Path, obj_name: str, coll, rig_name: str, color: str):
    """One mesh object in its file's own coordinates (the URDF link frame, metres)."""
    before = set(bpy.data.objects)
    kw = {"filepath": str(path), "forward_axis": "Y", "up_axis": "Z"}   # no axis conversion
    try:
        if path.suffix.lower() == ".stl":
            bpy.ops.wm.stl_import(**kw)
        else:
            bpy.ops.wm.obj_import(**kw)
    except RuntimeError as e:
        raise ValueError(f"could not import the link mesh {path.name!r}: {str(e).strip()}") from None
    new = [o for o in bpy.data.objects if o not in before]
    meshes = [o for o in new if o.type == "MESH" and len(o.data.polygons)]
    for o in new:
        if o not in meshes:
            data = o.data
            bpy.data.objects.remove(o, do_unlink=True)
            if isinstance(data, bpy.types.Mesh) and data.users == 0:
                bpy.data.meshes.remove(data)
    if not meshes:
        raise ValueError(f"the link mesh {path.name!r} holds no surface (no faces); export it again as "
                         f"STL or OBJ")
    for o in meshes:                  # bake the importer's object transforms into the vertices
        o.data.transform(o.matrix_basis)
        o.matrix_basis = Matrix.Identity(4)
    obj = meshes[0]
    if len(meshes) > 1:
        with bpy.context.temp_override(active_object=obj, object=obj, selected_objects=meshes,
                                       selected_editable_objects=meshes):
            bpy.ops.object.join()
    for c in list(obj.users_collection):
        c.objects.unlink(obj)
    coll.objects.link(obj)
    obj.name = obj.data.name = obj_name
    _tag(obj, rig_name)
    _tag(obj.data, rig_name)
    co = np.empty(len(obj.data.vertices) * 3)
    obj.data.vertices.foreach_get("co", co)
    extent = np.ptp(co.reshape(-1, 3), axis=0).max()
    if extent > MM_HEURISTIC_EXTENT:  # exported in millimetres
        obj.data.transform(Matrix.Scale(1e-3, 4))
    if not obj.data.materials:
        obj.data.materials.append(_material(color))
    return obj


def _user_links(name, coll, arm, files: dict[str, Path]) -> dict[str, list[str]]:
    C = urdf_from_dh()
    made = {}
    for frame, link in enumerate(URDF_LINKS):
        if link in files:
            color = _CAPSULE_COLOR[LINKS[min(frame, 5)][0]]     # as its capsule (link6: the wrist's)
            obj = _import_link(files[link], f"{name}_{link}", coll, name, color)
            _attach(obj, arm, frame, C[frame])
            made[link] = [obj.name]
    return made


def _build_camera(name, coll, arm, mount, intr: Camera):
    cam = _tag(bpy.data.cameras.new(f"{name}_D435"), name)
    cam.sensor_fit = "HORIZONTAL"
    cam.sensor_width = SENSOR_WIDTH_MM
    cam.sensor_height = SENSOR_WIDTH_MM * intr.height / intr.width
    cam.lens = intr.fx * SENSOR_WIDTH_MM / intr.width
    # Camera.from_blender: cx = W/2 - shift_x * max(W, H), cy = H/2 + shift_y * max(W, H)
    s = max(intr.width, intr.height)
    cam.shift_x = (intr.width / 2 - intr.cx) / s
    cam.shift_y = (intr.cy - intr.height / 2) / s
    cam.clip_start, cam.clip_end = 0.01, 100.0
    cam.display_size = 0.04
    for key, value in (("width", intr.width), ("height", intr.height), ("fx", intr.fx), ("fy", intr.fy),
                       ("cx", intr.cx), ("cy", intr.cy)):
        cam[f"auto3r_{key}"] = value
    obj = _new_object(f"{name}_D435", cam, coll, name)
    # camera (OpenGL axes) -> flange
    _attach(obj, arm, 6, opengl_from_opencv(mount.matrix))
    return obj


def _build_table(name, coll, arm, size, center):
    w, d = float(size[0]), float(size[1])
    if not (w > 0 and d > 0):
        raise ValueError(f"the table size must be positive (width, depth) in metres, got {size}")
    thickness = 0.02
    m = np.eye(4)
    m[:3, 3] = (float(center[0]), float(center[1]), -thickness / 2)   # its top is the base's z = 0
    verts, faces = _box(m, (w, d, thickness))
    obj = _new_object(f"{name}_Table", _tag(_mesh(f"{name}_Table", verts, faces, smooth=False), name), coll, name)
    obj.data.materials.append(_material("table"))
    _attach(obj, arm, 0, np.eye(4))
    return obj


def build_rig(scene=None, base_world=None, mount: CameraMount = CameraMount(),
              camera: Camera | None = None, links_folder: str | os.PathLike | None = None,
              table_size=(1.0, 0.8), table_center=(0.25, 0.0), name: str = "Piper") -> Rig:
    """Build the Piper rig in the collection "Auto3R Robot", replacing a rig of the same ``name``.

    ``base_world``: the robot base frame in the scene (4x4, metres; default identity). ``mount``: the D435 on the
    flange. ``camera``: its intrinsics (default: the D435 colour stream at 640x480; Blender's
    pixels are square, so fx sets the lens and fy is kept only in ``Rig.intrinsics``).
    ``links_folder``: piper_description's meshes (base_link, link1..link6 .STL/.obj); links it
    lacks are drawn procedurally and listed in ``Rig.missing_links``. ``table_size`` /
    ``table_center``: the table top (the base's z = 0 plane) in base coordinates, metres.
    """
    scene = scene or bpy.context.scene
    base_world = _check_matrix(np.eye(4) if base_world is None else base_world, "base_world")
    files = _find_link_files(links_folder) if links_folder is not None else None
    intr = camera if camera is not None else D435_COLOR
    intr = Camera(intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy)
    remove_rig(name)
    coll = _collection(scene)
    try:
        arm = _build_armature(name, coll, scene, base_world)
        arm["auto3r_mount"] = str(mount)
        if files is None:
            links, missing = _procedural_links(name, coll, arm, mount, set(range(7))), []
        else:
            missing = [link for link in URDF_LINKS if link not in files]
            links = _user_links(name, coll, arm, files)
            # the camera box always; capsules for the missing links (link6's flange has none of its own)
            frames = {6} | {URDF_LINKS.index(link) for link in missing}
            for link, objs in _procedural_links(name, coll, arm, mount, frames).items():
                links.setdefault(link, []).extend(objs)
        cam = _build_camera(name, coll, arm, mount, intr)
        table = _build_table(name, coll, arm, table_size, table_center)
    except BaseException:
        remove_rig(name)      # nothing half-built
        raise
    rig = Rig(name=name, scene=scene.name, collection=coll.name, armature=arm.name, camera=cam.name,
              table=table.name, mount=mount, intrinsics=intr, links=links, missing_links=missing)
    _depsgraph(rig)
    return rig


# --- posing and reading back -----------------------------------------------------------------

def _scene_of(rig: Rig):
    return bpy.data.scenes[rig.scene]


def _depsgraph(rig: Rig):
    scene = _scene_of(rig)
    view_layer = bpy.context.view_layer if scene == bpy.context.scene else scene.view_layers[0]
    view_layer.update()
    return view_layer.depsgraph


def set_joints(rig: Rig, q) -> None:
    """Pose the armature at joints ``q`` (6,) rad and update the scene (the Limit Rotation
    constraints clamp what is out of range). With an animation playing, the timeline wins."""
    q = _check_joints(q)
    arm = bpy.data.objects[rig.armature]
    for bone, qi in zip(BONES, q):
        arm.pose.bones[bone].rotation_euler = (0.0, 0.0, float(qi))
    _depsgraph(rig)


def evaluated_bone_frames(rig: Rig) -> np.ndarray:
    """World matrices of the evaluated link frames base, link1..link6, (7, 4, 4)."""
    arm = bpy.data.objects[rig.armature].evaluated_get(_depsgraph(rig))
    world = _np(arm.matrix_world)
    return np.array([world] + [world @ _np(arm.pose.bones[b].matrix) for b in BONES])


def evaluated_joints(rig: Rig) -> np.ndarray:
    """The evaluated joint angles (6,) rad (after constraints and animation): each bone's rotation
    about its local z relative to its parent and rest matrix."""
    arm = bpy.data.objects[rig.armature].evaluated_get(_depsgraph(rig))
    q = np.zeros(6)
    parent_pose, parent_rest = np.eye(4), np.eye(4)
    for i, b in enumerate(BONES):
        pb = arm.pose.bones[b]
        pose, rest = _np(pb.matrix), _np(pb.bone.matrix_local)
        rel = np.linalg.inv(np.linalg.inv(parent_rest) @ rest) @ np.linalg.inv(parent_pose) @ pose
        q[i] = math.atan2(rel[1, 0], rel[0, 0])
        parent_pose, parent_rest = pose, rest
    return q


def camera_world(rig: Rig) -> np.ndarray:
    """OpenCV camera-to-world (4x4) of the evaluated rig camera."""
    cam = bpy.data.objects[rig.camera].evaluated_get(_depsgraph(rig))
    return opencv_from_opengl(_np(cam.matrix_world))


def rig_camera(rig: Rig) -> Camera:
    """The rig camera as evaluated: the D435 intrinsics at its world pose."""
    i = rig.intrinsics
    return Camera(i.width, i.height, i.fx, i.fy, i.cx, i.cy, camera_world(rig))


# --- animation -------------------------------------------------------------------------------

def _remove_markers(scene, arm) -> None:
    names = set(arm.get("auto3r_markers", []))
    for marker in [m for m in scene.timeline_markers if m.name in names]:
        scene.timeline_markers.remove(marker)


def _path_curve(name, coll, rig_name, points):
    curve = _tag(bpy.data.curves.new(name, "CURVE"), rig_name)
    curve.dimensions = "3D"
    curve.bevel_depth = 0.0015
    curve.bevel_resolution = 1
    spline = curve.splines.new("POLY")
    spline.points.add(len(points) - 1)
    co = np.concatenate([points, np.ones((len(points), 1))], 1)
    spline.points.foreach_set("co", co.astype(np.float32).ravel())
    obj = _new_object(name, curve, coll, rig_name)
    curve.materials.append(_material("path"))
    return obj


def _capture_dots(name, coll, rig_name, points, radius: float = 0.006):
    import bmesh
    mesh = _tag(bpy.data.meshes.new(name), rig_name)
    bm = bmesh.new()
    try:
        for p in points:
            bmesh.ops.create_icosphere(bm, subdivisions=1, radius=radius, matrix=Matrix.Translation(p.tolist()))
        bm.to_mesh(mesh)
    finally:
        bm.free()
    obj = _new_object(name, mesh, coll, rig_name)
    mesh.materials.append(_material("capture"))
    return obj


def animate(rig: Rig, trajectory: Trajectory, scene=None) -> list[int]:
    """Key the rig along ``trajectory``: sample i at frame 1 + i, at 1/dt fps (LINEAR), a
    timeline marker per capture, the camera's path as the curve "<name>_CameraPath" and a dot at
    each capture position. Replaces a previous animation. Returns each capture's frame."""
    scene = scene or _scene_of(rig)
    joints = np.asarray(trajectory.joints, np.float64)
    if joints.ndim != 2 or joints.shape[1] != 6 or len(joints) == 0 or not np.all(np.isfinite(joints)):
        raise ValueError(f"the trajectory needs joints of shape (T, 6), T >= 1, finite; got {joints.shape}")
    if not trajectory.dt > 0:
        raise ValueError(f"the trajectory's dt must be positive, got {trajectory.dt}")
    if trajectory.mount != rig.mount:
        raise ValueError(f"the trajectory was planned with the camera mount '{trajectory.mount}' but the "
                         f"rig has '{rig.mount}'; rebuild the rig with the trajectory's mount")
    arm = bpy.data.objects[rig.armature]
    base_world = _check_matrix(trajectory.base_world, "the trajectory's base_world")
    if not np.allclose(_np(arm.matrix_world), base_world, atol=1e-6):
        raise ValueError("the trajectory was planned for another robot base placement than the rig's; "
                         "rebuild the rig with the trajectory's base_world")
    # the scene's clock: fps / fps_base = 1 / dt
    fps = max(1, round(1.0 / trajectory.dt))
    scene.render.fps, scene.render.fps_base = fps, fps * trajectory.dt
    scene.frame_start, scene.frame_end = 1, len(joints)
    # a fresh action with one LINEAR key per sample on each joint
    for action in [a for a in bpy.data.actions if a.get(TAG) == rig.name]:
        bpy.data.actions.remove(action)
    action = _tag(bpy.data.actions.new(f"{rig.name}_Action"), rig.name)
    if arm.animation_data is None:
        arm.animation_data_create()
    arm.animation_data.action = action
    frames = np.arange(1, len(joints) + 1, dtype=np.float64)
    linear = bpy.types.Keyframe.bl_rna.properties["interpolation"].enum_items["LINEAR"].value
    for i, bone in enumerate(BONES):
        fc = compat.action_fcurve(action, arm, f'pose.bones["{bone}"].rotation_euler', 2, group=bone)
        fc.keyframe_points.add(len(joints))
        fc.keyframe_points.foreach_set("co", np.stack([frames, joints[:, i]], 1).astype(np.float32).ravel())
        fc.keyframe_points.foreach_set("interpolation", np.full(len(joints), linear, np.int32))
        fc.update()
    # markers and the camera's path
    _remove_markers(scene, arm)
    capture_frames = []
    for cap in trajectory.captures:
        f = int(round(float(cap.time) / trajectory.dt)) + 1
        scene.timeline_markers.new(cap.name, frame=f)
        capture_frames.append(f)
    arm["auto3r_markers"] = [c.name for c in trajectory.captures]
    coll = bpy.data.collections[rig.collection]
    for suffix in ("_CameraPath", "_Captures"):
        old = bpy.data.objects.get(rig.name + suffix)
        if old is not None and old.get(TAG) == rig.name:
            data = old.data
            bpy.data.objects.remove(old, do_unlink=True)
            (bpy.data.curves if isinstance(data, bpy.types.Curve) else bpy.data.meshes).remove(data)
    centres = (base_world @ camera_pose(joints, rig.mount))[:, :3, 3]
    rig.camera_path = _path_curve(f"{rig.name}_CameraPath", coll, rig.name, centres).name
    if trajectory.captures:
        at = np.clip(np.array(capture_frames) - 1, 0, len(joints) - 1)
        _capture_dots(f"{rig.name}_Captures", coll, rig.name, centres[at])
    scene.frame_set(scene.frame_current)
    return capture_frames


# --- a Workbench picture of the rig ----------------------------------------------------------

def _rig_bounds(scene) -> tuple[np.ndarray, float]:
    """Centre and radius of the world bounding box of the robot collection's meshes and paths."""
    coll = bpy.data.collections.get(COLLECTION)
    objs = [o for o in (coll.all_objects if coll else ()) if o.type in ("MESH", "CURVE")]
    if not objs:
        raise ValueError("there is no robot rig in the scene to render; build one with build_rig first")
    depsgraph = bpy.context.evaluated_depsgraph_get()
    pts = []
    for o in objs:
        ev = o.evaluated_get(depsgraph)
        if o.type == "CURVE":        # a curve's bound_box can be stale: read its points
            local = np.array([tuple(p.co)[:3] for s in o.data.splines for p in s.points] or [(0.0, 0.0, 0.0)])
        else:
            local = np.array([tuple(c) for c in ev.bound_box])
        mw = _np(ev.matrix_world)
        pts.append(local @ mw[:3, :3].T + mw[:3, 3])
    pts = np.concatenate(pts)
    lo, hi = pts.min(0), pts.max(0)
    return (lo + hi) / 2, float(np.linalg.norm(hi - lo) / 2)


def render_rig_workbench(path: str | os.PathLike, scene=None, resolution=(960, 720),
                         camera_location=None) -> Path:
    """Render the scene with Workbench (solid, studio light, material colours) from an overview
    camera looking at the rig and its table; write a PNG to ``path``. The scene's camera and
    render settings are restored afterwards and the overview camera is removed."""
    scene = scene or bpy.context.scene
    path = Path(os.fspath(path)).expanduser().resolve()
    path.parent.mkdir(parents=True, exist_ok=True)
    w, h = int(resolution[0]), int(resolution[1])
    if w < 8 or h < 8:
        raise ValueError(f"the resolution must be at least 8x8 pixels, got {resolution}")
    center, radius = _rig_bounds(scene)
    lens, sensor = 35.0, 36.0
    fov = 2 * math.atan(sensor / 2 / lens * min(1.0, h / w))
    if camera_location is None:
        az, el = math.radians(-40.0), math.radians(24.0)
        dist = 1.05 * radius / math.sin(fov / 2)
        camera_location = center + dist * np.array([math.cos(el) * math.sin(az), -math.cos(el) * math.cos(az),
                                                    math.sin(el)])
    cam_data = bpy.data.cameras.new("Auto3R Overview")
    cam_data.lens, cam_data.sensor_width, cam_data.sensor_fit = lens, sensor, "HORIZONTAL"
    cam_data.clip_start, cam_data.clip_end = 0.01, 100.0
    cam = bpy.data.objects.new("Auto3R Overview", cam_data)
    scene.collection.objects.link(cam)
    cam.matrix_world = _m(opengl_from_opencv(look_at(np.asarray(camera_location, np.float64), center)))
    r, sh = scene.render, scene.display.shading
    world = bpy.data.worlds.get("Auto3R Overview") or bpy.data.worlds.new("Auto3R Overview")
    world.color = (0.05, 0.05, 0.055)
    saved = (scene.world, scene.camera, r.engine, r.resolution_x, r.resolution_y, r.resolution_percentage, r.filepath,
             r.image_settings.file_format, r.film_transparent, sh.light, sh.color_type, sh.show_shadows,
             sh.show_cavity, scene.display.render_aa)
    try:
        scene.world, scene.camera = world, cam
        r.engine = "BLENDER_WORKBENCH"
        r.resolution_x, r.resolution_y, r.resolution_percentage = w, h, 100
        r.film_transparent = False
        r.image_settings.file_format = "PNG"
        r.filepath = str(path)
        sh.light, sh.color_type = "STUDIO", "MATERIAL"
        sh.show_shadows, sh.show_cavity = False, True
        scene.display.render_aa = "8"
        with bpy.context.temp_override(scene=scene):
            bpy.ops.render.render(write_still=True, scene=scene.name)
    finally:
        (scene.world, scene.camera, r.engine, r.resolution_x, r.resolution_y, r.resolution_percentage, r.filepath,
         r.image_settings.file_format, r.film_transparent, sh.light, sh.color_type, sh.show_shadows,
         sh.show_cavity, scene.display.render_aa) = saved
        bpy.data.objects.remove(cam, do_unlink=True)
        bpy.data.cameras.remove(cam_data)
        bpy.data.worlds.remove(world)
    return path
