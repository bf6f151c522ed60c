"""Scan outputs that need no Blender: nerfstudio-style captures, the Gaussian asset, the report.

Pure Python + numpy (the scan's worker thread calls these): no bpy here.
"""
from __future__ import annotations

import io
import json
import os
from pathlib import Path

import numpy as np

from ..core.asset_io import GaussianAsset, write_ply, write_splat
from ..core.fileio import atomic_write_bytes, atomic_write_text, ensure_writable_dir
from ..core.views import View, _png_bytes


def write_transforms(views: list[View], folder: str | os.PathLike, indices: list[int] | None = None) -> Path:
    """Write ``images/frame_NNNNN.png`` (RGBA), ``depth/frame_NNNNN.npy`` (planar z) and a
    nerfstudio ``transforms.json`` (OpenGL camera-to-world ``transform_matrix``, pinhole
    intrinsics per frame). Returns the path of transforms.json."""
    if not views:
        raise ValueError("no captured views to export")
    folder = ensure_writable_dir(folder)
    (folder / "images").mkdir(exist_ok=True)
    (folder / "depth").mkdir(exist_ok=True)
    c0 = views[0].camera
    frames = []
    for k, v in enumerate(views):
        stem = f"frame_{k + 1:05d}"
        rgba = np.concatenate([v.rgb, v.alpha[..., None]], -1)
        atomic_write_bytes(folder / "images" / f"{stem}.png",
                           _png_bytes(np.round(np.clip(rgba, 0, 1) * 255).astype(np.uint8)))
        buf = io.BytesIO()
        np.save(buf, v.depth.astype(np.float32))
        atomic_write_bytes(folder / "depth" / f"{stem}.npy", buf.getvalue())
        c = v.camera
        frame = {"file_path": f"images/{stem}.png", "depth_file_path": f"depth/{stem}.npy",
                 "transform_matrix": c.blender_matrix_world().tolist(),
                 "fl_x": c.fx, "fl_y": c.fy, "cx": c.cx, "cy": c.cy, "w": c.width, "h": c.height,
                 "auto3r_name": v.name}
        if indices is not None:
            frame["auto3r_candidate"] = int(indices[k])
        frames.append(frame)
    meta = {"camera_model": "OPENCV", "fl_x": c0.fx, "fl_y": c0.fy, "cx": c0.cx, "cy": c0.cy,
            "w": c0.width, "h": c0.height, "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
            "depth_unit_scale_factor": 1.0, "auto3r_depth": "planar camera-space z, 0 = background",
            "frames": frames}
    return atomic_write_text(folder / "transforms.json", json.dumps(meta, indent=1))


def write_asset(out: str | os.PathLike, asset: GaussianAsset) -> list[Path]:
    """``asset.ply`` and ``asset.splat`` in ``out``."""
    out = ensure_writable_dir(out)
    return [write_ply(out / "asset.ply", asset), write_splat(out / "asset.splat", asset)]


def write_report(out: str | os.PathLike, report: dict) -> Path:
    from ..core.pipeline import _jsonable
    return atomic_write_text(Path(out) / "metrics.json", json.dumps(_jsonable(report), indent=1))
