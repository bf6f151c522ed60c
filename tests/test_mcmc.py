"""The 3DGS-MCMC densification (core/training/mcmc.py): the relocation formula against its
definition, the budget, relocation of dead Gaussians, the noise, determinism, checkpoints, NaN
recovery, coarse-to-fine stages and the scan's settings, on test_train.py's synthetic views."""
from __future__ import annotations

import math

import pytest
import torch

from auto3r.core.mathutil import logit
from auto3r.core.scan import ConfigError, ScanConfig
from auto3r.core.scan.loop import train_config
from auto3r.core.training import gaussians as G
from auto3r.core.training.mcmc import N_MAX, MCMCStrategy, relocation
from auto3r.core.training.trainer import Trainer, TrainConfig
from test_train import BOX_MAX, BOX_MIN, EXTENT, _assert_identical, _params, data, single_thread  # noqa: F401

CAP = 360


def _config(seed: int = 0, cap: int | None = CAP, **kw) -> TrainConfig:
    """40 iterations (unscaled) refining at 10, 15, ..., 30: 300 Gaussians grow past CAP by 5 % steps."""
    c = dict(iterations=40, reference_iterations=40, min_densify_every=1, init_points=300, seed=seed,
             sh_every=10, densify="mcmc",
             mcmc=MCMCStrategy(cap_max=cap, refine_from=5, refine_until=35, refine_every=5))
    c.update(kw)
    return TrainConfig(**c)


def _trainer(views, **kw) -> Trainer:
    return Trainer(_config(**kw), BOX_MIN, BOX_MAX, EXTENT, views)


def _direct(o: float, n: int) -> tuple[float, float]:
    """The paper's new opacity and scale factor, written as defined (Python floats)."""
    o_new = 1 - (1 - o) ** (1 / n)
    denom = sum(math.comb(i - 1, k) * (-1) ** k * o_new ** (k + 1) / math.sqrt(k + 1)
                for i in range(1, n + 1) for k in range(i))
    return o_new, o / denom


def test_relocation_formula_matches_its_definition():
    g = torch.Generator().manual_seed(0)
    o = 0.01 + 0.98 * torch.rand(200, generator=g, dtype=torch.float64)
    n = torch.randint(1, 31, (200,), generator=g)
    s = torch.rand(200, 3, generator=g, dtype=torch.float64) + 0.01
    o_new, s_new = relocation(o, s, n)
    # N copies at one point composite to the original opacity
    assert torch.allclose(1 - (1 - o_new) ** n, o, rtol=0, atol=1e-12)
    for i in range(0, 200, 7):
        want_o, factor = _direct(float(o[i]), int(n[i]))
        assert float(o_new[i]) == pytest.approx(want_o, rel=1e-9)
        assert s_new[i].tolist() == pytest.approx((s[i] * factor).tolist(), rel=1e-9)
    # one copy is the Gaussian itself; float32 in, float32 out; N above the table is clamped
    o1, s1 = relocation(torch.tensor([0.3]), torch.tensor([[0.1, 0.2, 0.3]]), torch.tensor([1]))
    assert o1.dtype == torch.float32 and torch.allclose(o1, torch.tensor([0.3]))
    assert torch.allclose(s1, torch.tensor([[0.1, 0.2, 0.3]]))
    big = relocation(torch.tensor([0.9]), torch.ones(1, 3), torch.tensor([N_MAX + 20]))
    assert torch.equal(big[0], relocation(torch.tensor([0.9]), torch.ones(1, 3), torch.tensor([N_MAX]))[0])


def test_budget_is_never_exceeded_and_is_reached(data):
    t = _trainer(data[0][:6])
    sizes, added = [], 0
    for _ in range(40):
        info = t.train_step()
        sizes.append(info["n"])
        added += info.get("added", 0)
    assert max(sizes) == CAP and len(t.gaussians) == CAP and added == CAP - 300
    assert sizes[:10] == [300] * 10                       # nothing before refine_from + refine_every
    assert sizes == sorted(sizes)                         # the MCMC strategy never removes a Gaussian


