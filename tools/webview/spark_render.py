#!/usr/bin/env python3
"""Render an exported Gaussian asset in Spark (three.js, npm ``@sparkjsdev/spark``) inside
headless Chromium, as a person's web viewer would, from core Cameras (no bpy).

    import sys; sys.path.insert(0, "tools/webview"); from spark_render import render_in_spark
    img = render_in_spark("asset.ply", camera, 256)     # (256, 256, 3) float32 in [0, 1], over white
    imgs = render_many("asset.spz", cameras, 256)        # one page load for many cameras

    .venv/bin/python tools/webview/spark_render.py ASSET --camera CAMERA.json [--size 256] --out x.png

How it runs: ``npm ci --prefix tools/webview`` (the pinned versions, once; node_modules is
git-ignored), a local HTTP server in a thread serves page.html, page.js, node_modules and the
asset (nothing from the internet), Chromium runs headless with software WebGL (ANGLE on
SwiftShader), the page loads the file into a SplatMesh, waits per camera until Spark's sort for
that view is done, draws the frame and POSTs the WebGL drawing buffer's RGBA8 pixels back (the
pixels the page shows; more exact than a compositor screenshot, and no timing guesswork).

Axes (read in Spark's source, github.com/sparkjsdev/spark rust/spark-lib, and confirmed for
the pinned 2.4.0 by these renders matching core's to 38-51 dB): the SplatMesh sits at the
identity, so the three.js scene frame is the file's frame, and Spark takes the coordinates of
every format as stored:
- ``.ply``: raw, no axis change (nor in its .compressed.ply, .splat, .ksplat, .sog decoders).
  Spark's own examples turn the mesh ``quaternion.set(1, 0, 0, 0)`` (180 deg about x) to show
  y-down 3DGS files upright.
- ``.spz``: raw too. Spark's SPZ decoder (spz.rs, versions 1-3) writes the stored centres,
  rotations and SH into its splats unchanged; unlike Niantic's own library it does not convert
  the spec's RUB to another frame.
So a file in the 3DGS convention (file = A @ blender, A = AXES["3dgs"]: Blender's up +z -> file
-y) shows upside down in Spark's default scene (three.js is +y up), and an ``.spz`` in RUB
(Blender's +z -> file +y) shows upright.

Camera: with ``A`` the file's axes (:func:`axes_of`: a PLY's ``comment axes=`` header line, else
core.assets.formats.FILE_AXES), the OpenCV camera-to-world ``[R | t]`` in Blender world (x right,
y down, z forward) becomes three.js's camera (looks down its -z, +y up) ``R_gl = R @ diag(1, -1,
-1)``, placed in the file frame: ``quaternion(A @ R_gl)``, ``position = A @ t``; ``fov`` is the
vertical field of view ``2 atan(h / 2 fy)`` in degrees, ``aspect = w / h`` (square pixels and a
centred principal point are checked). A must be a rotation (both conventions are).

Settings: Spark's defaults differ from the 3DGS rasterizer the asset was trained with (core.render):
``blurAmount=0.3`` is an anti-aliasing blur *with* opacity compensation (Mip-Splatting's), where
INRIA 3DGS adds 0.3 px^2 without it (Spark's ``preBlurAmount``); ``maxStdDev = sqrt(8)`` and
``minAlpha = 0.5/255`` cut the kernel where core cuts at 3 sigma and 1/255; Spark sorts radially
where core sorts by view depth. :data:`MATCH_3DGS` sets those to core's; ``spark=None`` keeps
Spark's own defaults (what a published page gets; the blur alone costs about 8 dB, bench/viewers.py).
"""
from __future__ import annotations

import argparse
import http.server
import json
import math
import os
from pathlib import Path
import queue
import shutil
import signal
import subprocess
import tempfile
import threading
import time
import urllib.parse

import numpy as np

HERE = Path(__file__).resolve().parent
MODULES = HERE / "node_modules"

