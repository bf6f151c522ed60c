"""The capture callback's contract (no bpy, no torch): pools, view names and the exceptions a
front end's ``capture(pool, index)`` may raise. Light, so the add-on can import it at load time."""
from __future__ import annotations

from enum import Enum

FG_MIN = 0.5  # a captured candidate must have some pixel at least this opaque


class Pool(str, Enum):
    CANDIDATE = "cand"
    TEST = "eval"
    VALIDATION = "val"  # held-out views for the scan's own estimate and stop rule (never trained on)
    PATH = "path"       # frames a robot captures along a move (path mode)


def view_name(pool: Pool, index: int) -> str:
    return f"{pool.value}_{index:03d}"


class CaptureCancelled(Exception):
    """Raised by a capture callback when the scan was cancelled while it waited."""


class CaptureFailed(RuntimeError):
    """Raised by a capture callback that cannot deliver the view; the scan stops, keeps its
    work, and reports the message."""


class ScanFailed(RuntimeError):
    """A scan stopped by a failed capture (front ends raise it after saving the partial work)."""
