"""Does a policy's top pick match the truly worst view? (diagnostic for the Auto3R model)

    .venv/bin/python bench/uq_toppick.py --objects suzanne,duck,bunny --json out/bench/uq_toppick.json

At a few scan stages (farthest-point views trained for part of a 2000-iteration budget) every
candidate not trained on gets its true error (1 - SSIM against the ground truth) and each
policy's score. Reports the true-error rank of the policy's argmax (0 = the truly worst view),
the overlap of its top 5 with the truly worst 5, and the Spearman correlation of its score with
the rendered silhouette area (a score that merely rewards big silhouettes shows up here).
Candidate pools come from bench/active.py's cache.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from common import PRESETS, capture_pools, context, finish, policy_kwargs, trained_state, view_errors, write_json

STAGES = [(4, 400), (8, 800), (12, 1000)]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--objects", default="suzanne,duck,bunny")
    ap.add_argument("--policies", default="auto3r,fisherrf,coverage")
    ap.add_argument("--cache", default="out/bench/active/cache")
    ap.add_argument("--weights", default=None, help="uncertainty-model weights (default: shipped)")
    ap.add_argument("--json", default="out/bench/uq_toppick.json")
    args = ap.parse_args()
    from scipy.stats import spearmanr
    from auto3r.core.scan.policies import get_policy
    names = [p for p in args.policies.split(",") if p]
    # the networks' view score itself: without the auto3r policy's view-spacing term
    pols = {n: get_policy(n, **policy_kwargs(n, args.weights, spacing_deg=0.0)) for n in names}
    rows = []
    for o in [x for x in args.objects.split(",") if x]:
        pools = capture_pools(o, PRESETS["quick"], Path(args.cache) / o)
        for k, iters in STAGES:
            tr, idx, avail = trained_state(pools, k, iters, 0, budget=2000)
            err = view_errors(tr, pools.cands, avail)
            area = np.array([tr.render(pools.cands[i].camera).alpha.mean().item() for i in avail])
            worst5 = set(np.argsort(-err)[:5].tolist())
            for n, pol in pols.items():
                ctx = context(pools, tr, idx, avail)
                s = np.asarray(pol.score(ctx), np.float64)
                r = {"object": o, "views": k, "iterations": iters, "policy": n, "candidates": len(avail),
                     "pick_rank": int((err > err[np.argmax(s)]).sum()),
                     "top5_overlap": len(set(np.argsort(-s)[:5].tolist()) & worst5),
                     "spearman_error": float(spearmanr(s, err).statistic),
                     "spearman_area": float(spearmanr(s, area).statistic),
                     "spearman_error_vs_area": float(spearmanr(err, area).statistic)}
                rows.append(r)
                print(f"{o:8s} {k:2d} views {n:9s}: pick rank {r['pick_rank']:2d}/{len(avail)}  top-5 overlap "
                      f"{r['top5_overlap']}  rho(error) {r['spearman_error']:+.2f}  rho(area) {r['spearman_area']:+.2f}  "
                      f"(rho(true error, area) {r['spearman_error_vs_area']:+.2f})", flush=True)
    lines = ["| policy | median pick rank | mean top-5 overlap | mean rho(score, error) | mean rho(score, area) |",
             "|---|---:|---:|---:|---:|"]
    for n in names:
        rs = [r for r in rows if r["policy"] == n]
        lines.append(f"| {n} | {np.median([r['pick_rank'] for r in rs]):.0f} | {np.mean([r['top5_overlap'] for r in rs]):.2f} | "
                     f"{np.mean([r['spearman_error'] for r in rs]):+.2f} | {np.mean([r['spearman_area'] for r in rs]):+.2f} |")
    md = "\n".join(lines) + "\n"
    print(md)
    write_json(args.json, {"stages": STAGES, "rows": rows, "table": md})
    finish()


if __name__ == "__main__":
    main()
