# Run: python bench/gpu.py --json out/bench/gpu.json [--configs 128x128@20000,...]   (needs CUDA)
"""Forward+backward of render() on a CUDA device: the tiled torch rasterizer (Backend.TILED, what
Backend.AUTO picks there) in float32, against the dense torch reference (Backend.TORCH) where it
fits in the device's memory, on bench/rasterizer.py's scene (tangent discs on a unit sphere, SH
degree 3) and loss. Times are medians after a warm-up, each iteration synchronised; peak memory is
torch.cuda.max_memory_allocated over the timed iterations. tools/gpu_check.sh runs it on a GPU
machine beside the CUDA tests.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
import platform
import statistics
import sys
import time

from rasterizer import FULL, make_camera, make_scene, parse_configs


def time_render(backend, scene, cam, repeats: int, budget_s: float) -> dict:
    import torch
    from auto3r.core.render import render
    dev = torch.device("cuda")
    params = {k: v.to(dev).requires_grad_() for k, v in scene.items()}
    g = torch.Generator(device="cpu").manual_seed(2)
    h, w = cam.height, cam.width
    wc, wd, wa = (torch.randn(*s, generator=g).to(dev) for s in ((h, w, 3), (h, w), (h, w)))

    def it():
        for v in params.values():
            v.grad = None
        torch.cuda.synchronize()
        t0 = time.perf_counter()
        r = render(params["means"], params["quats"], params["scales"], params["opacities"], cam,
                   sh=params["sh"], sh_degree=3, backend=backend)
        loss = (r.color * wc).sum() + (r.depth * 0.1 * wd).sum() + (r.alpha * wa).sum()
        torch.cuda.synchronize()
        t1 = time.perf_counter()
        loss.backward()
        torch.cuda.synchronize()
        return t1 - t0, time.perf_counter() - t1

    it()                                   # warm-up (allocator, kernels' first launch)
    torch.cuda.reset_peak_memory_stats()
    base = torch.cuda.memory_allocated()
    fw, bw, t_start = [], [], time.perf_counter()
    for _ in range(repeats):
        a, b = it()
        fw.append(a); bw.append(b)
        if time.perf_counter() - t_start > budget_s:
            break
    tot = [a + b for a, b in zip(fw, bw)]
    return {"fwd_ms": 1e3 * statistics.median(fw), "bwd_ms": 1e3 * statistics.median(bw),
            "fwd_bwd_ms": 1e3 * statistics.median(tot), "fwd_bwd_min_ms": 1e3 * min(tot), "repeats": len(tot),
            "peak_mb": (torch.cuda.max_memory_allocated() - base) / 2 ** 20}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--configs", help="comma-separated WxH@N list (default: bench/rasterizer.py's full set)")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--budget-s", type=float, default=20.0, help="time budget per (configuration, backend)")
    ap.add_argument("--ref-max-gb", type=float, default=40.0,
                    help="skip the dense reference above this estimate (about 100 bytes per pixel-Gaussian pair)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    import torch
    if not torch.cuda.is_available():
        raise SystemExit("bench/gpu.py: no CUDA device (torch.cuda.is_available() is False)")
    from auto3r.core.render import Backend, project_torch
    configs = parse_configs(args.configs) if args.configs else FULL
    records = []
    print(f"{torch.cuda.get_device_name(0)}, torch {torch.__version__}")
    print(f"{'config':>16} {'backend':>7} {'fwd ms':>8} {'bwd ms':>8} {'f+b ms':>8} {'min':>8} {'peak MB':>9}")
    for w, h, n in configs:
        scene, _ = make_scene(n)
        cam = make_camera(w, h)
        with torch.no_grad():
            m2, _, _, radii, _ = project_torch(scene["means"], scene["quats"], scene["scales"], scene["opacities"],
                                               torch.as_tensor(cam.w2c, dtype=torch.float32),
                                               cam.fx, cam.fy, cam.cx, cam.cy, w, h, cam.near)
        ref_gb = int((radii > 0).sum()) * w * h * 100 / 2 ** 30   # dense: every visible Gaussian x every pixel
        rec = {"config": f"{w}x{h}@{n}", "width": w, "height": h, "n_gaussians": n, "dense_est_gb": ref_gb}
        for name, backend in (("tiled", Backend.TILED), ("dense", Backend.TORCH)):
            if name == "dense" and ref_gb > args.ref_max_gb:
                rec[name] = {"skipped": f"estimated {ref_gb:.0f} GB > {args.ref_max_gb:g} GB"}
                print(f"{rec['config']:>16} {name:>7}  skipped: {rec[name]['skipped']}")
                continue
            try:
                r = time_render(backend, scene, cam, args.repeats, args.budget_s)
            except torch.cuda.OutOfMemoryError as e:
                r = {"error": f"out of memory: {str(e).splitlines()[0]}"}
                torch.cuda.empty_cache()
            rec[name] = r
            if "error" in r:
                print(f"{rec['config']:>16} {name:>7}  {r['error']}")
            else:
                print(f"{rec['config']:>16} {name:>7} {r['fwd_ms']:8.2f} {r['bwd_ms']:8.2f} {r['fwd_bwd_ms']:8.2f} "
                      f"{r['fwd_bwd_min_ms']:8.2f} {r['peak_mb']:9.0f}", flush=True)
        records.append(rec)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        meta = {"device": torch.cuda.get_device_name(0), "torch": torch.__version__, "python": sys.version.split()[0],
                "platform": platform.platform(), "time": time.strftime("%Y-%m-%dT%H:%M:%S"), "dtype": "float32"}
        args.json.write_text(json.dumps({"meta": meta, "records": records}, indent=1))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
