"""A scan's resumable state on disk (no bpy).

::

    OUT/checkpoint.pt          the scan state: settings, cameras, the loop's records and random
                               state, the trainer (Gaussians, optimiser, densification, RNGs)
    OUT/checkpoint_views/      every captured view as it arrives, lossless (NAME.npz, scan frame)

The loop saves each captured view at once and the state every ``checkpoint_every`` iterations,
when it stops and at the end, so a killed scan loses at most the training since the last save;
views captured after it are reused, not rendered again. Every write is atomic.
"""
from __future__ import annotations

import io
import json
import os
from pathlib import Path

import numpy as np

from ..assets.captures import View
from ..cameras import Camera
from ..fileio import atomic_write_bytes
from ..folderlock import FolderLock

from .folder import CHECKPOINT, VIEWS_DIR

KIND = "auto3r-scan"
VERSION = 1


class ResumeError(ValueError):
    """A folder cannot be resumed; the message says why and what to do."""


class ScanStore:
    """The checkpoint files of one output folder, and the folder's lock while a scan holds it."""

    def __init__(self, out: str | os.PathLike):
        self.out = Path(out)
        self.path = self.out / CHECKPOINT
        self.views = self.out / VIEWS_DIR
        self.waiting = None      # the scan loop while its trainer waits on a capture (see emergency_asset)
        self.lock = FolderLock(self.out)

    # --- the folder's one writer (core/folderlock.py) ----------------------------------------
    def hold(self, what: str = "an Auto3R scan") -> bool:
        """Take the folder's lock for this scan (FolderBusy names the holder if another has it).
        True when this call took it (the caller releases it); False when this store held it already."""
        if self.lock.held:
            return False
        self.lock.what = what
        self.lock.acquire()
        return True

    def release(self) -> None:
        self.lock.release()

    # --- views ------------------------------------------------------------------------------
    def _view_path(self, name: str) -> Path:
        return self.views / f"{name}.npz"

    def has_view(self, name: str) -> bool:
        return self._view_path(name).is_file()

    def save_view(self, view: View, key: str | None = None) -> None:
        """Save ``view`` under ``key`` (default: its name), lossless."""
        self.views.mkdir(parents=True, exist_ok=True)
        buf = io.BytesIO()
        meta = {"camera": view.camera.to_dict(), "name": view.name}
        np.savez(buf, rgb=view.rgb, alpha=view.alpha, depth=view.depth,
                 meta=np.frombuffer(json.dumps(meta).encode(), np.uint8))
        atomic_write_bytes(self._view_path(key or view.name), buf.getvalue())

    def load_view(self, key: str) -> View:
        try:
            with np.load(self._view_path(key)) as z:
                meta = json.loads(z["meta"].tobytes().decode())
                return View(Camera.from_dict(meta["camera"]), z["rgb"], z["alpha"], z["depth"], meta["name"])
        except (OSError, ValueError, KeyError) as e:
            raise ResumeError(f"{self._view_path(key)} is damaged ({e}); rerun the scan with --overwrite") from None

    # --- the state --------------------------------------------------------------------------
    def save(self, state: dict) -> Path:
        import torch
        buf = io.BytesIO()
        torch.save({"kind": KIND, "version": VERSION, **state}, buf)
        return atomic_write_bytes(self.path, buf.getvalue())

    def load(self) -> dict:
        import torch
        if not self.path.is_file():
            raise ResumeError(f"{self.out} holds no scan checkpoint ({CHECKPOINT}); nothing to resume")
        try:
            st = torch.load(self.path, map_location="cpu", weights_only=False)
        except Exception as e:  # noqa: BLE001 - truncated, corrupt, not torch
            raise ResumeError(f"cannot read {self.path} ({type(e).__name__}); rerun the scan with --overwrite") from None
        if not isinstance(st, dict) or st.get("kind") != KIND:
            raise ResumeError(f"{self.path} is not an Auto3R scan checkpoint (an older scan's training "
                              f"checkpoint?); rerun the scan with --overwrite")
        if st.get("version") != VERSION:
            raise ResumeError(f"{self.path} has checkpoint version {st.get('version')}; this Auto3R reads "
                              f"version {VERSION}")
        return st

    def emergency_asset(self):
        """The Gaussians (world units) of a scan waiting on a capture, or None. For a stop
        signal that a long render holds up, from another thread: the trainer is idle then, and
        the state it would resume from was saved before the capture began."""
        loop = self.waiting
        tr = loop.trainer if loop is not None else None
        if tr is None or tr.step == 0:
            return None
        return loop.setup.frame.asset_to_world(tr.to_asset(sh_degree=tr.config.sh_degree))


def check_resumable(out) -> dict:
    """The state of the scan in ``out``, or ResumeError if there is none to continue."""
    st = ScanStore(out).load()
    if st.get("completed") and (Path(out) / "metrics.json").exists():   # done, outputs written (metrics.json last)
        raise ResumeError(f"the scan in {out} is complete; nothing to resume (pass --overwrite to scan again)")
    return st
