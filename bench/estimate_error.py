# Run: .venv/bin/python bench/estimate_error.py --group "dev fixed 40=out/bench/fixed40" [--group ...] [--json FILE]
#      .venv/bin/python bench/estimate_error.py --measured "robot=out/bench/val_robot" [--measured ...] [--json FILE]
"""The scan's quality estimate against the true held-out PSNR, per group of benchmark runs.

``--measured`` groups hold runs whose estimate was measured on validation views (the default
where a capture is a Blender render): their own ``predicted_psnr_mean`` is read against the test
views' PSNR, at the final state and at every selection step; nothing is fitted.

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


def measured_table(groups: dict) -> list[dict]:
    """MAE and bias (estimate minus true) of the runs' measured estimate, per group."""
    out = []
    for name, dirs in groups.items():
        final, steps, n_val = [], [], set()
        for d in dirs.split(","):
            runs = Path(d) / "runs" if (Path(d) / "runs").is_dir() else Path(d)   # or a folder of run records
            for f in sorted(runs.glob("*.json")):
                r = json.loads(f.read_text())
                if r.get("estimate_source") != "validation":
                    continue
                n_val.add(r.get("validation_views"))
                final.append((r["predicted_psnr_mean"], r["psnr_mean"]))
                steps += [(s["predicted_psnr_mean"], s["psnr_mean"]) for s in r["steps"]
                          if s.get("predicted_psnr_mean") is not None and s.get("psnr_mean") is not None]
        if not final:
            raise SystemExit(f"--measured {name}: no run in {dirs} measured its estimate on validation views")
        err = np.array([p - t for p, t in final])
        st = np.array([p - t for p, t in steps])
        out.append({"group": name, "runs": len(final), "validation_views": sorted(n_val),
                    "mae": float(np.abs(err).mean()), "bias": float(err.mean()), "max": float(np.abs(err).max()),
                    "steps": len(st), "steps_mae": float(np.abs(st).mean()) if len(st) else None,
                    "steps_bias": float(st.mean()) if len(st) else None})
    return out


def _print_measured(rows: list[dict]) -> None:
    print("\nThe measured estimate (validation views)\n\n| group | runs | MAE dB | bias dB | largest dB | "
          "selection steps | steps: MAE / bias dB |\n|---|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        st = "-" if r["steps_mae"] is None else f"{r['steps_mae']:.2f} / {r['steps_bias']:+.2f}"
        print(f"| {r['group']} | {r['runs']} | {r['mae']:.2f} | {r['bias']:+.2f} | {r['max']:.2f} | {r['steps']} | "
              f"{st} |")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--group", action="append", default=[], metavar="NAME=DIR[,DIR]")
    ap.add_argument("--measured", action="append", default=[], metavar="NAME=DIR[,DIR]",
                    help="runs whose estimate was measured on validation views")
    ap.add_argument("--refit", default=None, metavar="NAME,NAME", help="fit on these groups' states too")
    ap.add_argument("--final-only", action="store_true", help="refit on the scans' final states only")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if not args.group and not args.measured:
        ap.error("give --group or --measured")
    if args.measured:
        measured = dict(_split(g, "--measured") for g in args.measured)
        report = {"measured_groups": measured, "measured": measured_table(measured)}
        _print_measured(report["measured"])
        if not args.group:
            _write(args.json, report)
            return
    groups, dirs_of = {}, {}
    for g in args.group:
        name, dirs = _split(g, "--group")
        missing = [d for d in dirs.split(",") if not (Path(d) / "runs").is_dir()]
        if missing:
            raise SystemExit(f"--group {name}: {', '.join(missing)} holds no bench/active.py runs")
        groups[name], dirs_of[name] = states(dirs.split(",")), dirs
    cal = Calibration.load()
    shipped = {"intercept": cal.intercept, **cal.coef}
    report = {**(report if args.measured else {}), "groups": dirs_of, "shipped": _table(shipped, groups, cal)}
    _print("The shipped calibration (final states)", report["shipped"])
    if args.refit:
        names = args.refit.split(",")
        unknown = [n for n in names if n not in groups]
        if unknown:
            raise SystemExit(f"--refit: unknown group(s) {', '.join(unknown)}")
        coef = fit([r for n in names for r in groups[n] if r["final"] or not args.final_only], SETS[WRITTEN])
        report["refit"] = {"on": names, "final_only": args.final_only, "coef": coef, "table": _table(coef, groups, cal)}
        _print(f"Refitted on {', '.join(names)}", report["refit"]["table"])
    _write(args.json, report)


def _split(g: str, flag: str) -> tuple[str, str]:
    name, sep, dirs = g.partition("=")
    if not sep or not dirs:
        raise SystemExit(f"{flag} {g!r}: expected NAME=DIR[,DIR]")
    return name, dirs


def _write(path, report: dict) -> None:
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, json.dumps(report, indent=1))
        print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
