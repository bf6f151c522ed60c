"""Shared fixtures. Blender tests use the real PyPI ``bpy`` module (never a mock).

bpy is imported lazily, only by tests that ask for the ``blender`` fixture, so core tests run
without it. The bpy module can crash on interpreter exit after a run; we leave with pytest's
own exit status through ``os._exit`` once everything is reported.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

from auto3r.core import threads

threads.configure()  # as the front ends: idle OpenMP threads sleep (a shared CI machine is busy)

REPO = Path(__file__).resolve().parents[1]
DATA = Path(__file__).resolve().parent / "data"


@pytest.fixture
def blender():
    """The bpy module with a factory-fresh empty scene, reset again after the test."""
    bpy = pytest.importorskip("bpy")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    yield bpy
    bpy.ops.wm.read_factory_settings(use_empty=True)


@pytest.fixture(scope="module")
def one_torch_thread():
    """Tiny scans train faster on one torch thread on a shared 2-core machine (2.7x measured under load)."""
    import torch
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def one_kernel_thread():
    """One numba and one torch thread: the kernels are deterministic for any thread count
    (test_train.py checks it), and on a shared 2-core machine oversubscribed numba threads make
    training several times slower."""
    import numba
    import torch
    before = numba.get_num_threads(), torch.get_num_threads()
    numba.set_num_threads(1)
    torch.set_num_threads(1)
    yield
    numba.set_num_threads(before[0])
    torch.set_num_threads(before[1])


@pytest.fixture(scope="module")
def bench_common():
    """bench/common.py (bench/ on the path), with the research policies it registers removed again
    afterwards."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
    from auto3r.core.scan.policies import registry
    before = set(registry._REGISTRY)
    import common as C
    yield C
    for name in set(registry._REGISTRY) - before - set(registry.SHIPPED):   # shipped ones register lazily
        registry._REGISTRY.pop(name, None)


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    if "bpy" in sys.modules:
        sys.stdout.flush()
        sys.stderr.flush()
        status = getattr(config, "_auto3r_exitstatus", 0)
        os._exit(int(status))


def pytest_sessionfinish(session, exitstatus):
    session.config._auto3r_exitstatus = exitstatus


def pytest_collection_modifyitems(config, items):
    """A test that asks for the ``blender`` fixture is a Blender test (``-m blender`` selects it)."""
    for item in items:
        if "blender" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.blender)
