"""Batch throughput: objects per hour at the default preset with 1 and 2 workers on this
machine, peak memory per worker, and the same batch on a local Ray cluster (Ray's overhead as a
ratio to the 2-worker local batch, run next to it).

    .venv/bin/python bench/batch.py --json out/bench/batch.json [--objects duck,bunny,crate,monkey]

Objects: the duck and the bunny (pybullet_data, development objects) and two of the batch test
fixtures (a textured OBJ crate, an FBX Suzanne) made by tests/batch_fixtures.py. Each
configuration is one ``auto3r batch`` command in a fresh folder, timed from start to exit; a
configuration that finished is kept in the JSON and not rerun (delete the JSON to redo it).
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import shutil
import socket
import subprocess
import sys
import time

from common import resolve_object, write_json

REPO = Path(__file__).resolve().parents[1]
FIXTURES = {"crate": "props/crate.obj", "monkey": "props/monkey.fbx", "gem": "props/gem.glb",
            "bottle": "shelf.blend:Bottle"}


def _inputs(names: list[str], work: Path) -> list[str]:
    fx = work / "fixtures"
    if not (fx / "shelf.blend").exists():
        subprocess.run([sys.executable, str(REPO / "tests" / "batch_fixtures.py"), str(fx)], check=True,
                       capture_output=True)
    return [str(fx / FIXTURES[n]) if n in FIXTURES else resolve_object(n) for n in names]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run(inputs, out: Path, extra: list[str]) -> dict:
    shutil.rmtree(out, ignore_errors=True)    # a timing is of one uninterrupted batch
    cmd = [sys.executable, "-m", "auto3r.auto3r_addon.cli", "batch", *inputs, "--out", str(out), *extra]
    print("  $", " ".join(cmd[3:]), flush=True)
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"batch failed ({r.returncode}):\n{r.stderr[-3000:]}")
    markers = [json.loads(p.read_text()) for p in sorted(out.glob("objects/*/done.json"))]
    metrics = {p.parent.name: json.loads(p.read_text()) for p in sorted(out.glob("objects/*/metrics.json"))}
    return {"wall_seconds": wall, "objects": len(markers), "objects_per_hour": len(markers) / wall * 3600,
            "object_seconds": {m["source"]: m["seconds"] for m in markers},
            "peak_memory_mb": max(m["peak_memory_mb"] or 0 for m in markers),
            "psnr": {n: m["psnr_mean"] for n, m in metrics.items()},
            "gaussians": {n: m["gaussians"] for n, m in metrics.items()}}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", required=True)
    ap.add_argument("--objects", default="duck,bunny,crate,monkey")
    ap.add_argument("--work", default="out/bench/batch")
    ap.add_argument("--configs", default="local2,ray2,local1")
    ap.add_argument("--scan-args", default="", help="extra scan flags (e.g. '--quality preview' for a dry run)")
    args = ap.parse_args()
    work = Path(args.work).resolve()
    work.mkdir(parents=True, exist_ok=True)
    inputs = _inputs(args.objects.split(","), work)
    path = Path(args.json)
    res = json.loads(path.read_text()) if path.exists() else {}
    if res.get("objects") != args.objects or res.get("scan_args") != args.scan_args:
        res = {"objects": args.objects, "scan_args": args.scan_args, "cores": os.cpu_count(), "configs": {}}
    scan = args.scan_args.split()
    for cfg in args.configs.split(","):
        if cfg in res["configs"]:
            continue
        print(f"{cfg}:", flush=True)
        if cfg.startswith("local"):
            rec = _run(inputs, work / cfg, ["--workers", cfg[5:], *scan])
        elif cfg.startswith("ray"):
            ray_cli = str(Path(sys.executable).parent / "ray")
            port = _free_port()
            t0 = time.perf_counter()
            subprocess.run([ray_cli, "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}",
                            f"--num-cpus={os.cpu_count()}", "--include-dashboard=false", "--disable-usage-stats"],
                           check=True, capture_output=True)
            start = time.perf_counter() - t0
            try:
                rec = _run(inputs, work / cfg, ["--ray", f"127.0.0.1:{port}", "--workers", cfg[3:], *scan])
            finally:
                subprocess.run([ray_cli, "stop", "--force"], capture_output=True)
            rec["cluster_start_seconds"] = start
        else:
            raise SystemExit(f"unknown configuration {cfg!r}")
        rec["workers"] = int("".join(ch for ch in cfg if ch.isdigit()))
        res["configs"][cfg] = rec
        write_json(path, res)
    c = res["configs"]
    if "local2" in c and "ray2" in c:
        res["ray_overhead_ratio"] = c["ray2"]["wall_seconds"] / c["local2"]["wall_seconds"]
    if "local1" in c and "local2" in c:
        res["two_worker_speedup"] = c["local1"]["wall_seconds"] / c["local2"]["wall_seconds"]
    write_json(path, res)
    print(f"\n{'configuration':<14}{'objects':>8}{'wall s':>9}{'objects/h':>11}{'peak MB/worker':>16}")
    for name, r in c.items():
        print(f"{name:<14}{r['objects']:>8}{r['wall_seconds']:>9.0f}{r['objects_per_hour']:>11.1f}"
              f"{r['peak_memory_mb']:>16.0f}")
    for k in ("two_worker_speedup", "ray_overhead_ratio"):
        if k in res:
            print(f"{k}: {res[k]:.3f}")


if __name__ == "__main__":
    main()
