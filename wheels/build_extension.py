#!/usr/bin/env python3
"""Build the Auto3R Blender extension zip for one Python line.

    python wheels/build_extension.py --out dist [--python 3.11|3.13|PYTHON] [--wheels none|linux-x64|all]
                                     [--split-platforms] [--torch-index URL | --torch-wheel FILE | --no-torch]

Blender 4.2-5.0 embed CPython 3.11, Blender 5.1+ CPython 3.13: wheels with compiled code (torch,
numba, ...) exist per Python version, so each line gets its own zip:
auto3r-0.1.0-py311-linux-x64.zip (blender_version_min 4.2.0, blender_version_max 5.1.0: Blender's
max is exclusive, so 5.1+ refuses it) and auto3r-0.1.0-py313-linux-x64.zip (min 5.1.0).

1. The line's dependency versions come from the installed metadata of an environment of that
   line (``--python``: a line, found as this interpreter or the newest ``.venv-bpy-*`` of it, or
   an interpreter path); when that is not this interpreter, the script re-runs itself under it.
2. Stages a copy of the extension files (the repository root minus virtual envs, build outputs
   and caches) and writes the line's ``blender_version_min``/``max`` into the staged manifest.
3. For a wheel mode, follows ``pyproject.toml``'s ``[project] dependencies`` through
   ``Requires-Dist``, drops what Blender already ships (the ``bpy`` wheel's own requirements and
   theirs: numpy, requests, ...) and build-only tools, and fetches the missing wheels with ``pip
   download --only-binary=:all: --no-deps --python-version X.Y --platform ...`` into ``wheels/``
   (a git-ignored cache reused across builds). Linux gets the CPU build of torch
   (``torch==X+cpu``, from pip's configured indexes and ``--torch-index``, default
   https://download.pytorch.org/whl/cpu) or ``--torch-wheel FILE``; torch's own dependencies are
   read from that wheel (the PyPI Linux wheel's CUDA libraries are not needed). ``--no-torch``
   leaves torch out (the user installs it; see wheels/README.md).
4. Writes ``wheels = [...]`` and ``platforms = [...]`` into the staged manifest only, builds and
   validates the zip with Blender's own extension builder (``blender_ext.py build``, shipped inside
   the ``bpy`` wheel and every Blender), and prints the zip path(s).
"""
from __future__ import annotations

import argparse
import email.parser
import glob
import importlib.metadata as metadata
import importlib.util
import json
import os
from pathlib import Path
import re
import shutil
import subprocess
import sys
import tempfile
import tomllib
import zipfile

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
TORCH_CPU_INDEX = "https://download.pytorch.org/whl/cpu"

# Python line -> the Blender versions that embed it (blender_version_max is exclusive).
LINES = {
    "3.11": {"python": (3, 11), "blender_min": "4.2.0", "blender_max": "5.1.0"},
    "3.13": {"python": (3, 13), "blender_min": "5.1.0", "blender_max": None},
}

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
                  ".pytest_cache", ".ci", "bench", "tests", "research", "tools", "docs"}


class BuildError(RuntimeError):
    pass


# --- the Python line and its environment ----------------------------------------------------

def _env_python_version(python: Path) -> str | None:
    """'3.13' for a venv interpreter (read from pyvenv.cfg, nothing is run)."""
    cfg = python.parent.parent / "pyvenv.cfg"
    if cfg.is_file():
        m = re.search(r"^version(?:_info)?\s*=\s*(\d+\.\d+)", cfg.read_text(), re.M)
        return m and m.group(1)
    return None


