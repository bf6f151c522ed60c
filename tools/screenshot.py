#!/usr/bin/env python3
"""Regenerate the README screenshot: a scan in the bpy module, then a Cycles render of the scene.

    .venv/bin/python tools/screenshot.py [--out docs/screenshot.png] [--quick]

Runs the add-on's own operators (Place Candidates, Start Scan) on the built-in Suzanne, then
renders the scene with Cycles (the splats drawn as splats, as the add-on's Gaussian object renders
for an artist): candidate cones coloured by the last selection step's score (blue = low, red =
high), captured views green with their capture number, and the Gaussian asset. The target mesh
is hidden in the render so the Gaussians show.
"""
from __future__ import annotations

import argparse
import math
import os
from pathlib import Path
import sys
import tempfile

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "docs" / "screenshot.png"))
    ap.add_argument("--quick", action="store_true", help="tiny budget (for testing the script)")
    ap.add_argument("--width", type=int, default=960)
    ap.add_argument("--height", type=int, default=600)
    args = ap.parse_args(argv)

    import bpy
    import numpy as np
    import auto3r
    from auto3r.auto3r_addon import candidates as C, jobs
    from auto3r.auto3r_addon.scene import build_default_object

    bpy.ops.wm.read_factory_settings(use_empty=True)
    auto3r.register()
    target = build_default_object()
    s = bpy.context.scene.auto3r
    s.output_dir = tempfile.mkdtemp(prefix="auto3r_screenshot_")
    s.method, s.selection = 'AUTO3R', 'ACTIVE'   # the active scan: cones coloured by score
    s.quality = 'CUSTOM'
    if args.quick:
        s.resolution, s.iterations, s.samples, s.views, s.candidates, s.eval_views = 32, 60, 4, 6, 16, 0
    else:
        s.resolution, s.iterations, s.samples, s.views, s.candidates, s.eval_views = 96, 2000, 16, 14, 48, 0
    bpy.ops.auto3r.place_candidates()
    bpy.ops.auto3r.start_scan(mode='BLOCKING')
    job = jobs.last_job(bpy.context.scene.name)
    print(f"[screenshot] {job.message}", flush=True)

    # the view: outside the candidate sphere, slightly above
    center = np.array(bpy.data.collections[C.COLLECTION]["auto3r_center"])
    dist = bpy.data.collections[C.COLLECTION]["auto3r_distance"]
    cam = bpy.data.objects.new("Screenshot Camera", bpy.data.cameras.new("Screenshot Camera"))
    bpy.context.scene.collection.objects.link(cam)
    az, el = math.radians(-35), math.radians(22)
    eye = center + 1.75 * dist * np.array([math.cos(el) * math.sin(az), -math.cos(el) * math.cos(az), math.sin(el)])
    from auto3r.core.cameras import Camera, look_at
    from mathutils import Matrix
    cam.matrix_world = Matrix(Camera(8, 8, 8, 8, 4, 4, look_at(eye, center)).blender_matrix_world().tolist())
    cam.data.lens = 30
    for label in (o for o in bpy.data.objects if o.name.startswith(C.LABEL_PREFIX)):
        con = label.constraints.new('TRACK_TO')  # face the screenshot camera (readable numbers)
        con.target, con.track_axis, con.up_axis = cam, 'TRACK_Z', 'UP_Y'
    scene = bpy.context.scene
    scene.camera = cam
    target.hide_render = True
    r = scene.render
    r.engine = 'CYCLES'
    scene.cycles.samples, scene.cycles.device = 32, 'CPU'
    from auto3r.auto3r_addon import splat_display
    splat_display.configure_cycles(scene)     # enough transparent bounces for the splats
    r.resolution_x, r.resolution_y, r.resolution_percentage = args.width, args.height, 100
    r.film_transparent = False
    world = bpy.data.worlds.get("Screenshot World") or bpy.data.worlds.new("Screenshot World")
    world.color = (0.05, 0.05, 0.055)
    scene.world = world
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    r.image_settings.file_format = 'PNG'
    r.filepath = str(out)
    bpy.ops.render.render(write_still=True)
    print(f"[screenshot] wrote {out}", flush=True)
    sys.stdout.flush()
    os._exit(0)  # the bpy module may crash on interpreter exit


if __name__ == "__main__":
    sys.exit(main())
