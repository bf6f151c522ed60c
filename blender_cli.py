"""The ``auto3r`` command line inside Blender, or from any Python that has the bpy module:

    blender --background --python PATH/TO/auto3r/blender_cli.py -- batch INPUT... --out DIR
    python PATH/TO/auto3r/blender_cli.py scan --out DIR

The same subcommands and flags as the ``auto3r`` console script. This file loads the package it
sits in (the extension's folder, under whatever name Blender gave it) as ``auto3r``.
"""
import importlib.util
from pathlib import Path
import sys


def _package():
    root = Path(__file__).resolve().parent
    name = "auto3r"
    mod = sys.modules.get(name)
    if mod is not None and Path(getattr(mod, "__file__", "") or "").resolve().parent == root:
        return name
    if mod is not None:     # another auto3r is importable (an installed copy): load this one beside it
        name = "auto3r_" + format(abs(hash(str(root))), "x")
    spec = importlib.util.spec_from_file_location(name, root / "__init__.py", submodule_search_locations=[str(root)])
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return name


def _extend_path() -> None:
    """A batch started in Blender runs each object in a --factory-startup Blender: give it the
    module folders of the Blender that started it (the extension's bundled wheels)."""
    import os
    for p in os.environ.get("AUTO3R_SYS_PATH", "").split(os.pathsep):
        if p and p not in sys.path:
            sys.path.append(p)


def _argv() -> list:
    argv = sys.argv
    return argv[argv.index("--") + 1:] if "--" in argv else argv[1:]


if __name__ == "__main__":
    _extend_path()
    cli = importlib.import_module(_package() + ".auto3r_addon.cli")
    cli.main(_argv())
