"""Gaussian assets <-> Blender objects (the only module that builds them in ``bpy.data``).

Two kinds of Gaussian object, both read back by :func:`gaussian_asset_from_object`:

**Native** (Blender 5.3+, ``compat.NATIVE_SPLATS``): a POINTCLOUD of type ``GAUSSIAN_SPLAT``
with exactly the POINT attributes 5.3's own ``wm.ply_import`` makes from an INRIA PLY, so an
asset imported either way is the same object and Cycles renders it as splats:

- ``position``          FLOAT_VECTOR: the means.
- ``radiance:base``     FLOAT4: (f_dc_0, f_dc_1, f_dc_2, sigmoid(opacity)).
- ``scale``             FLOAT_VECTOR: exp(scale_0..2), the standard deviations.
- ``rotation``          QUATERNION: the normalised (w, x, y, z) (sign kept).
- ``radiance:sh_0..``   FLOAT_VECTOR: the SH rest as RGB triples (3, 8 or 15 for degree 1, 2, 3;
                        none for degree 0); sh_j = (f_rest_j, f_rest_{K+j}, f_rest_{2K+j}).

No material (the importer adds none). Written with ``foreach_set`` (faster than a PLY round trip).

**Fallback** (4.2-5.2): a mesh with one vertex per Gaussian and no edges or faces. POINT
attributes: ``Col`` (FLOAT_COLOR, the SH band-0 colour as shown by 3DGS viewers, alpha =
opacity; the active colour), ``opacity`` (FLOAT, sigmoid), ``scale`` (FLOAT_VECTOR, exp),
``rotation`` (QUATERNION, unit), ``sh_dc`` (FLOAT_VECTOR) and ``f_rest_0..`` (FLOAT, channel-major
as in the PLY), ``palette`` (INT). The modifier ``Auto3R Points`` draws each Gaussian as an
oriented splat with its opacity and Gaussian falloff (:mod:`.splat_display`).

Objects made here carry the custom property ``auto3r_sh_degree``; a native point cloud of type
``GAUSSIAN_SPLAT`` with ``radiance:base`` counts as a Gaussian object without it, and so does the
point mesh that 4.2-5.2's own ``wm.ply_import`` makes of an INRIA PLY (one FLOAT attribute per PLY
property: ``f_dc_0..``, ``f_rest_*``, ``opacity``, ``scale_0..``, ``rot_0..``, raw values), which
Export reads as it is.
"""
from __future__ import annotations

import bpy
import numpy as np

from . import compat
from ..core.assets.asset import SH_DEGREE_OF_K, SH_REST_COUNT, GaussianAsset
from ..core.mathutil import logit
from .splat_display import (MIN_DRAW_OPACITY, PALETTE_ATTRIBUTE, PALETTE_LEVELS, POINTS_GROUP,  # noqa: F401
                            POINTS_MATERIAL, POINTS_MODIFIER, SPLAT_TRANSPARENT_BOUNCES, add_points_display,
                            configure_cycles, palette_index, palette_materials)

SH_DEGREE_PROP = "auto3r_sh_degree"
SPLAT_TYPE = 'GAUSSIAN_SPLAT'
BASE = "radiance:base"
SH_NAME = "radiance:sh_{}"


def _f32(values) -> np.ndarray:
    return np.ascontiguousarray(values, dtype=np.float32).ravel()


def _add_attribute(data, name: str, data_type: str, values: np.ndarray, key: str):
    attr = data.attributes.get(name) or data.attributes.new(name, data_type, 'POINT')
    attr.data.foreach_set(key, _f32(values))
    return attr


# --- native (5.3+) ----------------------------------------------------------------------------

def build_gaussian_pointcloud(asset: GaussianAsset, name: str):
    """A new GAUSSIAN_SPLAT point cloud holding ``asset`` as 5.3's PLY importer would."""
    pc = bpy.data.pointclouds.new(name)
    try:
        pc.resize(len(asset))
        pc.type = SPLAT_TYPE
        _add_attribute(pc, "position", 'FLOAT_VECTOR', asset.means, "vector")  # absent while empty
        _add_attribute(pc, BASE, 'FLOAT4', np.concatenate([asset.sh_dc, asset.opacity[:, None]], 1), "vector")
        _add_attribute(pc, "scale", 'FLOAT_VECTOR', asset.scales, "vector")
        _add_attribute(pc, "rotation", 'QUATERNION', asset.quats_normalized, "value")
        for j in range(asset.sh_rest.shape[1]):
            _add_attribute(pc, SH_NAME.format(j), 'FLOAT_VECTOR', asset.sh_rest[:, j], "vector")
    except BaseException:
        bpy.data.pointclouds.remove(pc)
        raise
    return pc


