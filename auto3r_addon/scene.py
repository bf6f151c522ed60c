"""Scene set-up on the Blender side: the default target object, mesh import, object bounds.

This module and :mod:`.capture` are the only places (with the UI) that import bpy.
Every user-facing failure is a ``ValueError`` whose one-line message says what to do.
"""
from __future__ import annotations

import math
import os
from pathlib import Path

import bpy
import numpy as np

from . import compat
from ..core.assets.meshfiles import SUPPORTED_MESH_EXTENSIONS, read_off, split_blend_object
from ..core.assets.meshfiles import check_mesh_path as _check_file
from ..core.scan.setup import ObjectGeometry

#: Default object parameters (deterministic: no random seeds anywhere).
DEFAULT_NOISE_SCALE = 2.5
DEFAULT_COLORS = (  # saturated ColorRamp stops (linear RGBA)
    (0.80, 0.06, 0.03, 1.0),   # red
    (0.95, 0.55, 0.02, 1.0),   # orange-yellow
    (0.05, 0.45, 0.10, 1.0),   # green
    (0.03, 0.12, 0.75, 1.0),   # blue
)


def reset_scene() -> None:
    """Factory-fresh, empty scene (drops every object, material, image ...)."""
    bpy.ops.wm.read_factory_settings(use_empty=True)


def _scene():
    return bpy.context.scene


def _deselect_all(scene) -> None:
    for o in scene.objects:
        if o is not None:          # a view layer lists removed objects as None until it updates
            o.select_set(False)


def _make_active(obj) -> None:
    view_layer = bpy.context.view_layer
    _deselect_all(view_layer)
    obj.select_set(True)
    view_layer.objects.active = obj


def principled_material(name: str):
    """A new node material holding only Principled BSDF -> Material Output:
    (material, nodes, links, bsdf)."""
    mat = compat.new_node_material(name)
    nt = mat.node_tree
    nodes, links = nt.nodes, nt.links
    nodes.clear()
    out = nodes.new("ShaderNodeOutputMaterial")
    bsdf = nodes.new("ShaderNodeBsdfPrincipled")
    links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
    return mat, nodes, links, bsdf


def _default_material(name: str) -> "bpy.types.Material":
    """Principled BSDF whose base colour is a noise texture through a 4-colour ramp."""
    mat, nodes, links, bsdf = principled_material(name)
    bsdf.inputs["Roughness"].default_value = 0.5
    if "Metallic" in bsdf.inputs:
        bsdf.inputs["Metallic"].default_value = 0.0
    texco = nodes.new("ShaderNodeTexCoord")
    noise = nodes.new("ShaderNodeTexNoise")
    if hasattr(noise, "noise_dimensions"):
        noise.noise_dimensions = "3D"
    noise.inputs["Scale"].default_value = DEFAULT_NOISE_SCALE
    noise.inputs["Detail"].default_value = 1.0
    noise.inputs["Roughness"].default_value = 0.5
    if "Distortion" in noise.inputs:
        noise.inputs["Distortion"].default_value = 0.0
    ramp = nodes.new("ShaderNodeValToRGB")
    cr = ramp.color_ramp
    cr.interpolation = "LINEAR"
    # Noise 'Fac' concentrates around 0.5: spread the stops over its typical range.
    positions = np.linspace(0.36, 0.64, len(DEFAULT_COLORS))
    while len(cr.elements) < len(DEFAULT_COLORS):
        cr.elements.new(0.5)
    for el, pos, col in zip(cr.elements, positions, DEFAULT_COLORS):
        el.position = float(pos)
        el.color = col
    # Object coordinates: the pattern is fixed to the object, independent of its bounds.
    links.new(texco.outputs["Object"], noise.inputs["Vector"])
    links.new(noise.outputs["Fac"], ramp.inputs["Fac"])
    links.new(ramp.outputs["Color"], bsdf.inputs["Base Color"])
    return mat


def build_default_object(name: str = "Suzanne") -> "bpy.types.Object":
    """The built-in scan target: a smooth, subdivided Suzanne with a colourful procedural
    material (appearance matters for reconstruction). Deterministic."""
    scene = _scene()
    mesh = bpy.data.meshes.new(name)
    obj = bpy.data.objects.new(name, mesh)
    scene.collection.objects.link(obj)
    _make_active(obj)
    # Build Suzanne's geometry into our mesh through bmesh (no operator context needed).
    import bmesh
    bm = bmesh.new()
    try:
        bmesh.ops.create_monkey(bm)
        bm.to_mesh(mesh)
    finally:
        bm.free()
    mod = obj.modifiers.new("Subdivision", "SUBSURF")
    mod.levels = 2
    mod.render_levels = 2
    # Apply it, so viewport, render, bounds and any mesh export see the same surface.
    with bpy.context.temp_override(object=obj, active_object=obj):
        bpy.ops.object.modifier_apply(modifier=mod.name)
    mesh = obj.data
    mesh.polygons.foreach_set("use_smooth", np.ones(len(mesh.polygons), dtype=bool))
    mesh.update()
    obj.data.materials.append(_default_material(f"{name}_Material"))
    return obj


