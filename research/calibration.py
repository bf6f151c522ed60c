"""Calibrate the scan's quality estimate: predicted against true held-out PSNR.

    .venv/bin/python -m auto3r.research calibrate --runs out/bench/cal_quick,out/bench/cal_standard \
        --write core/weights/estimate_uq_calibration.json --json out/bench/uq_calibration.json

Reads bench/active.py's cached runs (every selection step records the estimate's features,
core/uncertainty/estimate.py: the probes' mean log10 U, the training views' measured PSNR and
predicted log10 U, and the true held-out PSNR of the same state; the final state too) and fits
the linear calibration by least squares on the development objects' runs. Reports, per object,
the mean absolute error and the Pearson correlation of predicted against true PSNR over all
states, in-sample and leave-one-object-out (the fit without that object: how the estimate does
on an object it was not fitted on), for each feature set (``SETS``); writes the ``views`` one.

``--stop DIR:BUDGET_DIR`` pairs the runs of a stop-rule benchmark (bench/active.py --scan-opt
stop_gain=G --out DIR) with the same object, policy and seed's full-budget runs: views used and
final held-out PSNR against the fixed budget's.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from ..core.fileio import atomic_write_text

DEV_OBJECTS = ("suzanne", "duck", "bunny")
SETS = {"probes": ("log10_u", "log2_res"), "full": ("log10_u", "log2_res", "train_psnr", "train_log10_u"),
        # + the view count and the layout (fitted on scans of 8-40 views, sphere and robot): the shipped set
        "views": ("log10_u", "log2_res", "train_psnr", "train_log10_u", "log2_views", "train_psnr_log2_views",
                  "robot", "hemisphere")}
WRITTEN = "views"


def scan_states(d: Path) -> list[dict]:
    """The states of one scan folder (metrics.json: bench/presets.py's scans, any auto3r scan)."""
    m = json.loads((d / "metrics.json").read_text())
    obj = Path(str(m.get("object", d.name))).stem.lower() if m.get("object") else d.name
    c = m.get("config", {})
    rows = []
    for s, final in [(s, False) for s in m.get("steps", [])] + [(m, True)]:
        if s.get("predicted_log10_u") is None or s.get("psnr_mean") is None:
            continue
        rows.append({"object": obj, "policy": c.get("policy"), "seed": c.get("seed"), "resolution": c["resolution"],
                     "layout": c.get("layout", "sphere"), "views": s["views"], "budget": m["views"],
                     **_feats(s, c["resolution"], s["views"], c.get("layout", "sphere")), "psnr": s["psnr_mean"], "final": final,
                     "run": str(d)})
    return rows


def states(run_dirs) -> list[dict]:
    """One row per scan state: object, policy, seed, resolution, views, log10 U, true PSNR, final?
    ``run_dirs``: bench/active.py --out folders, or folders of scan folders (bench/presets.py)."""
    rows = []
    for d in run_dirs:
        d = Path(d)
        if not (d / "runs").is_dir():
            for m in sorted(d.glob("*/metrics.json")):
                rows += scan_states(m.parent)
            continue
        meta = json.loads((d / "results.json").read_text()) if (d / "results.json").exists() else {}
        for f in sorted((d / "runs").glob("*.json")):
            r = json.loads(f.read_text())
            res = r.get("resolution") or meta.get("settings", {}).get("resolution") or _preset_res(f.stem)
            layout = meta.get("settings", {}).get("layout", "sphere")
            pts = [(s, False) for s in r["steps"]] + [({**r, "views": r["final"]["views"]}, True)]
            for s, final in pts:
                if s.get("predicted_log10_u") is None or s.get("psnr_mean") is None:
                    continue
                if s.get("train_psnr") is None:
                    continue
                rows.append({"object": r["object"], "policy": r["policy"], "seed": r["seed"], "resolution": res,
                             "layout": layout, "views": s["views"], "budget": r["final"]["views"], **_feats(s, res, s["views"], layout),
                             "psnr": s["psnr_mean"], "final": final, "run": str(f)})
    return rows


def _feats(s: dict, resolution: int, views: int, layout: str) -> dict:
    from auto3r.core.uncertainty.estimate import features
    return features(s, resolution, views, layout)


def _preset_res(stem: str) -> int:
    from common import PRESETS
    return PRESETS[stem.rsplit("_", 1)[-1]]["resolution"]


def _X(rows, names) -> np.ndarray:
    return np.array([[1.0] + [float(r[k]) for k in names] for r in rows])


def fit(rows, names) -> np.ndarray:
    """Least-squares coefficients (intercept first); a term only where the rows vary in it (a
    resolution term only with two resolutions, a layout's only with scans of it)."""
    names = [k for k in names if len({r[k] for r in rows}) > 1]
    coef, *_ = np.linalg.lstsq(_X(rows, names), np.array([r["psnr"] for r in rows]), rcond=None)
    return dict(zip(["intercept", *names], coef.tolist()))


def predict(coef: dict, rows) -> np.ndarray:
    return np.array([coef["intercept"] + sum(w * float(r[k]) for k, w in coef.items() if k != "intercept")
                     for r in rows])


def scores(pred, rows) -> dict:
    y = np.array([r["psnr"] for r in rows])
    fin = np.array([r["final"] for r in rows])
    return {"states": len(rows), "mae_db": float(np.abs(pred - y).mean()),
            "bias_db": float((pred - y).mean()),
            "pearson": float(np.corrcoef(pred, y)[0, 1]) if len(rows) > 2 else None,
            "final_mae_db": float(np.abs(pred[fin] - y[fin]).mean()) if fin.any() else None,
            "final_states": int(fin.sum())}


def stop_table(stop_dir: Path, budget_dir: Path) -> dict:
    """The stop-rule runs against the same (object, policy, seed) run with the whole view budget."""
    pairs = []
    for f in sorted((stop_dir / "runs").glob("*.json")):
        ref = budget_dir / "runs" / f.name
        if not ref.exists():
            continue
        s, b = json.loads(f.read_text()), json.loads(ref.read_text())
        pairs.append({"object": s["object"], "seed": s["seed"], "policy": s["policy"],
                      "views": s["final"]["views"], "budget_views": b["final"]["views"],
                      "psnr": s["psnr_mean"], "budget_psnr": b["psnr_mean"], "stopped": s.get("stopped_early"),
                      "seconds": s["seconds"], "budget_seconds": b["seconds"]})
    if not pairs:
        raise SystemExit(f"no run of {stop_dir} has a full-budget twin in {budget_dir}")
    out = {"pairs": pairs, "objects": {}}
    print(f"\nStop rule ({stop_dir}) against the full budget ({budget_dir}):\n")
    print("| object | runs | views (budget) | fewer views | PSNR | budget PSNR | d PSNR (stop - budget) | seconds (budget) |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for o in sorted({p["object"] for p in pairs}) + ["all"]:
        ps = [p for p in pairs if o in ("all", p["object"])]
        v, bv = np.mean([p["views"] for p in ps]), np.mean([p["budget_views"] for p in ps])
        d = np.array([p["psnr"] - p["budget_psnr"] for p in ps])
        se = d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else 0.0
        row = {"runs": len(ps), "views": float(v), "budget_views": float(bv), "fewer_views": float(1 - v / bv),
               "psnr": float(np.mean([p["psnr"] for p in ps])), "budget_psnr": float(np.mean([p["budget_psnr"] for p in ps])),
               "d_psnr": float(d.mean()), "d_psnr_se": float(se),
               "seconds": float(np.mean([p["seconds"] for p in ps])),
               "budget_seconds": float(np.mean([p["budget_seconds"] for p in ps]))}
        out["objects"][o] = row
        print(f"| {o} | {row['runs']} | {v:.1f} ({bv:.0f}) | {100 * row['fewer_views']:.0f} % | {row['psnr']:.2f} | "
              f"{row['budget_psnr']:.2f} | {row['d_psnr']:+.2f} ± {se:.2f} | {row['seconds']:.0f} ({row['budget_seconds']:.0f}) |")
    return out


def domain(rows) -> dict:
    """The cases a fit on ``rows`` saw: the stop rule trusts the estimate only there."""
    res = [r["resolution"] for r in rows]
    out = {"layouts": sorted({r.get("layout", "sphere") for r in rows}), "resolutions": [min(res), max(res)]}
    budgets = [r["budget"] for r in rows if "budget" in r]     # the scans' view budgets, not their states'
    return {**out, "views": [min(budgets), max(budgets)]} if budgets else out


def write_json(path, obj) -> Path:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_text(path, json.dumps(obj, indent=1))


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m auto3r.research calibrate", description=__doc__.split("\n")[0])
    ap.add_argument("--runs", required=True, help="comma-separated bench/active.py --out folders")
    ap.add_argument("--objects", default=",".join(DEV_OBJECTS), help="the objects the fit uses")
    ap.add_argument("--write", default=None, help="write the calibration file here")
    ap.add_argument("--weights", default=None, help="the weights the runs used (default: the shipped ones)")
    ap.add_argument("--json", default="out/bench/uq_calibration.json")
    ap.add_argument("--stop", action="append", default=[], metavar="DIR:BUDGET_DIR",
                    help="also compare a stop-rule benchmark's runs with the full-budget runs")
    args = ap.parse_args(argv)
    from ..core.uncertainty.estimate import Calibration, weights_sha
    objects = [o for o in args.objects.split(",") if o]
    rows = [r for r in states(args.runs.split(",")) if r["object"] in objects]
    if not rows:
        raise SystemExit(f"no runs with quality estimates of {objects} in {args.runs}")
    report = {"runs": args.runs, "sets": {}}
    f = lambda v: "-" if v is None else f"{v:.2f}"
    for set_name, names in SETS.items():
        coef = fit(rows, names)
        rep = {"coef": coef, "all": scores(predict(coef, rows), rows), "objects": {}}
        print(f"\n{set_name}: PSNR = " + " + ".join(f"{w:.3f} {k}" for k, w in coef.items()) + f"   ({len(rows)} states)")
        print("\n| object | resolution | states | MAE dB | bias dB | Pearson | final MAE dB | LOO MAE dB | LOO Pearson | LOO final MAE dB |")
        print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
        for o in objects:
            rest = [r for r in rows if r["object"] != o]
            loo_coef = fit(rest, names) if rest else None
            for res in sorted({r["resolution"] for r in rows if r["object"] == o}):
                sub = [r for r in rows if r["object"] == o and r["resolution"] == res]
                ins = scores(predict(coef, sub), sub)
                lo = scores(predict(loo_coef, sub), sub) if loo_coef else {}
                rep["objects"][f"{o}@{res}"] = {"in_sample": ins, "leave_one_out": lo or None}
                print(f"| {o} | {res} | {ins['states']} | {ins['mae_db']:.2f} | {ins['bias_db']:+.2f} | {f(ins['pearson'])} | "
                      f"{f(ins['final_mae_db'])} | {f(lo.get('mae_db'))} | {f(lo.get('pearson'))} | {f(lo.get('final_mae_db'))} |")
        report["sets"][set_name] = rep
    coef = report["sets"][WRITTEN]["coef"]
    for spec in args.stop:
        s, _, b = spec.partition(":")
        report.setdefault("stop", {})[s] = stop_table(Path(s), Path(b or args.runs.split(",")[0]))
    if args.write:
        cal = Calibration(coef["intercept"], {k: w for k, w in coef.items() if k != "intercept"},
                          weights_sha(args.weights),
                          f"research/calibration.py: {len(rows)} scan states of {', '.join(objects)} ({args.runs})",
                          domain(rows))
        print(f"wrote {cal.save(args.write)}")
    print(f"wrote {write_json(args.json, report)}")
