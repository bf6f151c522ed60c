# Run: .venv/bin/python bench/rasterizer.py --json out/bench/rasterizer.json [--quick] [--threads N] [--configs 128x128@20000,...]
"""Forward+backward benchmark of the full render (projection + SH degree 3 + rasterization):
numba kernels (Backend.CPU) against the plain-torch reference (Backend.TORCH, float32), in the
same run, on Gaussians spread over a surface (a unit sphere, Fibonacci lattice, flat discs
tangent to it with scales 0.7 x the mean nearest-neighbour spacing, opacities ~U(0.5, 0.95)),
seen by a 40 degree camera at distance 3.5.

Every (configuration, backend) runs in its own subprocess, with the thread count fixed before
numba/torch are imported, so that its peak memory can be measured on its own (psutil is not
installed; tracemalloc would miss torch's and numba's allocations): after the warm-up the freed
heap is returned to the OS (glibc malloc_trim) and the peak-RSS high-water mark is reset (Linux
/proc/self/clear_refs, "5"); peak memory = VmHWM after the timed runs - VmRSS before them, i.e.
the extra resident memory one forward+backward needs beyond the scene and the loaded code.
Where clear_refs is unavailable it falls back to ru_maxrss deltas; the method is recorded.

The torch reference is skipped where one forward+backward is estimated (from the number of
pixel-Gaussian pairs it evaluates and the rate measured on earlier configurations) to take
longer than --ref-max-s (60 s) or to need more than --ref-max-gb of memory.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

HEADLINE = (128, 128, 20000)
FULL = [(128, 128, 20000), (64, 64, 20000), (256, 256, 20000), (128, 128, 5000), (128, 128, 100000)]
QUICK = [(128, 128, 20000), (64, 64, 20000)]

# Initial guesses for the reference cost model (refined from each reference run of this
# invocation): seconds and bytes per evaluated pixel-Gaussian pair, forward+backward.
REF_S_PER_PAIR = 100e-9
REF_BYTES_PER_PAIR = 100.0


# ------------------------------------------------------------------------------------------
# worker side
# ------------------------------------------------------------------------------------------

def _proc_status() -> dict:
    out = {}
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(("VmHWM", "VmRSS")):
                    k, v = line.split(":")
                    out[k] = int(v.split()[0]) * 1024
    except OSError:
        pass
    return out


def _malloc_trim() -> bool:
    """Give the heap memory freed by earlier iterations back to the OS, so that the next
    iteration's allocations show up in the resident set again."""
    try:
        import ctypes
        return bool(ctypes.CDLL("libc.so.6").malloc_trim(0) or True)
    except (OSError, AttributeError):
        return False


class PeakMemory:
    """Peak resident memory between start() and stop(), in bytes."""

    def start(self):
        import gc
        import resource
        gc.collect()
        trimmed = _malloc_trim()
        self.method = ("VmHWM after the timed runs minus VmRSS before them; after the warm-up, "
                       + ("malloc_trim(0) returned freed heap to the OS and " if trimmed else "")
                       + "the HWM was reset via /proc/self/clear_refs")
        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
            self.base = _proc_status()["VmRSS"]
        except (OSError, KeyError):
            self.method = "ru_maxrss delta (getrusage; underestimates if an earlier peak was higher)"
            self.base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        return self

    def stop(self) -> int:
        import resource
        if self.method.startswith("VmHWM"):
            peak = _proc_status().get("VmHWM", 0)
        else:
            peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        return max(0, peak - self.base)


def make_scene(n: int, seed: int = 0):
    """Flat discs tangent to the unit sphere at the points of a Fibonacci lattice."""
    import numpy as np
    import torch
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    i = np.arange(n) + 0.5
    zc = 1 - 2 * i / n
    phi = i * math.pi * (3 - math.sqrt(5))
    r = np.sqrt(1 - zc * zc)
    p = np.stack([r * np.cos(phi), r * np.sin(phi), zc], 1)
    spacing = cKDTree(p).query(p, k=2)[0][:, 1].mean()
    s = 0.7 * spacing
    scales = np.stack([np.full(n, s), np.full(n, s), np.full(n, 0.1 * s)], 1) * np.exp(rng.normal(0, 0.1, (n, 3)))
    # quaternion rotating +z onto the normal p (half-way vector), then a random spin about it
    h = p + np.array([0.0, 0.0, 1.0])
    hn = np.linalg.norm(h, axis=1, keepdims=True)
    h = np.where(hn > 1e-6, h / np.maximum(hn, 1e-12), np.array([1.0, 0.0, 0.0]))
    q_align = np.concatenate([np.sum(h * [0, 0, 1.0], 1, keepdims=True), np.cross([0, 0, 1.0], h)], 1)
    ang = rng.uniform(0, math.pi, n)
    q_spin = np.stack([np.cos(ang), np.zeros(n), np.zeros(n), np.sin(ang)], 1)
    w1, v1 = q_align[:, :1], q_align[:, 1:]
    w2, v2 = q_spin[:, :1], q_spin[:, 1:]
    quats = np.concatenate([w1 * w2 - np.sum(v1 * v2, 1, keepdims=True),
                            w1 * v2 + w2 * v1 + np.cross(v1, v2)], 1)
    opac = rng.uniform(0.5, 0.95, n)
    sh = np.zeros((n, 16, 3))
    sh[:, 0] = (rng.uniform(0.1, 0.9, (n, 3)) - 0.5) / 0.28209479177387814
    sh[:, 1:] = rng.normal(0, 0.1, (n, 15, 3))
    f = lambda x: torch.tensor(x, dtype=torch.float32)
    return dict(means=f(p), quats=f(quats), scales=f(scales), opacities=f(opac), sh=f(sh)), float(spacing)


