"""One compiled copy of the numba kernels per user, whatever the install path.

numba caches a ``cache=True`` kernel next to its source file (``__pycache__``), so every copy of
the sources compiles again: the Blender extension, the CLI's venv, an updated extension whose
kernels did not change. Compiling them all takes about a minute on 2 cores. Here the kernels
of this folder are cached in one per-user folder named by the hash of their sources (simd.py's
vector intrinsics included) and the numba version: any copy of the same sources finds them, a
changed file gets a new folder. numba checks each entry against its source's content hash and
the machine's CPU as usual.

Where: ``AUTO3R_KERNEL_CACHE`` if set, else the user cache folder (``~/.cache/auto3r/kernels``
on Linux). ``NUMBA_CACHE_DIR``, when set, wins as numba documents; an unwritable folder falls
back to numba's own locations. Folders unused for 30 days are removed when a new one is made.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path
import shutil
import time

import numba
from numba.core import caching, config

HERE = Path(__file__).resolve().parent
KERNEL_FILES = ("blur_cpu.py", "fisher.py", "project_cpu.py", "raster_cpu.py")   # with cache=True kernels
DIGEST_FILES = KERNEL_FILES + ("simd.py",)   # and what their code depends on (simd's vector intrinsics)
STALE_DAYS = 30
# numba 0.68's names (older releases had them with a leading underscore)
_IMPL = getattr(caching, "CacheImpl", None) or getattr(caching, "_CacheImpl")
_USER_WIDE = getattr(caching, "UserWideCacheLocator", None) or getattr(caching, "_UserWideCacheLocator")


def cache_root() -> Path:
    env = os.environ.get("AUTO3R_KERNEL_CACHE")
    if env:
        return Path(env).expanduser()
    from numba.misc.appdirs import AppDirs
    return Path(AppDirs(appname="auto3r", appauthor=False).user_cache_dir) / "kernels"


def sources_digest(folder: Path = HERE) -> str:
    h = hashlib.sha256()
    for name in DIGEST_FILES:
        h.update(name.encode() + b"\0" + (folder / name).read_bytes() + b"\0")
    return h.hexdigest()[:16]


def _prune(root: Path, keep: Path) -> None:
    cutoff = time.time() - STALE_DAYS * 86400
    for d in root.iterdir():
        try:
            if d != keep and d.is_dir() and d.stat().st_mtime < cutoff:
                shutil.rmtree(d, ignore_errors=True)
        except OSError:
            pass


class SharedKernelLocator(_USER_WIDE):
    """numba's locator for the kernels of this folder (or a copy of it): one shared folder."""

    folder: Path | None = None       # set by install()

    def __init__(self, py_func, py_file):
        super().__init__(py_func, py_file)
        self._cache_path = str(self.folder)

    @classmethod
    def from_function(cls, py_func, py_file):
        if cls.folder is None or config.CACHE_DIR or Path(py_file).name not in KERNEL_FILES:
            return None
        if py_func.__module__.split(".")[-2:-1] != ["render"]:
            return None     # the same sources imported under another name (a benchmark's baseline
            #                 copy): its entries would name a module other processes cannot import
        try:
            if sources_digest(Path(py_file).resolve().parent) != cls.folder.name.split("-")[0]:
                return None     # another copy with other sources: numba's own locations
        except OSError:
            return None
        return super().from_function(py_func, py_file)   # None where the folder is unwritable


def make_folder(root: Path, digest: str | None = None) -> Path | None:
    """This sources' folder under root, marked as in use; None where it cannot be written."""
    try:
        folder = root / f"{digest or sources_digest()}-numba{numba.__version__}"
        new = not folder.exists()
        folder.mkdir(parents=True, exist_ok=True)
        os.utime(folder)            # in use: not stale
        if new:
            _prune(root, folder)
    except OSError:
        return None
    return folder if os.access(folder, os.W_OK) else None


def install() -> Path | None:
    """Put the shared locator first (before the kernel modules are imported); its folder."""
    if SharedKernelLocator.folder is None:
        SharedKernelLocator.folder = make_folder(cache_root())
        if SharedKernelLocator.folder is None:
            return None
    if SharedKernelLocator not in _IMPL._locator_classes:
        _IMPL._locator_classes.insert(0, SharedKernelLocator)
    return SharedKernelLocator.folder
