# Run: .venv/bin/python bench/formats.py [--asset out/demo/asset.ply] [--json out/bench/formats.json] [--repeat 3]
"""Every Gaussian file format on one asset: size, ratio to the INRIA PLY, write and read time
(best of --repeat), and what the round trip loses: largest position error (in the asset's units
and relative to its bounding-box diagonal), largest colour error (view-independent RGB in [0, 1]),
largest opacity error and largest SH error (formats that keep SH).

The compressed formats store Gaussians in their own order (Morton for .compressed.ply / .sog,
size x opacity for .splat); errors compare each Gaussian with itself.
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path
import platform
import tempfile
import time

import numpy as np

from common import finish, write_json


def order_in_file(suffix: str, asset):
    from auto3r.core.assets.formats import splat_order
    from auto3r.core.assets.playcanvas import morton_order
    if suffix in (".compressed.ply", ".sog"):
        return morton_order(asset.means)
    if suffix == ".splat":
        return splat_order(asset)
    return np.arange(len(asset))


def bench(asset_path: Path, repeat: int) -> dict:
    from auto3r.core.assets.formats import GAUSSIAN_SUFFIXES, read_gaussians, write_gaussians
    a = read_gaussians(asset_path)
    diag = float(np.linalg.norm(a.means.max(0) - a.means.min(0))) if len(a) else 0.0
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for suffix in GAUSSIAN_SUFFIXES:
            path = Path(d) / f"asset{suffix}"
            writes, reads = [], []
            for _ in range(repeat):
                t = time.perf_counter()
                write_gaussians(path, a)
                writes.append(time.perf_counter() - t)
                t = time.perf_counter()
                b = read_gaussians(path)
                reads.append(time.perf_counter() - t)
            ref = a
            o = order_in_file(suffix, a)
            pos = float(np.abs(b.means - ref.means[o]).max(initial=0))
            rgb = float(np.abs(b.rgb - ref.rgb[o]).max(initial=0))
            opa = float(np.abs(b.opacity - ref.opacity[o]).max(initial=0))
            sh = (float(np.abs(b.sh_rest - ref.sh_rest[o]).max(initial=0))
                  if b.sh_degree == a.sh_degree and a.sh_degree else None)
            rows.append({"format": suffix, "bytes": path.stat().st_size, "sh_degree": b.sh_degree,
                         "write_ms": 1000 * min(writes), "read_ms": 1000 * min(reads),
                         "max_position_error": pos, "max_position_error_rel": pos / diag if diag else 0.0,
                         "max_colour_error": rgb, "max_opacity_error": opa, "max_sh_error": sh})
    ply = rows[0]["bytes"]
    for r in rows:
        r["ratio_vs_ply"] = ply / r["bytes"]
    return {"asset": str(asset_path), "gaussians": len(a), "sh_degree": a.sh_degree, "diagonal": diag,
            "repeat": repeat, "machine": {"python": platform.python_version(), "cpus": os.cpu_count(),
                                          "numpy": np.__version__}, "formats": rows}


def print_table(res: dict):
    print(f"{res['asset']}: {res['gaussians']} Gaussians, SH degree {res['sh_degree']}, "
          f"bbox diagonal {res['diagonal']:.4g}; best of {res['repeat']}")
    head = ("format", "bytes", "x smaller", "write ms", "read ms", "max pos err", "(rel diag)", "max RGB err",
            "max opac err", "max SH err")
    print("| " + " | ".join(head) + " |")
    print("|" + "|".join("---" for _ in head) + "|")
    for r in res["formats"]:
        sh = "-" if r["max_sh_error"] is None else f"{r['max_sh_error']:.3g}"
        if r["sh_degree"] == 0 and res["sh_degree"]:
            sh = "dropped"
        print(f"| {r['format']} | {r['bytes']:,} | {r['ratio_vs_ply']:.1f} | {r['write_ms']:.1f} | {r['read_ms']:.1f} "
              f"| {r['max_position_error']:.3g} | {r['max_position_error_rel']:.2g} | {r['max_colour_error']:.3g} "
              f"| {r['max_opacity_error']:.3g} | {sh} |")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--asset", type=Path, default=Path("out/demo/asset.ply"),
                    help="any Gaussian file (default: the demo scan's, `make demo`)")
    ap.add_argument("--json", type=Path, help="write the results here")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    if not args.asset.is_file():
        ap.error(f"--asset {args.asset} not found; run `make demo` or pass a Gaussian file")
    res = bench(args.asset, max(1, args.repeat))
    print_table(res)
    if args.json:
        print(f"wrote {write_json(args.json, res)}")
    finish(0)


if __name__ == "__main__":
    main()
