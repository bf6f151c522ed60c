"""python -m auto3r.research uq-data | uq-train | calibrate (see research/__init__.py).

    uq-data --out DIR --objects N [--start I] [--mode subsets|active] [--resolution PX] ...
    uq-train --data DIR[,DIR2] --out WEIGHTS.pt [--epochs E] [--minutes M]
             [--backbone light|resnet50] [--rank-weight W] [--init WEIGHTS.pt]
    uq-video-data --out DIR --objects N [--start I] [--paths P] [--frames T] ...
    uq-video-train --data DIR --out WEIGHTS.pt [--epochs E] [--init IMAGE_WEIGHTS.pt]
    calibrate --runs DIR[,DIR2] [--write FILE] [--json FILE] [--stop DIR:BUDGET_DIR]

Errors print one readable line and exit with status 2.
"""
from __future__ import annotations

import argparse
import os
import sys


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m auto3r.research",
                                description="Auto3R research pipeline: the uncertainty model's data, training "
                                            "and the quality estimate's calibration")
    p.add_argument("--debug", action="store_true", help="print full tracebacks")
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser("uq-data", help="generate training data for the uncertainty networks (resumable)")
    d.add_argument("--out", required=True, help="data folder (outside git); rerun to resume")
    d.add_argument("--objects", type=int, default=0, help="procedural objects to generate (with --meshes: at most)")
    d.add_argument("--meshes", default="", metavar="DIR",
                   help="real meshes instead: one object per mesh file of DIR (bench/heldout_meshes.py --train-meshes)")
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
    d.add_argument("--parts", default="base", choices=["base", "thin"],
                   help="procedural parts: base (primitives, blobs), or thin (half of the parts rods, "
                        "leg frames, lattices and grilles: thin and see-through geometry)")
    d.add_argument("--seed", type=int, default=0)
    t = sub.add_parser("uq-train", help="train the uncertainty networks on generated data (resumable)")
    t.add_argument("--data", required=True, help="folder written by uq-data (or several, comma-separated)")
    t.add_argument("--rank-weight", type=float, default=0.0,
                   help="weight of a within-snapshot ranking term (default 0: the paper's L1 loss only)")
    t.add_argument("--init", default=None, help="start from these weights (fine-tune) instead of from scratch")
    t.add_argument("--out", required=True, help="weights file to write (.pt)")
    t.add_argument("--backbone", default="light", choices=["light", "resnet50"])
    t.add_argument("--widths", default=None, metavar="W0,W1,...",
                   help="the light U-Net's channel widths per level (default 8,16,32,64,128)")
    t.add_argument("--epochs", type=int, default=30)
    t.add_argument("--batch", type=int, default=32)
    t.add_argument("--lr", type=float, default=1e-3)
    t.add_argument("--minutes", type=float, default=0.0, help="stop (resumably) after this many minutes")
    t.add_argument("--seed", type=int, default=0)
    _video_parsers(sub)
    c = sub.add_parser("calibrate", help="fit the quality estimate's calibration on bench/active.py runs",
                       add_help=False)
    c.add_argument("rest", nargs=argparse.REMAINDER)
    return p


def _video_parsers(sub) -> None:
    """uq-video-data and uq-video-train: the path-level (video) uncertainty network's data and training."""
    v = sub.add_parser("uq-video-data", help="rendered path sequences for the video uncertainty network (resumable)")
    v.add_argument("--out", required=True, help="data folder (outside git); rerun to resume")
    v.add_argument("--objects", type=int, required=True, help="procedural objects to generate")
    v.add_argument("--start", type=int, default=0, help="index of the first object")
    v.add_argument("--resolution", type=int, default=64)
    v.add_argument("--samples", type=int, default=16, help="Cycles samples per pixel of the ground truth")
    v.add_argument("--views", type=int, default=60, help="random views per object (as uq-data)")
    v.add_argument("--paths", type=int, default=8, help="paths per object")
    v.add_argument("--frames", type=int, default=8, help="frames per path")
    v.add_argument("--subsets", type=int, default=2, help="3DGS runs per object on random 2-25 view subsets")
    v.add_argument("--iterations", type=int, default=1500, help="3DGS iterations per run")
    v.add_argument("--snapshots", default=None, metavar="I1,I2,...",
                   help="iterations rendered (default: a tenth, a third and all of --iterations)")
    v.add_argument("--max-train", type=int, default=25, help="most views a subset trains on")
    v.add_argument("--init-points", type=int, default=5000)
    v.add_argument("--parts", default="base", choices=["base", "thin"])
    v.add_argument("--seed", type=int, default=0)
    t = sub.add_parser("uq-video-train", help="train the video uncertainty network on uq-video-data (resumable)")
    t.add_argument("--data", required=True, help="folder written by uq-video-data")
    t.add_argument("--out", required=True, help="weights file to write (.pt)")
    t.add_argument("--init", default=None, help="the image model whose colour net starts it (default: shipped)")
    t.add_argument("--epochs", type=int, default=4)
    t.add_argument("--batch", type=int, default=4, help="sequences per batch")
    t.add_argument("--lr", type=float, default=3e-4)
    t.add_argument("--minutes", type=float, default=0.0, help="stop (resumably) after this many minutes")
    t.add_argument("--levels", type=int, default=2, help="encoder levels mixed over time (0: a control without)")
    t.add_argument("--freeze-image", action="store_true", help="train only the temporal layers")
    t.add_argument("--seed", type=int, default=0)


