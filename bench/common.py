"""What the benchmarks share: presets, objects, pool capture, pooled scans, oracles, true error.

Benchmarks import this module (the script's folder is on ``sys.path``); no benchmark imports
another. Scans go through the library's ``ScanConfig`` / ``ScanSetup`` / ``run_scan``.
"""
from __future__ import annotations

from dataclasses import dataclass
import json
import os
import shutil
from pathlib import Path
import sys
import time

import numpy as np

from auto3r.core import threads

threads.configure()  # as every front end: passive OpenMP waits, before torch / numba load

import research_policies  # noqa: E402

research_policies.register_all()  # the research variants by name: auto3r-seen, auto3r-gain, ...

PRESETS = {
    # CPU, minutes: 64 px, 64 candidates, 32 test views
    "quick": dict(resolution=64, candidates=64, test_views=32, iterations=2000, samples=16,
                  initial_views=4, final_views=20),
    # between the two: the default scan's 128 px, twice the candidates, 1.5x the training
    "standard": dict(resolution=128, candidates=128, test_views=32, iterations=3000, samples=32,
                     initial_views=4, final_views=20),
    # the paper's protocol (a bigger machine): 256 candidates, 256 test views, 30k iterations
    "full": dict(resolution=128, candidates=256, test_views=256, iterations=30000, samples=32,
                 initial_views=4, final_views=20),
}
PYBULLET_OBJECTS = {"duck": "duck.obj", "bunny": "bunny.obj", "teddy": "teddy2_VHACD_CHs.obj",
                    "torus": "torus/torus_textured.obj"}


# the robot layout's table: the objects scaled to 12 cm (the Piper's workspace), fewer views (its
# reachable pool is small)
ROBOT = {"layout": "robot", "object_size": 0.12, "final_views": 12}
# extra rows on the robot layout: NAME+VARIANT runs policy NAME with these settings
ROBOT_VARIANTS = {"travel": {"travel": 2.0}, "path": {"path_frames": 3}, "time": {},
                  "path6": {"path_frames": 3, "path_candidates": 6}, "time6": {}}


def preset_config(preset: dict, seed: int = 0, policy: str = "auto3r", **settings):
    """The benchmark preset as the library's ScanConfig (``settings``: more ScanConfig fields)."""
    from auto3r.core.scan import ScanConfig
    extra = {k: preset[k] for k in ("layout", "object_size") if k in preset}
    settings.setdefault("mode", "active")   # the policies' runs select (the product's auto would not here)
    base = dict(resolution=preset["resolution"], candidates=preset["candidates"], eval_views=preset["test_views"],
                iterations=preset["iterations"], samples=preset["samples"], initial_views=preset["initial_views"],
                views=preset["final_views"], seed=seed, policy=policy)
    return ScanConfig(**{**base, **extra, **settings})   # settings (--scan-opt) override the preset's


# the scan states bench/uq_correlation.py and uq_pixel_mean.py score: (training views, iterations)
CORRELATION_STAGES = [(4, 300), (4, 1000), (8, 1000), (12, 1000)]
HOLDOUT_DIR = Path("out/holdout")  # bench/holdout_objects.py's objects (never trained on)
HOLDOUT_OBJECTS = ("mug", "bowl", "vase", "chair", "knot", "crate", "gear", "globe")
HELDOUT2_DIR = Path("out/heldout2")  # bench/heldout_meshes.py's real meshes (final tables; never tuned on)
HELDOUT2_OBJECTS = ("armadillo", "engine", "camel", "spider", "airplane")
# --objects groups
OBJECT_GROUPS = {"dev": ("suzanne", "duck", "bunny"), "holdout": HOLDOUT_OBJECTS, "heldout2": HELDOUT2_OBJECTS}


def expand_objects(spec: str) -> list[str]:
    """'suzanne,holdout' -> ['suzanne', 'mug', 'bowl', ...] (groups: dev, holdout, heldout2)."""
    out = []
    for o in (x for x in spec.split(",") if x):
        out += list(OBJECT_GROUPS.get(o, (o,)))
    return out


