"""The extension zip builds with Blender's own builder and installs into a fresh Blender profile.

Each Python line has its own zip: py311 (Blender 4.2-5.0) and py313 (5.1+). The tests build the
line of the running interpreter and install it into this environment's bpy (.venv: 5.0.1; the
.venv-bpy-* venvs of tools/blender_venv.sh: 4.2.23 ... 5.3.1); the other line's zip must be refused.
The wheel-less zip takes its dependencies from the environment; AUTO3R_TEST_FULL_ZIP=1 also checks
the full zip (bundled wheels) in a Python that sees only bpy and what Blender ships.
"""
from __future__ import annotations

import importlib.metadata as metadata
import importlib.util
import json
import os
import shlex
import subprocess
import sys
import zipfile
from pathlib import Path
import tomllib

import pytest

REPO = Path(__file__).resolve().parents[1]
LINE = "%d.%d" % sys.version_info[:2]          # this interpreter's Python line: 3.11 or 3.13
OTHER_LINE = {"3.11": "3.13", "3.13": "3.11"}[LINE]
BLENDER_RANGE = {"3.11": ("4.2.0", "5.1.0"), "3.13": ("5.1.0", None)}  # [min, max) per line

pytestmark = pytest.mark.blender

# Run in a fresh interpreter: the bpy module reads its user folders from these variables once, on import.
# (PyPI's Linux torch for Python 3.13 is the CUDA build, whose triton segfaults beside Blender 5.3.1:
# the installed extension's own core/__init__.py hides it, as every front end does.)
INSTALL_SCRIPT = r'''
import json, os, sys
import bpy, addon_utils

zip_path, ply_path, scan_dir, other_zip = sys.argv[1:5]
def count(obj):  # a mesh, or a point cloud (Blender 5.3's native splats)
    return len(obj.data.points if hasattr(obj.data, "points") else obj.data.vertices)
out = {"user_extensions": bpy.utils.user_resource("EXTENSIONS"), "blender": list(bpy.app.version)}
# the other Python line's zip: Blender refuses it (an ERROR report on stdout, nothing installed)
bpy.ops.extensions.package_install_files(filepath=other_zip, repo="user_default", enable_on_install=True)
out["other_installed"] = os.path.isdir(os.path.join(out["user_extensions"], "user_default", "auto3r"))
print("OTHER_DONE", flush=True)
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
    out["imported_vertices"] = count(bpy.data.objects["tiny"])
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
    out["gaussians"] = count(bpy.data.objects[s.gaussians_object])
    addon_utils.disable(module)
    out["operator_after_disable"] = "import_gaussians" in dir(bpy.ops.auto3r)
except Exception as e:  # reported to the test, which fails with it
    import traceback
    out["error"] = traceback.format_exc()
print("RESULT " + json.dumps(out))
sys.stdout.flush()
os._exit(0)
'''