def _uq_video_data(args) -> int:
    from . import video_generate
    from .video_data import VideoDataConfig
    its = args.iterations
    snaps = ([int(s) for s in args.snapshots.split(",")] if args.snapshots
             else [max(1, its // 10), max(1, its // 3), its])
    cfg = VideoDataConfig(resolution=args.resolution, samples=args.samples, views=args.views, subsets=args.subsets,
                          iterations=its, snapshots=snaps, max_train=args.max_train, init_points=args.init_points,
                          parts=args.parts, seed=args.seed, paths=args.paths, frames=args.frames)
    n = video_generate.generate(args.out, args.objects, cfg, start=args.start)
    print(f"[auto3r] uq-video-data: {n} new objects in {args.out}", flush=True)
    return 0


def _uq_video_train(args) -> int:
    from . import video_training
    cfg = video_training.VideoTrainConfig(epochs=args.epochs, batch=args.batch, lr=args.lr, minutes=args.minutes,
                                          seed=args.seed, init=args.init, levels=args.levels,
                                          freeze_image=args.freeze_image)
    video_training.train(args.data, args.out, cfg)
    return 0


def _uq_data(args) -> int:
    from . import generate
    from .data import UQDataConfig
    its = args.iterations or (2000 if args.mode == "active" else 1500)
    cfg = UQDataConfig(resolution=args.resolution, views=args.views, subsets=args.subsets,
                       iterations=its, seed=args.seed, mode=args.mode, eval_per_snapshot=args.eval_per_snapshot,
                       parts=args.parts, meshes=args.meshes, snapshots=[max(1, its // 10), max(1, its // 3), its])
    n = generate.generate(args.out, args.objects, cfg, start=args.start)
    print(f"[auto3r] uq-data: {n} new objects in {args.out}", flush=True)
    return 0


def parse_widths(text: str | None, backbone: str) -> tuple[int, ...] | None:
    if not text:
        return None
    try:
        widths = tuple(int(w) for w in text.split(","))
    except ValueError:
        raise ValueError(f"--widths {text!r}: expected comma-separated integers, e.g. 8,16,32,64,128") from None
    if len(widths) < 2 or min(widths) < 1 or backbone != "light":
        raise ValueError(f"--widths {text!r}: the light backbone's widths, at least two levels, each >= 1")
    return widths


def _uq_train(args) -> int:
    from . import training
    cfg = training.UQTrainConfig(backbone=args.backbone, epochs=args.epochs, batch=args.batch, lr=args.lr,
                                 minutes=args.minutes, seed=args.seed, rank_weight=args.rank_weight, init=args.init,
                                 widths=parse_widths(args.widths, args.backbone))
    training.train(args.data, args.out, cfg)
    return 0


def _calibrate(args) -> int:
    from . import calibration
    calibration.main(args.rest)
    return 0


def run(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        return {"uq-data": _uq_data, "uq-train": _uq_train, "calibrate": _calibrate,
                "uq-video-data": _uq_video_data, "uq-video-train": _uq_video_train}[args.command](args)
    except (ValueError, OSError) as e:
        if args.debug:
            raise
        print(f"auto3r.research: error: {e}", file=sys.stderr)
        return 2


def main(argv=None):
    from ..core import threads
    threads.configure()      # before torch / numba load (core/threads.py)
    code = run(argv)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)           # the bpy module can crash during interpreter shutdown


if __name__ == "__main__":
    main()
