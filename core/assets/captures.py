"""Captured views: an image, its depth and mask, and the camera it was taken from (no bpy).

A ``View`` stores straight (not premultiplied) RGB in [0, 1], alpha in [0, 1] (the object
mask from Blender's transparent film) and planar camera-space z depth, 0 where nothing was hit.
Training and evaluation composite over one constant background colour with
:meth:`View.composite`, the same everywhere.
"""
from __future__ import annotations

from dataclasses import dataclass
import io
import json
import os
from pathlib import Path

import numpy as np

from ..cameras import Camera
from ..fileio import atomic_write_bytes, atomic_write_text, ensure_writable_dir


@dataclass
class View:
    camera: Camera
    rgb: np.ndarray      # (H, W, 3) float32 straight colour in [0, 1]
    alpha: np.ndarray    # (H, W) float32 in [0, 1]
    depth: np.ndarray    # (H, W) float32 planar z, 0 = background
    name: str = ""

    def __post_init__(self):
        h, w = self.camera.height, self.camera.width
        self.rgb = np.asarray(self.rgb, dtype=np.float32)
        self.alpha = np.asarray(self.alpha, dtype=np.float32)
        self.depth = np.asarray(self.depth, dtype=np.float32)
        for key, arr, shape in (("rgb", self.rgb, (h, w, 3)), ("alpha", self.alpha, (h, w)),
                                ("depth", self.depth, (h, w))):
            if arr.shape != shape:
                raise ValueError(f"view {self.name!r}: {key} has shape {arr.shape}, expected {shape}")

    def composite(self, background=(1.0, 1.0, 1.0)) -> np.ndarray:
        """RGB over a constant background, (H, W, 3) float32."""
        bg = np.asarray(background, dtype=np.float32)
        a = self.alpha[..., None]
        return self.rgb * a + bg * (1 - a)


def _png_bytes(rgba_u8: np.ndarray) -> bytes:
    from PIL import Image
    buf = io.BytesIO()
    Image.fromarray(rgba_u8, "RGBA").save(buf, format="PNG")
    return buf.getvalue()


def save_views(views: list[View], folder: str | os.PathLike) -> Path:
    """Write ``view_NNN.png`` (RGBA), ``view_NNN_depth.npy`` and ``cameras.json`` atomically."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    meta = []
    for i, v in enumerate(views):
        stem = v.name or f"view_{i:03d}"
        rgba = np.concatenate([v.rgb, v.alpha[..., None]], -1)
        atomic_write_bytes(folder / f"{stem}.png", _png_bytes(np.round(np.clip(rgba, 0, 1) * 255).astype(np.uint8)))
        buf = io.BytesIO()
        np.save(buf, v.depth.astype(np.float32))
        atomic_write_bytes(folder / f"{stem}_depth.npy", buf.getvalue())
        meta.append({"name": stem, "image": f"{stem}.png", "depth": f"{stem}_depth.npy",
                     "camera": v.camera.to_dict()})
    atomic_write_text(folder / "cameras.json", json.dumps({"depth": "planar_z", "views": meta}, indent=1))
    return folder


def write_transforms(views: list[View], folder: str | os.PathLike, image_dir: str = "train",
                     indices: list[int] | None = None) -> Path:
    """A nerfstudio ``transforms.json`` in ``folder`` over views saved by :func:`save_views` in
    ``folder/image_dir`` (OpenGL camera-to-world ``transform_matrix``, pinhole intrinsics per
    frame, planar depth). ``indices``: each view's candidate index, recorded per frame."""
    if not views:
        raise ValueError("no captured views to export")
    c0 = views[0].camera
    frames = []
    for k, v in enumerate(views):
        stem = v.name or f"view_{k:03d}"
        c = v.camera
        frame = {"file_path": f"{image_dir}/{stem}.png", "depth_file_path": f"{image_dir}/{stem}_depth.npy",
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
    return atomic_write_text(Path(folder) / "transforms.json", json.dumps(meta, indent=1))


def write_captures(train: list[View], test: list[View], folder: str | os.PathLike,
                   indices: list[int] | None = None) -> Path:
    """The captures layout: ``train/`` and ``eval/`` (see :func:`save_views`) and a nerfstudio
    ``transforms.json`` over the training views. Returns ``folder``."""
    folder = ensure_writable_dir(folder)
    save_views(train, folder / "train")
    if test:
        save_views(test, folder / "eval")
    if train:
        write_transforms(train, folder, "train", indices)
    return folder


def load_views(folder: str | os.PathLike) -> list[View]:
    """Read a folder written by :func:`save_views`."""
    from PIL import Image
    folder = Path(folder)
    index = folder / "cameras.json"
    if not index.is_file():
        raise FileNotFoundError(f"{index} not found: not a captures folder")
    meta = json.loads(index.read_text())
    views = []
    for m in meta["views"]:
        rgba = np.asarray(Image.open(folder / m["image"]).convert("RGBA"), dtype=np.float32) / 255.0
        depth = np.load(folder / m["depth"])
        views.append(View(Camera.from_dict(m["camera"]), rgba[..., :3], rgba[..., 3], depth, m["name"]))
    return views
