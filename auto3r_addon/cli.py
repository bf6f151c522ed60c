"""The ``auto3r`` command line (installed into the venv as a console script).

    auto3r scan --out DIR [--object suzanne|MESH] [--overwrite] [one flag per ScanConfig field:
                --views N, --mode active|fixed, --policy NAME, --quality preview|standard|high, ...]
    auto3r scan --resume DIR      continue a stopped (Ctrl-C, SIGTERM) or killed scan
    auto3r batch INPUT... --out DIR [--workers N] [--timeout S] [--retry-failed] [--ray ADDRESS|local]
                [scan flags]      many objects, one process each, resumable, summary.csv + report.html
    auto3r calibrate --out FILE [--capture realsense|twin] [--board-at "X Y YAW"] [--views N]
                                  the wrist camera's mount and the board's place (ChArUco hand-eye)

Errors print one readable line and exit with status 2 (bad input) or 1 (unexpected); a scan
stopped by SIGINT / SIGTERM saves its work and exits with 130 / 143.
"""
from __future__ import annotations

import argparse
from dataclasses import fields
from enum import Enum
import os
import sys
import warnings

from ..core.assets.meshfiles import SUPPORTED_MESH_EXTENSIONS
from ..core.scan.config import DEFAULT_OBJECT, ConfigError, ScanConfig, cli_flag
from ..core.scan.protocol import ScanFailed


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="auto3r", description="Auto3R: automatic 3D Gaussian Splatting scans with Blender")
    p.add_argument("--debug", action="store_true", help="print full tracebacks")
    sub = p.add_subparsers(dest="command", required=True, metavar="{scan,batch,calibrate}")
    s = sub.add_parser("scan", help="scan an object headlessly and write a Gaussian asset and a report")
    s.add_argument("--out", help="output folder (refused if it holds a scan, unless --overwrite)")
    s.add_argument("--object", default=DEFAULT_OBJECT,
                   help="'suzanne' (built-in, textured) or a mesh file (" + " ".join(SUPPORTED_MESH_EXTENSIONS)
                   + "; file.blend:Object names one object of a .blend)")
    s.add_argument("--overwrite", action="store_true",
                   help="replace the scan already in --out (only its files; nothing else there is touched)")
    s.add_argument("--resume", metavar="DIR",
                   help="continue the stopped or killed scan in DIR with its own settings (no other flags)")
    add_config_arguments(s)
    b = sub.add_parser("batch", help="scan many objects, each in its own process, resumably, with a report",
                       description="Scan every input into OUT/objects/NAME (the scan's layout plus thumbnails and "
                                   "log.txt) and write OUT/summary.csv and OUT/report.html. Rerun the same command to "
                                   "continue a stopped or killed batch: finished objects are skipped. Exit status 0: "
                                   "every object scanned; 3: some failed (see the report); 2: bad input.")
    b.add_argument("inputs", nargs="+", metavar="INPUT",
                   help="mesh files (" + " ".join(SUPPORTED_MESH_EXTENSIONS) + "; file.blend:Object names one "
                        "object), folders (searched recursively), glob patterns, or list files (@list.txt)")
    b.add_argument("--out", required=True, help="the batch folder (rerun with the same one to resume)")
    b.add_argument("--workers", type=int, default=0,
                   help="objects scanned at once (default 1; with --ray, as many as the cluster's CPUs allow)")
    b.add_argument("--threads", type=int, default=0, help="threads per object (default: the cores / --workers; 1 on Ray)")
    b.add_argument("--timeout", type=float, default=0.0,
                   help="seconds an object may take before it is stopped and recorded as failed (default 0: none)")
    b.add_argument("--max-memory", type=float, default=0.0, metavar="MB",
                   help="stop an object whose process uses more than this many MB (default 0: no limit)")
    b.add_argument("--retry-failed", action="store_true", help="scan the objects that failed before again")
    b.add_argument("--dry-run", action="store_true",
                   help="list each object's folder name and what a run would do with it; scan and write nothing")
    b.add_argument("--ray", metavar="ADDRESS", default=None,
                   help="run the objects as tasks on the Ray cluster at ADDRESS (host:port), or 'local' (pip install "
                        "ray==2.60.0)")
    b.add_argument("--ray-transfer", default="auto", choices=["auto", "shared", "return"],
                   help="Ray: tasks write into --out on shared storage, or send their folder back (auto: shared "
                        "where a node sees --out)")
    b.add_argument("--blender", default=None, metavar="PATH",
                   help="scan each object in this Blender binary (default: this Python's bpy module, or the "
                        "running Blender)")
    add_config_arguments(b)
    _calibrate_parser(sub)
    w = sub.add_parser("batch-worker")   # internal: one object of a batch (core/batch/runner.py); not listed
    w.add_argument("job")
    return p