def parse_seeds(text: str) -> list[int]:
    """'0-3,7' -> [0, 1, 2, 3, 7]."""
    seeds = []
    try:
        for part in filter(None, text.split(",")):
            a, sep, b = part.partition("-")
            seeds += list(range(int(a), int(b) + 1)) if sep else [int(a)]
    except ValueError:
        raise SystemExit(f"--seeds {text!r}: expected numbers and ranges, e.g. 0-29 or 0,3,10-19")
    if not seeds:
        raise SystemExit("--seeds: no seed given")
    return seeds


def resolve_object(name: str) -> str:
    if name == "suzanne" or os.path.exists(name):
        return name
    for label, names, folder, script in (("held-out", HOLDOUT_OBJECTS, HOLDOUT_DIR, "holdout_objects.py"),
                                         ("heldout2", HELDOUT2_OBJECTS, HELDOUT2_DIR, "heldout_meshes.py")):
        if name in names:
            path = folder / f"{name}.blend"
            if not path.exists():
                raise SystemExit(f"{label} object {name!r} is not built: run "
                                 f"'.venv/bin/python bench/{script} --out {folder}' first")
            return str(path)
    if name in PYBULLET_OBJECTS:
        try:
            import pybullet_data
        except ImportError:
            raise SystemExit(f"object {name!r} comes from pybullet_data: install it with "
                             f"'.venv/bin/pip install pybullet==3.2.7' (benchmarks only)")
        return os.path.join(pybullet_data.getDataPath(), PYBULLET_OBJECTS[name])
    raise SystemExit(f"unknown object {name!r}: use suzanne, a mesh path, or one of {sorted(PYBULLET_OBJECTS)}")


def object_tag(name: str) -> str:
    return Path(name).stem if name != "suzanne" else name


@dataclass
class Pools:
    """An object's rendered candidate, test and validation pools (as stored: 8-bit PNG) and its
    ScanSetup. ``cands`` / ``tests`` are in the scan frame (as a trainer sees them); ``capture``
    replays the stored (world) views, as a renderer would deliver them to run_scan."""
    cands: list
    tests: list
    meta: dict
    setup: object
    world: dict

    def capture(self, pool, i: int):
        return self.world[pool.value][i]


def capture_pools(name: str, preset: dict, cache: Path) -> Pools:
    """Render (once) the candidate, test and validation pools of one object; cached as image
    sets. A cache from before the validation views gets them rendered beside it, one from before
    the turned test lattice (core/viewpoints.py TEST_LATTICE) its test and validation views anew."""
    from auto3r.core.assets.captures import save_views
    from auto3r.core.fileio import atomic_write_text
    from auto3r.core.scan import Pool
    from auto3r.core.viewpoints import TEST_LATTICE
    meta_path = cache / "meta.json"
    config = preset_config(preset)
    plan = config.plan_size     # the product's pool starts with the plan: the pools hold the candidates only
    old = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    fresh = old.get("preset") != preset or old.get("candidates", preset["candidates"]) != preset["candidates"]
    held = fresh or old.get("test_lattice", 1) != TEST_LATTICE   # the test views (and so the validation ones)
    want_val = config.validation_count and (held or not (cache / "validation").is_dir())
    if held or want_val:
        from auto3r.auto3r_addon import api
        t0 = time.perf_counter()
        with api.open_target(config, resolve_object(name)) as (setup, capture):
            if fresh:
                save_views([capture(Pool.CANDIDATE, i) for i in range(plan, len(setup.candidates))],
                           cache / "candidates")
            sets = [(Pool.TEST, len(setup.test_cameras), "test")] if held else []
            for pool, n, folder in sets + [(Pool.VALIDATION, len(setup.validation_cameras), "validation")]:
                shutil.rmtree(cache / folder, ignore_errors=True)   # stale (placed by the old tests) or absent
                if n:   # each set whole or not at all
                    save_views([capture(pool, i) for i in range(n)], cache / f"{folder}.tmp")
                    os.replace(cache / f"{folder}.tmp", cache / folder)
        meta = {} if fresh else old
        meta = {**meta, "preset": preset, **setup.summary(), "candidates": len(setup.candidates) - plan,
                "test_lattice": TEST_LATTICE,
                "capture_seconds": meta.get("capture_seconds", 0.0) + time.perf_counter() - t0,
                "object": resolve_object(name), "object_name": name}
        atomic_write_text(meta_path, json.dumps(meta, indent=1))
    # every run sees the pools as stored (8-bit PNG), also the runs of the call that rendered them
    return load_pools(cache)


