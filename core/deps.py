"""The run-time packages a scan needs, checked before any work with one readable line (no bpy,
no heavy imports: this module only looks the packages up)."""
from __future__ import annotations

import importlib.util
import sys

# import name -> pip name
SCAN_PACKAGES = {"torch": "torch", "numba": "numba", "scipy": "scipy", "skimage": "scikit-image",
                 "cv2": "opencv-python-headless", "PIL": "pillow"}


class MissingDependency(ValueError):
    """A package the scan needs is not installed in this Python."""


def _missing(names) -> list[str]:
    out = []
    for name in names:
        try:
            if name in sys.modules:
                if sys.modules[name] is None:  # blocked on purpose
                    out.append(name)
            elif importlib.util.find_spec(name) is None:
                out.append(name)
        except (ImportError, ValueError):
            out.append(name)
    return out


def require_scan_dependencies() -> None:
    """Raise MissingDependency naming every missing package and how to get it."""
    missing = _missing(SCAN_PACKAGES)
    if not missing:
        return
    pips = " ".join(SCAN_PACKAGES[m] for m in missing)
    torch_hint = (" (torch's CPU build: add --index-url https://download.pytorch.org/whl/cpu)"
                  if "torch" in missing else "")
    raise MissingDependency(
        f"this Python ({sys.executable}) lacks {', '.join(SCAN_PACKAGES[m] for m in missing)}, which "
        f"scans need: install the Auto3R extension zip built for this Blender (it bundles them; see "
        f"wheels/README.md), or run: {sys.executable} -m pip install {pips}{torch_hint}")