def test_default_budget_is_sized_to_the_pixels(data):
    s = MCMCStrategy()
    state = s.initialize_state(5000)
    assert s.budget(state, 512 * 512) == 32768 and s.budget(state, 256 * 256) == 8192
    assert s.budget(state, 128 * 128) == 5000             # never below the Gaussians it starts from
    assert MCMCStrategy(cap_max=7000).budget(state, 512 * 512) == 7000
    # coarse to fine: a 256 px stage of 512 px captures holds a quarter of the budget, never below the start
    assert s.budget(state, 512 * 512, 256 * 256) == 8192 and s.budget(state, 512 * 512, 128 * 128) == 5000
    assert MCMCStrategy(cap_max=40000).budget(state, 512 * 512, 256 * 256) == 10000
    assert s.budget(state, 512 * 512, 512 * 512) == 32768
    t = _trainer(data[0][:2], cap=None)                    # 32 px views: 128 pixels, so the 300 stay
    t.train(40)
    assert len(t.gaussians) == 300


def test_dead_gaussians_are_relocated_onto_live_ones(data):
    t = _trainer(data[0][:4])
    t.train(7)
    gs, opt = t.gaussians, t.optimizer
    dead = torch.arange(0, 300, 6)
    with torch.no_grad():
        gs.params["logit_opacity"][dead] = logit(0.001)
    before = _params(t)
    o_before = gs.opacities.detach().clone()
    assert t.strategy._relocate(gs, opt, torch.Generator().manual_seed(3)) == len(dead)
    after = _params(t)
    o_after = gs.opacities.detach()
    assert len(gs) == 300 and bool((o_after > 0.005).all())
    alive = torch.ones(300, dtype=torch.bool)
    alive[dead] = False
    changed = torch.nonzero((after["logit_opacity"] != before["logit_opacity"]) & alive).squeeze(1)
    assert len(changed) > 0                               # the sampled sources share their opacity
    for d in dead.tolist():                               # each dead row is a copy of a live source
        src = [int(j) for j in changed if torch.equal(after["means"][j], after["means"][d])]
        assert len(src) == 1, d
        for k in G.PARAM_NAMES:
            assert torch.equal(after[k][d], after[k][src[0]]), k
    for j in changed.tolist():                            # the copies composite to the source's opacity
        copies = sum(torch.equal(after["means"][j], after["means"][d]) for d in dead.tolist()) + 1
        assert float(1 - (1 - o_after[j]) ** copies) == pytest.approx(float(o_before[j]), rel=1e-4)
    # Adam starts afresh for the moved rows and their sources, and only for them
    for group in opt.param_groups:
        st = opt.state[group["params"][0]]
        moved = torch.cat([dead, changed])
        for key in ("exp_avg", "exp_avg_sq"):
            assert not st[key][moved].any()
            keep = torch.ones(300, dtype=torch.bool)
            keep[moved] = False
            if group["name"] != "sh_rest":                # (no SH rest before iteration 10)
                assert st[key][keep].reshape(int(keep.sum()), -1).abs().sum(1).gt(0).float().mean() > 0.5
    t.train(3)                                            # training goes on with the moved rows
    assert all(torch.isfinite(p).all() for p in t.gaussians.params.values())


