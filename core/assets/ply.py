"""PLY structure shared by the PLY readers and writers (no bpy): the header parser
(:func:`parse_ply_header`, :class:`PlyElement`), the INRIA 3DGS vertex layout
(:func:`ply_property_names`, :func:`ply_header`, :func:`ply_records`, :func:`check_gaussian_vertex`)
and the vertex tables of binary and ASCII bodies. The readers themselves are in :mod:`.formats`
(INRIA, point clouds) and :mod:`.playcanvas` (compressed).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .asset import SH_DEGREE_OF_K, SH_REST_COUNT, GaussianAsset


def ply_property_names(sh_degree: int) -> list[str]:
    """The property names :func:`.formats.write_ply` writes, in order, for an SH degree 0..3."""
    k = SH_REST_COUNT[sh_degree]
    return (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
            + [f"f_rest_{i}" for i in range(3 * k)]
            + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])


def ply_header(n: int, names: list[str], comments=()) -> bytes:
    """A binary little-endian header for ``n`` vertices of float properties ``names``."""
    lines = ["ply", "format binary_little_endian 1.0", *comments, f"element vertex {n}"]
    lines += [f"property float {name}" for name in names]
    lines.append("end_header")
    return ("\n".join(lines) + "\n").encode("ascii")


def ply_records(asset: GaussianAsset) -> np.ndarray:
    """The vertex records as a little-endian float32 structured array (one field per property)."""
    n, k = len(asset), asset.sh_rest.shape[1]
    f_rest = asset.sh_rest.transpose(0, 2, 1).reshape(n, 3 * k)  # channel-major
    table = np.concatenate([asset.means, np.zeros((n, 3), np.float32), asset.sh_dc, f_rest,
                            asset.opacity_logit[:, None], asset.scales_log, asset.quats],
                           axis=1).astype("<f4", copy=False)
    dtype = np.dtype([(name, "<f4") for name in ply_property_names(asset.sh_degree)])
    return np.ascontiguousarray(table).view(dtype).reshape(n)


PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
MAX_HEADER = 1 << 20


@dataclass
class PlyElement:
    name: str
    count: int
    properties: list  # [(name, numpy type code)] or [(name, ("list", count type, item type))]

    @property
    def has_list(self) -> bool:
        return any(isinstance(t, tuple) for _, t in self.properties)


def parse_ply_header(path: Path, data: bytes) -> tuple[str, list[PlyElement], int]:
    """-> (format, elements, offset of the body)."""
    end = -1
    for marker in (b"end_header\n", b"end_header\r\n"):
        i = data.find(marker, 0, MAX_HEADER)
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
                elements.append(PlyElement(words[1], int(words[2]), []))
            elif words[0] == "property":
                if not elements:
                    raise ValueError("property before any element")
                if words[1] == "list":
                    t = ("list", PLY_TYPES[words[2]], PLY_TYPES[words[3]])
                    elements[-1].properties.append((words[4], t))
                else:
                    elements[-1].properties.append((words[2], PLY_TYPES[words[1]]))
            else:
                raise ValueError(f"unknown keyword {words[0]!r}")
        except (IndexError, KeyError, ValueError) as e:
            detail = f"unknown type {e}" if isinstance(e, KeyError) else str(e) or "incomplete line"
            raise ValueError(f"{path}: bad PLY header line {number} {raw.strip()!r} ({detail})") from None
    if fmt not in ("binary_little_endian", "binary_big_endian", "ascii"):
        raise ValueError(f"{path}: unsupported PLY format {fmt!r} (expected binary_little_endian, "
                         "binary_big_endian or ascii)")
    return fmt, elements, body


def check_gaussian_vertex(path: Path, elements: list[PlyElement]) -> tuple[PlyElement, int]:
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
    if n_rest % 3 or n_rest // 3 not in SH_DEGREE_OF_K:
        raise ValueError(f"{path}: {n_rest} f_rest properties; expected 0, 9, 24 or 45 (SH degree 0..3)")
    for name, t in vertex.properties:
        if isinstance(t, tuple) and (name in required or name.startswith("f_rest_")):
            raise ValueError(f"{path}: property {name!r} is a list, expected a number")
    return vertex, n_rest // 3


def binary_vertex_records(path: Path, data: bytes, fmt: str, elements, vertex, body: int) -> np.ndarray:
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


def ascii_vertex_columns(path: Path, data: bytes, elements, vertex, body: int) -> np.ndarray:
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