def load_pools(cache: Path) -> Pools:
    from auto3r.core.assets.captures import load_views
    from auto3r.core.scan import ScanSetup
    meta = json.loads((cache / "meta.json").read_text())
    cands, tests = load_views(cache / "candidates"), load_views(cache / "test")
    vals = load_views(cache / "validation") if (cache / "validation").is_dir() else []
    setup = ScanSetup.from_summary(meta, [v.camera for v in cands], [v.camera for v in tests],
                                   [v.camera for v in vals])
    local = setup.frame.view_to_local
    return Pools([local(v) for v in cands], [local(v) for v in tests], meta, setup,
                 {"cand": cands, "eval": tests, "val": vals})


def run_pooled(pools: Pools, preset: dict, seed: int, policy, plan=(), **settings):
    """One active scan on the pools (a candidate is "captured" when selected); a ScanResult.
    ``plan``: the product's plan (lattice_views of the budget, world views) put before the
    candidates as the product's pool has it (ScanConfig.plan_size); ``captured`` then indexes
    plan + candidates. Robot path mode's frames along the moves are rendered live (in no pool)."""
    import copy
    from auto3r.core.scan import Pool, run_scan
    from auto3r.core.scan.policies import available_policies
    name = policy.name if policy.name in available_policies() else "random"
    config = preset_config(preset, seed, name, **settings)
    setup = copy.copy(pools.setup)
    setup.path_cameras = []
    m = len(plan)
    setup.candidates = [setup.frame.view_to_local(v).camera for v in plan] + list(setup.candidates)
    if m and (m != config.plan_size or len(setup.candidates) != config.pool_size):  # else no plan in the loop
        raise ValueError(f"a pool of {m} plan views and {len(pools.cands)} candidates is not the product's "
                         f"({config.plan_size} and {config.candidates}): render the pools anew (another --out)")

    def pooled(pool, i):
        if pool is Pool.CANDIDATE:
            return plan[i] if i < m else pools.capture(pool, i - m)
        return pools.capture(pool, i)
    if not settings.get("path_frames"):
        return run_scan(config, setup, pooled, policy=policy)
    from auto3r.auto3r_addon import api
    with api.open_target(config, resolve_object(pools.meta["object_name"])) as (_, live):
        def capture(pool, i):
            if pool is Pool.PATH:
                return live.stage.capture(setup.world_camera(pool, i), f"path_{i:03d}")
            return pooled(pool, i)
        return run_scan(config, setup, capture, policy=policy)


FIXED = "fixed"   # the planned scan a selection must beat: no policy, the views from the start


def run_fixed(pools: Pools, preset: dict, seed: int, **settings):
    """Fixed mode on the pools (the baseline every active scan must beat): the preset's
    ``final_views`` candidates in farthest-point order from the scan's first view (a well-spread
    set of the candidates; the product's fixed mode places a lattice of its own: run_fixed_lattice),
    trained from the start for the same iterations."""
    import copy
    from dataclasses import replace
    from auto3r.core.scan import Pool, run_scan
    from auto3r.core.scan.config import ScanMode
    from auto3r.core.scan.loop import first_view
    from auto3r.core.viewpoints import farthest_point_order
    config = replace(preset_config(preset, seed, **settings), mode=ScanMode.FIXED)
    first = first_view(config, len(pools.cands))           # the active scan's first view, same seed
    order = farthest_point_order(np.stack([v.camera.center for v in pools.cands]), first=first, k=config.views)
    setup = copy.copy(pools.setup)
    setup.candidates, setup.path_cameras = [pools.setup.candidates[i] for i in order], []
    if setup.robot is not None:     # the arm's pose of each kept view (the scan tours them itself)
        setup.robot = replace(setup.robot, joints=setup.robot.joints[order])
    res = run_scan(config, setup, lambda pool, i: pools.capture(pool, order[i] if pool is Pool.CANDIDATE else i))
    res.captured[:] = [order[i] for i in res.captured]       # pool indices, as an active run records them
    return res


