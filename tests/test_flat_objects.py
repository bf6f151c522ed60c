"""Flat objects scan: a textured card (one quad, an OBJ with its MTL and PNG texture) that some
cameras see exactly edge-on. Real bpy, real Cycles renders, real files.

Views that see nothing of the object are skipped with a note (the first views are chosen among
those that see it, a policy's blind pick is left out and the step selects again, fixed mode
skips them); only an object no candidate sees is refused, with one line. A stopped scan resumes
to the same choices. Held-out views that see nothing keep the metrics finite.
"""
from __future__ import annotations

import copy
from dataclasses import replace
import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest

from auto3r.core import viewpoints as VP

from test_cli import TINY, auto3r

pytestmark = [pytest.mark.blender,
              pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="needs the bpy module")]

# the in-process scans: small and quick (the plan of 6 views and 16 candidates, 32 px, 60 iterations),
# one phase, a view a step
SMALL = dict(mode="active", candidates=16, views=6, initial_views=2, eval_views=2, resolution=32, iterations=60, samples=4,
             warmup=0, estimate=False, init_points=800, select_iterations=0)


def write_card(folder: Path, u, v, half=(0.5, 0.35)) -> Path:
    """A textured card: one quad spanned by the unit vectors ``u`` and ``v`` (Blender's z-up
    world) about the origin, as card.obj + card.mtl + card.png. Every camera on the line
    through the origin along a direction in the card's plane sees it exactly edge-on."""
    from PIL import Image
    folder.mkdir(parents=True, exist_ok=True)
    u, v = np.asarray(u, np.float64), np.asarray(v, np.float64)
    a, b = half
    corners = [-a * u - b * v, a * u - b * v, a * u + b * v, -a * u + b * v]
    yy, xx = np.mgrid[0:64, 0:64]
    tex = np.zeros((64, 64, 3), np.uint8)
    tex[..., 0], tex[..., 1] = xx * 4, yy * 4
    tex[..., 2] = np.where((xx // 16 + yy // 16) % 2 == 0, 220, 40)
    Image.fromarray(tex).save(folder / "card.png")
    (folder / "card.mtl").write_text("newmtl card\nKd 1 1 1\nmap_Kd card.png\n")
    lines = ["mtllib card.mtl", "o card"]
    lines += [f"v {c[0]:.9f} {c[2]:.9f} {-c[1]:.9f}" for c in corners]   # OBJ is y-up: Blender's importer turns it
    lines += ["vt 0 0", "vt 1 0", "vt 1 1", "vt 0 1", "usemtl card", "f 1/1 2/2 3/3 4/4"]
    (folder / "card.obj").write_text("\n".join(lines) + "\n")
    return folder / "card.obj"


def _pool(**kw) -> np.ndarray:
    """The directions of SMALL's pool (the plan first, then the candidates)."""
    from auto3r.core.scan import ScanConfig
    c = ScanConfig(**{**SMALL, **kw})
    return VP.candidate_directions(c.pool_size, "sphere", c.plan_size)


def _plane(d0, d1):
    """Unit vectors spanning the plane of the directions ``d0`` and ``d1`` (through the origin)."""
    u = np.asarray(d0, np.float64) / np.linalg.norm(d0)
    w = np.asarray(d1, np.float64) - (np.asarray(d1) @ u) * u
    return u, w / np.linalg.norm(w)


def test_a_card_that_candidate_0_sees_edge_on_scans_from_the_command_line(tmp_path):
    # the default layout (the plan of 4 views, then 64 candidates on a sphere): candidate 0, the
    # plan's first, lies in the card's plane, and the scan used to stop with "candidate 0 (cand_000)
    # does not see the object"
    d0 = VP.candidate_directions(68, "sphere", 4)[0]
    card = write_card(tmp_path / "card", *_plane(d0, [0.0, 1.0, 0.0]))
    out = tmp_path / "scan"
    r = auto3r("scan", "--out", out, "--object", card, "--mode", "active", *TINY, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "error" not in r.stderr.lower() and "does not see" not in r.stdout + r.stderr, r.stderr
    m = json.loads((out / "metrics.json").read_text())
    note = "1 candidate sees nothing of the object (edge-on or outside the frame) and was skipped: cand_000"
    assert m["notes"] == [note] and note in r.stdout, (m.get("notes"), r.stdout)
    assert m["blind"] == [0] and 0 not in m["captured"] and len(m["captured"]) == m["views"] == 4
    assert len(list((out / "captures" / "train").glob("*.png"))) == 4
    for key in ("psnr_mean", "psnr_worst5", "ssim_mean", "ssim_worst5"):
        assert isinstance(m[key], float) and math.isfinite(m[key]), (key, m.get(key))
    assert all(math.isfinite(p) for p in m["psnr_per_view"]) and m["n_eval_views"] == 2
    assert m["completed"] is True and m["psnr_mean"] > 10 and 0 < m["ssim_mean"] <= 1
    assert f"PSNR {m['psnr_mean']:.2f} dB" in r.stdout
    print(f"flat card (TINY: 4 views, 32 px, 60 iterations): PSNR {m['psnr_mean']:.2f} dB "
          f"(per view {', '.join(f'{p:.2f}' for p in m['psnr_per_view'])}), SSIM {m['ssim_mean']:.4f}, "
          f"{m['gaussians']} Gaussians")
    from auto3r.core.assets.formats import read_ply
    asset = read_ply(out / "asset.ply")
    assert asset.means.shape == (m["gaussians"], 3) and m["gaussians"] > 0
    for name in ("means", "scales_log", "quats", "opacity_logit", "sh_dc", "sh_rest"):
        assert np.isfinite(getattr(asset, name)).all(), name


# --- in-process: run_scan with the command line's capture (api.open_target: real Cycles) ----

def _scan(card, store=None, resume=None, stop_after=None, **kw):
    """run_scan of ``card``; ``stop_after(pool, i, blind_so_far)``: cancel that capture."""
    from auto3r.auto3r_addon import api
    from auto3r.core.scan import CaptureCancelled, ScanConfig, run_scan
    config = ScanConfig(**{**SMALL, **kw})
    with api.open_target(config, str(card)) as (setup, capture):
        if resume is not None:
            from auto3r.core.scan import ScanSetup
            setup = ScanSetup.from_state(resume["setup"])

        def cap(pool, i):
            if stop_after is not None and stop_after(pool, i):
                raise CaptureCancelled()
            return capture(pool, i)
        return run_scan(config, copy.deepcopy(setup), cap, store=store, resume=resume)


def test_an_object_no_candidate_sees_is_refused_with_one_line(blender, tmp_path, one_torch_thread):
    # a card 300 units away covers a fraction of a pixel: every view is empty
    card = write_card(tmp_path / "card", *_plane(_pool()[0], [0.0, 1.0, 0.0]))
    res = _scan(card, distance=300.0, candidates=8)
    assert res.trainer is None and res.captured == [] and res.asset is None
    assert res.error.startswith("no candidate sees the object: the views from all 14 candidates are empty (camera "
                                "distance 300, object radius 0.6103); check that the object renders"), res.error
    assert "\n" not in res.error and "camera distance" in res.error.split(";")[-1]
    assert sorted(res.metrics["blind"]) == list(range(14))   # the plan's 6 views and the 8 candidates


def test_a_blind_pick_is_left_out_and_a_stopped_scan_resumes_to_the_same_choices(blender, tmp_path, one_torch_thread):
    from auto3r.core.scan.checkpoint import ScanStore
    # the card's plane holds cameras 0 (the plan's first) and 14 (a candidate) of the pool: the
    # first views start from 0 and skip it; the random policy's first pick (seed 0) is 14, which
    # sees nothing: the step picks again
    card = write_card(tmp_path / "card", *_plane(*_pool()[[0, 14]]))
    whole = _scan(card, policy="random")
    assert whole.error is None and not whole.cancelled
    assert whole.metrics["blind"] == [0, 14] and 0 not in whole.captured and 14 not in whole.captured
    assert len(whole.captured) == 6 and whole.steps[0]["blind"] == [14]
    assert [s.get("blind") for s in whole.steps[1:]] == [None] * 3
    assert whole.notes == ["2 candidates see nothing of the object (edge-on or outside the frame) and were skipped: "
                           "cand_000, cand_014"]

    # stop on the capture after the blind pick: the checkpoint records it, and the resumed scan
    # selects again from where the step was, identically
    seen = {"blind": False}

    def stop_after(pool, i):
        if seen["blind"]:
            return True
        seen["blind"] = pool.value == "cand" and i == 14
        return False
    (tmp_path / "out").mkdir()
    store = ScanStore(tmp_path / "out")
    part = _scan(card, store=store, stop_after=stop_after, policy="random")
    assert part.cancelled and len(part.captured) == 2
    st = store.load()
    assert st["blind"] == [[0, -1], [14, 0]] and st["next_add"] == 0
    done = _scan(card, store=store, resume=st, policy="random")
    assert done.captured == whole.captured and done.metrics["blind"] == [0, 14]
    choices = [[(s["selected"], s.get("blind")) for s in r.steps] for r in (whole, done)]
    assert choices[0] == choices[1]
    assert done.notes == whole.notes
    a, b = whole.asset, done.asset
    for name in ("means", "scales_log", "opacity_logit", "sh_dc", "sh_rest"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert done.metrics["psnr_mean"] == whole.metrics["psnr_mean"]


def test_fixed_mode_skips_the_views_that_see_nothing(blender, tmp_path, one_torch_thread):
    card = write_card(tmp_path / "card", *_plane(*VP.candidate_directions(8)[[0, 5]]))
    res = _scan(card, mode="fixed", views=8)
    assert res.error is None and res.metrics["blind"] == [0, 5] and res.captured == [1, 2, 3, 4, 6, 7]
    assert res.metrics["views"] == 6 and len(res.trainer.views) == 6
    assert res.notes == ["2 views see nothing of the object (edge-on or outside the frame) and were skipped: "
                         "cand_000, cand_005"]


def test_held_out_views_that_see_nothing_keep_the_metrics_finite(blender, tmp_path, one_torch_thread):
    from auto3r.core.assets.captures import View
    from auto3r.core.cameras import look_at
    from auto3r.core.scan.evaluation import PSNR_CEILING, evaluate
    # held-out view 0 sees the card edge-on (the test lattice is turned against the pool)
    card = write_card(tmp_path / "card", *_plane(VP.test_directions(2, "sphere", _pool())[0], [0.0, 0.0, 1.0]))
    res = _scan(card)
    assert res.error is None and res.test_views[0].alpha.max() < 0.5 <= res.test_views[1].alpha.max()
    assert all(math.isfinite(p) for p in res.metrics["psnr_per_view"] + res.metrics["ssim_per_view"])
    assert math.isfinite(res.metrics["psnr_mean"]) and res.metrics["psnr_mean"] <= PSNR_CEILING
    note = "1 held-out view sees nothing of the object (edge-on or outside the frame): eval_000;"
    assert any(n.startswith(note) for n in res.notes), res.notes
    print(f"held-out PSNR per view (eval_000 edge-on): {res.metrics['psnr_per_view']}")
    # a view of the background alone that no Gaussian reaches renders exactly the background: an
    # infinite PSNR, which counts as the ceiling (8-bit quantisation noise)
    cam = res.test_views[0].camera
    away = replace(cam, c2w=look_at(2 * cam.center, 3 * cam.center))   # looking away from the object
    empty = View(away, np.zeros((cam.height, cam.width, 3), np.float32), np.zeros((cam.height, cam.width), np.float32),
                 np.zeros((cam.height, cam.width), np.float32), "away")
    assert np.array_equal(res.trainer.render_image(away), empty.composite(res.trainer.config.background))
    m, _ = evaluate(res.trainer, [empty, res.test_views[1]])
    assert m["psnr_per_view"][0] == PSNR_CEILING and math.isfinite(m["psnr_mean"])
    assert m["ssim_per_view"][0] == pytest.approx(1.0)
