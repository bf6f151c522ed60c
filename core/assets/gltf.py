"""glTF binary (``.glb``) with the ``KHR_gaussian_splatting`` extension (no bpy).

One mesh of one POINTS primitive whose attributes are the Gaussians, all float32:
``POSITION`` (VEC3, with min / max), ``COLOR_0`` (VEC4 normalised bytes: the band-0 colour and
opacity, for readers without the extension), ``KHR_gaussian_splatting:ROTATION`` (VEC4, x y z w),
``:SCALE`` (VEC3, linear standard deviations), ``:OPACITY`` (SCALAR, after the sigmoid) and
``:SH_DEGREE_l_COEF_n`` (VEC3 per coefficient, RGB; degree 0 is the DC term), with the
extension's ``kernel: ellipse`` and ``colorSpace: srgb_rec709_display``. Axes are glTF's (+Y up,
the asset's front towards +Z): file = (x, z, -y) of Blender's, as Blender's glTF exporter writes
(core.assets.transform.AXES "rub"). The extension is a release candidate; the layout follows what
npm ``@playcanvas/splat-transform`` 3.13 reads and writes, which tests/test_formats.py checks.
"""
from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import numpy as np

from ..fileio import atomic_write_bytes
from ..mathutil import logit
from .asset import GaussianAsset, read_bytes
from .transform import from_axes, to_axes

EXT = "KHR_gaussian_splatting"
GLB_MAGIC, JSON_CHUNK, BIN_CHUNK = 0x46546C67, 0x4E4F534A, 0x004E4942
FLOAT, UNSIGNED_BYTE = 5126, 5121
_WIDTH = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}


def _sh_names(degree: int) -> list[str]:
    return [f"{EXT}:SH_DEGREE_{d}_COEF_{c}" for d in range(1, degree + 1) for c in range(2 * d + 1)]


def _attributes(asset: GaussianAsset) -> list[tuple[str, np.ndarray]]:
    rgba = np.concatenate([asset.rgb, asset.opacity[:, None]], 1).astype(np.float64)
    q = asset.quats_normalized
    out = [("POSITION", asset.means), ("COLOR_0", np.clip(np.round(rgba * 255), 0, 255).astype(np.uint8)),
           (f"{EXT}:ROTATION", q[:, [1, 2, 3, 0]]), (f"{EXT}:SCALE", asset.scales),
           (f"{EXT}:OPACITY", asset.opacity), (f"{EXT}:SH_DEGREE_0_COEF_0", asset.sh_dc)]
    out += [(name, asset.sh_rest[:, j]) for j, name in enumerate(_sh_names(asset.sh_degree))]
    return out


def encode_glb(asset: GaussianAsset) -> bytes:
    """The bytes of ``asset`` (as given: no axis change) as a ``.glb``."""
    if len(asset) == 0:
        raise ValueError("a .glb needs at least one Gaussian (glTF accessors cannot be empty)")
    views, accessors, attributes, body = [], [], {}, bytearray()
    for i, (name, values) in enumerate(_attributes(asset)):
        data = np.ascontiguousarray(values, np.uint8 if values.dtype == np.uint8 else "<f4")
        views.append({"buffer": 0, "byteOffset": len(body), "byteLength": data.nbytes, "target": 34962})
        acc = {"bufferView": i, "componentType": UNSIGNED_BYTE if data.dtype == np.uint8 else FLOAT,
               "count": len(asset), "type": {1: "SCALAR", 3: "VEC3", 4: "VEC4"}[1 if data.ndim == 1 else data.shape[1]]}
        if data.dtype == np.uint8:
            acc["normalized"] = True
        if name == "POSITION":
            acc["min"], acc["max"] = data.min(0).tolist(), data.max(0).tolist()
        accessors.append(acc)
        attributes[name] = i
        body += data.tobytes() + b"\0" * (-data.nbytes % 4)
    gltf = {"asset": {"version": "2.0", "generator": "Auto3R"}, "extensionsUsed": [EXT], "scene": 0,
            "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}], "buffers": [{"byteLength": len(body)}],
            "bufferViews": views, "accessors": accessors,
            "meshes": [{"primitives": [{"attributes": attributes, "mode": 0, "extensions": {EXT: {
                "kernel": "ellipse", "colorSpace": "srgb_rec709_display", "sortingMethod": "cameraDistance",
                "projection": "perspective"}}}]}]}
    text = json.dumps(gltf, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)
    total = 12 + 8 + len(text) + 8 + len(body)
    return (struct.pack("<III", GLB_MAGIC, 2, total) + struct.pack("<II", len(text), JSON_CHUNK) + text
            + struct.pack("<II", len(body), BIN_CHUNK) + bytes(body))


def write_glb(path: str | os.PathLike, asset) -> Path:
    """Write ``asset`` (Blender's axes) as a ``.glb`` in glTF's axes, atomically."""
    if not isinstance(asset, GaussianAsset):
        raise TypeError(f"write_glb expects a GaussianAsset, got {type(asset).__name__}")
    return atomic_write_bytes(path, encode_glb(to_axes(asset, "rub")))


