"""Gaussian assets and their files (no bpy): INRIA 3DGS ``.ply`` and antimatter15 ``.splat`` here;
Niantic ``.spz`` (:mod:`.spz`), PlayCanvas ``.compressed.ply`` (:mod:`.playcanvas`) and SOG
(:mod:`.sog`) in their modules. :func:`read_gaussians` / :func:`write_gaussians` pick the format
from the name (:data:`GAUSSIAN_SUFFIXES`); a ``.ply`` is read as whatever its header says (INRIA,
compressed, or a plain point cloud).

A :class:`GaussianAsset` holds the raw (activation-free) parameters exactly as the INRIA 3DGS
PLY stores them: log scales, opacity logits, unnormalised (w, x, y, z) quaternions and
spherical-harmonic colour coefficients. Readers check everything and raise ``ValueError`` with
one readable line; writers go through :mod:`.fileio` so a failed write never leaves a
half-written file behind (an old file at the target stays intact).

PLY layout written (what SuperSplat, gsplat, nerfstudio and the Blender splat add-ons read)::

    binary_little_endian 1.0, element vertex N, float32:
    x y z nx ny nz f_dc_0 f_dc_1 f_dc_2 f_rest_0 .. f_rest_{3K-1} opacity
    scale_0 scale_1 scale_2 rot_0 rot_1 rot_2 rot_3

``f_rest`` is channel-major: the K coefficients of R, then those of G, then those of B.
"""
from __future__ import annotations

from dataclasses import dataclass
import os
from pathlib import Path

import numpy as np

from ..fileio import atomic_path
from ..mathutil import SH_C0, logit, sigmoid


SH_REST_COUNT = {0: 0, 1: 3, 2: 8, 3: 15}
"""SH degree -> number K of non-DC coefficients per colour channel."""
_DEGREE_OF_K = {k: d for d, k in SH_REST_COUNT.items()}

SPLAT_RECORD = np.dtype([("position", "<f4", (3,)), ("scale", "<f4", (3,)),
                         ("rgba", "u1", (4,)), ("rot", "u1", (4,))])
"""One antimatter15 ``.splat`` record (32 bytes)."""
assert SPLAT_RECORD.itemsize == 32


def sh_dc_from_rgb(rgb) -> np.ndarray:
    """Colour in [0, 1] -> degree-0 SH coefficient (inverse of :attr:`GaussianAsset.rgb`)."""
    return ((np.asarray(rgb, dtype=np.float32) - 0.5) / SH_C0).astype(np.float32)


@dataclass
class GaussianAsset:
    """N Gaussians, stored as float32 arrays in the 3DGS PLY's raw parameterisation."""

    means: np.ndarray          # (N, 3) world positions
    scales_log: np.ndarray     # (N, 3) log standard deviations along the local axes
    quats: np.ndarray          # (N, 4) rotation (w, x, y, z), not necessarily normalised
    opacity_logit: np.ndarray  # (N,)  opacity before the sigmoid
    sh_dc: np.ndarray          # (N, 3) degree-0 SH coefficient per colour channel
    sh_rest: np.ndarray | None = None  # (N, K, 3), K in {0, 3, 8, 15}; None means K = 0

    def __post_init__(self):
        def f32(name, value):
            arr = np.ascontiguousarray(value, dtype=np.float32)
            setattr(self, name, arr)
            return arr

        means = f32("means", self.means)
        if means.ndim != 2 or means.shape[1] != 3:
            raise ValueError(f"GaussianAsset: means must have shape (N, 3), got {means.shape}")
        n = means.shape[0]
        if self.sh_rest is None:
            self.sh_rest = np.zeros((n, 0, 3), np.float32)
        for name, shape in (("scales_log", (n, 3)), ("quats", (n, 4)), ("opacity_logit", (n,)),
                            ("sh_dc", (n, 3))):
            arr = f32(name, getattr(self, name))
            if arr.shape != shape:
                raise ValueError(f"GaussianAsset: {name} must have shape {shape} for N={n} "
                                 f"Gaussians, got {arr.shape}")
        rest = f32("sh_rest", self.sh_rest)
        if rest.ndim != 3 or rest.shape[0] != n or rest.shape[2] != 3 or rest.shape[1] not in _DEGREE_OF_K:
            raise ValueError(f"GaussianAsset: sh_rest must have shape (N={n}, K, 3) with K in "
                             f"{{0, 3, 8, 15}} (SH degree 0..3), got {rest.shape}")

    def __len__(self) -> int:
        return self.means.shape[0]

    @property
    def sh_degree(self) -> int:
        """Spherical-harmonic degree 0..3."""
        return _DEGREE_OF_K[self.sh_rest.shape[1]]

    @property
    def rgb(self) -> np.ndarray:
        """(N, 3) view-independent colour in [0, 1]: 0.5 + SH_C0 * sh_dc, clipped."""
        return np.clip(0.5 + SH_C0 * self.sh_dc, 0.0, 1.0).astype(np.float32)

    @property
    def opacity(self) -> np.ndarray:
        """(N,) opacity in (0, 1): sigmoid(opacity_logit)."""
        return sigmoid(self.opacity_logit)

    @property
    def scales(self) -> np.ndarray:
        """(N, 3) standard deviations: exp(scales_log)."""
        return np.exp(self.scales_log).astype(np.float32)

    @property
    def quats_normalized(self) -> np.ndarray:
        """(N, 4) unit quaternions (w, x, y, z); a zero quaternion becomes the identity."""
        norm = np.linalg.norm(self.quats.astype(np.float64), axis=1, keepdims=True)
        q = np.where(norm > 0, self.quats / np.where(norm > 0, norm, 1.0), [1.0, 0.0, 0.0, 0.0])
        return q.astype(np.float32)


