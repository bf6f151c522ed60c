"""What a denoised capture costs and how clean it is, per OpenImageDenoise prefilter and sample count.

    .venv/bin/python bench/denoise_settings.py --captures out/bench/presets_quiet/duck_artist/captures/eval \
        --size 1024 --json out/bench/denoise_settings_1024.json

Renders two held-out views of the object again (one capture stage, so the scene is built once),
first a 64-sample render with the guides prefiltered (ACCURATE) as the reference, then each
setting: seconds per capture and PSNR against the reference. The prefilter is how the albedo and
normal guides are treated: ACCURATE denoises them on their own first (two more denoiser runs),
FAST denoises them with the colour, NONE takes them as they are.
"""
from __future__ import annotations

import argparse
from pathlib import Path
import time

import numpy as np

from common import finish, resolve_object, write_json

SETTINGS = [("16", 16, False, None), ("16 ACCURATE", 16, True, "ACCURATE"), ("16 FAST", 16, True, "FAST"),
            ("16 NONE", 16, True, "NONE"), ("8 FAST", 8, True, "FAST"), ("32 FAST", 32, True, "FAST")]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--captures", required=True, help="a scan's captures/eval folder (its cameras)")
    ap.add_argument("--object", default="duck")
    ap.add_argument("--views", default="0,10")
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--json", default="out/bench/denoise_settings.json")
    args = ap.parse_args()
    from auto3r.auto3r_addon.capture import CaptureStage, RenderSettings
    from auto3r.auto3r_addon.scene import import_mesh
    from auto3r.core.assets.captures import load_views
    from auto3r.core.metrics import psnr
    views = load_views(Path(args.captures))
    cams = [views[int(i)].camera.scaled_long_side(args.size) for i in args.views.split(",")]
    obj = import_mesh(resolve_object(args.object))
    rows = {}
    with CaptureStage(obj, RenderSettings(resolution=args.size, samples=16, seed=1, denoise=True)) as st:
        cy = st.capturer.scene.cycles

        def shots(label, samples, denoise, prefilter):
            cy.samples, cy.use_denoising = samples, denoise
            if denoise:
                cy.denoising_prefilter = prefilter
            t0 = time.perf_counter()
            out = [st.capture(c, f"{label.replace(' ', '_')}_{i}").composite((1, 1, 1)) for i, c in enumerate(cams)]
            rows[label] = {"seconds": (time.perf_counter() - t0) / len(cams)}
            return out

        shots("warm-up", 1, False, None)
        ref = shots("reference: 64 ACCURATE", 64, True, "ACCURATE")
        for label, samples, denoise, prefilter in SETTINGS:
            imgs = shots(label, samples, denoise, prefilter)
            rows[label]["psnr_vs_reference"] = float(np.mean([psnr(a, b) for a, b in zip(imgs, ref)]))
    del rows["warm-up"]
    print(f"{args.size} px, {len(cams)} views\n| samples, prefilter | s a capture | PSNR vs the reference |\n|---|---:|---:|")
    for k, v in rows.items():
        print(f"| {k} | {v['seconds']:.2f} | {v['psnr_vs_reference']:.2f} |" if "psnr_vs_reference" in v
              else f"| {k} | {v['seconds']:.2f} | - |")
    print(f"wrote {write_json(args.json, {'benchmark': 'denoise_settings', 'size': args.size, 'captures': args.captures, 'rows': rows})}")
    finish()


if __name__ == "__main__":
    main()
