"""The scan's quality estimate and the stop rule (core only, no bpy), on replayed Cycles renders
of the default object (tests/data/replay_suzanne) with the shipped uncertainty model."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from auto3r.core.scan import ConfigError, Pool, ScanConfig, ScanSetup, run_scan
from auto3r.core.scan.checkpoint import ScanStore
from auto3r.core.scan.loop import stop_reason
from auto3r.core.scan.outputs import write_outputs
from auto3r.core.uncertainty.estimate import (ESTIMATE_WEIGHTS, Calibration, QualityEstimator, calibration_path, features,
                                              probe_cameras, weights_sha)
from auto3r.core.uncertainty.network import DEFAULT_WEIGHTS
from auto3r.core.assets.captures import load_views

from conftest import DATA

REPLAY = DATA / "replay_suzanne"


@pytest.fixture(scope="module")
def replay():
    cands = load_views(REPLAY / "candidates")
    tests = load_views(REPLAY / "test")
    return cands, tests, json.loads((REPLAY / "meta.json").read_text())


pytestmark = pytest.mark.usefixtures("one_torch_thread")   # conftest.py


@pytest.fixture(scope="module")
def wide(tmp_path_factory):
    """The shipped weights with the shipped calibration declared for 16-512 px (the replayed pools
    are 32 px, which the shipped calibration does not cover): the stop rule's mechanics."""
    d = tmp_path_factory.mktemp("wide")
    w = d / "estimate_uq.pt"
    shutil.copy(ESTIMATE_WEIGHTS, w)
    cal = Calibration.load()
    Calibration(cal.intercept, cal.coef, cal.weights_sha256, "test: the shipped fit, any size",
                {"layouts": ["sphere"], "resolutions": [16, 512]}).save(calibration_path(w))
    return str(w)


def _scan(replay, store=None, resume=None, should_stop=None, **kw):
    cands, tests, meta = replay
    setup = ScanSetup.from_summary(meta, [v.camera for v in cands], [v.camera for v in tests])
    config = ScanConfig(**{**dict(mode="active", candidates=len(cands), eval_views=len(tests), initial_views=3, views=8,
                                  iterations=240, init_points=800, policy="coverage", resolution=len(cands[0].rgb)),
                           **kw})
    return run_scan(config, setup, lambda pool, i: (cands if pool is Pool.CANDIDATE else tests)[i],
                    store=store, resume=resume, should_stop=should_stop)


def test_shipped_weights_have_their_calibration():
    cal = Calibration.load()
    assert cal is not None, f"{calibration_path()} is missing: run python -m auto3r.research calibrate --write"
    assert cal.weights_sha256 == weights_sha(ESTIMATE_WEIGHTS)
    assert cal.coef["log10_u"] < 0           # more predicted error on the probes, lower PSNR
    # other weights (a copy of the file, changed) get no calibration, not the shipped one
    assert Calibration.load(DATA / "no_such.pt") is None


def test_calibration_belongs_to_its_weights(tmp_path):
    w = tmp_path / "mine.pt"
    shutil.copy(ESTIMATE_WEIGHTS, w)
    Calibration(10.0, {"log10_u": -15.0, "log2_res": 1.0, "train_psnr": 0.5}, weights_sha(w), "test").save(
        calibration_path(w))
    cal = Calibration.load(w)
    assert cal.intercept == 10.0 and cal.coef["log2_res"] == 1.0
    feats = features({"predicted_log10_u": -1.0, "train_psnr": 30.0}, 128)
    assert cal.psnr(feats) == pytest.approx(10.0 + 15.0 + 1.0 + 15.0)
    assert cal.psnr({**feats, "train_psnr": None}) is None      # a feature it uses is missing
    f = features({"predicted_log10_u": -1.0, "train_psnr": 30.0}, 128, views=40, layout="robot")
    assert (f["log2_views"], f["train_psnr_log2_views"], f["robot"], f["hemisphere"]) == (1.0, 30.0, 1.0, 0.0)
    assert Calibration(1.0, {"log2_views": 2.0}).psnr(feats) is None   # uses the view count: unknown here
    w.write_bytes(w.read_bytes() + b"\0")          # the weights changed: the fit no longer applies
    assert Calibration.load(w) is None
    for bad in ("{not json", '{"a": 1, "b": -15}', '{"intercept": 1, "coef": {"mystery": 2}}'):
        calibration_path(w).write_text(bad)       # unreadable or of another format: no estimate, no crash
        assert Calibration.load(w) is None