# SparkRenderer options that make Spark draw the kernel of INRIA 3DGS / core.render
MATCH_3DGS = {"preBlurAmount": 0.3, "blurAmount": 0.0, "maxStdDev": 3.0, "minAlpha": 1.0 / 255.0,
              "sortRadial": False}

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
CHROMIUM_FLAGS = ("--headless=new", "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                  "--ignore-gpu-blocklist", "--no-first-run", "--no-default-browser-check", "--disable-extensions",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--disable-background-timer-throttling", "--disable-renderer-backgrounding",
                  "--disable-backgrounding-occluded-windows", "--mute-audio", "--hide-scrollbars",
                  "--force-device-scale-factor=1", "--force-color-profile=srgb")


class SparkUnavailable(RuntimeError):
    """Chromium, node/npm or the node modules are missing; the message says which and what to do."""


def find_chromium() -> str | None:
    env = os.environ.get("AUTO3R_CHROMIUM")
    if env:
        return env
    for name in CHROMIUM_NAMES:
        path = shutil.which(name)
        if path:
            return path
    return None


def _pinned() -> dict:
    return json.loads((HERE / "package.json").read_text())["dependencies"]


def modules_ready() -> bool:
    """node_modules holds exactly the pinned versions."""
    try:
        for name, version in _pinned().items():
            if json.loads((MODULES / name / "package.json").read_text())["version"] != version:
                return False
        return True
    except (OSError, ValueError, KeyError):
        return False


def ensure_modules() -> Path:
    """Install the pinned node modules (``npm ci``) if they are missing; their folder."""
    if modules_ready():
        return MODULES
    npm = shutil.which("npm")
    if npm is None:
        raise SparkUnavailable("npm is not installed (apt-get install npm, or Node.js from nodejs.org); "
                               "it installs Spark and three.js into tools/webview/node_modules")
    r = subprocess.run([npm, "ci", "--prefix", str(HERE), "--no-audit", "--no-fund"], capture_output=True, text=True)
    if r.returncode != 0 or not modules_ready():
        raise SparkUnavailable(f"'npm ci --prefix {HERE}' failed (status {r.returncode}): "
                               f"{(r.stderr or r.stdout).strip()[-400:]}")
    return MODULES


def axes_of(path) -> str:
    """The axes ``path`` is written in: a PLY's ``comment axes=NAME`` header line where it has one,
    else the format's convention as Auto3R writes it (core.assets.formats.FILE_AXES)."""
    from auto3r.core.assets.formats import file_axes
    from auto3r.core.assets.transform import ply_header_axes
    path = Path(path)
    if path.name.lower().endswith(".ply"):
        with open(path, "rb") as f:
            head = f.read(4096)
        end = head.find(b"end_header")
        named = ply_header_axes(head[:end if end >= 0 else len(head)].decode("ascii", "replace"))
        if named:
            return named
    return file_axes(path)


def _axes_matrix(axes) -> np.ndarray:
    if isinstance(axes, str):
        from auto3r.core.assets.transform import AXES
        return np.asarray(AXES[axes], np.float64)
    return np.asarray(axes, np.float64).reshape(3, 3)


def _quat_xyzw(R: np.ndarray) -> list[float]:
    from auto3r.core.assets.transform import quat_of
    w, x, y, z = quat_of(R)
    return [float(x), float(y), float(z), float(w)]


def three_camera(camera, axes="3dgs") -> dict:
    """The three.js PerspectiveCamera, in the file frame ``file = A @ world``, of a core Camera
    (OpenCV c2w in Blender world): position, quaternion (x, y, z, w), vertical fov (degrees),
    width, height, near, far."""
    A = _axes_matrix(axes)
    if abs(np.linalg.det(A) - 1) > 1e-9 or not np.allclose(A @ A.T, np.eye(3), atol=1e-9):
        raise ValueError("the file axes must be a rotation (a mirrored frame cannot hold the same splats)")
    if not math.isclose(camera.fx, camera.fy, rel_tol=1e-6):
        raise ValueError(f"three.js cameras have square pixels: fx {camera.fx} != fy {camera.fy}")
    if not (math.isclose(camera.cx, camera.width / 2, abs_tol=1e-6 * camera.width)
            and math.isclose(camera.cy, camera.height / 2, abs_tol=1e-6 * camera.height)):
        raise ValueError(f"the principal point ({camera.cx}, {camera.cy}) is not the image centre "
                         f"({camera.width / 2}, {camera.height / 2})")
    R_gl = camera.c2w[:3, :3] @ np.diag([1.0, -1.0, -1.0])   # OpenCV -> OpenGL/three.js camera axes
    return {"pos": [float(v) for v in A @ camera.c2w[:3, 3]], "quat": _quat_xyzw(A @ R_gl),
            "fovy": math.degrees(camera.fov_y), "w": int(camera.width), "h": int(camera.height),
            "near": float(camera.near), "far": float(camera.far)}


