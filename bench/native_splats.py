"""The asset as Blender draws it: Cycles' native Gaussian splats against the rasterizer, per sample count.

    .venv-bpy-5.3.1/bin/python bench/native_splats.py --scans out/bench/presets_quiet/duck_artist \
        --size 256 --samples 32,128,512,32d --json out/bench/native_splats.json

For each scan (its asset.ply and the held-out cameras of captures/eval, scaled to --size), the
asset is put in an empty scene as a native Gaussian splat object (Blender 5.3+) and rendered by
Cycles on the CPU at each sample count (``d``: OpenImageDenoise on), as the display tests set it
up (Standard view transform, over white); each render is compared with the rasterizer's render of
the same asset at the same camera (anti-aliased, as the asset was trained). Cycles integrates the
splats stochastically, so its own noise bounds the agreement: more samples show what is left of
the two renderers' difference. Prints a table (PSNR mean / min over the views, seconds per
render) and writes JSON.
"""
from __future__ import annotations

import argparse
from pathlib import Path
import sys
import tempfile
import time

import numpy as np

from common import finish, render_asset, write_json


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scans", required=True, help="comma-separated scan folders (asset.ply, captures/eval)")
    ap.add_argument("--size", type=int, default=256, help="long side of the renders, px")
    ap.add_argument("--samples", default="32,128,512", help="Cycles samples to try; a trailing d denoises")
    ap.add_argument("--views", type=int, default=4, help="held-out views rendered per scan")
    ap.add_argument("--json", default="out/bench/native_splats.json")
    args = ap.parse_args()
    import bpy
    from auto3r.auto3r_addon import compat
    from auto3r.auto3r_addon.gaussians_bpy import create_gaussian_object
    from auto3r.core.assets.captures import load_views
    from auto3r.core.assets.formats import read_ply
    from auto3r.core.metrics import psnr
    if not compat.NATIVE_SPLATS:
        raise SystemExit(f"native Gaussian splats need Blender 5.3+ (this is {bpy.app.version_string}): "
                         f"run it with .venv-bpy-5.3.1/bin/python")
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from test_gaussian_display import cycles_render   # the display tests' Cycles set-up
    specs = [s for s in args.samples.split(",") if s]
    records = []
    for scan in [Path(s) for s in args.scans.split(",") if s]:
        asset = read_ply(scan / "asset.ply")
        views = load_views(scan / "captures" / "eval")
        step = max(1, len(views) // args.views)
        cams = [v.camera.scaled_long_side(args.size) for v in views[::step][:args.views]]
        raster = [render_asset(asset, c).astype(np.float64) for c in cams]
        bpy.ops.wm.read_factory_settings(use_empty=True)
        create_gaussian_object(asset, "asset", native=True)
        rec = {"scan": str(scan), "gaussians": len(asset), "size": args.size, "views": len(cams), "samples": {}}
        with tempfile.TemporaryDirectory() as tmp:
            for spec in specs:
                vals, secs, diff = [], [], []
                for i, c in enumerate(cams):
                    img, s = cycles_render(bpy, c, Path(tmp) / f"{spec}_{i}.png", samples=int(spec.rstrip("d")),
                                           denoise=spec.endswith("d"))
                    vals.append(psnr(img, raster[i]))
                    secs.append(s)
                    diff.append(float(np.mean(img - raster[i])))   # Cycles brighter where > 0
                rec["samples"][spec] = {"psnr": float(np.mean(vals)), "psnr_min": float(np.min(vals)),
                                        "seconds": float(np.mean(secs)), "mean_difference": float(np.mean(diff))}
                print(f"{scan.name} {spec:>5s}: {np.mean(vals):.2f} dB (min {np.min(vals):.2f}), "
                      f"{np.mean(secs):.1f} s a render", flush=True)
        bpy.ops.wm.read_factory_settings(use_empty=True)
        records.append(rec)
    print(f"\nCycles native splats (Blender {bpy.app.version_string}) against the rasterizer at {args.size} px "
          f"(PSNR dB, mean / min of the views; seconds a render):")
    print("| scan | Gaussians | " + " | ".join(specs) + " |")
    print("|---|---:|" + "---:|" * len(specs))
    for r in records:
        print(f"| {Path(r['scan']).name} | {r['gaussians']} | " + " | ".join(
            f"{r['samples'][s]['psnr']:.2f} / {r['samples'][s]['psnr_min']:.2f} ({r['samples'][s]['seconds']:.0f} s)"
            for s in specs) + " |")
    print(f"wrote {write_json(args.json, {'benchmark': 'native_splats', 'blender': bpy.app.version_string, 'records': records})}")
    finish()


if __name__ == "__main__":
    main()
