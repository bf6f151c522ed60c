"""Coarse-to-fine training settings, replayed on a finished scan (issue 17's artist preset).

    .venv/bin/python bench/artist_stages.py --scan out/bench/presets/duck_artist \
        --variants shipped,reset50 --json out/bench/artist_stages_duck.json

A scan folder (api.scan's output: captures/train, captures/eval, metrics.json) is replayed
without Blender: its training views are added in the order and at the iterations the scan
added them, the trainer runs the scan's budget and stages with each variant's settings, and the
final Gaussians are scored on the scan's held-out views at full resolution. Every variant sees
the same views, so differences are the training settings' alone (the view choice is fixed).
Prints a table (PSNR, worst 5 %, SSIM, Gaussians, seconds) and writes JSON.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
import time

import numpy as np

from common import finish, write_json

# name -> (TrainConfig field overrides, DefaultStrategy overrides in reference iterations of 30k)
VARIANTS = {
    "shipped-old": ({}, {"reset_until": 25500}),          # opacity resets until densification ends (85 %)
    "reset50": ({}, {}),                                  # resets stop at 50 % (INRIA), densify to 85 %
    "reset50-sqrt": ({"stage_grad_power": 0.5}, {}),      # ... screen gradients x sqrt(stage ratio)
    "reset50-flat": ({"stage_grad_power": 0.0}, {}),      # ... no gradient scaling
    "densify50": ({}, {"densify_until": 15000}),          # the standard preset's densification
}


def replay(scan: Path, train_over: dict, strat_over: dict, say=print) -> dict:
    import torch
    from dataclasses import replace
    from auto3r.core.assets.captures import load_views
    from auto3r.core.metrics import psnr, ssim
    from auto3r.core.scan import ScanConfig
    from auto3r.core.scan.loop import train_config
    from auto3r.core.training.trainer import Trainer
    m = json.loads((scan / "metrics.json").read_text())
    cfg = ScanConfig.from_dict(m["config"])
    tc = train_config(cfg)
    tc = replace(tc, **train_over, strategy=replace(tc.strategy, **strat_over))
    train = {v.name: v for v in load_views(scan / "captures" / "train")}
    order = [train[f"cand_{i:03d}"] for i in m["captured"]]
    tests = load_views(scan / "captures" / "eval")
    s = m["setup"]
    curve = m["curve"]
    init = curve[0]["views"]
    adds = {c["iteration"]: c["views"] + 1 for c in curve[:-1]}     # after the step at it: one more view
    tr = Trainer(tc, s["box_min"], s["box_max"], s["extent"], order[:init])
    t0 = time.perf_counter()
    while tr.step < tc.iterations:
        n = adds.get(tr.step)
        while n and len(tr.views) < min(n, len(order)):
            tr.add_view(order[len(tr.views)])
        nxt = min([k for k in adds if k > tr.step] + [tc.iterations])
        tr.train(nxt - tr.step)
    secs = time.perf_counter() - t0
    p, q = [], []
    with torch.no_grad():
        for v in tests:
            img = tr.render_image(v.camera)
            gt = v.composite(tc.background)
            p.append(float(psnr(img, gt)))
            q.append(float(ssim(img, gt)))
    p = np.array(p)
    k = max(1, int(round(0.05 * len(p))))
    return {"psnr_mean": float(p.mean()), "psnr_worst5": float(np.sort(p)[:k].mean()), "ssim_mean": float(np.mean(q)),
            "gaussians": len(tr.gaussians), "views": len(tr.views), "train_seconds": secs,
            "scan_psnr_mean": m["psnr_mean"], "train_config": tc.to_dict()}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scan", required=True, help="a finished scan folder (api.scan / auto3r scan --out)")
    ap.add_argument("--variants", default="shipped-old,reset50")
    ap.add_argument("--json", default="out/bench/artist_stages.json")
    args = ap.parse_args()
    scan = Path(args.scan)
    names = [v for v in args.variants.split(",") if v]
    for v in names:
        if v not in VARIANTS:
            raise SystemExit(f"unknown variant {v!r}: use {', '.join(VARIANTS)}")
    out = Path(args.json)
    results = json.loads(out.read_text()) if out.exists() else {"scan": str(scan), "variants": {}}
    for v in names:
        if v in results["variants"]:
            continue
        r = replay(scan, *VARIANTS[v])
        results["variants"][v] = r
        write_json(out, results)     # resumable: one variant at a time
        print(f"{v:14s} PSNR {r['psnr_mean']:.2f} (worst5 {r['psnr_worst5']:.2f}) SSIM {r['ssim_mean']:.4f} "
              f"{r['gaussians']:6d} G  {r['train_seconds']:.0f} s", flush=True)
    print("| variant | PSNR | worst 5 % | SSIM | Gaussians | train s |\n|---|---:|---:|---:|---:|---:|")
    for v, r in results["variants"].items():
        print(f"| {v} | {r['psnr_mean']:.2f} | {r['psnr_worst5']:.2f} | {r['ssim_mean']:.4f} | {r['gaussians']} | "
              f"{r['train_seconds']:.0f} |")
    finish()


if __name__ == "__main__":
    main()
