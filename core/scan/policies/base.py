"""The policy interface: score every still-available candidate; the loop takes the argmax.

A policy never sees the test views, and only ever scores ``ctx.available`` (candidates not
captured yet), so it cannot pick a captured or a test view by construction.
"""
from __future__ import annotations

from dataclasses import dataclass, field
import time
from typing import Callable, Protocol

import numpy as np

from ...cameras import Camera


@dataclass
class SelectionContext:
    trainer: object                 # core.train.Trainer: the current reconstruction
    candidates: list[Camera]        # the whole candidate pool
    available: np.ndarray           # indices into ``candidates`` that may be chosen
    captured: list[int]             # candidate indices captured so far, in order (path mode: and the
                                    # frames taken along earlier paths, as entries of ``candidates``)
    iteration: int                  # current training iteration
    step: int                       # selection step (0 = first added view)
    rng: np.random.Generator        # the only randomness a policy may use
    center: np.ndarray              # object centre
    should_stop: Callable[[], bool] = field(default=lambda: False)  # the scan's cancel flag
    radius: float = 1.0             # object radius (scan units; the depth tolerance of visibility tests)
    cache: dict = field(default_factory=dict)  # per-step scratch a policy may fill (renders reused)
    sequence: int = 0               # 0: independent views; N: the candidates come in consecutive sequences
                                    # of N frames (path mode: each path's frames in travel order)

    def check_stop(self) -> None:
        """Policies call this between candidates: a cancelled scan stops within one candidate."""
        if self.should_stop():
            raise SelectionCancelled()


class SelectionCancelled(Exception):
    """The scan was cancelled while a policy was scoring."""


class Policy(Protocol):
    name: str

    def score(self, ctx: SelectionContext) -> np.ndarray:
        """Scores (len(ctx.available),), higher = more informative."""


def select(policy: Policy, ctx: SelectionContext) -> tuple[int, np.ndarray, float]:
    """(chosen candidate index, scores of the available candidates, seconds)."""
    if len(ctx.available) == 0:
        raise ValueError("no candidate views left to select from; use more --candidates")
    t0 = time.perf_counter()
    scores = np.asarray(policy.score(ctx), dtype=np.float64)
    dt = time.perf_counter() - t0
    if scores.shape != (len(ctx.available),):
        raise ValueError(f"policy {policy.name} returned {scores.shape} scores for {len(ctx.available)} candidates")
    s = np.where(np.isfinite(scores), scores, -np.inf)
    return int(ctx.available[int(np.argmax(s))]), scores, dt