def build(out_dir: Path, *flags: str, timeout: float = 120) -> Path:
    proc = subprocess.run([sys.executable, str(REPO / "wheels" / "build_extension.py"), "--out", str(out_dir),
                           *flags], capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    zip_path = Path(proc.stdout.strip().splitlines()[-1])
    assert zip_path.is_file() and zip_path.parent == out_dir.resolve()
    return zip_path


@pytest.fixture(scope="module")
def built_zip(tmp_path_factory) -> Path:
    return build(tmp_path_factory.mktemp("dist"), "--wheels", "none")  # this interpreter's line


@pytest.fixture(scope="module")
def other_line_zip(tmp_path_factory) -> Path:
    return build(tmp_path_factory.mktemp("dist_other"), "--wheels", "none", "--python", OTHER_LINE)


def _manifest(zip_path: Path) -> dict:
    return tomllib.loads(zipfile.ZipFile(zip_path).read("blender_manifest.toml").decode())


def test_zip_contents(built_zip, other_line_zip):
    assert built_zip.name == f"auto3r-0.1.0-py{LINE.replace('.', '')}.zip"
    assert other_line_zip.name == f"auto3r-0.1.0-py{OTHER_LINE.replace('.', '')}.zip"
    for line, z in ((LINE, built_zip), (OTHER_LINE, other_line_zip)):
        m = _manifest(z)
        assert (m["blender_version_min"], m.get("blender_version_max")) == BLENDER_RANGE[line], line
    names = set(zipfile.ZipFile(built_zip).namelist())
    for required in ("blender_manifest.toml", "__init__.py", "core/assets/formats.py", "core/fileio.py",
                     "auto3r_addon/settings.py", "auto3r_addon/gaussians_bpy.py",
                     "operators/io.py", "operators/scan.py", "panels/main.py", "auto3r_addon/jobs.py",
                     "auto3r_addon/candidates.py", "auto3r_addon/target.py"):
        assert required in names, required
    unwanted = [n for n in names if n.startswith(("tests/", "bench/", ".venv/", ".git", "wheels/", ".ci/",
                                                  "out/", "dist/", "docs/", "tools/", "research/"))
                or "__pycache__" in n or n.endswith((".pyc", ".egg-info")) or "/" not in n and n in
                ("Makefile", "pyproject.toml", "requirements.txt", "requirements-dev.txt")]
    assert not unwanted, unwanted
    # the research pipeline stays out: the add-on only loads the weights and the calibration
    assert {"core/weights/auto3r_uq.pt", "core/weights/estimate_uq.pt", "core/weights/estimate_uq_calibration.json"} <= names
    assert not [n for n in names if "procedural" in n or "uqdata" in n or n.endswith(("/data.py", "/training.py"))]
    manifest = _manifest(built_zip)
    assert manifest["id"] == "auto3r" and manifest["version"] == "0.1.0"
    assert "wheels" not in manifest and "platforms" not in manifest  # --wheels none


def test_committed_manifest():
    m = tomllib.loads((REPO / "blender_manifest.toml").read_text())
    assert m["schema_version"] == "1.0.0" and m["type"] == "add-on" and m["id"] == "auto3r"
    assert m["blender_version_min"] == "4.2.0" and m["license"] == ["SPDX:GPL-3.0-or-later"]
    assert len(m["tagline"]) <= 64 and m["tagline"][-1].isalnum()
    assert "wheels" not in m and "platforms" not in m  # written by the build script only
    assert "blender_version_max" not in m                # per Python line, by the build script
    assert m["permissions"]["files"]


def test_install_into_fresh_blender_profile(built_zip, other_line_zip, tmp_path):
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
    proc = subprocess.run([sys.executable, str(script), str(built_zip), str(ply), str(tmp_path / "scan"),
                           str(other_line_zip)], env=env, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    lines = [l for l in proc.stdout.splitlines() if l.startswith("RESULT ")]
    assert lines, f"no result (rc {proc.returncode}):\n{proc.stdout}\n{proc.stderr}"
    out = json.loads(lines[-1][len("RESULT "):])
    assert "error" not in out, out["error"]
    extensions = profile / "extensions"
    assert Path(out["user_extensions"]) == extensions
    lo, hi = BLENDER_RANGE[LINE]
    assert tuple(map(int, lo.split("."))) <= tuple(out["blender"]) < tuple(map(int, (hi or "99").split(".")))
    refusal = "minimum supported version" if LINE == "3.11" else "must be less than the maximum version"
    refused = proc.stdout.split("OTHER_DONE")[0]
    assert "auto3r: This Blender version" in refused and refusal in refused and not out["other_installed"], refused
    assert out["install"] == ["FINISHED"]
    assert out["enabled"] == [True, True] and out["in_preferences"]
    assert Path(out["module_file"]) == extensions / "user_default" / "auto3r" / "__init__.py"
    assert out["operator"] and out["panel"] and out["scene_settings"] == 40
    assert out["operator_module"] == "bl_ext.user_default.auto3r.operators.io"
    assert out["import"] == ["FINISHED"] and out["imported_vertices"] == 3
    assert out["place"] == ["FINISHED"] and out["scan"] == ["FINISHED"]
    assert (out["scan_state"], out["scan_mode"], out["captured"]) == ("DONE", "blocking", 5)
    assert out["jobs_module"] == "bl_ext.user_default.auto3r.auto3r_addon.jobs" and out["gaussians"] > 0
    assert (tmp_path / "scan" / "asset.ply").is_file() and (tmp_path / "scan" / "captures" / "transforms.json").is_file()
    assert out["operator_after_disable"] is False


# --- the full zip (bundled wheels), opt-in: AUTO3R_TEST_FULL_ZIP=1 ------------------------------

def _bare_site(site: Path, names: list[str]) -> None:
    """Links to just these installed distributions' top-level files in ``site``."""
    for name in names:
        dist = metadata.distribution(name)
        for top in sorted({Path(f).parts[0] for f in dist.files or [] if not str(f).startswith("..")}):
            src, dst = Path(dist.locate_file(top)), site / top
            if src.exists() and not dst.exists():
                dst.symlink_to(src)


@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("AUTO3R_TEST_FULL_ZIP"),
                    reason="AUTO3R_TEST_FULL_ZIP=1 builds the full zip (~400 MB, pip download once) and scans")
def test_full_zip_in_bare_blender(tmp_path):
    """The zip users get: its bundled wheels alone (beside bpy and what Blender ships) run a scan.

    Extra build flags come from AUTO3R_TEST_BUILD_FLAGS (e.g. ``--torch-wheel FILE``). A
    ``--no-torch`` zip gets this environment's torch instead, as the user's own ``pip install``."""
    zip_path = build(tmp_path / "dist", "--wheels", "linux-x64",
                     *shlex.split(os.environ.get("AUTO3R_TEST_BUILD_FLAGS", "")), timeout=1800)
    spec = importlib.util.spec_from_file_location("build_extension", REPO / "wheels" / "build_extension.py")
    bx = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bx)
    py, env_markers = sys.version_info[:2], bx._marker_env("linux-x64", sys.version_info[:2])
    visible = ["bpy", *bx.blender_ships(py)]
    no_torch = zip_path.name.endswith("-notorch.zip")
    if no_torch:
        visible += [n for n in bx._closure([bx.Requirement("torch")], env_markers)
                    if n not in bx.NOT_NEEDED_AT_RUN_TIME and n != "triton"]
    site = tmp_path / "site"
    site.mkdir()
    _bare_site(site, [n for n in dict.fromkeys(visible) if n not in ("pip", "setuptools")])
    script = tmp_path / "full.py"
    script.write_text(f"import sys; sys.path.insert(0, {str(site)!r})\n" + FULL_SCRIPT)
    env = dict(os.environ, PYTHONNOUSERSITE="1")
    for kind in ("RESOURCES", "CONFIG", "SCRIPTS", "DATAFILES", "EXTENSIONS"):
        env[f"BLENDER_USER_{kind}"] = str(tmp_path / "profile" / kind.lower())
    proc = subprocess.run([sys.executable, "-S", str(script), str(zip_path), str(tmp_path / "scan")], env=env,
                          capture_output=True, text=True, timeout=1800, cwd=tmp_path)
    lines = [l for l in proc.stdout.splitlines() if l.startswith("RESULT ")]
    assert lines, f"no result (rc {proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    out = json.loads(lines[-1][len("RESULT "):])
    assert "error" not in out, out["error"]
    print(json.dumps(out))
    assert out["before"] == {"torch": no_torch, "numba": False, "skimage": False, "cv2": False}
    wheels_site = str(tmp_path / "profile" / "extensions" / ".local")
    for mod in ("numba", "skimage", "cv2", "scipy") + (() if no_torch else ("torch",)):
        assert out["from"][mod].startswith(wheels_site), (mod, out["from"][mod])
    assert out["install"] == ["FINISHED"] and out["scan"] == ["FINISHED"] and out["state"] == "DONE", out
    assert (tmp_path / "scan" / "asset.ply").is_file()