def _is_native_data(data) -> bool:
    return (isinstance(data, getattr(bpy.types, "PointCloud", ())) and BASE in data.attributes
            and getattr(data, "type", SPLAT_TYPE) == SPLAT_TYPE)


def _sh_count(data) -> int:
    k = 0
    while SH_NAME.format(k) in data.attributes:
        k += 1
    return k


# --- fallback (4.2-5.2): a point mesh ---------------------------------------------------------

def build_gaussian_mesh(asset: GaussianAsset, name: str):
    """A new mesh datablock holding ``asset`` as points with the fallback attributes (module doc)."""
    n = len(asset)
    mesh = bpy.data.meshes.new(name)
    try:
        mesh.vertices.add(n)
        mesh.vertices.foreach_set("co", _f32(asset.means))

        col = mesh.color_attributes.new("Col", 'FLOAT_COLOR', 'POINT')
        rgb = asset.rgb
        rgba = np.concatenate([rgb, asset.opacity[:, None]], axis=1)
        col.data.foreach_set("color_srgb", _f32(rgba))  # Blender stores linear; converts for us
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


# --- objects ----------------------------------------------------------------------------------

def _build(asset: GaussianAsset, name: str, native: bool):
    return build_gaussian_pointcloud(asset, name) if native else build_gaussian_mesh(asset, name)


def _remove_data(data) -> None:
    (bpy.data.pointclouds if isinstance(data, bpy.types.ID) and data.id_type == 'POINTCLOUD'
     else bpy.data.meshes).remove(data)


def create_gaussian_object(asset: GaussianAsset, name: str, collection=None, display_points: bool = True,
                           native: bool | None = None):
    """Create a Gaussian object holding ``asset`` (module doc) and link it to ``collection``.

    ``collection`` defaults to the scene's master collection; ``native`` defaults to
    ``compat.NATIVE_SPLATS``; ``display_points`` adds the fallback's splat modifier (a native
    object needs none). Returns the new object.
    """
    native = compat.NATIVE_SPLATS if native is None else native
    data = _build(asset, name, native)
    try:
        obj = bpy.data.objects.new(name, data)
    except BaseException:
        _remove_data(data)
        raise
    obj[SH_DEGREE_PROP] = asset.sh_degree
    (collection if collection is not None else bpy.context.scene.collection).objects.link(obj)
    if display_points and not native:
        add_points_display(obj)
    return obj


def update_gaussian_object(obj, asset: GaussianAsset) -> None:
    """Replace the Gaussians of ``obj`` (live updates during a scan), keeping its kind, modifiers
    and materials."""
    old = obj.data
    name = old.name
    data = _build(asset, name, obj.type == 'POINTCLOUD')
    for mat in old.materials:
        data.materials.append(mat)
    obj.data = data
    obj[SH_DEGREE_PROP] = asset.sh_degree
    if old.users == 0:
        _remove_data(old)
        data.name = name  # no growing .001, .002 ... suffixes


_RAW_PLY = ("f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
            "rot_0", "rot_1", "rot_2", "rot_3")


def _is_raw_ply_mesh(mesh) -> bool:
    """The point mesh Blender's own PLY importer (before 5.3) makes of an INRIA 3DGS PLY."""
    return all(name in mesh.attributes and mesh.attributes[name].data_type == 'FLOAT' for name in _RAW_PLY)


def is_gaussian_object(obj) -> bool:
    """A Gaussian object of either kind, including what Blender's own PLY importer makes of a
    3DGS PLY (5.3+: a native point cloud; before: a point mesh of the raw PLY properties)."""
    if obj is None:
        return False
    if obj.type == 'MESH':
        return SH_DEGREE_PROP in obj or _is_raw_ply_mesh(obj.data)
    return obj.type == 'POINTCLOUD' and _is_native_data(obj.data)


def is_native_gaussian_object(obj) -> bool:
    return is_gaussian_object(obj) and obj.type == 'POINTCLOUD'


def gaussian_count(obj) -> int:
    return len(obj.data.points) if obj.type == 'POINTCLOUD' else len(obj.data.vertices)


def _get(data, name: str, n: int, width: int, key: str) -> np.ndarray:
    if name not in data.attributes and n == 0:
        return np.empty((0, width) if width > 1 else 0, np.float32)
    if name not in data.attributes:
        raise ValueError(f"{data.name!r} has no {name!r} attribute: not a Gaussian object")
    out = np.empty(n * width, np.float32)
    data.attributes[name].data.foreach_get(key, out)
    return out.reshape(-1, width) if width > 1 else out


