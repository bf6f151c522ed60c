"""The active loop, the schedule, the policies' contract and FisherRF's Fisher information.

The loop is driven by a capture source that replays real Cycles renders of the default object
(tests/data/replay_suzanne, made by tests/data/make_replay.py with the project's capture code).
"""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from auto3r.core import viewpoints as VP
from auto3r.core.scan import ConfigError, Pool, ScanConfig, ScanSetup, run_scan
from auto3r.core.scan.schedule import PAPER_SCHEDULE, view_schedule
from auto3r.core.cameras import Camera, look_at
from auto3r.core.render.fisher import fisher_diag
from auto3r.core.scan.policies import SelectionCancelled, SelectionContext, available_policies, get_policy, select
from auto3r.core.render import Backend, render
from auto3r.core.training.trainer import Trainer, TrainConfig
from auto3r.core.assets.captures import load_views

from conftest import DATA

REPLAY = DATA / "replay_suzanne"


@pytest.fixture(scope="module")
def replay():
    cands = load_views(REPLAY / "candidates")
    tests = load_views(REPLAY / "test")
    meta = json.loads((REPLAY / "meta.json").read_text())
    return cands, tests, meta


@pytest.fixture(autouse=True)
def one_thread():
    # fast and deterministic on a shared 2-core machine
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _setup(replay) -> ScanSetup:
    cands, tests, meta = replay
    return ScanSetup.from_summary(meta, [v.camera for v in cands], [v.camera for v in tests])


def _scan(replay, policy, seed=0, iterations=240, final=8, calls=None, should_stop=None, first_view=0, **kw):
    """A one-phase active scan of the replayed pools with run_scan, one view a step; the ScanResult."""
    cands, tests, meta = replay

    def capture(pool, i):
        if pool is Pool.CANDIDATE and calls is not None:
            calls.append(i)
        return (cands if pool is Pool.CANDIDATE else tests)[i]

    name = policy if isinstance(policy, str) else policy.name
    config = ScanConfig(mode="active", candidates=len(cands), eval_views=len(tests), initial_views=3, views=final,
                        iterations=iterations, seed=seed, init_points=800, policy=name, resolution=len(cands[0].rgb),
                        first_view=first_view, select_iterations=0)
    return run_scan(config, _setup(replay), capture, should_stop=should_stop,
                    policy=None if isinstance(policy, str) else policy, **kw)


def _initial(replay, k=3):
    return VP.farthest_point_order(np.stack([v.camera.center for v in replay[0]]), first=0, k=k)


# --- schedule -------------------------------------------------------------------------------

def test_schedule_matches_paper_and_scales():
    assert view_schedule(30000, 4, 20) == PAPER_SCHEDULE
    s = view_schedule(3000, 4, 20)
    assert len(s) == 16 and s == sorted(set(s))
    assert all(abs(a - b / 10) <= 1 for a, b in zip(s, PAPER_SCHEDULE))
    assert view_schedule(1000, 4, 4) == []
    with pytest.raises(ValueError, match="too few"):
        view_schedule(10, 4, 20)
    with pytest.raises(ValueError):
        view_schedule(1000, 5, 4)


def test_schedule_warmup():
    # the paper's budget is unchanged by a warm-up below its first addition
    assert view_schedule(30000, 4, 20, warmup=300) == PAPER_SCHEDULE
    # a small budget: the scaled schedule is delayed to start at the warm-up, its gaps kept
    s = view_schedule(2000, 4, 20, warmup=300)
    plain = view_schedule(2000, 4, 20)
    assert s[0] == 300 and len(s) == 16 and s == sorted(set(s))
    assert np.abs(np.diff(s) - np.diff(plain)).max() <= 1 and s[-1] == 300 + plain[-1] - plain[0]
    assert view_schedule(100, 4, 8, warmup=300)[0] == 25  # capped at a quarter of the budget
    # few views: the additions are not squeezed just past the warm-up (they were at 300-308), so
    # each selection sees the views before it trained
    assert view_schedule(1500, 4, 12, warmup=300) == [300, 325, 355, 390, 430, 475, 525, 580]
    assert view_schedule(3000, 4, 8, warmup=300) == [300, 350, 410, 480]
    # a delayed schedule that would pass 80 % of the budget is compressed to end there
    s = view_schedule(1500, 4, 24, warmup=300)
    assert s[0] == 300 and s[-1] == 1200 and np.all(np.diff(np.diff(s)) >= -1)


