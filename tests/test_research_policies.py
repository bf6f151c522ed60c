"""The research variants the benchmarks register (bench/research_policies.py): their scores
against their definitions, and the old names' equivalence with the shipped policies (a
benchmark row made under an old name is the shipped policy's row)."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import research_policies  # noqa: E402
from research_policies import VARIANTS  # noqa: E402

from auto3r.core.scan.policies import available_policies, get_policy  # noqa: E402
from auto3r.core.viewpoints import fibonacci_directions  # noqa: E402
from test_active import _context, replay  # noqa: E402,F401  (the replayed suzanne pools)


@pytest.fixture(autouse=True, scope="module")
def registered():
    """The variants by name for these tests only: elsewhere the product's registry holds the five."""
    from auto3r.core.scan.policies import registry
    names = research_policies.register_all()
    yield names
    for n in names:
        registry._REGISTRY.pop(n, None)


def test_the_benchmarks_register_every_research_variant():
    names = {v.name for v in VARIANTS}
    assert names == {"auto3r-no-depth-uq", "auto3r-no-depth-blend", "auto3r-depth2", "auto3r-no-spacing",
                     "auto3r-cover", "auto3r-spread", "auto3r-gain", "auto3r-seen"}
    assert names <= set(available_policies())


def test_old_names_give_the_shipped_policies_scores(replay):
    # what a deprecated name runs in the product is what the benchmark's variant of that name ran
    ctx = _context(replay, [0, 5, 11])
    ctx.trainer.train(120)
    np.testing.assert_array_equal(get_policy("auto3r-seen").score(ctx),
                                  get_policy("auto3r", photo_power=0, score_power=1).score(ctx))
    np.testing.assert_array_equal(get_policy("auto3r-no-spacing").score(ctx),
                                  get_policy("auto3r-paper", spacing_deg=0).score(ctx))
    # the ablations change the score; every variant is finite and deterministic
    full = get_policy("auto3r-paper").score(ctx)
    for name in ("auto3r-no-depth-uq", "auto3r-no-depth-blend", "auto3r-depth2", "auto3r-cover", "auto3r-spread",
                 "auto3r-gain"):
        s = get_policy(name).score(ctx)
        assert s.shape == full.shape and np.all(np.isfinite(s)) and not np.allclose(s, full), name
        np.testing.assert_array_equal(s, get_policy(name).score(ctx))


@pytest.mark.parametrize("widths, msg", [("a,b", "comma-separated integers"), ("16", "at least two levels"),
                                         ("8,0,16", "each >= 1")])
