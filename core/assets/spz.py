"""Niantic ``.spz`` (no bpy), written from the published spec (github.com/nianticlabs/spz).

Writes version 3 (one gzip stream: 16-byte header, then the attribute blocks), which every SPZ
reader reads; ``version=4`` writes the newer layout (32-byte header, a table of contents and one
zstd stream per attribute). Reads versions 2, 3 and 4. Data is stored as it is, with no axis
conversion (the spec's ``UNSPECIFIED`` coordinate system, what Niantic's ``ply_to_spz`` and
PlayCanvas splat-transform do), so a PLY and its SPZ hold the same coordinates.

Quantisation (the spec's defaults): positions 24-bit fixed point with 12 fractional bits
(step 1/4096; fewer bits, as the header allows, where positions reach 2048 units or more), log scales ``(s + 10) * 16`` in 8 bits (step 1/16), opacity ``sigmoid * 255``,
DC colour ``f_dc * 0.15 * 255 + 127.5`` in 8 bits, rotation smallest-three (3 x 10 bits),
SH ``x * 128 + 128`` rounded to 5 bits (degree 1) or 4 bits (degrees 2, 3).
"""
from __future__ import annotations

import gzip
import os
from pathlib import Path
import struct
import zlib

import numpy as np

from ..fileio import atomic_write_bytes
from .asset import GaussianAsset, read_bytes
from .transform import from_axes, to_axes

MAGIC = 0x5053474E  # "NGSP"
COLOR_SCALE = 0.15
FRACTIONAL_BITS = 12
MAX_FRACTIONAL_BITS = 30  # readers compute 1 << bits in 32-bit integers
_SH_COEFFS = {0: 0, 1: 3, 2: 8, 3: 15, 4: 24}
_HEADER3 = struct.Struct("<IIIBBBB")           # magic, version, n, degree, fractional bits, flags, reserved
_HEADER4 = struct.Struct("<IIIBBBBI12x")       # ... flags, stream count, TOC offset, reserved
_SQRT1_2 = np.float32(np.sqrt(0.5))


def _u8(x) -> np.ndarray:
    return np.clip(np.round(x), 0, 255).astype(np.uint8)