# ---------------------------------------------------------------------------------------------
# PLY

def finite_part(asset: GaussianAsset) -> tuple[GaussianAsset, int]:
    """(the Gaussians whose every value is finite, how many were dropped)."""
    ok = (np.isfinite(asset.means).all(1) & np.isfinite(asset.scales_log).all(1) & np.isfinite(asset.quats).all(1)
          & np.isfinite(asset.opacity_logit) & np.isfinite(asset.sh_dc).all(1)
          & np.isfinite(asset.sh_rest).all(axis=(1, 2)))
    dropped = int(len(asset) - ok.sum())
    if not dropped:
        return asset, 0
    return GaussianAsset(asset.means[ok], asset.scales_log[ok], asset.quats[ok], asset.opacity_logit[ok],
                         asset.sh_dc[ok], asset.sh_rest[ok]), dropped


def ply_property_names(sh_degree: int) -> list[str]:
    """The property names :func:`write_ply` writes, in order, for an SH degree 0..3."""
    k = SH_REST_COUNT[sh_degree]
    return (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
            + [f"f_rest_{i}" for i in range(3 * k)]
            + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])


def _ply_header(n: int, names: list[str]) -> bytes:
    lines = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    lines += [f"property float {name}" for name in names]
    lines.append("end_header")
    return ("\n".join(lines) + "\n").encode("ascii")


def _ply_records(asset: GaussianAsset) -> np.ndarray:
    """The vertex records as a little-endian float32 structured array (one field per property)."""
    n, k = len(asset), asset.sh_rest.shape[1]
    f_rest = asset.sh_rest.transpose(0, 2, 1).reshape(n, 3 * k)  # channel-major
    table = np.concatenate([asset.means, np.zeros((n, 3), np.float32), asset.sh_dc, f_rest,
                            asset.opacity_logit[:, None], asset.scales_log, asset.quats],
                           axis=1).astype("<f4", copy=False)
    dtype = np.dtype([(name, "<f4") for name in ply_property_names(asset.sh_degree)])
    return np.ascontiguousarray(table).view(dtype).reshape(n)


def _write_array(f, records: np.ndarray) -> None:
    f.write(memoryview(records).cast("B"))


def write_ply(path: str | os.PathLike, asset: GaussianAsset) -> Path:
    """Write ``asset`` as an INRIA 3DGS binary PLY, atomically. Returns the path."""
    if not isinstance(asset, GaussianAsset):
        raise TypeError(f"write_ply expects a GaussianAsset, got {type(asset).__name__}")
    path = Path(path)
    records = _ply_records(asset)
    header = _ply_header(len(asset), list(records.dtype.names))
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(header)
            _write_array(f, records)
            f.flush()
            os.fsync(f.fileno())
    return path


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_MAX_HEADER = 1 << 20


