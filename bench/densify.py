"""Densification strategies side by side: the same views, seed and budget, default vs mcmc.

    .venv/bin/python bench/densify.py --object duck --resolution 256 --iterations 3000 \
        --variants default,mcmc --out out/bench/densify/duck_256 --json bench/results/mcmc/duck_256.json

Each variant is one fixed-mode scan (well-spread views trained from the start, as the product's
sphere layout) on pools rendered once with Blender and cached in OUT/cache (bench/common.py).
A variant is DENSIFY[:cap_max] (mcmc:20000: a budget of 20,000; mcmc alone: sized to the
resolution). Held-out PSNR / SSIM at the capture size, Gaussians and training seconds; the JSON
is resumable (one variant at a time) and a markdown table is printed.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
import time

from common import capture_pools, finish, run_fixed, write_json


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--object", default="duck")
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--iterations", type=int, default=3000)
    ap.add_argument("--stages", default="none", help="coarse-to-fine stages, as ScanConfig.stages")
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--eval-views", type=int, default=16)
    ap.add_argument("--samples", type=int, default=32)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--variants", default="default,mcmc")
    ap.add_argument("--out", default="out/bench/densify")
    ap.add_argument("--json", default="out/bench/densify.json")
    args = ap.parse_args()
    preset = dict(resolution=args.resolution, candidates=args.views, test_views=args.eval_views,
                  iterations=args.iterations, samples=args.samples, initial_views=4, final_views=args.views)
    out = Path(args.json)
    key = {"object": args.object, "preset": preset, "stages": args.stages, "seed": args.seed}
    results = json.loads(out.read_text()) if out.exists() else {}
    if results.get("key") != key:
        results = {"key": key, "variants": {}}
    pools = None
    for v in (x for x in args.variants.split(",") if x):
        if v in results["variants"]:
            continue
        densify, _, cap = v.partition(":")
        pools = pools or capture_pools(args.object, preset, Path(args.out) / "cache")
        t0 = time.perf_counter()
        res = run_fixed(pools, preset, args.seed, densify=densify, cap_max=int(cap or 0), stages=args.stages,
                        estimate=False, eval_each_step=False)
        m = res.metrics
        results["variants"][v] = {**{k: m[k] for k in ("psnr_mean", "psnr_worst5", "ssim_mean", "ssim_worst5",
                                                       "gaussians", "train_seconds", "seconds")},
                                  "wall_seconds": time.perf_counter() - t0}
        write_json(out, results)
        r = results["variants"][v]
        print(f"{v:14s} PSNR {r['psnr_mean']:.2f}  SSIM {r['ssim_mean']:.4f}  {r['gaussians']} Gaussians  "
              f"{r['train_seconds']:.0f} s training", flush=True)
    print(f"\n{args.object}, {args.resolution} px, {args.iterations} iterations, stages {args.stages}, "
          f"{args.views} views, seed {args.seed}\n")
    print("| variant | PSNR | worst 5 % | SSIM | Gaussians | train s |\n|---|---:|---:|---:|---:|---:|")
    for v, r in results["variants"].items():
        print(f"| {v} | {r['psnr_mean']:.2f} | {r['psnr_worst5']:.2f} | {r['ssim_mean']:.4f} | {r['gaussians']} | "
              f"{r['train_seconds']:.0f} |")
    finish()


if __name__ == "__main__":
    main()
