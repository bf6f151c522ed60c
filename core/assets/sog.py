"""PlayCanvas SOG (no bpy): version 2 written, versions 2 and 3 read, from splat-transform's
reader and writer. Version 3 (splat-transform 3.13's default) differs in ``quats.webp`` (a 24-bit
exponential map in RGB, ``p = (rgb - 128) / 127``, ``|p| = 1`` a half turn), the opacity byte
(``(b / 204)^2``, which may exceed 1) and 24-bit SH palette labels; its blind-data textures are
ignored.

A ``.sog`` is a zip of ``meta.json`` and lossless WebP images, one texel per Gaussian
(Morton order, image width ``ceil(sqrt(N) / 4) * 4``):

- ``means_l.webp`` / ``means_u.webp``: low / high byte of 16-bit positions, after
  ``sign(x) * log(1 + |x|)``, within ``meta.means.mins/maxs``;
- ``quats.webp``: smallest-three, 3 x 8 bits, alpha = 252 + index of the largest component;
- ``scales.webp``: per axis an index into the 256-entry ``meta.scales.codebook`` (log scales);
- ``sh0.webp``: RGB index into ``meta.sh0.codebook`` (f_dc), alpha = sigmoid(opacity) * 255;
- SH degree > 0: ``shN_labels.webp`` (16-bit palette index) and ``shN_centroids.webp`` (palette
  of ``meta.shN.count`` entries, 64 per row, each coefficient an index into ``meta.shN.codebook``).

Codebooks are 1-D k-means over the values; the SH palette is a k-means over the Gaussians' SH
vectors (palette size as splat-transform's, at most :data:`MAX_PALETTE` here to bound CPU time).
"""
from __future__ import annotations

import io
import json
import math
import os
from pathlib import Path
import zipfile
import zlib

import numpy as np

from ..fileio import atomic_write_bytes
from .asset import GaussianAsset, read_bytes
from .playcanvas import morton_order
from .transform import from_axes, to_axes

MAX_PALETTE = 4096
_SH_COEFFS = {0: 0, 1: 3, 2: 8, 3: 15}
_QUAT_IDX = [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]


def kmeans_1d(values: np.ndarray, k: int = 256, iterations: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """(codebook of k sorted float32 values, uint8/uint16 label per value): Lloyd's on the line."""
    x = np.sort(values.astype(np.float64).ravel())
    if x.size == 0:
        return np.zeros(k, np.float32), np.zeros(values.shape, np.uint8)
    distinct = np.unique(x)
    if len(distinct) <= k:  # few values: the codebook holds each exactly
        codebook = np.concatenate([distinct, np.full(k - len(distinct), distinct[-1])]).astype(np.float32)
        edges = (distinct[1:] + distinct[:-1]) / 2
        return codebook, np.searchsorted(edges, values.astype(np.float64)).astype(np.uint8)
    centres = np.unique(np.quantile(x, (np.arange(k) + 0.5) / k))
    for _ in range(iterations):
        edges = (centres[1:] + centres[:-1]) / 2
        idx = np.searchsorted(edges, x)
        sums = np.bincount(idx, weights=x, minlength=len(centres))
        counts = np.bincount(idx, minlength=len(centres))
        new = np.where(counts > 0, sums / np.maximum(counts, 1), centres)
        new = np.unique(new)
        if len(new) == len(centres) and np.allclose(new, centres, rtol=0, atol=0):
            break
        centres = new
    codebook = np.concatenate([centres, np.full(k - len(centres), centres[-1])]).astype(np.float32)
    c = codebook[:len(centres)].astype(np.float64)
    edges = (c[1:] + c[:-1]) / 2
    labels = np.searchsorted(edges, values.astype(np.float64)).astype(np.uint8 if k <= 256 else np.uint16)
    return codebook, labels


def _nearest(x: np.ndarray, centres: np.ndarray, block: int = 8192) -> np.ndarray:
    c2 = (centres * centres).sum(1)
    out = np.empty(len(x), np.int64)
    for i in range(0, len(x), block):
        xb = x[i:i + block]
        out[i:i + block] = np.argmin(c2[None, :] - 2.0 * (xb @ centres.T), axis=1)
    return out


def kmeans(x: np.ndarray, k: int, iterations: int = 10, seed: int = 0, fit_max: int = 32768):
    """(centroids (k, D) float32, labels (N,)) by Lloyd's, fitted on at most fit_max points."""
    x = x.astype(np.float32)
    rng = np.random.default_rng(seed)
    fit = x if len(x) <= fit_max else x[rng.choice(len(x), fit_max, replace=False)]
    unique = np.unique(fit, axis=0)
    if len(unique) <= k:  # few distinct vectors: the palette holds them exactly
        centres = np.concatenate([unique, np.repeat(unique[-1:], k - len(unique), axis=0)])
        return centres, _nearest(x, centres)
    centres = unique[rng.choice(len(unique), k, replace=False)].copy()
    for _ in range(iterations):
        lab = _nearest(fit, centres)
        order = np.argsort(lab, kind="stable")
        present, starts = np.unique(lab[order], return_index=True)
        sums = np.add.reduceat(fit[order].astype(np.float64), starts, axis=0)
        counts = np.diff(np.append(starts, len(lab)))
        centres[present] = (sums / counts[:, None]).astype(np.float32)
    return centres, _nearest(x, centres)


def _webp(rgba: np.ndarray) -> bytes:
    from PIL import Image
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgba, np.uint8), "RGBA").save(
        buf, "WEBP", lossless=True, quality=50, method=4, exact=True)
    return buf.getvalue()