def line_python(spec: str | None) -> tuple[str, Path]:
    """(line, interpreter of an environment of that line) for ``--python``."""
    here = "%d.%d" % sys.version_info[:2]
    if spec is None or spec == here:
        if here not in LINES:
            raise BuildError(f"Python {here} is not a Blender Python line ({', '.join(LINES)}): pass --python")
        return here, Path(sys.executable)
    if spec in LINES:
        envs = [p for p in ROOT.glob(".venv*/bin/python") if _env_python_version(p) == spec]
        with_bpy = [p for p in envs if glob.glob(str(p.parent.parent / "lib" / "python*" / "site-packages" / "bpy"))]
        envs = sorted(with_bpy or envs, key=lambda p: [int(x) for x in re.findall(r"\d+", p.parent.parent.name)] or [0])
        if not envs:
            raise BuildError(f"the {spec} line's versions come from a Python {spec} environment: create one "
                             f"(tools/blender_venv.sh {'5.3.1' if spec == '3.13' else '5.0.1'}) or pass --python PATH")
        return spec, envs[-1].absolute()
    python = Path(spec).absolute()
    proc = subprocess.run([str(python), "-c", "import sys; print('%d.%d' % sys.version_info[:2])"],
                          capture_output=True, text=True)
    line = proc.stdout.strip()
    if proc.returncode != 0 or line not in LINES:
        raise BuildError(f"--python {spec}: not a Python of a Blender line ({', '.join(LINES)}): {line or proc.stderr.strip()}")
    return line, python


# --- dependencies ---------------------------------------------------------------------------

def _project_dependencies() -> list[Requirement]:
    with open(ROOT / "pyproject.toml", "rb") as f:
        return [Requirement(r) for r in tomllib.load(f)["project"]["dependencies"]]


def _marker_env(platform: str, py: tuple[int, int]) -> dict:
    """Environment markers of Blender's Python on ``platform`` (for ``; sys_platform == ...``)."""
    return {"python_version": "%d.%d" % py, "python_full_version": "%d.%d.9" % py,
            "implementation_name": "cpython", "platform_python_implementation": "CPython",
            "extra": "", **PLATFORMS[platform][1]}


def _closure(requirements: list[Requirement], env: dict,
             overrides: dict[str, tuple[str, list[str]]] | None = None) -> dict[str, str | None]:
    """canonical name -> installed version (None if not installed here), following Requires-Dist
    (``overrides``: name -> (version, Requires-Dist) of a wheel file that replaces the installed one)."""
    found: dict[str, str | None] = {}
    todo = [(r, "pyproject.toml") for r in requirements]
    while todo:
        req, by = todo.pop()
        if req.marker is not None and not req.marker.evaluate(env):
            continue
        name = canonicalize_name(req.name)
        if name in found:
            continue
        if overrides and name in overrides:
            version, requires = overrides[name]
        else:
            try:
                dist = metadata.distribution(req.name)
            except metadata.PackageNotFoundError:
                found[name] = None
                continue
            version, requires = dist.version, dist.requires or []
        if req.specifier and not req.specifier.contains(Version(version).public, prereleases=True):
            raise BuildError(f"{name} {version} is installed, but {by} requires {req}: fix the environment's pins")
        found[name] = version
        todo.extend((Requirement(r), name) for r in requires)
    return found


def blender_ships(py: tuple[int, int]) -> set[str]:
    """Packages Blender's own Python already provides: what the bpy wheel requires, and their deps."""
    try:
        bpy_dist = metadata.distribution("bpy")
    except metadata.PackageNotFoundError:
        return set(BLENDER_SHIPS_FALLBACK)
    reqs = [Requirement(r) for r in (bpy_dist.requires or [])]
    return set(_closure(reqs, _marker_env("linux-x64", py))) | BLENDER_SHIPS_FALLBACK


def _wheel_requires(path: Path) -> list[str]:
    """Requires-Dist of a wheel file."""
    with zipfile.ZipFile(path) as z:
        meta = next(n for n in z.namelist() if n.count("/") == 1 and n.endswith(".dist-info/METADATA"))
        return email.parser.HeaderParser().parsestr(z.read(meta).decode()).get_all("Requires-Dist") or []


