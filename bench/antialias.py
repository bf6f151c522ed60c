"""Anti-aliasing: Mip-Splatting's filters (TrainConfig.antialias; the artist preset's) against INRIA's fixed
0.3 px^2 dilation.   Run:  .venv-bpy-5.3.1/bin/python bench/antialias.py   (any bpy; 5.3+ adds
the native-splat check)  [--iterations 3000] [--json bench/results/antialias.json]

1. Captures the default object (Cycles, the mesh): 20 training views at 128 px, and the held-out
   views at 64, 128, 256 and 512 px (the ground truth).
2. Trains the default fixed scan twice, same seed and views: antialias on and off.
3. Renders each trained asset with the core rasterizer at every size: PSNR / SSIM against the mesh.
4. Cycles renders of the trained asset (native splats on Blender 5.3+, else the fallback object)
   against the rasterizer's render of it, as tests/test_gaussian_display.py measures them.
Prints tables and writes JSON.
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path
import sys
import tempfile
import time

from common import finish, write_json

SIZES = (64, 128, 256, 512)
CYCLES_SIZES = (128, 256)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", default="bench/results/antialias.json")
    ap.add_argument("--iterations", type=int, default=3000)
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--eval-views", type=int, default=8)
    ap.add_argument("--cycles-views", type=int, default=4, help="held-out views the Cycles check renders")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--assets", default="out/bench/antialias", help="folder the trained assets are written to")
    args = ap.parse_args()
    import bpy
    import numpy as np
    import torch
    from dataclasses import replace
    from auto3r.auto3r_addon import api, compat
    from auto3r.auto3r_addon.gaussians_bpy import configure_cycles, create_gaussian_object
    from auto3r.core.assets.formats import write_gaussians
    from auto3r.core.metrics import psnr, ssim
    from auto3r.core.render import render
    from auto3r.core.scan import Pool, ScanConfig, ScanMode, loop, run_scan
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from test_gaussian_display import cycles_render   # the display test's Cycles set-up

    config = ScanConfig(mode=ScanMode.FIXED, views=args.views, eval_views=args.eval_views, resolution=128,
                        iterations=args.iterations, seed=args.seed, validation_views=0)
    t0 = time.perf_counter()
    with api.open_target(config) as (setup, capture):
        views = {Pool.CANDIDATE: [capture(Pool.CANDIDATE, i) for i in range(len(setup.candidates))],
                 Pool.TEST: [capture(Pool.TEST, i) for i in range(len(setup.test_cameras))]}
        cams = {px: [setup.world_camera(Pool.TEST, i).scaled(px, px) for i in range(len(setup.test_cameras))]
                for px in SIZES}
        truth = {px: [capture.stage.capture(c, f"test_{i:03d}_{px}").composite((1.0, 1.0, 1.0))
                      for i, c in enumerate(cams[px])] for px in SIZES}
    print(f"captured in {time.perf_counter() - t0:.0f}s", flush=True)

    def rasterize(asset, cam, antialias):
        t = lambda x: torch.from_numpy(np.ascontiguousarray(x, np.float32))
        sh = np.concatenate([asset.sh_dc[:, None], asset.sh_rest], 1)
        with torch.no_grad():
            r = render(t(asset.means), t(asset.quats_normalized), t(asset.scales), t(asset.opacity), cam, sh=t(sh),
                       sh_degree=asset.sh_degree, background=(1.0, 1.0, 1.0), antialias=antialias)
        return r.color.clamp(0, 1).numpy().astype(np.float64)

    native = compat.NATIVE_SPLATS
    kind = "native" if native else "fallback"
    plain = loop.train_config
    records = []
    for antialias in (True, False):
        # the scan's own trainer settings, the switch flipped (ScanConfig has no such setting)
        loop.train_config = lambda c, it=None: replace(plain(c, it), antialias=antialias)
        t0 = time.perf_counter()
        res = run_scan(config, setup, lambda pool, i: views[pool][i])
        asset = res.asset
        Path(args.assets).mkdir(parents=True, exist_ok=True)
        write_gaussians(Path(args.assets) / f"antialias_{'on' if antialias else 'off'}.ply", asset)
        rec = {"antialias": antialias, "train_seconds": res.metrics["train_seconds"], "gaussians": len(asset),
               "scan_psnr_128": res.metrics["psnr_mean"], "vs_mesh": {}, "cycles": {}}
        for px in SIZES:
            imgs = [rasterize(asset, c, antialias) for c in cams[px]]
            rec["vs_mesh"][px] = {"psnr": float(np.mean([psnr(a, b) for a, b in zip(imgs, truth[px])])),
                                  "ssim": float(np.mean([ssim(a, b) for a, b in zip(imgs, truth[px])]))}
        bpy.ops.wm.read_factory_settings(use_empty=True)
        create_gaussian_object(asset, "trained", native=native)
        if not native:
            configure_cycles(bpy.context.scene)
        with tempfile.TemporaryDirectory() as tmp:
            for px in CYCLES_SIZES:
                vals = []
                for i, c in enumerate(cams[px][:args.cycles_views]):
                    img, _ = cycles_render(bpy, c, Path(tmp) / f"c{px}_{i}.png")
                    vals.append(psnr(img, rasterize(asset, c, antialias)))
                rec["cycles"][px] = {"psnr": float(np.mean(vals)), "psnr_min": float(np.min(vals))}
        bpy.ops.wm.read_factory_settings(use_empty=True)
        records.append(rec)
        print(f"antialias {antialias}: {rec['gaussians']} Gaussians, trained in {rec['train_seconds']:.0f}s, "
              f"{time.perf_counter() - t0:.0f}s in all", flush=True)
    loop.train_config = plain

    print(f"\nRasterizer vs Cycles of the mesh (PSNR dB / SSIM, mean of {len(cams[64])} held-out views; trained at 128 px):")
    print("| antialias | " + " | ".join(f"{px} px" for px in SIZES) + " |")
    print("|---|" + "---:|" * len(SIZES))
    for r in records:
        print(f"| {'on' if r['antialias'] else 'off'} | "
              + " | ".join(f"{r['vs_mesh'][px]['psnr']:.2f} / {r['vs_mesh'][px]['ssim']:.4f}" for px in SIZES) + " |")
    print(f"\nCycles ({kind}, Blender {bpy.app.version_string}) render of the trained asset vs the rasterizer's "
          f"(PSNR dB, mean / min of {args.cycles_views} views):")
    print("| antialias | " + " | ".join(f"{px} px" for px in CYCLES_SIZES) + " |")
    print("|---|" + "---:|" * len(CYCLES_SIZES))
    for r in records:
        print(f"| {'on' if r['antialias'] else 'off'} | "
              + " | ".join(f"{r['cycles'][px]['psnr']:.2f} / {r['cycles'][px]['psnr_min']:.2f}" for px in CYCLES_SIZES)
              + " |")
    write_json(args.json, {"benchmark": "antialias", "object": "suzanne", "iterations": args.iterations,
                           "views": args.views, "resolution": 128, "seed": args.seed,
                           "blender": bpy.app.version_string, "cycles_kind": kind, "loadavg": os.getloadavg(),
                           "records": records})
    print(f"wrote {args.json}")
    finish()


if __name__ == "__main__":
    main()
