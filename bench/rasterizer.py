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

The baseline (--baseline REV, default the renderer before the fused per-Gaussian kernels) is
the package core/render at a git revision (from 3ecc7f6 on: project_fwd, sh_fwd and
raster_cpu's stages as separate kernels), imported as auto3r.core.render_<rev>: the per-stage
profile runs its stages interleaved with the current ones on the same inputs (time and peak
memory per stage), and its render() is timed end to end in a worker of its own. The
scaling table divides each group of stages by the work driving it (pixel-Gaussian pairs tested,
Gaussians, instances); --floor measures this machine's FMA rate and memory bandwidth.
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
FULL = [(128, 128, 20000), (64, 64, 20000), (256, 256, 20000), (128, 128, 5000), (128, 128, 100000),
        (128, 128, 500000), (512, 512, 100000), (1024, 1024, 100000), (1024, 1024, 500000)]
QUICK = [(128, 128, 20000), (64, 64, 20000)]
# the renderer before the fused per-Gaussian kernels: measured in the same run, same inputs
BASELINE_REV = "3ecc7f6"
# per-Gaussian stages (cost ~ N) and per-instance ones (cost ~ instances), for the scaling table
PER_GAUSSIAN = ("render_fwd", "render_bwd")
PER_PAIR = ("raster_fwd", "raster_bwd")

# iterations per block for the best-block median (the median of the quietest BLOCK consecutive
# iterations): this machine is shared, and the same tree's median moves 7-13 ms within minutes
BLOCK = 10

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
    out = {"fwd_ms": ms(fw), "bwd_ms": ms(bw), "fwd_bwd_ms": ms(tot), "repeats": len(tot)}
    if len(tot) >= 2 * BLOCK:   # other tenants only add time: the quietest block estimates a quiet machine
        out["fwd_bwd_ms"]["best_block_median"] = 1e3 * min(
            statistics.median(tot[i:i + BLOCK]) for i in range(0, len(tot) - BLOCK + 1, BLOCK))
    return out


def _interleaved(new, old, repeats: int, budget_s: float) -> dict:
    """new() and old() -> seconds, alternating (the machine's load hits both alike): medians in ms
    and their ratio."""
    for _ in range(3):
        new(); old()
    a, b, t_start = [], [], time.perf_counter()
    for _ in range(repeats):
        a.append(new()); b.append(old())
        if time.perf_counter() - t_start > budget_s:
            break
    na, nb_ = 1e3 * statistics.median(a), 1e3 * statistics.median(b)
    return {"new_ms": na, "baseline_ms": nb_, "ratio": na / nb_, "new_min_ms": 1e3 * min(a),
            "baseline_min_ms": 1e3 * min(b), "repeats": len(a)}


def load_baseline(rev: str):
    """The package core/render at git revision ``rev``, imported as auto3r.core.render_<rev>
    (from a per-revision folder under the temp dir added to auto3r.core's path, so that its
    relative imports find this tree's auto3r.core; numba caches its kernels there, never in the
    shared per-user folder)."""
    import importlib
    import tempfile
    import auto3r.core
    repo = str(Path(__file__).resolve().parents[1])
    sha = subprocess.run(["git", "-C", repo, "rev-parse", rev], capture_output=True, text=True, check=True).stdout.strip()
    name = f"render_{sha[:12]}"
    root = Path(tempfile.gettempdir()) / f"auto3r-render-baseline-{sha[:12]}"
    pkg = root / name
    pkg.mkdir(parents=True, exist_ok=True)
    files = subprocess.run(["git", "-C", repo, "ls-tree", "--name-only", sha, "core/render/"],
                           capture_output=True, text=True, check=True).stdout.split()
    for f in files:
        if f.endswith(".py"):
            src = subprocess.run(["git", "-C", repo, "show", f"{sha}:{f}"], capture_output=True, text=True,
                                 check=True).stdout
            path = pkg / Path(f).name
            if not path.exists() or path.read_text() != src:
                path.write_text(src)
    if str(root) not in auto3r.core.__path__:
        auto3r.core.__path__.append(str(root))
    # its own kernel_cache must not share the per-user folder: that revision's sources have the
    # digest of a tree at that revision, whose processes would load entries naming this module
    env = os.environ.get("AUTO3R_KERNEL_CACHE")
    os.environ["AUTO3R_KERNEL_CACHE"] = os.path.join(os.devnull, "none")   # unwritable: no shared folder
    try:
        return importlib.import_module(f"auto3r.core.{name}")
    finally:
        if env is None:
            os.environ.pop("AUTO3R_KERNEL_CACHE")
        else:
            os.environ["AUTO3R_KERNEL_CACHE"] = env


def _new_stages(P, R, tm, m, q, s, o, sh, cam_args, W, H, tile, gc, gd, ga, n):
    """This tree's CPU path, kernel by kernel (what render() runs, without the torch glue)."""
    import numpy as np
    m2, con, dep, radii, comps, col, rect, grec = tm("render_fwd", P.render_fwd, m, q, s, o, sh, 3,
                                                     np.zeros((0, 3), np.float32), *cam_args)
    offsets, inst = tm("bin", R._bin, rect, dep, W, H, tile)
    rec, irect = tm("gather", R._gather, inst, rect, grec)
    color, depth, trans, last = tm("raster_fwd", R._forward, offsets, rec, irect, W, H, tile)
    grad = tm("raster_bwd", R._backward, offsets, rec, irect, last, trans, gc, gd, ga, W, H, tile)
    out = tm("reduce", R._reduce, inst, grad, n)
    tm("render_bwd", P.render_bwd, m, q, s, o, sh, 3, col, *cam_args, comps, out)
    return offsets, irect, radii


def _old_stages(P, R, tm, m, q, s, o, sh, cam_args, W, H, tile, gc, gd, ga, n):
    """The baseline's CPU path (separate projection, SH and rectangle kernels), kernel by kernel."""
    import numpy as np
    campos, w2c, fx, fy, cx, cy, W, H, near, filt, comp = cam_args
    m2, con, dep, radii, comps = tm("project_fwd", P.project_fwd, m, q, s, o, w2c, fx, fy, cx, cy, W, H, near,
                                    filt, comp)
    op = o * comps  # what render() rasterizes
    col = tm("sh_fwd", P.sh_fwd, sh, m, campos, 3)
    rect, grec = tm("rects", R._pixel_rects, m2, con, op, col, dep, radii, W, H)
    offsets, inst = tm("bin", R._bin, rect, dep, W, H, tile)
    rec, irect = tm("gather", R._gather, inst, rect, grec)
    color, depth, trans, last = tm("raster_fwd", R._forward, offsets, rec, irect, W, H, tile)
    grad = tm("raster_bwd", R._backward, offsets, rec, irect, last, trans, gc, gd, ga, W, H, tile)
    out = tm("reduce", R._reduce, inst, grad, n)
    tm("project_bwd", P.project_bwd, m, q, s, w2c, fx, fy, cx, cy, W, H, near, filt, comp,
       np.ascontiguousarray(out[:, 0:2]), np.ascontiguousarray(out[:, 2:5]), np.ascontiguousarray(out[:, 9]),
       np.ascontiguousarray(out[:, 5] * o))
    tm("sh_bwd", P.sh_bwd, sh, m, campos, 3, col, np.ascontiguousarray(out[:, 6:9]))


def _rect_pairs(offsets, irect, W, H, tile) -> int:
    """Pixel-Gaussian pairs inside the instances' rectangles clipped to their tiles: the pairs
    the kernels test."""
    import numpy as np
    ntx = -(-W // tile)
    t = np.repeat(np.arange(len(offsets) - 1), np.diff(offsets))
    ox, oy = (t % ntx) * tile, (t // ntx) * tile
    w = np.minimum(irect[:, 1], np.minimum(ox + tile, W) - 1) - np.maximum(irect[:, 0], ox) + 1
    h = np.minimum(irect[:, 3], np.minimum(oy + tile, H) - 1) - np.maximum(irect[:, 2], oy) + 1
    return int((np.maximum(w, 0).astype(np.int64) * np.maximum(h, 0)).sum())


def _stage_profile(scene, cam, repeats: int, baseline=None) -> dict:
    """Median ms and peak memory per kernel stage of the CPU path, called directly (no torch
    glue); with ``baseline`` (a core/render package), its stages too, interleaved on the same
    inputs."""
    import gc as gc_
    import numpy as np
    from auto3r.core.render import project_cpu as P
    from auto3r.core.render import raster_cpu as R

    f = lambda t: np.ascontiguousarray(t.numpy(), dtype=np.float32)
    m, q, s, o, sh = (f(scene[k]) for k in ("means", "quats", "scales", "opacities", "sh"))
    n = m.shape[0]
    W, H, tile = cam.width, cam.height, 16
    cam_args = (cam.center.astype(np.float64), np.ascontiguousarray(cam.w2c), float(cam.fx), float(cam.fy),
                float(cam.cx), float(cam.cy), W, H, cam.near, P.MIP_FILTER_2D, True)
    rng = np.random.default_rng(1)
    gc = rng.normal(size=(H, W, 3)).astype(np.float32)
    gd = rng.normal(size=(H, W)).astype(np.float32)
    ga = rng.normal(size=(H, W)).astype(np.float32)
    times: dict[str, list] = {}
    mem: dict[str, int] = {}
    measure_memory = False

    def tm(name, fn, *a):
        if measure_memory:  # one extra pass: the resident memory each stage adds at its peak
            gc_.collect()
            _malloc_trim()
            with open("/proc/self/clear_refs", "w") as fh:
                fh.write("5")
            base = _proc_status()["VmRSS"]
            out = fn(*a)
            mem[name] = _proc_status()["VmHWM"] - base
            return out
        t0 = time.perf_counter()
        out = fn(*a)
        times.setdefault(name, []).append(1e3 * (time.perf_counter() - t0))
        return out

    def tm_base(name, fn, *a):
        return tm("baseline/" + name, fn, *a)

    args = (m, q, s, o, sh, cam_args, W, H, tile, gc, gd, ga, n)
    info = {}
    for it in range(repeats + 3):
        measure_memory = it == repeats + 2 and os.path.exists("/proc/self/clear_refs")
        if it == repeats + 2 and not measure_memory:
            break
        offsets, irect, radii = _new_stages(P, R, tm, *args)
        if baseline is not None:
            _old_stages(baseline.project_cpu, baseline.raster_cpu, tm_base, *args)
        if it < 2:  # warm-up (cache load / JIT)
            times.clear()
        if it == 0:
            info = {"n_instances": int(offsets[-1]), "n_visible": int((radii > 0).sum()),
                    "n_pairs": _rect_pairs(offsets, irect, W, H, tile)}
    split = lambda d, base: {k.removeprefix("baseline/"): v for k, v in d.items() if k.startswith("baseline/") == base}
    med = {k: statistics.median(v) for k, v in times.items()}
    raster = ("bin", "gather", "raster_fwd", "raster_bwd", "reduce")
    for key, base in (("", False), ("baseline_", True)):
        if base and baseline is None:
            continue
        st = split(med, base)
        info[key + "stages_ms"] = st
        info[key + "stages_sum_ms"] = sum(st.values())
        info[key + "raster_sum_ms"] = sum(st[k] for k in raster)
        if mem:
            info[key + "stages_peak_mb"] = {k: v / 2 ** 20 for k, v in split(mem, base).items()}
    return info


def machine_floor(nthreads: int) -> dict:
    """This machine's peak rates for the floor in docs/rasterizer_profile.md: float32 FMA
    throughput (8-lane vectors, 8 independent chains per thread) and memory bandwidth (a 256 MB
    scale-copy, bytes read + written), with ``nthreads`` threads."""
    import numba as nb
    import numpy as np
    from auto3r.core.render.raster_cpu import hsum, row_dx

    @nb.njit(parallel=True, fastmath={"contract"})  # no reassociation: the chains stay chains
    def fma(n, lanes_out):
        for t in nb.prange(lanes_out.shape[0]):
            x = row_dx() * np.float32(1e-3) + np.float32(0.999)
            a0 = a1 = a2 = a3 = a4 = a5 = a6 = a7 = x
            for _ in range(n):
                a0 = a0 * x + x; a1 = a1 * x + x; a2 = a2 * x + x; a3 = a3 * x + x
                a4 = a4 * x + x; a5 = a5 * x + x; a6 = a6 * x + x; a7 = a7 * x + x
            lanes_out[t] = hsum(a0 + a1 + a2 + a3 + a4 + a5 + a6 + a7)

    @nb.njit(parallel=True)
    def scale(a, b):
        for i in nb.prange(a.shape[0]):
            b[i] = a[i] * np.float32(1.5)

    out = np.zeros(nthreads, np.float32)
    n = 20_000_000
    fma(10, out)
    best = min(_timed(fma, n, out) for _ in range(3))
    flops = nthreads * n * 8 * 8 * 2 / best
    a = np.ones(64 * 2 ** 20, np.float32)
    b = np.empty_like(a)
    scale(a, b)
    best = min(_timed(scale, a, b) for _ in range(5))
    return {"threads": nthreads, "fma_gflops": flops / 1e9, "bandwidth_gbs": 2 * a.nbytes / best / 1e9,
            "method": "numba: 8-lane float32 FMA chains (8 per thread, fastmath contract only); "
                      "b = 1.5 a over 256 MB float32 (read + write bytes / time); best of 3 / 5"}


def _timed(fn, *a):
    t0 = time.perf_counter()
    fn(*a)
    return time.perf_counter() - t0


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

    if cfg["backend"] == "floor":
        return machine_floor(nthreads)
    W, H, N, backend = cfg["width"], cfg["height"], cfg["n"], cfg["backend"]
    scene, spacing = make_scene(N)
    cam = make_camera(W, H)
    rng = np.random.default_rng(2)
    wc = torch.tensor(rng.normal(size=(H, W, 3)), dtype=torch.float32)
    wd = torch.tensor(rng.normal(size=(H, W)) * 0.1, dtype=torch.float32)
    wa = torch.tensor(rng.normal(size=(H, W)), dtype=torch.float32)
    bk = {"torch": Backend.TORCH, "tiled": Backend.TILED}.get(backend, Backend.CPU)
    rec = {"backend": backend, "nn_spacing": spacing}
    baseline = load_baseline(cfg["baseline"]) if cfg.get("baseline") else None
    if backend == "cpu-baseline":  # the baseline revision's render(), end to end
        render, bk = baseline.render, baseline.Backend.CPU
        rec["baseline"] = cfg["baseline"]

    params = {k: v.clone().requires_grad_() for k, v in scene.items()}

    def it(render=render, bk=bk):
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
            m2, _, _, radii, _ = project_torch(scene["means"], scene["quats"], scene["scales"], scene["opacities"],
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
    elif backend == "tiled":   # the CUDA path (plain torch, tiled, checkpointed), here on the CPU
        warmup, repeats, budget = 1, cfg["ref_repeats"], cfg["ref_budget_s"]
    else:
        warmup, repeats, budget = 3, cfg["cpu_repeats"], cfg["cpu_budget_s"]
        if backend == "cpu" and cfg.get("profile", True):
            rec.update(_stage_profile(scene, cam, max(5, repeats // 3), baseline))

    pm = PeakMemory().start()
    rec.update(_time_iters(it, warmup, repeats, budget))
    rec["peak_mem_mb"] = pm.stop() / 2 ** 20
    rec["peak_mem_method"] = pm.method
    if backend == "cpu" and baseline is not None:   # A/B in this process, iterations alternating
        rec["interleaved"] = _interleaved(lambda: it()[2], lambda: it(baseline.render, baseline.Backend.CPU)[2],
                                          repeats, 2 * budget)
    rec["numba_threads"] = numba.get_num_threads()
    rec["torch_threads"] = torch.get_num_threads()
    if backend != "torch":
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
    ap.add_argument("--tiled", action="store_true", help="also time the tiled torch rasterizer (the CUDA "
                    "path) on the CPU: its time and peak memory beside the dense reference's")
    ap.add_argument("--no-profile", action="store_true", help="skip the per-stage profile")
    ap.add_argument("--baseline", default=BASELINE_REV,
                    help="git revision whose core/render is the baseline (default: %(default)s)")
    ap.add_argument("--no-baseline", action="store_true", help="skip the baseline renderer")
    ap.add_argument("--floor", action="store_true", help="also measure this machine's FMA rate and memory bandwidth")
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
    floor = None
    if args.floor:
        floor = run_worker({"backend": "floor", "threads": args.threads})
        print(f"floor: {floor.get('fma_gflops', 0):.0f} GFLOP/s float32 FMA, "
              f"{floor.get('bandwidth_gbs', 0):.1f} GB/s memory ({args.threads} threads)", flush=True)
    for i in order:
        w, h, n = configs[i]
        base = dict(width=w, height=h, n=n, threads=args.threads, cpu_repeats=cpu_repeats,
                    cpu_budget_s=20.0, ref_repeats=ref_repeats, ref_budget_s=90.0,
                    ref_max_s=args.ref_max_s, ref_max_gb=ref_max_gb, profile=not args.no_profile,
                    baseline=None if args.no_baseline else args.baseline)
        cpu = run_worker(dict(base, backend="cpu"))
        old = None if args.no_baseline else run_worker(dict(base, backend="cpu-baseline"))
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
        tiled = run_worker(dict(base, backend="tiled")) if args.tiled else None
        rec = {"config": f"{w}x{h}@{n}", "width": w, "height": h, "n_gaussians": n,
               "headline": (w, h, n) == HEADLINE, "sh_degree": 3, "threads": args.threads,
               "cpu": cpu, "cpu_baseline": old, "reference": ref, "tiled": tiled}
        if tiled and "fwd_bwd_ms" in tiled:
            print(f"{'':>14}  tiled torch (the CUDA path, on this CPU): fwd+bwd {tiled['fwd_bwd_ms']['median']:.0f} ms, "
                  f"peak {tiled['peak_mem_mb']:.0f} MB" + (f"; dense reference {ref['peak_mem_mb']:.0f} MB measured"
                  if ref and ref.get("peak_mem_mb") else f"; dense reference est. {ref['ref_est_gb']:.1f} GB"
                  if ref and ref.get("ref_est_gb") else ""), flush=True)
        if old and "fwd_bwd_ms" in old and "fwd_bwd_ms" in cpu:
            rec["new_over_baseline_median"] = cpu["fwd_bwd_ms"]["median"] / old["fwd_bwd_ms"]["median"]
            rec["new_over_baseline_min"] = cpu["fwd_bwd_ms"]["min"] / old["fwd_bwd_ms"]["min"]
            if "best_block_median" in cpu["fwd_bwd_ms"] and "best_block_median" in old["fwd_bwd_ms"]:
                rec["new_over_baseline_best_block"] = (cpu["fwd_bwd_ms"]["best_block_median"]
                                                       / old["fwd_bwd_ms"]["best_block_median"])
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
                "loss": "sum(w_c * color) + sum(w_d * depth) + sum(w_a * alpha), fixed random weights",
                "floor": floor,
                "baseline": None if args.no_baseline else
                f"core/render at {args.baseline} (its render() end to end; its stages on the same inputs)"}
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
    c, r, b = rec["cpu"], rec["reference"] or {}, rec.get("cpu_baseline") or {}
    if "error" in c:
        print(f"{rec['config']}: CPU worker failed:\n{c['error']}", flush=True)
        return
    rs = (f"ref fwd+bwd {r['fwd_bwd_ms']['median']:.0f} ms ({r['repeats']}x)" if "fwd_bwd_ms" in r
          else f"ref skipped: {r.get('skipped') or r.get('error', 'not run')}")
    bbb = (b.get("fwd_bwd_ms") or {}).get("best_block_median")
    bs = (f"baseline {b['fwd_bwd_ms']['median']:.1f} ms" + (f" (best block {bbb:.1f})" if bbb else "") + "  | "
          if "fwd_bwd_ms" in b else "")
    bb = c["fwd_bwd_ms"].get("best_block_median")
    il = c.get("interleaved")
    if il:
        bs += (f"interleaved {il['new_ms']:.1f} / {il['baseline_ms']:.1f} ms = {il['ratio']:.2f}x  | ")
    print(f"{rec['config']:>14}: cpu fwd+bwd median {c['fwd_bwd_ms']['median']:.1f} ms  min {c['fwd_bwd_ms']['min']:.1f}"
          + (f"  best {BLOCK}-block median {bb:.1f}" if bb else "") +
          f"  | {bs}{rs}  | load {c['loadavg_before'][0]:.2f}", flush=True)


def _print_table(records):
    cols = ("config", "inst", "cpu fwd", "cpu bwd", "cpu f+b", "cpu f+b min", "cpu MB", "base f+b", "new/base",
            "ref fwd", "ref bwd", "ref f+b", "ref MB", "speedup", "load1")
    row = "{:>14} {:>8} " + "{:>9} " * 4 + "{:>7} {:>9} {:>8} " + "{:>9} " * 3 + "{:>7} {:>8} {:>6}"
    print(row.format(*cols))
    for rec in records:
        c, r, b = rec["cpu"], rec["reference"] or {}, rec.get("cpu_baseline") or {}
        if "error" in c:
            print(f"{rec['config']:>14} CPU worker failed")
            continue
        g = lambda d, k, s="median": d[k][s] if k in d else None
        print(row.format(
            rec["config"], c.get("n_instances", "-"), fmt(g(c, "fwd_ms")), fmt(g(c, "bwd_ms")),
            fmt(g(c, "fwd_bwd_ms")), fmt(g(c, "fwd_bwd_ms", "min")), fmt(c.get("peak_mem_mb"), ".0f"),
            fmt(g(b, "fwd_bwd_ms")), fmt(rec.get("new_over_baseline_median"), ".2f"),
            fmt(g(r, "fwd_ms"), ".0f"), fmt(g(r, "bwd_ms"), ".0f"), fmt(g(r, "fwd_bwd_ms"), ".0f"),
            fmt(r.get("peak_mem_mb"), ".0f"),
            fmt(rec.get("speedup_fwd_bwd_median"), ".0f") + ("x" if rec.get("speedup_fwd_bwd_median") else ""),
            f"{c['loadavg_before'][0]:.2f}"))
    skipped = [(rec["config"], rec["reference"]["skipped"]) for rec in records
               if rec["reference"] and rec["reference"].get("skipped")]
    for cfg, why in skipped:
        print(f"  torch reference skipped for {cfg}: {why}")
    print("  times in ms (median over repeats after warm-up), speedup = ref / cpu median fwd+bwd; "
          "base = render() of the baseline revision; MB = peak RSS increase during the timed runs; "
          "load1 = 1-min load average before the config")
    for rec in records:
        c = rec["cpu"]
        if "stages_ms" not in c:
            continue
        print(f"\n  {rec['config']} CPU stages: ms (peak MB)" + ("  | baseline ms (peak MB)" if "baseline_stages_ms" in c else ""))
        pk, bst, bpk = c.get("stages_peak_mb", {}), c.get("baseline_stages_ms", {}), c.get("baseline_stages_peak_mb", {})
        st = c["stages_ms"]
        for k in list(st) + [k for k in bst if k not in st]:
            new = f"{st[k]:8.2f} ({fmt(pk.get(k), '.1f')})" if k in st else f"{'-':>8}"
            old = f"  | {bst[k]:8.2f} ({fmt(bpk.get(k), '.1f')})" if k in bst else ""
            print(f"    {k:>12} {new}{old}")
        for name, key in (("raster sum", "raster_sum_ms"), ("sum", "stages_sum_ms")):
            old = f"  | {c['baseline_' + key]:8.2f}" if bst else ""
            print(f"    {name:>12} {c[key]:8.2f}{old}")
    _print_scaling(records)


def scaling_rows(records):
    """Per configuration: the cost per unit of the work that drives it (pixel-Gaussian pairs for
    the rasterization loops, Gaussians for the per-Gaussian stages, instances for the rest)."""
    rows = []
    for rec in records:
        c = rec["cpu"]
        st = c.get("stages_ms")
        if not st or not c.get("n_pairs"):
            continue
        per_pair = sum(st[k] for k in PER_PAIR)
        per_g = sum(st[k] for k in PER_GAUSSIAN)
        rest = c["stages_sum_ms"] - per_pair - per_g
        rows.append({"config": rec["config"], "pixels": rec["width"] * rec["height"], "gaussians": rec["n_gaussians"],
                     "instances": c["n_instances"], "pairs": c["n_pairs"],
                     "raster_ms": per_pair, "ns_per_pair": 1e6 * per_pair / c["n_pairs"],
                     "per_gaussian_ms": per_g, "ns_per_gaussian": 1e6 * per_g / rec["n_gaussians"],
                     "bin_gather_reduce_ms": rest, "ns_per_instance": 1e6 * rest / c["n_instances"],
                     "stages_sum_ms": c["stages_sum_ms"]})
    return rows


def _print_scaling(records):
    rows = scaling_rows(records)
    if not rows:
        return
    print("\n  scaling: raster = raster_fwd + raster_bwd per pixel-Gaussian pair tested; per-Gaussian ="
          " " + " + ".join(PER_GAUSSIAN) + " per Gaussian; rest = bin + gather + reduce per instance")
    head = "{:>16} {:>9} {:>8} {:>9} {:>10} {:>10} {:>8} {:>10} {:>8} {:>9} {:>8} {:>9}"
    print(head.format("config", "pixels", "N", "inst", "pairs", "raster ms", "ns/pair", "per-G ms", "ns/G",
                      "rest ms", "ns/inst", "sum ms"))
    for r in rows:
        print(head.format(r["config"], r["pixels"], r["gaussians"], r["instances"], r["pairs"],
                          f"{r['raster_ms']:.2f}", f"{r['ns_per_pair']:.2f}", f"{r['per_gaussian_ms']:.2f}",
                          f"{r['ns_per_gaussian']:.1f}", f"{r['bin_gather_reduce_ms']:.2f}",
                          f"{r['ns_per_instance']:.1f}", f"{r['stages_sum_ms']:.1f}"))


if __name__ == "__main__":
    sys.exit(main())
