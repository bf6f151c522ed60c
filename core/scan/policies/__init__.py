"""View-selection policies behind one interface (see base.py). Each lives in its own module."""
from __future__ import annotations

import importlib

from .base import Policy, SelectionCancelled, SelectionContext, select

_REGISTRY = {}


def register(name: str):
    def deco(cls):
        _REGISTRY[name] = cls
        cls.name = name
        return cls
    return deco


# the built-in policies and the module that registers each: their names are known without
# importing torch (a bad --policy fails at once); tests/test_active.py keeps this table true
BUILTIN = {"random": "random", "coverage": "coverage", "fisherrf": "fisherrf",
           **{n: "auto3r" for n in ("auto3r", "auto3r-no-depth-uq", "auto3r-no-depth-blend", "auto3r-depth2",
                                    "auto3r-no-spacing", "auto3r-cover", "auto3r-spread",
                                    "auto3r-gain", "auto3r-seen", "auto3r-photo")}}


def available_policies() -> list[str]:
    return sorted(set(BUILTIN) | set(_REGISTRY))


def get_policy(name: str, **options) -> Policy:
    if name in BUILTIN and name not in _REGISTRY:
        importlib.import_module(f"{__name__}.{BUILTIN[name]}")   # it registers itself
    if name not in _REGISTRY:
        raise ValueError(f"unknown policy {name!r}; choose one of {', '.join(available_policies())}")
    return _REGISTRY[name](**options)


def _load_builtin():
    for module in sorted(set(BUILTIN.values())):
        importlib.import_module(f"{__name__}.{module}")


__all__ = ["Policy", "SelectionCancelled", "SelectionContext", "select", "get_policy", "available_policies", "register"]
