"""The scan: settings, cameras, the loop and its outputs (no bpy).

    config = ScanConfig(views=20)                 # every setting, validated by run_scan
    setup = ScanSetup.around(config, geometry, make_camera)
    result = run_scan(config, setup, capture)     # capture(pool, index) -> View
    write_outputs(result, out)

Names load on first use (PEP 562), so importing the settings does not import torch.
"""
import importlib

_EXPORTS = {
    "config": ("ConfigError", "Layout", "QUALITY_PRESETS", "Quality", "ScanConfig", "ScanMode"),
    "frame": ("Frame",),
    "protocol": ("CaptureCancelled", "CaptureFailed", "Pool", "ScanFailed", "view_name"),
    "loop": ("ScanResult", "make_policy", "run_scan"),
    "outputs": ("write_outputs",),
    "setup": ("ObjectGeometry", "ScanSetup", "SetupError"),
}
_WHERE = {name: mod for mod, names in _EXPORTS.items() for name in names}
__all__ = sorted(_WHERE)


def __getattr__(name):
    if name not in _WHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
