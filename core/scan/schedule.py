"""When the active scan adds its views: FisherRF's schedule scaled to the budget (no bpy)."""
from __future__ import annotations

import numpy as np

LAST_VIEW_FRACTION = 0.8  # a long schedule is compressed so its last view still gets 20 % of the training
PAPER_SCHEDULE = [400, 900, 1500, 2200, 3000, 3900, 4900, 6000, 7200, 8500, 9900, 11400, 13000,
                  14700, 16500, 18400]  # of 30000 iterations, 4 -> 20 views


def view_schedule(iterations: int, initial_views: int = 4, final_views: int = 20,
                  reference_iterations: int = 30000, warmup: int = 0) -> list[int]:
    """Iterations at which views are added: FisherRF's schedule (the gap grows by 100 x the
    current view count, starting at 100 x the initial count) scaled to the budget.

    ``warmup``: the first view is never added before this many iterations (capped at a quarter
    of the budget). Scaled to a small budget, the paper's first additions would come after a few
    dozen iterations, when the random initial Gaussians say nothing about the object yet; the
    whole scaled schedule is then delayed to start at the warm-up, its gaps kept, and compressed
    only where it would pass LAST_VIEW_FRACTION of the budget. (Spreading the additions between
    the warm-up and the scaled last addition instead put all 8 of a 12-view scan at iterations
    300-308 of 1500: every pick saw the same 4-view reconstruction.) The paper's 30k budget is
    unaffected by a warm-up below 400.

    Past 22 views (from 4) the growing gaps would reach beyond the budget whatever its length
    (25 views end at 98 % of it, 26 past it): such a schedule is scaled so that its last view
    comes at LAST_VIEW_FRACTION of the budget; shorter ones, the paper's among them, are unchanged.
    """
    n_add = final_views - initial_views
    if n_add < 0:
        raise ValueError(f"final views ({final_views}) < initial views ({initial_views})")
    t, cur = [], 100 * initial_views
    for k in range(n_add):
        t.append(cur)
        cur += 100 * (initial_views + k + 1)
    scale = iterations / reference_iterations
    if t and t[-1] > LAST_VIEW_FRACTION * reference_iterations:
        scale = LAST_VIEW_FRACTION * iterations / t[-1]
    x = np.array(t, np.float64) * scale
    w = min(int(warmup), iterations // 4)
    if n_add and x[0] < w:
        last = min(x[-1] + (w - x[0]), LAST_VIEW_FRACTION * iterations)
        x = w + (x - x[0]) * ((last - w) / max(x[-1] - x[0], 1e-9)) if n_add > 1 else np.array([w], np.float64)
    out, prev = [], 0
    for v in x:
        s = max(prev + 1, int(round(v)))
        out.append(s)
        prev = s
    if out and out[-1] >= iterations:
        raise ValueError(f"{iterations} iterations are too few to add {n_add} views; raise --iterations")
    return out