def _asset_from_native(data) -> GaussianAsset:
    n = len(data.points)
    base = _get(data, BASE, n, 4, "vector")
    k = _sh_count(data)
    if k not in SH_DEGREE_OF_K:
        raise ValueError(f"{data.name!r} has {k} SH rest attributes ({SH_NAME.format('*')}); "
                         f"expected one of {sorted(SH_DEGREE_OF_K)}")
    rest = np.empty((n, k, 3), np.float32)
    for j in range(k):
        rest[:, j] = _get(data, SH_NAME.format(j), n, 3, "vector")
    return GaussianAsset(
        means=_get(data, "position", n, 3, "vector"),
        scales_log=np.log(np.maximum(_get(data, "scale", n, 3, "vector"), 1e-30)),
        quats=_get(data, "rotation", n, 4, "value"),
        opacity_logit=logit(np.clip(base[:, 3].astype(np.float64), 1e-7, 1 - 1e-7)),
        sh_dc=base[:, :3],
        sh_rest=rest,
    )


def _asset_from_raw_ply_mesh(mesh) -> GaussianAsset:
    n = len(mesh.vertices)
    k3 = 0
    while f"f_rest_{k3}" in mesh.attributes:
        k3 += 1
    if k3 % 3 or k3 // 3 not in SH_DEGREE_OF_K:
        raise ValueError(f"{mesh.name!r} has {k3} f_rest attributes; a 3DGS PLY has 0, 9, 24 or 45")
    k = k3 // 3
    means = np.empty(n * 3, np.float32)
    mesh.vertices.foreach_get("co", means)
    cols = lambda names: np.stack([_get(mesh, name, n, 1, "value") for name in names], 1)
    rest = np.empty((n, k, 3), np.float32)
    for c in range(3):
        for j in range(k):
            rest[:, j, c] = _get(mesh, f"f_rest_{c * k + j}", n, 1, "value")
    return GaussianAsset(means=means.reshape(n, 3), scales_log=cols(["scale_0", "scale_1", "scale_2"]),
                         quats=cols(["rot_0", "rot_1", "rot_2", "rot_3"]),
                         opacity_logit=_get(mesh, "opacity", n, 1, "value"),
                         sh_dc=cols(["f_dc_0", "f_dc_1", "f_dc_2"]), sh_rest=rest)


def _asset_from_mesh(obj) -> GaussianAsset:
    mesh = obj.data
    if SH_DEGREE_PROP not in obj:
        return _asset_from_raw_ply_mesh(mesh)
    n = len(mesh.vertices)
    degree = int(obj[SH_DEGREE_PROP])
    k = SH_REST_COUNT[degree]
    means = np.empty(n * 3, np.float32)
    mesh.vertices.foreach_get("co", means)
    opacity = np.clip(_get(mesh, "opacity", n, 1, "value").astype(np.float64), 1e-7, 1 - 1e-7)
    rest = np.empty((n, k, 3), np.float32)
    for c in range(3):
        for j in range(k):
            rest[:, j, c] = _get(mesh, f"f_rest_{c * k + j}", n, 1, "value")
    return GaussianAsset(
        means=means.reshape(n, 3),
        scales_log=np.log(np.maximum(_get(mesh, "scale", n, 3, "vector"), 1e-30)),
        quats=_get(mesh, "rotation", n, 4, "value"),
        opacity_logit=logit(opacity),
        sh_dc=_get(mesh, "sh_dc", n, 3, "vector"),
        sh_rest=rest,
    )


def gaussian_asset_in_world(obj) -> GaussianAsset:
    """The Gaussians of ``obj`` where the scene shows them: its world transform (location,
    rotation, uniform scale, parents) baked into means, scales, rotations and SH. Non-uniform
    scale, shear and mirroring raise ValueError (core.assets.transform.TransformError) saying
    what to do."""
    asset = gaussian_asset_from_object(obj)
    m = np.array(obj.matrix_world, dtype=np.float64)
    if np.array_equal(m, np.eye(4)):
        return asset                      # as stored, bit for bit
    from ..core.assets.transform import TransformError, transform_asset
    try:
        return transform_asset(asset, m)
    except TransformError as e:
        raise ValueError(f"{obj.name!r}: {e}") from None


def gaussian_asset_from_object(obj) -> GaussianAsset:
    """Gather a Gaussian object of either kind (a native one may come from 5.3's own PLY importer)
    back into an asset. Positions are read in object space; edits to the points and attributes
    are kept."""
    if not is_gaussian_object(obj):
        raise ValueError(f"{getattr(obj, 'name', obj)!r} is not a Gaussian object")
    return _asset_from_native(obj.data) if obj.type == 'POINTCLOUD' else _asset_from_mesh(obj)