def _calibrate_parser(sub) -> None:
    c = sub.add_parser("calibrate", help="calibrate the wrist camera: its mount on the flange and the board's place",
                       description="Lay the ChArUco board (auto3r calibrate --board-image FILE prints it) face up on "
                                   "the table where the object will stand; the arm moves the camera through views of "
                                   "it and the hand-eye fit writes the mount and the board's place into --out, which "
                                   "auto3r scan --calibration reads. Exit status 0: written; 2: refused (one line).")
    c.add_argument("--out", help="the calibration file to write (JSON)")
    c.add_argument("--capture", default="realsense", choices=["realsense", "twin"],
                   help="realsense: the real arm and camera; twin: the digital twin (no hardware)")
    c.add_argument("--board-at", default="0.3 0 0", metavar='"X Y YAW"',
                   help="roughly where the board's centre lies in the arm's base frame (m, m, degrees): it plans "
                        "the views, the fit finds the board's true place (default 0.3 0 0)")
    c.add_argument("--views", type=int, default=20, help="views of the board, 15 to 30 (default 20)")
    c.add_argument("--robot-mount", default="0 0 10 0 0 0",
                   help="the mount as roughly measured, 'x y z roll pitch yaw' (mm, degrees)")
    c.add_argument("--can-port", default="can0", help="realsense: the arm's CAN port")
    c.add_argument("--speed", type=float, default=0.3, help="fraction of the arm's limits the moves use")
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--board-image", metavar="PNG", help="write the printable board (A4, 10 px/mm) and exit")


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
            kw.update(type=type(f.default) if f.default is not None else f.metadata.get("type", int))
        if "metavar" in f.metadata:
            kw["metavar"] = f.metadata["metavar"]
        if f.default not in (None, "") and not isinstance(f.default, bool):
            help_text += f" (default {kw['default']})"
        parser.add_argument(cli_flag(f.name), help=help_text, **kw)


def config_from_args(args) -> ScanConfig:
    return ScanConfig(**{f.name: getattr(args, f.name) for f in fields(ScanConfig)})


def _scan(args) -> int:
    from ..core.fileio import NoSpace
    from ..core.scan.folder import CHECKPOINT
    held: list = []                       # the folder's ScanStore once its lock is taken
    try:
        return _scan_holding(args, held)
    except NoSpace as e:                  # the last complete checkpoint is intact (atomic writes)
        if held and (held[0].out / CHECKPOINT).is_file():
            raise NoSpace(f"{e}; the scan so far is kept: then continue it with auto3r scan --resume "
                          f"{held[0].out}", e.path, e.needed, e.free) from None
        raise
    finally:
        for store in held:
            store.release()


def _scan_holding(args, held: list) -> int:
    if args.resume is not None:
        defaults = ScanConfig().to_dict()   # what each flag holds when not given
        given = [cli_flag(name) for name, v in defaults.items() if getattr(args, name) != v]
        given += [flag for flag, on in (("--out", args.out is not None and args.out != args.resume),
                                        ("--object", args.object != DEFAULT_OBJECT), ("--overwrite", args.overwrite)) if on]
        if given:
            raise ValueError(f"--resume continues a scan with its own settings; drop {', '.join(given)}")
        out = os.path.expanduser(args.resume)
        from ..core.scan.checkpoint import ScanStore, check_resumable
        check_resumable(out)              # before bpy is imported
        store = ScanStore(out)
        store.hold("auto3r scan --resume")   # one writer per folder, for the scan's whole life
        held.append(store)
    else:
        if not args.out:
            raise ValueError("--out is required (or --resume DIR)")
        _check_stop_rule(config_from_args(args).validate())   # bad input fails before bpy is even imported
        if args.object.lower() != DEFAULT_OBJECT:
            from ..core.assets.meshfiles import check_mesh_path, split_blend_object
            check_mesh_path(split_blend_object(args.object)[0])
        from ..core.fileio import ensure_writable_dir
        from ..core.scan.checkpoint import ScanStore
        from ..core.scan.folder import prepare_output
        store = ScanStore(ensure_writable_dir(args.out))
        store.hold("auto3r scan")         # before --overwrite removes anything; for the scan's whole life
        held.append(store)
        out = str(prepare_output(store.out, args.overwrite))
    from . import api
    from .capture import remove_temp_files
    from ..core.stopsignals import StopSignals

    def on_stuck(signum):  # a render holds the main thread: keep the Gaussians, clean up, go
        from ..core.assets.formats import write_ply, write_splat
        asset = store.emergency_asset()
        if asset is not None:
            write_ply(store.out / "asset.ply", asset)
            write_splat(store.out / "asset.splat", asset)
        remove_temp_files()
        print(_stopped_line(signum, out), file=sys.stderr, flush=True)

    with StopSignals(on_stuck=on_stuck) as stop:
        if args.resume is not None:
            api.resume(out, should_stop=stop.should_stop, store=store)
        else:
            api.scan(config_from_args(args), out, args.object, should_stop=stop.should_stop,
                     overwrite=args.overwrite, store=store)
    if stop.signum is not None:
        print(_stopped_line(stop.signum, out), file=sys.stderr, flush=True)
        return stop.exit_code
    return 0