def _quantize_sh(x: np.ndarray, bits: int) -> np.ndarray:
    bucket = 1 << (8 - bits)
    q = np.round(x.astype(np.float32) * 128.0) + 128.0
    q = (q.astype(np.int64) + bucket // 2) // bucket * bucket
    return np.clip(q, 0, 255).astype(np.uint8)


def _pack_quats(quats_wxyz: np.ndarray) -> np.ndarray:
    """(N, 4) unit (w, x, y, z) -> (N,) uint32 smallest-three, components in spz order (x, y, z, w)."""
    q = quats_wxyz[:, [1, 2, 3, 0]].astype(np.float32)
    n = len(q)
    largest = np.argmax(np.abs(q), axis=1)
    negate = q[np.arange(n), largest] < 0
    comp = largest.astype(np.uint32)
    for i in range(4):
        keep = largest != i
        negbit = ((q[:, i] < 0) ^ negate).astype(np.uint32)
        mag = (np.float32(511.0) * (np.abs(q[:, i]) / _SQRT1_2) + np.float32(0.5)).astype(np.uint32)
        mag = np.minimum(mag, 511)
        comp = np.where(keep, (comp << 10) | (negbit << 9) | mag, comp)
    return comp.astype("<u4")


def _unpack_quats(packed: np.ndarray) -> np.ndarray:
    """(N,) uint32 -> (N, 4) (w, x, y, z)."""
    packed = packed.astype(np.uint32)
    largest = (packed >> 30).astype(np.int64)
    q = np.zeros((len(packed), 4), np.float32)
    rest = packed.copy()
    sum_sq = np.zeros(len(packed), np.float32)
    for j in (3, 2, 1, 0):
        here = largest != j
        mag = (rest & 511).astype(np.float32)
        neg = (rest >> 9) & 1
        v = _SQRT1_2 * mag / np.float32(511.0)
        v = np.where(neg == 1, -v, v)
        q[:, j] = np.where(here, v, 0.0)
        sum_sq += np.where(here, v * v, 0.0)
        rest = np.where(here, rest >> 10, rest)
    q[np.arange(len(q)), largest] = np.sqrt(np.maximum(0.0, 1.0 - sum_sq))
    return q[:, [3, 0, 1, 2]]


def fractional_bits(means: np.ndarray) -> int:
    """The spec's 12 fractional bits, fewer where positions reach 2048 or more and more where they
    stay below 1 (a millimetre-sized object in metres keeps its detail); the header says how many,
    so every reader follows. ValueError past the 24-bit range."""
    top = float(np.abs(means.astype(np.float64)).max(initial=0.0))
    if not np.isfinite(top) or top * 2 >= (1 << 23):
        raise ValueError(f"positions reach {top:.6g}; .spz holds |x| < {(1 << 22):g} (24-bit fixed point)")
    frac = FRACTIONAL_BITS
    if 0 < top < 1:
        frac = min(MAX_FRACTIONAL_BITS, FRACTIONAL_BITS + int(np.ceil(-np.log2(top))))
    while frac > 0 and round(top * (1 << frac)) >= (1 << 23):
        frac -= 1
    return frac


def _blocks(asset, version: int) -> tuple[list[bytes], int]:
    n = len(asset)
    frac = fractional_bits(asset.means)
    fixed = np.round(asset.means.astype(np.float64) * (1 << frac)).astype(np.int64)
    pos = (fixed & 0xFFFFFF).astype("<u4").view(np.uint8).reshape(n, 3, 4)[:, :, :3]
    alphas = _u8(asset.opacity.astype(np.float32) * 255.0)
    colors = _u8(asset.sh_dc * np.float32(COLOR_SCALE * 255.0) + np.float32(0.5 * 255.0))
    scales = _u8((asset.scales_log + np.float32(10.0)) * np.float32(16.0))
    quats = asset.quats_normalized
    if version == 2:
        q = quats[:, [1, 2, 3, 0]]
        q = q * np.where(q[:, 3:] < 0, -127.5, 127.5).astype(np.float32) + np.float32(127.5)
        rot = _u8(q[:, :3])
    else:
        rot = _pack_quats(quats).view(np.uint8).reshape(n, 4)
    k = asset.sh_rest.shape[1]
    sh = np.zeros((n, k, 3), np.uint8)  # coefficient-major, colour inner: what SPZ stores
    if k:
        sh[:, :3] = _quantize_sh(asset.sh_rest[:, :3], 5)
        sh[:, 3:] = _quantize_sh(asset.sh_rest[:, 3:], 4)
    out = [np.ascontiguousarray(pos).tobytes(), alphas.tobytes(), colors.tobytes(), scales.tobytes(),
           np.ascontiguousarray(rot).tobytes()]
    if k:
        out.append(sh.tobytes())
    return out, frac


def encode_spz(asset, version: int = 3) -> bytes:
    """The bytes of ``asset`` as an ``.spz`` of ``version`` 2, 3 or 4."""
    if version not in (2, 3, 4):
        raise ValueError(f"unsupported .spz version {version}; expected 2, 3 or 4")
    blocks, frac = _blocks(asset, version)
    degree = asset.sh_degree
    if version < 4:
        header = _HEADER3.pack(MAGIC, version, len(asset), degree, frac, 0, 0)
        return gzip.compress(header + b"".join(blocks), compresslevel=6, mtime=0)
    import zstandard
    cctx = zstandard.ZstdCompressor(level=12)
    streams = [cctx.compress(b) for b in blocks]
    header = _HEADER4.pack(MAGIC, 4, len(asset), degree, frac, 0, len(streams), _HEADER4.size)
    toc = b"".join(struct.pack("<QQ", len(c), len(b)) for c, b in zip(streams, blocks))
    return header + toc + b"".join(streams)


def write_spz(path: str | os.PathLike, asset, version: int = 3) -> Path:
    """Write ``asset`` (Blender's axes) as a Niantic ``.spz`` (SH up to degree 3 kept), atomically,
    in SPZ's RUB axes as its spec defines them (file = (x, z, -y); core.assets.transform.AXES)."""
    if not isinstance(asset, GaussianAsset):
        raise TypeError(f"write_spz expects a GaussianAsset, got {type(asset).__name__}")
    return atomic_write_bytes(path, encode_spz(to_axes(asset, "rub"), version))


def _bad(path, what: str) -> ValueError:
    return ValueError(f"{path}: not a valid .spz file ({what})")


def decode_spz(data: bytes, path="<bytes>"):
    """Parse ``.spz`` bytes into a :class:`GaussianAsset` (ValueError with one line if not SPZ)."""
    if data[:2] == b"\x1f\x8b":
        try:
            data = zlib.decompress(data, 16 + zlib.MAX_WBITS)
        except zlib.error as e:
            raise _bad(path, f"gzip stream truncated or corrupt: {e}") from None
    if len(data) < 16 or struct.unpack_from("<I", data)[0] != MAGIC:
        raise _bad(path, "no 'NGSP' header")
    _, version, n, degree, frac, _flags, extra = _HEADER3.unpack_from(data)
    if version not in (2, 3, 4):
        raise _bad(path, f"unsupported version {version}; expected 2, 3 or 4")
    if degree > 3:
        raise _bad(path, f"SH degree {degree}; up to 3 is supported")
    k = _SH_COEFFS[degree]
    sizes = [9 * n, n, 3 * n, 3 * n, (3 if version == 2 else 4) * n] + ([3 * k * n] if k else [])
    if version == 4:
        if len(data) < _HEADER4.size:
            raise _bad(path, "truncated header")
        toc_at = _HEADER4.unpack_from(data)[7]
        if extra != len(sizes) or toc_at < _HEADER4.size or toc_at + 16 * extra > len(data):
            raise _bad(path, f"{extra} streams at offset {toc_at}; expected {len(sizes)}")
        try:
            import zstandard
        except ImportError:
            raise ValueError(f"{path}: .spz version 4 needs the 'zstandard' package") from None
        dctx, at, blocks = zstandard.ZstdDecompressor(), toc_at + 16 * extra, []
        for i, size in enumerate(sizes):
            csize, usize = struct.unpack_from("<QQ", data, toc_at + 16 * i)
            if usize != size or at + csize > len(data):
                raise _bad(path, f"stream {i} is truncated or has the wrong size")
            try:
                block = dctx.decompress(data[at:at + csize], max_output_size=size)
            except zstandard.ZstdError as e:
                raise _bad(path, f"stream {i} corrupt: {e}") from None
            if len(block) != size:
                raise _bad(path, f"stream {i} is truncated")
            blocks.append(block)
            at += csize
    else:
        need = 16 + sum(sizes)
        if len(data) < need:
            raise _bad(path, f"truncated: {n} Gaussians need {need} bytes, found {len(data)}")
        blocks, at = [], 16
        for size in sizes:
            blocks.append(data[at:at + size])
            at += size
    pos_b, alpha_b, color_b, scale_b, rot_b = (np.frombuffer(b, np.uint8) for b in blocks[:5])
    raw = pos_b.reshape(n * 3, 3).astype(np.int32)
    fixed = raw[:, 0] | (raw[:, 1] << 8) | (raw[:, 2] << 16)
    fixed = np.where(fixed & 0x800000, fixed - (1 << 24), fixed)
    means = (fixed.astype(np.float64) / (1 << frac)).astype(np.float32).reshape(n, 3)
    alpha = np.clip(alpha_b.astype(np.float32) / 255.0, 1e-6, 1 - 1e-6)
    if version == 2:
        xyz = rot_b.reshape(n, 3).astype(np.float32) / 127.5 - 1.0
        w = np.sqrt(np.maximum(0.0, 1.0 - (xyz * xyz).sum(1)))
        quats = np.concatenate([w[:, None], xyz], axis=1)
    else:
        quats = _unpack_quats(rot_b.view("<u4"))
    rest = None
    if k:
        sh = np.frombuffer(blocks[5], np.uint8).reshape(n, k, 3)
        rest = (sh.astype(np.float32) - 128.0) / 128.0
    return GaussianAsset(
        means=means,
        scales_log=scale_b.reshape(n, 3).astype(np.float32) / 16.0 - 10.0,
        quats=quats,
        opacity_logit=np.log(alpha / (1 - alpha)),
        sh_dc=(color_b.reshape(n, 3).astype(np.float32) / 255.0 - 0.5) / COLOR_SCALE,
        sh_rest=rest,
    )


def read_spz(path: str | os.PathLike):
    """Read a Niantic ``.spz`` (versions 2-4, SH degree 0-3), from its RUB axes into Blender's."""
    path = Path(path)
    return from_axes(decode_spz(read_bytes(path), path), "rub")
