"""How well does each view score predict the true view error? (issue 4's uncertainty quality)

    .venv/bin/python bench/uq_correlation.py --objects suzanne,duck,bunny --json out/bench/uq_corr.json

For each object (held out: the uncertainty networks are trained on procedural objects only) and
several scan stages (views trained on x iterations), every candidate view not trained on is
scored by each method and compared with its true error, 1 - mean SSIM of the render against the
ground-truth capture. Reports the Spearman rank correlation per object, stage and method, and
the mean over stages. Candidate pools come from bench/active.py's cache (rendered once).
"""
from __future__ import annotations

import argparse
from pathlib import Path
import time

import numpy as np

from common import (CORRELATION_STAGES as STAGES, PRESETS, capture_pools, context, expand_objects, finish,
                    object_tag, parse_auto3r_opts, policy_kwargs, trained_state, view_errors, write_json)

METHODS = ["auto3r", "auto3r-paper", "auto3r-seen", "auto3r-no-depth-uq", "auto3r-no-depth-blend", "auto3r-depth2",
           "fisherrf", "coverage"]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--objects", default="suzanne,duck,bunny",
                    help="names, mesh paths or groups: dev (suzanne,duck,bunny), holdout (bench/holdout_objects.py)")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache", default="out/bench/active/cache", help="bench/active.py's pool cache")
    ap.add_argument("--json", default="out/bench/uq_correlation.json")
    ap.add_argument("--weights", default=None, help="uncertainty model weights (default: shipped)")
    ap.add_argument("--tta", type=int, default=1, choices=(1, 2, 4),
                    help="the auto3r methods average the prediction over this many flips of each view")
    ap.add_argument("--auto3r-opt", action="append", default=[], metavar="KEY=VALUE",
                    help="an option of the auto3r methods (as bench/active.py), e.g. unseen_power=0.5")
    args = ap.parse_args()
    import torch
    from scipy.stats import spearmanr
    from auto3r.core.scan.policies import get_policy

    methods = [m for m in args.methods.split(",") if m]
    # the networks' view score itself: without the auto3r policy's view-spacing term
    opts = parse_auto3r_opts(args.auto3r_opt)
    pols = {m: get_policy(m, **policy_kwargs(m, args.weights, spacing_deg=0.0, **opts,
                                             **({"tta": args.tta} if args.tta > 1 else {}))) for m in methods}
    preset = PRESETS[args.preset]
    results = {"stages": STAGES, "methods": methods, "preset": args.preset, "objects": {}}
    t_all = time.perf_counter()
    for o in expand_objects(args.objects):
        tag = object_tag(o)
        pools = capture_pools(o, preset, Path(args.cache) / tag)
        per = []
        for k, iters in STAGES:
            tr, train_idx, avail = trained_state(pools, k, iters, args.seed)
            err = view_errors(tr, pools.cands, avail)
            row = {"views": k, "iterations": iters, "mean_true_ssim": float(1 - err.mean()), "spearman": {},
                   "ms_per_candidate": {}}
            for m, pol in pols.items():
                ctx = context(pools, tr, train_idx, avail, args.seed)
                t0 = time.perf_counter()
                s = np.asarray(pol.score(ctx), np.float64)
                row["ms_per_candidate"][m] = (time.perf_counter() - t0) * 1e3 / len(avail)
                row["spearman"][m] = float(spearmanr(s, err).statistic)
            per.append(row)
            print(f"{tag:8s} {k:2d} views {iters:5d} its (true SSIM {row['mean_true_ssim']:.3f}): " +
                  "  ".join(f"{m} {row['spearman'][m]:+.3f}" for m in methods), flush=True)
        mean = {m: float(np.mean([r["spearman"][m] for r in per])) for m in methods}
        results["objects"][tag] = {"stages": per, "mean_spearman": mean}
    results["mean_spearman"] = {m: float(np.mean([v["mean_spearman"][m] for v in results["objects"].values()]))
                                for m in methods}
    results["ms_per_candidate"] = {m: float(np.mean([r["ms_per_candidate"][m] for v in results["objects"].values()
                                                     for r in v["stages"]])) for m in methods}
    results["seconds"] = time.perf_counter() - t_all
    results["threads"] = torch.get_num_threads()
    results["tta"] = args.tta
    results["auto3r_options"] = opts
    lines = ["| Object | " + " | ".join(methods) + " |", "|---|" + "---:|" * len(methods)]
    for tag, v in results["objects"].items():
        lines.append(f"| {tag} | " + " | ".join(f"{v['mean_spearman'][m]:.3f}" for m in methods) + " |")
    lines.append("| **mean** | " + " | ".join(f"**{results['mean_spearman'][m]:.3f}**" for m in methods) + " |")
    lines.append("| ms/candidate | " + " | ".join(f"{results['ms_per_candidate'][m]:.1f}" for m in methods) + " |")
    md = ("Spearman correlation between each method's view score and the true view error (1 - SSIM), "
          f"mean over stages {STAGES} (views, iterations); preset {args.preset}, seed {args.seed}.\n\n" +
          "\n".join(lines) + "\n")
    results["table"] = md
    out = write_json(args.json, results)
    out.with_suffix(".md").write_text(md)
    print(md)
    print(f"wrote {out} and {out.with_suffix('.md')}")
    finish()


if __name__ == "__main__":
    main()
