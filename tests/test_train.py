"""Training, densification, checkpoints, NaN recovery and the reconstruction pipeline (core only,
no bpy) on a small synthetic but real data set: views of a known Gaussian scene rendered by the
project's own renderer."""
from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest
import torch

from auto3r.core import fileio
from auto3r.core.training import gaussians as G
from auto3r.core.assets.formats import read_ply
from auto3r.core.cameras import Camera, look_at
from auto3r.core.training.adam import Adam
from auto3r.core.training.densify import DefaultStrategy
from auto3r.core.training.losses import photometric_loss
from auto3r.core.scan import ConfigError, Pool, ScanConfig, ScanMode, ScanSetup, run_scan, write_outputs
from auto3r.core.scan.evaluation import evaluate
from auto3r.core.mathutil import logit
from auto3r.core.render import render
from auto3r.core.training.trainer import Trainer, TrainConfig, TrainingDiverged
from auto3r.core.viewpoints import fibonacci_directions
from auto3r.core.assets.captures import View

RES = 32
DIST = 3.0
FOV_DEG = 50.0
BOX_MIN, BOX_MAX = [-1.1] * 3, [1.1] * 3
EXTENT = 1.1 * DIST
N_TRAIN, N_EVAL = 8, 4
ITERS = 200  # pipeline / convergence run


@pytest.fixture(scope="module", autouse=True)
def single_thread(one_kernel_thread):
    yield


# --- synthetic data set -------------------------------------------------------------------------

def _ground_truth_scene(n: int = 300, seed: int = 123):
    """n opaque coloured Gaussians on a sphere of radius 0.8 about the origin."""
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=g)
    d = d / d.norm(dim=1, keepdim=True)
    return dict(means=0.8 * d, quats=torch.randn(n, 4, generator=g), scales=torch.full((n, 3), 0.12),
                opacities=torch.full((n,), 0.9), colors=0.1 + 0.8 * torch.rand(n, 3, generator=g))


def _capture(scene, directions, prefix):
    views = []
    for i, d in enumerate(directions):
        cam = Camera.from_fov(look_at(DIST * d, np.zeros(3)), RES, RES, FOV_DEG)
        with torch.no_grad():
            r = render(scene["means"], scene["quats"], scene["scales"], scene["opacities"], cam,
                       colors=scene["colors"], background=(0.0, 0.0, 0.0))
        a = r.alpha.numpy()
        safe = np.maximum(a, 1e-6)
        rgb = np.clip(r.color.numpy() / safe[..., None], 0, 1)  # straight colour
        depth = np.where(a > 0.5, r.depth.numpy() / safe, 0.0)   # planar z, 0 = background
        views.append(View(cam, rgb, a, depth, f"{prefix}_{i:03d}"))
    return views


@pytest.fixture(scope="module")
def data():
    scene = _ground_truth_scene()
    train = _capture(scene, fibonacci_directions(N_TRAIN), "train")
    evals = _capture(scene, fibonacci_directions(N_EVAL, offset=0.25, rotation=1.0), "eval")
    for v in train + evals:  # the object is seen, and not everywhere
        assert 0.2 < v.alpha.mean() < 0.8
    # held-out cameras are not training cameras
    tc = np.array([v.camera.center for v in train])
    for v in evals:
        assert np.linalg.norm(tc - v.camera.center, axis=1).min() > 0.1
    return train, evals


def _small_config(seed: int = 0, **kw) -> TrainConfig:
    """40 iterations whose schedule (unscaled: reference = budget) densifies at steps 10, 20, 30,
    resets opacities at 25, prunes big Gaussians from 15 on and reaches SH degree 3 at 30; the
    anti-aliasing filters on."""
    strategy = DefaultStrategy(densify_from=5, densify_until=35, densify_every=10, reset_every=25,
                               prune_big_after=15, grow_scale=0.05)
    c = dict(iterations=40, reference_iterations=40, min_densify_every=1, init_points=300, seed=seed,
             sh_every=10, strategy=strategy, antialias=True)
    c.update(kw)
    return TrainConfig(**c)


def _trainer(views, **kw) -> Trainer:
    return Trainer(_small_config(**kw), BOX_MIN, BOX_MAX, EXTENT, views)


def _params(t: Trainer) -> dict:
    return {k: v.detach().clone() for k, v in t.gaussians.params.items()}


def _assert_identical(a: dict, b: dict):
    for k in G.PARAM_NAMES:
        assert a[k].shape == b[k].shape, k
        assert torch.equal(a[k], b[k]), f"{k} differs"


@pytest.fixture(scope="module")
def reference_run(data, tmp_path_factory):
    """Seed 0, 40 steps on 6 views; parameters at step 12, a checkpoint at step 15, the end state."""
    train, _ = data
    folder = tmp_path_factory.mktemp("ckpt")
    t = _trainer(train[:6])
    infos = []
    t.train(12, infos.append)
    at12 = _params(t)
    t.train(3, infos.append)
    ckpt = t.save_checkpoint(folder / "run.ckpt")
    t.train(25, infos.append)
    return dict(trainer=t, infos=infos, at12=at12, final=_params(t), ckpt=ckpt, folder=folder)


# --- training quality ---------------------------------------------------------------------------

def _mean_train_loss(trainer: Trainer) -> float:
    with torch.no_grad():
        return float(np.mean([photometric_loss(trainer.render(v.camera).color, gt).item()
                              for v, gt in zip(trainer.views, trainer._targets)]))


