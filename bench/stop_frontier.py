"""How many views does a scan need? The stop rule's frontier, from replays of finished scans.

    .venv/bin/python bench/stop_frontier.py --runs out/bench/cal_quick --objects dev --seeds 0-2 \
        --views 10,12,14,16,18,20 --json out/bench/stop_frontier.json

Each finished 20-view run of bench/active.py (``--runs`` holds its runs/ and its pools' cache/)
is replayed on the same pools with the same seed and schedule, taking its views in its order,
but adding no view after the first ``k`` (as a scan the stop rule ends at ``k`` views: the rest
of the training budget still runs on them). The final held-out PSNR against ``k`` is the most
that any stop rule can reach on that run: stopping at ``k`` costs exactly this much. Then every
stop rule is scored offline on the run's own recorded steps (the estimate's features at each
selection step, the shipped calibration applied): where it stops, the PSNR of that ``k``
(interpolated between the replayed ``k``), against the 20-view replay. Prints tables, writes JSON.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
import time

import numpy as np

from common import PRESETS, expand_objects, finish, load_pools, object_tag, parse_seeds, run_pooled, write_json


class Replayed:
    """A policy that takes a recorded run's views in its order (diagnostic only)."""
    name = "replayed"

    def __init__(self, order):
        self.order = list(order)

    def score(self, ctx):
        want = self.order[len(ctx.captured)]
        return np.where(ctx.available == want, 1.0, 0.0)


def replay(pools, preset: dict, rec: dict, k: int) -> dict:
    """Final metrics of ``rec``'s run with no view added after the first ``k``."""
    import auto3r.core.scan.loop as loop
    original = loop.stop_reason
    loop.stop_reason = lambda config, steps: (f"frontier: {k} views" if steps[-1]["views"] >= k else None)
    if rec.get("plan"):
        raise SystemExit(f"{rec['object']} seed {rec['seed']}: its run chose from the plan and the candidates; "
                         "replay a run made with --scan-opt plan=0")
    try:
        t0 = time.perf_counter()
        res = run_pooled(pools, preset, rec["seed"], Replayed(rec["captured"]), estimate=False, eval_each_step=False)
    finally:
        loop.stop_reason = original
    m = res.metrics
    if res.captured != rec["captured"][:k]:
        raise SystemExit(f"{rec['object']} seed {rec['seed']}: the replay took other views than the run")
    return {"k": k, "views": m["views"], "psnr_mean": m["psnr_mean"], "psnr_worst5": m["psnr_worst5"],
            "ssim_mean": m["ssim_mean"], "gaussians": m["gaussians"], "seconds": time.perf_counter() - t0}


def predicted(rec: dict, resolution: int) -> list[tuple[int, float, float]]:
    """(views, fraction of the budget trained, predicted PSNR) at each of ``rec``'s selection steps,
    from its recorded features and the shipped calibration."""
    from auto3r.core.uncertainty.estimate import Calibration, features
    cal = Calibration.load()
    out = []
    for s in rec["steps"]:
        if s.get("predicted_log10_u") is None:
            continue
        out.append((s["views"], s["iteration"], cal.psnr(features(s, resolution, s["views"]))))
    return out


# stop rules on the recorded steps: name -> f(steps [(views, iteration, predicted)], budget views,
# iterations) -> views at the stop (the budget when it never fires)
def gain_rule(threshold: float):
    """The shipped --stop-gain (core.scan.loop.stop_reason), applied step by step."""
    def rule(steps, budget, iterations):
        from auto3r.core.scan import ScanConfig
        from auto3r.core.scan.loop import stop_reason
        config = ScanConfig(views=budget, stop_gain=threshold)
        recs = [{"views": v, "predicted_psnr_mean": p} for v, _, p in steps]
        return next((recs[j - 1]["views"] for j in range(1, len(recs) + 1) if stop_reason(config, recs[:j])), budget)
    rule.__name__ = f"gain<{threshold:g}"
    return rule


def rate_rule(threshold: float):
    """Predicted PSNR gained per view, per fraction of the training budget trained meanwhile
    removed: the gain the training would have brought without the views is the recent slope of
    predicted PSNR against iterations times the iterations between two views (a bench idea)."""
    def rule(steps, budget, iterations):
        p = np.array([s[2] for s in steps])
        it = np.array([s[1] for s in steps], float)
        for j in range(4, len(steps)):
            if steps[j][0] < (budget + 1) // 2:
                continue
            per_view = (p[j] - p[j - 2]) / 2
            if per_view < threshold * (1.0 - it[j] / iterations):
                return steps[j][0]
        return budget
    rule.__name__ = f"rate<{threshold:g}"
    return rule