def test_probes_are_off_the_lattice_and_as_far(replay):
    cands, _, meta = replay
    setup = ScanSetup.from_summary(meta, [v.camera for v in cands], [v.camera for v in replay[1]])
    probes = probe_cameras(setup.candidates, setup.center, n=8)
    assert len(probes) == min(8, len(cands))
    c = np.stack([x.center for x in setup.candidates])
    for p in probes:
        assert np.linalg.norm(c - p.center, axis=1).min() > 1e-3
        assert np.linalg.norm(p.center - setup.center) == pytest.approx(
            np.linalg.norm(c - setup.center, axis=1).mean(), rel=0.2)
        # still looking at the object: the centre projects inside the image
        uv = p.K @ (p.w2c[:3, :3] @ setup.center + p.w2c[:3, 3])
        assert uv[2] > 0 and 0 <= uv[0] / uv[2] <= p.width and 0 <= uv[1] / uv[2] <= p.height


def test_stop_reason_rules():
    c = ScanConfig(stop_at=25.0)
    assert stop_reason(c, [{"predicted_psnr_mean": 24.9}]) is None
    assert "reached the target 25" in stop_reason(c, [{"predicted_psnr_mean": 25.1}])
    assert stop_reason(c, [{"predicted_psnr_mean": None}]) is None
    g = ScanConfig(stop_gain=0.2, views=20)
    steps = [{"predicted_psnr_mean": v, "views": 8 + k} for k, v in enumerate((20.0, 21.0, 21.5, 21.6, 21.7))]
    assert stop_reason(g, steps[:3]) is None                               # +0.75 dB a view
    assert "below the 0.2 dB threshold" in stop_reason(g, steps)          # +0.1 dB a view, at 12 views
    assert stop_reason(g, steps[:2]) is None                               # two gains are needed
    early = [{**s, "views": s["views"] - 6} for s in steps]                # 6 views: under half the budget
    assert stop_reason(g, early) is None
    assert stop_reason(ScanConfig(), steps) is None                        # off by default


def test_stop_rule_settings_are_checked():
    for bad in (dict(stop_at=-1.0), dict(stop_gain=-0.1), dict(stop_at=float("nan")),
                dict(stop_at=25.0, mode="fixed"), dict(stop_gain=0.1, estimate=False)):
        with pytest.raises(ConfigError):
            ScanConfig(**bad).validate()


def test_estimate_in_steps_and_metrics(replay, tmp_path):
    res = _scan(replay)
    m = res.metrics
    assert m["views"] == 8 and m["completed"] and m["stopped_early"] is None
    assert isinstance(m["predicted_psnr_mean"], float) and 5 < m["predicted_psnr_mean"] < 60
    assert 0 < m["predicted_ssim_mean"] <= 1 and m["estimate_seconds"] > 0
    assert m["train_psnr"] > 5 and m["train_log10_u"] < 0 and m["predicted_log10_u"] < 0
    assert all(isinstance(s["predicted_psnr_mean"], float) for s in res.steps)
    assert res.curve[-1]["predicted_psnr_mean"] == m["predicted_psnr_mean"]
    # the estimate does not depend on the held-out views: the same without them
    cands, tests, meta = replay
    est = QualityEstimator()
    probes = probe_cameras(ScanSetup.from_summary(meta, [v.camera for v in cands], [v.camera for v in tests]).candidates,
                           res.setup.center)
    again = est.estimate(res.trainer, probes, res.config.resolution)
    assert again["predicted_psnr_mean"] == pytest.approx(m["predicted_psnr_mean"], abs=1e-6)
    write_outputs(res, tmp_path, {"object": "replay"})
    written = json.loads((tmp_path / "metrics.json").read_text())
    assert written["predicted_psnr_mean"] == pytest.approx(m["predicted_psnr_mean"])
    assert "stopped_early" in written
    off = _scan(replay, estimate=False)
    assert "predicted_psnr_mean" not in off.metrics and "predicted_psnr_mean" not in off.steps[0]