@dataclass
class _PlyElement:
    name: str
    count: int
    properties: list  # [(name, numpy type code)] or [(name, ("list", count type, item type))]

    @property
    def has_list(self) -> bool:
        return any(isinstance(t, tuple) for _, t in self.properties)


def _parse_ply_header(path: Path, data: bytes) -> tuple[str, list[_PlyElement], int]:
    """-> (format, elements, offset of the body)."""
    end = -1
    for marker in (b"end_header\n", b"end_header\r\n"):
        i = data.find(marker, 0, _MAX_HEADER)
        if i >= 0 and (end < 0 or i < end):
            end, body = i, i + len(marker)
    if end < 0:
        raise ValueError(f"{path}: PLY header has no 'end_header' line (file truncated or corrupt)")
    try:
        text = data[:end].decode("ascii")
    except UnicodeDecodeError:
        raise ValueError(f"{path}: PLY header is not ASCII text (corrupt file)") from None
    fmt, elements = None, []
    for number, raw in enumerate(text.splitlines()[1:], start=2):
        words = raw.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        try:
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                elements.append(_PlyElement(words[1], int(words[2]), []))
            elif words[0] == "property":
                if not elements:
                    raise ValueError("property before any element")
                if words[1] == "list":
                    t = ("list", _PLY_TYPES[words[2]], _PLY_TYPES[words[3]])
                    elements[-1].properties.append((words[4], t))
                else:
                    elements[-1].properties.append((words[2], _PLY_TYPES[words[1]]))
            else:
                raise ValueError(f"unknown keyword {words[0]!r}")
        except (IndexError, KeyError, ValueError) as e:
            detail = f"unknown type {e}" if isinstance(e, KeyError) else str(e) or "incomplete line"
            raise ValueError(f"{path}: bad PLY header line {number} {raw.strip()!r} ({detail})") from None
    if fmt not in ("binary_little_endian", "binary_big_endian", "ascii"):
        raise ValueError(f"{path}: unsupported PLY format {fmt!r} (expected binary_little_endian, "
                         "binary_big_endian or ascii)")
    return fmt, elements, body


def _check_gaussian_vertex(path: Path, elements: list[_PlyElement]) -> tuple[_PlyElement, int]:
    """-> (the vertex element, K). Raises if this is not a 3DGS PLY."""
    vertex = next((e for e in elements if e.name == "vertex"), None)
    if vertex is None:
        names = ", ".join(e.name for e in elements) or "none"
        raise ValueError(f"{path}: not a Gaussian splat file (PLY has no 'vertex' element; elements: {names})")
    names = {n for n, _ in vertex.properties}
    if "packed_position" in names or any(e.name == "chunk" for e in elements):
        raise ValueError(f"{path}: compressed splat PLY (SuperSplat 'chunk'/'packed_*' layout) is not "
                         "supported; export an uncompressed 3DGS PLY instead")
    required = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
                "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    missing = [n for n in required if n not in names]
    if missing:
        kind = "a mesh" if any(e.name == "face" and e.count > 0 for e in elements) else "a point cloud"
        raise ValueError(f"{path}: not a Gaussian splat file (looks like {kind} PLY: missing 3DGS "
                         f"properties {', '.join(missing)})")
    n_rest = 0
    while f"f_rest_{n_rest}" in names:
        n_rest += 1
    if n_rest % 3 or n_rest // 3 not in _DEGREE_OF_K:
        raise ValueError(f"{path}: {n_rest} f_rest properties; expected 0, 9, 24 or 45 (SH degree 0..3)")
    for name, t in vertex.properties:
        if isinstance(t, tuple) and (name in required or name.startswith("f_rest_")):
            raise ValueError(f"{path}: property {name!r} is a list, expected a number")
    return vertex, n_rest // 3


def _binary_vertex_records(path: Path, data: bytes, fmt: str, elements, vertex, body: int) -> np.ndarray:
    order = "<" if fmt == "binary_little_endian" else ">"
    offset = body
    for e in elements:
        if e is vertex:
            break
        if e.has_list:
            raise ValueError(f"{path}: element {e.name!r} with list properties comes before "
                             "'vertex'; this layout is not supported")
        offset += e.count * sum(np.dtype(t).itemsize for _, t in e.properties)
    if vertex.has_list:
        raise ValueError(f"{path}: the vertex element has list properties; not a 3DGS PLY")
    dtype = np.dtype([(n, order + t) for n, t in vertex.properties])
    need = vertex.count * dtype.itemsize
    have = max(0, len(data) - offset)
    if have < need:
        raise ValueError(f"{path}: truncated PLY: {vertex.count} vertices need {need} bytes of data, "
                         f"found {have}")
    return np.frombuffer(data, dtype=dtype, count=vertex.count, offset=offset)