def _log_t(x):
    return np.sign(x) * np.log1p(np.abs(x))


def encode_sog(asset) -> bytes:
    n, k = len(asset), asset.sh_rest.shape[1]
    order = morton_order(asset.means)
    width = max(4, math.ceil(math.sqrt(n) / 4) * 4)
    height = max(4, math.ceil(n / width / 4) * 4)

    def image(channels: list[np.ndarray], alpha=None) -> bytes:
        img = np.zeros((width * height, 4), np.uint8)
        img[:, 3] = 255
        for c, v in enumerate(channels):
            img[:n, c] = v
        if alpha is not None:
            img[:n, 3] = alpha
        return _webp(img.reshape(height, width, 4))

    files = {}
    a = asset
    # means
    lt = _log_t(a.means[order].astype(np.float64))
    mins = lt.min(0) if n else np.zeros(3)
    maxs = lt.max(0) if n else np.zeros(3)
    span = np.where(maxs - mins > 0, maxs - mins, 1.0)
    m16 = np.clip(np.round(65535 * (lt - mins) / span), 0, 65535).astype(np.uint32)
    files["means_l.webp"] = image([m16[:, i] & 255 for i in range(3)])
    files["means_u.webp"] = image([m16[:, i] >> 8 for i in range(3)])
    # quats
    q = a.quats_normalized[order].astype(np.float64)
    largest = np.argmax(np.abs(q), axis=1)
    q = q * (np.where(q[np.arange(n), largest] < 0, -1.0, 1.0) * np.sqrt(2))[:, None]
    idx = np.array(_QUAT_IDX)[largest] if n else np.zeros((0, 3), np.int64)
    small = np.take_along_axis(q, idx, axis=1)
    qb = np.clip(np.round(255 * (small * 0.5 + 0.5)), 0, 255).astype(np.uint8)
    files["quats.webp"] = image([qb[:, 0], qb[:, 1], qb[:, 2]], (252 + largest).astype(np.uint8))
    # scales, sh0 + opacity
    s_code, s_lab = kmeans_1d(a.scales_log[order])
    files["scales.webp"] = image([s_lab[:, i] for i in range(3)])
    c_code, c_lab = kmeans_1d(a.sh_dc[order])
    opacity = np.clip(np.round(a.opacity[order].astype(np.float64) * 255), 0, 255).astype(np.uint8)
    files["sh0.webp"] = image([c_lab[:, i] for i in range(3)], opacity)
    meta = {"version": 2, "asset": {"generator": "Auto3R"}, "count": n,
            "means": {"mins": mins.tolist(), "maxs": maxs.tolist(), "files": ["means_l.webp", "means_u.webp"]},
            "scales": {"codebook": s_code.tolist(), "files": ["scales.webp"]},
            "quats": {"files": ["quats.webp"]},
            "sh0": {"codebook": c_code.tolist(), "files": ["sh0.webp"]}}
    if k and n:
        rest = a.sh_rest[order].transpose(0, 2, 1).reshape(n, 3 * k)  # channel-major, as f_rest_*
        size = min(64, 2 ** math.floor(math.log2(n / 1024))) * 1024 if n >= 1024 else 2 ** math.floor(math.log2(n))
        size = max(1, min(size, MAX_PALETTE, n))
        centres, labels = kmeans(rest, size)
        sh_code, sh_lab = kmeans_1d(centres)           # (size, 3K) -> codebook indices
        rows = math.ceil(size / 64)
        pal = np.zeros((rows * 64, k, 4), np.uint8)
        pal[..., 3] = 255
        for ch in range(3):
            pal[:size, :, ch] = sh_lab[:, ch * k:(ch + 1) * k]
        files["shN_centroids.webp"] = _webp(pal.reshape(rows, 64 * k, 4))
        files["shN_labels.webp"] = image([labels & 255, labels >> 8])
        meta["shN"] = {"count": size, "bands": a.sh_degree, "codebook": sh_code.tolist(),
                       "files": ["shN_centroids.webp", "shN_labels.webp"]}
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as z:
        z.writestr("meta.json", json.dumps(meta))
        for name, data in files.items():
            z.writestr(name, data)
    return buf.getvalue()


