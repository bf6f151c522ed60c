"""core/ never imports bpy: checked by importing every module in a clean interpreter, and in the sources."""
from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

CORE = Path(__file__).resolve().parents[1] / "core"
CORE_MODULES = sorted(".".join(p.relative_to(CORE).with_suffix("").parts).removesuffix(".__init__")
                      for p in CORE.rglob("*.py") if p != CORE / "__init__.py")


def test_importing_core_does_not_import_bpy():
    code = (
        "import importlib, json, sys\n"
        f"mods = {['auto3r.core'] + ['auto3r.core.' + m for m in CORE_MODULES]!r}\n"
        "errors = {}\n"
        "for m in mods:\n"
        "    try:\n"
        "        importlib.import_module(m)\n"
        "    except Exception as e:\n"
        "        errors[m] = f'{type(e).__name__}: {e}'\n"
        "print(json.dumps({'bpy': sorted(k for k in sys.modules if k == 'bpy' or k.startswith(('bpy.', '_bpy'))),\n"
        "                  'errors': errors}))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["errors"] == {}, result["errors"]
    assert result["bpy"] == [], f"importing core/ pulled in {result['bpy']}"


def test_core_sources_never_import_bpy():
    offenders = []
    for path in sorted(CORE.rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            elif isinstance(node, ast.Call) and getattr(node.func, "id", getattr(node.func, "attr", "")) \
                    in ("import_module", "__import__") and node.args and isinstance(node.args[0], ast.Constant):
                names = [str(node.args[0].value)]
            for name in names:
                if name.split(".")[0] in ("bpy", "bmesh", "mathutils", "bpy_extras", "gpu"):
                    offenders.append(f"{path.relative_to(CORE.parent)}:{node.lineno}: {name}")
    assert not offenders, "core/ must not import Blender modules:\n" + "\n".join(offenders)
