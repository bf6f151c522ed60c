"""Gaussian assets and their files (no bpy): INRIA 3DGS ``.ply`` and antimatter15 ``.splat`` here;
Niantic ``.spz`` (:mod:`.spz`), PlayCanvas ``.compressed.ply`` (:mod:`.playcanvas`) and SOG
(:mod:`.sog`) in their modules. :func:`read_gaussians` / :func:`write_gaussians` pick the format
from the name (:data:`GAUSSIAN_SUFFIXES`); a ``.ply`` is read as whatever its header says (INRIA,
compressed, or a plain point cloud).

Every reader returns a :class:`~.asset.GaussianAsset` (:mod:`.asset`; re-exported here with its
helpers, as is :mod:`.ply`'s :func:`ply_property_names`). Readers check everything and raise
``ValueError`` with one readable line; writers go through :mod:`.fileio` so a failed write never leaves a
half-written file behind (an old file at the target stays intact).

PLY layout written (what SuperSplat, gsplat, nerfstudio and the Blender splat add-ons read)::

    binary_little_endian 1.0, element vertex N, float32:
    x y z nx ny nz f_dc_0 f_dc_1 f_dc_2 f_rest_0 .. f_rest_{3K-1} opacity
    scale_0 scale_1 scale_2 rot_0 rot_1 rot_2 rot_3

``f_rest`` is channel-major: the K coefficients of R, then those of G, then those of B.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..fileio import atomic_path
from ..mathutil import SH_C0, logit  # noqa: F401 (SH_C0 re-exported)
from .asset import SH_REST_COUNT, GaussianAsset, finite_part, read_bytes, sh_dc_from_rgb  # noqa: F401 (re-exported)
from .playcanvas import decode_compressed_ply, is_compressed_layout, write_compressed_ply
from .ply import (ascii_vertex_columns, binary_vertex_records, check_gaussian_vertex, parse_ply_header,
                  ply_header, ply_property_names, ply_records)  # noqa: F401 (ply_property_names re-exported)
from .sog import read_sog, write_sog
from .spz import read_spz, write_spz


SPLAT_RECORD = np.dtype([("position", "<f4", (3,)), ("scale", "<f4", (3,)),
                         ("rgba", "u1", (4,)), ("rot", "u1", (4,))])
"""One antimatter15 ``.splat`` record (32 bytes)."""
assert SPLAT_RECORD.itemsize == 32


# ---------------------------------------------------------------------------------------------
# PLY

def _write_array(f, records: np.ndarray) -> None:
    f.write(memoryview(records).cast("B"))


def write_ply(path: str | os.PathLike, asset: GaussianAsset) -> Path:
    """Write ``asset`` as an INRIA 3DGS binary PLY, atomically. Returns the path."""
    if not isinstance(asset, GaussianAsset):
        raise TypeError(f"write_ply expects a GaussianAsset, got {type(asset).__name__}")
    path = Path(path)
    records = ply_records(asset)
    header = ply_header(len(asset), list(records.dtype.names))
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(header)
            _write_array(f, records)
            f.flush()
            os.fsync(f.fileno())
    return path


def read_ply(path: str | os.PathLike) -> GaussianAsset:
    """Read a 3DGS PLY of any SH degree (binary either endianness, or ASCII).

    Property order may differ from :func:`write_ply`'s; extra properties are ignored.
    Raises ``ValueError`` with one readable line for anything that is not such a file.
    """
    path = Path(path)
    data = read_bytes(path)
    if not data.startswith(b"ply"):
        raise ValueError(f"{path}: not a PLY file (it does not start with 'ply')")
    fmt, elements, body = parse_ply_header(path, data)
    vertex, k = check_gaussian_vertex(path, elements)
    if fmt == "ascii":
        table = ascii_vertex_columns(path, data, elements, vertex, body)
        index = {n: i for i, (n, _) in enumerate(vertex.properties)}

        def cols(names):
            return np.stack([table[:, index[n]] for n in names], axis=1).astype(np.float32)
    else:
        records = binary_vertex_records(path, data, fmt, elements, vertex, body)
        types = {t for _, t in vertex.properties}
        index = {n: i for i, (n, _) in enumerate(vertex.properties)}
        if len(types) == 1:  # the usual case: all float32; one gather per group of columns
            table = records.view(records.dtype[0]).reshape(vertex.count, len(index))

            def cols(names):
                return table[:, [index[n] for n in names]].astype(np.float32)
        else:
            def cols(names):
                out = np.empty((vertex.count, len(names)), np.float32)
                for j, n in enumerate(names):
                    out[:, j] = records[n]
                return out

    n = vertex.count
    # f_rest is channel-major on disk (R block, G block, B block); gather straight into (N, K, 3).
    rest = cols([f"f_rest_{c * k + j}" for j in range(k) for c in range(3)]) if k else np.zeros((n, 0), np.float32)
    return GaussianAsset(
        means=cols(["x", "y", "z"]),
        scales_log=cols(["scale_0", "scale_1", "scale_2"]),
        quats=cols(["rot_0", "rot_1", "rot_2", "rot_3"]),
        opacity_logit=cols(["opacity"])[:, 0],
        sh_dc=cols(["f_dc_0", "f_dc_1", "f_dc_2"]),
        sh_rest=rest.reshape(n, k, 3),
    )


# ---------------------------------------------------------------------------------------------
# .splat (antimatter15)

def splat_order(asset: GaussianAsset) -> np.ndarray:
    """Indices sorting the Gaussians as ``.splat`` viewers expect: by -exp(sum scale) * opacity."""
    key = -np.exp(asset.scales_log.astype(np.float64).sum(axis=1)) * asset.opacity.astype(np.float64)
    return np.argsort(key, kind="stable")


def _to_u8(x: np.ndarray) -> np.ndarray:
    return np.clip(np.round(x), 0, 255).astype(np.uint8)


def write_splat(path: str | os.PathLike, asset: GaussianAsset) -> Path:
    """Write ``asset`` as an antimatter15 ``.splat`` (degree-0 colour only), atomically."""
    if not isinstance(asset, GaussianAsset):
        raise TypeError(f"write_splat expects a GaussianAsset, got {type(asset).__name__}")
    path = Path(path)
    order = splat_order(asset)
    records = np.empty(len(asset), SPLAT_RECORD)
    records["position"] = asset.means[order]
    records["scale"] = asset.scales[order]
    rgba = np.concatenate([asset.rgb, asset.opacity[:, None]], axis=1)[order]
    records["rgba"] = _to_u8(rgba.astype(np.float64) * 255.0)
    records["rot"] = _to_u8(asset.quats_normalized[order].astype(np.float64) * 128.0 + 128.0)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            _write_array(f, records)
            f.flush()
            os.fsync(f.fileno())
    return path


def read_splat(path: str | os.PathLike) -> GaussianAsset:
    """Read an antimatter15 ``.splat`` into a degree-0 :class:`GaussianAsset`."""
    path = Path(path)
    data = read_bytes(path)
    if data.startswith(b"ply"):
        raise ValueError(f"{path}: this is a PLY file, not a .splat; read it with read_ply")
    if len(data) % SPLAT_RECORD.itemsize:
        raise ValueError(f"{path}: not a .splat file or truncated: size {len(data)} bytes is not a "
                         f"multiple of {SPLAT_RECORD.itemsize}")
    records = np.frombuffer(data, dtype=SPLAT_RECORD)
    scale = records["scale"].astype(np.float32)
    if len(records) and not (np.all(np.isfinite(scale)) and np.all(scale >= 0)):
        raise ValueError(f"{path}: not a .splat file (scales must be non-negative finite numbers)")
    scale = np.maximum(scale, np.finfo(np.float32).tiny)  # exp() of a very negative log scale underflows to 0
    rgba = records["rgba"].astype(np.float32) / 255.0
    alpha = np.clip(rgba[:, 3], 1e-6, 1.0 - 1e-6)
    return GaussianAsset(
        means=records["position"],
        scales_log=np.log(scale),
        quats=(records["rot"].astype(np.float32) - 128.0) / 128.0,
        opacity_logit=logit(alpha),
        sh_dc=sh_dc_from_rgb(rgba[:, :3]),
    )


# ---------------------------------------------------------------------------------------------
# plain point-cloud PLYs

POINT_CLOUD_OPACITY = 0.9
"""Opacity given to the Gaussians made from a point cloud's points."""
_GAUSSIAN_PROPS = ("f_dc_0", "opacity", "scale_0", "rot_0")
_COLOUR_NAMES = (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue"))


def point_cloud_scales(means: np.ndarray, k: int = 3) -> np.ndarray:
    """(N,) isotropic standard deviations: half the mean distance to the k nearest other points."""
    ok = np.isfinite(means).all(axis=1)  # NaN/inf points keep a placeholder (the importer drops them)
    out = np.full(len(means), 0.01, np.float32)
    pts = means[ok].astype(np.float64)
    if len(pts) < 2:
        return out
    from scipy.spatial import cKDTree
    k = min(k, len(pts) - 1)
    dist, _ = cKDTree(pts).query(pts, k=k + 1)
    d = dist[:, 1:].mean(axis=1)
    positive = d[d > 0]
    floor = positive.min() if positive.size else 0.01
    out[ok] = 0.5 * np.maximum(d, floor)
    return out


def _point_cloud(columns: dict, n: int, types: dict) -> GaussianAsset:
    means = np.stack([np.asarray(columns[c], np.float64) for c in "xyz"], axis=1)
    names = next((c for c in _COLOUR_NAMES if all(x in columns for x in c)), None)
    rgb = np.full((n, 3), 0.5, np.float32)
    if names is not None:
        t = types[names[0]]
        raw = np.stack([np.asarray(columns[x], np.float64) for x in names], axis=1)
        if t.startswith("f"):
            rgb = raw if raw.size == 0 or not np.nanmax(raw) > 1.0 else raw / 255.0  # [0, 1] or [0, 255]
        else:
            rgb = raw / float(np.iinfo(np.dtype(t)).max)
    scale = point_cloud_scales(means)
    quats = np.zeros((n, 4), np.float32)
    quats[:, 0] = 1
    return GaussianAsset(means=means, scales_log=np.repeat(np.log(scale)[:, None], 3, axis=1), quats=quats,
                         opacity_logit=np.full(n, logit(np.float32(POINT_CLOUD_OPACITY)), np.float32),
                         sh_dc=sh_dc_from_rgb(np.clip(rgb, 0, 1)))


def read_any_ply(path: str | os.PathLike) -> GaussianAsset:
    """Read a PLY as its header says: INRIA 3DGS (:func:`read_ply`), PlayCanvas compressed, or a
    plain point cloud (x, y, z, optional colours; isotropic Gaussians sized by point spacing)."""
    path = Path(path)
    data = read_bytes(path)
    if not data.startswith(b"ply"):
        raise ValueError(f"{path}: not a PLY file (it does not start with 'ply')")
    fmt, elements, body = parse_ply_header(path, data)
    if is_compressed_layout(elements):
        return decode_compressed_ply(path, data, fmt, elements, body)
    vertex = next((e for e in elements if e.name == "vertex"), None)
    names = {n for n, _ in vertex.properties} if vertex is not None else set()
    if vertex is None or not {"x", "y", "z"} <= names:
        raise ValueError(f"{path}: a PLY vertex element without x, y, z: not a point cloud or Gaussian file")
    if any(p in names for p in _GAUSSIAN_PROPS):
        return read_ply(path)  # a Gaussian file: read_ply says what it lacks, if anything
    faces = next((e.count for e in elements if e.name == "face"), 0)
    if faces:
        raise ValueError(f"{path}: a mesh PLY ({faces} faces) without Gaussian properties; import it as a "
                         "mesh, or export its vertices as a point cloud")
    for name, t in vertex.properties:
        if isinstance(t, tuple) and name in ("x", "y", "z"):
            raise ValueError(f"{path}: property {name!r} is a list, expected a number")
    wanted = {"x", "y", "z"} | {c for group in _COLOUR_NAMES for c in group}
    if fmt == "ascii":
        table = ascii_vertex_columns(path, data, elements, vertex, body)
        columns = {n: table[:, i] for i, (n, _) in enumerate(vertex.properties) if n in wanted}
    else:
        records = binary_vertex_records(path, data, fmt, elements, vertex, body)
        columns = {n: records[n] for n, _ in vertex.properties if n in wanted}
    types = {n: (t if isinstance(t, str) else "f4") for n, t in vertex.properties}
    return _point_cloud(columns, vertex.count, types)


# ---------------------------------------------------------------------------------------------

GAUSSIAN_SUFFIXES = (".ply", ".compressed.ply", ".splat", ".spz", ".sog")
"""Every Gaussian file name ending :func:`read_gaussians` and :func:`write_gaussians` accept."""


def gaussian_suffix(path: str | os.PathLike) -> str | None:
    """The entry of :data:`GAUSSIAN_SUFFIXES` that ``path`` ends with (case-insensitive), or None."""
    name = Path(path).name.lower()
    return next((s for s in sorted(GAUSSIAN_SUFFIXES, key=len, reverse=True) if name.endswith(s)), None)


def _unknown(path) -> ValueError:
    suffix = Path(path).suffix.lower()
    return ValueError(f"{path}: unknown Gaussian file type {suffix or '(no extension)'!r}; expected .ply or "
                      ".splat, or the compressed .spz, .sog or .compressed.ply")


def read_gaussians(path: str | os.PathLike) -> GaussianAsset:
    """Read any of :data:`GAUSSIAN_SUFFIXES`, chosen by the name (a ``.ply`` by its header)."""
    suffix = gaussian_suffix(path)
    if suffix in (".ply", ".compressed.ply"):
        return read_any_ply(path)
    if suffix == ".splat":
        return read_splat(path)
    if suffix == ".spz":
        return read_spz(path)
    if suffix == ".sog":
        return read_sog(path)
    raise _unknown(path)


def write_gaussians(path: str | os.PathLike, asset: GaussianAsset) -> Path:
    """Write any of :data:`GAUSSIAN_SUFFIXES` (``.ply`` = INRIA), chosen by the name; atomic."""
    suffix = gaussian_suffix(path)
    if suffix == ".ply":
        return write_ply(path, asset)
    if suffix == ".compressed.ply":
        return write_compressed_ply(path, asset)
    if suffix == ".splat":
        return write_splat(path, asset)
    if suffix == ".spz":
        return write_spz(path, asset)
    if suffix == ".sog":
        return write_sog(path, asset)
    raise _unknown(path)