LATTICE = "fixed-lattice"   # fixed mode's own cameras: a Fibonacci lattice of exactly the N views


def lattice_views(name: str, preset: dict, cache: Path, n: int, test_dirs: np.ndarray) -> list:
    """The cameras the product's fixed mode places for ``n`` views (a lattice of their own, not
    a subset of the candidate pool), rendered once into ``cache/lattice{n}`` (world views). The
    pools' test views were turned to read fair against the candidates, not against this lattice:
    it is turned about z (any turn is the same lattice) to the first of VP.LATTICE_TURNS turns
    whose test views' mean angle to it is within 2 % of a random direction's (at 40 views the
    unturned one reads 12 % near, which would flatter it)."""
    from dataclasses import replace
    from auto3r.core import viewpoints as VP
    from auto3r.core.assets.captures import load_views, save_views
    from auto3r.core.scan import Pool
    from auto3r.core.scan.config import ScanMode
    hemi = preset.get("layout", "sphere") == "hemisphere"
    uniform = VP.fibonacci_directions(3000, hemisphere=hemi, rotation=0.123)
    turns = np.arange(VP.LATTICE_TURNS) * (2 * np.pi / VP.LATTICE_TURNS)
    biases = []
    for t in turns:   # fibonacci_directions' rotation is the turn about z
        d = VP.fibonacci_directions(n, hemisphere=hemi, rotation=t)
        biases.append(abs(VP.nearest_degrees(test_dirs, d).mean() / VP.nearest_degrees(uniform, d).mean() - 1))
    k = next((k for k, b in enumerate(biases) if b < 0.02), int(np.argmin(biases)))
    folder = cache / (f"lattice{n}" if k == 0 else f"lattice{n}_turn{k}")
    if not folder.is_dir():
        from auto3r.auto3r_addon import api
        config = replace(preset_config({**preset, "final_views": n}), mode=ScanMode.FIXED)
        with api.open_target(config, resolve_object(name)) as (setup, capture):
            setup.candidates = [replace(c, c2w=_rot_z(turns[k]) @ c.c2w) for c in setup.candidates]
            save_views([capture(Pool.CANDIDATE, i) for i in range(n)], folder.with_name(folder.name + ".tmp"))
        os.replace(folder.with_name(folder.name + ".tmp"), folder)
    return load_views(folder)


def test_directions(pools: Pools) -> np.ndarray:
    """The pools' test views as unit directions from the object's centre (the scan frame)."""
    from auto3r.core.scan.policies.auto3r import unit_dirs
    return unit_dirs([cam.center for cam in pools.setup.test_cameras], pools.setup.center)


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], np.float64)


def run_fixed_lattice(pools: Pools, lattice: list, preset: dict, seed: int, **settings):
    """Fixed mode as a user runs it: trained on ``lattice`` (lattice_views) from the start, judged
    on the pools' test views like every other row. ``captured`` holds lattice indices."""
    import copy
    from dataclasses import replace
    from auto3r.core.scan import Pool, run_scan
    from auto3r.core.scan.config import ScanMode
    if pools.setup.robot is not None:
        raise SystemExit(f"{LATTICE} is for the sphere and hemisphere: the robot's fixed mode is the tour ({FIXED})")
    config = replace(preset_config(preset, seed, **settings), mode=ScanMode.FIXED)
    setup = copy.copy(pools.setup)
    setup.candidates = [setup.frame.view_to_local(v).camera for v in lattice]
    setup.path_cameras = []
    return run_scan(config, setup, lambda pool, i: lattice[i] if pool is Pool.CANDIDATE else pools.capture(pool, i))


