"""Calibrate the scan's quality estimate: predicted against true held-out PSNR.

    .venv/bin/python bench/uq_calibration.py --runs out/bench/cal_quick,out/bench/cal_standard \
        --write core/weights/auto3r_uq_calibration.json --json out/bench/uq_calibration.json

Reads bench/active.py's cached runs (every selection step records the probes' mean log10 U,
core/uncertainty/estimate.py, and the true held-out PSNR of the same state; the final state
too) and fits PSNR = a + b * log10 U + c * log2(resolution / 64) by least squares on the
development objects' runs. Reports, per object, the mean absolute error and the Pearson
correlation of predicted against true PSNR over all states, in-sample and leave-one-object-out
(the fit without that object: how the estimate does on an object it was not fitted on).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from common import write_json

DEV_OBJECTS = ("suzanne", "duck", "bunny")


def states(run_dirs) -> list[dict]:
    """One row per scan state: object, policy, seed, resolution, views, log10 U, true PSNR, final?"""
    rows = []
    for d in run_dirs:
        d = Path(d)
        meta = json.loads((d / "results.json").read_text()) if (d / "results.json").exists() else {}
        for f in sorted((d / "runs").glob("*.json")):
            r = json.loads(f.read_text())
            res = r.get("resolution") or meta.get("settings", {}).get("resolution") or _preset_res(f.stem)
            pts = [(s, False) for s in r["steps"]] + [({**r, "views": r["final"]["views"]}, True)]
            for s, final in pts:
                if s.get("predicted_log10_u") is None or s.get("psnr_mean") is None:
                    continue
                rows.append({"object": r["object"], "policy": r["policy"], "seed": r["seed"], "resolution": res,
                             "views": s["views"], "log10_u": s["predicted_log10_u"], "psnr": s["psnr_mean"],
                             "final": final, "run": str(f)})
    return rows


def _preset_res(stem: str) -> int:
    from common import PRESETS
    return PRESETS[stem.rsplit("_", 1)[-1]]["resolution"]


def fit(rows) -> np.ndarray:
    X = np.array([[1.0, r["log10_u"], np.log2(r["resolution"] / 64)] for r in rows])
    y = np.array([r["psnr"] for r in rows])
    if len({r["resolution"] for r in rows}) < 2:
        coef, *_ = np.linalg.lstsq(X[:, :2], y, rcond=None)
        return np.array([coef[0], coef[1], 0.0])
    coef, *_ = np.linalg.lstsq(X, y, rcond=None)
    return coef


def predict(coef, rows) -> np.ndarray:
    return np.array([coef[0] + coef[1] * r["log10_u"] + coef[2] * np.log2(r["resolution"] / 64) for r in rows])


def scores(pred, rows) -> dict:
    y = np.array([r["psnr"] for r in rows])
    fin = np.array([r["final"] for r in rows])
    return {"states": len(rows), "mae_db": float(np.abs(pred - y).mean()),
            "bias_db": float((pred - y).mean()),
            "pearson": float(np.corrcoef(pred, y)[0, 1]) if len(rows) > 2 else None,
            "final_mae_db": float(np.abs(pred[fin] - y[fin]).mean()) if fin.any() else None,
            "final_states": int(fin.sum())}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", required=True, help="comma-separated bench/active.py --out folders")
    ap.add_argument("--objects", default=",".join(DEV_OBJECTS), help="the objects the fit uses")
    ap.add_argument("--write", default=None, help="write the calibration file here")
    ap.add_argument("--weights", default=None, help="the weights the runs used (default: the shipped ones)")
    ap.add_argument("--json", default="out/bench/uq_calibration.json")
    args = ap.parse_args()
    from auto3r.core.uncertainty.estimate import Calibration, weights_sha
    objects = [o for o in args.objects.split(",") if o]
    rows = [r for r in states(args.runs.split(",")) if r["object"] in objects]
    if not rows:
        raise SystemExit(f"no runs with quality estimates of {objects} in {args.runs}")
    coef = fit(rows)
    report = {"coef": coef.tolist(), "runs": args.runs, "objects": {}, "all": scores(predict(coef, rows), rows)}
    print(f"PSNR = {coef[0]:.3f} + {coef[1]:.3f} log10 U + {coef[2]:.3f} log2(res/64)   ({len(rows)} states)")
    print("\n| object | resolution | states | MAE dB | bias dB | Pearson | final MAE dB | LOO MAE dB | LOO Pearson | LOO final MAE dB |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for o in objects:
        for res in sorted({r["resolution"] for r in rows if r["object"] == o}):
            sub = [r for r in rows if r["object"] == o and r["resolution"] == res]
            rest = [r for r in rows if r["object"] != o]
            ins = scores(predict(coef, sub), sub)
            loo = scores(predict(fit(rest), sub), sub) if rest else None
            report["objects"][f"{o}@{res}"] = {"in_sample": ins, "leave_one_out": loo}
            lo = loo or {}
            f = lambda v: "-" if v is None else f"{v:.2f}"
            print(f"| {o} | {res} | {ins['states']} | {ins['mae_db']:.2f} | {ins['bias_db']:+.2f} | {f(ins['pearson'])} | "
                  f"{f(ins['final_mae_db'])} | {f(lo.get('mae_db'))} | {f(lo.get('pearson'))} | {f(lo.get('final_mae_db'))} |")
    if args.write:
        cal = Calibration(float(coef[0]), float(coef[1]), float(coef[2]), weights_sha(args.weights),
                          f"bench/uq_calibration.py: {len(rows)} scan states of {', '.join(objects)} ({args.runs})")
        print(f"wrote {cal.save(args.write)}")
    print(f"wrote {write_json(args.json, report)}")


if __name__ == "__main__":
    main()
