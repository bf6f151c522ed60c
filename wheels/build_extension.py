#!/usr/bin/env python3
"""Build the Auto3R Blender extension zip.

    python wheels/build_extension.py --out dist [--wheels none|linux-x64|all] [--split-platforms]

1. Stages a copy of the extension files (the repository root minus virtual envs, build outputs
   and caches) in a temporary folder.
2. For a wheel mode, works out the run-time dependency closure of ``pyproject.toml``'s
   ``[project] dependencies`` from the installed metadata of *this* interpreter's environment
   (the versions pinned by requirements.txt), drops what Blender already ships (the ``bpy``
   wheel's own requirements and their dependencies: numpy, requests, ...) and build-only tools,
   and fetches the missing wheels with ``pip download --only-binary=:all: --no-deps
   --python-version 3.11 --platform ...`` into ``wheels/`` (a git-ignored cache reused across
   builds). Linux gets the CPU build of torch (``torch==X+cpu``); pass ``--torch-index
   https://download.pytorch.org/whl/cpu`` where no local index or find-links provides it.
3. Writes ``wheels = [...]`` and ``platforms = [...]`` into the staged manifest only.
4. Builds and validates the zip with Blender's own extension builder (``blender_ext.py build``,
   shipped inside the ``bpy`` wheel and every Blender), and prints the zip path(s).
"""
from __future__ import annotations

import argparse
import glob
import importlib.metadata as metadata
import importlib.util
import json
import os
from pathlib import Path
import shutil
import subprocess
import sys
import tempfile
import tomllib

try:
    from packaging import tags as wheel_tags
    from packaging.requirements import Requirement
    from packaging.utils import canonicalize_name, parse_wheel_filename
    from packaging.version import Version
except ImportError:  # pip always vendors it
    from pip._vendor.packaging import tags as wheel_tags
    from pip._vendor.packaging.requirements import Requirement
    from pip._vendor.packaging.utils import canonicalize_name, parse_wheel_filename
    from pip._vendor.packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]
WHEEL_CACHE = ROOT / "wheels"
PYTHON_VERSION = (3, 11)  # Blender 4.2 .. 5.x all embed CPython 3.11

# Blender platform -> (wheel platform tags pip may pick, environment for dependency markers).
_MANYLINUX = [f"manylinux_2_{m}_x86_64" for m in range(28, 4, -1)] + [
    "manylinux2014_x86_64", "manylinux2010_x86_64", "manylinux1_x86_64"]
_MACOS_ARM = [f"macosx_{v}_0_arm64" for v in range(15, 10, -1)] + ["macosx_11_0_universal2",
                                                                   "macosx_10_9_universal2"]
PLATFORMS = {
    "linux-x64": (_MANYLINUX, {"sys_platform": "linux", "platform_system": "Linux",
                               "platform_machine": "x86_64", "os_name": "posix"}),
    "windows-x64": (["win_amd64"], {"sys_platform": "win32", "platform_system": "Windows",
                                    "platform_machine": "AMD64", "os_name": "nt"}),
    "macos-arm64": (_MACOS_ARM, {"sys_platform": "darwin", "platform_system": "Darwin",
                                 "platform_machine": "arm64", "os_name": "posix"}),
}
WHEEL_MODES = {"none": [], "linux-x64": ["linux-x64"], "all": list(PLATFORMS)}

# Shipped with Blender's Python if the bpy wheel is not installed to tell us (see bpy's METADATA).
BLENDER_SHIPS_FALLBACK = {"numpy", "cython", "requests", "certifi", "charset-normalizer", "idna",
                          "urllib3", "zstandard"}
# Declared by some dependencies but only needed to build or install packages, not at run time
# (torch needs setuptools only for torch.utils.cpp_extension's JIT compiles).
NOT_NEEDED_AT_RUN_TIME = {"setuptools", "pip", "wheel", "bpy"}

# Staged copy skips these top-level entries (the manifest's [build] excludes do the rest).
STAGE_SKIP_TOP = {".venv", "venv", ".git", "out", "dist", "build", "runs", "data", "wheels",
                  ".pytest_cache", ".ci", "bench", "tests"}


class BuildError(RuntimeError):
    pass


# --- dependencies ---------------------------------------------------------------------------

def _project_dependencies() -> list[Requirement]:
    with open(ROOT / "pyproject.toml", "rb") as f:
        return [Requirement(r) for r in tomllib.load(f)["project"]["dependencies"]]


def _marker_env(platform: str) -> dict:
    """Environment markers of Blender's Python on ``platform`` (for ``; sys_platform == ...``)."""
    major, minor = PYTHON_VERSION
    return {"python_version": f"{major}.{minor}", "python_full_version": f"{major}.{minor}.9",
            "implementation_name": "cpython", "platform_python_implementation": "CPython",
            "extra": "", **PLATFORMS[platform][1]}