def test_uq_train_widths_flag_errors_are_one_line(tmp_path, capsys, widths, msg):
    from auto3r.research.__main__ import run
    assert run(["uq-train", "--data", str(tmp_path), "--out", str(tmp_path / "w.pt"), "--widths", widths]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("auto3r.research: error: --widths") and msg in err[0]
    assert not (tmp_path / "w.pt").exists()


def test_cover_set_keeps_the_views_far_from_the_captured_ones():
    from research_policies import cover_set
    dirs = fibonacci_directions(64)
    c = np.array([0.5, -1.0, 2.0])
    pos = c + 3.0 * dirs
    got = pos[[0, 20, 40]]
    ang = np.arccos(np.clip((dirs @ dirs[[0, 20, 40]].T).max(1), -1, 1))
    assert np.array_equal(cover_set(pos, got, c, 0.0), np.arange(64))       # off: every candidate
    assert np.array_equal(cover_set(pos, [], c, 0.8), np.arange(64))        # nothing captured yet
    keep = cover_set(pos, got, c, 0.8)
    assert np.array_equal(keep, np.flatnonzero(ang >= 0.8 * ang.max() - 1e-12))
    assert int(np.argmax(ang)) in keep and not {0, 20, 40} & set(keep.tolist())
    assert np.array_equal(cover_set(pos, got, c, 1.0), np.flatnonzero(ang >= ang.max() - 1e-12))  # farthest point
    with pytest.raises(ValueError, match="cover_frac"):
        get_policy("auto3r-cover", cover_frac=1.5)
    assert get_policy("auto3r-cover", cover_frac=0.7).cover_frac == 0.7 and get_policy("auto3r-spread").cover_frac == 0.0


def test_spread_scores_the_uncertainty_around_a_view():
    from research_policies import spread
    dirs = fibonacci_directions(64)
    c = np.array([0.5, -1.0, 2.0])
    pos = c + 3.0 * dirs
    s = np.zeros(64)
    s[10] = 1.0                                   # one bad view: its neighbours share it, by angle
    out = spread(pos, s, c, 20.0)
    ang = np.arccos(np.clip(dirs @ dirs[10], -1, 1))
    assert out[10] == pytest.approx(1.0) and np.all(np.diff(out[np.argsort(ang)]) <= 1e-12)
    assert np.allclose(out, np.exp((np.cos(ang) - 1) / np.radians(20.0) ** 2))
    s[:] = 0.0
    s[5] = 1.0                                    # a wide patch of moderate error beats one worse view
    near = np.argsort(np.arccos(np.clip(dirs @ dirs[31], -1, 1)))[:4]
    s[near] = 0.6
    assert np.argmax(s) == 5 and np.argmax(spread(pos, s, c, 20.0)) in set(near.tolist())
    with pytest.raises(ValueError, match="spread_deg"):
        get_policy("auto3r-spread", spread_deg=-1)
    assert get_policy("auto3r-spread").spread_deg == 20.0 and get_policy("auto3r-cover").spread_deg == 0.0


def test_gain_is_new_coverage_weighted_by_the_uncertainty():
    from research_policies import gain
    dirs = fibonacci_directions(96)
    c = np.array([0.5, -1.0, 2.0])
    pos = c + 3.0 * dirs
    cap = [0, 1, 2, 95]
    avail = [j for j in range(96) if j not in cap]
    nearest = np.arccos(np.clip((dirs[avail] @ dirs[cap].T).max(1), -1, 1))
    flat = gain(pos[avail], pos[cap], np.ones(len(avail)), c, 20.0)
    # uniform uncertainty: pure coverage, the pick is in the largest hole, and a view next to a
    # captured one adds less than one far from all of them
    assert nearest[np.argmax(flat)] >= 0.9 * nearest.max()
    assert flat[np.argmin(nearest)] < 0.5 * flat.max()
    assert np.array_equal(gain(pos[avail], pos[cap], 7.0 * np.ones(len(avail)), c, 20.0), flat)  # scale-free
    # high uncertainty around one uncovered view moves the pick there
    far_ok = int(np.flatnonzero(nearest > np.radians(40))[0])
    s = np.ones(len(avail))
    s[np.arccos(np.clip(dirs[avail] @ dirs[avail[far_ok]], -1, 1)) < np.radians(15)] = 20.0
    pick = int(np.argmax(gain(pos[avail], pos[cap], s, c, 20.0)))
    assert np.degrees(np.arccos(np.clip(dirs[avail[pick]] @ dirs[avail[far_ok]], -1, 1))) < 20.0
    # ... and the same uncertainty is worth less next to a captured view than far from all of them
    near, far = int(np.argmin(nearest)), int(np.argmax(nearest))
    s = np.ones(len(avail))
    s[near] = 50.0
    g_near = gain(pos[avail], pos[cap], s, c, 20.0)[near]
    s[near], s[far] = 1.0, 50.0
    assert gain(pos[avail], pos[cap], s, c, 20.0)[far] > 1.5 * g_near
    assert np.allclose(gain(pos[avail], [], np.zeros(len(avail)), c, 20.0),
                       np.exp((dirs[avail] @ dirs[avail].T - 1) / np.radians(20.0) ** 2).sum(0))
    # power 0: the weights drop out (pure kernel coverage); 0.5 lies between
    rough = 1.0 + 9.0 * (np.arange(len(avail)) % 3 == 0)
    assert np.allclose(np.log(2.0) * gain(pos[avail], pos[cap], rough, c, 20.0, power=0.0), flat)
    half = gain(pos[avail], pos[cap], rough, c, 20.0, power=0.5)
    assert not np.allclose(half, flat) and not np.allclose(half, gain(pos[avail], pos[cap], rough, c, 20.0))
    # a hemisphere (detected): the sum also runs over the mirrored candidates, so a rim view covers
    # as much as one halfway up; without the mirror it covers about half a kernel
    hemi = fibonacci_directions(96, hemisphere=True)
    rim, mid = hemi[:, 2] < 0.1, (hemi[:, 2] > 0.4) & (hemi[:, 2] < 0.8)
    ones = np.ones(96)
    g_auto, g_flat = gain(c + 3.0 * hemi, [], ones, c, 20.0), gain(c + 3.0 * hemi, [], ones, c, 20.0, mirror=False)
    assert np.array_equal(g_auto, gain(c + 3.0 * hemi, [], ones, c, 20.0, mirror=True))
    assert g_auto[rim].mean() > 0.9 * g_auto[mid].mean() and g_flat[rim].mean() < 0.7 * g_flat[mid].mean()
    assert np.array_equal(flat, gain(pos[avail], pos[cap], np.ones(len(avail)), c, 20.0, mirror=False))  # sphere
    # a clustered pool (every direction of one half three times, at other distances, as the arm's
    # poses): without the density correction a view there covers three times the candidates; with
    # it, a view in the cluster and its mirror image in the sparse half are worth about the same
    lone = dirs[dirs[:, 0] > 0.15]
    mirrored = lone * [-1.0, 1.0, 1.0]
    clu = np.concatenate([c + r * mirrored for r in (3.0, 3.6, 4.2)] + [c + 3.0 * lone])
    raw = gain(clu, [], np.ones(len(clu)), c, 20.0, mirror=False)
    fair = gain(clu, [], np.ones(len(clu)), c, 20.0, mirror=False, pool=clu)
    n = len(lone)
    assert raw[:n].mean() > 2.0 * raw[3 * n:].mean()
    assert 0.8 < fair[:n].mean() / fair[3 * n:].mean() < 1.25
    assert np.allclose(gain(pos[avail], pos[cap], s, c, 20.0, pool=pos), gain(pos[avail], pos[cap], s, c, 20.0),
                       rtol=0.05)                                   # an even lattice: about the same
    assert get_policy("auto3r-gain", gain_density=1).gain_density and not get_policy("auto3r-gain").gain_density
    with pytest.raises(ValueError, match="gain_deg"):
        get_policy("auto3r-gain", gain_deg=-1)
    with pytest.raises(ValueError, match="gain_power"):
        get_policy("auto3r-gain", gain_power=-0.5)
    p = get_policy("auto3r-gain")
    assert p.gain_deg == 20.0 and p.spacing_deg == 0.0 and get_policy("auto3r-cover").gain_deg == 0.0
    assert p.gain_mirror and p.gain_power == 1.0 and not get_policy("auto3r-gain", gain_mirror=0).gain_mirror