def make_camera(w: int, h: int):
    import numpy as np
    from auto3r.core.cameras import Camera, look_at
    d = np.array([0.6, -0.7, 0.4])
    return Camera.from_fov(look_at(3.5 * d / np.linalg.norm(d), (0.0, 0.0, 0.0)), w, h, 40.0)


def _ref_pairs(means2d, radii, width, height, rows_per_block=16) -> tuple[int, int]:
    """(total, largest block) pixel-Gaussian pairs the torch reference evaluates."""
    vis = radii > 0
    m, r = means2d[vis], radii[vis].to(means2d.dtype)
    total, largest = 0, 0
    for y0 in range(0, height, rows_per_block):
        y1 = min(height, y0 + rows_per_block)
        sel = ((m[:, 1] + r) >= y0) & ((m[:, 1] - r) < y1) & ((m[:, 0] + r) >= 0) & ((m[:, 0] - r) < width)
        k = int(sel.sum()) * (y1 - y0) * width
        total += k
        largest = max(largest, k)
    return total, largest


def _time_iters(fn, warmup: int, repeats: int, budget_s: float):
    """Run fn() -> (fwd_s, bwd_s) warm-up + up to ``repeats`` times (at least 1, within budget)."""
    for _ in range(warmup):
        fn()
    fw, bw, tot = [], [], []
    t_start = time.perf_counter()
    for i in range(repeats):
        a, b, c = fn()
        fw.append(a); bw.append(b); tot.append(c)
        if time.perf_counter() - t_start > budget_s:
            break
    ms = lambda xs: {"median": 1e3 * statistics.median(xs), "min": 1e3 * min(xs)}
    return {"fwd_ms": ms(fw), "bwd_ms": ms(bw), "fwd_bwd_ms": ms(tot), "repeats": len(tot)}


def _stage_profile(scene, cam, repeats: int) -> dict:
    """Median ms per kernel stage of the CPU path, called directly (no torch glue)."""
    import numpy as np
    from auto3r.core.render import project_cpu as P
    from auto3r.core.render import raster_cpu as R

    f = lambda t: np.ascontiguousarray(t.numpy(), dtype=np.float32)
    m, q, s, o, sh = (f(scene[k]) for k in ("means", "quats", "scales", "opacities", "sh"))
    w2c = np.ascontiguousarray(cam.w2c)
    intr = (float(cam.fx), float(cam.fy), float(cam.cx), float(cam.cy))
    W, H, tile = cam.width, cam.height, 16
    campos = cam.center.astype(np.float64)
    rng = np.random.default_rng(1)
    gc = rng.normal(size=(H, W, 3)).astype(np.float32)
    gd = rng.normal(size=(H, W)).astype(np.float32)
    ga = rng.normal(size=(H, W)).astype(np.float32)
    times: dict[str, list] = {}

    def tm(name, fn, *a):
        t0 = time.perf_counter()
        out = fn(*a)
        times.setdefault(name, []).append(1e3 * (time.perf_counter() - t0))
        return out

    info = {}
    for it in range(repeats + 2):
        m2, con, dep, radii = tm("project_fwd", P.project_fwd, m, q, s, o, w2c, *intr, W, H, cam.near)
        col = tm("sh_fwd", P.sh_fwd, sh, m, campos, 3)
        rect = tm("rects", R._pixel_rects, m2, con, o, radii, W, H)
        offsets, inst = tm("bin", R._bin, rect, dep, W, H, tile)
        rec, irect = tm("gather", R._gather, inst, rect, m2, con, o, col, dep)
        color, depth, trans, last = tm("raster_fwd", R._forward, offsets, rec, irect, W, H, tile)
        grad = tm("raster_bwd", R._backward, offsets, rec, irect, last, trans, gc, gd, ga, W, H, tile)
        out = tm("reduce", R._reduce, inst, grad, m.shape[0])
        tm("project_bwd", P.project_bwd, m, q, s, w2c, *intr, W, H, cam.near,
           np.ascontiguousarray(out[:, 0:2]), np.ascontiguousarray(out[:, 2:5]), np.ascontiguousarray(out[:, 9]))
        tm("sh_bwd", P.sh_bwd, sh, m, campos, 3, col, np.ascontiguousarray(out[:, 6:9]))
        if it < 2:  # warm-up (cache load / JIT)
            times.clear()
        info = {"n_instances": int(offsets[-1]), "n_visible": int((radii > 0).sum())}
    info["stages_ms"] = {k: statistics.median(v) for k, v in times.items()}
    info["stages_sum_ms"] = sum(info["stages_ms"].values())
    return info