def _closure(requirements: list[Requirement], env: dict) -> dict[str, str | None]:
    """canonical name -> installed version (None if not installed here), following Requires-Dist."""
    found: dict[str, str | None] = {}
    todo = list(requirements)
    while todo:
        req = todo.pop()
        if req.marker is not None and not req.marker.evaluate(env):
            continue
        name = canonicalize_name(req.name)
        if name in found:
            continue
        try:
            dist = metadata.distribution(req.name)
        except metadata.PackageNotFoundError:
            found[name] = None
            continue
        found[name] = dist.version
        todo.extend(Requirement(r) for r in (dist.requires or []))
    return found


def blender_ships() -> set[str]:
    """Packages Blender's own Python already provides: what the bpy wheel requires, and their deps."""
    try:
        bpy_dist = metadata.distribution("bpy")
    except metadata.PackageNotFoundError:
        return set(BLENDER_SHIPS_FALLBACK)
    reqs = [Requirement(r) for r in (bpy_dist.requires or [])]
    return set(_closure(reqs, _marker_env("linux-x64"))) | BLENDER_SHIPS_FALLBACK


def runtime_pins(platform: str) -> list[str]:
    """``name==version`` for every run-time dependency Blender does not ship, for ``platform``."""
    skip = blender_ships() | NOT_NEEDED_AT_RUN_TIME
    pins = []
    for name, version in sorted(_closure(_project_dependencies(), _marker_env(platform)).items()):
        if name in skip:
            continue
        if version is None:
            raise BuildError(f"{name} is needed on {platform} but not installed in this environment, "
                             "so its version is unknown: install requirements.txt (make venv) first")
        v = Version(version)
        if name == "torch":
            # CPU build on Linux (the PyPI Linux wheel is the CUDA one); PyPI's Windows and macOS
            # torch wheels are CPU builds already.
            pins.append(f"torch=={v.public}+cpu" if platform == "linux-x64" else f"torch=={v.public}")
        else:
            pins.append(f"{name}=={v.public}")
    return pins


# --- the wheel cache ------------------------------------------------------------------------

def _supported_tags(platform: str) -> set:
    plats = PLATFORMS[platform][0]
    interp = f"cp{PYTHON_VERSION[0]}{PYTHON_VERSION[1]}"
    return set(wheel_tags.cpython_tags(PYTHON_VERSION, abis=[interp], platforms=plats)) | set(
        wheel_tags.compatible_tags(PYTHON_VERSION, interpreter=interp, platforms=plats))


def _cached_wheel(pin: str, platform: str) -> Path | None:
    req = Requirement(pin)
    supported = _supported_tags(platform)
    for path in sorted(WHEEL_CACHE.glob("*.whl")):
        try:
            name, version, _build, file_tags = parse_wheel_filename(path.name)
        except ValueError:
            continue
        if name == canonicalize_name(req.name) and req.specifier.contains(version, prereleases=True) \
                and file_tags & supported:
            return path
    return None


def fetch_wheels(platform: str, torch_index: str | None) -> list[Path]:
    pins = runtime_pins(platform)
    missing = [p for p in pins if _cached_wheel(p, platform) is None]
    if missing:
        print(f"[{platform}] pip download {len(missing)} wheel(s): {' '.join(missing)}", flush=True)
        cmd = [sys.executable, "-m", "pip", "download", "--only-binary=:all:", "--no-deps",
               "--python-version", "%d.%d" % PYTHON_VERSION, "--implementation", "cp",
               "--abi", "cp%d%d" % PYTHON_VERSION, "--dest", str(WHEEL_CACHE), "--progress-bar", "off"]
        for plat in PLATFORMS[platform][0]:
            cmd += ["--platform", plat]
        if torch_index:
            cmd += ["--extra-index-url", torch_index]
        env = dict(os.environ, PYTHONNOUSERSITE="1")
        proc = subprocess.run(cmd + missing, env=env, capture_output=True, text=True)
        if proc.returncode != 0:
            tail = "\n".join((proc.stdout + proc.stderr).strip().splitlines()[-15:])
            hint = ("" if torch_index else "\nFor torch's CPU wheel on Linux pass --torch-index "
                    "https://download.pytorch.org/whl/cpu")
            raise BuildError(f"pip download failed for {platform}:\n{tail}{hint}")
    wheels = []
    for pin in pins:
        path = _cached_wheel(pin, platform)
        if path is None:
            raise BuildError(f"pip reported success but no {platform} wheel for {pin} is in {WHEEL_CACHE}")
        wheels.append(path)
    return wheels


# --- staging and building -------------------------------------------------------------------

