"""The ``auto3r`` command line (installed into the venv as a console script).

    auto3r scan --out DIR [--object suzanne|MESH] [one flag per ScanConfig field: --views N,
                --mode active|fixed, --policy NAME, --quality preview|standard|high, ...]
    auto3r uq-data --out DIR --objects N [--start I] [--mode subsets|active] [--resolution PX] ...
    auto3r uq-train --data DIR[,DIR2] --out WEIGHTS.pt [--epochs E] [--minutes M]
                    [--backbone light|resnet50] [--rank-weight W] [--init WEIGHTS.pt]

Errors print one readable line and exit with status 2 (bad input) or 1 (unexpected).
"""
from __future__ import annotations

import argparse
from dataclasses import fields
from enum import Enum
import os
import sys
import warnings

from ..core.scan.config import DEFAULT_OBJECT, ConfigError, ScanConfig, cli_flag
from ..core.scan.protocol import ScanFailed


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="auto3r", description="Auto3R: automatic 3D Gaussian Splatting scans with Blender")
    p.add_argument("--debug", action="store_true", help="print full tracebacks")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("scan", help="scan an object headlessly and write a Gaussian asset and a report")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--object", default=DEFAULT_OBJECT,
                   help="'suzanne' (built-in, textured) or a mesh file (.obj .glb .gltf .ply .stl)")
    add_config_arguments(s)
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


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """One flag per ScanConfig field (``eval_views`` -> ``--eval-views``): its help, type,
    choices and default come from the dataclass, so no default is written twice."""
    for f in fields(ScanConfig):
        help_text = f.metadata["help"]
        kw = {"dest": f.name, "default": f.default}
        if isinstance(f.default, Enum):
            kw.update(choices=[m.value for m in type(f.default)], default=f.default.value)
        elif isinstance(f.default, bool):
            kw.update(action=argparse.BooleanOptionalAction)
        else:
            kw.update(type=type(f.default) if f.default is not None else int)
        if f.default not in (None, "") and not isinstance(f.default, bool):
            help_text += f" (default {kw['default']})"
        parser.add_argument(cli_flag(f.name), help=help_text, **kw)


def config_from_args(args) -> ScanConfig:
    return ScanConfig(**{f.name: getattr(args, f.name) for f in fields(ScanConfig)})


def _uq_data(args) -> int:
    from . import uqdata
    from ..core.uncertainty.data import UQDataConfig
    its = args.iterations or (2000 if args.mode == "active" else 1500)
    cfg = UQDataConfig(resolution=args.resolution, views=args.views, subsets=args.subsets,
                       iterations=its, seed=args.seed, mode=args.mode, eval_per_snapshot=args.eval_per_snapshot,
                       snapshots=[max(1, its // 10), max(1, its // 3), its])
    n = uqdata.generate(args.out, args.objects, cfg, start=args.start)
    print(f"[auto3r] uq-data: {n} new objects in {args.out}", flush=True)
    return 0


def _uq_train(args) -> int:
    from ..core.uncertainty import training as uqtrain
    cfg = uqtrain.UQTrainConfig(backbone=args.backbone, epochs=args.epochs, batch=args.batch, lr=args.lr,
                                minutes=args.minutes, seed=args.seed, rank_weight=args.rank_weight, init=args.init)
    uqtrain.train(args.data, args.out, cfg)
    return 0


def _scan(args) -> int:
    config = config_from_args(args).validate()   # a bad flag fails before bpy is even imported
    from . import api
    api.scan(config, args.out, args.object)
    return 0


def _dispatch(args) -> int:
    return {"scan": _scan, "uq-data": _uq_data, "uq-train": _uq_train}[args.command](args)


def run(argv=None) -> int:
    args = _parser().parse_args(argv)
    from ..core.fileio import OutputError
    from ..core.training.trainer import TrainingDiverged
    warnings.simplefilter("default", RuntimeWarning)
    try:
        try:
            return _dispatch(args)
        except ConfigError as e:  # in the command line's words
            raise ValueError(e.render({f.name: cli_flag(f.name) for f in fields(ScanConfig)})) from None
    except (ValueError, OutputError, FileNotFoundError, TrainingDiverged, ScanFailed) as e:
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


def main(argv=None):
    code = run(argv)
    sys.stdout.flush()
    sys.stderr.flush()
    # the bpy module can crash during interpreter shutdown: leave with our own status
    os._exit(code)


if __name__ == "__main__":
    main()
