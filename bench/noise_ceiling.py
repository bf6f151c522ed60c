# Run: .venv/bin/python bench/noise_ceiling.py --captures out/bench/presets40/duck_artist/captures/eval \
#          --object duck --json bench/results/presets/artist_2026-12-23/noise_ceiling.json
#      .venv/bin/python bench/noise_ceiling.py --captures ... --size 1024 --reference 64 --samples 16d,32d
"""How close can any asset come to the scan's ground truth? The evaluation views of a scan are
Cycles renders at the preset's samples without denoising; this renders three of them again from
the same cameras (512 spp denoised as the clean reference, 32 spp with another seed, 32 spp
denoised) and prints PSNR / SSIM between them: the stored views against the clean reference are
the ceiling of any asset's score. ``--size`` and ``--samples`` time other capture settings and score
them against the clean reference (how many samples a denoised capture needs at 1024 px)."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from common import finish, resolve_object, write_json


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--captures", required=True, help="a scan's captures/eval folder")
    ap.add_argument("--object", default="duck")
    ap.add_argument("--views", default="0,5,10")
    ap.add_argument("--size", type=int, default=0, help="render at this long side (default: the views')")
    ap.add_argument("--reference", type=int, default=512, help="samples of the clean reference (denoised)")
    ap.add_argument("--samples", default="", help="also time and score these settings against the "
                    "reference, e.g. 16d,32d,32 (d: denoised)")
    ap.add_argument("--json", default="out/bench/noise_ceiling.json")
    args = ap.parse_args()
    import time
    from auto3r.auto3r_addon.capture import CaptureStage, RenderSettings
    from auto3r.auto3r_addon.scene import import_mesh
    from auto3r.core.assets.captures import load_views
    from auto3r.core.metrics import psnr, ssim
    views = load_views(Path(args.captures))
    idx = [int(i) for i in args.views.split(",")]
    side = max(views[0].camera.width, views[0].camera.height)
    size = args.size or side
    obj = import_mesh(resolve_object(args.object))
    seconds = {}

    def shots(samples, seed, denoise):
        t0 = time.perf_counter()
        with CaptureStage(obj, RenderSettings(resolution=size, samples=samples, seed=seed, denoise=denoise)) as st:
            out = [st.capture(views[i].camera.scaled_long_side(size), f"n{i}").composite((1, 1, 1)) for i in idx]
        seconds[f"{samples}{'d' if denoise else ''}"] = round((time.perf_counter() - t0) / len(idx), 2)
        return out

    def cmp(a, b):
        return [round(float(np.mean([psnr(x, y) for x, y in zip(a, b)])), 2),
                round(float(np.mean([ssim(x, y) for x, y in zip(a, b)])), 4)]

    ref = shots(args.reference, 7, True)
    res = {}
    if size == side:
        stored = [views[i].composite((1, 1, 1)) for i in idx]
        again, denoised = shots(32, 1, False), shots(32, 1, True)
        res = {f"stored (32 spp) vs {args.reference} spp denoised": cmp(stored, ref),
               "32 spp seed 0 vs seed 1": cmp(stored, again),
               f"32 spp denoised vs {args.reference} spp denoised": cmp(denoised, ref)}
    for spec in [x for x in args.samples.split(",") if x]:
        res[f"{spec} vs {args.reference} spp denoised"] = cmp(shots(int(spec.rstrip("d")), 1, spec.endswith("d")), ref)
    print(f"{size} px\n| pair | PSNR | SSIM |\n|---|---:|---:|")
    for k, (p, q) in res.items():
        print(f"| {k} | {p:.2f} | {q:.4f} |")
    print("seconds per capture:", seconds)
    print(f"wrote {write_json(args.json, {'benchmark': 'noise_ceiling', 'captures': args.captures, 'views': idx, 'size': size, 'pairs': res, 'seconds_per_capture': seconds})}")
    finish()


if __name__ == "__main__":
    main()