def test_long_schedules_fit_the_budget():
    # the growing gaps of 26+ views would end past any budget: compressed, the last view comes at
    # 80 % of it (so more iterations do help); 22 views and fewer keep the paper's shape
    for it in (2000, 3000, 30000):
        for views in (26, 40, 60):
            s = view_schedule(it, 4, views, warmup=300)
            assert len(s) == views - 4 and s == sorted(set(s)) and 300 <= s[0] < 0.05 * it + 300
            assert s[-1] <= round(0.8 * it) + 1 and np.diff(s)[-1] > np.diff(s)[0]
    assert view_schedule(30000, 4, 22)[-1] == 22500 and view_schedule(30000, 4, 23)[-1] == 24000
    with pytest.raises(ValueError, match="too few"):
        view_schedule(50, 4, 60)                       # now the message's advice is true
    assert view_schedule(400, 4, 60)[-1] < 400


def test_pools_are_disjoint_and_shaped():
    for layout in ("sphere", "hemisphere"):
        c = VP.candidate_directions(256, layout)
        t = VP.test_directions(256, layout)
        assert c.shape == t.shape == (256, 3)
        assert np.allclose(np.linalg.norm(c, axis=1), 1)
        # no test direction coincides with a candidate, nor a validation one with either
        assert (c @ t.T).max() < 1 - 1e-6
        v = VP.validation_directions(8, layout)
        assert (v @ c.T).max() < 1 - 1e-6 and (v @ t.T).max() < 1 - 1e-6
        if layout == "hemisphere":
            assert c[:, 2].min() >= 0 and t[:, 2].min() >= 0


def test_held_out_views_sit_as_near_the_training_views_as_a_random_direction():
    """The test and validation lattices are turned at setup so they read neither high nor low:
    each one's mean angle to the nearest training view within 5 % of a random direction's, every
    view 3 degrees clear of the others' (the test lattice's among 128 candidates: apart at all).
    The fixed test lattice read 40 % near in the default scan (20 views, 16 test views)."""
    for layout in ("sphere", "hemisphere"):
        uniform = VP.fibonacci_directions(3000, hemisphere=layout == "hemisphere", rotation=0.123)
        for views, tests in ((8, 32), (12, 32), (20, 16), (20, 32), (40, 32), (64, 16), (128, 32)):
            train = VP.candidate_directions(views, layout)
            test = VP.test_directions(tests, layout, train)
            v = VP.validation_directions(8, layout, train, test)
            assert test.shape == (tests, 3) and v.shape == (8, 3) and np.allclose(np.linalg.norm(v, axis=1), 1)
            for held in (test, v):
                ratio = VP.nearest_degrees(held, train).mean() / VP.nearest_degrees(uniform, train).mean()
                assert abs(ratio - 1) < 0.05, (layout, views, tests, ratio)
            assert VP.nearest_degrees(v, np.concatenate([train, test])).min() >= VP.MIN_APART_DEG
            assert VP.nearest_degrees(test, train).min() >= (VP.MIN_APART_DEG if views < 128 else 1.0)
    old = VP.test_directions(16, "sphere")     # without training views: the first turn, as before
    assert np.allclose(old, VP.fibonacci_directions(16, offset=0.25, rotation=1.0))


# --- the loop -------------------------------------------------------------------------------

@pytest.mark.parametrize("policy", ["random", "coverage", "fisherrf", "auto3r"])
def test_loop_with_replayed_renders(replay, policy):
    calls = []
    res = _scan(replay, policy, calls=calls)
    cands, tests, _ = replay
    m = res.metrics
    assert m["views"] == 8 and m["iterations"] == 240 and m["completed"]
    assert len(res.captured) == 8 == len(set(res.captured)) and calls == res.captured
    assert res.captured[:3] == _initial(replay) and res.captured[0] == 0
    assert [s["iteration"] for s in res.steps] == m["schedule"] == view_schedule(240, 3, 8, warmup=300)
    for s in res.steps:
        # scores were given for exactly the not-yet-captured candidates, and the pick is the argmax
        done_before = set(res.captured[: s["views"]])
        assert set(s["scores"]) == set(range(len(cands))) - done_before
        assert s["selected"] not in done_before
        assert s["selected"] == max(s["scores"], key=lambda k: (s["scores"][k], -k))
        assert np.isfinite(s["psnr_mean"]) and s["selection_ms"] >= 0
    assert np.isfinite(m["psnr_mean"]) and m["psnr_mean"] > 12
    # test views are never candidates: no test camera equals a candidate camera
    cc = np.stack([v.camera.center for v in cands])
    for t in tests:
        assert np.linalg.norm(cc - t.camera.center, axis=1).min() > 1e-3


@pytest.mark.parametrize("policy", ["random", "fisherrf", "auto3r"])
def test_loop_is_deterministic(replay, policy):
    a = _scan(replay, policy, seed=3, iterations=120, final=5)
    b = _scan(replay, policy, seed=3, iterations=120, final=5)
    assert a.captured == b.captured
    for k, v in a.trainer.gaussians.params.items():
        assert torch.equal(v, b.trainer.gaussians.params[k])