def _ignore(src: str, names: list[str]) -> set[str]:
    skip = {n for n in names if n == "__pycache__" or n.endswith((".egg-info", ".pyc", ".zip"))}
    if Path(src).resolve() == ROOT:
        skip |= {n for n in names if n in STAGE_SKIP_TOP}
    return skip


def stage(stage_dir: Path, wheels: list[Path], platforms: list[str]) -> Path:
    shutil.copytree(ROOT, stage_dir, ignore=_ignore, symlinks=False)
    entries = []
    if wheels:
        (stage_dir / "wheels").mkdir()
        for w in dict.fromkeys(wheels):  # unique, in order
            target = stage_dir / "wheels" / w.name
            try:
                os.link(w, target)  # torch is ~200 MB: link instead of copying where possible
            except OSError:
                shutil.copy2(w, target)
            entries.append(f"./wheels/{w.name}")
    manifest = stage_dir / "blender_manifest.toml"
    text = manifest.read_text(encoding="utf-8")
    if any(line.startswith(("wheels", "platforms")) for line in text.splitlines()):
        raise BuildError("blender_manifest.toml must not list wheels or platforms: this script writes them")
    extra = ""
    if platforms:
        extra += "platforms = " + json.dumps(platforms) + "\n"
    if entries:
        extra += "wheels = [\n" + "".join(f"  {json.dumps(e)},\n" for e in entries) + "]\n"
    if extra:
        # top-level keys must come before the first [table]
        lines = text.splitlines(keepends=True)
        first_table = next((i for i, l in enumerate(lines) if l.lstrip().startswith("[")), len(lines))
        lines.insert(first_table, extra + "\n")
        manifest.write_text("".join(lines), encoding="utf-8")
    return stage_dir


def find_blender_ext() -> Path:
    """Blender's extension builder inside the installed bpy wheel."""
    spec = importlib.util.find_spec("bpy")
    if spec is not None and spec.origin:
        hits = glob.glob(str(Path(spec.origin).parent / "*" / "scripts" / "addons_core" / "bl_pkg" /
                             "cli" / "blender_ext.py"))
        if hits:
            return Path(sorted(hits)[-1])
    raise BuildError("cannot find Blender's blender_ext.py: install the bpy wheel (make venv) or pass "
                     "--blender-ext PATH (BLENDER/<version>/scripts/addons_core/bl_pkg/cli/blender_ext.py)")


def build_zip(stage_dir: Path, out_dir: Path, blender_ext: Path, split_platforms: bool) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    tags_file = blender_ext.parents[2] / "modules" / "_bpy_internal" / "extensions" / "tags.py"
    before = {p: p.stat().st_mtime_ns for p in out_dir.glob("*.zip")}
    cmd = [sys.executable, str(blender_ext), "build", "--source-dir", str(stage_dir),
           "--output-dir", str(out_dir)]
    if tags_file.is_file():
        cmd += ["--valid-tags", str(tags_file)]
    if split_platforms:
        cmd.append("--split-platforms")
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise BuildError("Blender's extension builder failed:\n" + (proc.stdout + proc.stderr).strip())
    zips = [p for p in sorted(out_dir.glob("*.zip")) if before.get(p) != p.stat().st_mtime_ns]
    if not zips:
        raise BuildError("Blender's extension builder wrote no zip:\n" + proc.stdout.strip())
    return zips


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True, type=Path, help="folder for the built zip")
    parser.add_argument("--wheels", choices=list(WHEEL_MODES), default="linux-x64",
                        help="bundle run-time dependency wheels for these platforms (default linux-x64)")
    parser.add_argument("--split-platforms", action="store_true",
                        help="one zip per platform (with --wheels all)")
    parser.add_argument("--torch-index", default=os.environ.get("AUTO3R_TORCH_INDEX"),
                        help="extra index holding torch's CPU wheels, e.g. https://download.pytorch.org/whl/cpu")
    parser.add_argument("--blender-ext", type=Path, help="path to Blender's blender_ext.py")
    args = parser.parse_args(argv)
    try:
        platforms = WHEEL_MODES[args.wheels]
        wheels: list[Path] = []
        for platform in platforms:
            wheels += fetch_wheels(platform, args.torch_index)
        if wheels:
            size = sum(w.stat().st_size for w in dict.fromkeys(wheels))
            print(f"bundling {len(dict.fromkeys(wheels))} wheels, {size / 2**20:.1f} MiB", flush=True)
        blender_ext = args.blender_ext or find_blender_ext()
        with tempfile.TemporaryDirectory(prefix="auto3r-stage-") as tmp:
            staged = stage(Path(tmp) / "auto3r", wheels, platforms)
            zips = build_zip(staged, args.out.resolve(), blender_ext, args.split_platforms)
    except BuildError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    for z in zips:
        print(z)
    return 0


if __name__ == "__main__":
    sys.exit(main())
