"""Atomic file writes and output-folder checks (no bpy).

Every file the product writes goes through here: written to a temporary file in the same
folder, flushed, then renamed over the target, so a crash never leaves a half-written file.
"""
from __future__ import annotations

import errno
import math
import os
from pathlib import Path
import shutil
import tempfile

import numpy as np


class OutputError(RuntimeError):
    """An output location cannot be used; the message says what to do."""


class NoSpace(OutputError):
    """The disk of an output folder is full (or over quota); ``needed`` bytes (None: unknown)."""

    def __init__(self, message: str, path: Path, needed: int | None, free: int):
        super().__init__(message)
        self.path, self.needed, self.free = path, needed, free


NO_SPACE = (errno.ENOSPC, errno.EDQUOT)


def _mb(n: int) -> str:
    return f"{n / 2**20:.1f} MB" if n >= 2**20 / 10 else f"{max(n, 0) / 1024:.0f} KB"


def no_space(path: str | os.PathLike, needed: int | None) -> NoSpace:
    """The one-line error for a write of ``needed`` bytes to ``path`` that ran out of space."""
    path = Path(path)
    try:
        free = shutil.disk_usage(path.parent).free
    except OSError:
        free = 0
    need = f"needs {_mb(needed)}" if needed else "needs more room"
    return NoSpace(f"no space left on the disk of {path.parent}: writing {path.name} {need}, {_mb(free)} free; "
                   f"free some space or choose another folder", path, needed, free)


def _umask_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    path = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as e:
        if e.errno in NO_SPACE:
            raise no_space(path, len(data)) from None
        raise
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, _umask_mode())  # mkstemp makes 0600; use the normal file mode
        os.replace(tmp, path)
    except BaseException as e:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        if isinstance(e, OSError) and e.errno in NO_SPACE:   # the old file at ``path`` is intact
            raise no_space(path, len(data)) from None
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


class atomic_path:
    """Context manager giving a temporary path to write to; renamed to ``path`` on success.

    >>> with atomic_path("out.png") as tmp: image.save(tmp)
    """

    def __init__(self, path: str | os.PathLike, suffix: str = ""):
        self.path = Path(path)
        self.suffix = suffix or self.path.suffix

    def __enter__(self) -> Path:
        try:
            fd, tmp = tempfile.mkstemp(prefix=f".{self.path.stem}.", suffix=".tmp" + self.suffix,
                                       dir=self.path.parent)
        except OSError as e:
            if e.errno in NO_SPACE:
                raise no_space(self.path, None) from None
            raise
        os.close(fd)
        self.tmp = Path(tmp)
        return self.tmp

    def __exit__(self, exc_type, exc, tb):
        try:
            if exc_type is None:
                os.chmod(self.tmp, _umask_mode())
                os.replace(self.tmp, self.path)
        finally:
            self.tmp.unlink(missing_ok=True)  # no-op after a successful rename
        if isinstance(exc, OSError) and exc.errno in NO_SPACE:   # the writer ran out of room
            raise no_space(self.path, None) from None
        return False


def ensure_writable_dir(path: str | os.PathLike) -> Path:
    """Create ``path`` if needed and check a file can be written there; raise OutputError if not."""
    path = Path(path).expanduser()
    if path.exists() and not path.is_dir():
        raise OutputError(f"output path {path} exists and is not a folder; choose another --out")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"cannot create output folder {path}: {e.strerror or e}; choose another --out") from None
    if not path.is_dir():
        raise OutputError(f"output path {path} exists and is not a folder; choose another --out")
    try:
        fd, tmp = tempfile.mkstemp(prefix=".write-test.", dir=path)
        os.close(fd)
        os.unlink(tmp)
    except OSError as e:
        raise OutputError(f"output folder {path} is not writable ({e.strerror or e}); choose another --out") from None
    return path


def to_jsonable(x):
    """``x`` with numpy values as plain Python and non-finite floats as None (valid JSON)."""
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if math.isfinite(v) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.ndarray):
        return to_jsonable(x.tolist())
    if hasattr(x, "value") and isinstance(getattr(x, "value"), str):  # str enums
        return x.value
    return x
