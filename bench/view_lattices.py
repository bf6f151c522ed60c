# Run: .venv/bin/python bench/view_lattices.py [--json bench/results/view_lattices.json]
"""How representative the held-out view sets are: the mean angle (degrees) from each held-out view
to its nearest training view, for the test lattice, the validation lattice and the uniform sphere
(3000 directions: what any held-out view would see on average), in the fixed-mode scans the
product and the benchmarks run (the training views are the layout's lattice of that many views;
64 and 128: an active scan's candidate pools). The test and validation lattices are turned at
setup to sit as near the training views as a random direction (core/viewpoints.py
test_directions, validation_directions); beside them the fixed test lattice of the records
before 2026-12-24 (late).

A held-out set nearer the training views than uniform reports a higher PSNR than the asset has
from a random direction, a farther one a lower. The validation estimate and the test PSNR differ
by both sets' offsets (docs/results.md §5). Geometry only: no render, a second.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
import sys

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from auto3r.core import viewpoints as VP  # noqa: E402
from auto3r.core.fileio import atomic_write_text  # noqa: E402
from auto3r.core.scan.config import AUTO_VALIDATION_VIEWS  # noqa: E402

# (layout, training views, test views): the product's default scan, the benchmarks' presets
CASES = [("sphere", 20, 16), ("sphere", 40, 16), ("sphere", 8, 32), ("sphere", 12, 32), ("sphere", 20, 32),
         ("sphere", 40, 32), ("sphere", 64, 16), ("sphere", 128, 32), ("hemisphere", 12, 32), ("hemisphere", 20, 16),
         ("hemisphere", 20, 32)]


def mean_nearest(held: np.ndarray, train: np.ndarray) -> float:
    return float(VP.nearest_degrees(held, train).mean())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    rows = []
    for layout, views, tests in CASES:
        train = VP.candidate_directions(views, layout)
        uniform = VP.fibonacci_directions(3000, hemisphere=layout == "hemisphere", rotation=0.123)
        old = VP.test_directions(tests, layout)   # TEST_LATTICE 1
        test = VP.test_directions(tests, layout, train)
        val = VP.validation_directions(AUTO_VALIDATION_VIEWS, layout, train, test)   # as ScanSetup.around
        rows.append({"layout": layout, "views": views, "test_views": tests, "test": mean_nearest(test, train),
                     "test_fixed": mean_nearest(old, train), "test_apart": float(VP.nearest_degrees(test, train).min()),
                     "validation": mean_nearest(val, train), "uniform": mean_nearest(uniform, train)})
    print(f"| layout | training views | test views | fixed test lattice: deg (vs uniform) | test: deg (vs uniform) "
          f"| nearest test deg | {AUTO_VALIDATION_VIEWS} validation views: deg (vs uniform) | uniform deg |\n"
          f"|---|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        rel = lambda k: f"{r[k]:.2f} ({r[k] / r['uniform'] - 1:+.0%})"  # noqa: E731
        print(f"| {r['layout']} | {r['views']} | {r['test_views']} | {rel('test_fixed')} | {rel('test')} "
              f"| {r['test_apart']:.1f} "
              f"| {r['validation']:.2f} ({r['validation'] / r['uniform'] - 1:+.0%}) | {r['uniform']:.2f} |")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(args.json, json.dumps(rows, indent=1))
        print(f"\nwrote {args.json}")


if __name__ == "__main__":
    main()