RULES = [gain_rule(g) for g in (0.2, 0.3, 0.5)] + [rate_rule(r) for r in (0.5, 1.0)]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", default="out/bench/cal_quick", help="a bench/active.py --out folder (runs/, cache/)")
    ap.add_argument("--preset", default="quick", choices=sorted(PRESETS))
    ap.add_argument("--objects", default="dev")
    ap.add_argument("--policy", default="auto3r")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--views", default="10,12,14,16,18,20", help="the k to replay (the budget is always added)")
    ap.add_argument("--json", default="out/bench/stop_frontier.json")
    args = ap.parse_args()
    root, preset = Path(args.runs), PRESETS[args.preset]
    budget = preset["final_views"]
    ks = sorted({int(k) for k in args.views.split(",") if k} | {budget})
    seeds = parse_seeds(args.seeds)
    out = Path(args.json)
    results = json.loads(out.read_text()) if out.exists() else {}
    results.setdefault("runs", {})
    for o in expand_objects(args.objects):
        tag = object_tag(o)
        pools = None
        for seed in seeds:
            f = root / "runs" / f"{tag}_{args.policy}_{seed}_{args.preset}.json"
            if not f.exists():
                print(f"no run {f}: skipped", flush=True)
                continue
            rec = json.loads(f.read_text())
            key = f"{tag}_{args.policy}_{seed}"
            r = results["runs"].setdefault(key, {"object": tag, "seed": seed, "run_psnr": rec["psnr_mean"],
                                                 "frontier": {}})
            r["steps"] = predicted(rec, preset["resolution"])
            for k in ks:
                if str(k) in r["frontier"]:
                    continue
                pools = pools or load_pools(root / "cache" / tag)
                r["frontier"][str(k)] = replay(pools, preset, rec, k)
                write_json(out, results)           # resumable: one replay at a time
                fr = r["frontier"][str(k)]
                print(f"{key}: {k:2d} views -> PSNR {fr['psnr_mean']:.2f} ({fr['seconds']:.0f} s)", flush=True)
    runs = list(results["runs"].values())
    if not runs:
        finish()
        return
    print(f"\nfinal held-out PSNR minus the {budget}-view replay's, when no view is added after k (mean ± s.e.):")
    print("| object | runs | " + " | ".join(f"k={k}" for k in ks) + " |\n|---|---:|" + "---:|" * len(ks))
    for tag in sorted({r["object"] for r in runs}) + ["all"]:
        rs = [r for r in runs if tag in ("all", r["object"])]
        cells = []
        for k in ks:
            d = np.array([r["frontier"][str(k)]["psnr_mean"] - r["frontier"][str(budget)]["psnr_mean"] for r in rs])
            cells.append(f"{d.mean():+.2f} ± {d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else 0:.2f}")
        print(f"| {tag} | {len(rs)} | " + " | ".join(cells) + " |")
    print("\nstop rules on the recorded steps (views at the stop; PSNR interpolated on the frontier):")
    print("| rule | views | fewer views | d PSNR (stop - budget) | within 0.5 dB |\n|---|---:|---:|---:|---:|")
    table = {}

    def oracle(r):     # the fewest replayed views within 0.5 dB of the budget's (no rule can do better)
        ref = r["frontier"][str(budget)]["psnr_mean"]
        return min(int(x) for x, f in r["frontier"].items() if f["psnr_mean"] >= ref - 0.5)
    oracle.__name__ = "oracle (true final PSNR)"
    for rule in [oracle] + RULES:
        v, d = [], []
        for r in runs:
            k = oracle(r) if rule is oracle else rule(r["steps"], budget, preset["iterations"])
            xs = [int(x) for x in sorted(r["frontier"], key=int)]
            ys = [r["frontier"][str(x)]["psnr_mean"] for x in xs]
            v.append(k)
            d.append(float(np.interp(k, xs, ys)) - r["frontier"][str(budget)]["psnr_mean"])
        v, d = np.array(v), np.array(d)
        table[rule.__name__] = {"views": float(v.mean()), "fewer": float(1 - v.mean() / budget),
                                "d_psnr": float(d.mean()), "within": float(np.mean(d >= -0.5))}
        print(f"| {rule.__name__} | {v.mean():.1f} | {100 * (1 - v.mean() / budget):.0f} % | {d.mean():+.2f} ± "
              f"{d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else 0:.2f} | {np.mean(d >= -0.5) * 100:.0f} % |")
    results["rules"] = table
    print(f"wrote {write_json(out, results)}")
    finish()


if __name__ == "__main__":
    main()
