"""Speed on a busy machine: the same workloads quiet and beside 1 and 2 busy processes.

    .venv/bin/python bench/contention.py --json out/bench/contention.json      (make bench-contention)

Workloads (each in a fresh subprocess, so every thread pool starts from the environment given):
``raster``: the rasterizer benchmark's headline (128x128, 20k Gaussians, SH 3, forward + backward,
median of repeats); ``train``: 3DGS training of 8 synthetic 128 px views (a known Gaussian scene
rendered by our renderer) for a fixed number of iterations, densification included. A busy
process is a single-threaded Python spin loop (what another application on an artist's machine
looks like to the scheduler). Thread settings compared, in the same run:

* ``spin``: the libraries' defaults (both OpenMP runtimes spin-wait between parallel regions: torch
  bundles its own libgomp, numba's omp layer loads the system one);
* ``auto3r``: what the product does (core/threads.py: passive waits, thread counts that follow the
  cores actually free).

The target: beside one and two busy processes, within 2x of the quiet time.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
SETTINGS = ("spin", "auto3r")
LOADS = (0, 1, 2)


# --- worker side --------------------------------------------------------------------------------

def _scene(n, seed=123):
    import torch
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=g)
    d = d / d.norm(dim=1, keepdim=True)
    return dict(means=0.8 * d, quats=torch.randn(n, 4, generator=g), scales=torch.full((n, 3), 0.06),
                opacities=torch.full((n,), 0.9), colors=0.1 + 0.8 * torch.rand(n, 3, generator=g))


def _views(res=128, n=8):
    import numpy as np
    import torch
    from auto3r.core.assets.captures import View
    from auto3r.core.cameras import Camera, look_at
    from auto3r.core.render import render
    from auto3r.core.viewpoints import fibonacci_directions
    scene, views = _scene(2000), []
    for i, d in enumerate(fibonacci_directions(n)):
        cam = Camera.from_fov(look_at(3.0 * d, np.zeros(3)), res, res, 50.0)
        with torch.no_grad():
            r = render(scene["means"], scene["quats"], scene["scales"], scene["opacities"], cam,
                       colors=scene["colors"], background=(0.0, 0.0, 0.0))
        a = r.alpha.numpy()
        safe = np.maximum(a, 1e-6)
        views.append(View(cam, np.clip(r.color.numpy() / safe[..., None], 0, 1), a,
                          np.where(a > 0.5, r.depth.numpy() / safe, 0.0), f"v{i}"))
    return views


def work_train(iterations: int) -> dict:
    from auto3r.core.training.trainer import Trainer, TrainConfig
    views = _views()
    tr = Trainer(TrainConfig(iterations=iterations * 5, seed=0, device="cpu"), [-1.1] * 3, [1.1] * 3, 3.3, views)
    tr.train(20)   # JIT / cache load
    t0 = time.perf_counter()
    tr.train(20 + iterations)
    dt = time.perf_counter() - t0
    return {"seconds": dt, "ms_per_iteration": 1e3 * dt / iterations, "gaussians": len(tr.gaussians)}


def work_raster(repeats: int) -> dict:
    sys.path.insert(0, str(HERE))
    import torch
    from rasterizer import make_camera, make_scene
    from auto3r.core.render import Backend, render
    scene, _ = make_scene(20000)
    cam = make_camera(128, 128)
    g = torch.Generator().manual_seed(2)
    wc = torch.randn(128, 128, 3, generator=g)
    params = {k: v.clone().requires_grad_() for k, v in scene.items()}
    times = []
    for it in range(repeats + 3):
        for v in params.values():
            v.grad = None
        t0 = time.perf_counter()
        r = render(params["means"], params["quats"], params["scales"], params["opacities"], cam,
                   sh=params["sh"], sh_degree=3, backend=Backend.CPU)
        ((r.color * wc).sum() + r.alpha.sum()).backward()
        if it >= 3:
            times.append(1e3 * (time.perf_counter() - t0))
    return {"ms": statistics.median(times), "ms_min": min(times)}


def worker(spec: dict) -> dict:
    if spec["setting"].startswith("spincount:"):   # exploring: libgomp's spin before it sleeps
        os.environ["GOMP_SPINCOUNT"] = spec["setting"].partition(":")[2]
    if spec["setting"].startswith("workqueue"):
        os.environ["NUMBA_THREADING_LAYER"] = "workqueue"
        if spec["setting"] == "workqueue-passive":
            os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
    if spec["setting"] == "auto3r":
        from auto3r.core import threads
        threads.configure()
    import numba
    import torch
    out = work_train(spec["iterations"]) if spec["workload"] == "train" else work_raster(spec["repeats"])
    from auto3r.core import threads as T
    return {**out, "torch_threads": torch.get_num_threads(), "numba_threads": numba.get_num_threads(),
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"), "threads_info": T.describe()}


# --- driver side --------------------------------------------------------------------------------

def busy(n: int) -> list:
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]


def run(spec: dict) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "KMP_BLOCKTIME")}
    hogs = busy(spec["load"])
    try:
        time.sleep(0.5)
        p = subprocess.run([sys.executable, __file__, "--_worker", json.dumps(spec)], env=env,
                           capture_output=True, text=True)
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    if p.returncode != 0:
        raise SystemExit(f"worker failed ({spec}):\n{p.stderr[-3000:]}")
    return {**spec, **json.loads(p.stdout.strip().splitlines()[-1])}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path, help="write the records here")
    ap.add_argument("--workloads", default="raster,train")
    ap.add_argument("--settings", default=",".join(SETTINGS))
    ap.add_argument("--iterations", type=int, default=150, help="training iterations timed")
    ap.add_argument("--repeats", type=int, default=20, help="rasterizer forward+backward passes timed")
    ap.add_argument("--rounds", type=int, default=1, help="repeat the whole grid (interleaved), median kept")
    ap.add_argument("--_worker", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._worker:
        print(json.dumps(worker(json.loads(args._worker))))
        return 0
    print(f"cores={os.cpu_count()} loadavg={tuple(round(x, 2) for x in os.getloadavg())}", flush=True)
    grid = [(w, s, n) for w in args.workloads.split(",") for s in args.settings.split(",") for n in LOADS]
    raw: dict = {}
    for r in range(args.rounds):
        for w, s, n in grid:
            rec = run({"workload": w, "setting": s, "load": n, "iterations": args.iterations,
                       "repeats": args.repeats})
            key = "ms_per_iteration" if w == "train" else "ms"
            raw.setdefault((w, s, n), []).append(rec)
            print(f"  round {r}: {w:6} {s:7} busy {n}: {rec[key]:.1f} ms  (torch {rec['torch_threads']}, "
                  f"numba {rec['numba_threads']} threads)", flush=True)
    records = []
    for (w, s, n), recs in raw.items():
        key = "ms_per_iteration" if w == "train" else "ms"
        ms = statistics.median(r[key] for r in recs)
        records.append({"workload": w, "setting": s, "busy": n, "ms": ms, "runs": [r[key] for r in recs],
                        "threads_info": recs[-1]["threads_info"]})
    quiet = {(r["workload"], r["setting"]): r["ms"] for r in records if r["busy"] == 0}
    for r in records:
        r["vs_quiet"] = r["ms"] / quiet[(r["workload"], r["setting"])]
        r["vs_quiet_default"] = r["ms"] / quiet[(r["workload"], "spin")] if (r["workload"], "spin") in quiet else None
    print("\n| workload | threads | quiet ms | 1 busy ms | 2 busy ms | 1 busy / quiet | 2 busy / quiet |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for w in args.workloads.split(","):
        for s in args.settings.split(","):
            row = {r["busy"]: r for r in records if r["workload"] == w and r["setting"] == s}
            print(f"| {w} | {s} | {row[0]['ms']:.1f} | {row[1]['ms']:.1f} | {row[2]['ms']:.1f} | "
                  f"{row[1]['vs_quiet']:.2f}x | {row[2]['vs_quiet']:.2f}x |")
    print("  ms: median per training iteration (train) or forward+backward (raster); the target is <= 2x quiet")
    if args.json:
        sys.path.insert(0, str(HERE))
        from common import write_json
        write_json(args.json, {"benchmark": "contention", "cores": os.cpu_count(), "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
                               "iterations": args.iterations, "repeats": args.repeats, "records": records})
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
