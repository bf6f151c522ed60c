"""Thread pools that share the machine (no bpy).

Training alternates torch and numba parallel regions. Each library runs its own OpenMP pool
(torch bundles a libgomp, numba's omp layer loads the system one), and by default an OpenMP
thread spins for a while after its region ends, waiting for the next. On an idle machine that
saves microseconds; beside other busy programs the idle pool's spinning threads take the cores
the working pool needs, and a scan slows many times over. :func:`configure` makes idle threads
sleep (``OMP_WAIT_POLICY=PASSIVE``, read when a runtime loads, so it must run before torch or
numba is imported) and sizes both pools. Every front end calls :func:`configure` first: the CLI
(and so the batch children and ``blender --python blender_cli.py``), the add-on's register(),
and the benchmarks. Measured in bench/contention.py (docs/results.md).
"""
from __future__ import annotations

import os
import sys

WAIT_ENV = {"OMP_WAIT_POLICY": "PASSIVE",   # libgomp / any OpenMP: idle threads sleep
            "KMP_BLOCKTIME": "0"}           # Intel OpenMP (MKL builds of torch)
_configured: dict = {}


def cores() -> int:
    """The cores this process may run on (its affinity mask, else the machine's)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def configure(threads: int | None = None) -> dict:
    """Passive waits (unless the environment already chose) and ``threads`` per pool (None:
    ``AUTO3R_THREADS`` if set, else the libraries' own count: every core). Cheap: imports
    neither library. The wait policy takes effect only where torch and numba are imported after
    this call (:func:`describe` says whether they were); thread counts apply either way."""
    late = [m for m in ("torch", "numba") if sys.modules.get(m) is not None]
    for k, v in WAIT_ENV.items():
        os.environ.setdefault(k, v)
    if threads is None:
        threads = int(os.environ.get("AUTO3R_THREADS", "0") or 0) or None
    _configured.update(late=late, threads=threads)
    if threads:
        n = str(max(1, int(threads)))
        os.environ.update(OMP_NUM_THREADS=n, MKL_NUM_THREADS=n, OPENBLAS_NUM_THREADS=n)
        if sys.modules.get("numba") is None:
            os.environ["NUMBA_NUM_THREADS"] = n
        if late:
            set_threads(int(n))
    return describe()


def set_threads(n: int) -> None:
    """Both pools to ``n`` threads (numba at most its NUMBA_NUM_THREADS, fixed at its import)."""
    import numba
    import torch
    n = max(1, int(n))
    m = min(n, numba.config.NUMBA_NUM_THREADS)
    if numba.get_num_threads() != m:   # first: launching numba's omp layer resets OpenMP's count
        numba.set_num_threads(m)
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)


def describe() -> dict:
    """What the pools run with (torch and numba thread counts where they are imported)."""
    out = {"wait_policy": os.environ.get("OMP_WAIT_POLICY", "(default: spin)"), "cores": cores(),
           "threads": _configured.get("threads"), "imported_before": _configured.get("late", [])}
    for name in ("torch", "numba"):
        mod = sys.modules.get(name)     # None: imported as absent (a test, or a build without it)
        if mod is not None:
            out[f"{name}_threads"] = mod.get_num_threads()
    return out