def runtime_pins(platform: str, py: tuple[int, int], with_torch: bool,
                 torch_override: tuple[str, list[str]] | None = None) -> list[str]:
    """``name==version`` for every run-time dependency Blender does not ship, for ``platform``
    (torch, when ``with_torch``, as ``torch==X+cpu`` on Linux)."""
    skip = blender_ships(py) | NOT_NEEDED_AT_RUN_TIME
    roots = [r for r in _project_dependencies() if with_torch or canonicalize_name(r.name) != "torch"]
    overrides = {"torch": torch_override} if torch_override else None
    pins = []
    for name, version in sorted(_closure(roots, _marker_env(platform, py), overrides).items()):
        if name in skip:
            continue
        if version is None:
            raise BuildError(f"{name} is needed on {platform} but not installed in this environment, "
                             "so its version is unknown: install the line's requirements (make venv) first")
        v = Version(version)
        if name == "torch":
            # CPU build on Linux (the PyPI Linux wheel is the CUDA one); PyPI's Windows and macOS
            # torch wheels are CPU builds already.
            pins.append(f"torch=={v.public}+cpu" if platform == "linux-x64" else f"torch=={v.public}")
        else:
            pins.append(f"{name}=={v.public}")
    return pins


# --- the wheel cache ------------------------------------------------------------------------

def _supported_tags(platform: str, py: tuple[int, int]) -> set:
    plats = PLATFORMS[platform][0]
    interp = "cp%d%d" % py
    return set(wheel_tags.cpython_tags(py, abis=[interp], platforms=plats)) | set(
        wheel_tags.compatible_tags(py, interpreter=interp, platforms=plats))


def _cached_wheel(pin: str, platform: str, py: tuple[int, int]) -> Path | None:
    req = Requirement(pin)
    supported = _supported_tags(platform, py)
    for path in sorted(WHEEL_CACHE.glob("*.whl")):
        try:
            name, version, _build, file_tags = parse_wheel_filename(path.name)
        except ValueError:
            continue
        if name == canonicalize_name(req.name) and req.specifier.contains(version, prereleases=True) \
                and file_tags & supported:
            return path
    return None


def _pip_download(pins: list[str], platform: str, py: tuple[int, int], index: str | None) -> None:
    print(f"[py{py[0]}{py[1]} {platform}] pip download {len(pins)} wheel(s): {' '.join(pins)}", flush=True)
    cmd = [sys.executable, "-m", "pip", "download", "--only-binary=:all:", "--no-deps",
           "--python-version", "%d.%d" % py, "--implementation", "cp", "--abi", "cp%d%d" % py,
           "--dest", str(WHEEL_CACHE), "--progress-bar", "off"]
    for plat in PLATFORMS[platform][0]:
        cmd += ["--platform", plat]
    if index:
        cmd += ["--extra-index-url", index]
    proc = subprocess.run(cmd + pins, env=dict(os.environ, PYTHONNOUSERSITE="1"), capture_output=True, text=True)
    if proc.returncode != 0:
        tail = "\n".join(l for l in (proc.stdout + proc.stderr).strip().splitlines()
                         if not l.startswith("WARNING: Location"))
        tail = "\n".join(tail.splitlines()[-12:])
        hint = ("\nFor torch's Linux CPU wheel pass --torch-index URL (an index holding torch==X+cpu), "
                "--torch-wheel FILE, or --no-torch (wheels/README.md)") if any(p.startswith("torch==") for p in pins) else ""
        raise BuildError(f"pip download failed for {platform}:\n{tail}{hint}")


def torch_wheel(platform: str, py: tuple[int, int], torch_index: str | None, local: Path | None) -> Path:
    """The torch wheel bundled for ``platform``: ``local``, or ``torch==X+cpu`` (Linux) / ``torch==X``."""
    if local is not None and platform == "linux-x64":  # other platforms: PyPI's torch (CPU builds)
        name, version, _b, file_tags = parse_wheel_filename(local.name)
        if name != "torch" or not file_tags & _supported_tags(platform, py):
            raise BuildError(f"--torch-wheel {local.name} is not a torch wheel for CPython {py[0]}.{py[1]} {platform}")
        return local.resolve()
    try:
        version = Version(metadata.version("torch")).public
    except metadata.PackageNotFoundError:
        raise BuildError("torch is not installed in this environment, so its version is unknown") from None
    pin = f"torch=={version}+cpu" if platform == "linux-x64" else f"torch=={version}"
    if _cached_wheel(pin, platform, py) is None:
        _pip_download([pin], platform, py, torch_index if platform == "linux-x64" else None)
    path = _cached_wheel(pin, platform, py)
    if path is None:
        raise BuildError(f"pip reported success but no {platform} wheel for {pin} is in {WHEEL_CACHE}")
    return path


