# Run: .venv/bin/python bench/estimate_error.py --group "dev fixed 40=out/bench/fixed40" [--group ...] [--json FILE]
"""The scan's quality estimate against the true held-out PSNR, per group of benchmark runs.

Each group is a bench/active.py --out folder (or several, comma-separated). For the final state
of every run (what metrics.json reports) it predicts the held-out PSNR with the shipped
calibration (core/weights/estimate_uq_calibration.json) and prints the mean absolute error and
the bias (predicted minus true), with whether the calibration's domain covers the group (layout,
resolution, view budget). ``--refit GROUPS`` also fits the calibration's features on those
groups' states (every selection step and the final one) and reports it on every group, so a
refit is judged on groups it was not fitted on (``--final-only``: fitted on the final states alone).
The selection steps' error is shown beside the final states': a stop rule reads those.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from auto3r.core.fileio import atomic_write_text  # noqa: E402
from auto3r.core.uncertainty.estimate import Calibration  # noqa: E402
from auto3r.research.calibration import SETS, WRITTEN, fit, predict, states  # noqa: E402


def _table(coef: dict, groups: dict, cal: Calibration) -> list[dict]:
    out = []
    for name, rows in groups.items():
        final = [r for r in rows if r["final"]]
        if not final:
            continue
        p, t = predict(coef, final), np.array([r["psnr"] for r in final])
        r0 = final[0]
        steps = [r for r in rows if not r["final"]]   # the selection steps (what a stop rule reads)
        steps_mae = float(np.abs(predict(coef, steps) - np.array([r["psnr"] for r in steps])).mean()) if steps else None
        out.append({"group": name, "runs": len(final), "mae": float(np.abs(p - t).mean()), "steps_mae": steps_mae,
                    "bias": float((p - t).mean()), "layout": r0["layout"], "resolution": r0["resolution"],
                    "views": r0["budget"], "rough": cal.covers(r0["layout"], r0["resolution"], r0["budget"])})
    return out


def _print(title: str, rows: list[dict]) -> None:
    print(f"\n{title}\n\n| group | runs | MAE dB | bias dB | selection steps: MAE dB | calibrated for it |\n"
          "|---|---:|---:|---:|---:|---|")
    for r in rows:
        st = "-" if r["steps_mae"] is None else f"{r['steps_mae']:.2f}"
        print(f"| {r['group']} | {r['runs']} | {r['mae']:.2f} | {r['bias']:+.2f} | {st} | "
              f"{'no: ' + r['rough'] if r['rough'] else 'yes'} |")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--group", action="append", required=True, metavar="NAME=DIR[,DIR]")
    ap.add_argument("--refit", default=None, metavar="NAME,NAME", help="fit on these groups' states too")
    ap.add_argument("--final-only", action="store_true", help="refit on the scans' final states only")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    groups, dirs_of = {}, {}
    for g in args.group:
        name, sep, dirs = g.partition("=")
        if not sep or not dirs:
            raise SystemExit(f"--group {g!r}: expected NAME=DIR[,DIR]")
        missing = [d for d in dirs.split(",") if not (Path(d) / "runs").is_dir()]
        if missing:
            raise SystemExit(f"--group {name}: {', '.join(missing)} holds no bench/active.py runs")
        groups[name], dirs_of[name] = states(dirs.split(",")), dirs
    cal = Calibration.load()
    shipped = {"intercept": cal.intercept, **cal.coef}
    report = {"groups": dirs_of, "shipped": _table(shipped, groups, cal)}
    _print("The shipped calibration (final states)", report["shipped"])
    if args.refit:
        names = args.refit.split(",")
        unknown = [n for n in names if n not in groups]
        if unknown:
            raise SystemExit(f"--refit: unknown group(s) {', '.join(unknown)}")
        coef = fit([r for n in names for r in groups[n] if r["final"] or not args.final_only], SETS[WRITTEN])
        report["refit"] = {"on": names, "final_only": args.final_only, "coef": coef, "table": _table(coef, groups, cal)}
        _print(f"Refitted on {', '.join(names)}", report["refit"]["table"])
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(args.json, json.dumps(report, indent=1))
        print(f"\nwrote {args.json}")


if __name__ == "__main__":
    main()
