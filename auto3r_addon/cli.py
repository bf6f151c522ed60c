"""The ``auto3r`` command line (installed into the venv as a console script).

    auto3r scan --out DIR [--object suzanne|MESH] [--views N] [--resolution PX] [--iterations K]
                [--seed S] [--eval-views M] [--samples N] [--hdri NAME] [--distance D]
                [--policy auto3r|auto3r-no-spacing|auto3r-no-depth-uq|auto3r-no-depth-blend|
                          auto3r-depth2|fisherrf|coverage|random|fixed]
                [--uq-weights FILE] [--candidates N] [--initial-views N] [--layout sphere|hemisphere]
    auto3r uq-data --out DIR --objects N [--start I] [--mode subsets|active] [--resolution PX] ...
    auto3r uq-train --data DIR[,DIR2] --out WEIGHTS.pt [--epochs E] [--minutes M]
                    [--backbone light|resnet50] [--rank-weight W] [--init WEIGHTS.pt]

Errors print one readable line and exit with status 2 (bad input) or 1 (unexpected).
"""
from __future__ import annotations

import argparse
import os
import sys
import warnings


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="auto3r", description="Auto3R: automatic 3D Gaussian Splatting scans with Blender")
    p.add_argument("--debug", action="store_true", help="print full tracebacks")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("scan", help="scan an object headlessly and write a Gaussian asset and a report")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--object", default="suzanne", help="'suzanne' (built-in, textured) or a mesh file (.obj .glb .gltf .ply .stl)")
    s.add_argument("--views", type=int, default=20, help="training views (default 20)")
    s.add_argument("--eval-views", type=int, default=16, help="held-out evaluation views (default 16)")
    s.add_argument("--resolution", type=int, default=128, help="image size in px (default 128)")
    s.add_argument("--iterations", type=int, default=3000, help="training iterations (default 3000)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--samples", type=int, default=32, help="Cycles samples per pixel (default 32)")
    s.add_argument("--hdri", default="courtyard", help="Blender world HDRI: city courtyard forest interior night studio sunrise sunset")
    s.add_argument("--distance", type=float, default=0.0, help="camera distance from the object centre (default: fit the view)")
    s.add_argument("--init-points", type=int, default=5000, help="random initial Gaussians inside the object's bounds")
    s.add_argument("--policy", default="auto3r",
                   help="next-best-view policy: auto3r (default; the data-driven uncertainty model), "
                        "auto3r-no-spacing (the paper's plain argmax, without the view-spacing term), the "
                        "ablations auto3r-no-depth-uq / auto3r-no-depth-blend / auto3r-depth2, fisherrf, "
                        "coverage, random; or fixed (well-spread views, no selection)")
    s.add_argument("--uq-weights", default="", help="Auto3R uncertainty-model weights (default: the shipped ones)")
    s.add_argument("--candidates", type=int, default=64, help="candidate viewpoints (default 64; the paper uses 256)")
    s.add_argument("--initial-views", type=int, default=4, help="initial views: camera 0 + farthest-point sampling")
    s.add_argument("--layout", default="sphere", choices=["sphere", "hemisphere"],
                   help="candidate layout: full sphere, or upper hemisphere for objects on a table")
    d = sub.add_parser("uq-data", help="generate training data for the uncertainty networks (resumable)")
    d.add_argument("--out", required=True, help="data folder (outside git); rerun to resume")
    d.add_argument("--objects", type=int, required=True, help="procedural objects to generate")
    d.add_argument("--start", type=int, default=0, help="index of the first object")
    d.add_argument("--resolution", type=int, default=64)
    d.add_argument("--views", type=int, default=60, help="random views per object (default 60)")
    d.add_argument("--subsets", type=int, default=2, help="3DGS runs per object on random 2-25 view subsets")
    d.add_argument("--iterations", type=int, default=None,
                   help="3DGS iterations per run (default 1500; 2000 in active mode, the quick benchmark's budget)")
    d.add_argument("--mode", default="subsets", choices=["subsets", "active"],
                   help="subsets: 3DGS on random 2-25 view subsets; active: replay the active loop's schedule "
                        "with random additions (states a policy really scores)")
    d.add_argument("--eval-per-snapshot", type=int, default=8, help="held-out views rendered per snapshot")
    d.add_argument("--seed", type=int, default=0)
    t = sub.add_parser("uq-train", help="train the uncertainty networks on generated data (resumable)")
    t.add_argument("--data", required=True, help="folder written by 'auto3r uq-data' (or several, comma-separated)")
    t.add_argument("--rank-weight", type=float, default=0.0,
                   help="weight of a within-snapshot ranking term (default 0: the paper's L1 loss only)")
    t.add_argument("--init", default=None, help="start from these weights (fine-tune) instead of from scratch")
    t.add_argument("--out", required=True, help="weights file to write (.pt)")
    t.add_argument("--backbone", default="light", choices=["light", "resnet50"])
    t.add_argument("--epochs", type=int, default=30)
    t.add_argument("--batch", type=int, default=32)
    t.add_argument("--lr", type=float, default=1e-3)
    t.add_argument("--minutes", type=float, default=0.0, help="stop (resumably) after this many minutes")
    t.add_argument("--seed", type=int, default=0)
    return p


