"""Score assets against another scan's held-out views (the same cameras, another ground truth).

    .venv/bin/python bench/cross_eval.py --truth out/bench/presets_denoise/duck_artist+denoise=on+mode=fixed \
        --assets out/bench/presets40/duck_artist+densify=mcmc+antialias=true,out/bench/presets40/duck_artist \
        --json out/bench/cross_eval.json

Each asset (SCAN/asset.ply) is rendered at the held-out cameras of --truth (its captures/eval)
and compared with those views (PSNR, SSIM, LPIPS-Alex): e.g. assets trained on noisy captures against denoised held-out
views of the same cameras (docs/results.md, the quality presets). Prints a table, writes JSON.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from common import finish, score_asset, write_json


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--truth", required=True, help="the scan whose captures/eval are the ground truth")
    ap.add_argument("--assets", required=True, help="comma-separated scan folders holding asset.ply")
    ap.add_argument("--json", default="out/bench/cross_eval.json")
    a = ap.parse_args(argv)
    from auto3r.core.assets.captures import load_views
    views = load_views(Path(a.truth) / "captures" / "eval")
    rows = [{"asset": p, **score_asset(Path(p) / "asset.ply", views)} for p in a.assets.split(",") if p]
    print(f"\n| asset | PSNR | SSIM | LPIPS |\n|---|---:|---:|---:|")
    for r in rows:
        print(f"| {r['asset']} | {r['psnr_mean']:.2f} | {r['ssim_mean']:.4f} | {r['lpips_mean']:.4f} |")
    write_json(Path(a.json), {"benchmark": "cross_eval", "truth": a.truth, "records": rows})
    return 0


if __name__ == "__main__":
    finish(main())