def test_stop_at_a_reached_target(replay, wide):
    res = _scan(replay, stop_at=1.0, uq_weights=wide)      # any estimate is above 1 dB: no view after the initial ones
    m = res.metrics
    assert m["views"] == 3 and len(res.steps) == 0
    assert m["iterations"] == 240 and m["completed"]          # the rest of the budget still trains
    assert "reached the target 1 dB" in m["stopped_early"]
    assert m["stop_record"]["views"] == 3 and m["stop_record"]["predicted_psnr_mean"] >= 1.0
    assert any("no view was added after 3" in n for n in m["notes"])


def test_stop_gain_and_never_beyond_the_budget(replay, wide):
    res = _scan(replay, stop_gain=50.0, uq_weights=wide)    # no view adds 50 dB: stops once two gains are known
    assert res.metrics["views"] == 5 and "below the 50 dB threshold" in res.metrics["stopped_early"]
    half = _scan(replay, stop_gain=50.0, views=12, iterations=300, uq_weights=wide)   # half of 12 views are taken
    assert half.metrics["views"] == 6
    full = _scan(replay, stop_at=99.0, stop_gain=0.0, uq_weights=wide)   # an unreachable target: the whole budget
    assert full.metrics["views"] == 8 and full.metrics["stopped_early"] is None


def test_stop_rule_needs_a_calibration(replay, tmp_path):
    w = tmp_path / "uncalibrated.pt"
    shutil.copy(DEFAULT_WEIGHTS, w)
    with pytest.raises(ValueError, match="calibration"):
        _scan(replay, uq_weights=str(w), stop_at=20.0)
    res = _scan(replay, uq_weights=str(w), views=4)   # without a stop rule: SSIM only, no PSNR estimate
    assert res.metrics["predicted_psnr_mean"] is None and res.metrics["predicted_ssim_mean"] > 0


def test_the_stop_rule_refuses_a_case_the_calibration_did_not_see(replay, wide):
    from auto3r.core.scan.loop import make_estimator
    cal = Calibration.load()
    assert cal.domain == {"layouts": ["sphere"], "resolutions": [64, 128], "views": [20, 20]}
    assert cal.covers("sphere", 128) is None and "robot" in cal.covers("robot", 128)
    assert cal.covers("sphere", 128, 20) is None and "not 40" in cal.covers("sphere", 128, 40)
    with pytest.raises(ValueError, match="calibrated for scans of 20 views only, not 30"):
        make_estimator(ScanConfig(resolution=128, views=30, stop_gain=0.3, validation_views=0))
    assert "512 px" in cal.covers("sphere", 512) and "hemisphere" in cal.covers("hemisphere", 64)
    # the shipped calibration saw 64-128 px sphere scans: a 32 px stop rule is refused, in one line
    with pytest.raises(ValueError, match=r"calibrated for 64-128 px views only, not 32 px, so --stop-at / "
                                         r"--stop-gain would end the views at the wrong time") as e:
        _scan(replay, stop_at=20.0)
    assert "\n" not in str(e.value)
    for layout in ("robot", "hemisphere"):
        with pytest.raises(ValueError, match=f"calibrated for the sphere layout only, not {layout}"):
            make_estimator(ScanConfig(layout=layout, stop_gain=0.3, validation_views=0))
    assert make_estimator(ScanConfig(resolution=128, views=20, stop_gain=0.3, validation_views=0)) is not None
    # the default budget (40 views) is beyond what the fit saw: refused, not guessed
    with pytest.raises(ValueError, match="calibrated for scans of 20 views only, not 40"):
        make_estimator(ScanConfig(resolution=128, stop_gain=0.3, validation_views=0))
    # without a stop rule the scan goes on and says the estimate is rough
    res = _scan(replay, views=4)
    assert "not 32 px" in res.metrics["estimate_rough"] and "not 32 px" in res.steps[0]["estimate_rough"]
    assert "estimate_rough" not in _scan(replay, views=4, uq_weights=wide).metrics