def test_random_policy_depends_on_seed(replay):
    picks = {tuple(_scan(replay, "random", seed=s, iterations=60, final=6).captured) for s in range(4)}
    assert len(picks) > 1


def test_first_view_drawn_from_the_seed(replay):
    """first_view=-1: each seed spreads its first views from a candidate of its own, so even
    coverage (no randomness) scans differently per seed; the same seed repeats itself."""
    pos = np.stack([v.camera.center for v in replay[0]])
    firsts = set()
    for seed in range(4):
        got = _scan(replay, "coverage", seed=seed, iterations=40, final=4, first_view=-1).captured
        assert got[:3] == VP.farthest_point_order(pos, first=got[0], k=3)
        firsts.add(got[0])
    assert len(firsts) > 1
    again = _scan(replay, "coverage", seed=3, iterations=40, final=4, first_view=-1).captured
    assert again == got
    assert _scan(replay, "coverage", iterations=40, final=4, first_view=7).captured[0] == 7
    for bad in (-2, ScanConfig(mode="active", candidates=len(replay[0]), views=4).pool_size):
        with pytest.raises(ConfigError, match="first_view"):
            _scan(replay, "coverage", iterations=40, final=4, first_view=bad)


def test_active_pool_holds_the_plan():
    """Active scans on the sphere and hemisphere choose from fixed mode's views for the budget (the
    plan, first in the pool) and the candidates, and take their first views from the plan (its
    own farthest points); fixed mode and the robot's reachable poses have no plan."""
    from dataclasses import replace
    from auto3r.core.scan.loop import initial_order
    from auto3r.core.scan.setup import ObjectGeometry
    geom = ObjectGeometry(np.array([0.1, -0.2, 0.3]), 0.5, np.array([-0.3, -0.6, 0.0]), np.array([0.5, 0.2, 0.6]))
    for layout in ("sphere", "hemisphere"):
        active = ScanConfig(mode="active", views=12, candidates=64, layout=layout)
        fixed = ScanConfig(mode="fixed", views=12, layout=layout)
        assert (active.plan_size, active.pool_size, fixed.plan_size, fixed.pool_size) == (12, 76, 0, 12)
        setups = [ScanSetup.around(c, geom, lambda c2w: Camera(64, 64, 60.0, 60.0, 32.0, 32.0, c2w))
                  for c in (active, fixed)]
        pos = np.stack([c.center for c in setups[0].candidates])
        assert len(pos) == 76
        assert np.allclose(pos[:12], [c.center for c in setups[1].candidates])
        cell, inside = VP.plan_cells(pos, setups[0].center, 12, layout == "hemisphere")
        assert list(cell[:12]) == list(range(12)) and inside[:12].all() and 12 < inside.sum() < 76
        d = VP.candidate_directions(76, layout, 12)
        assert np.array_equal(d[12:], VP.candidate_directions(64, layout))
        firsts = set()
        for seed, fv in ((0, 0), (1, -1), (2, -1), (3, -1), (0, 40)):
            order = initial_order(replace(active, seed=seed, first_view=fv), pos, 12)
            assert sorted(order) == list(range(76)) and sorted(order[:12]) == list(range(12))
            assert order[:12] == VP.farthest_point_order(pos[:12], first=order[0])
            firsts.add(order[0])
        assert len(firsts) > 1     # -1: each seed starts from a plan view of its own
        near = initial_order(replace(active, first_view=40), pos, 12)[0]
        assert near == np.argmin(np.linalg.norm(pos[:12] - pos[40], axis=1))
        assert initial_order(active, pos, 0)[:3] == VP.farthest_point_order(pos, first=0, k=3)   # no plan
    assert ScanConfig(mode="active", layout="robot", views=12, candidates=64).plan_size == 0
    with pytest.raises(ValueError, match="plan"):
        VP.candidate_directions(4, "sphere", 5)