def _bad(path, what: str) -> ValueError:
    return ValueError(f"{path}: not a Gaussian .glb ({what})")


def _chunks(data: bytes, path) -> tuple[dict, bytes]:
    if len(data) < 20 or struct.unpack_from("<I", data)[0] != GLB_MAGIC:
        raise _bad(path, "no glTF binary header")
    version, total = struct.unpack_from("<II", data, 4)
    if version != 2:
        raise _bad(path, f"glTF binary version {version}; expected 2")
    if total > len(data):
        raise _bad(path, f"truncated: {total} bytes declared, {len(data)} present")
    length, kind = struct.unpack_from("<II", data, 12)
    if kind != JSON_CHUNK or 20 + length > len(data):
        raise _bad(path, "its first chunk is not JSON, or it is truncated")
    try:
        gltf = json.loads(data[20:20 + length])
    except ValueError as e:
        raise _bad(path, f"its JSON does not parse: {e}") from None
    at = 20 + length
    body = b""
    if at + 8 <= len(data):
        blen, bkind = struct.unpack_from("<II", data, at)
        if bkind == BIN_CHUNK:
            body = data[at + 8:at + 8 + blen]
    return gltf, body


def _primitive(gltf: dict, path) -> dict:
    if EXT not in gltf.get("extensionsUsed", []):
        raise _bad(path, f"extensionsUsed does not name {EXT}")
    prims = [p for m in gltf.get("meshes", []) for p in m.get("primitives", []) if EXT in p.get("extensions", {})]
    if len(prims) != 1:
        raise _bad(path, f"expected one {EXT} primitive, found {len(prims)}")
    if prims[0].get("mode", 0) != 0:
        raise _bad(path, "the Gaussian primitive is not POINTS")
    if prims[0]["extensions"][EXT].get("kernel", "ellipse") != "ellipse":
        raise _bad(path, f"kernel {prims[0]['extensions'][EXT].get('kernel')!r}; only 'ellipse' is read")
    return prims[0]


def _reader(gltf: dict, body: bytes, attributes: dict, path):
    def read(name: str, kind: str) -> np.ndarray:
        if name not in attributes:
            raise _bad(path, f"attribute {name!r} missing")
        try:
            acc = gltf["accessors"][attributes[name]]
            view = gltf["bufferViews"][acc["bufferView"]]
            n, width = acc["count"], _WIDTH[acc["type"]]
        except (KeyError, IndexError, TypeError):
            raise _bad(path, f"attribute {name!r} has a broken accessor") from None
        if acc["type"] != kind or acc["componentType"] != FLOAT or acc.get("sparse"):
            raise _bad(path, f"{name} is {acc['type']} of component type {acc['componentType']}; "
                             f"expected float {kind} (quantised glTF splats are not read yet)")
        start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
        stride = view.get("byteStride", 4 * width)
        if view.get("buffer", 0) != 0 or start + stride * (n - 1) + 4 * width > len(body):
            raise _bad(path, f"{name}'s data lies outside the file's binary chunk (truncated?)")
        rows = np.ndarray((n, width), "<f4", body, start, (stride, 4))
        return np.array(rows[:, 0] if kind == "SCALAR" else rows, np.float32)
    return read


def decode_glb(data: bytes, path="<bytes>") -> GaussianAsset:
    """Parse ``.glb`` bytes with one KHR_gaussian_splatting primitive (float accessors; as stored)."""
    gltf, body = _chunks(data, path)
    attributes = _primitive(gltf, path)["attributes"]
    read = _reader(gltf, body, attributes, path)
    degree = 0
    while degree < 3 and f"{EXT}:SH_DEGREE_{degree + 1}_COEF_0" in attributes:
        degree += 1
    means = read("POSITION", "VEC3")
    rest = np.stack([read(name, "VEC3") for name in _sh_names(degree)], 1) if degree else None
    scale = np.maximum(read(f"{EXT}:SCALE", "VEC3"), np.finfo(np.float32).tiny)
    opacity = np.clip(read(f"{EXT}:OPACITY", "SCALAR"), 1e-6, 1 - 1e-6)
    rot = read(f"{EXT}:ROTATION", "VEC4")
    if not (np.isfinite(means).all() and np.isfinite(scale).all()):
        raise _bad(path, "positions or scales are not finite numbers")
    return GaussianAsset(means=means, scales_log=np.log(scale), quats=rot[:, [3, 0, 1, 2]], opacity_logit=logit(opacity),
                         sh_dc=read(f"{EXT}:SH_DEGREE_0_COEF_0", "VEC3"), sh_rest=rest)


def read_glb(path: str | os.PathLike) -> GaussianAsset:
    """Read a Gaussian ``.glb`` (glTF's axes) into Blender's axes."""
    path = Path(path)
    return from_axes(decode_glb(read_bytes(path), path), "rub")

