"""Every difference between the Blender versions Auto3R supports (4.2 LTS .. 5.3), in one place.

Other modules ask these flags and helpers instead of comparing ``bpy.app.version`` themselves.

- Python: 3.11 in Blender 4.2-5.0, 3.13 from 5.1 (so numpy 1.26 vs numpy 2).
- Materials and worlds are always node-based from 5.0 (``use_nodes`` is deprecated there).
- The compositor: 4.2-4.5 use ``scene.node_tree`` (``scene.use_nodes``) with a File Output node
  of ``file_slots``; 5.0+ use a compositing node group with ``file_output_items``: the scene's
  ``compositing_node_group`` in 5.0-5.2, the node group of a compositor effect
  (``scene.compositor_effects``) from 5.3, where ``compositing_node_group`` is deprecated. 5.3's
  compositor runs on the GPU by default (headless: EGL errors on stderr); captures use the CPU.
- Native Gaussian splats (POINTCLOUD objects with ``radiance:*`` attributes that Cycles renders as
  splats, read and written by ``wm.ply_import`` / ``wm.ply_export``): 5.3+. 4.2 has POINTCLOUD
  objects too, but no ``PointCloud.type`` or ``resize()`` and Cycles draws their points as
  spheres, so before 5.3 Gaussians are a point mesh with a splat display (``splat_display``).
"""
from __future__ import annotations

import bpy

VERSION: tuple[int, int, int] = tuple(bpy.app.version)

NODES_ALWAYS_ON = VERSION >= (5, 0, 0)
COMPOSITOR_NODE_GROUP = VERSION >= (5, 0, 0)
COMPOSITOR_EFFECTS = "compositor_effects" in bpy.types.Scene.bl_rna.properties
NATIVE_SPLATS = VERSION >= (5, 3, 0)


def new_node_material(name: str):
    """A new material with a node tree on every version."""
    mat = bpy.data.materials.new(name)
    if not NODES_ALWAYS_ON:
        mat.use_nodes = True
    return mat


def enable_world_nodes(world) -> None:
    if not NODES_ALWAYS_ON and not world.use_nodes:
        world.use_nodes = True


def scene_compositor(scene):
    """The compositing node group that renders of ``scene`` run (5.0+), or None."""
    if COMPOSITOR_EFFECTS:
        effect = scene.compositor_effects.active
        return effect.node_group if effect is not None else None
    return scene.compositing_node_group


def set_scene_compositor(scene, group) -> None:
    """Make ``group`` (or None) the compositing node group of ``scene``'s renders (5.0+)."""
    if not COMPOSITOR_EFFECTS:
        scene.compositing_node_group = group
        return
    effects = scene.compositor_effects
    if group is None:
        effects.clear()
        return
    effect = effects.active or effects.new(name="Auto3R")
    effect.node_group = group
    effect.enable_for_render = True


def use_cpu_compositor(scene) -> None:
    """Composite ``scene``'s renders on the CPU (5.3 defaults to the GPU, which a headless
    machine lacks: each render then prints EGL errors)."""
    if "compositor_device" in scene.render.bl_rna.properties:
        scene.render.compositor_device = 'CPU'


# --- animation: 4.4+ actions are layered and slotted; 5.0 removed ``Action.fcurves`` ----------

SLOTTED_ACTIONS = "fcurve_ensure_for_datablock" in bpy.types.Action.bl_rna.functions


def action_fcurve(action, datablock, data_path: str, index: int = 0, group: str = ""):
    """The F-curve of ``action`` for ``datablock``'s ``data_path[index]``, created if needed.
    ``action`` must already be ``datablock.animation_data.action``; on 4.4+ its slot, layer and
    keyframe strip are made here too. ``group`` names the channel group (5.0+ and 4.2-4.3)."""
    if not SLOTTED_ACTIONS:
        fc = action.fcurves.find(data_path, index=index)
        return fc or action.fcurves.new(data_path, index=index, action_group=group)
    params = bpy.types.Action.bl_rna.functions["fcurve_ensure_for_datablock"].parameters
    kw = {"group_name": group} if group and "group_name" in params else {}
    return action.fcurve_ensure_for_datablock(datablock, data_path, index=index, **kw)


def import_fbx(filepath: str) -> None:
    """FBX import: the Python add-on (io_scene_fbx, every version here), else the C++ importer."""
    if "fbx" in dir(bpy.ops.import_scene):
        bpy.ops.import_scene.fbx(filepath=filepath)
    else:
        bpy.ops.wm.fbx_import(filepath=filepath)
