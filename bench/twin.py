"""The digital twin against Blender captures: what a live arm and camera cost the asset.

    OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1 .venv/bin/python bench/twin.py --objects suzanne,duck,bunny \
        --seeds 0 --out out/bench/twin --json bench/results/twin/twin.json

Each row is one complete headless scan through the product's front end (auto3r_addon.api.scan) of
the robot layout, the planned tour, same cameras (``--distance`` fixed so the D435's 0.2 m
minimum range holds for both), evaluated on the same held-out Blender renders:

- ``blender``: Cycles renders at the training size (the reference);
- ``twin-exact``: the twin (piper_sdk on a virtual CAN bus, a pyrealsense2 software D435 that
  Cycles renders for at 640x480 on a table top, the mask from depth) with no pose error: what
  the camera path itself costs (resampling, depth noise, the depth mask);
- ``twin``: the twin's arm and mount errors on (auto3r_addon/live.py TWIN_ERRORS), poses taken
  as the joints report them, no refinement;
- ``twin-refine``: the same with pose refinement (``--pose-refine on``, experimental);
- ``twin-cal``: ``auto3r calibrate`` on the twin first (the board where the object stands), then
  the scan with that calibration: the workflow docs/robot.md gives a user;
- then the ``twin-cal`` recording replayed (``--capture replay``): the same asset, bit for bit?

Scans are cached in OUT/OBJECT_SEEDxx_ROW (delete to rerun). ``--validation-views N``: the
scans' own estimate measured on N validation views (the twin's Blender renders, as the test
views); the table gives each row's estimate error against the test views. Variants of the refinement:
``--pose-opt start=0.1 --pose-opt shared=false`` (core/training/poses.py PoseConfig fields) and
``--no-errors`` (the twin without pose errors for every row), each into its own --out.
"""
from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path
import time

import numpy as np

from common import expand_objects, finish, parse_seeds, resolve_object, write_json

ROWS = ("blender", "twin-exact", "twin", "twin-refine", "twin-cal")
BASE = dict(layout="robot", object_size=0.10, robot_distance=0.35, distance=0.255, views=12, candidates=24)
NO_ERRORS = {"mount": "0 0 0 0 0 0", "joint_offsets_deg": (0.0,) * 6, "joint_noise_deg": 0.0}


def row_config(row: str, seed: int, preset: str, recording: str = "", validation: int = -1):
    from auto3r.core.scan import ScanConfig
    live = {"blender": {}, "twin-exact": {"capture": "twin", "pose_refine": "off"},
            "twin": {"capture": "twin", "pose_refine": "off"}, "twin-refine": {"capture": "twin", "pose_refine": "on"},
            "twin-cal": {"capture": "twin", "calibration": recording, "pose_refine": "off"},
            "replay": {"capture": "replay", "recording": recording,    # with the recorded scan's calibration
                       "calibration": str(Path(recording).parent.parent / f"{Path(recording).parent.name}_calibration.json")
                       if recording else ""}}[row]
    return ScanConfig(quality=preset, seed=seed, validation_views=validation, **BASE, **live)


def scan(obj: str, row: str, seed: int, preset: str, out: Path, recording: str = "", validation: int = -1) -> dict:
    from auto3r.auto3r_addon import api, live
    done = out / "bench_record.json"
    if done.exists():
        return json.loads(done.read_text())
    saved = dict(live.TWIN_ERRORS)
    if row == "twin-exact":
        live.TWIN_ERRORS.update(NO_ERRORS)
    if row == "twin-cal":       # the board where the object will stand: the same cameras as the other rows
        from auto3r.auto3r_addon.cli import run
        recording = str(out.parent / f"{out.name}_calibration.json")
        board_error, live.TWIN_BOARD_ERROR = live.TWIN_BOARD_ERROR, (0.0, 0.0, 0.0)
        try:
            if run(["calibrate", "--capture", "twin", "--out", recording, "--board-at",
                    f"{BASE['robot_distance']} 0 0", "--speed", "1", "--seed", str(seed)]) != 0:
                raise RuntimeError("the twin's calibration failed")
        finally:
            live.TWIN_BOARD_ERROR = board_error
    try:
        t0 = time.perf_counter()
        m = api.scan(row_config(row, seed, preset, recording, validation), object=resolve_object(obj), out=str(out),
                     overwrite=True, progress=None)
        wall = time.perf_counter() - t0
    finally:
        live.TWIN_ERRORS.clear()
        live.TWIN_ERRORS.update(saved)
    ply = out / "asset.ply"
    rec = {"object": obj, "row": row, "seed": seed, "preset": preset, "wall_seconds": wall,
           **{k: m.get(k) for k in ("psnr_mean", "psnr_worst5", "ssim_mean", "gaussians", "views",
                                    "robot_seconds", "pose_refinement", "predicted_psnr_mean", "predicted_psnr_se",
                                    "estimate_source", "validation_views")},
           "asset_sha256": hashlib.sha256(ply.read_bytes()).hexdigest() if ply.exists() else None}
    write_json(done, rec)
    return rec


