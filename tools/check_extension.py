#!/usr/bin/env python3
"""Manual check of the full extension zip (bundled wheels) in a clean Blender user folder.

    make extension LINE=3.11                         # dist/auto3r-0.1.0-py311-linux-x64.zip
    python3.11 -m venv /tmp/bare && /tmp/bare/bin/pip install bpy==5.0.1   # bpy only: no torch
    /tmp/bare/bin/python tools/check_extension.py dist/auto3r-0.1.0-py311-linux-x64.zip

Installs the zip into a fresh user folder (a temporary BLENDER_USER_* tree), checks that torch
is NOT importable before and IS imported from the extension's own wheels after, then runs the
panel's Place Candidates and Start Scan (a tiny FisherRF scan of Suzanne). Prints one JSON line
and exits 0 when everything passed. (`tests/test_extension.py` does the same for the wheel-less
zip inside the test venv.)
"""
from __future__ import annotations

import json
import os
from pathlib import Path
import subprocess
import sys
import tempfile

CHILD = r'''
import importlib, json, os, sys, time
import bpy, addon_utils
zip_path, scan_dir = sys.argv[1], sys.argv[2]
out = {}
try:
    import torch  # noqa: F401
    out["torch_before"] = torch.__file__
except ImportError:
    out["torch_before"] = None
out["install"] = sorted(bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default",
                                                                 enable_on_install=True))
module = "bl_ext.user_default.auto3r"
out["enabled"] = list(addon_utils.check(module))
import torch
out["torch_from"] = torch.__file__
scene_mod = importlib.import_module(module + ".auto3r_addon.scene")
jobs = importlib.import_module(module + ".auto3r_addon.jobs")
scene_mod.build_default_object()
s = bpy.context.scene.auto3r
s.quality, s.resolution, s.iterations, s.samples = "CUSTOM", 32, 60, 4
s.views, s.candidates, s.eval_views, s.method, s.output_dir = 6, 8, 2, "FISHERRF", scan_dir
t = time.time()
out["place"] = sorted(bpy.ops.auto3r.place_candidates())
out["scan"] = sorted(bpy.ops.auto3r.start_scan())
out["scan_s"] = round(time.time() - t, 1)
job = jobs.last_job(bpy.context.scene.name)
out["state"], out["message"] = job.state, job.message
print("RESULT " + json.dumps(out)); sys.stdout.flush(); os._exit(0)
'''


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print(__doc__)
        return 2
    zip_path = Path(argv[0]).resolve()
    with tempfile.TemporaryDirectory(prefix="auto3r_ext_") as tmp:
        env = dict(os.environ, PYTHONNOUSERSITE="1")
        for kind in ("RESOURCES", "CONFIG", "SCRIPTS", "DATAFILES", "EXTENSIONS"):
            env[f"BLENDER_USER_{kind}"] = os.path.join(tmp, "profile", kind.lower())
        proc = subprocess.run([sys.executable, "-c", CHILD, str(zip_path), os.path.join(tmp, "scan")],
                              env=env, capture_output=True, text=True, cwd=tmp)
        lines = [l for l in proc.stdout.splitlines() if l.startswith("RESULT ")]
        if not lines:
            print(proc.stdout[-3000:], proc.stderr[-3000:])
            return 1
        out = json.loads(lines[-1][7:])
        print(json.dumps(out, indent=1))
        ok = (out["torch_before"] is None and "/extensions/" in out["torch_from"]
              and out["install"] == ["FINISHED"] and out["scan"] == ["FINISHED"] and out["state"] == "DONE"
              and os.path.isfile(os.path.join(tmp, "scan", "asset.ply")))
        print("OK" if ok else "FAILED")
        return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
