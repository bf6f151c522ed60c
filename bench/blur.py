# Run: .venv/bin/python bench/blur.py [--json bench/results/blur.json]
"""The SSIM loss on the CPU, forward + backward, one (H, W, 3) float32 image at the sizes the
presets train at:

- ``product``: SSIM and its written-out gradient in numba kernels (core/training/losses.py,
  core/render/blur_cpu.py);
- ``fused+conv``: the same gradient in torch, with its depthwise convolutions (the GPU's path);
- ``autograd+conv``: autograd through the convolutions (the loss before 2026-12-24,
  ``ssim_map_reference``);

and the blur alone (the 15 channels of SSIM's statistics). The variants alternate in one
process, so the ratios hold on a noisy machine; each number is the lower of two medians.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from common import finish, write_json


def _median_ms(fn, repeats: int) -> float:
    fn()                                     # compile / warm up
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return float(np.median(out) * 1e3)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="128,256,512,1024")
    ap.add_argument("--repeats", type=int, default=20, help="at 128 px; fewer at larger sizes")
    ap.add_argument("--threads", type=int, default=0, help="torch and numba threads (0: the product's)")
    ap.add_argument("--json", default="out/bench/blur.json")
    a = ap.parse_args(argv)
    import torch
    from auto3r.core import threads
    from auto3r.core.render.blur_cpu import separable_blur
    from auto3r.core.training import losses as L
    if a.threads:
        threads.set_threads(a.threads)
    gen = torch.Generator().manual_seed(0)
    loss = {"product": lambda i, t: 1 - L.ssim_map(i, t).mean(),
            "fused+conv": lambda i, t: 1 - L.ssim_map(i, t).mean(),
            "autograd+conv": lambda i, t: 1 - L.ssim_map_reference(i, t).mean()}
    rows = []
    try:
        for n in (int(s) for s in a.sizes.split(",")):
            img = torch.rand(n, n, 3, generator=gen).requires_grad_(True)
            gt = torch.rand(n, n, 3, generator=gen)
            stats = torch.rand(1, 15, n, n, generator=gen)       # SSIM's five statistics, 3 channels
            g = L._window_1d(11, 1.5, torch.float32, "cpu")
            reps = max(3, a.repeats * 128 // n)
            row = {"size": n}
            for _ in range(2):               # alternating, twice
                for name, blur in (("numba", lambda: separable_blur(stats[0].numpy(), g.numpy())),
                                   ("conv", lambda: L._blur_conv(stats, g))):
                    b = _median_ms(blur, reps)
                    row[f"blur_{name}_ms"] = min(b, row.get(f"blur_{name}_ms", b))
                for name, f in loss.items():
                    L._cpu_kernels = name == "product"
                    t = _median_ms(lambda: torch.autograd.grad(f(img, gt), img), reps)
                    row[f"ssim_{name}_ms"] = min(t, row.get(f"ssim_{name}_ms", t))
            rows.append(row)
    finally:
        L._cpu_kernels = True
    print("| px | blur (forward): numba / conv ms | SSIM fwd+bwd: product / fused+conv / autograd+conv ms "
          "| product vs before |\n|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['size']} | {r['blur_numba_ms']:.2f} / {r['blur_conv_ms']:.2f} | {r['ssim_product_ms']:.2f} / "
              f"{r['ssim_fused+conv_ms']:.2f} / {r['ssim_autograd+conv_ms']:.2f} | "
              f"{r['ssim_autograd+conv_ms'] / r['ssim_product_ms']:.1f}x faster |")
    write_json(a.json, {"threads": torch.get_num_threads(), "rows": rows})
    return 0


if __name__ == "__main__":
    finish(main())
