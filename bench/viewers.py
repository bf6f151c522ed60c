# Run: .venv/bin/python bench/viewers.py [--scan DIR] [--cameras 4] [--size 256]
"""Exported assets in a real web viewer: Spark (three.js) in headless Chromium against the core
rasterizer, from the scan's own capture cameras.

Builds a real asset with the product's command line (``auto3r scan``: Suzanne, 12 fixed views at
128 px, 1500 iterations, SH degree 3, about 1-2 minutes on 2 cores; ``--scan DIR`` reuses a scan
folder), whose ``asset.ply`` (3DGS axes) and ``asset.spz`` (RUB) are the exported files as a user
gets them. Each is loaded by tools/webview/spark_render.py (pinned Spark and three.js, software
WebGL) from the first ``--cameras`` training cameras (captures/train/cameras.json, Blender world)
at ``--size`` px, and compared with core.render's frame of the same asset (read back from the
PLY: Blender axes, lossless) from the same camera, both over white. Rows: Spark's own defaults,
one default at a time set to the 3DGS rasterizer's, all of them (tools/webview MATCH_3DGS), and
that with Spark's extended (less quantised) splat encoding. The .spz rows are also compared with
the rasterizer's frame of the .spz as decoded by core (SPZ's own quantisation taken out).

Writes bench/results/viewers/results.json, docs/img/spark_ply.png (Spark's frame of the .ply,
matched settings) and docs/img/spark_compare.png (rows .ply, .spz; columns rasterizer | Spark |
4 x abs difference).
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import platform
import subprocess
import sys
import time

import numpy as np

from common import finish, write_json

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools" / "webview"))
import spark_render as SR  # noqa: E402

SCAN_ARGS = ["--quality", "preview", "--resolution", "128", "--iterations", "1500", "--views", "12",
             "--mode", "fixed", "--eval-views", "4", "--no-estimate", "--seed", "0"]
DIFF_GAIN = 4.0
SETTINGS = {   # name -> (SparkRenderer options or None for Spark's defaults, SplatMesh options)
    "spark defaults": (None, None),
    "blur as 3DGS": ({"preBlurAmount": 0.3, "blurAmount": 0.0}, None),
    "cutoff as 3DGS": ({"maxStdDev": 3.0, "minAlpha": 1 / 255}, None),
    "depth sort": ({"sortRadial": False}, None),
    "matched": (SR.MATCH_3DGS, None),
    "matched + extSplats": (SR.MATCH_3DGS, {"extSplats": True}),
}
ROWS = {".ply": list(SETTINGS), ".spz": ["spark defaults", "matched", "matched + extSplats"]}


def build_scan(out: Path) -> float:
    t = time.perf_counter()
    cmd = [sys.executable, "-m", "auto3r.auto3r_addon.cli", "scan", "--out", str(out), "--overwrite", *SCAN_ARGS]
    print("building the asset:", " ".join(cmd[2:]), flush=True)
    r = subprocess.run(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    if r.returncode != 0:
        raise SystemExit(f"auto3r scan failed ({r.returncode}):\n{r.stdout[-2000:]}")
    return time.perf_counter() - t


def rasterize(asset, cam, background=(1.0, 1.0, 1.0)) -> np.ndarray:
    import torch
    from auto3r.core.render import render
    t = lambda x: torch.as_tensor(np.ascontiguousarray(x, np.float32))  # noqa: E731
    sh = np.concatenate([asset.sh_dc[:, None], asset.sh_rest], 1)
    return render(t(asset.means), t(asset.quats_normalized), t(asset.scales), t(asset.opacity), cam, sh=t(sh),
                  sh_degree=asset.sh_degree, background=background).color.numpy()


def upright(axes: str) -> dict:
    """Where Blender's up (+z) points in the file, and so in Spark's default scene (the SplatMesh
    at the identity, three.js +y up)."""
    from auto3r.core.assets.transform import AXES
    up = AXES[axes] @ np.array([0.0, 0.0, 1.0])
    return {"axes": axes, "matrix": AXES[axes].tolist(), "blender_up_in_file": up.tolist(),
            "upright_in_spark_default_scene": bool(np.allclose(up, [0, 1, 0])),
            "upside_down_in_spark_default_scene": bool(np.allclose(up, [0, -1, 0]))}


def u8(img):
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scan", type=Path, help="a finished scan folder to reuse (default: build one)")
    ap.add_argument("--work", type=Path, default=ROOT / "out" / "viewers_scan", help="where a built scan goes")
    ap.add_argument("--cameras", type=int, default=4)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--json", type=Path, default=ROOT / "bench" / "results" / "viewers" / "results.json")
    ap.add_argument("--img-dir", type=Path, default=ROOT / "docs" / "img")
    args = ap.parse_args(argv)

    from auto3r.core.assets.captures import load_views
    from auto3r.core.assets.formats import read_gaussians
    from auto3r.core.metrics import psnr, ssim
    if SR.find_chromium() is None:
        raise SystemExit("Chromium is not installed: apt-get install chromium")
    SR.ensure_modules()

    scan_s = None
    scan = args.scan
    if scan is None:
        scan = args.work
        scan_s = build_scan(scan)
    files = {".ply": scan / "asset.ply", ".spz": scan / "asset.spz"}
    asset = read_gaussians(files[".ply"])                       # lossless, Blender axes
    decoded = {".ply": asset, ".spz": read_gaussians(files[".spz"])}
    views = load_views(scan / "captures" / "train")
    step = max(1, len(views) // max(1, args.cameras))
    views = views[::step][:args.cameras]
    cams = [v.camera.scaled_long_side(args.size) for v in views]
    t = time.perf_counter()
    refs = [rasterize(asset, c) for c in cams]
    raster_ms = 1000 * (time.perf_counter() - t) / len(cams)
    refs_decoded = {".ply": refs, ".spz": [rasterize(decoded[".spz"], c) for c in cams]}

    rows, frames, gl_version = [], {}, ""
    for suffix, names in ROWS.items():
        for name in names:
            spark, mesh = SETTINGS[name]
            info: list = []
            t = time.perf_counter()
            imgs = SR.render_many(files[suffix], cams, spark=spark, mesh=mesh, info=info)
            call_s = time.perf_counter() - t
            frames[(suffix, name)] = imgs
            gl_version = info[0].get("version", "")
            for k, (img, v) in enumerate(zip(imgs, views)):
                row = {"format": suffix, "settings": name, "camera": v.name, "size": [cams[k].width, cams[k].height],
                       "axes": SR.axes_of(files[suffix]), "psnr": psnr(img, refs[k]), "ssim": ssim(img, refs[k]),
                       "spark_ms": info[k]["cameraMs"], "load_ms": info[k]["loadMs"], "call_s": call_s,
                       "splats": info[k]["numSplats"]}
                if suffix != ".ply":
                    row["psnr_vs_decoded"] = psnr(img, refs_decoded[suffix][k])
                rows.append(row)
            print(f"  {suffix} {name}: {call_s:.1f} s for {len(cams)} cameras", flush=True)

    print(f"\n{len(asset)} Gaussians, SH degree {asset.sh_degree}; {len(cams)} cameras at "
          f"{cams[0].width}x{cams[0].height}; PSNR / SSIM of Spark against the rasterizer (both over white)")
    head = ("format", "settings", "camera", "PSNR dB", "SSIM", "PSNR vs decoded", "Spark ms")
    print("| " + " | ".join(head) + " |")
    print("|" + "|".join("---" for _ in head) + "|")
    for r in rows:
        dec = f"{r['psnr_vs_decoded']:.2f}" if "psnr_vs_decoded" in r else "-"
        print(f"| {r['format']} | {r['settings']} | {r['camera']} | {r['psnr']:.2f} | {r['ssim']:.4f} | {dec} "
              f"| {r['spark_ms']:.0f} |")
    summary = {}
    for suffix, names in ROWS.items():
        for name in names:
            sel = [r for r in rows if r["format"] == suffix and r["settings"] == name]
            summary[f"{suffix} {name}"] = {"psnr_mean": float(np.mean([r["psnr"] for r in sel])),
                                           "psnr_min": float(np.min([r["psnr"] for r in sel])),
                                           "ssim_mean": float(np.mean([r["ssim"] for r in sel]))}
    print("\nmean PSNR per format and settings:")
    for k, s in summary.items():
        print(f"  {k:32s} {s['psnr_mean']:6.2f} dB (min {s['psnr_min']:.2f}), SSIM {s['ssim_mean']:.4f}")

    # images: Spark's .ply frame and the side by side of the first camera, matched settings
    from PIL import Image
    args.img_dir.mkdir(parents=True, exist_ok=True)
    Image.fromarray(u8(frames[(".ply", "matched")][0])).save(args.img_dir / "spark_ply.png")
    grid = [np.hstack([refs[0], frames[(s, "matched")][0], DIFF_GAIN * np.abs(frames[(s, "matched")][0] - refs[0])])
            for s in (".ply", ".spz")]
    Image.fromarray(u8(np.vstack(grid))).save(args.img_dir / "spark_compare.png")

    pkg = json.loads((SR.HERE / "package.json").read_text())["dependencies"]
    chromium = subprocess.run([SR.find_chromium(), "--version"], capture_output=True, text=True).stdout.strip()
    res = {"scan": os.path.relpath(scan.resolve(), ROOT), "scan_args": SCAN_ARGS if args.scan is None else None, "scan_seconds": scan_s,
           "gaussians": len(asset), "sh_degree": asset.sh_degree, "size": args.size,
           "cameras": [v.name for v in views], "background": [1.0, 1.0, 1.0],
           "versions": {**pkg, "chromium": chromium, "webgl": gl_version + " (ANGLE on SwiftShader: software)"},
           "settings": {k: {"spark": v[0], "mesh": v[1]} for k, v in SETTINGS.items()},
           "axes": {s: upright(SR.axes_of(p)) for s, p in files.items()},
           "rasterizer_ms_per_camera": raster_ms, "diff_gain": DIFF_GAIN, "rows": rows, "summary": summary,
           "machine": {"python": platform.python_version(), "cpus": os.cpu_count()}}
    print(f"wrote {write_json(args.json, res)}, {args.img_dir / 'spark_ply.png'}, {args.img_dir / 'spark_compare.png'}")
    finish(0)


if __name__ == "__main__":
    main()