def pose_variant(opts: dict) -> None:
    """Refined rows train with PoseConfig(**opts) (the benchmark's variants; the product's is the default)."""
    from dataclasses import replace
    from auto3r.core.scan import loop
    from auto3r.core.training.poses import PoseConfig
    base = loop.train_config

    def train_config(config, iterations=None):
        t = base(config, iterations)
        return replace(t, pose=PoseConfig(**opts)) if t.pose_refine else t
    loop.train_config = train_config


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--objects", default="suzanne,duck,bunny")
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--preset", default="standard")
    ap.add_argument("--rows", default=",".join(ROWS))
    ap.add_argument("--no-replay", action="store_true")
    ap.add_argument("--pose-opt", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--no-errors", action="store_true", help="the twin without pose errors in every row")
    ap.add_argument("--validation-views", type=int, default=-1,
                    help="each scan's validation views (-1: the product's auto)")
    ap.add_argument("--out", default="out/bench/twin")
    ap.add_argument("--json", default="out/bench/twin.json")
    a = ap.parse_args(argv)
    if a.pose_opt:
        pose_variant({k: json.loads(v) for k, v in (kv.split("=", 1) for kv in a.pose_opt)})
    if a.no_errors:
        from auto3r.auto3r_addon import live
        live.TWIN_ERRORS.update(NO_ERRORS)
    root, recs = Path(a.out), []
    for obj in expand_objects(a.objects):
        for seed in parse_seeds(a.seeds):
            for row in a.rows.split(","):
                recs.append(scan(obj, row, seed, a.preset, root / f"{obj}_s{seed:02d}_{row}",
                                 validation=a.validation_views))
                r = recs[-1]
                print(f"{obj:10s} s{seed} {row:12s} {r['psnr_mean']:.2f} / {r['psnr_worst5']:.2f} dB  "
                      f"{r['wall_seconds']:.0f} s", flush=True)
            if not a.no_replay and "twin-cal" in a.rows:
                src = root / f"{obj}_s{seed:02d}_twin-cal"
                r = scan(obj, "replay", seed, a.preset, root / f"{obj}_s{seed:02d}_replay", str(src / "recording"),
                         a.validation_views)
                r["identical"] = r["asset_sha256"] == json.loads((src / "bench_record.json").read_text())["asset_sha256"]
                recs.append(r)
                print(f"{obj:10s} s{seed} replay       identical asset: {r['identical']}", flush=True)
    table(recs)
    write_json(Path(a.json), {"base": BASE, "preset": a.preset, "records": recs})
    return 0


def table(recs: list[dict]) -> None:
    by = {}
    for r in recs:
        by.setdefault(r["row"], []).append(r)
    ref = {(r["object"], r["seed"]): r["psnr_mean"] for r in by.get("blender", [])}
    print(f"\n| row | runs | PSNR mean / worst 5 % | minus blender (paired) | estimate: source, MAE / bias (dB) "
          f"|\n|---|---:|---:|---:|---:|")
    for row, rs in by.items():
        if row == "replay":
            continue
        d = [r["psnr_mean"] - ref[(r["object"], r["seed"])] for r in rs if (r["object"], r["seed"]) in ref]
        se = np.std(d, ddof=1) / np.sqrt(len(d)) if len(d) > 1 else float("nan")
        err = [r["predicted_psnr_mean"] - r["psnr_mean"] for r in rs if r.get("predicted_psnr_mean") is not None]
        src = ",".join(sorted({str(r.get("estimate_source")) for r in rs}))
        est = f"{src}, {np.mean(np.abs(err)):.2f} / {np.mean(err):+.2f}" if err else "-"
        print(f"| {row} | {len(rs)} | {np.mean([r['psnr_mean'] for r in rs]):.2f} / "
              f"{np.mean([r['psnr_worst5'] for r in rs]):.2f} | {np.mean(d):+.2f} ± {se:.2f} | {est} |")


if __name__ == "__main__":
    finish(main())
