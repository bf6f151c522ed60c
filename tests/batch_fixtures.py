"""Make a folder of small real mesh files for batch tests and benchmarks (with Blender's own
exporters): python tests/batch_fixtures.py DIR

    DIR/props/crate.obj (+ crate.mtl, crate_checker.png: a textured box)
    DIR/props/gem.glb   DIR/props/ring.ply   DIR/props/cone.stl   DIR/props/monkey.fbx
    DIR/shelf.blend     (objects Bottle and Cube: ``shelf.blend:Bottle`` names one)
    DIR/other/cone.stl  (the same file name in another folder)
    DIR/bad/broken.glb  (not a glTF file)   DIR/bad/empty.obj (0 bytes)
"""
from __future__ import annotations

import os
from pathlib import Path
import sys


def _material(bpy, name, rgb, image=None):
    m = bpy.data.materials.new(name)
    m.use_nodes = True
    bsdf = m.node_tree.nodes["Principled BSDF"]
    bsdf.inputs["Base Color"].default_value = (*rgb, 1.0)
    if image is not None:
        tex = m.node_tree.nodes.new("ShaderNodeTexImage")
        tex.image = image
        m.node_tree.links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
    return m


def _checker(bpy, path: Path, n: int = 64):
    import numpy as np
    img = bpy.data.images.new("crate_checker", n, n)
    y, x = np.mgrid[0:n, 0:n]
    c = ((x // 8 + y // 8) % 2).astype(np.float32)
    px = np.stack([0.9 * c + 0.1, 0.5 * c + 0.2, 0.1 + 0 * c, 1 + 0 * c], -1)
    img.pixels.foreach_set(px.ravel())
    img.filepath_raw = str(path)
    img.file_format = "PNG"
    img.save()
    return img


def _only(bpy, obj):
    for o in bpy.context.view_layer.objects:
        o.select_set(o == obj)
    bpy.context.view_layer.objects.active = obj


def make_fixtures(root) -> Path:
    import bpy
    root = Path(root)
    for d in ("props", "other", "bad"):
        (root / d).mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    ops = bpy.ops
    ops.mesh.primitive_cube_add(size=1.0)
    crate = bpy.context.object
    crate.data.materials.append(_material(bpy, "crate", (1, 1, 1), _checker(bpy, root / "props" / "crate_checker.png")))
    _only(bpy, crate)
    ops.wm.obj_export(filepath=str(root / "props" / "crate.obj"), export_selected_objects=True, path_mode="RELATIVE")
    ops.mesh.primitive_ico_sphere_add(subdivisions=2, radius=0.6, location=(3, 0, 0))
    gem = bpy.context.object
    gem.data.materials.append(_material(bpy, "gem", (0.1, 0.5, 0.9)))
    _only(bpy, gem)
    ops.export_scene.gltf(filepath=str(root / "props" / "gem.glb"), use_selection=True, export_format="GLB")
    ops.mesh.primitive_torus_add(major_radius=0.6, minor_radius=0.2, location=(6, 0, 0))
    ring = bpy.context.object
    _only(bpy, ring)
    ops.wm.ply_export(filepath=str(root / "props" / "ring.ply"), export_selected_objects=True)
    ops.mesh.primitive_cone_add(radius1=0.5, depth=1.0, location=(9, 0, 0))
    cone = bpy.context.object
    _only(bpy, cone)
    ops.wm.stl_export(filepath=str(root / "props" / "cone.stl"), export_selected_objects=True)
    ops.mesh.primitive_cone_add(radius1=0.4, radius2=0.1, depth=1.2, vertices=6, location=(12, 0, 0))
    _only(bpy, bpy.context.object)
    ops.wm.stl_export(filepath=str(root / "other" / "cone.stl"), export_selected_objects=True)
    ops.mesh.primitive_monkey_add(size=1.0, location=(15, 0, 0))
    monkey = bpy.context.object
    monkey.data.materials.append(_material(bpy, "monkey", (0.8, 0.3, 0.1)))
    _only(bpy, monkey)
    ops.export_scene.fbx(filepath=str(root / "props" / "monkey.fbx"), use_selection=True)
    # the .blend: a new file with two objects
    bpy.ops.wm.read_factory_settings(use_empty=True)
    ops.mesh.primitive_cylinder_add(radius=0.3, depth=1.0, vertices=24)
    bottle = bpy.context.object
    bottle.name = "Bottle"
    bottle.data.materials.append(_material(bpy, "glass", (0.2, 0.7, 0.3)))
    ops.mesh.primitive_cube_add(size=0.5, location=(2, 0, 0))
    bpy.context.object.name = "Cube"
    bpy.ops.wm.save_as_mainfile(filepath=str(root / "shelf.blend"), copy=True)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    (root / "bad" / "broken.glb").write_bytes(b"glTF\x02\x00\x00\x00" + os.urandom(200))
    (root / "bad" / "empty.obj").write_bytes(b"")
    return root


if __name__ == "__main__":
    make_fixtures(sys.argv[1])
    sys.stdout.flush()
    os._exit(0)
