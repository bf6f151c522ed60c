"""Gaussian assets <-> Blender mesh objects (the only module that builds them in ``bpy.data``).

A Gaussian object is a mesh with one vertex per Gaussian and no edges or faces. Its POINT
attributes:

- ``Col``      FLOAT_COLOR: view-independent colour (sRGB as shown by 3DGS viewers) with
               alpha = opacity; the active colour, so Solid mode with *Attribute* colour shows it.
- ``opacity``  FLOAT: sigmoid(opacity_logit), in (0, 1).
- ``scale``    FLOAT_VECTOR: standard deviations exp(scales_log), in object units.
- ``rotation`` QUATERNION: unit (w, x, y, z), usable as Instance on Points' rotation.
- ``sh_dc``    FLOAT_VECTOR and ``f_rest_0`` .. ``f_rest_{3K-1}`` FLOAT: the raw SH coefficients
               (f_rest channel-major as in the 3DGS PLY), so colour survives a round trip unclipped.

The object's custom property ``auto3r_sh_degree`` marks it as a Gaussian object.

Loose vertices are not drawn in Object mode, so by default the object also gets a Geometry Nodes
modifier (``Auto3R Points``) that draws each Gaussian with opacity > 0.05 as a small icosphere of
radius mean(scale). Its faces take one of a shared palette of materials (``Auto3R Palette NNN``,
5 levels per channel) picked by the INT point attribute ``palette`` (the quantised colour), so the
colours show in the default Solid shading (Material colour); the palette materials read ``Col``
for Material Preview, Rendered and Cycles, and the realised mesh keeps ``Col`` for Solid's
Attribute colour. The mesh data itself is untouched by the modifier.
"""
from __future__ import annotations

import bpy
import numpy as np

from ..core.assets.formats import GaussianAsset, SH_REST_COUNT
from ..core.mathutil import logit, srgb_to_linear

SH_DEGREE_PROP = "auto3r_sh_degree"


def _add_attribute(mesh, name: str, data_type: str, values: np.ndarray, key: str):
    attr = mesh.attributes.new(name, data_type, 'POINT')
    attr.data.foreach_set(key, np.ascontiguousarray(values, dtype=np.float32).ravel())
    return attr


POINTS_GROUP = "Auto3R Gaussian Points"
POINTS_MATERIAL = "Auto3R Gaussian"      # prefix of the palette materials
POINTS_MODIFIER = "Auto3R Points"
PALETTE_LEVELS = 5                       # per channel: 125 palette materials
PALETTE_ATTRIBUTE = "palette"
MIN_DRAW_OPACITY = 0.05


def palette_index(rgb: np.ndarray) -> np.ndarray:
    """(N,) int32 palette slot of sRGB colours in [0, 1] (PALETTE_LEVELS per channel)."""
    q = np.clip(np.floor(np.asarray(rgb, np.float64) * PALETTE_LEVELS), 0, PALETTE_LEVELS - 1).astype(np.int32)
    return (q[:, 0] * PALETTE_LEVELS + q[:, 1]) * PALETTE_LEVELS + q[:, 2]