FULL_SCRIPT = r'''
import importlib, importlib.util, json, os, sys, time
import bpy, addon_utils
zip_path, scan_dir = sys.argv[1], sys.argv[2]
out = {"before": {m: importlib.util.find_spec(m) is not None for m in ("torch", "numba", "skimage", "cv2")}}
try:
    t = time.time()
    out["install"] = sorted(bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default",
                                                                     enable_on_install=True))
    out["install_s"] = round(time.time() - t, 1)
    module = "bl_ext.user_default.auto3r"
    jobs = importlib.import_module(module + ".auto3r_addon.jobs")
    importlib.import_module(module + ".auto3r_addon.scene").build_default_object()
    s = bpy.context.scene.auto3r
    s.quality, s.resolution, s.iterations, s.samples = "CUSTOM", 32, 30, 4
    s.views, s.candidates, s.eval_views, s.method, s.output_dir = 5, 6, 0, "RANDOM", scan_dir
    t = time.time()
    out["place"] = sorted(bpy.ops.auto3r.place_candidates())
    out["scan"] = sorted(bpy.ops.auto3r.start_scan())
    out["scan_s"] = round(time.time() - t, 1)
    job = jobs.last_job(bpy.context.scene.name)
    out["state"], out["message"] = job.state, job.message
    import cv2, numba, scipy, skimage, torch
    out["from"] = {m: sys.modules[m].__file__ for m in ("torch", "numba", "skimage", "cv2", "scipy")}
except Exception:
    import traceback
    out["error"] = traceback.format_exc()
print("RESULT " + json.dumps(out))
sys.stdout.flush()
os._exit(0)
'''