def view_errors(trainer, views, indices) -> np.ndarray:
    """True error (1 - SSIM) of the trainer's render of each ``views[i]``."""
    from auto3r.core.metrics import view_error
    return np.array([view_error(trainer.render_image(views[i].camera), views[i]) for i in indices])


def trained_state(pools: Pools, k: int, iterations: int, seed: int = 0, budget: int | None = None):
    """(trainer, training indices, available indices): 3DGS on the first ``k`` farthest-point
    candidates, ``iterations`` steps of a ``budget``-iteration schedule (default: the steps)."""
    from auto3r.core.viewpoints import farthest_point_order
    from auto3r.core.training.trainer import Trainer, TrainConfig
    order = farthest_point_order(np.stack([v.camera.center for v in pools.cands]), first=0, k=k)
    s = pools.setup
    tr = Trainer(TrainConfig(iterations=budget or iterations, seed=seed), s.box_min, s.box_max, s.extent,
                 [pools.cands[i] for i in order])
    tr.train(iterations)
    avail = np.array([i for i in range(len(pools.cands)) if i not in set(order)])
    return tr, order, avail


def context(pools: Pools, trainer, captured, avail, seed: int = 0):
    from auto3r.core.scan.policies import SelectionContext
    return SelectionContext(trainer, [v.camera for v in pools.cands], avail, list(captured), trainer.step, 0,
                            np.random.default_rng(seed), pools.setup.center, radius=float(pools.setup.radius))


class OracleError:
    """Diagnostic only (never in the product): the candidate whose CURRENT render is worst against
    its ground truth (1 - SSIM). The upper bound of any "pick the most uncertain view" policy
    with a perfect uncertainty model, e.g. Auto3R's."""
    name = "oracle-error"

    def __init__(self, cands):
        self.cands = cands

    def score(self, ctx):
        return view_errors(ctx.trainer, self.cands, ctx.available)


class OracleErrorSpaced(OracleError):
    """Diagnostic only: the oracle's true error times the auto3r policy's view-spacing factor, the
    upper bound of the shipped auto3r policy (same spacing, perfect uncertainty model)."""
    name = "oracle-error-spaced"

    def score(self, ctx):
        return self.spaced(ctx, super().score(ctx))

    def spaced(self, ctx, s):
        """``s`` (one score per available candidate) times the auto3r policy's spacing factor."""
        from auto3r.core.scan.policies.auto3r import SPACING_DEG, spacing
        cands = self.cands
        return s * spacing([cands[j].camera.center for j in ctx.available],
                           [cands[j].camera.center for j in ctx.captured], ctx.center, SPACING_DEG)


class OracleErrorCover(OracleErrorSpaced):
    """Diagnostic only: the spaced oracle restricted to the auto3r policy's cover set (cover_frac
    0.8: candidates at least 0.8 of the farthest one's angle from the captured views), the upper
    bound of ``auto3r --auto3r-opt cover_frac=0.8``."""
    name = "oracle-error-cover"
    frac = 0.8

    def score(self, ctx):
        from research_policies import cover_set
        keep = cover_set([self.cands[j].camera.center for j in ctx.available],
                         [self.cands[j].camera.center for j in ctx.captured], ctx.center, self.frac)
        avail = list(ctx.available)
        s = np.zeros(len(avail))          # only the cover set is rendered and scored
        s[keep] = view_errors(ctx.trainer, self.cands, [avail[k] for k in keep])
        return self.spaced(ctx, s)


class OracleErrorSpread(OracleErrorSpaced):
    """Diagnostic only: the true error summed over each candidate's neighbours (the
    ``auto3r-spread`` policy's kernel, 20 deg), spaced: its upper bound."""
    name = "oracle-error-spread"
    sigma = 20.0

    def score(self, ctx):
        from research_policies import spread
        cen = [self.cands[j].camera.center for j in ctx.available]
        return self.spaced(ctx, spread(cen, view_errors(ctx.trainer, self.cands, ctx.available), ctx.center, self.sigma))