def _pipeline_config() -> TrainConfig:
    # the INRIA schedule scaled to 200 iterations (densify every 20 from 20 to 100, opacity
    # resets every 20, SH degree +1 every 7); a Gaussian cap keeps the CPU time small; the
    # anti-aliasing filters on, so the written asset carries the baked 3D filter
    return TrainConfig(iterations=ITERS, init_points=300, seed=0, antialias=True,
                       strategy=DefaultStrategy(max_gaussians=1000))


@pytest.fixture(scope="module")
def reconstruction(data):
    train, evals = data
    untrained = Trainer(_pipeline_config(), BOX_MIN, BOX_MAX, EXTENT, train)
    before, _ = evaluate(untrained, evals)
    progress = []
    setup = ScanSetup([v.camera for v in train], [v.camera for v in evals], np.zeros(3), 0.92,
                      np.array(BOX_MIN), np.array(BOX_MAX), DIST)
    config = ScanConfig(mode=ScanMode.FIXED, views=N_TRAIN, eval_views=N_EVAL, iterations=ITERS,
                        init_points=300, seed=0, max_gaussians=1000, eval_every=100, antialias="on")
    result = run_scan(config, setup, lambda pool, i: (train if pool is Pool.CANDIDATE else evals)[i],
                      progress=lambda info: progress.append(info) if info["stage"] == "train" else None)
    # the scan's trainer is the pipeline configuration's: same schedule, same cap
    assert result.trainer.config.to_dict() == _pipeline_config().to_dict()
    return dict(result=result, before=before, loss_before=_mean_train_loss(untrained), progress=progress)


def test_training_reduces_loss_and_raises_heldout_psnr(reconstruction):
    res = reconstruction["result"]
    tr = res.trainer
    assert tr.step == ITERS and res.metrics["iterations"] == ITERS and res.metrics["completed"]
    loss_after = _mean_train_loss(tr)
    assert loss_after < 0.5 * reconstruction["loss_before"], (reconstruction["loss_before"], loss_after)
    before, after = reconstruction["before"]["psnr_mean"], res.metrics["psnr_mean"]
    assert after > before + 5.0 and after > 18.0, (before, after)
    assert res.metrics["ssim_mean"] > reconstruction["before"]["ssim_mean"]
    assert res.metrics["n_eval_views"] == N_EVAL
    # progress reports carry a falling loss; the curve records held-out PSNR during training
    losses = [p["loss"] for p in reconstruction["progress"]]
    assert len(losses) == 20 and np.mean(losses[-3:]) < 0.5 * np.mean(losses[:3])
    assert [c["iteration"] for c in res.curve] == [100, 200]
    assert res.curve[-1]["psnr_mean"] > before + 5.0
    assert tr.sh_degree == 3
    assert len(tr.gaussians) != 300  # densification ran
    assert len(tr.gaussians) <= 1000 and tr.gaussians.finite_mask().all()


# --- determinism (with densification) -----------------------------------------------------------

def test_same_seed_is_bit_identical_including_densification(data, reference_run):
    infos = reference_run["infos"]
    grow = [i for i in infos if "cloned" in i]
    assert [i["step"] for i in grow] == [11, 21, 31]  # densified after steps 10, 20, 30
    assert sum(i["cloned"] for i in grow) > 0
    assert sum(i["split"] for i in grow) > 0
    # pruning beyond the split parents (transparent / too big Gaussians) happened too
    assert any(i["pruned"] > i["split"] for i in grow)
    assert [i["step"] for i in infos if i.get("reset")] == [26]
    assert reference_run["trainer"].sh_degree == 3

    t = _trainer(data[0][:6])
    infos2 = []
    t.train(40, infos2.append)
    assert [(i["view"], i["n"], i["loss"]) for i in infos2] == [(i["view"], i["n"], i["loss"]) for i in infos]
    _assert_identical(_params(t), reference_run["final"])


def test_different_seed_gives_different_result(data, reference_run):
    t = _trainer(data[0][:6], seed=1)
    t.train(12)
    other, ref = _params(t), reference_run["at12"]
    assert any(other[k].shape != ref[k].shape or not torch.equal(other[k], ref[k]) for k in G.PARAM_NAMES)
    assert other["means"].shape != ref["means"].shape or not torch.allclose(other["means"], ref["means"])


def test_thread_count_does_not_change_results(data, reference_run):
    import numba
    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("one CPU thread only")
    numba.set_num_threads(2)
    torch.set_num_threads(2)
    try:
        t = _trainer(data[0][:6])
        t.train(12)  # includes the first densification (after step 10)
    finally:
        numba.set_num_threads(1)
        torch.set_num_threads(1)
    _assert_identical(_params(t), reference_run["at12"])


# --- views added while training -----------------------------------------------------------------

def test_add_view_while_training(data):
    train, _ = data
    t = Trainer(_small_config(iterations=1000), BOX_MIN, BOX_MAX, EXTENT)
    with pytest.raises(RuntimeError, match="no training views"):
        t.train_step()
    for v in train[:3]:
        t.add_view(v)
    seen = [t.train_step()["view"] for _ in range(5)]
    assert set(seen) <= {0, 1, 2}
    t.add_view(train[3])
    assert len(t.views) == 4 and len(t._targets) == 4
    np.testing.assert_array_equal(t._targets[3].numpy(), train[3].composite(t.config.background))
    seen = [t.train_step()["view"] for _ in range(4)]
    assert sorted(seen) == [0, 1, 2, 3]  # reshuffled including the new view: used at once
    t.add_view(train[4])
    seen = [t.train_step()["view"] for _ in range(5)]
    assert 4 in seen and len(t.views) == 5
    assert t.step == 14


# --- checkpoints --------------------------------------------------------------------------------

