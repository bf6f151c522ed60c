"""Random next view (the lower baseline)."""
from __future__ import annotations

from .registry import register


@register("random")
class RandomPolicy:
    def __init__(self):
        pass

    def score(self, ctx):
        return ctx.rng.random(len(ctx.available))
