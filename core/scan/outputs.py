"""The scan's output folder, the same for every front end (no bpy); every file written atomically.

::

    OUT/asset.ply                INRIA 3DGS PLY (SH degree 3), 3DGS axes (y down)
    OUT/asset.splat              antimatter15 .splat, 3DGS axes
    OUT/asset.spz                Niantic .spz (SH kept, about 8x smaller than the PLY), RUB (y up)
    OUT/captures/train/          NAME.png (RGBA), NAME_depth.npy (planar z), cameras.json
    OUT/captures/eval/           the held-out views, same files
    OUT/captures/transforms.json nerfstudio, over captures/train
    OUT/robot/                   robot layout: trajectory.json, trajectory.csv, replay_piper.py
    OUT/metrics.json             held-out quality, steps, config ... (``format_version``)
    OUT/compare.png              held-out views: ground truth | reconstruction | 4x error
    OUT/checkpoint.pt            the scan state ``--resume`` continues from (see checkpoint.py)
    OUT/checkpoint_views/        the captured views, lossless, in the scan frame

Everything is in the object's own units and place (world); the scan's normalised frame
(``metrics.json`` setup.frame) never shows in the outputs. The assets are in their formats' axes
(core.assets.formats.FILE_AXES; ``metrics.json`` asset_axes), so each opens upright where it is
taken; the captures' cameras are in Blender's world axes (Z up), as Blender placed them.
"""
from __future__ import annotations

import json
import platform

import torch

from ..assets.captures import write_captures
from ..assets.formats import FILE_AXES, gaussian_suffix, write_gaussians
from ..fileio import atomic_path, atomic_write_text, ensure_writable_dir, to_jsonable
from .folder import ASSET_FILES, CHECKPOINT, VIEWS_DIR
from .evaluation import compare_image
from .loop import ScanResult

FORMAT_VERSION = 1
AXES_NAMES = {"3dgs": "3dgs: x right, y down, z forward (file = (x, -z, y) of Blender's)",
              "rub": "rub: x right, y up, z back (file = (x, z, -y) of Blender's)"}
def write_outputs(result: ScanResult, out, extra: dict | None = None) -> dict:
    """Write ``result`` to ``out`` (layout above); returns the metrics.json content. A scan
    stopped before training writes only what it has (captures, metrics.json)."""
    out = ensure_writable_dir(out)
    tr, files, frame = result.trainer, [], result.setup.frame
    if result.asset is not None:
        asset = result.asset
        for name in ASSET_FILES:        # each in its format's axes (FILE_AXES)
            write_gaussians(out / name, asset)
        files += list(ASSET_FILES)
    if result.train_views or result.test_views:
        write_captures([frame.view_to_world(v) for v in result.train_views],
                       [frame.view_to_world(v) for v in result.test_views], out / "captures",
                       _candidate_indices(result))
        files += ["captures/train"] + (["captures/eval"] if result.test_views else []) + \
            (["captures/transforms.json"] if result.train_views else [])
    if result.test_renders:
        from PIL import Image
        with atomic_path(out / "compare.png") as tmp:
            Image.fromarray(compare_image(result.test_views, result.test_renders, tr.config.background)).save(
                tmp, format="PNG")
        files.append("compare.png")
    if result.trajectory is not None and len(result.trajectory.captures):
        from ..robot.export import write_trajectory
        write_trajectory(result.trajectory, out / "robot", {"scan": {"config": result.config.to_dict(),
                                                                     "object": (extra or {}).get("object")}})
        files.append("robot")
    metrics = report(result, extra)
    files += [f for f in (CHECKPOINT, VIEWS_DIR) if (out / f).exists()]
    metrics["files"] = files + ["metrics.json"]
    if result.asset is not None:
        metrics["asset_axes"] = {name: AXES_NAMES[FILE_AXES[gaussian_suffix(name)]] for name in ASSET_FILES}
    atomic_write_text(out / "metrics.json", json.dumps(to_jsonable(metrics), indent=1))
    return metrics


def _candidate_indices(result: ScanResult) -> list[int]:
    """Each training view's candidate index (-1: a frame taken along a robot path)."""
    if not result.view_names:
        return result.captured
    return [int(n.split("_")[1]) if n.startswith("cand_") else -1 for n in result.view_names]


def report(result: ScanResult, extra: dict | None = None) -> dict:
    """The content of metrics.json."""
    m = {"format_version": FORMAT_VERSION, **result.metrics, "cancelled": result.cancelled,
         "error": result.error, "captured": result.captured, "steps": result.steps, "curve": result.curve,
         "config": result.config.to_dict(), "setup": result.setup.summary(),
         "train_config": result.trainer.config.to_dict() if result.trainer is not None else None,
         "environment": {"python": platform.python_version(), "torch": torch.__version__,
                         "threads": torch.get_num_threads(), "machine": platform.machine()},
         "depth_convention": "planar camera-space z"}
    m.update(extra or {})
    return m