# --- import -------------------------------------------------------------------------------

def _import_file(path: Path, blend_object: str | None = None) -> None:
    ext = path.suffix.lower()
    fp = str(path)
    if ext == ".blend":
        _append_blend(fp, blend_object)
        return
    if ext == ".obj":
        bpy.ops.wm.obj_import(filepath=fp)
    elif ext in (".glb", ".gltf"):
        bpy.ops.import_scene.gltf(filepath=fp)
    elif ext == ".ply":
        bpy.ops.wm.ply_import(filepath=fp)
    elif ext == ".stl":
        bpy.ops.wm.stl_import(filepath=fp)
    elif ext == ".fbx":
        compat.import_fbx(fp)
    elif ext == ".off":
        _import_off(path)
    else:  # pragma: no cover - checked by the caller
        raise AssertionError(ext)


def _import_off(path: Path) -> None:
    """An OFF mesh as one object (Blender has no OFF importer); its coordinates as they are."""
    verts, faces = read_off(path)
    me = bpy.data.meshes.new(path.stem)
    me.from_pydata(verts.tolist(), [], faces)
    me.validate()
    me.update()
    bpy.context.scene.collection.objects.link(bpy.data.objects.new(path.stem, me))


def _append_blend(fp: str, name: str | None) -> None:
    """Append the named object of a .blend file, or every mesh object it renders, to the scene."""
    try:
        with bpy.data.libraries.load(fp, link=False) as (src, dst):
            names = list(src.objects)
            if name is not None and name not in names:
                listed = ", ".join(repr(n) for n in names[:8]) + (" ..." if len(names) > 8 else "")
                raise ValueError(f"{Path(fp).name!r} has no object {name!r} (it has {listed or 'no objects'}); "
                                 f"name one of them after the file: {Path(fp).name}:NAME")
            dst.objects = [name] if name is not None else names
    except OSError as e:
        raise RuntimeError(str(e)) from None
    scene = _scene()
    for o in dst.objects:
        if o is not None and (name is not None or (o.type == "MESH" and not o.hide_render)):
            scene.collection.objects.link(o)
    bpy.context.view_layer.update()


def _remove_objects(objs, with_data: bool = False) -> None:
    """Delete objects (and, with ``with_data``, their mesh data once no longer used)."""
    for o in objs:
        try:
            data = o.data if with_data else None
            bpy.data.objects.remove(o, do_unlink=True)
            if isinstance(data, bpy.types.Mesh) and data.users == 0:
                bpy.data.meshes.remove(data)
        except ReferenceError:
            pass


def check_mesh_path(path: str | os.PathLike) -> Path:
    """ValueError unless ``path`` is an existing file of a type :func:`import_mesh` reads
    (``shelf.blend:Chair`` names one object of a .blend file)."""
    return _check_file(split_blend_object(os.fspath(path))[0])