class _Handler(http.server.SimpleHTTPRequestHandler):
    extensions_map = {**http.server.SimpleHTTPRequestHandler.extensions_map, ".js": "text/javascript",
                      ".mjs": "text/javascript", ".wasm": "application/wasm", "": "application/octet-stream"}

    def __init__(self, *a, **kw):
        super().__init__(*a, directory=str(HERE), **kw)

    def log_message(self, *args):   # quiet
        pass

    def translate_path(self, path):
        path = urllib.parse.urlsplit(path).path
        if path.startswith("/asset/"):
            return str(self.server.assets.get(urllib.parse.unquote(path[len("/asset/"):]), HERE / "missing"))
        return super().translate_path(path)

    def do_POST(self):
        n = int(self.headers.get("Content-Length") or 0)
        body = self.rfile.read(n) if n else b""
        info = json.loads(self.headers.get("X-Auto3r-Info") or "{}")
        self.send_response(204)
        self.end_headers()
        parts = urllib.parse.urlsplit(self.path)
        self.server.results.put((parts.path, parts.query, body, info))


class _Server(http.server.ThreadingHTTPServer):
    daemon_threads = True

    def __init__(self):
        super().__init__(("127.0.0.1", 0), _Handler)
        self.assets: dict[str, Path] = {}
        self.results: queue.Queue = queue.Queue()


def _console(profile) -> str:
    """The page's console lines and Chromium's errors (not its D-Bus noise), for a failure message."""
    try:
        lines = (Path(profile) / "chromium.log").read_text(errors="replace").splitlines()
    except OSError:
        return "(no Chromium log)"
    keep = [ln for ln in lines if "CONSOLE" in ln or (":ERROR:" in ln and "dbus" not in ln)]
    return "\n".join(keep[-12:]) or "(nothing in the page's console)"


def _page_url(port: int, asset_name: str, cams: list[dict], background, spark: dict | None,
              mesh: dict | None) -> str:
    q = {"asset": f"/asset/{asset_name}", "cams": json.dumps(cams)}   # json floats round-trip exactly
    q["bg"] = "0,0,0,0" if background is None else ",".join(repr(float(v)) for v in (*background[:3], 1.0))
    if spark:
        q["spark"] = json.dumps(spark)
    if mesh:
        q["mesh"] = json.dumps(mesh)
    return f"http://127.0.0.1:{port}/page.html?" + urllib.parse.urlencode(q)


def _sized(camera, size):
    if size is None:
        return camera
    return camera.scaled_long_side(size) if isinstance(size, int) else camera.scaled(*size)


def render_in_spark(asset_path, camera, size=None, **kw) -> np.ndarray:
    """Spark's frame of ``asset_path`` from ``camera`` (a core Camera, in Blender world); see
    :func:`render_many` for the options."""
    return render_many(asset_path, [camera], size, **kw)[0]


