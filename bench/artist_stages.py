"""Coarse-to-fine training settings, replayed on a finished scan (the artist preset).

    .venv/bin/python bench/artist_stages.py --scan out/bench/presets/duck_artist \
        --variants shipped,flat,no-densify,stay-256 --json out/bench/artist_stages_duck.json

A scan folder (api.scan's output: captures/train, captures/eval, metrics.json) is replayed
without Blender: its training views are added in the order and at the iterations the scan
added them, up to the start of the last (finishing) stage; from that shared state each variant
trains the rest with its settings, scored on the scan's held-out views at full resolution at
the fork, half-way and the end. Every variant sees the same views and the same start, so the
differences are the finishing stage's settings alone. Prints a table and writes JSON.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
import time

import numpy as np

from common import finish, write_json

# the finishing stage's variants, forked from one shared training up to its start:
# name -> (TrainConfig overrides, DefaultStrategy overrides), applied at the fork
VARIANTS = {
    "shipped": ({}, {}),                                   # the preset as it is
    "flat": ({"stage_grad_power": 0.0}, {}),               # no screen-gradient scaling
    "no-densify": ({}, {"densify_until": "fork"}),         # the Gaussians stop growing at the fork
    "stay-256": ({"stages": "drop-last"}, {}),             # no finishing stage: 256 px to the end
    "densify50": ({}, {"densify_until": 15000}),           # densification to half the budget (INRIA, standard)
}


def _scores(tr, tests, background) -> dict:
    import torch
    from auto3r.core.metrics import psnr, ssim
    p, q = [], []
    with torch.no_grad():
        for v in tests:
            img = tr.render_image(v.camera)
            gt = v.composite(background)
            p.append(float(psnr(img, gt)))
            q.append(float(ssim(img, gt)))
    p = np.array(p)
    k = max(1, int(round(0.05 * len(p))))
    return {"step": tr.step, "psnr_mean": float(p.mean()), "psnr_worst5": float(np.sort(p)[:k].mean()),
            "ssim_mean": float(np.mean(q)), "gaussians": len(tr.gaussians)}


def _resolve(train_over: dict | None, tc) -> dict:
    """A variant's TrainConfig overrides with "drop-last" stages made concrete."""
    over = dict(train_over or {})
    if over.get("stages") == "drop-last":
        over["stages"] = tc.stages[:-1]
    return over


class Replay:
    """A finished scan's training, replayed: its views in its order at its iterations."""

    def __init__(self, scan: Path, train_over: dict | None = None, strat_over: dict | None = None):
        from dataclasses import replace
        from auto3r.core.assets.captures import load_views
        from auto3r.core.scan import ScanConfig
        from auto3r.core.scan.loop import train_config
        from auto3r.core.training.trainer import Trainer
        m = json.loads((scan / "metrics.json").read_text())
        self.metrics = m
        tc = train_config(ScanConfig.from_dict(m["config"]))
        over = _resolve(train_over, tc)
        strat = {k: v for k, v in (strat_over or {}).items() if v != "fork"}
        self.tc = replace(tc, **over, strategy=replace(tc.strategy, **strat))
        train = {v.name: v for v in load_views(scan / "captures" / "train")}
        self.order = [train[f"cand_{i:03d}"] for i in m["captured"]]
        self.tests = load_views(scan / "captures" / "eval")
        self.adds = {c["iteration"]: c["views"] + 1 for c in m["curve"][:-1]}   # one more view after it
        s = m["setup"]
        self.trainer = Trainer(self.tc, s["box_min"], s["box_max"], s["extent"], self.order[:m["curve"][0]["views"]])
        self.fork = int(round(self.tc.stages[-1][0] * self.tc.iterations)) if self.tc.stages else self.tc.iterations

    def run_to(self, step: int, checkpoints=()):
        """Train to ``step``, adding views as the scan did; scores at ``checkpoints`` steps."""
        tr, out = self.trainer, []
        while tr.step < step:
            n = self.adds.get(tr.step)
            while n and len(tr.views) < min(n, len(self.order)):
                tr.add_view(self.order[len(tr.views)])
            nxt = min([k for k in list(self.adds) + list(checkpoints) if k > tr.step] + [step])
            tr.train(nxt - tr.step)
            if tr.step in checkpoints:
                out.append(_scores(tr, self.tests, self.tc.background))
        return out


