"""Diagnostic: does a view's true error follow its summed score, its silhouette area, or the
networks' mean uncertainty per object pixel? (Why the duck's correlation turns negative.)

    .venv/bin/python bench/uq_pixel_mean.py --objects duck,suzanne,bunny --json out/bench/uq_pixel_mean.json

The same states as bench/uq_correlation.py (quick preset, seed 0, its pool cache); prints the
Spearman correlation of each quantity with the true view error (1 - SSIM) per object and stage.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from common import (CORRELATION_STAGES as STAGES, PRESETS, capture_pools, context, expand_objects, finish,
                    object_tag, trained_state, view_errors, write_json)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--objects", default="duck,suzanne,bunny")
    ap.add_argument("--cache", default="out/bench/active/cache", help="bench/active.py's pool cache (quick)")
    ap.add_argument("--weights", default=None, help="uncertainty model weights (default: shipped)")
    ap.add_argument("--json", default="out/bench/uq_pixel_mean.json")
    args = ap.parse_args()
    from scipy.stats import spearmanr
    from auto3r.core.scan.policies import get_policy
    from auto3r.core.uncertainty.network import cached_model
    from auto3r.core.uncertainty.renders import render_views
    from auto3r.core.uncertainty.score import view_scores
    pol = get_policy("auto3r-paper", spacing_deg=0.0, **({"weights": args.weights} if args.weights else {}))
    rows = []
    for o in expand_objects(args.objects):
        tag = object_tag(o)
        pools = capture_pools(o, PRESETS["quick"], Path(args.cache) / tag)
        for k, iters in STAGES:
            tr, train_idx, avail = trained_state(pools, k, iters, 0)
            err = view_errors(tr, pools.cands, avail)
            ctx = context(pools, tr, train_idx, avail, 0)
            rgb, depth, alpha = render_views(tr, [ctx.candidates[j] for j in avail], pol.resolution)
            U, d, D = cached_model(args.weights, tr.device).predict(rgb, depth, alpha)
            score = view_scores(U, d, D, pol.score_iteration(ctx)).double().numpy()
            area = alpha.sum((1, 2)).double().numpy()
            per_pixel = (U * alpha).sum((1, 2)).double().numpy() / np.maximum(area, 1.0)
            row = {"object": tag, "views": k, "iterations": iters,
                   **{name: float(spearmanr(v, err).statistic) for name, v in
                      (("score", score), ("area", area), ("mean_u_per_pixel", per_pixel),
                       ("score_per_pixel", score / np.maximum(area, 1.0)))}}
            rows.append(row)
            print(f"{tag:8s} {k:2d} views {iters:5d} its: " +
                  "  ".join(f"{n} {row[n]:+.3f}" for n in ("score", "area", "mean_u_per_pixel", "score_per_pixel")),
                  flush=True)
    write_json(args.json, {"stages": STAGES, "weights": args.weights, "rows": rows})
    print(f"wrote {args.json}")
    finish()


if __name__ == "__main__":
    main()
