"""Paired comparison of two policies' bench/active.py runs (same objects and seeds).

    .venv/bin/python bench/paired_runs.py --runs out/bench/path_video_h2/runs \
        --a auto3r-paper --b auto3r-video --objects armadillo,engine,camel,spider,airplane --seeds 0-2 \
        --out bench/results/path_video/heldout2

Writes OUT.json (every pair's numbers and the summary) and OUT.md (per object and overall:
mean of B - A, its standard error over the pairs, and B's wins).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

METRICS = ("psnr_mean", "psnr_worst5", "ssim_mean", "robot_seconds", "frames")


def seeds_of(text: str) -> list[int]:
    out = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b or a) + 1))
    return out


def summary(d: np.ndarray) -> dict:
    se = float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else float("nan")
    return {"mean": float(d.mean()), "se": se, "wins": int((d > 0).sum()), "ties": int((d == 0).sum()), "n": len(d)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", required=True)
    ap.add_argument("--a", required=True)
    ap.add_argument("--b", required=True)
    ap.add_argument("--objects", required=True)
    ap.add_argument("--seeds", required=True)
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    runs = Path(args.runs)
    pairs = []
    for o in args.objects.split(","):
        for s in seeds_of(args.seeds):
            fa, fb = (runs / f"{o}_{p}_{s}_{args.preset}.json" for p in (args.a, args.b))
            if not (fa.exists() and fb.exists()):
                continue
            ra, rb = json.loads(fa.read_text()), json.loads(fb.read_text())
            pairs.append({"object": o, "seed": s, **{f"{m}_{k}": r[m] for m in METRICS for k, r in
                                                     (("a", ra), ("b", rb))},
                          "same_views": ra.get("captured") == rb.get("captured")})
    res = {"a": args.a, "b": args.b, "pairs": pairs, "overall": {}, "per_object": {}}
    lines = [f"# {args.b} - {args.a}, paired ({len(pairs)} object-seed pairs)", "",
             "| objects | n | mean PSNR A | diff mean PSNR | diff worst-5 % PSNR | diff SSIM | robot s A | robot s B |"
             " identical picks |", "|---|---|---|---|---|---|---|---|---|"]
    groups = [("all", pairs)] + [(o, [p for p in pairs if p["object"] == o]) for o in args.objects.split(",")]
    for name, ps in groups:
        if not ps:
            continue
        d = {m: summary(np.array([p[f"{m}_b"] - p[f"{m}_a"] for p in ps], float)) for m in METRICS}
        ra, rb = np.mean([p["robot_seconds_a"] for p in ps]), np.mean([p["robot_seconds_b"] for p in ps])
        (res["overall"] if name == "all" else res["per_object"].setdefault(name, {})).update(d)
        fmt = lambda s, k=2: f"{s['mean']:+.{k}f} ± {s['se']:.{k}f} ({s['wins']}/{s['n']} up)"
        lines.append(f"| {name} | {len(ps)} | {np.mean([p['psnr_mean_a'] for p in ps]):.2f} | {fmt(d['psnr_mean'])} | "
                     f"{fmt(d['psnr_worst5'])} | {fmt(d['ssim_mean'], 4)} | {ra:.1f} | {rb:.1f} | "
                     f"{sum(p['same_views'] for p in ps)}/{len(ps)} |")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(res, indent=1))
    out.with_suffix(".md").write_text("\n".join(lines) + "\n\n± is the standard error of the mean paired "
                                      "difference over the object-seed pairs.\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
