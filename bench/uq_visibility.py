"""Per decision of real scans: do per-surface-point visibility and photo consistency rank
candidates better than the network alone, than the view-level coverage angle, or combined?

    .venv/bin/python bench/uq_visibility.py --preset standard --objects suzanne,duck,bunny \
        --seeds 0,1,2 --cache out/bench/std_fv/cache --json out/bench/uq_visibility.json

Replays the `auto3r` policy's scans (the preset's pools, `first_view=-1` as bench/active.py's
fair pairing) and at every selection step records, for every available candidate: the true
error (1 - SSIM of its current render, the oracle), the view-spacing factor, the network's score
(full and colour-only) and, from core/uncertainty/visibility.py, each pixel's angle to the
nearest captured ray that sees its surface point, and the photo-consistency terms (``pc_*``:
the render against the captured images reprojected into it; ``--full-res`` also at the
capture size). The variants are then scored offline on the
stored rows (``--report`` only: no scan), per decision: the true spaced error of each variant's
spaced pick as a fraction of the spaced oracle's (1 = the oracle's pick), and the Spearman
correlation of the unspaced score with the true error (the view-score correlation of
bench/uq_correlation.py, here on the scan's own states).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from common import PRESETS, OracleError, capture_pools, run_pooled, write_json  # first: core.threads
import torch

SIGMAS = (10.0, 20.0, 30.0)


class Probe:
    """Picks like the `auto3r-paper` policy; records the raw per-candidate signals of each step
    (``unseen*`` as the `auto3r-seen` policy computes it, with ``unseen_deg`` 10, 20, 30)."""
    name = "auto3r-paper"

    def __init__(self, cands, radius: float, weights=None, full_res: bool = False):
        from auto3r.core.scan.policies.auto3r import Auto3RPaper
        self.cands, self.radius, self.pol, self.rows = cands, radius, Auto3RPaper(weights=weights), []
        self.full_res = full_res

    @torch.no_grad()
    def score(self, ctx):
        from auto3r.core.uncertainty.network import cached_model
        from auto3r.core.uncertainty.renders import render_views
        from auto3r.core.uncertainty.score import view_scores
        from auto3r.core.uncertainty.visibility import observed_angle, unseen_fraction, unseen_weight
        pol, avail, tr = self.pol, list(ctx.available), ctx.trainer
        cams = [ctx.candidates[j] for j in avail]
        rgb, dep, alp = render_views(tr, cams, pol.resolution)
        U, d, D = cached_model(pol.weights, tr.device).predict(rgb, dep, alp, batch=pol.batch)
        it = pol.score_iteration(ctx)
        tcams = [ctx.candidates[j] for j in ctx.captured]
        _, tdep, talp = render_views(tr, tcams, pol.resolution)
        ang = observed_angle([c.scaled_long_side(pol.resolution) for c in cams], dep, alp,
                             [c.scaled_long_side(pol.resolution) for c in tcams], tdep, talp, self.radius)
        fg = (alp > 0.5).double()
        row_pc = photo_rows(tr, cams, rgb, dep, alp, pol.resolution, self.radius, U)
        if self.full_res:                         # the photo-consistency error at the capture size too
            full = max(cams[0].width, cams[0].height)
            if full != pol.resolution:
                from auto3r.core.uncertainty.visibility import photo_error
                frgb, fdep, falp = render_views(tr, cams, full)
                tcams, timg = tr.targets_at(full)
                _, tdep2, talp2 = render_views(tr, tcams, 0)
                e, _ = photo_error([c.scaled_long_side(full) for c in cams], frgb, fdep, falp, tcams, tdep2, talp2,
                                   timg, self.radius)
                row_pc["pc_dssim_full"] = e.mean((1, 2)).tolist()
        row = {"step": ctx.step, "views": len(ctx.captured), "avail": [int(j) for j in avail],
               "truth": OracleError(self.cands).score(ctx).tolist(),
               "spacing": pol.spacing_factor(ctx).tolist(),
               "full": view_scores(U, d, D, it, "full").double().tolist(),
               "colour": U.double().mean((1, 2)).tolist(), "fg": fg.mean((1, 2)).tolist()}
        for s in SIGMAS:
            row[f"unseen{s:g}"] = unseen_fraction(ang, alp, s).tolist()   # what the auto3r-seen policy uses
            row[f"u_unseen{s:g}"] = (U.double() * unseen_weight(ang, s) * alp).mean((1, 2)).tolist()
        row.update(row_pc)
        row["u_seen"] = (U.double() * (ang < 0.5).double() * alp).mean((1, 2)).tolist()
        self.rows.append(row)
        return np.asarray(row["full"]) * np.asarray(row["spacing"])


def photo_rows(tr, cams, rgb, dep, alp, res, radius, U) -> dict:
    """Photo-consistency of each candidate's render with the captured images reprojected into it
    (core/uncertainty/visibility.reprojected), as image means (background and unseen pixels 0)."""
    from auto3r.core.training.losses import ssim_map
    from auto3r.core.uncertainty.renders import render_views
    from auto3r.core.uncertainty.visibility import reprojected
    tcams, timg = tr.targets_at(res)
    _, tdep, talp = render_views(tr, tcams, 0)
    ang, col, std = reprojected([c.scaled_long_side(res) for c in cams], dep, alp, tcams, tdep, talp, timg, radius)
    ok = ~torch.isnan(col[..., 0])
    r = rgb.double()
    l1 = torch.where(ok, (r - torch.nan_to_num(col)).abs().mean(-1), torch.zeros_like(ang))
    pseudo = torch.where(ok[..., None], torch.nan_to_num(col), r)
    dmap = torch.stack([1 - ssim_map(r[b], pseudo[b]).mean(-1) for b in range(len(r))])
    dssim = dmap.mean((1, 2))
    fused = torch.where(ok, dmap, U.double())           # the evidence where there is some, the network elsewhere
    ang2, col2, _ = reprojected([c.scaled_long_side(res) for c in cams], dep, alp, tcams, tdep, talp, timg, radius,
                                sample_fg=0.95)
    ok2 = ~torch.isnan(col2[..., 0])
    pseudo2 = torch.where(ok2[..., None], torch.nan_to_num(col2), r)
    dssim2 = torch.stack([1 - ssim_map(r[b], pseudo2[b]).mean() for b in range(len(r))])
    return {"pc_dssim_in": dssim2.tolist(), "pc_fused": fused.mean((1, 2)).tolist(), "pc_l1": l1.mean((1, 2)).tolist(), "pc_std": torch.nan_to_num(std).mean((1, 2)).tolist(),
            "pc_dssim": dssim.tolist(), "pc_unseen": (~ok & (alp > 0.05)).double().mean((1, 2)).tolist()}


def _rank(x):
    return np.argsort(np.argsort(x)).astype(np.float64)


def spearman(a, b) -> float:
    a, b = _rank(np.asarray(a)), _rank(np.asarray(b))
    a, b = a - a.mean(), b - b.mean()
    den = np.sqrt((a * a).sum() * (b * b).sum())
    return float((a * b).sum() / den) if den > 0 else 0.0


def _z(x):
    x = np.asarray(x, np.float64)
    return (x - x.mean()) / (x.std() + 1e-12)


def variants(row) -> dict:
    """name -> unspaced score of every available candidate (higher = pick)."""
    full, col = np.asarray(row["full"]), np.asarray(row["colour"])
    # coverage: the view-level angle to the nearest captured view (the spacing factor is monotone in it)
    out = {"full": full, "colour": col, "coverage": np.asarray(row["spacing"])}
    if "pc_l1" in row:
        l1, sd, ds, pu = (np.asarray(row[k]) for k in ("pc_l1", "pc_std", "pc_dssim", "pc_unseen"))
        us = np.asarray(row["u_seen"])
        uu = np.asarray(row["u_unseen30"])
        if "pc_dssim_in" in row:
            di = np.asarray(row["pc_dssim_in"])
            out.update({"pc_dssim_in": di, "pc_dssim_in*sqrt(unseen30)*full^.25":
                        di * np.sqrt(np.asarray(row["unseen30"])) * np.maximum(full, 0) ** 0.25})
        if "pc_dssim_full" in row:
            df = np.asarray(row["pc_dssim_full"])
            out.update({"pc_dssim_full": df, "pc_dssim_full*sqrt(unseen30)*full^.25":
                        df * np.sqrt(np.asarray(row["unseen30"])) * np.maximum(full, 0) ** 0.25})
        out["pc_dssim*sqrt(unseen30)*full^.25"] = ds * np.sqrt(np.asarray(row["unseen30"])) * np.maximum(full, 0) ** 0.25
        out.update({"pc_fused": np.asarray(row["pc_fused"]), "pc_l1": l1, "pc_std": sd, "pc_dssim": ds, "pc_unseen": pu,
                    "pc_dssim+u_unseen": ds + uu, "pc_l1+u_unseen": l1 + uu,
                    "pc_dssim+std": ds + sd, "pc_std+u_unseen": sd + uu,
                    "pc_dssim*sqrt(unseen30)": ds * np.sqrt(np.asarray(row["unseen30"])),
                    "full*sqrt(unseen30)*(1+pc_dssim z)": full * np.sqrt(np.asarray(row["unseen30"]))
                    * np.exp(0.3 * _z(ds)), "u_seen": us})
    for s in SIGMAS:
        un, uu = np.asarray(row[f"unseen{s:g}"]), np.asarray(row[f"u_unseen{s:g}"])
        out[f"unseen{s:g}"] = un
        out[f"u_unseen{s:g}"] = uu
        out[f"full*(1+unseen{s:g})"] = full * (1 + un)
        out[f"full*unseen{s:g}"] = full * un
        out[f"full*sqrt(unseen{s:g})"] = full * np.sqrt(un)     # s = 30: the auto3r-seen policy
        out[f"colour+unseen{s:g} (z)"] = _z(col) + _z(un)
    return out


def report(done: dict, spaced: bool = True) -> str:
    runs = done["runs"]
    names = list(variants(next(iter(runs.values()))["decisions"][0]).keys())
    ratio = {k: [] for k in names}
    rho = {k: [] for k in names}
    per_obj = {}
    for key, run in runs.items():
        obj = key.split("/")[0]
        for row in run["decisions"]:
            truth, sp = np.asarray(row["truth"]), np.asarray(row["spacing"])
            ts = truth * sp
            best = ts.max()
            for k, s in variants(row).items():
                pick = int(np.argmax(s * sp if spaced else s))
                ratio[k].append(ts[pick] / best)
                rho[k].append(spearman(s, truth))
                per_obj.setdefault((obj, k), []).append(spearman(s, truth))
    objs = sorted({k.split("/")[0] for k in runs})
    lines = [f"{sum(len(r['decisions']) for r in runs.values())} decisions in {len(runs)} scans. "
             "Error ratio: the true spaced error of the variant's spaced pick over the spaced oracle's; "
             "Spearman: unspaced score against the true error, per decision.", "",
             "| variant | error ratio | oracle's pick | Spearman (mean) | " + " | ".join(objs) + " |",
             "|---|---:|---:|---:|" + "---:|" * len(objs)]
    for k in names:
        r = np.asarray(ratio[k])
        lines.append(f"| {k} | {r.mean():.3f} | {np.mean(r > 1 - 1e-9):.0%} | {np.mean(rho[k]):.3f} | "
                     + " | ".join(f"{np.mean(per_obj[(o, k)]):.3f}" for o in objs) + " |")
    return "\n".join(lines) + "\n"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="standard", choices=sorted(PRESETS))
    ap.add_argument("--objects", default="suzanne,duck,bunny")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--cache", default="out/bench/active/cache")
    ap.add_argument("--weights", default=None, help="uncertainty-model weights (default: shipped)")
    ap.add_argument("--json", default="out/bench/uq_visibility.json")
    ap.add_argument("--full-res", action="store_true",
                    help="also record the photo-consistency error at the capture size (pc_dssim_full)")
    ap.add_argument("--report", default="", help="only score the rows stored in these JSON files (comma-separated)")
    args = ap.parse_args()
    if args.report:
        files = [json.loads(Path(f).read_text()) for f in args.report.split(",")]
        done = {"runs": {k: v for d in files for k, v in d["runs"].items()}}
        print(report(done))
        return
    out = Path(args.json)
    done = json.loads(out.read_text()) if out.exists() else {"runs": {}}
    preset = PRESETS[args.preset]
    for o in [x for x in args.objects.split(",") if x]:
        pools = capture_pools(o, preset, Path(args.cache) / o)
        for seed in [int(s) for s in args.seeds.split(",")]:
            key = f"{o}/{seed}"
            if key in done["runs"]:
                continue
            probe = Probe(pools.cands, float(pools.setup.radius), args.weights, args.full_res)
            res = run_pooled(pools, preset, seed, probe, first_view=-1)
            done["runs"][key] = {"psnr_mean": res.metrics["psnr_mean"], "captured": [int(j) for j in res.captured],
                                 "decisions": probe.rows}
            write_json(out, done)
            print(f"{key}: PSNR {res.metrics['psnr_mean']:.2f}", flush=True)
    md = report(done)
    print(md)
    done["table"] = md
    write_json(out, done)


if __name__ == "__main__":
    main()