def test_noise_follows_the_covariance_and_spares_opaque_gaussians():
    n = 4000
    params = {"means": torch.zeros(n, 3), "quats": torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
              "log_scales": torch.log(torch.tensor([[0.2, 0.02, 0.02]])).repeat(n, 1),
              "logit_opacity": torch.full((n,), logit(0.001)), "sh_dc": torch.zeros(n, 1, 3),
              "sh_rest": torch.zeros(n, 15, 3)}
    params["logit_opacity"][n // 2:] = logit(0.9)
    gs = G.Gaussians({k: v.requires_grad_(True) for k, v in params.items()})
    s = MCMCStrategy()
    s._inject_noise(gs, lr=1e-4, generator=torch.Generator().manual_seed(0))
    m = gs.means.detach()
    assert torch.equal(m[n // 2:], torch.zeros(n // 2, 3))   # opaque: sigmoid(-100 (0.9 - 0.005)) ~ 0
    std = m[: n // 2].std(0)
    gate = 1 / (1 + math.exp(100 * (0.001 - 0.005)))
    assert float(std[0]) == pytest.approx(0.2 ** 2 * 1e-4 * 5e5 * gate, rel=0.1)   # Sigma @ randn
    assert float(std[0] / std[1]) == pytest.approx(100, rel=0.15)


def test_same_seed_is_identical_and_checkpoint_round_trips(data, tmp_path):
    views = data[0][:6]
    a = _trainer(views)
    a.train(15)
    ckpt = a.save_checkpoint(tmp_path / "run.ckpt")
    a.train(25)
    b = _trainer(views)
    b.train(40)
    _assert_identical(_params(a), _params(b))
    c = _trainer(views)
    c.load_checkpoint(ckpt)
    assert c.step == 15 and int(c.sstate["n_init"]) == 300
    c.train(25)
    _assert_identical(_params(c), _params(a))
    d = _trainer(views, seed=1)
    d.train(40)
    assert not torch.equal(d.gaussians.means, a.gaussians.means)


def test_nan_recovery_with_mcmc(data):
    t = _trainer(data[0][:4], iterations=1000, snapshot_every=5, max_recoveries=2)
    t.train(7)
    with torch.no_grad():
        t.gaussians.params["means"][:3] = float("nan")
    with pytest.warns(RuntimeWarning, match="NaN/inf"):
        info = t.train_step()
    assert info["recovered"] and t.step == 5
    for _ in range(6):
        assert math.isfinite(t.train_step()["loss"])
    assert all(torch.isfinite(p).all() for p in t.gaussians.params.values())


def test_refinement_goes_on_through_the_stages(data):
    """Coarse-to-fine: the budget follows the stage's pixels; relocation and adding go on after
    the switch to the capture size."""
    t = _trainer(data[0][:4], cap=400, stages=((0.0, 16), (0.5, 0)))
    infos = []
    t.train(40, infos.append)
    # the 16 px stage of 32 px captures holds a quarter of the 400: below the 300 it starts from
    assert all(i["n"] == 300 for i in infos if i["step"] <= 20)
    late = [i for i in infos if i["step"] > 20 and "added" in i]
    assert late and sum(i["added"] for i in late) > 0 and len(t.gaussians) <= 400
    assert all("relocated" in i for i in late)


def test_scan_settings_reach_the_trainer_and_are_checked():
    assert ScanConfig().densify.value == "auto"                # the quality preset's:
    assert train_config(ScanConfig().resolved()).densify == "default"         # default for standard,
    art = train_config(ScanConfig(quality="artist").resolved())               # mcmc and the filters for artist
    assert art.densify == "mcmc" and art.antialias
    assert not train_config(ScanConfig(quality="artist", antialias="off").validate().resolved()).antialias
    assert train_config(ScanConfig(quality="artist", densify="default").resolved()).densify == "default"
    tc = train_config(ScanConfig(quality="artist", densify="mcmc").validate().resolved())
    s = tc.scaled_strategy()
    assert isinstance(s, MCMCStrategy) and s.cap_max is None
    # 6000 of 30k iterations; coarse to fine, refinement runs through half of the last (512 px) stage
    assert (s.refine_from, s.refine_until, s.refine_every) == (100, 5625, 20)
    assert s.budget(s.initialize_state(tc.init_points), 512 * 512) == 32768
    # hero: the artist recipe at 1024 px, one stage further (8000 iterations, refinement to 7600)
    hero = ScanConfig(quality="hero").validate().resolved()
    assert (hero.resolution, hero.iterations, hero.samples) == (1024, 8000, 16)
    assert hero.denoise.value == "on" and hero.stages == "128@0,256@0.4,512@0.7,1024@0.9"
    tc = train_config(hero)
    s = tc.scaled_strategy()
    assert tc.densify == "mcmc" and tc.antialias and (s.refine_from, s.refine_until, s.refine_every) == (133, 7600, 27)
    assert [s.budget(s.initialize_state(tc.init_points), 1024 ** 2, px ** 2) for px in (512, 1024)] == [32768, 131072]
    tc = train_config(ScanConfig(densify="MCMC", cap_max=9000).validate().resolved())
    assert tc.scaled_strategy().cap_max == 9000
    for kw, match in [(dict(densify="mcmc", cap_max=100), "cap_max must be at least init_points"),
                      (dict(densify="mcmc", cap_max=-5), "cap_max must be 0"),
                      (dict(densify="mcmc", cap_max=10**9), "cap_max must be at most"),
                      (dict(cap_max=20000), "cap_max is the budget of densify mcmc"),
                      (dict(densify="mcmc", cap_max=1.5), "cap_max must be a whole number")]:
        with pytest.raises(ConfigError, match=match):
            ScanConfig(**kw).validate()
    with pytest.raises(ConfigError, match="densify must be one of auto, default, mcmc"):
        ScanConfig(densify="fast")
    with pytest.raises(ValueError, match="densify must be 'default' or 'mcmc'"):
        TrainConfig(densify="fast").scaled_strategy()
    with pytest.raises(ValueError, match="below init_points"):
        Trainer(TrainConfig(densify="mcmc", mcmc=MCMCStrategy(cap_max=10), init_points=50),
                BOX_MIN, BOX_MAX, EXTENT)