def write_sog(path: str | os.PathLike, asset, axes: str = "3dgs") -> Path:
    """Write ``asset`` (Blender's axes) as a bundled PlayCanvas SOG (``.sog`` zip), atomically, in
    ``axes`` (core.assets.transform.AXES; SOG has no field for it: the 3DGS convention by default)."""
    if not isinstance(asset, GaussianAsset):
        raise TypeError(f"write_sog expects a GaussianAsset, got {type(asset).__name__}")
    return atomic_write_bytes(path, encode_sog(to_axes(asset, axes)))


def _image(path, z: zipfile.ZipFile, name, count: int, what: str) -> np.ndarray:
    from PIL import Image
    try:
        data = z.read(name)
    except KeyError:
        raise ValueError(f"{path}: not a valid .sog ({what} image {name!r} missing from the zip)") from None
    try:
        with Image.open(io.BytesIO(data)) as im:
            if im.format != "WEBP":
                raise ValueError(im.format)
            rgba = np.asarray(im.convert("RGBA"))
    except Exception as e:  # noqa: BLE001 (PIL raises many types for corrupt images)
        raise ValueError(f"{path}: not a valid .sog ({name} is not a readable WebP image: {e})") from None
    flat = rgba.reshape(-1, 4)
    if len(flat) < count:
        raise ValueError(f"{path}: not a valid .sog ({name} has {len(flat)} texels for {count} Gaussians)")
    return flat


def _smallest_three_quats(qt: np.ndarray) -> np.ndarray:
    """Version 2: three components in RGB, the largest one's index + 252 in A."""
    n = len(qt)
    tag = qt[:, 3].astype(np.int64)
    ok = (tag >= 252) & (tag <= 255)
    largest = np.where(ok, tag - 252, 0)
    abc = (qt[:, :3].astype(np.float64) / 255 * 2 - 1) / np.sqrt(2)
    quats = np.zeros((n, 4))
    for w in range(4):
        sel = largest == w
        quats[np.ix_(sel, _QUAT_IDX[w])] = abc[sel]
        quats[sel, w] = np.sqrt(np.maximum(0, 1 - (abc[sel] ** 2).sum(1)))
    quats[~ok] = [1, 0, 0, 0]
    return quats


def _exp_map_quats(qt: np.ndarray) -> np.ndarray:
    """Version 3: a 24-bit exponential map in RGB, p = (rgb - 128) / 127, |p| = 1 a half turn."""
    p = (qt[:, :3].astype(np.float64) - 128) / 127
    r = np.linalg.norm(p, axis=1)
    t = np.pi / 2 * r
    k = np.where(r > 1e-12, np.sin(t) / np.maximum(r, 1e-12), np.pi / 2)
    return np.concatenate([np.cos(t)[:, None], p * k[:, None]], 1)


