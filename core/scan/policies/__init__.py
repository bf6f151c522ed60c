"""View-selection policies behind one interface (see base.py). Each lives in its own module."""
from __future__ import annotations

from .base import Policy, SelectionCancelled, SelectionContext, select

_REGISTRY = {}


def register(name: str):
    def deco(cls):
        _REGISTRY[name] = cls
        cls.name = name
        return cls
    return deco


def available_policies() -> list[str]:
    _load_builtin()
    return sorted(_REGISTRY)


def get_policy(name: str, **options) -> Policy:
    _load_builtin()
    if name not in _REGISTRY:
        raise ValueError(f"unknown policy {name!r}; choose one of {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[name](**options)


def _load_builtin():
    from . import coverage, fisherrf, random  # noqa: F401  (modules register themselves)
    try:
        from . import auto3r  # noqa: F401
    except ImportError:
        pass


__all__ = ["Policy", "SelectionCancelled", "SelectionContext", "select", "get_policy", "available_policies", "register"]
