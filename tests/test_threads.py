"""core/threads.py: the thread pools every front end configures first (fresh processes, since
OpenMP reads its environment once, when a runtime loads)."""
from __future__ import annotations

import json
import os
import subprocess
import sys

PROBE = ("import json, os; from auto3r.core import threads; d = threads.configure(); "
         "import numba, torch; print(json.dumps({**d, 'env': os.environ.get('OMP_WAIT_POLICY'), "
         "'kmp': os.environ.get('KMP_BLOCKTIME'), 'torch': torch.get_num_threads(), "
         "'numba': numba.get_num_threads()}))")


def _probe(**env) -> dict:
    base = {k: v for k, v in os.environ.items()
            if k not in ("OMP_WAIT_POLICY", "KMP_BLOCKTIME", "AUTO3R_THREADS", "OMP_NUM_THREADS", "NUMBA_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", PROBE], env={**base, **env}, capture_output=True, text=True,
                         timeout=300, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def test_passive_waits_before_the_libraries_load():
    d = _probe()
    assert d["env"] == d["wait_policy"] == "PASSIVE" and d["kmp"] == "0"
    assert d["imported_before"] == []            # so both OpenMP runtimes read it
    assert d["torch"] >= 1 and d["numba"] >= 1


def test_the_users_choice_and_auto3r_threads_win():
    d = _probe(OMP_WAIT_POLICY="ACTIVE", AUTO3R_THREADS="1")
    assert d["env"] == "ACTIVE" and d["threads"] == 1
    assert d["torch"] == 1 and d["numba"] == 1


def test_late_configure_still_sizes_the_pools():
    code = ("import json, torch, numba; from auto3r.core import threads; d = threads.configure(1); "
            "print(json.dumps({**d, 't': torch.get_num_threads(), 'n': numba.get_num_threads()}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True).stdout
    d = json.loads(out.strip().splitlines()[-1])
    assert sorted(d["imported_before"]) == ["numba", "torch"] and d["t"] == 1 and d["n"] == 1
