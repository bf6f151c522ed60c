"""How well each Auto3R score variant ranks views on procedural objects the model never saw.

    .venv/bin/python -m auto3r.research uq-data --out data/uq_diag --objects 12 --start 3000 --mode active
    .venv/bin/python bench/uq_variants.py --data data/uq_diag --json out/bench/uq_variants.json

Per snapshot (one reconstruction state, its held-out views), the Spearman correlation between a
variant's view score and the true view error (1 - SSIM), and how often its top-scored view is
one of the truly worst two. The in-domain counterpart of bench/uq_correlation.py (benchmark
objects): both splits of the data folder are used, so it must not hold objects the weights were
trained on (the shipped weights saw indices 0-33 and 1000-1011).
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True, help="folder(s) written by 'python -m auto3r.research uq-data', comma-separated")
    ap.add_argument("--weights", default=None, help="uncertainty-model weights (default: the shipped ones)")
    ap.add_argument("--json", default="out/bench/uq_variants.json")
    args = ap.parse_args()
    from auto3r.research import training as T
    from auto3r.core.fileio import atomic_write_text
    from auto3r.core.uncertainty.network import DEFAULT_WEIGHTS, load_model
    from auto3r.core.uncertainty.score import VARIANTS, view_scores
    weights = args.weights or os.path.relpath(DEFAULT_WEIGHTS)
    model = load_model(weights)
    scores, errs, groups, n_obj = {v: [] for v in VARIANTS}, [], [], 0
    for k, split in enumerate(("train", "val")):
        try:
            ds = T.load_dataset(args.data, split)
        except ValueError:
            continue                     # a split with no objects
        n_obj += ds["objects"]
        U, d = (m[:, 0] for m in T.predict_maps(model, ds))
        for v in VARIANTS:
            scores[v].append(view_scores(U, d, ds["dn"], 0.0, v, lam2=ds["lam2"][:, None, None]).numpy())
        errs.append(1 - ds["ssim"].numpy())
        groups.append(ds["group"].numpy() + k * 10**9)
    if not n_obj:
        raise SystemExit(f"no objects in {args.data}")
    err, grp = np.concatenate(errs), np.concatenate(groups)
    fmt = lambda x: "n/a" if x is None else f"{x:.3f}"  # noqa: E731
    rows = []
    print(f"{n_obj} objects, {len(np.unique(grp))} snapshots, {len(err)} views ({weights})")
    print(f"{'variant':16s} {'Spearman':>9s} {'top-2 hit':>10s}")
    for v in VARIANTS:
        rho, hit = T.within_snapshot_spearman(np.concatenate(scores[v]), err, grp)
        rows.append({"variant": v, "spearman_within": rho, "top2_hit": hit})
        print(f"{v:16s} {fmt(rho):>9s} {fmt(hit):>10s}")
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, json.dumps({"data": args.data, "weights": weights, "objects": n_obj,
                                       "snapshots": int(len(np.unique(grp))), "views": int(len(err)),
                                       "rows": rows}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