def test_a_scan_the_rule_stopped_resumes_stopped(replay, tmp_path, wide):
    (tmp_path / "scan").mkdir()
    store = ScanStore(tmp_path / "scan")
    calls = {"n": 0}

    def interrupt():          # cancel well after the rule stopped the views
        calls["n"] += 1
        return calls["n"] > 200
    first = _scan(replay, store=store, stop_at=1.0, should_stop=interrupt, uq_weights=wide)
    assert first.cancelled and first.metrics["views"] == 3
    state = store.load()
    assert "reached the target" in state["stopped_early"] and state["stop_record"]["views"] == 3
    res = _scan(replay, store=store, resume=state, stop_at=1.0, uq_weights=wide)
    assert res.metrics["completed"] and res.metrics["views"] == 3
    assert res.metrics["stopped_early"] == first.metrics["stopped_early"]


# --- the measured estimate: validation views ----------------------------------------------------

def _split(replay):
    """The replayed held-out views split in two: test views (the report) and validation views (the
    scan's own estimate), so each set is real Cycles renders and neither is trained on."""
    cands, tests, meta = replay
    k = len(tests) // 2
    setup = ScanSetup.from_summary(meta, [v.camera for v in cands], [v.camera for v in tests[:k]],
                                   [v.camera for v in tests[k:]])
    return setup, {Pool.CANDIDATE: cands, Pool.TEST: tests[:k], Pool.VALIDATION: tests[k:]}


def _val_scan(replay, calls, store=None, resume=None, should_stop=None, **kw):
    setup, pools = _split(replay)

    def capture(pool, i):
        calls.append((pool, i))
        return pools[pool][i]
    config = ScanConfig(**{**dict(mode="active", candidates=len(pools[Pool.CANDIDATE]),
                                  eval_views=len(pools[Pool.TEST]), initial_views=3, views=8, iterations=240, init_points=800, policy="coverage",
                                  resolution=len(pools[Pool.CANDIDATE][0].rgb)), **kw})
    return run_scan(config, setup, capture, store=store, resume=resume, should_stop=should_stop), pools


def test_validation_views_measure_the_estimate(replay):
    from auto3r.core.scan.evaluation import evaluate
    calls = []
    res, pools = _val_scan(replay, calls)
    m, vals = res.metrics, pools[Pool.VALIDATION]
    assert m["estimate_source"] == "validation" and m["validation_views"] == len(vals)
    assert "estimate_rough" not in m and "predicted_log10_u" not in m    # no network, no calibration
    per_view = evaluate(res.trainer, vals)[0]["psnr_per_view"]
    assert m["predicted_psnr_mean"] == pytest.approx(np.mean(per_view))
    assert m["predicted_psnr_se"] == pytest.approx(np.std(per_view, ddof=1) / np.sqrt(len(vals)))
    assert m["predicted_psnr_min"] == pytest.approx(min(per_view))
    assert m["predicted_psnr_mean"] != pytest.approx(m["psnr_mean"])   # the report stays on the test views
    assert all(s["estimate_source"] == "validation" for s in res.steps)
    # captured once each, before any training view; never trained on or offered
    assert sorted(i for p, i in calls if p is Pool.VALIDATION) == list(range(len(vals)))
    assert max(k for k, (p, _) in enumerate(calls) if p is not Pool.CANDIDATE) < \
        min(k for k, (p, _) in enumerate(calls) if p is Pool.CANDIDATE)
    trained = np.stack([v.camera.center for v in res.trainer.views])
    assert all(np.linalg.norm(trained - v.camera.center, axis=1).min() > 1e-6 for v in vals)
    assert all(int(i) < len(pools[Pool.CANDIDATE]) for s in res.steps for i in s["scores"])