def test_checkpoint_round_trip_continues_identically(data, reference_run):
    ckpt, folder = reference_run["ckpt"], reference_run["folder"]
    # the save is atomic: just the checkpoint in the folder, no temporary files
    assert sorted(os.listdir(folder)) == ["run.ckpt"]
    fresh = _trainer(data[0][:6])
    fresh.load_checkpoint(ckpt)
    assert fresh.step == 15
    fresh.train(25)
    assert fresh.step == 40
    _assert_identical(_params(fresh), reference_run["final"])


def test_bad_checkpoint_files_give_value_error(data, reference_run, tmp_path):
    good = reference_run["ckpt"].read_bytes()
    files = {
        "corrupt.ckpt": np.random.default_rng(0).bytes(4096),
        "persid.ckpt": b"\x80\x02P0\n.",     # pickle's error for it spans two lines
        "truncated.ckpt": good[: len(good) // 2],
        "empty.ckpt": b"",
        "text.ckpt": b"this is not a checkpoint\n",
    }
    for name, blob in files.items():
        (tmp_path / name).write_bytes(blob)
    torch.save({"model": torch.zeros(3)}, tmp_path / "foreign.ckpt")          # another program's file
    torch.save([1, 2, 3], tmp_path / "list.ckpt")
    torch.save({"version": 1, "step": 3}, tmp_path / "incomplete.ckpt")        # right tag, wrong content
    t = _trainer(data[0][:2])
    t.train(2)
    before, step = _params(t), t.step
    for name in sorted(os.listdir(tmp_path)):
        with pytest.raises(ValueError, match="checkpoint") as exc:
            t.load_checkpoint(tmp_path / name)
        msg = str(exc.value)
        assert name in msg and "\n" not in msg, msg
        # a failed load leaves the trainer as it was
        assert t.step == step
        _assert_identical(_params(t), before)
    with pytest.raises(ValueError, match="checkpoint"):
        t.load_checkpoint(tmp_path / "missing.ckpt")
    t.train_step()  # still usable


def test_checkpoint_save_is_atomic(data, tmp_path, monkeypatch):
    t = _trainer(data[0][:2])
    t.train(2)
    path = t.save_checkpoint(tmp_path / "a.ckpt")
    t.train(1)
    t.save_checkpoint(path)  # overwrite in place
    assert sorted(os.listdir(tmp_path)) == ["a.ckpt"]
    t.train(1)

    def broken_replace(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(fileio.os, "replace", broken_replace)
    with pytest.raises(fileio.NoSpace, match="no space left on the disk of .*writing a.ckpt needs"):
        t.save_checkpoint(path)
    monkeypatch.undo()
    # the old checkpoint is intact and no temporary file was left behind
    assert sorted(os.listdir(tmp_path)) == ["a.ckpt"]
    fresh = _trainer(data[0][:2])
    fresh.load_checkpoint(path)
    assert fresh.step == 3


# --- NaN / inf recovery -------------------------------------------------------------------------

def test_nan_recovery_and_divergence(data):
    t = _trainer(data[0][:4], iterations=1000, snapshot_every=5, max_recoveries=2)
    t.train(7)
    lr0 = [g["lr"] for g in t.optimizer.param_groups]
    with torch.no_grad():
        t.gaussians.params["means"][:3] = float("nan")
    with pytest.warns(RuntimeWarning, match="NaN/inf"):
        info = t.train_step()
    assert info["recovered"] and t.step == 5 and t.recoveries == 1
    assert all(torch.isfinite(p).all() for p in t.gaussians.params.values())
    # the first time at the same rates (a one-off NaN halving them for good cost a scan 2.9 dB)
    names = [g["name"] for g in t.optimizer.param_groups]
    assert t.config.lr_boost == 1.0    # the means' rate follows its schedule; the others as before
    assert [g["lr"] for g in t.optimizer.param_groups if g["name"] != "means"] == \
        [lr for lr, n in zip(lr0, names) if n != "means"]
    # training goes on from the snapshot, with finite parameters and loss
    for _ in range(6):
        info = t.train_step()
        assert math.isfinite(info["loss"]) and "recovered" not in info
    assert t.step == 11
    assert all(torch.isfinite(p).all() for p in t.gaussians.params.values())

    # inf in another parameter: recovered once more (the limit is 2)
    with torch.no_grad():
        t.gaussians.params["log_scales"][0] = float("inf")
    with pytest.warns(RuntimeWarning, match="halved the learning rates"):
        assert t.train_step()["recovered"]
    assert t.recoveries == 2 and t.step == 10
    # the second time the rates are halved
    assert t.config.lr_boost == 0.5
    assert t.optimizer.param_groups[names.index("sh_dc")]["lr"] == pytest.approx(0.5 * lr0[names.index("sh_dc")])
    # the third time is too many
    with torch.no_grad():
        t.gaussians.params["means"][:3] = float("nan")
    with pytest.raises(TrainingDiverged, match="NaN/inf 3 times"):
        t.train_step()


# --- tensor surgery keeps Adam in step ----------------------------------------------------------

def _optimizer_with_row_ids(gs: G.Gaussians):
    opt = Adam([{"params": [gs.params[n]], "lr": 1e-3, "name": n} for n in G.PARAM_NAMES])
    for p in gs.params.values():
        p.grad = torch.ones_like(p)
    opt.step()
    opt.zero_grad(set_to_none=True)
    # every row of every moment carries its row number (and the moment / parameter it belongs to)
    for j, n in enumerate(G.PARAM_NAMES):
        st = opt.state[gs.params[n]]
        rows = torch.arange(len(gs), dtype=torch.float32).reshape(-1, *[1] * (gs.params[n].dim() - 1))
        st["exp_avg"] = (rows + 1000 * j).expand_as(gs.params[n]).clone()
        st["exp_avg_sq"] = (rows + 1000 * j + 0.5).expand_as(gs.params[n]).clone()
    return opt


def _check_bound(gs, opt):
    assert len(opt.state) == len(G.PARAM_NAMES)  # no stale entries for replaced tensors
    for group in opt.param_groups:
        p = group["params"][0]
        assert p is gs.params[group["name"]] and p.requires_grad and p.is_leaf
        for key in ("exp_avg", "exp_avg_sq"):
            assert opt.state[p][key].shape == p.shape


def test_opacity_resets_stop_at_reset_until(data):
    """Densification may run past reset_until (the artist preset densifies to 85 %), resets do not."""
    strategy = DefaultStrategy(densify_from=5, densify_until=35, densify_every=10, reset_every=10,
                               reset_until=25, prune_big_after=15, grow_scale=0.05)
    infos = []
    _trainer(data[0][:2], strategy=strategy).train(40, infos.append)
    assert [i["step"] for i in infos if i.get("reset")] == [11, 21]
    assert [i["step"] for i in infos if "cloned" in i] == [11, 21, 31]


def test_our_adam_is_torch_adam_bit_for_bit():
    """Per-group learning rates changed between steps, a parameter replaced (as pruning does),
    a parameter without a gradient: the same parameters and moments as torch.optim.Adam."""
    gen = torch.Generator().manual_seed(0)
    init = [torch.randn(50, 3, generator=gen), torch.randn(50, 16, 3, generator=gen), torch.randn(50, generator=gen)]
    runs = []
    for make in (lambda g: torch.optim.Adam(g, lr=0.0, eps=1e-15), lambda g: Adam(g, lr=0.0, eps=1e-15)):
        ps = [t.clone().requires_grad_(True) for t in init]
        opt = make([{"params": [p], "lr": lr, "name": str(i)} for i, (p, lr) in enumerate(zip(ps, (1e-2, 3e-3, 5e-2)))])
        g = torch.Generator().manual_seed(1)
        for step in range(60):
            opt.zero_grad(set_to_none=True)
            for i, p in enumerate(opt.param_groups):
                q = p["params"][0]
                if not (i == 2 and step % 7 == 3):       # sometimes no gradient
                    q.grad = torch.randn(q.shape, generator=g) * (10.0 ** -i)
            opt.param_groups[0]["lr"] = 1e-2 * 0.97 ** step
            opt.step()
            if step == 30:                               # prune rows: new tensors carry the moments
                keep = torch.arange(50) % 3 != 0
                for group in opt.param_groups:
                    old = group["params"][0]
                    new = old.detach()[keep].clone().requires_grad_(True)
                    st = opt.state.pop(old)
                    st["exp_avg"], st["exp_avg_sq"] = st["exp_avg"][keep].clone(), st["exp_avg_sq"][keep].clone()
                    opt.state[new] = st
                    group["params"][0] = new
        runs.append([(gr["params"][0].detach(), opt.state[gr["params"][0]]) for gr in opt.param_groups])
    for (pa, sa), (pb, sb) in zip(*runs):
        assert torch.equal(pa, pb) and torch.equal(sa["exp_avg"], sb["exp_avg"])
        assert torch.equal(sa["exp_avg_sq"], sb["exp_avg_sq"]) and torch.equal(sa["step"], sb["step"])
        assert sa["step"].dtype == sb["step"].dtype and sa["step"].device == sb["step"].device


def test_screen_size_pruning_removes_only_gaussians_over_15_percent_of_the_image():
    """After prune_big_after a Gaussian whose screen radius passed 15 % of the long side (120 px at
    800, gsplat's prune_scale2d) is pruned; the radii every Gaussian has at 64-128 px are kept
    (INRIA's 20 px at 800 pruned all but the new ones there), also before prune_big_after."""
    gen = torch.Generator().manual_seed(0)
    s = DefaultStrategy(prune_big_after=10, grad_threshold=1e9)   # no growth: pruning alone
    assert s.prune_screen_px / 800 == pytest.approx(0.15)
    for step, pruned in ((11, [False, False, False, True]), (9, [False] * 4)):
        gs = G.Gaussians.random_in_box(4, BOX_MIN, BOX_MAX, gen, opacity=0.5)
        opt = _optimizer_with_row_ids(gs)
        state = s.initialize_state(4)
        state["max_radius"] = torch.tensor([2 / 64, 6 / 128, 0.14, 0.16])   # relative to the long side
        before = gs.means.detach().clone()
        info = s._grow_and_prune(gs, opt, state, step, extent=100.0)   # no Gaussian big in the world
        assert info["pruned"] == sum(pruned)
        assert torch.equal(gs.means.detach(), before[~torch.tensor(pruned)])


def test_prune_append_reset_keep_adam_rows_aligned():
    gen = torch.Generator().manual_seed(0)
    gs = G.Gaussians.random_in_box(20, BOX_MIN, BOX_MAX, gen)
    opt = _optimizer_with_row_ids(gs)
    old = {n: v.detach().clone() for n, v in gs.params.items()}
    keep = torch.zeros(20, dtype=torch.bool)
    keep[[0, 3, 4, 9, 15, 19]] = True
    kept_rows = torch.nonzero(keep).squeeze(1).float()

    G.prune(gs, opt, keep)
    assert len(gs) == 6
    _check_bound(gs, opt)
    for j, n in enumerate(G.PARAM_NAMES):
        p = gs.params[n]
        assert torch.equal(p.detach(), old[n][keep])
        ea = opt.state[p]["exp_avg"].reshape(6, -1)
        es = opt.state[p]["exp_avg_sq"].reshape(6, -1)
        assert torch.equal(ea, (kept_rows + 1000 * j)[:, None].expand_as(ea))
        assert torch.equal(es, (kept_rows + 1000 * j + 0.5)[:, None].expand_as(es))

    extra = {n: torch.full((2, *gs.params[n].shape[1:]), 7.0) for n in G.PARAM_NAMES}
    G.append(gs, opt, extra)
    assert len(gs) == 8
    _check_bound(gs, opt)
    for j, n in enumerate(G.PARAM_NAMES):
        p = gs.params[n]
        assert torch.equal(p.detach()[:6], old[n][keep]) and torch.equal(p.detach()[6:], extra[n])
        ea = opt.state[p]["exp_avg"].reshape(8, -1)
        assert torch.equal(ea[:6], (kept_rows + 1000 * j)[:, None].expand(6, ea.shape[1]))
        assert torch.equal(ea[6:], torch.zeros_like(ea[6:]))  # new rows start with fresh moments
        assert torch.equal(opt.state[p]["exp_avg_sq"].reshape(8, -1)[6:], torch.zeros(2, ea.shape[1]))

    with torch.no_grad():
        gs.params["logit_opacity"][:4] = 5.0
        gs.params["logit_opacity"][4:] = -6.0
    before = {n: (gs.params[n].detach().clone(), opt.state[gs.params[n]]["exp_avg"].clone()) for n in G.PARAM_NAMES}
    G.reset_opacity(gs, opt, 0.01)
    _check_bound(gs, opt)
    cap = logit(0.01)
    lo = gs.params["logit_opacity"].detach()
    assert torch.allclose(lo[:4], torch.full((4,), cap)) and torch.equal(lo[4:], torch.full((4,), -6.0))
    assert torch.equal(opt.state[gs.params["logit_opacity"]]["exp_avg"], torch.zeros(8))
    assert torch.equal(opt.state[gs.params["logit_opacity"]]["exp_avg_sq"], torch.zeros(8))
    for n in G.PARAM_NAMES:
        if n != "logit_opacity":
            assert torch.equal(gs.params[n].detach(), before[n][0])
            assert torch.equal(opt.state[gs.params[n]]["exp_avg"], before[n][1])

    # the optimizer still steps the new tensors
    for p in gs.params.values():
        p.grad = torch.ones_like(p)
    ref = gs.params["means"].detach().clone()
    opt.step()
    assert not torch.equal(gs.params["means"].detach(), ref)


# --- schedules ----------------------------------------------------------------------------------

def test_strategy_scaled_and_sh_schedule():
    base = DefaultStrategy()
    s = base.scaled(0.1)
    assert (s.densify_from, s.densify_until, s.densify_every, s.reset_every, s.prune_big_after, s.reset_until) == \
        (50, 1500, 10, 300, 300, None)
    assert DefaultStrategy(reset_until=15000).scaled(0.1).reset_until == 1500
    assert s.grad_threshold == base.grad_threshold and s.max_gaussians == base.max_gaussians
    assert base.densify_from == 500  # not modified in place
    tiny = base.scaled(0.001, min_every=20)
    assert (tiny.densify_from, tiny.densify_every, tiny.reset_every, tiny.densify_until) == (20, 20, 20, 20)
    cfg = TrainConfig(iterations=300)
    assert cfg.scaled_strategy() == base.scaled(0.01, cfg.min_densify_every)
    assert cfg.scaled_strategy().densify_every == 20 and cfg.scaled_strategy().densify_until == 150

    t = Trainer(TrainConfig(iterations=300, init_points=10), BOX_MIN, BOX_MAX, EXTENT)
    degrees = []
    for step in (0, 9, 10, 19, 20, 29, 30, 150, 300):
        t.step = step
        degrees.append(t.sh_degree)
    assert degrees == [0, 0, 1, 1, 2, 2, 3, 3, 3]
    t2 = Trainer(TrainConfig(iterations=300, init_points=10, sh_degree=1), BOX_MIN, BOX_MAX, EXTENT)
    t2.step = 300
    assert t2.sh_degree == 1


# --- the pipeline -------------------------------------------------------------------------------

def test_reconstruct_and_write_outputs(data, reconstruction, tmp_path):
    train, evals = data
    res = reconstruction["result"]
    out = tmp_path / "scan"
    metrics = write_outputs(res, out, extra={"note": "synthetic"})
    for rel in ("asset.ply", "asset.splat", "asset.spz", "captures/train/cameras.json", "captures/eval/cameras.json",
                "captures/transforms.json", "metrics.json", "compare.png"):
        assert (out / rel).is_file() and (out / rel).stat().st_size > 0, rel
    assert not (out / "checkpoint.pt").exists()   # written by a scan with a ScanStore, not here
    assert len(list((out / "captures" / "train").glob("train_*.png"))) == N_TRAIN
    assert len(list((out / "captures" / "eval").glob("eval_*.png"))) == N_EVAL
    leftovers = [p for p in out.rglob("*") if p.name.startswith(".") or p.name.endswith(".tmp")]
    assert leftovers == []
    m = json.loads((out / "metrics.json").read_text())
    for key in ("psnr_mean", "psnr_worst5", "ssim_mean", "ssim_worst5", "seconds"):
        assert isinstance(m[key], float) and math.isfinite(m[key]), key
    assert m["psnr_worst5"] <= m["psnr_mean"] and m["ssim_worst5"] <= m["ssim_mean"]
    assert m["views"] == N_TRAIN and m["iterations"] == ITERS and m["seconds"] > 0
    n = len(res.trainer.gaussians)
    assert m["gaussians"] == n and metrics["gaussians"] == n and m["note"] == "synthetic"
    assert m["format_version"] == 1 and m["config"]["mode"] == "fixed" and m["captured"] == list(range(N_TRAIN))
    frames = json.loads((out / "captures" / "transforms.json").read_text())["frames"]
    assert [f["file_path"] for f in frames] == [f"train/{v.name}.png" for v in train]
    assert all((out / "captures" / f["depth_file_path"]).is_file() for f in frames)
    asset = read_ply(out / "asset.ply")
    assert asset.means.shape == (n, 3) and asset.sh_rest.shape == (n, 15, 3)
    np.testing.assert_array_equal(asset.means, res.trainer.gaussians.means.detach().numpy())
    # the 3D filter is baked in: the asset renders as the trainer does
    assert np.all(asset.scales > res.trainer.gaussians.scales.detach().numpy())
    t = lambda x: torch.from_numpy(np.ascontiguousarray(x, np.float32))
    sh = np.concatenate([asset.sh_dc[:, None], asset.sh_rest], 1)
    with torch.no_grad():
        got = render(t(asset.means), t(asset.quats), t(asset.scales), t(asset.opacity), evals[0].camera,
                     sh=t(sh), sh_degree=3).color
        want = res.trainer.render(evals[0].camera, sh_degree=3).color
    assert (got - want).abs().max() < 1e-4
    assert (out / "asset.splat").stat().st_size == 32 * n
    from PIL import Image
    with Image.open(out / "compare.png") as im:
        assert im.size == (3 * RES + 4, N_EVAL * RES + 2 * (N_EVAL - 1))


def test_reconstruct_refuses_overlapping_eval_views(data):
    train, evals = data
    setup = ScanSetup([v.camera for v in train[:3]], [evals[0].camera, train[1].camera], np.zeros(3), 0.92,
                      np.array(BOX_MIN), np.array(BOX_MAX), DIST)
    views = {Pool.CANDIDATE: train[:3], Pool.TEST: [evals[0], train[1]]}
    with pytest.raises(ValueError, match="overlap"):
        run_scan(ScanConfig(mode=ScanMode.FIXED, views=3, eval_views=2, iterations=10, init_points=50), setup,
                 lambda pool, i: views[pool][i])


def test_initialisation_uses_one_thread_for_cdist(monkeypatch):
    """The random initialisation's nearest-neighbour search runs torch.cdist with one intra-op
    thread: its MKL path gave other last bits in about 1 process in 3 with 2 threads (measured:
    docs/results.md), so a seeded scan was not reproducible across processes."""
    seen = []
    real = torch.cdist

    def cdist(*a, **kw):
        seen.append(torch.get_num_threads())
        return real(*a, **kw)

    monkeypatch.setattr(torch, "cdist", cdist)
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        x = torch.rand(3000, 3, generator=torch.Generator().manual_seed(0))
        d = G.knn_mean_distance(x, 3, chunk=1024)
        assert seen == [1, 1, 1] and torch.get_num_threads() == 2  # restored afterwards
    finally:
        torch.set_num_threads(before)
    ref = torch.topk(real(x, x), 4, largest=False).values[:, 1:].mean(1)
    torch.testing.assert_close(d, ref)


def test_coarse_to_fine_stages(data):
    """Stages train at the stage's size (area-averaged targets) and switch at their fraction of the
    budget; the last stage at the capture size; a checkpoint resumes at the right stage."""
    train, evals = data
    t = _trainer(train[:4], stages=((0.0, 16), (0.5, 0)))
    assert [t.config.side_at(s) for s in (0, 19, 20, 39)] == [16, 16, 0, 0]
    cam, gt = t._training_pair(0)
    assert (cam.width, cam.height) == (16, 16) and tuple(gt.shape) == (16, 16, 3)
    full = torch.from_numpy(train[0].composite(t.config.background))
    assert torch.allclose(gt, full.reshape(16, 2, 16, 2, 3).mean((1, 3)), atol=1e-6)   # area average
    assert cam.fx == pytest.approx(train[0].camera.fx / 2)
    sizes = []
    real = t.render

    def spy(camera, **kw):
        sizes.append(camera.width)
        return real(camera, **kw)
    t.render = spy
    t.train(40)
    assert sizes[:20] == [16] * 20 and sizes[20:] == [RES] * 20
    assert t._training_pair(0)[0] is train[0].camera
    # the stages leave the checkpoint format alone and a trainer resumed mid-way continues the same
    a = _trainer(train[:4], stages=((0.0, 16), (0.5, 0)))
    a.train(15)
    st = a.state()
    b = _trainer(train[:4], stages=((0.0, 16), (0.5, 0)))
    b.load_state(st)
    a.train(25)
    b.train(25)
    _assert_identical(_params(a), _params(b))
    with pytest.raises(ConfigError, match="PX@FRACTION"):
        ScanConfig(stages="64").validate()
    assert ScanConfig(quality="artist").resolved().stages == "128@0,256@0.55,512@0.875"
    # with the default densification it ends at half the budget (running it into the fine stages
    # cost the duck 8 dB); the preset's own MCMC refines into the last stage (test_mcmc.py)
    from auto3r.core.scan.loop import train_config
    assert train_config(ScanConfig(quality="artist", densify="default").resolved()).scaled_strategy().densify_until == 3000
    # screen gradients grow with the stage size ** stage_grad_power (16 px first, 32 px capture)
    full = train[0].camera
    assert [_trainer(train[:1], stages=((0.0, 16), (0.5, 0)), stage_grad_power=p)._grad_scale(full)
            for p in (1.0, 0.5, 0.0)] == pytest.approx([RES / 16, (RES / 16) ** 0.5, 1.0])
    assert _trainer(train[:1])._grad_scale(full) == 1.0
    assert ScanConfig(quality="artist", stages="none").validate().resolved().stages == "none"


def test_default_gaussian_budget_is_sized_to_the_resolution():
    """max_gaussians 0 (the default): half a Gaussian per pixel of a square capture, at least
    8,000 and at least init_points; the scan's default densification gets it; a set value stays."""
    from auto3r.core.scan.loop import train_config
    assert [ScanConfig(**kw).validate().resolved().max_gaussians for kw in
            ({}, {"quality": "preview"}, {"resolution": 256}, {"init_points": 9000, "quality": "preview"},
             {"max_gaussians": 12345})] == [8192, 8000, 32768, 9000, 12345]
    assert train_config(ScanConfig()).strategy.max_gaussians == 8192


# --- the SSIM loss on the CPU (core/render/blur_cpu.py, core/training/losses.py) ----------------

@pytest.mark.parametrize("kernels", [True, False], ids=["numba", "torch"])
def test_ssim_with_its_written_out_gradient_is_autograd_through_the_convolutions(monkeypatch, kernels):
    """The numba blur against torch's two depthwise convolutions (odd sizes, an image smaller
    than the window), and the SSIM map with its written-out gradient (the CPU's numba kernels, or
    the torch path a GPU runs) against autograd through the convolutions, for the rendered image
    and the target: float64 to 1e-10, float32 to 1e-5; gradcheck."""
    from auto3r.core.render.blur_cpu import separable_blur
    from auto3r.core.training import losses as L
    monkeypatch.setattr(L, "_cpu_kernels", kernels)
    gen = torch.Generator().manual_seed(0)
    for dtype, tol in ((torch.float64, 1e-10), (torch.float32, 1e-5)):
        g = L._window_1d(11, 1.5, dtype, "cpu")
        for shape in ((15, 37, 53), (3, 5, 9)):
            x = torch.rand(shape, dtype=dtype, generator=gen)
            torch.testing.assert_close(torch.from_numpy(separable_blur(x.numpy(), g.numpy())),
                                       L._blur_conv(x[None], g)[0], atol=tol, rtol=0)
        for h, w in ((24, 20), (7, 5)):
            img = torch.rand(h, w, 3, dtype=dtype, generator=gen).requires_grad_(True)
            gt = torch.rand(h, w, 3, dtype=dtype, generator=gen).requires_grad_(True)
            up = torch.rand(h, w, 3, dtype=dtype, generator=gen)
            got, ref = L.ssim_map(img, gt), L.ssim_map_reference(img, gt)
            torch.testing.assert_close(got, ref, atol=tol, rtol=0)
            for a, b in zip(torch.autograd.grad((got * up).sum(), (img, gt)),
                            torch.autograd.grad((ref * up).sum(), (img, gt))):
                torch.testing.assert_close(a, b, atol=tol, rtol=tol)
            (a,) = torch.autograd.grad((L.ssim_map(img, gt.detach()) * up).sum(), img)   # the target fixed
            want = torch.autograd.grad((L.ssim_map_reference(img, gt) * up).sum(), img)[0]
            torch.testing.assert_close(a, want, atol=tol, rtol=tol)
    img = torch.rand(9, 8, 3, dtype=torch.float64, generator=gen).requires_grad_(True)
    gt = torch.rand(9, 8, 3, dtype=torch.float64, generator=gen)
    assert torch.autograd.gradcheck(lambda t: L.ssim_map(t, gt), (img,))


def test_ssim_gradient_is_finite_where_the_covariance_term_is_zero():
    """Where 2 sigma_xy + C2 is exactly 0 (anti-correlated images; it happened in a scan at one
    pixel and the blur spread the NaN over 11x11 pixels and 406 Gaussians) SSIM's gradient is
    finite: both paths' per-pixel maps equal autograd through SSIM's formula in the statistics."""
    from auto3r.core.render.blur_cpu import _ssim_grad_maps
    from auto3r.core.training import losses as L
    c1, c2 = L.C1, L.C2
    # per pixel (mu_x, mu_y, e_xx, e_yy, e_xy): a2 = 0 exactly; a1 = 0 nearly; an ordinary pixel
    stats = torch.tensor([[0.0, 0.0, 0.01, 0.02, -c2 / 2], [0.01, -c1 / 0.02, 0.03, 0.01, 0.0],
                          [0.4, 0.5, 0.2, 0.3, 0.21]], dtype=torch.float64)
    grad = torch.tensor([0.7, -1.3, 0.4], dtype=torch.float64)
    st = stats.T.reshape(5, 1, 3).clone().requires_grad_(True)     # (5C, H, W) with C = 1, H = 1
    mx, my, a1, a2, b1, b2 = L._terms(st[None], 1)
    assert a2[0, 0, 0, 0] == 0
    (g,) = torch.autograd.grad(((a1 * a2) / (b1 * b2))[0, 0, 0] @ grad, st)
    want = torch.stack([g[0], g[2], g[4], g[1]])    # dmu_x, de_xx, de_xy, dmu_y
    torch.testing.assert_close(g[3], g[2], atol=1e-15, rtol=0)         # e_yy enters as e_xx does
    torch_maps = torch.cat(L._grad_maps(st.detach()[None], grad.view(1, 1, 1, 3), 1, True), 1)[0]
    numba_maps = np.empty((4, 1, 3))
    _ssim_grad_maps(st.detach().numpy(), grad.view(1, 1, 3).numpy(), c1, c2, numba_maps)
    for maps in (torch_maps, torch.from_numpy(numba_maps)):
        assert torch.isfinite(maps).all()
        torch.testing.assert_close(maps, want, atol=1e-12, rtol=1e-10)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_ssim_on_cuda_is_autograd_through_the_convolutions():
    """The torch path of the written-out SSIM gradient on the GPU (tools/gpu_check.sh runs it)."""
    from auto3r.core.training import losses as L
    gen = torch.Generator().manual_seed(1)
    for dtype, tol in ((torch.float64, 1e-10), (torch.float32, 1e-5)):
        img = torch.rand(64, 48, 3, dtype=dtype, generator=gen).cuda().requires_grad_(True)
        gt = torch.rand(64, 48, 3, dtype=dtype, generator=gen).cuda()
        got, ref = L.ssim_map(img, gt), L.ssim_map_reference(img, gt)
        torch.testing.assert_close(got, ref, atol=tol, rtol=0)
        torch.testing.assert_close(torch.autograd.grad(got.sum(), img)[0], torch.autograd.grad(ref.sum(), img)[0],
                                   atol=tol, rtol=tol)


# --- anti-aliasing: Mip-Splatting's 3D filter (core/training/filters.py) ------------------------

def test_filter3d_definitions():
    from auto3r.core.training import filters
    from auto3r.core.assets.asset import GaussianAsset
    near, far = (Camera.from_fov(look_at((0.0, -d, 0.0), (0.0, 0.0, 0.0)), 64, 48, 50.0) for d in (2.0, 5.0))
    pts = torch.tensor([[0.0, 0.0, 0.0],      # seen by both: the near camera's rate
                        [0.0, -3.0, 0.0],     # behind the near camera: the far one's
                        [2.0, -1.0, 0.0],     # outside the near image (beyond the 15% margin)
                        [0.0, -9.0, 0.0]])    # behind both: the lowest rate of those seen
    nu = filters.sampling_rate(pts, [near, far])
    want = [near.fx / 2.0, far.fx / 2.0, far.fx / 4.0, far.fx / 4.0]
    np.testing.assert_allclose(nu.numpy(), want, rtol=1e-12)
    assert not filters.sampling_rate(pts, []).any() and not filters.variance(torch.zeros(2)).any()
    var = filters.variance(nu)
    np.testing.assert_allclose(var.numpy(), filters.FILTER_3D_VAR / np.array(want) ** 2, rtol=1e-6)
    # Sigma + v I, its scales and the opacity factor sqrt(det Sigma / det(Sigma + v I))
    g = torch.Generator().manual_seed(3)
    q = torch.randn(4, 4, generator=g, dtype=torch.float64)
    s = torch.rand(4, 3, generator=g, dtype=torch.float64) * 0.05 + 1e-3
    o = torch.rand(4, generator=g, dtype=torch.float64)
    v = var.double()
    from auto3r.core.render import quat_to_rotmat
    R = quat_to_rotmat(q)
    cov = lambda sc: R @ torch.diag_embed(sc ** 2) @ R.transpose(1, 2)
    eff, op = filters.apply(s, o, v)
    torch.testing.assert_close(cov(eff), cov(s) + v[:, None, None] * torch.eye(3, dtype=torch.float64))
    torch.testing.assert_close(op, o * torch.sqrt(torch.linalg.det(cov(s)) / torch.linalg.det(cov(eff))))
    # baking writes the same numbers into an asset
    a = GaussianAsset(np.zeros((4, 3)), np.log(s.numpy()), q.numpy(), logit(o.numpy()), np.zeros((4, 3)))
    b = filters.bake(a, v.numpy())
    np.testing.assert_allclose(b.scales, eff.numpy(), rtol=1e-5)
    np.testing.assert_allclose(b.opacity, op.numpy(), rtol=1e-4, atol=1e-7)
    np.testing.assert_array_equal(b.quats, a.quats)


def test_antialias_off_is_the_old_renderer(data):
    """antialias=False: no 3D filter, INRIA's dilation, the raw parameters in the asset."""
    train, _ = data
    t = _trainer(train[:3], antialias=False)
    t.train(3)
    assert t.filter3d is None and "filter3d" in t.state()
    g = t.gaussians
    with torch.no_grad():
        want = render(g.means, g.quats, g.scales, g.opacities, train[0].camera, sh=g.sh, sh_degree=0,
                      antialias=False).color
        assert torch.equal(t.render(train[0].camera, sh_degree=0).color, want)
    a, b = t.to_asset(), g.to_asset()
    np.testing.assert_array_equal(a.scales_log, b.scales_log)
    np.testing.assert_array_equal(a.opacity_logit, b.opacity_logit)


def test_filter3d_follows_views_and_densification(data, reference_run, tmp_path):
    from auto3r.core.training import filters
    train, _ = data
    t = _trainer(train[:2])

    def assert_current():
        cams = [v.camera for v in t.views]
        assert torch.equal(t._filter_var(), filters.variance(filters.sampling_rate(t.gaussians.means, cams)))
        assert t.filter3d.var.shape == (len(t.gaussians),)

    assert_current()
    t.train(1)             # fixed while the means move
    assert t.filter3d.state(t.gaussians.means) is not None
    t.add_view(train[2])   # another camera: recomputed with it
    assert t.filter3d.state(t.gaussians.means) is None
    assert_current()
    t.train(10)            # densified at step 10: the Gaussians are new tensors
    assert len(t.gaussians) != 300 and t.filter3d.state(t.gaussians.means) is None
    assert_current()
    # a checkpoint keeps the variances; one without them (older) loads and recomputes them
    st = torch.load(reference_run["ckpt"], weights_only=False)
    assert st["filter3d"] is not None and st["filter3d"].shape == (st["gaussians"]["means"].shape[0],)
    del st["filter3d"]
    t2 = _trainer(train[:6])
    t2.load_state(st)
    assert t2.filter3d.state(t2.gaussians.means) is None
    t2.train(1)
    assert t2.filter3d.var.shape == (len(t2.gaussians),)