@pytest.mark.parametrize("per_step", [1, 2])
def test_one_view_per_plan_cell(replay, per_step):
    """With a plan at the front of the pool, each plan view's cell takes one view: every captured
    view lies in a cell of its own, within half the plan's spacing of that cell's plan view, also
    when a selection adds more than one view. 6 well-spread replayed cameras, put first, stand in
    for the plan."""
    cands, tests, meta = replay
    plan = 6
    spread = _initial(replay, plan)
    order = spread + [i for i in range(len(cands)) if i not in spread]
    cands = [cands[i] for i in order]
    replay = (cands, tests, meta)
    config = ScanConfig(mode="active", candidates=len(cands) - plan, eval_views=len(tests), initial_views=3,
                        views=plan, iterations=60, seed=1, init_points=800, policy="random",
                        resolution=len(cands[0].rgb), select_iterations=0, views_per_step=per_step)
    assert config.plan_size == plan and config.pool_size == len(cands)
    setup = _setup(replay)
    res = run_scan(config, setup, lambda pool, i: (cands if pool is Pool.CANDIDATE else tests)[i])
    got = res.captured
    assert not any("plan" in n for n in res.notes)
    cell, inside = VP.plan_cells([c.center for c in setup.candidates], setup.center, plan)
    assert len(got) == plan and len({int(cell[i]) for i in got}) == plan and all(inside[i] for i in got)
    assert set(got[:3]) <= set(range(plan)) and any(i >= plan for i in got)   # random picks nudge the plan
    assert inside[:plan].all() and list(cell[:plan]) == list(range(plan))
    assert not inside.all()          # some cameras lie between the cells and are never offered
    if per_step == 1:                # a camera removed: chosen from all the others, and said so
        res = run_scan(config, _setup((cands[:-1], tests, meta)),
                       lambda pool, i: (cands if pool is Pool.CANDIDATE else tests)[i])
        assert res.notes == [f"{len(cands) - 1} cameras are not the placed plan and candidates ({plan} and "
                             f"{len(cands) - plan}): the views are chosen from all of them, without the plan"]


def test_cancel_stops_the_loop(replay):
    n = {"i": 0}

    def stop():
        n["i"] += 1
        return n["i"] > 50

    res = _scan(replay, "coverage", should_stop=stop)
    assert res.cancelled and res.trainer.step < 240
    assert not res.metrics["completed"]


@pytest.mark.parametrize("policy", ["fisherrf", "auto3r"])
def test_cancel_during_selection(replay, policy):
    """Cancel while the policy is scoring: the policy stops within one candidate (batch), the
    loop ends cancelled and captures nothing more."""
    flag = {"stop": False, "scored": 0}
    inner = get_policy(policy, **({"batch": 4} if policy == "auto3r" else {}))

    class Flipping:
        name = policy

        def score(self, ctx):
            flag["stop"] = True          # the user presses Cancel as scoring starts
            flag["scored"] += 1
            return inner.score(ctx)

    res = _scan(replay, Flipping(), should_stop=lambda: flag["stop"])
    assert res.cancelled and flag["scored"] == 1 and not res.steps
    assert len(res.captured) == 3
    # directly: a context whose flag is set makes the policy raise at once
    ctx = _context(replay, [0, 5, 11])
    ctx.should_stop = lambda: True
    with pytest.raises(SelectionCancelled):
        inner.score(ctx)


def test_config_errors(replay):
    with pytest.raises(ConfigError, match="layout"):
        ScanConfig(layout="cube")
    with pytest.raises(ValueError, match="24 candidates cannot provide 30 views"):   # cameras of its own
        _scan(replay, "random", final=30)
    ScanConfig(mode="active", candidates=10, views=40).validate()       # the plan provides the views
    with pytest.raises(ConfigError, match="candidates"):
        ScanConfig(mode="active", layout="robot", candidates=10, views=40).validate()
    with pytest.raises(ValueError, match="unknown policy"):
        get_policy("oracle")
    assert {"random", "coverage", "fisherrf"} <= set(available_policies())


