"""PlayCanvas ``.compressed.ply`` (no bpy), written from splat-transform's reader and writer.

Layout (binary little-endian PLY): ``element chunk ceil(N/256)`` with 18 floats (min/max of
position, log scale and colour per chunk of 256 Gaussians), ``element vertex N`` with four uint32
(``packed_position`` 11/10/11 bits within the chunk's bounds, ``packed_rotation`` smallest-three
2 + 3 x 10 bits, ``packed_scale`` 11/10/11, ``packed_color`` RGBA 8 bits: colour within the
chunk's bounds, alpha = sigmoid(opacity)), and when SH degree > 0 ``element sh N`` with uchar
``f_rest_*`` (``trunc((f / 8 + 0.5) * 256)``, i.e. [-4, 4] in steps of 1/32). Gaussians are
written in Morton order (:func:`morton_order`) so that each chunk is spatially compact.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..fileio import atomic_write_bytes
from ..mathutil import SH_C0
from .asset import GaussianAsset
from .transform import PLY_AXES_COMMENT, to_axes

CHUNK = 256
CHUNK_PROPS = ["min_x", "min_y", "min_z", "max_x", "max_y", "max_z",
               "min_scale_x", "min_scale_y", "min_scale_z", "max_scale_x", "max_scale_y", "max_scale_z",
               "min_r", "min_g", "min_b", "max_r", "max_g", "max_b"]
VERTEX_PROPS = ["packed_position", "packed_rotation", "packed_scale", "packed_color"]
_NORM = np.float32(np.sqrt(2.0) * 0.5)


def _spread10(v: np.ndarray) -> np.ndarray:
    v = v.astype(np.uint32) & 0x3FF
    v = (v | (v << 16)) & 0x030000FF
    v = (v | (v << 8)) & 0x0300F00F
    v = (v | (v << 4)) & 0x030C30C3
    return (v | (v << 2)) & 0x09249249


def morton_order(means: np.ndarray) -> np.ndarray:
    """Indices sorting positions along a 10-bit-per-axis Morton (Z-order) curve (stable)."""
    if len(means) == 0:
        return np.zeros(0, np.int64)
    m = means.astype(np.float64)
    lo, hi = m.min(0), m.max(0)
    span = np.where(hi - lo > 0, hi - lo, 1.0)
    q = np.clip(np.floor((m - lo) / span * 1024), 0, 1023)
    code = _spread10(q[:, 0]) | (_spread10(q[:, 1]) << 1) | (_spread10(q[:, 2]) << 2)
    return np.argsort(code, kind="stable")


def _pack_unorm(v: np.ndarray, bits: int) -> np.ndarray:
    t = (1 << bits) - 1
    return np.clip(np.floor(v * t + 0.5), 0, t).astype(np.uint32)


def _normalize(x, lo, hi):
    span = hi - lo
    out = np.where(span < 1e-5, 0.0, (x - lo) / np.where(span < 1e-5, 1.0, span))
    return np.clip(out, 0.0, 1.0)


def _pack111011(x, y, z):
    return (_pack_unorm(x, 11) << 21) | (_pack_unorm(y, 10) << 11) | _pack_unorm(z, 11)


def _unpack111011(v):
    return np.stack([((v >> 21) & 2047) / 2047.0, ((v >> 11) & 1023) / 1023.0, (v & 2047) / 2047.0], axis=-1)


def pack_smallest_three(q: np.ndarray) -> np.ndarray:
    """(N, 4) unit quaternions (file component order) -> (N,) uint32: 2-bit index + 3 x 10 bits."""
    n = len(q)
    largest = np.argmax(np.abs(q), axis=1)
    q = q * np.where(q[np.arange(n), largest] < 0, -1.0, 1.0)[:, None]
    out = largest.astype(np.uint32)
    for i in range(4):
        keep = largest != i
        out = np.where(keep, (out << 10) | _pack_unorm(q[:, i] * _NORM + 0.5, 10), out)
    return out.astype(np.uint32)


def unpack_smallest_three(v: np.ndarray) -> np.ndarray:
    v = v.astype(np.uint32)
    abc = np.stack([((v >> s) & 1023) / 1023.0 for s in (20, 10, 0)], axis=1)
    abc = ((abc - 0.5) / _NORM).astype(np.float32)
    m = np.sqrt(np.maximum(0.0, 1.0 - (abc * abc).sum(1)))
    which = (v >> 30).astype(np.int64)
    q = np.empty((len(v), 4), np.float32)
    for w in range(4):
        sel = which == w
        others = [i for i in range(4) if i != w]
        q[sel, w] = m[sel]
        q[np.ix_(sel, others)] = abc[sel]
    return q


def encode_compressed_ply(asset, axes: str | None = None) -> bytes:
    """The bytes of ``asset`` as given (``axes``: the convention its header comment names, if any)."""
    n, k = len(asset), asset.sh_rest.shape[1]
    order = morton_order(asset.means)
    n_chunks = -(-n // CHUNK)
    pad = np.concatenate([order, np.full(n_chunks * CHUNK - n, order[-1] if n else 0, np.int64)])

    def chunked(x):  # (n_chunks, 256, ...) in file order, the last chunk padded with its last Gaussian
        return x[pad].reshape(n_chunks, CHUNK, *x.shape[1:]).astype(np.float64)

    pos, scl = chunked(asset.means), chunked(asset.scales_log)
    col = chunked(asset.sh_dc * SH_C0 + 0.5)
    pmin, pmax = pos.min(1), pos.max(1)
    smin, smax = np.clip(scl.min(1), -20, 20), np.clip(scl.max(1), -20, 20)
    cmin, cmax = col.min(1), col.max(1)
    chunk_data = np.concatenate([pmin, pmax, smin, smax, cmin, cmax], axis=1).astype("<f4")

    def packed(x, lo, hi):
        t = _normalize(x, lo[:, None], hi[:, None]).reshape(-1, 3)[:n]
        return t

    p = packed(pos, pmin, pmax)
    s = packed(scl, smin, smax)
    c = packed(col, cmin, cmax)
    alpha = asset.opacity[order].astype(np.float64)
    vertex = np.empty((n, 4), "<u4")
    vertex[:, 0] = _pack111011(p[:, 0], p[:, 1], p[:, 2])
    vertex[:, 1] = pack_smallest_three(asset.quats_normalized[order].astype(np.float64))
    vertex[:, 2] = _pack111011(s[:, 0], s[:, 1], s[:, 2])
    vertex[:, 3] = ((_pack_unorm(c[:, 0], 8) << 24) | (_pack_unorm(c[:, 1], 8) << 16)
                    | (_pack_unorm(c[:, 2], 8) << 8) | _pack_unorm(alpha, 8))
    lines = ["ply", "format binary_little_endian 1.0", "comment Generated by Auto3R"]
    lines += [PLY_AXES_COMMENT.format(axes)] if axes else []
    lines += [
             f"element chunk {n_chunks}"] + [f"property float {x}" for x in CHUNK_PROPS]
    lines += [f"element vertex {n}"] + [f"property uint {x}" for x in VERTEX_PROPS]
    body = [chunk_data.tobytes(), vertex.tobytes()]
    if k:
        lines += [f"element sh {n}"] + [f"property uchar f_rest_{i}" for i in range(3 * k)]
        f_rest = asset.sh_rest[order].transpose(0, 2, 1).reshape(n, 3 * k).astype(np.float64)
        body.append(np.clip(np.trunc((f_rest / 8 + 0.5) * 256), 0, 255).astype(np.uint8).tobytes())
    lines.append("end_header")
    return ("\n".join(lines) + "\n").encode("ascii") + b"".join(body)


def write_compressed_ply(path: str | os.PathLike, asset, axes: str = "3dgs") -> Path:
    """Write ``asset`` (Blender's axes) as a PlayCanvas ``.compressed.ply`` (Morton order, SH
    kept), atomically, in ``axes`` (core.assets.transform.AXES), named in a header comment."""
    if not isinstance(asset, GaussianAsset):
        raise TypeError(f"write_compressed_ply expects a GaussianAsset, got {type(asset).__name__}")
    return atomic_write_bytes(path, encode_compressed_ply(to_axes(asset, axes), axes))


def is_compressed_layout(elements) -> bool:
    """Whether parsed PLY elements look like the compressed layout (a 'chunk' element or packed_*)."""
    vertex = next((e for e in elements if e.name == "vertex"), None)
    return any(e.name == "chunk" for e in elements) or (
        vertex is not None and any(name.startswith("packed_") for name, _ in vertex.properties))


def decode_compressed_ply(path, data: bytes, fmt: str, elements, body: int):
    """The :class:`GaussianAsset` of a parsed compressed PLY (ValueError with one line if malformed)."""
    by_name = {e.name: e for e in elements}
    chunk, vertex, sh = by_name.get("chunk"), by_name.get("vertex"), by_name.get("sh")

    def bad(what):
        return ValueError(f"{path}: not a valid compressed PLY ({what})")

    if fmt != "binary_little_endian":
        raise bad(f"format {fmt}; expected binary_little_endian")
    if chunk is None or vertex is None:
        raise bad("needs a 'chunk' and a 'vertex' element")
    names = [x for x, _ in chunk.properties]
    if names[:12] != CHUNK_PROPS[:12] or names not in (CHUNK_PROPS[:12], CHUNK_PROPS) or any(
            t != "f4" for _, t in chunk.properties):
        raise bad("chunk properties are not float min_x .. max_scale_z [min_r .. max_b]")
    if [(x, t) for x, t in vertex.properties] != [(x, "u4") for x in VERTEX_PROPS]:
        raise bad("vertex properties are not uint packed_position, packed_rotation, packed_scale, packed_color")
    n = vertex.count
    if chunk.count != -(-n // CHUNK):
        raise bad(f"{chunk.count} chunks for {n} Gaussians; expected {-(-n // CHUNK)}")
    k = 0
    if sh is not None:
        if sh.count != n or len(sh.properties) not in (9, 24, 45) or any(
                (x, t) != (f"f_rest_{i}", "u1") for i, (x, t) in enumerate(sh.properties)):
            raise bad("the 'sh' element must hold N rows of uchar f_rest_0 .. f_rest_{8, 23 or 44}")
        k = len(sh.properties) // 3
    if any(e.name not in ("chunk", "vertex", "sh") or e.has_list for e in elements):
        raise bad("unexpected elements")
    offset = body
    arrays = {}
    for e in elements:
        dtype = np.dtype([(x, "<" + t) for x, t in e.properties])
        need = e.count * dtype.itemsize
        if len(data) - offset < need:
            raise ValueError(f"{path}: truncated compressed PLY: element {e.name!r} needs {need} bytes, "
                             f"found {max(0, len(data) - offset)}")
        arrays[e.name] = np.frombuffer(data, np.uint8, count=need, offset=offset)
        offset += need
    cd = arrays["chunk"].view("<f4").reshape(chunk.count, len(names)).astype(np.float64)
    ci = np.arange(n) // CHUNK
    v = arrays["vertex"].view("<u4").reshape(n, 4)

    def lerp(lo_col, t):
        lo, hi = cd[ci, lo_col:lo_col + 3], cd[ci, lo_col + 3:lo_col + 6]
        return lo * (1 - t) + hi * t

    means = lerp(0, _unpack111011(v[:, 0]))
    scales = lerp(6, _unpack111011(v[:, 2]))
    c = np.stack([((v[:, 3] >> s) & 255) / 255.0 for s in (24, 16, 8, 0)], axis=1)
    rgb = lerp(12, c[:, :3]) if len(names) == 18 else c[:, :3]
    alpha = np.clip(c[:, 3], 1e-6, 1 - 1e-6)
    rest = None
    if k:
        u = arrays["sh"].reshape(n, 3 * k).astype(np.float64)
        t = np.where(u == 0, 0.0, np.where(u == 255, 1.0, (u + 0.5) / 256))
        rest = ((t - 0.5) * 8).reshape(n, 3, k).transpose(0, 2, 1)
    return GaussianAsset(means=means, scales_log=scales, quats=unpack_smallest_three(v[:, 1]),
                         opacity_logit=np.log(alpha / (1 - alpha)), sh_dc=(rgb - 0.5) / SH_C0, sh_rest=rest)