def decode_sog(z: zipfile.ZipFile, path):
    def bad(what):
        return ValueError(f"{path}: not a valid .sog ({what})")

    try:
        meta = json.loads(z.read("meta.json"))
    except KeyError:
        raise bad("the zip has no meta.json") from None
    except (ValueError, UnicodeDecodeError):
        raise bad("meta.json is not JSON") from None
    if not isinstance(meta, dict):
        raise bad("meta.json is not an object")
    version = meta.get("version")
    if version not in (2, 3):
        raise bad(f"meta.json version {version!r}; versions 2 and 3 are supported")
    try:
        n = int(meta["count"])
        mins = np.asarray(meta["means"]["mins"], np.float64).reshape(3)
        maxs = np.asarray(meta["means"]["maxs"], np.float64).reshape(3)
        mfiles, qfile = meta["means"]["files"], meta["quats"]["files"][0]
        s_code = np.asarray(meta["scales"]["codebook"], np.float32).reshape(-1)
        c_code = np.asarray(meta["sh0"]["codebook"], np.float32).reshape(-1)
        sfile, cfile = meta["scales"]["files"][0], meta["sh0"]["files"][0]
        shn = meta.get("shN")
        bands = int(shn["bands"]) if shn else 0
        if shn:
            sh_code = np.asarray(shn["codebook"], np.float32).reshape(-1)
            palette, (pfile, lfile) = int(shn["count"]), shn["files"][:2]
    except (KeyError, IndexError, TypeError, ValueError) as e:
        raise bad(f"meta.json lacks or garbles {e}") from None
    if n < 0 or len(s_code) < 256 or len(c_code) < 256 or bands not in _SH_COEFFS:
        raise bad("meta.json count, codebooks or SH bands out of range")
    lo = _image(path, z, mfiles[0], n, "means")[:n, :3].astype(np.uint32)
    hi = _image(path, z, mfiles[1], n, "means")[:n, :3].astype(np.uint32)
    span = np.where(maxs - mins != 0, maxs - mins, 1.0)
    lt = mins + span * ((lo | (hi << 8)) / 65535.0)
    means = np.sign(lt) * np.expm1(np.abs(lt))
    qt = _image(path, z, qfile, n, "quats")[:n]
    quats = _exp_map_quats(qt) if version == 3 else _smallest_three_quats(qt)
    scales = s_code[_image(path, z, sfile, n, "scales")[:n, :3]]
    c0 = _image(path, z, cfile, n, "sh0")[:n]
    # opacity byte: linear in version 2; (b / 204)^2 in version 3, which may exceed 1 (clamped here)
    alpha = np.clip((c0[:, 3] / 204.0) ** 2 if version == 3 else c0[:, 3] / 255.0, 1e-6, 1 - 1e-6)
    rest = None
    if bands:
        k = _SH_COEFFS[bands]
        pal = _image(path, z, pfile, 0, "shN centroids")
        labels = _image(path, z, lfile, n, "shN labels")[:n]
        lab = labels[:, 0].astype(np.int64) | (labels[:, 1].astype(np.int64) << 8)
        if version == 3:                                     # 24-bit palette labels
            lab |= labels[:, 2].astype(np.int64) << 16
        if len(pal) < palette * k or len(sh_code) < 256:
            raise bad(f"shN palette image holds {len(pal) // k} entries, meta.json says {palette}")
        pal = pal[:palette * k].reshape(palette, k, 4)
        coeff = sh_code[pal[..., :3]]                       # (palette, K, 3)
        rest = np.zeros((n, k, 3), np.float32)
        valid = lab < palette
        rest[valid] = coeff[lab[valid]]
    return GaussianAsset(means=means, scales_log=scales, quats=quats, opacity_logit=np.log(alpha / (1 - alpha)),
                         sh_dc=c_code[c0[:, :3]], sh_rest=rest)


def read_sog(path: str | os.PathLike, axes: str = "3dgs"):
    """Read a bundled SOG (a ``.sog`` zip holding meta.json and the WebP images) written in
    ``axes``, into Blender's."""
    path = Path(path)
    data = read_bytes(path)
    try:
        z = zipfile.ZipFile(io.BytesIO(data))
    except (zipfile.BadZipFile, OSError):
        raise ValueError(f"{path}: not a .sog file (not a zip archive, or truncated)") from None
    try:
        with z:
            return from_axes(decode_sog(z, path), axes)
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError, zlib.error) as e:
        raise ValueError(f"{path}: not a valid .sog (corrupt zip member: {e})") from None