def _ascii_vertex_columns(path: Path, data: bytes, elements, vertex, body: int) -> np.ndarray:
    lines = data[body:].decode("ascii", errors="replace").splitlines()
    start = 0
    for e in elements:
        if e is vertex:
            break
        start += e.count
    rows = lines[start:start + vertex.count]
    if len(rows) < vertex.count:
        raise ValueError(f"{path}: truncated ASCII PLY: expected {vertex.count} vertex lines, found {len(rows)}")
    if vertex.has_list:
        raise ValueError(f"{path}: the vertex element has list properties; not a 3DGS PLY")
    try:
        table = np.array([r.split() for r in rows], dtype=np.float64)
    except ValueError:
        raise ValueError(f"{path}: ASCII PLY vertex data is not a table of numbers") from None
    if table.shape != (vertex.count, len(vertex.properties)) and vertex.count:
        raise ValueError(f"{path}: ASCII PLY vertex lines do not have {len(vertex.properties)} values each")
    table = table.reshape(vertex.count, len(vertex.properties))
    return table


def read_ply(path: str | os.PathLike) -> GaussianAsset:
    """Read a 3DGS PLY of any SH degree (binary either endianness, or ASCII).

    Property order may differ from :func:`write_ply`'s; extra properties are ignored.
    Raises ``ValueError`` with one readable line for anything that is not such a file.
    """
    path = Path(path)
    data = _read_bytes(path)
    if not data.startswith(b"ply"):
        raise ValueError(f"{path}: not a PLY file (it does not start with 'ply')")
    fmt, elements, body = _parse_ply_header(path, data)
    vertex, k = _check_gaussian_vertex(path, elements)
    if fmt == "ascii":
        table = _ascii_vertex_columns(path, data, elements, vertex, body)
        index = {n: i for i, (n, _) in enumerate(vertex.properties)}

        def cols(names):
            return np.stack([table[:, index[n]] for n in names], axis=1).astype(np.float32)
    else:
        records = _binary_vertex_records(path, data, fmt, elements, vertex, body)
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


def _read_bytes(path: Path) -> bytes:
    if not path.exists():
        raise ValueError(f"{path}: file not found")
    if not path.is_file():
        raise ValueError(f"{path}: not a file")
    try:
        return path.read_bytes()
    except OSError as e:
        raise ValueError(f"{path}: cannot read ({e.strerror or e})") from None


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
    data = _read_bytes(path)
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
    from .playcanvas import decode_compressed_ply, is_compressed_layout
    path = Path(path)
    data = _read_bytes(path)
    if not data.startswith(b"ply"):
        raise ValueError(f"{path}: not a PLY file (it does not start with 'ply')")
    fmt, elements, body = _parse_ply_header(path, data)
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
        table = _ascii_vertex_columns(path, data, elements, vertex, body)
        columns = {n: table[:, i] for i, (n, _) in enumerate(vertex.properties) if n in wanted}
    else:
        records = _binary_vertex_records(path, data, fmt, elements, vertex, body)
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
        from .spz import read_spz
        return read_spz(path)
    if suffix == ".sog":
        from .sog import read_sog
        return read_sog(path)
    raise _unknown(path)


def write_gaussians(path: str | os.PathLike, asset: GaussianAsset) -> Path:
    """Write any of :data:`GAUSSIAN_SUFFIXES` (``.ply`` = INRIA), chosen by the name; atomic."""
    suffix = gaussian_suffix(path)
    if suffix == ".ply":
        return write_ply(path, asset)
    if suffix == ".compressed.ply":
        from .playcanvas import write_compressed_ply
        return write_compressed_ply(path, asset)
    if suffix == ".splat":
        return write_splat(path, asset)
    if suffix == ".spz":
        from .spz import write_spz
        return write_spz(path, asset)
    if suffix == ".sog":
        from .sog import write_sog
        return write_sog(path, asset)
    raise _unknown(path)