def _uq_data(args) -> int:
    from . import uqdata
    from ..core.uqdata import UQDataConfig
    its = args.iterations or (2000 if args.mode == "active" else 1500)
    cfg = UQDataConfig(resolution=args.resolution, views=args.views, subsets=args.subsets,
                       iterations=its, seed=args.seed, mode=args.mode, eval_per_snapshot=args.eval_per_snapshot,
                       snapshots=[max(1, its // 10), max(1, its // 3), its])
    n = uqdata.generate(args.out, args.objects, cfg, start=args.start)
    print(f"[auto3r] uq-data: {n} new objects in {args.out}", flush=True)
    return 0


def _uq_train(args) -> int:
    from ..core import uqtrain
    uqtrain.train(args.data, args.out, backbone=args.backbone, epochs=args.epochs, batch=args.batch,
                  lr=args.lr, minutes=args.minutes, seed=args.seed, rank_weight=args.rank_weight, init=args.init)
    return 0


def _scan(args) -> int:
    from . import api
    opts = api.ScanOptions(out=args.out, object=args.object, views=args.views, eval_views=args.eval_views,
                           resolution=args.resolution, iterations=args.iterations, samples=args.samples,
                           seed=args.seed, hdri=args.hdri, distance=args.distance, init_points=args.init_points,
                           policy=args.policy, candidates=args.candidates, initial_views=args.initial_views,
                           layout=args.layout, uq_weights=args.uq_weights)
    api.scan(opts)
    return 0


def run(argv=None) -> int:
    args = _parser().parse_args(argv)
    from ..core.fileio import OutputError
    from ..core.train import TrainingDiverged
    warnings.simplefilter("default", RuntimeWarning)
    try:
        if args.command == "scan":
            return _scan(args)
        if args.command == "uq-data":
            return _uq_data(args)
        if args.command == "uq-train":
            return _uq_train(args)
    except (ValueError, OutputError, FileNotFoundError, TrainingDiverged) as e:
        if args.debug:
            raise
        print(f"auto3r: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("auto3r: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # unexpected: still one line unless --debug
        if args.debug:
            raise
        print(f"auto3r: unexpected error: {type(e).__name__}: {e} (rerun with --debug for the traceback)",
              file=sys.stderr)
        return 1
    return 2


def main(argv=None):
    code = run(argv)
    sys.stdout.flush()
    sys.stderr.flush()
    # the bpy module can crash during interpreter shutdown: leave with our own status
    os._exit(code)


if __name__ == "__main__":
    main()