def fetch_wheels(platform: str, py: tuple[int, int], with_torch: bool, torch_index: str | None,
                 local_torch: Path | None) -> list[Path]:
    wheels, override = [], None
    if with_torch:
        wheels.append(torch_wheel(platform, py, torch_index, local_torch))
        if platform == "linux-x64":  # follow the CPU wheel's own requirements, not the CUDA build's
            override = (parse_wheel_filename(wheels[0].name)[1].public, _wheel_requires(wheels[0]))
    pins = [p for p in runtime_pins(platform, py, with_torch, override) if not p.startswith("torch==")]
    missing = [p for p in pins if _cached_wheel(p, platform, py) is None]
    if missing:
        _pip_download(missing, platform, py, None)
    for pin in pins:
        path = _cached_wheel(pin, platform, py)
        if path is None:
            raise BuildError(f"pip reported success but no {platform} wheel for {pin} is in {WHEEL_CACHE}")
        wheels.append(path)
    return wheels


# --- staging and building -------------------------------------------------------------------

def _ignore(src: str, names: list[str]) -> set[str]:
    skip = {n for n in names if n == "__pycache__" or n.endswith((".egg-info", ".pyc", ".zip"))}
    if Path(src).resolve() == ROOT:
        skip |= {n for n in names if n in STAGE_SKIP_TOP or n.startswith(".venv")}
    return skip


def _manifest_for(text: str, line: str, platforms: list[str], entries: list[str]) -> str:
    """The staged manifest: the line's Blender range, platforms and wheels (top-level keys)."""
    lines = text.splitlines(keepends=True)
    first_table = next((i for i, l in enumerate(lines) if l.lstrip().startswith("[")), len(lines))
    if any(l.startswith(("wheels", "platforms", "blender_version_max")) for l in lines[:first_table]):
        raise BuildError("blender_manifest.toml must not list wheels, platforms or blender_version_max: "
                         "this script writes them")
    spec = LINES[line]
    at = next((i for i, l in enumerate(lines[:first_table]) if l.startswith("blender_version_min")), None)
    if at is None:
        raise BuildError("blender_manifest.toml has no top-level blender_version_min")
    version = f'blender_version_min = "{spec["blender_min"]}"\n'
    if spec["blender_max"]:
        version += f'blender_version_max = "{spec["blender_max"]}"  # exclusive: Blender {spec["blender_max"]}+ refuses it\n'
    extra = ""
    if platforms:
        extra += "platforms = " + json.dumps(platforms) + "\n"
    if entries:
        extra += "wheels = [\n" + "".join(f"  {json.dumps(e)},\n" for e in entries) + "]\n"
    return "".join(lines[:at] + [version] + lines[at + 1:first_table] + ([extra + "\n"] if extra else [])
                   + lines[first_table:])


def stage(stage_dir: Path, line: str, wheels: list[Path], platforms: list[str]) -> Path:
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
    manifest.write_text(_manifest_for(manifest.read_text(encoding="utf-8"), line, platforms, entries),
                        encoding="utf-8")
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


def zip_name(stem: str, line: str, platform: str | None, no_torch: bool) -> str:
    """auto3r-0.1.0-py311-linux-x64.zip; -notorch where wheels but not torch are bundled."""
    name = f"{stem}-py{line.replace('.', '')}" + (f"-{platform}" if platform else "")
    return name + ("-notorch" if no_torch else "") + ".zip"


