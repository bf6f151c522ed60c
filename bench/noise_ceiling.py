# Run: .venv/bin/python bench/noise_ceiling.py --captures out/bench/presets40/duck_artist/captures/eval \
#          --object duck --json bench/results/presets/artist_2026-12-23/noise_ceiling.json
"""How close can any asset come to the scan's ground truth? The evaluation views of a scan are
Cycles renders at the preset's samples without denoising; this renders three of them again from
the same cameras (512 spp denoised as the clean reference, 32 spp with another seed, 32 spp
denoised) and prints PSNR / SSIM between them: the stored views against the clean reference are
the ceiling of any asset's score."""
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
    ap.add_argument("--json", default="out/bench/noise_ceiling.json")
    args = ap.parse_args()
    from auto3r.auto3r_addon.capture import CaptureStage, RenderSettings
    from auto3r.auto3r_addon.scene import import_mesh
    from auto3r.core.assets.captures import load_views
    from auto3r.core.metrics import psnr, ssim
    views = load_views(Path(args.captures))
    idx = [int(i) for i in args.views.split(",")]
    side = max(views[0].camera.width, views[0].camera.height)
    obj = import_mesh(resolve_object(args.object))

    def shots(samples, seed, denoise):
        with CaptureStage(obj, RenderSettings(resolution=side, samples=samples, seed=seed, denoise=denoise)) as st:
            return [st.capture(views[i].camera, f"n{i}").composite((1, 1, 1)) for i in idx]

    def cmp(a, b):
        return [round(float(np.mean([psnr(x, y) for x, y in zip(a, b)])), 2),
                round(float(np.mean([ssim(x, y) for x, y in zip(a, b)])), 4)]

    stored = [views[i].composite((1, 1, 1)) for i in idx]
    ref, again, denoised = shots(512, 7, True), shots(32, 1, False), shots(32, 1, True)
    res = {"stored (32 spp) vs 512 spp denoised": cmp(stored, ref), "32 spp seed 0 vs seed 1": cmp(stored, again),
           "32 spp denoised vs 512 spp denoised": cmp(denoised, ref)}
    print("| pair | PSNR | SSIM |\n|---|---:|---:|")
    for k, (p, s) in res.items():
        print(f"| {k} | {p:.2f} | {s:.4f} |")
    print(f"wrote {write_json(args.json, {'benchmark': 'noise_ceiling', 'captures': args.captures, 'views': idx, 'pairs': res})}")
    finish()


if __name__ == "__main__":
    main()
