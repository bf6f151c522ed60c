"""Policy names: the five the product ships, old names kept for one release, and the research
variants the benchmarks register (bench/research_policies.py). Light: no torch, and no import of
the policy modules (they import this one; ``policies.get_policy`` loads them)."""
from __future__ import annotations

import warnings

# the shipped policies and the module that defines each (imported on first use)
SHIPPED = {"auto3r": "auto3r", "auto3r-paper": "auto3r", "coverage": "coverage", "fisherrf": "fisherrf",
           "random": "random"}
DEFAULT = "auto3r"

# old name -> (shipped policy, options): they keep working, with a one-line deprecation message
DEPRECATED = {
    "auto3r-photo": ("auto3r", {}),
    "auto3r-seen": ("auto3r", {"photo_power": 0.0, "score_power": 1.0}),
    "auto3r-no-spacing": ("auto3r-paper", {"spacing_deg": 0.0}),
}
# research variants that left the product: only the benchmarks register them
MOVED = ("auto3r-no-depth-uq", "auto3r-no-depth-blend", "auto3r-depth2", "auto3r-cover", "auto3r-spread",
         "auto3r-gain")

_REGISTRY: dict[str, type] = {}
_WARNED: set[str] = set()


def register(name: str):
    """Class decorator: the policy is made by ``policies.get_policy(name)``; bench/ and tests add
    their own."""
    def deco(cls):
        _REGISTRY[name] = cls
        cls.name = name
        return cls
    return deco


def available_policies() -> list[str]:
    """The shipped policies, and any a benchmark or test registered."""
    return sorted(set(SHIPPED) | set(_REGISTRY))


def deprecation(name: str) -> str | None:
    """The one-line message for an old policy name (None for a current one)."""
    if name in _REGISTRY or name not in DEPRECATED:
        return None
    new, opts = DEPRECATED[name]
    how = f" ({', '.join(f'{k}={v:g}' for k, v in opts.items())})" if opts else ""
    return (f"policy {name!r} is deprecated and goes in the next release; it runs as {new!r}{how}: "
            f"use --policy {new}")


def check_name(name: str) -> None:
    """Raise ValueError with one readable line for a name no policy answers to; warn (once per
    name, FutureWarning) for a deprecated one."""
    if name in SHIPPED or name in _REGISTRY:
        return
    if name in DEPRECATED:
        if name not in _WARNED:
            _WARNED.add(name)
            warnings.warn(deprecation(name), FutureWarning, stacklevel=3)
        return
    choose = f"choose one of {', '.join(available_policies())}"
    if name in MOVED:
        raise ValueError(f"policy {name!r} is a research variant now run only by the benchmarks "
                         f"(bench/active.py); {choose}")
    raise ValueError(f"unknown policy {name!r}; {choose}")
