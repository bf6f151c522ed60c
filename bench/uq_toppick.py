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
import json
import os
from pathlib import Path
import sys

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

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
    from active import PRESETS, capture_pools, policy_kwargs
    from auto3r.core.fileio import atomic_write_text
    from auto3r.core.metrics import ssim
    from auto3r.core.policies import SelectionContext, get_policy
    from auto3r.core.train import Trainer, TrainConfig
    from auto3r.core.viewpoints import farthest_point_order
    names = [p for p in args.policies.split(",") if p]
    # the networks' view score itself: without the auto3r policy's view-spacing term
    pols = {n: get_policy(n, **policy_kwargs(n, args.weights, spacing_deg=0.0)) for n in names}
    rows = []
    for o in [x for x in args.objects.split(",") if x]:
        cands, _, meta = capture_pools(o, PRESETS["quick"], Path(args.cache) / o)
        order = farthest_point_order(np.stack([v.camera.center for v in cands]), first=0,
                                     k=max(k for k, _ in STAGES))
        for k, iters in STAGES:
            idx = order[:k]
            tr = Trainer(TrainConfig(iterations=2000, seed=0), np.array(meta["box_min"]), np.array(meta["box_max"]),
                         1.1 * meta["distance"], [cands[i] for i in idx])
            tr.train(iters)
            avail = np.array([i for i in range(len(cands)) if i not in set(idx)])
            err = np.array([1 - ssim(tr.render_image(cands[i].camera), cands[i].composite()) for i in avail])
            area = np.array([tr.render(cands[i].camera).alpha.mean().item() for i in avail])
            worst5 = set(np.argsort(-err)[:5].tolist())
            for n, pol in pols.items():
                ctx = SelectionContext(tr, [v.camera for v in cands], avail, list(idx), iters, 0,
                                       np.random.default_rng(0), np.array(meta["center"]))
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
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, json.dumps({"stages": STAGES, "rows": rows, "table": md}, indent=1))
    sys.stdout.flush()
    os._exit(0)


if __name__ == "__main__":
    main()