def finish_variant(rep: Replay, state: dict, train_over: dict, strat_over: dict) -> dict:
    """From the fork's ``state``: apply a variant's overrides and train to the end."""
    from dataclasses import replace
    tr = rep.trainer
    tr.load_state(state)
    tr.config = replace(rep.tc, **_resolve(train_over, rep.tc))
    strat = {k: (tr.step if v == "fork" else v) for k, v in strat_over.items()}
    tr.strategy = replace(rep.tc.scaled_strategy(), **strat)
    tr._small = {}
    t0 = time.perf_counter()
    end = rep.tc.iterations
    scores = rep.run_to(end, checkpoints=(rep.fork + (end - rep.fork) // 2, end))
    return {**scores[-1], "curve": scores, "finish_seconds": time.perf_counter() - t0}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scan", required=True, help="a finished scan folder (api.scan / auto3r scan --out)")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--json", default="out/bench/artist_stages.json")
    ap.add_argument("--from-start", action="store_true",
                    help="apply each variant from iteration 0 (no shared fork), scored along the way")
    args = ap.parse_args()
    import copy
    scan = Path(args.scan)
    names = [v for v in args.variants.split(",") if v]
    for v in names:
        if v not in VARIANTS:
            raise SystemExit(f"unknown variant {v!r}: use {', '.join(VARIANTS)}")
    out = Path(args.json)
    results = json.loads(out.read_text()) if out.exists() else {}
    if results.get("scan") != str(scan):
        results = {"scan": str(scan), "variants": {}}
    if args.from_start:     # each variant trains from scratch; scores along the way
        for v in names:
            key = f"{v} from the start"
            if key in results["variants"]:
                continue
            rep = Replay(scan, *VARIANTS[v])
            last_view = rep.metrics["curve"][-2]["iteration"]
            end = rep.tc.iterations
            marks = sorted({last_view, rep.fork, end} | {int(round(f * end)) for f in (0.55, 0.7)})
            t0 = time.perf_counter()
            curve = rep.run_to(end, checkpoints=marks)
            results["variants"][key] = {**curve[-1], "curve": curve, "finish_seconds": time.perf_counter() - t0}
            write_json(out, results)
            print(f"{key}: " + "  ".join(f"@{c['step']} {c['psnr_mean']:.2f} dB {c['gaussians']} G" for c in curve),
                  flush=True)
        finish()
        return
    rep = Replay(scan)
    results["scan_psnr_mean"] = rep.metrics["psnr_mean"]
    t0 = time.perf_counter()
    results["fork"] = rep.run_to(rep.fork, checkpoints=(rep.fork,))[-1]
    results["fork"]["seconds"] = time.perf_counter() - t0
    print(f"fork at {rep.fork}: PSNR {results['fork']['psnr_mean']:.2f} {results['fork']['gaussians']} G "
          f"({results['fork']['seconds']:.0f} s)", flush=True)
    state = copy.deepcopy(rep.trainer.state())
    for v in names:
        if v in results["variants"]:
            continue
        r = finish_variant(rep, state, *VARIANTS[v])
        results["variants"][v] = r
        write_json(out, results)     # resumable: one variant at a time
        print(f"{v:12s} " + "  ".join(f"@{c['step']} {c['psnr_mean']:.2f} dB {c['gaussians']} G" for c in r["curve"]) +
              f"  ({r['finish_seconds']:.0f} s)", flush=True)
    print(f"scan {rep.metrics['psnr_mean']:.2f} dB; fork at {rep.fork}: {results['fork']['psnr_mean']:.2f} dB")
    print("| variant | PSNR | worst 5 % | SSIM | Gaussians | finishing s |\n|---|---:|---:|---:|---:|---:|")
    for v, r in results["variants"].items():
        print(f"| {v} | {r['psnr_mean']:.2f} | {r['psnr_worst5']:.2f} | {r['ssim_mean']:.4f} | {r['gaussians']} | "
              f"{r['finish_seconds']:.0f} |")
    finish()


if __name__ == "__main__":
    main()
