"""A scan's output folder (no bpy, no torch: the add-on checks folders at load time): what a
scan writes there, and the rule for reusing a folder. A folder holding a scan is refused unless
the user asks to overwrite it (which removes that scan's files and nothing else) or to resume it.
"""
from __future__ import annotations

from pathlib import Path
import shutil

from ..fileio import OutputError, ensure_writable_dir

CHECKPOINT = "checkpoint.pt"        # the scan state (checkpoint.py)
VIEWS_DIR = "checkpoint_views"      # the captured views, lossless
ASSET_FILES = ("asset.ply", "asset.splat", "asset.spz")   # the Gaussians, each in its format's axes
# what a scan writes into its folder; --overwrite removes these and nothing else
SCAN_FILES = (*ASSET_FILES, "metrics.json", "compare.png", CHECKPOINT)
SCAN_FOLDERS = (VIEWS_DIR, "captures/train", "captures/eval", "robot", "recording")   # recording: a live scan's
CAPTURE_FILES = ("captures/transforms.json",)


def scan_entries(out) -> list[str]:
    """The entries of a scan in folder ``out`` (empty: no scan there)."""
    out = Path(out)
    return [n for n in SCAN_FILES + SCAN_FOLDERS + CAPTURE_FILES if (out / n).exists()]


def prepare_output(out, overwrite: bool = False) -> Path:
    """The output folder for a new scan: created if needed; one holding a scan is refused
    (OutputError) unless ``overwrite``, which removes that scan's files first. Other files in
    the folder are never touched."""
    out = ensure_writable_dir(out)
    found = scan_entries(out)
    if found and not overwrite:
        raise OutputError(f"{out} already holds a scan ({', '.join(found[:3])}); pass --overwrite to replace "
                          f"it, --resume to continue it, or choose another --out")
    for name in found:
        p = out / name
        shutil.rmtree(p) if p.is_dir() else p.unlink()
    for name in SCAN_FILES + CAPTURE_FILES:  # a killed atomic write's leftovers (fileio's names)
        p = out / name
        for tmp in list(p.parent.glob(f".{p.name}.*.tmp")) + list(p.parent.glob(f".{p.stem}.*.tmp{p.suffix}")):
            tmp.unlink(missing_ok=True)
    if (out / "captures").is_dir() and not any((out / "captures").iterdir()):
        (out / "captures").rmdir()
    return out
