"""The fallback splat display for Blender 4.2-5.2 (no native Gaussian splats): Geometry Nodes + material.

``Auto3R Gaussian Points`` (the modifier's node group) instances, on every Gaussian with opacity
above ``MIN_DRAW_OPACITY``, an icosahedron of circumradius ``SPLAT_EXTENT`` (its faces lie at
>= 3 sigma), rotated by ``rotation`` and scaled by ``scale`` (sigma), and realises them. It stores
on each realised vertex ``splat_p`` (the vertex in the instance's unit space: sigma units, so
interpolated across a face it is the exact unit-space position of any surface point) and the
rows of the instance's inverse linear map ``splat_m0..2`` (``R^T / sigma``).

The splat shader (node group ``Auto3R Splat Shader``, used by every palette material) shades the
ray's entry (back faces are transparent): with ``p = splat_p`` and ``d`` the incoming direction
mapped into unit space by the rows and renormalised, the squared Mahalanobis distance of the ray
from the centre is ``m2 = |p|^2 - (p.d)^2`` and the splat's alpha is ``opacity * exp(-m2 / 2)``,
the 3DGS ray-Gaussian alpha. Output: mix(Transparent, Emission(Col), alpha); ``Col`` is the SH
band-0 colour, stored linear (sRGB-decoded), which matched the core rasterizer best.

Each splat is two transparent surfaces for Cycles: a scene that renders Gaussians needs
``cycles.transparent_max_bounces`` of about twice the splats a ray crosses
(:func:`configure_cycles`, ``SPLAT_TRANSPARENT_BOUNCES``); the add-on never changes a user's scene.

The palette materials (``Auto3R Gaussian Palette NNN``, 5 levels per channel, picked per face by
the point attribute ``palette``) carry the quantised colour as their viewport colour, so Solid
mode (Material colour) shows the colours too; ``Col`` stays the mesh's active colour for Solid's
Attribute colour.
"""
from __future__ import annotations

import math

import bpy
import numpy as np

from . import compat
from ..core.mathutil import srgb_to_linear

POINTS_GROUP = "Auto3R Gaussian Points"
SHADER_GROUP = "Auto3R Splat Shader"
POINTS_MATERIAL = "Auto3R Gaussian"      # prefix of the palette materials
POINTS_MODIFIER = "Auto3R Points"
PALETTE_LEVELS = 5                       # per channel: 125 palette materials
PALETTE_ATTRIBUTE = "palette"
MIN_DRAW_OPACITY = 1.0 / 255.0           # the core rasterizer's alpha cut-off
SIGMA_CUTOFF = 3.0                       # splats are drawn out to 3 sigma, as by the rasterizer
# circumradius of the icosahedron whose faces (inradius = 0.795 circumradius) lie at 3 sigma
SPLAT_EXTENT = SIGMA_CUTOFF / math.sqrt((5 + 2 * math.sqrt(5)) / 15)
SPLAT_TRANSPARENT_BOUNCES = 256
VERSION_TAG = "auto3r_version"           # node groups are rebuilt when this changes
GROUP_VERSION = 3


def palette_index(rgb: np.ndarray) -> np.ndarray:
    """(N,) int32 palette slot of sRGB colours in [0, 1] (PALETTE_LEVELS per channel)."""
    q = np.clip(np.floor(np.asarray(rgb, np.float64) * PALETTE_LEVELS), 0, PALETTE_LEVELS - 1).astype(np.int32)
    return (q[:, 0] * PALETTE_LEVELS + q[:, 1]) * PALETTE_LEVELS + q[:, 2]


def configure_cycles(scene, bounces: int = SPLAT_TRANSPARENT_BOUNCES) -> None:
    """Let Cycles in ``scene`` see through overlapping fallback splats (only raises the limit)."""
    cy = scene.cycles
    cy.transparent_max_bounces = max(int(cy.transparent_max_bounces), bounces)


def _current(group) -> bool:
    return group is not None and group.get(VERSION_TAG) == GROUP_VERSION


def _fresh_group(name: str, kind: str):
    group = bpy.data.node_groups.get(name)
    if group is not None:
        group.name = name + " (old)"  # users keep the old one; new objects get the new one
    group = bpy.data.node_groups.new(name, kind)
    group[VERSION_TAG] = GROUP_VERSION
    return group


def _socket(group, name: str, in_out: str, socket_type: str):
    return group.interface.new_socket(name, in_out=in_out, socket_type=socket_type)


def _op(group, op: str, *args, vector: bool = False):
    """A (Vector) Math node of ``op`` on ``args``: sockets are linked, numbers set as defaults."""
    nd = group.nodes.new("ShaderNodeVectorMath" if vector else "ShaderNodeMath")
    nd.operation = op
    for i, v in enumerate(args):
        if hasattr(v, "is_linked"):
            group.links.new(v, nd.inputs[i])
        else:
            nd.inputs[i].default_value = v
    return nd