def test_five_shipped_policies_known_without_torch_and_old_names_for_one_release():
    import subprocess, sys
    from auto3r.core.scan.policies.registry import SHIPPED
    # the names are known without importing a policy module (no torch: a bad --policy fails at once);
    # making each registers exactly the shipped five
    code = ("import sys, json; from auto3r.core.scan import policies as P; names = P.available_policies(); "
            "assert 'torch' not in sys.modules, 'torch imported'; "
            "[P.get_policy(n) for n in names]; print(json.dumps([names, sorted(P.registry._REGISTRY)]))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    names, registered = json.loads(r.stdout.strip().splitlines()[-1])
    assert names == registered == sorted(SHIPPED) == ["auto3r", "auto3r-paper", "coverage", "fisherrf", "random"]
    # an old name still makes its policy, with one FutureWarning (once per process)
    from auto3r.core.scan.policies import registry
    registry._WARNED.difference_update({"auto3r-photo", "auto3r-seen", "auto3r-no-spacing"})
    with pytest.warns(FutureWarning, match="'auto3r-photo' is deprecated.*'auto3r'"):
        assert type(get_policy("auto3r-photo")).name == "auto3r"
    with pytest.warns(FutureWarning, match="'auto3r-seen' is deprecated"):
        seen = get_policy("auto3r-seen")
    assert seen.name == "auto3r" and seen.photo_power == 0 and seen.score_power == 1
    with pytest.warns(FutureWarning, match="'auto3r-no-spacing' is deprecated.*'auto3r-paper'"):
        plain = get_policy("auto3r-no-spacing")
    assert plain.spacing_deg == 0 and plain.name == "auto3r-paper"
    # a research variant is not in the product
    with pytest.raises(ValueError, match="research variant.*bench/active.py"):
        get_policy("auto3r-gain")


def test_scan_help_lists_the_five_policies():
    import subprocess, sys
    r = subprocess.run([sys.executable, "-m", "auto3r.auto3r_addon.cli", "scan", "--help"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "--policy {auto3r,auto3r-paper,coverage,fisherrf,random}" in r.stdout
    text = " ".join(r.stdout.split())
    policy = text[text.rindex("--policy {"):text.index("--uq-weights UQ_WEIGHTS ")]
    assert "auto3r-photo" not in policy and "auto3r-seen" not in policy and "(default auto3r)" in policy
    top = subprocess.run([sys.executable, "-m", "auto3r.auto3r_addon.cli", "--help"], capture_output=True,
                         text=True, timeout=120).stdout
    assert "{scan,batch,calibrate}" in top and "uq-" not in top and "SUPPRESS" not in top and "batch-worker" not in top


# --- policy contract ------------------------------------------------------------------------

def _context(replay, captured, seed=0):
    cands, _, meta = replay
    tr = Trainer(TrainConfig(iterations=100, seed=0, init_points=500), meta["box_min"], meta["box_max"],
                 1.1 * meta["distance"], [cands[i] for i in captured])
    tr.train(30)
    avail = np.array([i for i in range(len(cands)) if i not in captured])
    return SelectionContext(tr, [v.camera for v in cands], avail, list(captured), tr.step, 0,
                            np.random.default_rng(seed), np.array(meta["center"]))


@pytest.mark.parametrize("policy", ["random", "coverage", "fisherrf", "auto3r", "auto3r-paper"])
def test_policy_contract(replay, policy):
    captured = [0, 5, 11]
    ctx = _context(replay, captured)
    idx, scores, dt = select(get_policy(policy), ctx)
    assert idx in ctx.available and idx not in captured
    assert scores.shape == (len(ctx.available),) and np.all(np.isfinite(scores))
    # same inputs, same seed -> same scores
    _, again, _ = select(get_policy(policy), _context(replay, captured))
    np.testing.assert_array_equal(scores, again)


def test_auto3r_with_its_terms_off_is_the_papers_score(replay):
    ctx = _context(replay, [0, 5, 11])
    ctx.trainer.train(120)
    paper = get_policy("auto3r-paper").score(ctx)
    assert np.all(np.isfinite(paper)) and paper.std() > 0
    np.testing.assert_allclose(get_policy("auto3r", score_power=1, unseen_deg=0, photo_power=0).score(ctx), paper)
    for bad in ("score_power", "unseen_deg", "unseen_power", "photo_power", "spacing_deg"):
        with pytest.raises(ValueError, match=bad):
            get_policy("auto3r", **{bad: -1})


def test_a_view_like_a_captured_one_scores_low_without_the_spacing(replay):
    # view 5 is captured; scored as if it were available, the unseen and photo terms (spacing
    # off) rank it below nearly every other view: what it would show is seen, and agrees
    ctx = _context(replay, [0, 5, 11])
    ctx.trainer.train(120)
    ctx.available = np.array([5] + list(ctx.available))
    s = get_policy("auto3r", spacing_deg=0).score(ctx)
    assert np.all(s >= 0) and s[0] < np.percentile(s[1:], 10)


def test_unseen_fraction_sees_the_captured_views_and_narrows_with_the_kernel(replay):
    ctx = _context(replay, [0, 5, 11])
    ctx.trainer.train(120)
    pol, renders = get_policy("auto3r"), []
    pol.maps(ctx, [5] + list(ctx.available), renders)
    wide = np.concatenate([pol.unseen(ctx, *r) for r in renders])
    narrow = np.concatenate([get_policy("auto3r", unseen_deg=10).unseen(ctx, *r) for r in renders])
    assert np.all((wide >= 0) & (wide <= 1)) and wide[1:].std() > 0.01   # it tells the candidates apart
    assert wide[0] < 0.05 < wide[1:].mean()                                # a captured view is seen
    assert np.all(narrow >= wide - 1e-9) and narrow.mean() > wide.mean()


def test_photo_error_rises_where_the_reconstruction_disagrees_with_the_captures(replay):
    from auto3r.core.uncertainty.renders import render_views
    ctx = _context(replay, [0, 5, 11])
    ctx.trainer.train(120)
    pol, renders = get_policy("auto3r"), []
    pol.maps(ctx, [5] + list(ctx.available), renders)
    small = np.concatenate([pol.photo(ctx, *r) for r in renders])          # at the networks' 64 px
    full = np.concatenate([pol.photo(ctx, r[0], *render_views(ctx.trainer, r[0], 0)) for r in renders])
    for err in (small, full):
        assert np.all(err > 0) and err.std() > 1e-3     # it tells the candidates apart
        assert err[0] < np.median(err[1:])              # a captured view agrees with its own image
    assert not np.allclose(small, full)
    # wrong colours in the Gaussians: every view that sees captured surface disagrees more
    with torch.no_grad():
        ctx.trainer.gaussians.params["sh_dc"] += 0.8
    ctx.cache.clear()
    wrong = np.concatenate([pol.photo(ctx, r[0], *render_views(ctx.trainer, r[0], 0)) for r in renders])
    assert np.all(wrong > full) and wrong.mean() > 1.2 * full.mean()
    # the default measures it at the capture size up to 128 px; -1: at the networks' size
    cam = renders[0][0][0]
    assert pol.photo_side(cam.scaled_long_side(512)) == 128 and pol.photo_side(cam.scaled_long_side(96)) == 96
    assert get_policy("auto3r", photo_resolution=-1).photo_side(cam.scaled_long_side(512)) == 64
    with pytest.raises(ValueError, match="photo_resolution"):
        get_policy("auto3r", photo_resolution=-2)


def test_coverage_picks_the_farthest_direction(replay):
    ctx = _context(replay, [0])
    idx, _, _ = select(get_policy("coverage"), ctx)
    c = np.array(ctx.center)
    d = lambda i: (ctx.candidates[i].center - c) / np.linalg.norm(ctx.candidates[i].center - c)
    angles = [np.arccos(np.clip(d(i) @ d(0), -1, 1)) for i in ctx.available]
    assert np.isclose(np.arccos(np.clip(d(idx) @ d(0), -1, 1)), max(angles))


def test_select_rejects_empty_pool(replay):
    ctx = _context(replay, [0])
    ctx.available = np.array([], int)
    with pytest.raises(ValueError, match="no candidate"):
        select(get_policy("random"), ctx)


# --- FisherRF's Fisher information against brute-force autograd ---------------------------

@pytest.mark.parametrize("degree", [0, 2, 3])
def test_fisher_matches_bruteforce_autograd(degree):
    g = torch.Generator().manual_seed(degree)
    n = 6
    means = (torch.randn(n, 3, generator=g) * 0.3).double().requires_grad_()
    quats = torch.randn(n, 4, generator=g).double()
    ls = (torch.rand(n, 3, generator=g) * 0.5 - 2.0).double().requires_grad_()
    lo = torch.randn(n, generator=g).double().requires_grad_()
    sh = (torch.randn(n, 16, 3, generator=g) * 0.3).double()
    sh[:, 0] += 0.5
    sh.requires_grad_()
    cam = Camera.from_fov(look_at([0, -3, 0.5], [0, 0, 0]), 12, 10, 40)
    img = render(means, quats, torch.exp(ls), torch.sigmoid(lo), cam, sh=sh, sh_degree=degree,
                 backend=Backend.TORCH, antialias=False).color  # Fisher's model: INRIA's dilation
    params = [means, ls, lo, sh]
    H = [torch.zeros_like(p) for p in params]
    for y in range(cam.height):
        for x in range(cam.width):
            for c in range(3):
                grads = torch.autograd.grad(img[y, x, c], params, retain_graph=True, allow_unused=True)
                for h, gr in zip(H, grads):
                    if gr is not None:
                        h += gr ** 2
    ref = np.concatenate([H[0].numpy(), H[1].numpy(), H[2].numpy()[:, None], H[3].reshape(n, 48).numpy()], 1)
    got = fisher_diag(means.detach().numpy(), quats.numpy(), ls.detach().numpy(), lo.detach().numpy(),
                      sh.detach().numpy(), cam, degree)
    assert got.shape == (n, 55)
    for sl in (slice(0, 3), slice(3, 6), slice(6, 7), slice(7, 55)):
        assert np.abs(got[:, sl] - ref[:, sl]).sum() <= 1e-4 * np.abs(ref[:, sl]).sum() + 1e-9
    assert ref[:, :7].sum() > 0


def test_fisher_zero_gaussians():
    cam = Camera.from_fov(look_at([0, -3, 0], [0, 0, 0]), 8, 8, 40)
    z = np.zeros((0, 3), np.float32)
    out = fisher_diag(z, np.zeros((0, 4), np.float32), z, np.zeros(0, np.float32),
                      np.zeros((0, 16, 3), np.float32), cam, 3)
    assert out.shape == (0, 55)


def test_coverage_with_nothing_captured(replay):
    cands, _, meta = replay
    ctx = SelectionContext(None, [v.camera for v in cands], np.arange(len(cands)), [], 0, 0,
                           np.random.default_rng(0), np.array(meta["center"]))
    s = get_policy("coverage").score(ctx)
    assert s.shape == (len(cands),) and np.all(s == 0)


# --- two phases: choose on a provisional reconstruction, then train a fresh one ---------------

def _two_phase(replay, **kw):
    cands, tests, meta = replay
    base = dict(mode="active", candidates=len(cands), eval_views=len(tests), initial_views=3, views=8, iterations=240,
                init_points=800, policy="coverage", resolution=len(cands[0].rgb), first_view=0, select_iterations=0,
                views_per_step=1)
    config = ScanConfig(**{**base, **kw})
    return config, lambda pool, i: (cands if pool is Pool.CANDIDATE else tests)[i]


def test_a_two_phase_scan_is_a_fixed_scan_of_the_views_it_chose(replay):
    config, capture = _two_phase(replay, select_iterations=120)
    two = run_scan(config, _setup(replay), capture)
    m = two.metrics
    assert m["views"] == 8 and m["iterations"] == 240 and m["completed"] and len(two.steps) == 5
    assert max(s["iteration"] for s in two.steps) <= 120 == config.select_iterations   # chosen early
    assert two.trainer.step == 240 and two.trainer.config.iterations == 240
    # the final reconstruction is a fixed scan of the chosen views, bit for bit
    setup = _setup(replay)
    setup.candidates = [setup.candidates[i] for i in two.captured]
    fixed_config, _ = _two_phase(replay, mode="fixed", candidates=8)
    fixed = run_scan(fixed_config, setup, lambda pool, i: capture(pool, two.captured[i] if pool is Pool.CANDIDATE else i))
    for k, v in two.trainer.gaussians.params.items():
        assert torch.equal(v, fixed.trainer.gaussians.params[k]), k
    assert fixed.metrics["psnr_mean"] == m["psnr_mean"]
    # chosen earlier than a one-phase scan chooses them: on the shorter provisional budget's schedule
    one = run_scan(_two_phase(replay)[0], _setup(replay), capture)
    assert max(s["iteration"] for s in one.steps) > max(s["iteration"] for s in two.steps)
    with pytest.raises(ConfigError, match="select_iterations"):
        _two_phase(replay, select_iterations=120, mode="fixed")[0].validate()
    with pytest.raises(ConfigError, match="select_iterations.*too few"):
        _two_phase(replay, select_iterations=5)[0].validate()


def test_views_per_step_adds_a_spaced_batch_from_one_selection(replay, tmp_path):
    from auto3r.core.scan.checkpoint import ScanStore
    from auto3r.core.scan.protocol import CaptureCancelled
    config, capture = _two_phase(replay, select_iterations=120, views_per_step=2)
    one = run_scan(_two_phase(replay, select_iterations=120)[0], _setup(replay), capture)
    two = run_scan(config, _setup(replay), capture)
    assert two.metrics["views"] == 8 and two.metrics["completed"] and len(set(two.captured)) == 8
    assert [len(s.get("batch", [s["selected"]])) for s in two.steps] == [2, 2, 1]     # 5 views from 3 selections
    assert [s["step"] for s in two.steps] == [0, 2, 4]
    assert two.steps[0]["selected"] == one.steps[0]["selected"]    # the same scores' best first
    setup = _setup(replay)
    for s in two.steps[:2]:    # the second pick: not simply the second-best score when it sits by the first
        a, b = s["batch"]
        assert s["scores"][a] == max(s["scores"].values())
        order = sorted(s["scores"], key=s["scores"].get, reverse=True)
        d = lambda i, j: np.linalg.norm(setup.candidates[i].center - setup.candidates[j].center)
        assert b == order[1] or d(a, order[1]) < d(a, b)
    # a capture cancelled inside a batch: the step is undone whole, and the resumed scan is the same scan
    store, calls = ScanStore(tmp_path), {"n": 0}

    def failing(pool, i):
        if pool is Pool.CANDIDATE and i == two.steps[1]["batch"][1]:
            calls["n"] += 1
            if calls["n"] == 1:
                raise CaptureCancelled()
        return capture(pool, i)
    first = run_scan(config, _setup(replay), failing, store=store)
    assert first.cancelled and store.load()["captured"] == two.captured[:5]
    res = run_scan(config, _setup(replay), failing, store=store, resume=store.load())
    assert res.metrics["completed"] and res.captured == two.captured
    for k, v in two.trainer.gaussians.params.items():
        assert torch.equal(v, res.trainer.gaussians.params[k]), k
    with pytest.raises(ConfigError, match="views_per_step"):
        ScanConfig(mode="fixed", views_per_step=2).validate()
    with pytest.raises(ConfigError, match="views_per_step"):
        ScanConfig(layout="robot", views=12, views_per_step=2).validate()
    # out of range: refused in every mode, not clamped
    for kw in ({"views_per_step": -2}, {"select_iterations": -3}, {"select_iterations": 2_000_000}):
        for mode in ("auto", "fixed", "active"):
            with pytest.raises(ConfigError, match=next(iter(kw))):
                ScanConfig(mode=mode, **kw).validate()
    assert ScanConfig(views_per_step=4).validate().resolved().mode.value == "active"


def test_the_active_recipe_follows_the_measurements():
    """An active scan chooses on a provisional reconstruction of half the budget, four views a
    selection; one phase and one view a step with a stop target and on the robot; explicit
    settings are kept, and fixed mode has neither."""
    recipe = lambda **kw: (lambda c: (c.select_iterations, c.views_per_step))(ScanConfig(**kw).validate().resolved())
    assert recipe(mode="active") == (1500, 4)
    assert recipe(mode="active", quality="preview") == (500, 4)
    assert recipe(mode="active", iterations=5000) == (2500, 4)
    assert recipe(mode="active", stop_gain=0.2) == (0, 1) == recipe(stop_at=30.0)
    assert recipe(layout="robot", views=12, mode="active") == (0, 1)
    assert recipe(mode="active", select_iterations=0) == (0, 1)
    assert recipe(mode="active", views_per_step=2) == (1500, 2)
    assert recipe(mode="active", select_iterations=0, views_per_step=3) == (0, 3)
    assert recipe() == (0, 1) == recipe(mode="fixed")
    for bad in ({"select_iterations": -2, "mode": "active"}, {"views_per_step": -1, "mode": "active"}):
        with pytest.raises(ConfigError, match=next(iter(bad))):
            ScanConfig(**bad).validate()


@pytest.mark.parametrize("stop_at", [20, 200])    # in the provisional phase; in the final one
def test_a_two_phase_scan_stopped_in_either_phase_resumes_to_the_same_scan(replay, tmp_path, stop_at):
    from auto3r.core.scan.checkpoint import ScanStore
    config, capture = _two_phase(replay, select_iterations=120, checkpoint_every=40)
    whole = run_scan(config, _setup(replay), capture)
    store = ScanStore(tmp_path)
    steps = {"n": 0}

    def stop():
        steps["n"] += 1
        return steps["n"] > stop_at
    first = run_scan(config, _setup(replay), capture, store=store, should_stop=stop)
    assert first.cancelled
    state = store.load()
    assert state["phase"] == ("select" if stop_at == 20 else "final")
    res = run_scan(config, _setup(replay), capture, store=store, resume=state)
    assert res.metrics["completed"] and res.captured == whole.captured
    for k, v in whole.trainer.gaussians.params.items():
        assert torch.equal(v, res.trainer.gaussians.params[k]), k


def test_auto_mode_selects_only_where_it_was_measured_to_pay():
    """The default mode: fixed well-spread views for a Blender scan of the sphere or hemisphere and a
    planned tour on the robot; active for a stop target, a named policy, the two-phase selection or
    the robot's travel, budget and path selection; an explicit mode is kept."""
    from auto3r.core.scan.config import ScanMode
    assert ScanConfig().mode is ScanMode.AUTO
    for kw, views in (({}, 40), ({"layout": "hemisphere"}, 40), ({"policy": "auto3r", "views": 32}, 32),
                      ({"layout": "robot", "views": 12}, 12)):
        c = ScanConfig(**kw).validate().resolved()
        assert c.mode is ScanMode.FIXED and c.views == views and ScanConfig(**kw).pool_size == views, kw
    for kw in ({"layout": "robot", "travel": 0.5}, {"layout": "robot", "robot_budget": 60.0},
               {"layout": "robot", "path_frames": 4}, {"stop_at": 30.0}, {"stop_gain": 0.2}, {"policy": "coverage"},
               {"select_iterations": 1500}, {"uq_weights": "w.pt"}):
        assert ScanConfig(**kw).validate().resolved().mode is ScanMode.ACTIVE, kw
    assert ScanConfig(mode="active").resolved().mode is ScanMode.ACTIVE
    assert ScanConfig(mode="fixed", policy="coverage").resolved().mode is ScanMode.FIXED
    with pytest.raises(ConfigError, match="select_iterations"):
        ScanConfig(mode="fixed", select_iterations=1500).validate()