def build_zip(stage_dir: Path, out_dir: Path, blender_ext: Path, line: str, platforms: list[str],
              split_platforms: bool, with_torch: bool) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    raw = stage_dir.parent / "zips"
    raw.mkdir()
    tags_file = blender_ext.parents[2] / "modules" / "_bpy_internal" / "extensions" / "tags.py"
    cmd = [sys.executable, str(blender_ext), "build", "--source-dir", str(stage_dir), "--output-dir", str(raw)]
    if tags_file.is_file():
        cmd += ["--valid-tags", str(tags_file)]
    if split_platforms:
        cmd.append("--split-platforms")
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise BuildError("Blender's extension builder failed:\n" + (proc.stdout + proc.stderr).strip())
    manifest = tomllib.loads((stage_dir / "blender_manifest.toml").read_text())
    stem = f"{manifest['id']}-{manifest['version']}"
    zips = []
    for z in sorted(raw.glob("*.zip")):
        tail = z.stem[len(stem) + 1:]  # the builder names split zips id-version-linux_x64.zip
        platform = tail.replace("_", "-", 1) if tail else (platforms[0] if len(platforms) == 1 else None)
        target = out_dir / zip_name(stem, line, platform, bool(platforms) and not with_torch)
        shutil.move(z, target)
        zips.append(target)
    if not zips:
        raise BuildError("Blender's extension builder wrote no zip:\n" + proc.stdout.strip())
    return zips


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True, type=Path, help="folder for the built zip")
    parser.add_argument("--python", help="the Python line, 3.11 (Blender 4.2-5.0) or 3.13 (5.1+), or the "
                        "interpreter of an environment of that line (default: this interpreter)")
    parser.add_argument("--wheels", choices=list(WHEEL_MODES), default="linux-x64",
                        help="bundle run-time dependency wheels for these platforms (default linux-x64)")
    parser.add_argument("--split-platforms", action="store_true",
                        help="one zip per platform (with --wheels all)")
    torch = parser.add_mutually_exclusive_group()
    torch.add_argument("--torch-index", default=os.environ.get("AUTO3R_TORCH_INDEX", TORCH_CPU_INDEX),
                       help=f"extra index holding torch's Linux CPU wheels (default {TORCH_CPU_INDEX}; '' for none)")
    torch.add_argument("--torch-wheel", type=Path, help="bundle this local torch wheel file for linux-x64")
    torch.add_argument("--no-torch", action="store_true",
                       help="leave torch out: the user installs it into Blender's Python (wheels/README.md)")
    parser.add_argument("--blender-ext", type=Path, help="path to Blender's blender_ext.py")
    args = parser.parse_args(argv)
    try:
        if args.wheels == "none" and args.python in LINES:  # no versions needed: build here
            line, python = args.python, Path(sys.executable)
        else:
            line, python = line_python(args.python)
        if python.parent.parent != Path(sys.prefix):  # another environment: run there
            if args.torch_wheel:
                argv = argv + ["--torch-wheel", str(args.torch_wheel.resolve())]
            return subprocess.run([str(python), str(Path(__file__).resolve()), *argv, "--out",
                                   str(args.out.resolve()), "--python", str(python)]).returncode
        py = LINES[line]["python"]
        platforms = WHEEL_MODES[args.wheels]
        with_torch = not args.no_torch
        wheels: list[Path] = []
        for platform in platforms:
            wheels += fetch_wheels(platform, py, with_torch, args.torch_index or None, args.torch_wheel)
        if wheels:
            size = sum(w.stat().st_size for w in dict.fromkeys(wheels))
            print(f"bundling {len(dict.fromkeys(wheels))} wheels, {size / 2**20:.1f} MiB"
                  + ("" if with_torch else " (no torch)"), flush=True)
        blender_ext = args.blender_ext or find_blender_ext()
        with tempfile.TemporaryDirectory(prefix="auto3r-stage-") as tmp:
            staged = stage(Path(tmp) / "auto3r", line, wheels, platforms)
            zips = build_zip(staged, args.out.resolve(), blender_ext, line, platforms, args.split_platforms,
                             with_torch)
    except BuildError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    for z in zips:
        print(z)
    return 0


if __name__ == "__main__":
    sys.exit(main())
