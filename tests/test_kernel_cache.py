"""The numba kernels compile once per user: a copy of the same sources elsewhere (the installed
extension beside the CLI's venv) loads them from the shared cache; changed sources compile anew."""
from __future__ import annotations

import json
import os
from pathlib import Path
import shutil
import subprocess
import sys
import time
import types

import pytest

from auto3r.core.render import kernel_cache

from conftest import REPO

PROBE = r'''
import json
import numpy as np
from auto3r.core.render import kernel_cache, raster_cpu as R
import auto3r
R._reduce(np.zeros(3, np.int32), np.ones((3, 10), np.float32), 2)
s = R._reduce.stats
print("PROBE " + json.dumps({"package": auto3r.__file__, "folder": str(kernel_cache.SharedKernelLocator.folder),
                             "hits": sum(s.cache_hits.values()), "misses": sum(s.cache_misses.values())}))
'''


def _copy_package(dst: Path) -> Path:
    """The package's Python sources (what the extension zip installs) under dst/auto3r."""
    shutil.copytree(REPO / "core", dst / "auto3r" / "core", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(REPO / "__init__.py", dst / "auto3r" / "__init__.py")
    return dst


def _probe(cache: Path, path: Path | None = None, **extra) -> dict:
    env = {**os.environ, "AUTO3R_KERNEL_CACHE": str(cache), "PYTHONNOUSERSITE": "1"}
    env.pop("NUMBA_CACHE_DIR", None)
    env.update(extra)
    if path is not None:
        env["PYTHONPATH"] = str(path)
    r = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, timeout=300,
                       cwd=path or REPO)
    lines = [l for l in r.stdout.splitlines() if l.startswith("PROBE ")]
    assert r.returncode == 0 and lines, r.stdout + r.stderr
    return json.loads(lines[-1][len("PROBE "):])


def test_a_copy_of_the_sources_loads_the_compiled_kernels(tmp_path):
    cache = tmp_path / "cache"
    first = _probe(cache)
    assert first["package"] == str(REPO / "__init__.py") and (first["hits"], first["misses"]) == (0, 1)
    folder = Path(first["folder"])
    assert folder.parent == cache and any(folder.glob("raster_cpu._reduce-*.nbc"))
    copy = _probe(cache, _copy_package(tmp_path / "copy"))
    assert copy["package"] == str(tmp_path / "copy" / "auto3r" / "__init__.py")
    assert copy["folder"] == first["folder"] and (copy["hits"], copy["misses"]) == (1, 0)
    assert not list((tmp_path / "copy").rglob("*.nbi"))    # nothing beside the copy's sources
    # changed kernel sources: a folder of their own, compiled anew; the first one is kept
    changed = _copy_package(tmp_path / "changed")
    with open(changed / "auto3r" / "core" / "render" / "raster_cpu.py", "a") as f:
        f.write("\n# changed\n")
    other = _probe(cache, changed)
    assert other["folder"] != first["folder"] and (other["hits"], other["misses"]) == (0, 1)
    assert sorted(p.name for p in cache.iterdir()) == sorted([folder.name, Path(other["folder"]).name])


def test_numba_cache_dir_wins_and_other_files_are_left_to_numba(monkeypatch):
    from auto3r.core.render import raster_cpu
    fn, file = raster_cpu._reduce.py_func, raster_cpu.__file__
    if kernel_cache.SharedKernelLocator.folder is None:
        pytest.skip("no writable user cache folder here")
    assert kernel_cache.SharedKernelLocator.from_function(fn, file) is not None
    assert kernel_cache.SharedKernelLocator.from_function(fn, str(REPO / "core" / "mathutil.py")) is None
    # the same sources imported as another package (bench/rasterizer.py's baseline): not shared
    other = types.FunctionType(fn.__code__, fn.__globals__, fn.__name__)
    other.__module__ = "auto3r.core.render_0123456789ab.raster_cpu"
    assert kernel_cache.SharedKernelLocator.from_function(other, file) is None
    monkeypatch.setattr(kernel_cache.config, "CACHE_DIR", "/somewhere")   # NUMBA_CACHE_DIR, as numba documents
    assert kernel_cache.SharedKernelLocator.from_function(fn, file) is None


def test_folders_unwritable_and_stale(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    assert kernel_cache.make_folder(blocker / "cache") is None       # numba's own locations then
    root = tmp_path / "root"
    old = kernel_cache.make_folder(root, "0" * 16)
    recent = kernel_cache.make_folder(root, "1" * 16)
    month = time.time() - 31 * 86400
    os.utime(old, (month, month))
    os.utime(recent, (time.time() - 86400,) * 2)
    new = kernel_cache.make_folder(root)
    assert new.name == f"{kernel_cache.sources_digest()}-numba{kernel_cache.numba.__version__}"
    assert sorted(p.name for p in root.iterdir()) == sorted([recent.name, new.name])   # a month unused: removed