def _layout(nodes):
    for i, nd in enumerate(nodes):
        nd.location = (180 * (i % 12), -220 * (i // 12))


def shader_group():
    """Shader node group: splat alpha from the ray (see the module doc) -> Shader."""
    group = bpy.data.node_groups.get(SHADER_GROUP)
    if _current(group):
        return group
    group = _fresh_group(SHADER_GROUP, "ShaderNodeTree")
    _socket(group, "Shader", 'OUTPUT', 'NodeSocketShader')
    nodes, links = group.nodes, group.links
    out = nodes.new("NodeGroupOutput")

    def attr(name):
        nd = nodes.new("ShaderNodeAttribute")
        nd.attribute_name = name
        return nd

    def vmath(op, *args):
        return _op(group, op, *args, vector=True)

    def fmath(op, *args):
        return _op(group, op, *args)

    p = attr("splat_p").outputs["Vector"]
    geo = nodes.new("ShaderNodeNewGeometry")
    to_obj = nodes.new("ShaderNodeVectorTransform")
    to_obj.vector_type = 'VECTOR'
    to_obj.convert_from, to_obj.convert_to = 'WORLD', 'OBJECT'
    links.new(geo.outputs["Incoming"], to_obj.inputs["Vector"])
    d_obj = to_obj.outputs["Vector"]
    comb = nodes.new("ShaderNodeCombineXYZ")
    for i, axis in enumerate("XYZ"):
        row = attr(f"splat_m{i}").outputs["Vector"]
        links.new(vmath('DOT_PRODUCT', row, d_obj).outputs["Value"], comb.inputs[axis])
    d = vmath('NORMALIZE', comb.outputs["Vector"]).outputs["Vector"]
    pp = vmath('DOT_PRODUCT', p, p).outputs["Value"]
    pd = vmath('DOT_PRODUCT', p, d).outputs["Value"]
    m2 = fmath('SUBTRACT', pp, fmath('MULTIPLY', pd, pd).outputs[0]).outputs[0]
    gauss = fmath('EXPONENT', fmath('MULTIPLY', m2, -0.5).outputs[0]).outputs[0]
    alpha = fmath('MULTIPLY', gauss, attr("opacity").outputs["Fac"]).outputs[0]
    front = fmath('SUBTRACT', 1.0, geo.outputs["Backfacing"]).outputs[0]
    fac = fmath('MULTIPLY', alpha, front)
    fac.use_clamp = True
    emission = nodes.new("ShaderNodeEmission")
    links.new(attr("Col").outputs["Color"], emission.inputs["Color"])
    emission.inputs["Strength"].default_value = 1.0
    transparent = nodes.new("ShaderNodeBsdfTransparent")
    mix = nodes.new("ShaderNodeMixShader")
    links.new(fac.outputs[0], mix.inputs[0])
    links.new(transparent.outputs[0], mix.inputs[1])
    links.new(emission.outputs[0], mix.inputs[2])
    links.new(mix.outputs[0], out.inputs[0])
    _layout(list(nodes))
    return group


def palette_materials() -> list:
    """The shared palette: material k has the viewport colour of palette slot k and the splat shader."""
    mats = []
    n = PALETTE_LEVELS
    shader = shader_group()
    for k in range(n ** 3):
        name = f"{POINTS_MATERIAL} Palette {k:03d}"
        mat = bpy.data.materials.get(name)
        if mat is None or mat.get(VERSION_TAG) != GROUP_VERSION:
            if mat is None:
                mat = compat.new_node_material(name)
            mat[VERSION_TAG] = GROUP_VERSION
            r, g, b = (k // (n * n)) % n, (k // n) % n, k % n
            mat.diffuse_color = (*[srgb_to_linear((v + 0.5) / n) for v in (r, g, b)], 1.0)
            nodes, links = mat.node_tree.nodes, mat.node_tree.links
            nodes.clear()
            grp = nodes.new("ShaderNodeGroup")
            grp.node_tree = shader
            out = nodes.new("ShaderNodeOutputMaterial")
            out.location = (300, 0)
            links.new(grp.outputs[0], out.inputs["Surface"])
        mats.append(mat)
    return mats


def _named(group, name: str, data_type: str):
    """A Named Attribute node's output."""
    nd = group.nodes.new("GeometryNodeInputNamedAttribute")
    nd.data_type = data_type
    nd.inputs["Name"].default_value = name
    return nd.outputs["Attribute"]


def _store(group, geometry, name: str, data_type: str, value, domain: str = 'POINT'):
    """``geometry`` with attribute ``name`` set to ``value``."""
    nd = group.nodes.new("GeometryNodeStoreNamedAttribute")
    nd.data_type, nd.domain = data_type, domain
    nd.inputs["Name"].default_value = name
    group.links.new(geometry, nd.inputs["Geometry"])
    group.links.new(value, nd.inputs["Value"])
    return nd.outputs["Geometry"]


def _remove_attributes(group, geometry, names):
    """``geometry`` without the attributes ``names``."""
    for name in names:
        rm = group.nodes.new("GeometryNodeRemoveAttribute")
        rm.inputs["Name"].default_value = name
        group.links.new(geometry, rm.inputs["Geometry"])
        geometry = rm.outputs["Geometry"]
    return geometry


def _store_inverse_rows(group, points, scale, rotation):
    """``points`` with ``splat_m0..2``, the rows of the inverse linear map (R S)^-1 = S^-1 R^T:
    row i = (R e_i) / sigma_i."""
    nodes, links = group.nodes, group.links
    sep = nodes.new("ShaderNodeSeparateXYZ")
    links.new(scale, sep.inputs[0])
    for i, axis in enumerate("XYZ"):
        rot = nodes.new("FunctionNodeRotateVector")
        rot.inputs["Vector"].default_value = tuple(float(j == i) for j in range(3))
        links.new(rotation, rot.inputs["Rotation"])
        row = nodes.new("ShaderNodeVectorMath")
        row.operation = 'SCALE'
        links.new(rot.outputs[0], row.inputs[0])
        inv = _op(group, 'DIVIDE', 1.0, sep.outputs[axis])
        links.new(inv.outputs[0], row.inputs["Scale"])
        points = _store(group, points, f"splat_m{i}", 'FLOAT_VECTOR', row.outputs["Vector"])
    return points


def points_group():
    """Geometry Nodes: one oriented, scaled icosahedron per visible Gaussian (see the module doc)."""
    group = bpy.data.node_groups.get(POINTS_GROUP)
    if _current(group):
        return group
    group = _fresh_group(POINTS_GROUP, "GeometryNodeTree")
    _socket(group, "Geometry", 'INPUT', 'NodeSocketGeometry')
    _socket(group, "Geometry", 'OUTPUT', 'NodeSocketGeometry')
    nodes, links = group.nodes, group.links
    g_in, g_out = nodes.new("NodeGroupInput"), nodes.new("NodeGroupOutput")
    scale = _named(group, "scale", 'FLOAT_VECTOR')
    rotation = _named(group, "rotation", 'QUATERNION')
    visible = nodes.new("FunctionNodeCompare")
    visible.data_type, visible.operation = 'FLOAT', 'GREATER_THAN'
    visible.inputs["B"].default_value = MIN_DRAW_OPACITY
    links.new(_named(group, "opacity", 'FLOAT'), visible.inputs["A"])
    # only what the display needs is copied to the ~12 vertices per Gaussian of the realised splats
    source = _remove_attributes(group, g_in.outputs[0], ["sh_dc"] + [f"f_rest_{i}" for i in range(45)])
    points = _store_inverse_rows(group, source, scale, rotation)
    ico = nodes.new("GeometryNodeMeshIcoSphere")
    ico.inputs["Radius"].default_value = SPLAT_EXTENT
    ico.inputs["Subdivisions"].default_value = 1
    unit = _store(group, ico.outputs["Mesh"], "splat_p", 'FLOAT_VECTOR',
                  nodes.new("GeometryNodeInputPosition").outputs[0])
    instance = nodes.new("GeometryNodeInstanceOnPoints")
    links.new(points, instance.inputs["Points"])
    links.new(visible.outputs["Result"], instance.inputs["Selection"])
    links.new(unit, instance.inputs["Instance"])
    links.new(rotation, instance.inputs["Rotation"])
    links.new(scale, instance.inputs["Scale"])
    instances = _remove_attributes(group, instance.outputs["Instances"], ("scale", "rotation"))
    realize = nodes.new("GeometryNodeRealizeInstances")
    links.new(instances, realize.inputs["Geometry"])
    # Joining the (face-less) input mesh first, then setting the index, gives the output its material list (the palette)
    # and its active colour attribute; realised instances alone would carry neither.
    join = nodes.new("GeometryNodeJoinGeometry")
    links.new(realize.outputs["Geometry"], join.inputs["Geometry"])
    links.new(source, join.inputs["Geometry"])  # the last link is the first input
    set_index = nodes.new("GeometryNodeSetMaterialIndex")
    links.new(join.outputs["Geometry"], set_index.inputs["Geometry"])
    links.new(_named(group, PALETTE_ATTRIBUTE, 'INT'), set_index.inputs["Material Index"])
    links.new(set_index.outputs["Geometry"], g_out.inputs[0])
    _layout(list(nodes))
    return group


def add_points_display(obj):
    """Add (once) the modifier that draws the Gaussians of mesh ``obj`` as splats; returns it."""
    mesh = obj.data
    if len(mesh.materials) == 0 or mesh.materials[0] is None or mesh.materials[0].get(VERSION_TAG) != GROUP_VERSION:
        mesh.materials.clear()
        for mat in palette_materials():
            mesh.materials.append(mat)
    mod = obj.modifiers.get(POINTS_MODIFIER)
    if mod is None:
        mod = obj.modifiers.new(POINTS_MODIFIER, 'NODES')
    if not _current(mod.node_group):
        mod.node_group = points_group()
    return mod