def _check_stop_rule(config: ScanConfig) -> None:
    """A stop rule the quality estimate cannot serve (no calibration for this case) is bad input."""
    if config.stop_at or config.stop_gain:
        from ..core.scan.loop import make_estimator
        make_estimator(config.resolved())


def _batch(args) -> int:
    from ..core.batch.driver import BatchOptions, run_batch
    _check_stop_rule(config_from_args(args).validate())
    blender = args.blender
    if blender is None and "bpy" in sys.modules:   # inside a Blender binary: scan in the same Blender
        blender = getattr(sys.modules["bpy"].app, "binary_path", "") or None
    opts = BatchOptions(workers=args.workers, threads=args.threads, timeout=args.timeout,
                        max_memory_mb=args.max_memory, retry_failed=args.retry_failed, ray=args.ray,
                        ray_transfer=args.ray_transfer, blender=blender, dry_run=args.dry_run)
    return run_batch(args.inputs, args.out, config_from_args(args), opts)


def _calibrate(args) -> int:
    from .live import run_calibration
    return run_calibration(args)


def _batch_worker(args) -> int:
    from .batch_worker import main as worker_main
    return worker_main([args.job])


def _stopped_line(signum: int, out: str) -> str:
    import signal
    return (f"auto3r: stopped by {signal.Signals(signum).name}; the partial scan is in {out}; "
            f"continue it with: auto3r scan --resume {out}")


def _one_line_warning(message, category, filename, lineno, file=None, line=None, _default=warnings.showwarning):
    """A FutureWarning (a deprecated policy name, ...) as the command line's one line."""
    if issubclass(category, FutureWarning):
        print(f"auto3r: warning: {message}", file=sys.stderr, flush=True)
    else:
        _default(message, category, filename, lineno, file, line)


def _dispatch(args) -> int:
    return {"scan": _scan, "batch": _batch, "calibrate": _calibrate, "batch-worker": _batch_worker}[args.command](args)


def run(argv=None) -> int:
    args = _parser().parse_args(argv)
    from ..core.deps import MissingDependency, require_scan_dependencies
    try:
        require_scan_dependencies()
    except MissingDependency as e:
        print(f"auto3r: error: {e}", file=sys.stderr)
        return 2
    from ..core.fileio import OutputError
    from ..core.training import TrainingDiverged
    warnings.simplefilter("default", RuntimeWarning)
    warnings.showwarning = _one_line_warning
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
        from ..core.fileio import NO_SPACE
        if isinstance(e, OSError) and e.errno in NO_SPACE:   # a write outside core.fileio's
            print(f"auto3r: error: no space left on the disk of {e.filename or 'an output folder'}; free some "
                  f"space and run the command again", file=sys.stderr)
            return 2
        print(f"auto3r: unexpected error: {type(e).__name__}: {e} (rerun with --debug for the traceback)",
              file=sys.stderr)
        return 1


def main(argv=None):
    from ..core import threads
    threads.configure()      # before torch / numba load: idle OpenMP threads sleep (core/threads.py)
    code = run(argv)
    sys.stdout.flush()
    sys.stderr.flush()
    if "bpy" in sys.modules:  # os._exit skips Blender's clean-up: remove its session folder ourselves
        from .capture import remove_temp_files
        remove_temp_files()
    # the bpy module can crash during interpreter shutdown: leave with our own status
    os._exit(code)


if __name__ == "__main__":
    main()
