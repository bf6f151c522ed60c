# Run: .venv/bin/python bench/world_map.py --json out/bench/world_map.json
"""Cycles' world importance map: what its resolution costs and what it buys.

Every scan renders its captures under one of Blender's bundled HDRIs (1024 x 512). Before the
first render of a scene Cycles builds an importance map of the environment; its ``AUTOMATIC``
size is 4096 wide. For each map size (AUTOMATIC and MANUAL widths), in a fresh scene each time:
the first render's wall time (the map's cost; a 32 px, 4-sample capture), and the noise of a
128 px, 32-sample capture of a smooth Suzanne as PSNR against a 1024-sample render of the same
view (3 seeds, mean): a coarser map samples the light less well and renders noisier. Captures
go through the product's own capturer (auto3r_addon/capture.py); its own setting is printed first.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from common import finish, write_json

SIZES = ("auto", 4096, 2048, 1024, 512)


def _scene():
    import bpy
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.mesh.primitive_monkey_add()
    bpy.ops.object.shade_smooth()


def _capture(size, resolution: int, samples: int, seed: int, hdri: str) -> tuple[np.ndarray, float, str]:
    import bpy
    from auto3r.auto3r_addon.capture import BlenderCapturer, RenderSettings
    from auto3r.core.cameras import look_at
    _scene()
    with BlenderCapturer(bpy.context.scene, RenderSettings(resolution=resolution, samples=samples, hdri=hdri,
                                                           seed=seed)) as cap:
        w = bpy.context.scene.world.cycles
        shipped = f"{w.sampling_method} {w.sample_map_resolution}"
        if size == "auto":
            w.sampling_method = "AUTOMATIC"
        elif size is not None:
            w.sampling_method, w.sample_map_resolution = "MANUAL", int(size)
        cam = cap.camera(look_at(np.array([0.0, -3.5, 1.0]), np.zeros(3)))
        t = time.perf_counter()
        rgb = np.asarray(cap.capture(cam, "v").rgb, dtype=np.float64)
        return rgb, time.perf_counter() - t, shipped


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--hdris", default="studio,courtyard")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--json", default="out/bench/world_map.json")
    args = ap.parse_args()
    rows, shipped = [], None
    for hdri in args.hdris.split(","):
        ref = _capture("auto", 128, 1024, 99, hdri)[0]
        for size in SIZES:
            first = min(_capture(size, 32, 4, 0, hdri)[1] for _ in range(2))
            psnr = []
            for seed in range(args.seeds):
                rgb, _, shipped = _capture(size, 128, 32, seed, hdri)
                psnr.append(float(-10 * np.log10(np.mean((rgb - ref) ** 2))))
            rows.append({"hdri": hdri, "map": str(size), "first_render_s": round(first, 3),
                         "psnr_vs_1024spp": round(float(np.mean(psnr)), 3), "psnr_seeds": psnr})
    print(f"shipped: {shipped}\n")
    print("| HDRI | map width | first render s | PSNR vs 1024 spp (dB) |\n|---|---|---:|---:|")
    for r in rows:
        print(f"| {r['hdri']} | {r['map']} | {r['first_render_s']:.2f} | {r['psnr_vs_1024spp']:.2f} |")
    write_json(args.json, {"shipped": shipped, "rows": rows})
    finish(0)


if __name__ == "__main__":
    main()