class OracleErrorGain(OracleError):
    """Diagnostic only: the ``auto3r-gain`` score (new coverage weighted by log(1 + e / median e),
    20 deg) with the true error e: its upper bound."""
    name = "oracle-error-gain"
    sigma = 20.0

    def score(self, ctx):
        from research_policies import gain
        return gain([self.cands[j].camera.center for j in ctx.available],
                    [self.cands[j].camera.center for j in ctx.captured], super().score(ctx), ctx.center, self.sigma)


ORACLES = {c.name: c for c in (OracleError, OracleErrorSpaced, OracleErrorCover, OracleErrorSpread, OracleErrorGain)}


def parse_scan_opts(pairs) -> dict:
    """``--scan-opt KEY=VALUE`` ScanConfig settings (true/false, numbers, else strings), checked by
    ScanConfig.validate (a bad one exits with its readable line)."""
    opts = {}
    for kv in pairs:
        k, _, v = kv.partition("=")
        opts[k] = {"true": True, "false": False}.get(v.lower(), v)
        if isinstance(opts[k], str):
            try:
                opts[k] = float(v) if "." in v else int(v)
            except ValueError:
                pass
    if opts:
        from auto3r.core.scan import ScanConfig
        try:   # plan=0 (bench/active.py): the active rows' pool without the plan, as before 2026-12-25
            ScanConfig(**{k: v for k, v in opts.items() if k != "plan"}).validate()
        except (TypeError, ValueError) as e:
            raise SystemExit(f"--scan-opt: {e}")
    return opts


def parse_auto3r_opts(pairs) -> dict:
    """``--auto3r-opt KEY=NUMBER`` values as a dict (a bad one exits with a readable line)."""
    opts = {}
    for kv in pairs:
        k, _, v = kv.partition("=")
        try:
            opts[k] = float(v)
        except ValueError:
            raise SystemExit(f"--auto3r-opt {kv!r}: expected KEY=NUMBER, e.g. spacing_deg=30")
    return opts


def policy_kwargs(policy: str, weights=None, **opts) -> dict:
    """Keyword arguments of get_policy: weights and options go to the auto3r policies only."""
    if not policy.startswith("auto3r"):
        return {}
    return {**({"weights": weights} if weights else {}), **opts}


def make_policy(policy: str, cands, weights=None, **opts):
    from auto3r.core.scan.policies import get_policy
    if policy in ORACLES:
        return ORACLES[policy](cands)
    return get_policy(policy, **policy_kwargs(policy, weights, **opts))


def render_asset(asset, camera) -> np.ndarray:
    """An asset (GaussianAsset) drawn by the rasterizer at ``camera`` over white, (H, W, 3) in [0, 1]."""
    import torch
    from auto3r.core.render import render
    from auto3r.core.training.gaussians import Gaussians
    g = Gaussians.from_asset(asset)
    with torch.no_grad():
        r = render(g.means, g.quats, g.scales, g.opacities, camera, sh=g.sh, sh_degree=asset.sh_degree,
                   background=(1, 1, 1))
    return r.color.clamp(0, 1).numpy()


def score_asset(asset_path, views, lpips: bool = True) -> dict:
    """PSNR, SSIM and (``lpips``) LPIPS-Alex of an asset file against held-out ``views`` (their
    cameras and images: e.g. another scan's captures/eval), means over the views."""
    from auto3r.core.assets.formats import read_ply
    from auto3r.core.metrics import psnr, ssim
    a = read_ply(asset_path)
    rows = []
    for v in views:
        img, gt = render_asset(a, v.camera), v.composite((1, 1, 1))
        row = [psnr(img, gt), ssim(img, gt)]
        if lpips:
            import perceptual
            row.append(perceptual.lpips(img, gt))
        rows.append(row)
    m = np.mean(rows, 0)
    return {"psnr_mean": float(m[0]), "ssim_mean": float(m[1]), **({"lpips_mean": float(m[2])} if lpips else {}),
            "views": len(views), "resolution": int(views[0].camera.width)}


def write_json(path, obj) -> Path:
    from auto3r.core.fileio import atomic_write_text
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_text(path, json.dumps(obj, indent=1))


def finish(code: int = 0):
    """Leave without the bpy module's interpreter shutdown (it can crash there)."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