def render_many(asset_path, cameras, size=None, *, axes=None, background=(1.0, 1.0, 1.0),
                spark: dict | None = MATCH_3DGS, mesh: dict | None = None, timeout: float = 120.0,
                info: list | None = None) -> list[np.ndarray]:
    """Spark's frames of ``asset_path`` from each of ``cameras`` (core Cameras, Blender world), one
    page load (one Chromium, one file decode) for all.

    size: int (long side) or (width, height); None keeps each camera's. axes: the file's convention
    (a name of core.assets.transform.AXES or a 3x3 matrix, file = A @ world); None: what the file
    is written in (:func:`axes_of`). background: RGB the page clears to (an opaque frame): each
    result is (H, W, 3) float32 in [0, 1]; None clears to transparent and returns (H, W, 4) RGBA,
    RGB premultiplied by alpha (as Spark blends). spark / mesh: SparkRenderer / SplatMesh options
    (default :data:`MATCH_3DGS`; None: Spark's own defaults). info: a list that receives the
    page's report per camera (splat count, frames, timings). Raises SparkUnavailable when Chromium
    or npm is missing, RuntimeError / TimeoutError when the page fails.
    """
    asset_path = Path(asset_path).resolve()
    if not asset_path.is_file():
        raise FileNotFoundError(asset_path)
    A = axes_of(asset_path) if axes is None else axes
    cams = [three_camera(_sized(c, size), A) for c in cameras]
    if not cams:
        return []
    chromium = find_chromium()
    if chromium is None:
        raise SparkUnavailable("Chromium is not installed (Debian: apt-get install chromium; or set "
                               "AUTO3R_CHROMIUM to a Chrome/Chromium binary)")
    ensure_modules()
    server = _Server()
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    profile = tempfile.mkdtemp(prefix="auto3r_chromium_")
    proc = log = None
    try:
        name = asset_path.name
        server.assets[name] = asset_path
        url = _page_url(server.server_address[1], name, cams, background, spark, mesh)
        args = [chromium, *CHROMIUM_FLAGS, f"--user-data-dir={profile}",
                f"--window-size={max(c['w'] for c in cams)},{max(c['h'] for c in cams)}"]
        if hasattr(os, "geteuid") and os.geteuid() == 0:
            args.append("--no-sandbox")   # Chromium refuses to run as root with its sandbox
        log = open(Path(profile) / "chromium.log", "wb")   # a file: a full pipe would stall Chromium
        proc = subprocess.Popen([*args, "--enable-logging=stderr", url], stdin=subprocess.DEVNULL,
                                stdout=log, stderr=log, start_new_session=True)
        deadline = time.monotonic() + timeout
        frames: dict[int, tuple[bytes, dict]] = {}
        while len(frames) < len(cams):
            try:
                path, query, body, report = server.results.get(timeout=0.2)
            except queue.Empty:
                if proc.poll() is not None:
                    raise RuntimeError(f"Chromium exited ({proc.returncode}) before the frame: {_console(profile)}")
                if time.monotonic() > deadline:
                    raise TimeoutError(f"Spark delivered {len(frames)} of {len(cams)} frames in {timeout:.0f} s: "
                                       f"{_console(profile)}")
                continue
            if "error" in report:
                raise RuntimeError(f"the Spark page failed: {report['error']}")
            frames[int(urllib.parse.parse_qs(query).get("i", ["0"])[0])] = (body, report)
        out = []
        for i, c in enumerate(cams):
            body, report = frames[i]
            w, h = c["w"], c["h"]
            if len(body) != w * h * 4:
                raise RuntimeError(f"got {len(body)} bytes from the page, expected {w * h * 4}")
            if info is not None:
                info.append(report)
            rgba = np.frombuffer(body, np.uint8).reshape(h, w, 4)[::-1].astype(np.float32) / 255.0
            out.append(np.ascontiguousarray(rgba if background is None else rgba[..., :3]))
        return out
    finally:
        if proc is not None and proc.poll() is None:
            try:
                os.killpg(proc.pid, signal.SIGTERM)   # the session this call started
                proc.wait(10)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait(5)
                except (ProcessLookupError, subprocess.TimeoutExpired):
                    pass
        if log is not None:
            log.close()
        server.shutdown()
        server.server_close()
        shutil.rmtree(profile, ignore_errors=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("asset")
    ap.add_argument("--camera", required=True, help="JSON of core Camera.to_dict()")
    ap.add_argument("--size", type=int, default=None, help="long side in px (default: the camera's)")
    ap.add_argument("--axes", default=None, help="file axes: 3dgs, rub, blender (default by suffix)")
    ap.add_argument("--spark-defaults", action="store_true", help="Spark's own settings, not MATCH_3DGS")
    ap.add_argument("--out", required=True, help="PNG")
    a = ap.parse_args(argv)
    from auto3r.core.cameras import Camera
    from PIL import Image
    cam = Camera.from_dict(json.loads(Path(a.camera).read_text()))
    img = render_in_spark(a.asset, cam, a.size, axes=a.axes, spark=None if a.spark_defaults else MATCH_3DGS)
    Image.fromarray((np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)).save(a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
