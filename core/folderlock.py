"""One writer per output folder (no bpy, no torch): ``FOLDER/.auto3r.lock``.

A scan (CLI, API, panel, batch worker) holds its folder's lock for its whole life, and a batch
holds its batch folder's. The lock is an exclusive ``flock`` on the lock file, held by an open
descriptor: the kernel drops it when the holder exits in any way (SIGKILL included), so a lock
left by a dead process is simply taken over. The file says who holds it (pid, host, what,
since when) for the message another writer gets. A second holder in the same process (another
thread, another front end) is refused like any other: the lock belongs to one open descriptor.
On a system without ``flock`` (Windows) ``msvcrt.locking`` plays its part.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
import socket
import time

from .fileio import OutputError

LOCK_NAME = ".auto3r.lock"

try:
    import fcntl
except ImportError:         # Windows
    fcntl = None
    import msvcrt


class FolderBusy(OutputError):
    """Another scan or batch holds the folder."""


def _try_lock(fd: int) -> bool:
    try:
        if fcntl is not None:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        else:
            msvcrt.locking(fd, msvcrt.LK_NBLCK, 1)
        return True
    except OSError:
        return False


def read_holder(folder) -> dict:
    """What the lock file of ``folder`` says about its holder ({} when none or unreadable)."""
    try:
        info = json.loads((Path(folder) / LOCK_NAME).read_text(encoding="utf-8") or "{}")
        return info if isinstance(info, dict) else {}
    except (OSError, ValueError):
        return {}


def describe(info: dict) -> str:
    if not info:
        return "another process"
    since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(info.get("since", 0)))
    return f"{info.get('what', 'a scan')} (pid {info.get('pid')} on {info.get('host')}, since {since})"


class FolderLock:
    """The lock of ``folder``; ``what`` names the holder in messages (e.g. ``auto3r scan``)."""

    def __init__(self, folder, what: str = "an Auto3R scan"):
        self.folder = Path(folder).expanduser()
        self.path = self.folder / LOCK_NAME
        self.what = what
        self.fd: int | None = None
        self.took_over: dict | None = None    # the dead holder whose lock this one took over

    @property
    def held(self) -> bool:
        return self.fd is not None

    def acquire(self) -> "FolderLock":
        """Take the lock (creating the folder), or raise FolderBusy naming the holder."""
        if self.held:
            return self
        self.folder.mkdir(parents=True, exist_ok=True)
        for _ in range(20):     # the holder may unlink the file between our open and our lock
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            if not _try_lock(fd):
                os.close(fd)
                raise FolderBusy(f"{self.folder} is in use by {describe(read_holder(self.folder))}; wait for it "
                                 f"to finish or stop it, or choose another folder")
            try:
                same = os.path.samestat(os.fstat(fd), os.stat(self.path))
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        else:
            raise FolderBusy(f"{self.folder}: could not take its lock ({LOCK_NAME} keeps changing); "
                             f"is another scan starting there?")
        old = read_holder(self.folder)
        self.took_over = old or None
        info = {"pid": os.getpid(), "host": socket.gethostname(), "what": self.what, "since": time.time()}
        data = json.dumps(info).encode()
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, data)
        os.fsync(fd)
        self.fd = fd
        return self

    def check(self) -> None:
        """Raise OutputError unless this lock still holds the folder (its file was not removed
        or replaced): a scan never reports files it may not have written itself."""
        try:
            ok = self.held and os.path.samestat(os.fstat(self.fd), os.stat(self.path))
        except FileNotFoundError:
            ok = False
        if not ok:
            raise OutputError(f"{self.folder} was removed or taken over by another process while this scan "
                              f"wrote to it; its files may not be this scan's: scan again into a new folder")

    def release(self) -> None:
        if self.fd is None:
            return
        try:
            if os.path.samestat(os.fstat(self.fd), os.stat(self.path)):
                self.path.unlink()           # ours: leave no lock file behind
        except OSError:                      # gone already, or (Windows) open files stay
            pass
        finally:
            os.close(self.fd)                # drops the lock
            self.fd = None

    def __enter__(self) -> "FolderLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