def worker(cfg: dict) -> dict:
    nthreads = cfg["threads"]
    from auto3r.core import threads
    threads.configure()
    import numba
    import numpy as np
    import torch

    torch.set_num_threads(nthreads)
    numba.set_num_threads(nthreads)
    from auto3r.core.render import Backend, render

    W, H, N, backend = cfg["width"], cfg["height"], cfg["n"], cfg["backend"]
    scene, spacing = make_scene(N)
    cam = make_camera(W, H)
    rng = np.random.default_rng(2)
    wc = torch.tensor(rng.normal(size=(H, W, 3)), dtype=torch.float32)
    wd = torch.tensor(rng.normal(size=(H, W)) * 0.1, dtype=torch.float32)
    wa = torch.tensor(rng.normal(size=(H, W)), dtype=torch.float32)
    bk = Backend.CPU if backend == "cpu" else Backend.TORCH
    rec = {"backend": backend, "nn_spacing": spacing}

    params = {k: v.clone().requires_grad_() for k, v in scene.items()}

    def it():
        for v in params.values():
            v.grad = None
        t0 = time.perf_counter()
        r = render(params["means"], params["quats"], params["scales"], params["opacities"], cam,
                   sh=params["sh"], sh_degree=3, backend=bk)
        loss = (r.color * wc).sum() + (r.depth * wd).sum() + (r.alpha * wa).sum()
        t1 = time.perf_counter()
        loss.backward()
        t2 = time.perf_counter()
        return t1 - t0, t2 - t1, t2 - t0

    if backend == "torch":
        from auto3r.core.render import project_torch
        with torch.no_grad():
            m2, _, _, radii = project_torch(scene["means"], scene["quats"], scene["scales"], scene["opacities"],
                                            torch.as_tensor(cam.w2c, dtype=torch.float32),
                                            cam.fx, cam.fy, cam.cx, cam.cy, W, H, cam.near)
        pairs, _ = _ref_pairs(m2, radii, W, H)
        est_s = pairs * cfg["ref_s_per_pair"]
        est_b = pairs * cfg["ref_bytes_per_pair"]
        rec.update(ref_pairs=pairs, ref_est_s=est_s, ref_est_gb=est_b / 2 ** 30)
        if est_s > cfg["ref_max_s"] or est_b > cfg["ref_max_gb"] * 2 ** 30:
            why = []
            if est_s > cfg["ref_max_s"]:
                why.append(f"estimated {est_s:.0f} s per fwd+bwd > {cfg['ref_max_s']:.0f} s")
            if est_b > cfg["ref_max_gb"] * 2 ** 30:
                why.append(f"estimated {est_b / 2 ** 30:.1f} GB > {cfg['ref_max_gb']:.1f} GB")
            rec["skipped"] = "; ".join(why)
            return rec
        warmup = 1 if est_s < 5 else 0
        repeats = cfg["ref_repeats"]
        budget = cfg["ref_budget_s"]
    else:
        warmup, repeats, budget = 3, cfg["cpu_repeats"], cfg["cpu_budget_s"]
        if cfg.get("profile", True):
            rec.update(_stage_profile(scene, cam, max(5, repeats // 3)))

    pm = PeakMemory().start()
    rec.update(_time_iters(it, warmup, repeats, budget))
    rec["peak_mem_mb"] = pm.stop() / 2 ** 20
    rec["peak_mem_method"] = pm.method
    rec["numba_threads"] = numba.get_num_threads()
    rec["torch_threads"] = torch.get_num_threads()
    if backend == "cpu":
        rec["numba_threading_layer"] = numba.threading_layer()
    return rec


# ------------------------------------------------------------------------------------------
# driver side
# ------------------------------------------------------------------------------------------

def run_worker(cfg: dict) -> dict:
    env = dict(os.environ)
    t = str(cfg["threads"])
    env.update(NUMBA_NUM_THREADS=t, OMP_NUM_THREADS=t, MKL_NUM_THREADS=t, OPENBLAS_NUM_THREADS=t)
    la0 = os.getloadavg()
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, __file__, "--_worker", json.dumps(cfg)], env=env,
                       capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        return {"backend": cfg["backend"], "error": (p.stderr or p.stdout)[-2000:], "worker_wall_s": wall}
    rec = json.loads(p.stdout.strip().splitlines()[-1])
    rec["loadavg_before"] = la0
    rec["loadavg_after"] = os.getloadavg()
    rec["worker_wall_s"] = wall
    return rec


def parse_configs(s: str):
    out = []
    for part in s.split(","):
        res, n = part.split("@")
        w, h = res.lower().split("x")
        out.append((int(w), int(h), int(n)))
    return out


def fmt(x, spec=".1f"):
    return "-" if x is None else format(x, spec)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path, help="write one record per configuration here")
    ap.add_argument("--quick", action="store_true", help="headline + 64x64 only, fewer repeats")
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1,
                    help="NUMBA_NUM_THREADS / torch threads (default: all cores)")
    ap.add_argument("--configs", help="comma-separated WxH@N list (default: the full set)")
    ap.add_argument("--repeats", type=int, default=None, help="timed CPU iterations (default 30, quick 10)")
    ap.add_argument("--ref-repeats", type=int, default=None, help="timed reference iterations (default 3, quick 1)")
    ap.add_argument("--ref-max-s", type=float, default=60.0, help="skip the reference above this estimate")
    ap.add_argument("--ref-max-gb", type=float, default=None,
                    help="skip the reference above this memory estimate (default: half the available RAM, <= 8)")
    ap.add_argument("--no-ref", action="store_true", help="CPU path only")
    ap.add_argument("--no-profile", action="store_true", help="skip the per-stage profile")
    ap.add_argument("--_worker", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args._worker:
        print(json.dumps(worker(json.loads(args._worker))))
        return 0

    configs = parse_configs(args.configs) if args.configs else (QUICK if args.quick else FULL)
    cpu_repeats = args.repeats or (10 if args.quick else 30)
    ref_repeats = args.ref_repeats or (1 if args.quick else 3)
    ref_max_gb = args.ref_max_gb
    if ref_max_gb is None:
        avail = _meminfo_available()
        ref_max_gb = min(8.0, 0.5 * avail / 2 ** 30) if avail else 4.0
    s_per_pair, b_per_pair = REF_S_PER_PAIR, REF_BYTES_PER_PAIR
    # run the reference on the cheapest configurations first, so the cost model is calibrated
    # by the time the expensive ones are considered
    order = sorted(range(len(configs)), key=lambda i: configs[i][0] * configs[i][1] * configs[i][2])
    records = [None] * len(configs)
    print(f"threads={args.threads}  cpu={platform.processor() or platform.machine()}  "
          f"cores={os.cpu_count()}  loadavg={tuple(round(x, 2) for x in os.getloadavg())}", flush=True)
    for i in order:
        w, h, n = configs[i]
        base = dict(width=w, height=h, n=n, threads=args.threads, cpu_repeats=cpu_repeats,
                    cpu_budget_s=20.0, ref_repeats=ref_repeats, ref_budget_s=90.0,
                    ref_max_s=args.ref_max_s, ref_max_gb=ref_max_gb, profile=not args.no_profile)
        cpu = run_worker(dict(base, backend="cpu"))
        ref = None
        if not args.no_ref:
            ref = run_worker(dict(base, backend="torch", ref_s_per_pair=s_per_pair, ref_bytes_per_pair=b_per_pair))
            if "fwd_bwd_ms" in ref and ref.get("ref_pairs"):
                # calibrate: the slowest rate seen so far (conservative)
                rate = ref["fwd_bwd_ms"]["median"] / 1e3 / ref["ref_pairs"]
                s_per_pair = rate if s_per_pair == REF_S_PER_PAIR else max(s_per_pair, rate)
                if ref.get("peak_mem_mb"):
                    bp = ref["peak_mem_mb"] * 2 ** 20 / ref["ref_pairs"]
                    b_per_pair = bp if b_per_pair == REF_BYTES_PER_PAIR else max(b_per_pair, bp)
        rec = {"config": f"{w}x{h}@{n}", "width": w, "height": h, "n_gaussians": n,
               "headline": (w, h, n) == HEADLINE, "sh_degree": 3, "threads": args.threads,
               "cpu": cpu, "reference": ref}
        if ref and "fwd_bwd_ms" in ref and "fwd_bwd_ms" in cpu:
            rec["speedup_fwd_bwd_median"] = ref["fwd_bwd_ms"]["median"] / cpu["fwd_bwd_ms"]["median"]
            rec["speedup_fwd_bwd_min"] = ref["fwd_bwd_ms"]["min"] / cpu["fwd_bwd_ms"]["min"]
        records[i] = rec
        _print_row(rec, header=(i == order[0]))
    print()
    _print_table(records)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        meta = {"python": sys.version.split()[0], "platform": platform.platform(), "cores": os.cpu_count(),
                "threads": args.threads, "quick": args.quick, "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
                "scene": "unit sphere, Fibonacci lattice, tangent discs 0.7 x NN spacing (z 0.07 x), "
                         "opacity U(0.5,0.95), SH degree 3; camera distance 3.5, FOV 40 deg",
                "loss": "sum(w_c * color) + sum(w_d * depth) + sum(w_a * alpha), fixed random weights"}
        args.json.write_text(json.dumps({"meta": meta, "records": records}, indent=1))
        print(f"wrote {args.json}")
    return 0


def _meminfo_available():
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable"):
                    return int(line.split()[1]) * 1024
    except OSError:
        return None


def _print_row(rec, header=False):
    c, r = rec["cpu"], rec["reference"] or {}
    if "error" in c:
        print(f"{rec['config']}: CPU worker failed:\n{c['error']}", flush=True)
        return
    rs = (f"ref fwd+bwd {r['fwd_bwd_ms']['median']:.0f} ms ({r['repeats']}x)" if "fwd_bwd_ms" in r
          else f"ref skipped: {r.get('skipped') or r.get('error', 'not run')}")
    print(f"{rec['config']:>14}: cpu fwd+bwd median {c['fwd_bwd_ms']['median']:.1f} ms  min {c['fwd_bwd_ms']['min']:.1f}"
          f"  | {rs}  | load {c['loadavg_before'][0]:.2f}", flush=True)


def _print_table(records):
    cols = ("config", "inst", "cpu fwd", "cpu bwd", "cpu f+b", "cpu f+b min", "cpu MB",
            "ref fwd", "ref bwd", "ref f+b", "ref MB", "speedup", "load1")
    print(("{:>14} {:>8} " + "{:>9} " * 4 + "{:>7} " + "{:>9} " * 3 + "{:>7} {:>8} {:>6}").format(*cols))
    for rec in records:
        c, r = rec["cpu"], rec["reference"] or {}
        if "error" in c:
            print(f"{rec['config']:>14} CPU worker failed")
            continue
        g = lambda d, k, s="median": d[k][s] if k in d else None
        print(("{:>14} {:>8} " + "{:>9} " * 4 + "{:>7} " + "{:>9} " * 3 + "{:>7} {:>8} {:>6}").format(
            rec["config"], c.get("n_instances", "-"), fmt(g(c, "fwd_ms")), fmt(g(c, "bwd_ms")),
            fmt(g(c, "fwd_bwd_ms")), fmt(g(c, "fwd_bwd_ms", "min")), fmt(c.get("peak_mem_mb"), ".0f"),
            fmt(g(r, "fwd_ms"), ".0f"), fmt(g(r, "bwd_ms"), ".0f"), fmt(g(r, "fwd_bwd_ms"), ".0f"),
            fmt(r.get("peak_mem_mb"), ".0f"),
            fmt(rec.get("speedup_fwd_bwd_median"), ".0f") + ("x" if rec.get("speedup_fwd_bwd_median") else ""),
            f"{c['loadavg_before'][0]:.2f}"))
    skipped = [(rec["config"], rec["reference"]["skipped"]) for rec in records
               if rec["reference"] and rec["reference"].get("skipped")]
    for cfg, why in skipped:
        print(f"  torch reference skipped for {cfg}: {why}")
    print("  times in ms (median over repeats after warm-up), speedup = ref / cpu median fwd+bwd; "
          "MB = peak RSS increase during the timed runs; load1 = 1-min load average before the config")
    for rec in records:
        c = rec["cpu"]
        if "stages_ms" in c:
            st = "  ".join(f"{k} {v:.2f}" for k, v in c["stages_ms"].items())
            print(f"  {rec['config']} CPU stages (ms): {st}  | sum {c['stages_sum_ms']:.2f}")


if __name__ == "__main__":
    sys.exit(main())