def test_validation_views_stop_any_case_without_a_calibration(replay):
    from auto3r.core.scan.evaluation import MeasuredEstimate
    from auto3r.core.scan.loop import make_estimator
    # the case the calibration refuses (32 px) stops on the measured estimate, in one line
    res, _ = _val_scan(replay, [], stop_at=1.0)
    assert res.metrics["views"] == 3 and "reached the target 1 dB" in res.metrics["stopped_early"]
    for layout in ("robot", "hemisphere"):
        assert isinstance(make_estimator(ScanConfig(layout=layout, stop_gain=0.3).resolved()), MeasuredEstimate)
    assert isinstance(make_estimator(ScanConfig(resolution=512, views=40, stop_gain=0.3)), MeasuredEstimate)
    with pytest.raises(ValueError, match="calibrated for the sphere layout only"):   # without them: as before
        make_estimator(ScanConfig(layout="hemisphere", stop_gain=0.3, validation_views=0))


def test_validation_views_are_kept_on_a_resume(replay, tmp_path):
    (tmp_path / "scan").mkdir()
    store = ScanStore(tmp_path / "scan")
    n = {"k": 0}

    def interrupt():
        n["k"] += 1
        return n["k"] > 120
    first, pools = _val_scan(replay, [], store=store, should_stop=interrupt)
    assert first.cancelled
    calls = []
    res, _ = _val_scan(replay, calls, store=store, resume=store.load())
    assert res.metrics["completed"] and res.metrics["estimate_source"] == "validation"
    assert not [c for c in calls if c[0] is Pool.VALIDATION]        # read back from the scan folder
    assert sorted((tmp_path / "scan").rglob("val_000*")), "the validation views are stored with the scan"


def test_validation_views_setting():
    assert ScanConfig().validation_count == 8
    assert ScanConfig(validation_views=0).validation_count == 0
    assert ScanConfig(layout="robot", capture="realsense", eval_views=0).validate().validation_count == 0
    with pytest.raises(ConfigError, match="validation_views"):
        ScanConfig(layout="robot", capture="realsense", eval_views=0, validation_views=4).validate()
    with pytest.raises(ConfigError, match="validation_views"):
        ScanConfig(validation_views=-2).validate()


def test_a_validation_view_that_sees_nothing_is_left_out(replay):
    """A validation view of the background alone would score near the PSNR ceiling: it is left out
    of the estimate, and the scan says so."""
    from dataclasses import replace as dc_replace
    from auto3r.core.scan.evaluation import evaluate
    setup, pools = _split(replay)
    vals = list(pools[Pool.VALIDATION])
    vals[0] = dc_replace(vals[0], rgb=np.ones_like(vals[0].rgb), alpha=np.zeros_like(vals[0].alpha))
    pools[Pool.VALIDATION] = vals
    config = ScanConfig(mode="active", candidates=len(pools[Pool.CANDIDATE]), eval_views=len(pools[Pool.TEST]),
                        initial_views=3, views=5, iterations=200, init_points=800, policy="coverage",
                        resolution=len(vals[0].rgb))
    res = run_scan(config, setup, lambda pool, i: pools[pool][i])
    m = res.metrics
    assert m["validation_views"] == len(vals) - 1
    assert m["predicted_psnr_mean"] == pytest.approx(evaluate(res.trainer, vals[1:])[0]["psnr_mean"])
    assert any("1 validation view(s) see nothing" in n for n in m["notes"])
