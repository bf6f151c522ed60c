"""Per decision of real scans: how close does each Auto3R score variant's pick come to the oracle's?

    .venv/bin/python bench/uq_decisions.py --objects suzanne,duck,bunny --seeds 0,1,2 \
        --json out/bench/uq_decisions.json

Replays the `auto3r` policy's scans of bench/active.py (quick preset, same candidate cache, so the
same trajectories as its runs) and at every selection step scores all available candidates with
each variant of the score (full, no-depth-uq, no-depth-blend, depth2; all with the policy's
view-spacing factor) and with the truth (1 - SSIM of the current render against the ground truth,
times the same factor: the `oracle-error-spaced` diagnostic). Per decision and variant: the true
error of the variant's pick as a fraction of the oracle pick's (1 = the oracle's choice) and its
rank in the oracle's order (0 = the oracle's choice). Many paired decisions, so far less noise
than end-of-scan PSNR, which one different pick early on changes for all later steps.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from common import PRESETS, OracleError, capture_pools, run_pooled, write_json  # first: core.threads
import torch

VARIANTS = ("full", "no-depth-uq", "no-depth-blend", "depth2")


class Probe:
    """Picks like the `auto3r-paper` policy; records every variant's and the oracle's view of each step."""
    name = "auto3r-paper"

    def __init__(self, cands, weights=None):
        from auto3r.core.scan.policies.auto3r import Auto3RPaper
        self.cands, self.pol, self.rows = cands, Auto3RPaper(weights=weights), []

    @torch.no_grad()
    def score(self, ctx):
        from auto3r.core.uncertainty.score import view_scores
        pol, avail = self.pol, list(ctx.available)
        U, d, D = pol.maps(ctx, avail)
        it = pol.score_iteration(ctx)
        sp = pol.spacing_factor(ctx)
        truth = OracleError(self.cands).score(ctx) * sp
        order = np.argsort(-truth)
        best = int(order[0])
        row = {"step": ctx.step, "views": len(ctx.captured), "candidates": len(avail)}
        scores = {}
        for v in VARIANTS:
            s = view_scores(U, d, D, it, v).double().numpy() * sp
            k = int(np.argmax(s))
            scores[v] = s
            row[v] = {"pick": int(avail[k]), "error_ratio": float(truth[k] / truth[best]),
                      "oracle_rank": int(np.nonzero(order == k)[0][0])}
        row["oracle_pick"] = int(avail[best])
        self.rows.append(row)
        return scores["full"]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--objects", default="suzanne,duck,bunny")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--cache", default="out/bench/active/cache")
    ap.add_argument("--weights", default=None, help="uncertainty-model weights (default: shipped)")
    ap.add_argument("--json", default="out/bench/uq_decisions.json")
    args = ap.parse_args()
    out = Path(args.json)
    done = json.loads(out.read_text()) if out.exists() else {"runs": {}}
    for o in [x for x in args.objects.split(",") if x]:
        pools = capture_pools(o, PRESETS["quick"], Path(args.cache) / o)
        for seed in [int(s) for s in args.seeds.split(",")]:
            key = f"{o}/{seed}"
            if key in done["runs"]:
                continue
            probe = Probe(pools.cands, args.weights)
            res = run_pooled(pools, PRESETS["quick"], seed, probe)
            m = res.metrics
            done["runs"][key] = {"psnr_mean": m["psnr_mean"], "psnr_worst5": m["psnr_worst5"],
                                 "captured": res.captured, "decisions": probe.rows}
            write_json(out, done)
            print(f"{key}: PSNR {m['psnr_mean']:.2f}; " + "  ".join(
                f"{v} {np.mean([r[v]['error_ratio'] for r in probe.rows]):.3f}" for v in VARIANTS), flush=True)
    runs = list(done["runs"].values())
    rows = [r for run in runs for r in run["decisions"]]
    lines = [f"{len(rows)} decisions in {len(runs)} scans (auto3r trajectories). Paired with `full`: the mean "
             "of the per-scan mean difference, ± its standard error over scans; where the picks differ, "
             "how often full's pick has the larger true error.", "",
             "| variant | mean error ratio (1 = oracle) | oracle's pick | median oracle rank | "
             "full minus variant (error ratio) | picks differing | full's pick worse-rendered |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for v in VARIANTS:
        x = np.array([r[v]["error_ratio"] for r in rows])
        per_scan = np.array([np.mean([r["full"]["error_ratio"] - r[v]["error_ratio"] for r in run["decisions"]])
                             for run in runs])
        se = per_scan.std(ddof=1) / np.sqrt(len(per_scan)) if len(per_scan) > 1 else 0.0
        dif = [r for r in rows if r[v]["pick"] != r["full"]["pick"]]
        won = sum(r["full"]["error_ratio"] > r[v]["error_ratio"] for r in dif)
        lines.append(f"| {v} | {x.mean():.3f} | {np.mean([r[v]['oracle_rank'] == 0 for r in rows]):.0%} | "
                     f"{np.median([r[v]['oracle_rank'] for r in rows]):.0f} | {per_scan.mean():+.4f} ± {se:.4f} | "
                     f"{len(dif)} | {won} / {len(dif)} |")
    md = "\n".join(lines) + "\n"
    print(md)
    done["table"] = md
    write_json(out, done)


if __name__ == "__main__":
    main()
