"""Reconstruction benchmark: the default object, 20 views at 128x128, PSNR on held-out views vs
wall time.   Run:  .venv/bin/python bench/train.py --json out/bench/train.json [--quick]

Captures once with Blender (Cycles, CPU), then trains one run per iteration budget (the
schedules scale with the budget), evaluating the held-out views along the way (evaluation
time excluded from the training time). Prints a table and writes JSON (one record per run).
"""
from __future__ import annotations

import argparse
import os
import time

from common import finish, write_json


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", required=True)
    ap.add_argument("--budgets", default="1000,2000,3000", help="iteration budgets, one run each")
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--eval-views", type=int, default=16)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--quick", action="store_true", help="only the 3000-iteration budget")
    args = ap.parse_args()
    import torch
    from dataclasses import replace
    from auto3r.auto3r_addon import api
    from auto3r.core.scan import Pool, ScanConfig, ScanMode, run_scan
    budgets = [3000] if args.quick else [int(b) for b in args.budgets.split(",")]
    seeds = [int(s) for s in args.seeds.split(",")]
    base = ScanConfig(mode=ScanMode.FIXED, views=args.views, eval_views=args.eval_views, resolution=args.resolution,
                      validation_views=0)   # training only: no estimate
    t0 = time.perf_counter()
    with api.open_target(base) as (setup, capture):
        views = {Pool.CANDIDATE: [capture(Pool.CANDIDATE, i) for i in range(len(setup.candidates))],
                 Pool.TEST: [capture(Pool.TEST, i) for i in range(len(setup.test_cameras))]}
    print(f"captured {len(setup.candidates)} + {len(setup.test_cameras)} views in {time.perf_counter() - t0:.1f}s",
          flush=True)
    records = []
    for seed in seeds:
        for budget in budgets:
            config = replace(base, iterations=budget, seed=seed, eval_every=max(1, budget // 10))
            t0 = time.perf_counter()
            res = run_scan(config, setup, lambda pool, i: views[pool][i])
            m = res.metrics
            rec = {"object": "suzanne", "views": m["views"], "resolution": args.resolution,
                   "iterations": budget, "seed": seed, "train_seconds": m["train_seconds"],
                   "wall_seconds_incl_eval": time.perf_counter() - t0,
                   "psnr_mean": m["psnr_mean"], "psnr_worst5": m["psnr_worst5"],
                   "ssim_mean": m["ssim_mean"], "ssim_worst5": m["ssim_worst5"],
                   "gaussians": m["gaussians"], "curve": res.curve, "threads": torch.get_num_threads(),
                   "loadavg": os.getloadavg()}
            records.append(rec)
            print(f"budget {budget} seed {seed}: {m['train_seconds']:.1f}s  PSNR {m['psnr_mean']:.2f} "
                  f"(worst5 {m['psnr_worst5']:.2f})  SSIM {m['ssim_mean']:.4f}  {m['gaussians']} gaussians", flush=True)
    print("\n| iterations | seed | train s | PSNR mean | PSNR worst5 | SSIM mean | Gaussians |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for r in records:
        print(f"| {r['iterations']} | {r['seed']} | {r['train_seconds']:.1f} | {r['psnr_mean']:.2f} | "
              f"{r['psnr_worst5']:.2f} | {r['ssim_mean']:.4f} | {r['gaussians']} |")
    print("\nPSNR vs wall time (largest budget, seed %d):" % seeds[0])
    big = [r for r in records if r["seed"] == seeds[0]][-1]
    for c in big["curve"]:
        print(f"  {c['train_seconds']:7.1f}s  it {c['iteration']:5d}  PSNR {c['psnr_mean']:.2f}  worst5 {c['psnr_worst5']:.2f}")
    write_json(args.json, {"benchmark": "train", "records": records})
    print(f"wrote {args.json}")
    finish()


if __name__ == "__main__":
    main()
