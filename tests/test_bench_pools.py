"""The benchmarks' pools mirror the product's active pool: rendered through the product (real
bpy, Cycles at a tiny size), they hold the candidates only, the plan is put before them per run,
and a pool of another size is refused instead of silently losing the plan (a cache rendered with
the plan inside once turned the plan off in a whole 12-view benchmark)."""
from __future__ import annotations

import json

import pytest

TINY = dict(resolution=24, candidates=10, test_views=2, iterations=30, samples=2, initial_views=2, final_views=4)


def test_pools_hold_the_candidates_and_the_plan_goes_first(bench_common, tmp_path):
    common = bench_common
    from auto3r.core.scan.policies import get_policy
    pools = common.capture_pools("suzanne", TINY, tmp_path / "cache")
    config = common.preset_config(TINY)
    assert config.plan_size == 4 and config.pool_size == 14      # the product's pool: plan + candidates
    assert len(pools.cands) == TINY["candidates"] == json.loads((tmp_path / "cache/meta.json").read_text())["candidates"]
    plan = [pools.setup.frame.view_to_world(v) for v in pools.cands[:4]]   # any 4 world views stand in
    res = common.run_pooled(pools, TINY, 0, get_policy("random"), plan=plan, estimate=False)
    assert len(res.captured) == 4 and all(i < 4 for i in res.captured[:TINY["initial_views"]])
    with pytest.raises(ValueError, match="render the pools anew"):
        common.run_pooled(pools, TINY, 0, get_policy("random"), plan=plan[:3], estimate=False)
    # a cache holding another pool (the plan inside) is rendered anew, not reused
    meta = tmp_path / "cache/meta.json"
    meta.write_text(json.dumps({**json.loads(meta.read_text()), "candidates": 14}))
    assert len(common.capture_pools("suzanne", TINY, tmp_path / "cache").cands) == 10
