"""The Auto3R uncertainty model without Blender: score formula, depth normalisation, networks,
weight files, targets and training on real generated data."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from auto3r.core.uncertainty import network as uqnet, score as uqscore
from auto3r.research.data import depth_error_target, render_error_target
from auto3r.core.uncertainty.network import WeightsError, load_model, normalize_depth, save_model


# --- score ------------------------------------------------------------------------------------

def _maps():
    U = torch.tensor([[[0.2, 0.8], [0.0, 1.0]]])
    d = torch.tensor([[[0.5, 0.1], [1.0, 0.0]]])
    D = torch.tensor([[[1.0, 0.5], [0.0, 1 / 3]]])
    return U, d, D


def test_score_formula_by_hand():
    U, d, D = _maps()
    it = 20000.0
    s = uqscore.view_scores(U, d, D, it)
    u, dd, dep = U[0].flatten().tolist(), d[0].flatten().tolist(), D[0].flatten().tolist()
    want = sum(a * c + 0.5 * a * (1 - b) * c + (it / 40000) * b + 0.8 * a for a, b, c in zip(u, dd, dep))
    assert s.shape == (1,) and s.item() == pytest.approx(want, rel=1e-6)
    # ablations
    assert uqscore.view_scores(U, d, D, it, "no-depth-blend").item() == pytest.approx(0.8 * sum(u), rel=1e-6)
    assert uqscore.view_scores(U, d, D, it, "no-depth-uq").item() == pytest.approx(
        sum(a * c + 0.8 * a for a, c in zip(u, dep)), rel=1e-6)
    assert uqscore.view_scores(U, d, D, it, "depth2").item() == pytest.approx(
        sum(a * c * c + 0.5 * a * (1 - b) * c * c + 0.5 * b + 0.8 * a for a, b, c in zip(u, dd, dep)), rel=1e-6)


def test_score_ranks_uncertain_views_higher_and_is_batched():
    U = torch.stack([torch.full((4, 4), 0.1), torch.full((4, 4), 0.6), torch.full((4, 4), 0.3)])
    d = torch.zeros(3, 4, 4)
    D = torch.full((3, 4, 4), 0.7)
    s = uqscore.view_scores(U, d, D, 0.0)
    assert s.shape == (3,) and s.argmax().item() == 1 and s.argmin().item() == 0
    # the depth-uncertainty term only counts late in the scan (lam2 = iter / 40000)
    d2 = d.clone()
    d2[0] = 1.0
    early = uqscore.view_scores(U, d2, D, 0.0)
    late = uqscore.view_scores(U, d2, D, 40000.0)
    assert (late[0] - early[0]).item() == pytest.approx(16.0, rel=1e-5)   # lam2 * sum(d) = 1 * 16
    assert torch.allclose(late[1:], early[1:])                           # d = 0 there
    with pytest.raises(ValueError, match="variant"):
        uqscore.view_scores(U, d, D, 0.0, "nope")
    with pytest.raises(ValueError, match="one shape"):
        uqscore.view_scores(U, d[:, :2], D, 0.0)


# --- depth normalisation ---------------------------------------------------------------------

def test_normalize_depth_trims_outliers_and_zeroes_background():
    z = torch.linspace(2.0, 3.0, 100).reshape(10, 10)
    z[0, 0], z[0, 1] = 50.0, -10.0            # outliers, inside the trimmed 10 %
    alpha = torch.ones(10, 10)
    alpha[9] = 0.0                            # background row
    depth = z * alpha                         # rendered depth is alpha-weighted
    dn = normalize_depth(depth, alpha)
    fg = alpha > 0.5
    assert torch.all(dn[~fg] == 0)
    assert dn[fg].min().item() == pytest.approx(1 / 3) and dn[fg].max().item() == pytest.approx(1.0)
    v = z[fg]
    lo, hi = torch.quantile(v, torch.tensor([0.1, 0.9]))
    mid = (z > lo) & (z < hi) & fg
    x = (z[mid] - lo) / (hi - lo)
    assert torch.allclose(dn[mid], (x + 0.5) / 1.5, atol=1e-6)
    # alpha-weighted partial pixels normalise by alpha: same z, half the coverage -> same value
    a2 = alpha.clone()
    a2[5, 5] = 0.6
    d2 = z * a2
    assert normalize_depth(d2, a2)[5, 5].item() == pytest.approx(dn[5, 5].item(), abs=1e-6)
    # batched equals per-view; an empty view is all zero
    b = normalize_depth(torch.stack([depth, torch.zeros(10, 10)]), torch.stack([alpha, torch.zeros(10, 10)]))
    assert torch.allclose(b[0], dn) and torch.all(b[1] == 0)


# --- targets -------------------------------------------------------------------------------------

def test_targets():
    rng = np.random.default_rng(0)
    gt = rng.random((32, 32, 3)).astype(np.float32)
    assert np.abs(render_error_target(gt, gt)).max() < 1e-6
    noisy = np.clip(gt + 0.3 * rng.standard_normal(gt.shape), 0, 1).astype(np.float32)
    r = render_error_target(noisy, gt)
    assert r.shape == (32, 32) and 0 <= r.min() and r.max() <= 1 and r.mean() > 0.2
    a = np.ones((4, 4), np.float32)
    z = np.full((4, 4), 2.0, np.float32)
    a_r = a.copy()
    a_r[0, 0] = 0.0                              # missing geometry in the render
    z_r = z.copy()
    z_r[1, 1] += 0.2                              # 0.2 / (0.4 * radius 1) = 0.5
    z_r[2, 2] += 5.0                              # clipped to 1
    d = depth_error_target(z_r * a_r, a_r, z, a, radius=1.0)
    assert d[0, 0] == 1 and d[1, 1] == pytest.approx(0.5) and d[2, 2] == 1 and d[3, 3] == 0
    bg = depth_error_target(np.zeros((2, 2)), np.zeros((2, 2)), np.zeros((2, 2)), np.zeros((2, 2)), 1.0)
    assert np.all(bg == 0)


# --- networks -------------------------------------------------------------------------------------

def test_light_network_shapes_range_and_budget():
    torch.manual_seed(0)
    m = uqnet.UQModel("light")
    assert uqnet.n_params(m.color) + uqnet.n_params(m.depth) <= 3_000_000
    rgb, dep, alp = torch.rand(3, 30, 45, 3), torch.rand(3, 30, 45) * 3, torch.rand(3, 30, 45)
    U, d, D = m.predict(rgb, dep, alp)
    assert U.shape == d.shape == D.shape == (3, 30, 45)
    assert 0 <= U.min() and U.max() <= 1 and 0 <= d.min() and d.max() <= 1


def test_networks_deterministic_under_seed():
    outs = []
    for _ in range(2):
        torch.manual_seed(123)
        m = uqnet.UQModel("light")
        x = torch.rand(2, 16, 16, 3, generator=torch.Generator().manual_seed(5))
        outs.append(m.predict(x, torch.ones(2, 16, 16), torch.ones(2, 16, 16))[0])
    assert torch.equal(outs[0], outs[1])


def test_resnet50_backbone_shape():
    torch.manual_seed(0)
    net = uqnet.make_net("resnet50", 3).eval()
    assert 23e6 < uqnet.n_params(net) < 30e6  # ResNet-50 encoder + the paper's decoder
    with torch.no_grad():
        y = net(torch.rand(1, 3, 64, 48))
    assert y.shape == (1, 1, 64, 48) and 0 <= y.min() and y.max() <= 1
    with pytest.raises(ValueError, match="backbone"):
        uqnet.make_net("vgg", 3)


# --- weight files ---------------------------------------------------------------------------------

def test_weights_roundtrip_missing_corrupt_foreign(tmp_path):
    torch.manual_seed(0)
    m = uqnet.UQModel("light", info={"note": "test"})
    p = save_model(m, tmp_path / "w.pt")
    m2 = load_model(p)
    x = torch.rand(2, 16, 16, 3)
    dep, alp = torch.rand(2, 16, 16) + 1, torch.ones(2, 16, 16)
    assert torch.equal(m.predict(x, dep, alp)[0], m2.predict(x, dep, alp)[0])
    assert m2.info["note"] == "test"
    with pytest.raises(WeightsError, match="not found.*uq-train"):
        load_model(tmp_path / "missing.pt")
    bad = tmp_path / "corrupt.pt"
    bad.write_bytes(p.read_bytes()[:200])        # truncated
    with pytest.raises(WeightsError, match="corrupt"):
        load_model(bad)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a weights file at all")
    with pytest.raises(WeightsError, match="corrupt"):
        load_model(junk)
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {}}, foreign)
    with pytest.raises(WeightsError, match="not an Auto3R"):
        load_model(foreign)
    wrong = tmp_path / "wrong.pt"
    blob = torch.load(p, weights_only=True)
    blob["color"] = {k: v[:1] if v.dim() else v for k, v in blob["color"].items()}
    torch.save(blob, wrong)
    with pytest.raises(WeightsError, match="does not match"):
        load_model(wrong)


def test_shipped_weights_load_and_fit_budget():
    p = uqnet.DEFAULT_WEIGHTS
    assert p.is_file(), "the shipped weights are missing"
    assert p.stat().st_size <= 20 * 1024 * 1024
    m = load_model()
    assert m.backbone == "light" and m.info["train_objects"] > 0 and "val" in m.info
    card = p.parent / "MODEL_CARD.md"
    assert card.is_file() and "Spearman" in card.read_text()



def test_flip_averaged_prediction_is_flip_equivariant():
    m = load_model()
    g = torch.Generator().manual_seed(3)
    rgb, depth = torch.rand(2, 24, 20, 3, generator=g), torch.rand(2, 24, 20, generator=g)
    alpha = (torch.rand(2, 24, 20, generator=g) > 0.3).float()
    U1, d1, _ = m.predict(rgb, depth, alpha)
    U4, d4, _ = m.predict(rgb, depth, alpha, tta=4)
    assert U4.shape == U1.shape and not torch.allclose(U4, U1)
    for f in ((2,), (1,), (1, 2)):     # the mean over all four flips: flipping the input flips the output
        Uf, df, _ = m.predict(rgb.flip(f), depth.flip(f), alpha.flip(f), tta=4)
        assert torch.allclose(Uf.flip(f), U4, atol=1e-5) and torch.allclose(df.flip(f), d4, atol=1e-5)
    with pytest.raises(ValueError, match="tta"):
        m.predict(rgb, depth, alpha, tta=3)
    from auto3r.core.scan.policies import get_policy
    with pytest.raises(ValueError, match="tta"):
        get_policy("auto3r", tta=3)
    assert get_policy("auto3r").tta == 1

# --- ranking term ------------------------------------------------------------------------------

def test_ranking_loss_orders_views_within_snapshots_only():
    from auto3r.research.training import ranking_loss
    err = torch.tensor([0.1, 0.2, 0.3, 0.1, 0.3])
    g = torch.tensor([4, 4, 4, 9, 9])
    right = ranking_loss(torch.tensor([0.1, 0.2, 0.3, 0.0, 1.0]), err, g)
    wrong = ranking_loss(torch.tensor([0.3, 0.2, 0.1, 1.0, 0.0]), err, g)
    assert right < 0.1 < 1.0 < wrong
    # only the order inside each snapshot counts: shifting one snapshot's scores changes nothing
    shifted = ranking_loss(torch.tensor([0.1, 0.2, 0.3, 5.0, 6.0]), err, g)
    assert torch.isclose(shifted, right)
    # the gradient raises the worse view's score and lowers the better one's
    s = torch.tensor([0.5, 0.4], requires_grad=True)
    ranking_loss(s, torch.tensor([0.1, 0.2]), torch.tensor([0, 0])).backward()
    assert s.grad[0] > 0 > s.grad[1]
    # no pair with a real error gap: zero loss, still differentiable
    z = ranking_loss(torch.tensor([0.1, 0.2], requires_grad=True), torch.tensor([0.2, 0.2]), torch.tensor([0, 0]))
    assert z.item() == 0 and z.requires_grad


def test_group_batches_keep_snapshots_whole_and_cover_everything():
    from auto3r.research.training import group_batches, within_snapshot_spearman
    g = torch.tensor([0] * 8 + [1] * 8 + [2] * 12 + [3] * 8)
    bs = group_batches(g, 16, np.random.default_rng(0))
    assert sorted(torch.cat(bs).tolist()) == list(range(len(g)))
    for b in bs:
        for k in set(g[b].tolist()):
            assert (g[b] == k).sum() == (g == k).sum()
    err = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6] * 2)
    grp = np.array([0] * 6 + [1] * 6)
    rho, hit = within_snapshot_spearman(err.copy(), err, grp)
    assert rho == pytest.approx(1.0) and hit == 1.0
    rho, hit = within_snapshot_spearman(-err, err, grp)
    assert rho == pytest.approx(-1.0) and hit == 0.0


def test_view_spacing_damps_views_next_to_captured_ones():
    from auto3r.core.scan.policies.auto3r import spacing
    from auto3r.core.viewpoints import fibonacci_directions
    dirs = fibonacci_directions(64)
    c = np.array([1.0, 2.0, 3.0])
    pos = c + 2.5 * dirs                      # angles are measured from the object centre
    assert np.array_equal(spacing(pos, [], c, 20), np.ones(64))
    f = spacing(pos, pos[[3]], c, 20)
    ang = np.degrees(np.arccos(np.clip(dirs @ dirs[3], -1, 1)))
    assert f[3] == pytest.approx(0.0, abs=1e-12)
    assert np.all(np.diff(f[np.argsort(ang)]) >= -1e-12)       # monotone in the angle
    k = int(np.argmin(np.abs(ang - 25)))
    assert 0.4 < f[k] < 0.7 and f[ang > 90].min() > 0.99
    # the nearest captured view counts; farther captured views do not lower the factor further
    f2 = spacing(pos, pos[[3, int(np.argmin(dirs @ dirs[3]))]], c, 20)
    assert np.allclose(f2[ang < 60], f[ang < 60])
    # the plain paper argmax: the paper's policy with the spacing off
    from auto3r.core.scan.policies import get_policy
    assert get_policy("auto3r-paper", spacing_deg=0).spacing_deg == 0 and get_policy("auto3r-paper").spacing_deg == 20


