#!/usr/bin/env python3
"""Regenerate the README's robot screenshot: a robot-layout scan, then a Workbench render of
its scene mid-scan.

    .venv/bin/python tools/robot_screenshot.py [--out docs/robot.png] [--capture 6]

Runs a preview robot scan of the built-in Suzanne scaled to 12 cm (the README's example), opens
the ``scan.blend`` it leaves, goes to the timeline marker of the ``--capture``-th capture and
renders the arm, the camera path, the capture points, the table and the object with Workbench.
"""
from __future__ import annotations

import argparse
from pathlib import Path
import tempfile

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "docs" / "robot.png"))
    ap.add_argument("--capture", type=int, default=6, help="show the arm at this capture (1-based)")
    ap.add_argument("--width", type=int, default=960)
    ap.add_argument("--height", type=int, default=640)
    args = ap.parse_args(argv)

    import bpy
    from auto3r.auto3r_addon import api
    from auto3r.auto3r_addon.robot_rig import render_rig_workbench
    from auto3r.core.scan import ScanConfig

    out = Path(tempfile.mkdtemp(prefix="auto3r_robot_shot_"))
    api.scan(ScanConfig(layout="robot", object_size=0.12, quality="preview", views=10), out=out / "scan",
             progress=None)
    bpy.ops.wm.open_mainfile(filepath=str(out / "scan" / "robot" / "scan.blend"))
    scene = bpy.context.scene
    markers = sorted(scene.timeline_markers, key=lambda m: m.frame)
    marker = markers[min(max(args.capture, 1), len(markers)) - 1]
    scene.frame_set(marker.frame)
    path = render_rig_workbench(args.out, scene, (args.width, args.height))
    print(f"wrote {path} (frame {marker.frame}, capture {marker.name})")
    import shutil
    shutil.rmtree(out, ignore_errors=True)
    return 0


if __name__ == "__main__":
    import os
    import sys
    code = main()
    sys.stdout.flush()
    os._exit(code)