def import_mesh(path: str | os.PathLike) -> "bpy.types.Object":
    """Import a mesh file into the current scene and return it as ONE mesh object.

    Several imported mesh objects are joined; imported empties, lights, cameras ... are
    deleted (mesh world transforms are kept). Raises ``ValueError`` (message says what to do)
    for a missing file, an unsupported extension, or an import with no usable surface.
    """
    spec, blend_object = split_blend_object(os.fspath(path))
    path = _check_file(spec)
    supported = ", ".join(SUPPORTED_MESH_EXTENSIONS)
    before = set(bpy.data.objects)
    try:
        _import_file(path.resolve(), blend_object)
    except RuntimeError as e:  # operator reported an error
        new = [o for o in bpy.data.objects if o not in before]
        _remove_objects(new, with_data=True)
        msg = str(e).strip().splitlines()[-1] if str(e).strip() else "unknown error"
        msg = msg[len("Error: "):] if msg.startswith("Error: ") else msg
        raise ValueError(f"could not import {path.name!r} ({msg}); check the file opens in Blender") from None
    new = [o for o in bpy.data.objects if o not in before]
    meshes = [o for o in new if o.type == "MESH"]
    others = [o for o in new if o.type != "MESH"]
    if not meshes:
        _remove_objects(new, with_data=True)
        found = f"only {len(others)} non-mesh objects" if others else "nothing"
        raise ValueError(f"{path.name!r} contains no mesh ({found} was imported); "
                         f"export the model as a surface mesh ({supported})")
    # Freeze world transforms, then drop non-mesh helpers (glTF empties, lights, cameras).
    for o in meshes:
        mw = o.matrix_world.copy()
        o.parent = None
        o.matrix_world = mw
    _remove_objects(others)
    bpy.context.view_layer.update()
    if len(meshes) > 1:
        active = max(meshes, key=lambda o: len(o.data.vertices))
        view_layer = bpy.context.view_layer
        _deselect_all(view_layer)
        for o in meshes:
            o.select_set(True)
        view_layer.objects.active = active
        with bpy.context.temp_override(active_object=active, object=active,
                                       selected_objects=meshes, selected_editable_objects=meshes):
            bpy.ops.object.join()
        obj = active
    else:
        obj = meshes[0]
    mesh = obj.data
    if len(mesh.vertices) == 0 or len(mesh.polygons) == 0:
        what = "no vertices" if len(mesh.vertices) == 0 else "vertices but no faces: a point cloud or wire mesh"
        _remove_objects([obj], with_data=True)
        raise ValueError(f"{path.name!r} has an empty mesh ({what}); a scan needs a surface "
                         f"mesh with faces")
    try:
        object_bounds(obj)
    except ValueError as e:
        _remove_objects([obj], with_data=True)
        raise ValueError(f"{path.name!r}: {e}") from None
    _make_active(obj)
    return obj


# --- bounds -------------------------------------------------------------------------------

def evaluated_world_vertices(obj) -> np.ndarray:
    """World-space vertex positions (N, 3) float64 of the evaluated object (modifiers applied)."""
    depsgraph = bpy.context.evaluated_depsgraph_get()
    ev = obj.evaluated_get(depsgraph)
    mesh = ev.to_mesh()
    try:
        n = len(mesh.vertices)
        co = np.empty(n * 3, dtype=np.float32)
        if n:
            mesh.vertices.foreach_get("co", co)
    finally:
        ev.to_mesh_clear()
    co = co.reshape(-1, 3).astype(np.float64)
    mw = np.array(ev.matrix_world, dtype=np.float64)
    return co @ mw[:3, :3].T + mw[:3, 3]


def object_bounds(obj) -> tuple[np.ndarray, float]:
    """World-space bounding sphere of an object: (centre of the bounding box of its evaluated
    vertices, max vertex distance from that centre). ``ValueError`` if empty or zero-size."""
    g = object_geometry(obj)
    return g.center, g.radius


def object_geometry(obj) -> ObjectGeometry:
    """The scan's view of ``obj``: bounding sphere and vertex box of the evaluated object in world
    space. ``ValueError`` if it is not a mesh, empty, zero-size or has non-finite vertices."""
    if obj is None or getattr(obj, "type", None) != "MESH":
        raise ValueError(f"{getattr(obj, 'name', obj)!r} is not a mesh object; select a mesh")
    pts = evaluated_world_vertices(obj)
    if len(pts) == 0:
        raise ValueError(f"object {obj.name!r} has no vertices; choose an object with a surface")
    if not np.all(np.isfinite(pts)):
        raise ValueError(f"object {obj.name!r} has NaN/inf vertex positions; fix the mesh")
    center = 0.5 * (pts.min(0) + pts.max(0))
    radius = float(np.sqrt(((pts - center) ** 2).sum(1).max()))
    scale = max(1.0, float(np.abs(center).max()))
    if not radius > 1e-9 * scale:
        raise ValueError(f"object {obj.name!r} has zero size (all vertices at one point); "
                         f"scale it up or choose another object")
    return ObjectGeometry(center, radius, pts.min(0), pts.max(0))


def scale_to_size(obj, size: float) -> None:
    """Scale ``obj`` about its bounding-box centre so its bounding sphere is ``size`` wide."""
    if not (size > 0 and math.isfinite(size)):
        raise ValueError(f"object size must be positive, not {size!r}")
    g = object_geometry(obj)
    f = size / (2.0 * g.radius)
    c = np.asarray(g.center, np.float64)
    T = np.eye(4)
    T[:3, :3] *= f
    T[:3, 3] = c - f * c
    from mathutils import Matrix
    obj.matrix_world = Matrix(T.tolist()) @ obj.matrix_world
    bpy.context.view_layer.update()
