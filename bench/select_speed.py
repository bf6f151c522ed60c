"""Selection speed: scoring 256 candidate views with each policy, in the same run.

    .venv/bin/python bench/select_speed.py --json out/bench/select_speed.json

The default object is captured at 128x128 (8 views), 3DGS is trained on them for 1000 of
3000 iterations (a mid-scan state), then every policy scores the same 256 candidates (Fibonacci sphere, 128x128
cameras). Auto3R's time includes rendering each candidate, both networks and the score; it is
measured with the candidates rendered at 64 px (the policy's default) and at the full 128 px.
FisherRF renders and backpropagates each candidate. Repeats are timed after one warm-up call.
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np

from common import finish, write_json


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--candidates", type=int, default=256)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--json", default="out/bench/select_speed.json")
    args = ap.parse_args()
    import torch
    from auto3r.auto3r_addon import api
    from auto3r.core import viewpoints as VP
    from auto3r.core.scan import Pool, ScanConfig, ScanMode
    from auto3r.core.scan.policies import SelectionContext, get_policy
    from auto3r.core.training.trainer import Trainer, TrainConfig

    config = ScanConfig(mode=ScanMode.FIXED, views=8, eval_views=1, resolution=args.resolution, samples=8)
    with api.open_target(config) as (setup, capture):
        train = [setup.frame.view_to_local(capture(Pool.CANDIDATE, i)) for i in range(len(setup.candidates))]
    tr = Trainer(TrainConfig(iterations=3000), setup.box_min, setup.box_max, setup.extent, train)
    tr.train(1000)  # a mid-scan state: 1000 of a 3000-iteration budget
    fov = math.degrees(train[0].camera.fov_x)
    cands = VP.orbit_cameras(VP.candidate_directions(args.candidates), setup.center, setup.distance,
                             args.resolution, args.resolution, fov)
    avail = np.arange(len(cands))
    configs = [("auto3r (render 64 px)", "auto3r", {"resolution": 64}),
               (f"auto3r (render {args.resolution} px)", "auto3r", {"resolution": 0}),
               (f"fisherrf (render {args.resolution} px)", "fisherrf", {}),
               ("fisherrf (render 64 px)", "fisherrf", {"resolution": 64}),
               ("coverage", "coverage", {}), ("random", "random", {})]
    rows = []
    for label, name, kw in configs:
        pol = get_policy(name, **kw)
        ctx = SelectionContext(tr, cands, avail, [], tr.step, 0, np.random.default_rng(0), setup.center)
        pol.score(ctx)  # warm-up (numba compile, model load)
        ts = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            pol.score(ctx)
            ts.append(time.perf_counter() - t0)
        t = float(np.median(ts))
        rows.append({"policy": label, "seconds_256": t * 256 / len(avail), "ms_per_candidate": 1e3 * t / len(avail)})
    base = next(r for r in rows if r["policy"].startswith("fisherrf (render 1"))["seconds_256"]
    for r in rows:
        r["vs_fisherrf"] = r["seconds_256"] / base
    res = {"candidates": args.candidates, "resolution": args.resolution, "gaussians": len(tr.gaussians),
           "threads": torch.get_num_threads(), "rows": rows}
    lines = [f"Scoring {args.candidates} candidates ({args.resolution}x{args.resolution} cameras, "
             f"{len(tr.gaussians)} Gaussians, {torch.get_num_threads()} threads):", "",
             "| policy | s per 256 candidates | ms per candidate | x FisherRF |", "|---|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['policy']} | {r['seconds_256']:.2f} | {r['ms_per_candidate']:.2f} | {r['vs_fisherrf']:.2f} |")
    md = "\n".join(lines) + "\n"
    res["table"] = md
    write_json(args.json, res)
    print(md)
    finish()


if __name__ == "__main__":
    main()
