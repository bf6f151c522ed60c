"""Paired comparison of two policies' bench/active.py runs (same objects and seeds).

    .venv/bin/python bench/paired_runs.py --runs out/bench/path_video_h2/runs \
        --a auto3r-paper --b auto3r-video --objects armadillo,engine,camel,spider,airplane --seeds 0-2 \
        --out bench/results/path_video/heldout2

Writes OUT.json (every pair's numbers and the summary) and OUT.md (per object and overall:
mean of B - A, its standard error over the pairs, and B's wins). ``--runs`` may name several
folders (comma-separated, searched in order; e.g. one per object or policy); ``--runs-b``, the
folders of B's runs where they are elsewhere (the same policy name run with other settings).
Metrics a run does not have (robot seconds off the robot layout) are left out.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

METRICS = ("psnr_mean", "psnr_worst5", "ssim_mean", "robot_seconds", "frames", "wall_seconds")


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
    ap.add_argument("--runs", required=True, help="folder(s) of the runs, comma-separated")
    ap.add_argument("--runs-b", help="folder(s) of B's runs (default: --runs)")
    ap.add_argument("--a", required=True)
    ap.add_argument("--b", required=True)
    ap.add_argument("--objects", required=True)
    ap.add_argument("--seeds", required=True)
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    dirs_a = [Path(d) for d in args.runs.split(",")]
    dirs_b = [Path(d) for d in args.runs_b.split(",")] if args.runs_b else dirs_a

    def find(dirs, name):
        return next((d / name for d in dirs if (d / name).exists()), None)

    pairs = []
    for o in args.objects.split(","):
        for s in seeds_of(args.seeds):
            fa, fb = (find(d, f"{o}_{p}_{s}_{args.preset}.json") for d, p in ((dirs_a, args.a), (dirs_b, args.b)))
            if fa is None or fb is None:
                continue
            ra, rb = json.loads(fa.read_text()), json.loads(fb.read_text())
            pairs.append({"object": o, "seed": s, **{f"{m}_{k}": r[m] for m in METRICS for k, r in
                                                     (("a", ra), ("b", rb)) if m in ra and m in rb},
                          "same_views": ra.get("captured") == rb.get("captured")})
    res = {"a": args.a, "b": args.b, "pairs": pairs, "overall": {}, "per_object": {}}
    lines = [f"# {args.b} - {args.a}, paired ({len(pairs)} object-seed pairs)", "",
             "| objects | n | mean PSNR A | diff mean PSNR | diff worst-5 % PSNR | diff SSIM | robot (or wall) s A |"
             " robot (or wall) s B | identical picks |", "|---|---|---|---|---|---|---|---|---|"]
    groups = [("all", pairs)] + [(o, [p for p in pairs if p["object"] == o]) for o in args.objects.split(",")]
    for name, ps in groups:
        if not ps:
            continue
        d = {m: summary(np.array([p[f"{m}_b"] - p[f"{m}_a"] for p in ps], float)) for m in METRICS
             if all(f"{m}_a" in p for p in ps)}
        sec = "robot_seconds" if "robot_seconds" in d else "wall_seconds"
        ra, rb = (np.mean([p.get(f"{sec}_{k}", np.nan) for p in ps]) for k in ("a", "b"))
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