def palette_materials() -> list:
    """The shared palette: material k has the viewport colour of palette slot k and reads ``Col``."""
    mats = []
    n = PALETTE_LEVELS
    for k in range(n ** 3):
        name = f"{POINTS_MATERIAL} Palette {k:03d}"
        mat = bpy.data.materials.get(name)
        if mat is None:
            mat = bpy.data.materials.new(name)
            if bpy.app.version < (5, 0, 0):  # always node-based from 5.0 (use_nodes is deprecated)
                mat.use_nodes = True
            r, g, b = (k // (n * n)) % n, (k // n) % n, k % n
            mat.diffuse_color = (*[srgb_to_linear((v + 0.5) / n) for v in (r, g, b)], 1.0)
            nodes, links = mat.node_tree.nodes, mat.node_tree.links
            bsdf = next(nd for nd in nodes if nd.type == 'BSDF_PRINCIPLED')
            attr = nodes.new("ShaderNodeAttribute")
            attr.attribute_name = "Col"
            attr.location = (bsdf.location.x - 300, bsdf.location.y)
            links.new(attr.outputs["Color"], bsdf.inputs["Base Color"])
        mats.append(mat)
    return mats


def _points_node_group():
    """Icosphere per Gaussian (radius = mean ``scale``), material index = ``palette``."""
    group = bpy.data.node_groups.get(POINTS_GROUP)
    if group is not None:
        return group
    group = bpy.data.node_groups.new(POINTS_GROUP, "GeometryNodeTree")
    group.interface.new_socket("Geometry", in_out='INPUT', socket_type='NodeSocketGeometry')
    group.interface.new_socket("Geometry", in_out='OUTPUT', socket_type='NodeSocketGeometry')
    nodes, links = group.nodes, group.links
    g_in, g_out = nodes.new("NodeGroupInput"), nodes.new("NodeGroupOutput")
    scale = nodes.new("GeometryNodeInputNamedAttribute")
    scale.data_type = 'FLOAT_VECTOR'
    scale.inputs["Name"].default_value = "scale"
    mean = nodes.new("ShaderNodeVectorMath")
    mean.operation = 'DOT_PRODUCT'
    mean.inputs[1].default_value = (1 / 3, 1 / 3, 1 / 3)
    opacity = nodes.new("GeometryNodeInputNamedAttribute")
    opacity.data_type = 'FLOAT'
    opacity.inputs["Name"].default_value = "opacity"
    visible = nodes.new("FunctionNodeCompare")
    visible.data_type = 'FLOAT'
    visible.operation = 'GREATER_THAN'
    visible.inputs["B"].default_value = MIN_DRAW_OPACITY
    to_points = nodes.new("GeometryNodeMeshToPoints")
    ico = nodes.new("GeometryNodeMeshIcoSphere")
    ico.inputs["Radius"].default_value = 1.0
    ico.inputs["Subdivisions"].default_value = 1
    instance = nodes.new("GeometryNodeInstanceOnPoints")
    realize = nodes.new("GeometryNodeRealizeInstances")
    palette = nodes.new("GeometryNodeInputNamedAttribute")
    palette.data_type = 'INT'
    palette.inputs["Name"].default_value = PALETTE_ATTRIBUTE
    set_index = nodes.new("GeometryNodeSetMaterialIndex")
    # Joining the (face-less) input mesh first, then setting the index, gives the output its material list (the palette)
    # and its active colour attribute; realised instances alone would carry neither.
    join = nodes.new("GeometryNodeJoinGeometry")
    links.new(g_in.outputs[0], to_points.inputs["Mesh"])
    links.new(opacity.outputs["Attribute"], visible.inputs["A"])
    links.new(visible.outputs["Result"], to_points.inputs["Selection"])
    links.new(scale.outputs["Attribute"], mean.inputs[0])
    links.new(to_points.outputs["Points"], instance.inputs["Points"])
    links.new(ico.outputs["Mesh"], instance.inputs["Instance"])
    links.new(mean.outputs["Value"], instance.inputs["Scale"])
    links.new(instance.outputs["Instances"], realize.inputs["Geometry"])
    links.new(realize.outputs["Geometry"], join.inputs["Geometry"])
    links.new(g_in.outputs[0], join.inputs["Geometry"])  # the last link is the first input
    links.new(join.outputs["Geometry"], set_index.inputs["Geometry"])
    links.new(palette.outputs["Attribute"], set_index.inputs["Material Index"])
    links.new(set_index.outputs["Geometry"], g_out.inputs[0])
    for i, node in enumerate((g_in, opacity, visible, to_points, scale, mean, ico, instance, realize,
                              join, palette, set_index, g_out)):
        node.location = (200 * i, 0)
    return group


def add_points_display(obj):
    """Add (once) the modifier that draws each Gaussian as a coloured icosphere; returns it."""
    mesh = obj.data
    if len(mesh.materials) == 0:
        for mat in palette_materials():
            mesh.materials.append(mat)
    mod = obj.modifiers.get(POINTS_MODIFIER)
    if mod is None:
        mod = obj.modifiers.new(POINTS_MODIFIER, 'NODES')
        mod.node_group = _points_node_group()
    return mod


def build_gaussian_mesh(asset: GaussianAsset, name: str):
    """A new mesh datablock holding ``asset`` as points with the attributes of the module doc."""
    n = len(asset)
    mesh = bpy.data.meshes.new(name)
    try:
        mesh.vertices.add(n)
        mesh.vertices.foreach_set("co", asset.means.ravel())

        col = mesh.color_attributes.new("Col", 'FLOAT_COLOR', 'POINT')
        rgb = asset.rgb
        rgba = np.concatenate([rgb, asset.opacity[:, None]], axis=1)
        col.data.foreach_set("color_srgb", rgba.ravel())  # Blender stores linear; converts for us
        mesh.color_attributes.active_color = col
        mesh.color_attributes.render_color_index = mesh.color_attributes.active_color_index

        _add_attribute(mesh, "opacity", 'FLOAT', asset.opacity, "value")
        _add_attribute(mesh, "scale", 'FLOAT_VECTOR', asset.scales, "vector")
        _add_attribute(mesh, "rotation", 'QUATERNION', asset.quats_normalized, "value")
        _add_attribute(mesh, "sh_dc", 'FLOAT_VECTOR', asset.sh_dc, "vector")
        k = asset.sh_rest.shape[1]
        for c in range(3):
            for j in range(k):
                _add_attribute(mesh, f"f_rest_{c * k + j}", 'FLOAT', asset.sh_rest[:, j, c], "value")
        pal = mesh.attributes.new(PALETTE_ATTRIBUTE, 'INT', 'POINT')
        pal.data.foreach_set("value", palette_index(rgb))
        mesh.update()
    except BaseException:
        bpy.data.meshes.remove(mesh)
        raise
    return mesh


def create_gaussian_object(asset: GaussianAsset, name: str, collection=None, display_points: bool = True):
    """Create a mesh object holding ``asset`` (see the module doc) and link it to ``collection``.

    ``collection`` defaults to the scene's master collection; ``display_points`` adds the
    points modifier. Returns the new object.
    """
    mesh = build_gaussian_mesh(asset, name)
    try:
        obj = bpy.data.objects.new(name, mesh)
    except BaseException:
        bpy.data.meshes.remove(mesh)
        raise
    obj[SH_DEGREE_PROP] = asset.sh_degree
    (collection if collection is not None else bpy.context.scene.collection).objects.link(obj)
    if display_points:
        add_points_display(obj)
    return obj


def update_gaussian_object(obj, asset: GaussianAsset) -> None:
    """Replace the Gaussians of ``obj`` (live updates during a scan); keeps modifiers and materials."""
    old = obj.data
    name = old.name
    mesh = build_gaussian_mesh(asset, name)
    for mat in old.materials:
        mesh.materials.append(mat)
    obj.data = mesh
    obj[SH_DEGREE_PROP] = asset.sh_degree
    if old.users == 0:
        bpy.data.meshes.remove(old)
        mesh.name = name  # no growing .001, .002 ... suffixes


def is_gaussian_object(obj) -> bool:
    return obj is not None and obj.type == 'MESH' and SH_DEGREE_PROP in obj


def _get(mesh, name: str, width: int, key: str) -> np.ndarray:
    if name not in mesh.attributes:
        raise ValueError(f"mesh {mesh.name!r} has no {name!r} attribute: not an Auto3R Gaussian object")
    out = np.empty(len(mesh.vertices) * width, np.float32)
    mesh.attributes[name].data.foreach_get(key, out)
    return out.reshape(-1, width) if width > 1 else out


def gaussian_asset_from_object(obj) -> GaussianAsset:
    """Gather a Gaussian object made by :func:`create_gaussian_object` back into an asset.

    Positions are read in object space; edits to the vertices and attributes are kept.
    """
    if not is_gaussian_object(obj):
        raise ValueError(f"{getattr(obj, 'name', obj)!r} is not an Auto3R Gaussian object")
    mesh = obj.data
    n = len(mesh.vertices)
    degree = int(obj[SH_DEGREE_PROP])
    k = SH_REST_COUNT[degree]
    means = np.empty(n * 3, np.float32)
    mesh.vertices.foreach_get("co", means)
    opacity = np.clip(_get(mesh, "opacity", 1, "value").astype(np.float64), 1e-7, 1 - 1e-7)
    rest = np.empty((n, k, 3), np.float32)
    for c in range(3):
        for j in range(k):
            rest[:, j, c] = _get(mesh, f"f_rest_{c * k + j}", 1, "value")
    return GaussianAsset(
        means=means.reshape(n, 3),
        scales_log=np.log(np.maximum(_get(mesh, "scale", 3, "vector"), 1e-30)),
        quats=_get(mesh, "rotation", 4, "value"),
        opacity_logit=logit(opacity),
        sh_dc=_get(mesh, "sh_dc", 3, "vector"),
        sh_rest=rest,
    )
