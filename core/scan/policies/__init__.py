"""View-selection policies behind one interface (base.py), by name (registry.py).

Shipped: ``auto3r`` (the default, auto3r.py), ``auto3r-paper`` (the paper's score, auto3r.py),
``coverage``, ``fisherrf`` and ``random``. Research variants and oracles are registered by the
benchmarks (bench/research_policies.py), never by the product.
"""
from __future__ import annotations

import importlib

from . import registry
from .base import Policy, SelectionCancelled, SelectionContext, select
from .registry import DEFAULT, available_policies, check_name, deprecation, register


def get_policy(name: str, **options) -> Policy:
    """A new policy object by name (a deprecated name: its shipped policy, with its options)."""
    check_name(name)
    if name not in registry._REGISTRY and name in registry.DEPRECATED:
        name, fixed = registry.DEPRECATED[name]
        options = {**fixed, **options}
    if name not in registry._REGISTRY:
        importlib.import_module(f"{__name__}.{registry.SHIPPED[name]}")   # it registers itself
    return registry._REGISTRY[name](**options)


__all__ = ["Policy", "SelectionCancelled", "SelectionContext", "select", "get_policy", "available_policies",
           "register", "check_name", "deprecation", "DEFAULT"]
