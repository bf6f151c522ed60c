"""The extension zip builds with Blender's own builder and installs into a fresh Blender profile."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path
import tomllib

import pytest

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.blender

# Run in a fresh interpreter: the bpy module reads its user folders from these variables once, on import.
INSTALL_SCRIPT = r'''
import json, os, sys
import bpy, addon_utils

zip_path, ply_path, scan_dir = sys.argv[1], sys.argv[2], sys.argv[3]
out = {"user_extensions": bpy.utils.user_resource("EXTENSIONS")}
try:
    out["install"] = sorted(bpy.ops.extensions.package_install_files(
        filepath=zip_path, repo="user_default", enable_on_install=True))
    module = "bl_ext.user_default.auto3r"
    out["enabled"] = list(addon_utils.check(module))
    out["in_preferences"] = module in bpy.context.preferences.addons
    out["module_file"] = sys.modules[module].__file__
    out["operator"] = "import_gaussians" in dir(bpy.ops.auto3r)
    out["operator_module"] = bpy.types.AUTO3R_OT_import_gaussians.__module__
    out["panel"] = hasattr(bpy.types, "AUTO3R_PT_main")
    out["scene_settings"] = bpy.context.scene.auto3r.views
    out["import"] = sorted(bpy.ops.auto3r.import_gaussians(filepath=ply_path))
    out["imported_vertices"] = len(bpy.data.objects["tiny"].data.vertices)
    # the panel's scan, from the installed extension (torch etc. come from the environment)
    import importlib
    scene_mod = importlib.import_module(module + ".auto3r_addon.scene")
    jobs = sys.modules[module + ".auto3r_addon.jobs"]
    target = scene_mod.build_default_object()
    s = bpy.context.scene.auto3r
    s.quality, s.resolution, s.iterations, s.samples = "CUSTOM", 32, 30, 4
    s.views, s.candidates, s.eval_views, s.method, s.output_dir = 5, 6, 0, "RANDOM", scan_dir
    out["place"] = sorted(bpy.ops.auto3r.place_candidates())
    out["scan"] = sorted(bpy.ops.auto3r.start_scan())
    job = jobs.last_job(bpy.context.scene.name)
    out["scan_state"], out["scan_mode"], out["captured"] = job.state, job.mode, len(job.captured)
    out["jobs_module"] = jobs.__name__
    out["gaussians"] = len(bpy.data.objects[s.gaussians_object].data.vertices)
    addon_utils.disable(module)
    out["operator_after_disable"] = "import_gaussians" in dir(bpy.ops.auto3r)
except Exception as e:  # reported to the test, which fails with it
    import traceback
    out["error"] = traceback.format_exc()
print("RESULT " + json.dumps(out))
sys.stdout.flush()
os._exit(0)
'''


def build(out_dir: Path) -> Path:
    proc = subprocess.run([sys.executable, str(REPO / "wheels" / "build_extension.py"), "--out", str(out_dir),
                           "--wheels", "none"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    zip_path = Path(proc.stdout.strip().splitlines()[-1])
    assert zip_path.is_file() and zip_path.parent == out_dir.resolve()
    return zip_path


@pytest.fixture(scope="module")
def built_zip(tmp_path_factory) -> Path:
    return build(tmp_path_factory.mktemp("dist"))


def test_zip_contents(built_zip):
    assert built_zip.name == "auto3r-0.1.0.zip"
    names = set(zipfile.ZipFile(built_zip).namelist())
    for required in ("blender_manifest.toml", "__init__.py", "core/assets/formats.py", "core/fileio.py",
                     "auto3r_addon/settings.py", "auto3r_addon/gaussians_bpy.py",
                     "operators/io.py", "operators/scan.py", "panels/main.py", "auto3r_addon/jobs.py",
                     "auto3r_addon/candidates.py", "auto3r_addon/target.py"):
        assert required in names, required
    unwanted = [n for n in names if n.startswith(("tests/", "bench/", ".venv/", ".git", "wheels/", ".ci/",
                                                  "out/", "dist/", "docs/", "tools/"))
                or "__pycache__" in n or n.endswith((".pyc", ".egg-info")) or "/" not in n and n in
                ("Makefile", "pyproject.toml", "requirements.txt", "requirements-dev.txt")]
    assert not unwanted, unwanted
    manifest = tomllib.loads(zipfile.ZipFile(built_zip).read("blender_manifest.toml").decode())
    assert manifest["id"] == "auto3r" and manifest["version"] == "0.1.0"
    assert "wheels" not in manifest and "platforms" not in manifest  # --wheels none


def test_committed_manifest():
    m = tomllib.loads((REPO / "blender_manifest.toml").read_text())
    assert m["schema_version"] == "1.0.0" and m["type"] == "add-on" and m["id"] == "auto3r"
    assert m["blender_version_min"] == "4.2.0" and m["license"] == ["SPDX:GPL-3.0-or-later"]
    assert len(m["tagline"]) <= 64 and m["tagline"][-1].isalnum()
    assert "wheels" not in m and "platforms" not in m  # written by the build script only
    assert m["permissions"]["files"]


def test_install_into_fresh_blender_profile(built_zip, tmp_path):
    from auto3r.core.assets.formats import GaussianAsset, write_ply
    import numpy as np
    ply = write_ply(tmp_path / "tiny.ply", GaussianAsset(np.zeros((3, 3)), np.zeros((3, 3)),
                                                         np.tile([1.0, 0, 0, 0], (3, 1)), np.zeros(3),
                                                         np.zeros((3, 3))))
    profile = tmp_path / "profile"
    env = dict(os.environ, PYTHONNOUSERSITE="1")
    for kind in ("RESOURCES", "CONFIG", "SCRIPTS", "DATAFILES", "EXTENSIONS"):
        env[f"BLENDER_USER_{kind}"] = str(profile / kind.lower())
    script = tmp_path / "install.py"
    script.write_text(INSTALL_SCRIPT)
    proc = subprocess.run([sys.executable, str(script), str(built_zip), str(ply), str(tmp_path / "scan")],
                          env=env, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    lines = [l for l in proc.stdout.splitlines() if l.startswith("RESULT ")]
    assert lines, f"no result (rc {proc.returncode}):\n{proc.stdout}\n{proc.stderr}"
    out = json.loads(lines[-1][len("RESULT "):])
    assert "error" not in out, out["error"]
    extensions = profile / "extensions"
    assert Path(out["user_extensions"]) == extensions
    assert out["install"] == ["FINISHED"]
    assert out["enabled"] == [True, True] and out["in_preferences"]
    assert Path(out["module_file"]) == extensions / "user_default" / "auto3r" / "__init__.py"
    assert out["operator"] and out["panel"] and out["scene_settings"] == 20
    assert out["operator_module"] == "bl_ext.user_default.auto3r.operators.io"
    assert out["import"] == ["FINISHED"] and out["imported_vertices"] == 3
    assert out["place"] == ["FINISHED"] and out["scan"] == ["FINISHED"]
    assert (out["scan_state"], out["scan_mode"], out["captured"]) == ("DONE", "blocking", 5)
    assert out["jobs_module"] == "bl_ext.user_default.auto3r.auto3r_addon.jobs" and out["gaussians"] > 0
    assert (tmp_path / "scan" / "asset.ply").is_file() and (tmp_path / "scan" / "captures" / "transforms.json").is_file()
    assert out["operator_after_disable"] is False
