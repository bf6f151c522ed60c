"""The renderer: numba CPU path (Backend.CPU, float32 kernels) against the plain-torch reference
(Backend.TORCH) evaluated in float64 and differentiated by autograd, kernel by kernel and end to
end, plus edge cases, determinism and the means2d gradient densification relies on.

Every scene is drawn in float32 and then widened to float64, so both paths see the same numbers
and the differences measured are those of the float32 kernels alone.
"""
from __future__ import annotations

import functools
import math

import numba
import numpy as np
import pytest
import torch

from auto3r.core.render import project_cpu
from auto3r.core.cameras import Camera, look_at
from auto3r.core.render.raster_cpu import ALPHA_MAX
from auto3r.core.render import Backend, eval_sh, project_torch, render

EYE = (0.0, -4.0, 0.6)
FOV = 50.0
BG = (0.2, 0.5, 0.9)


def make_camera(w: int, h: int, eye=EYE, fov=FOV) -> Camera:
    return Camera.from_fov(look_at(eye, (0.0, 0.0, 0.0)), w, h, fov)


def _t(x) -> torch.Tensor:
    """float32-representable float64 tensor."""
    return torch.tensor(np.asarray(x, dtype=np.float32), dtype=torch.float64)


def make_scene(n: int, seed: int, sh_degree: int | None, scale_range=None, sh_k: int = 16) -> dict:
    """Random Gaussians in a cube around the origin (the camera looks at it from ~4 units).
    sh_degree None: direct colours; else ``sh`` (N, sh_k, 3)."""
    g = np.random.default_rng(seed)
    if n == 1:
        means = g.uniform(-0.2, 0.2, (1, 3))
        lo, hi = scale_range or (0.1, 0.5)
    else:
        means = g.uniform(-1.2, 1.2, (n, 3))
        lo, hi = scale_range or ((0.03, 0.3) if n <= 100 else (0.01, 0.08))
    d = dict(means=means, quats=g.normal(size=(n, 4)),
             scales=np.exp(g.uniform(math.log(lo), math.log(hi), (n, 3))),
             opacities=g.uniform(0.02, 0.99, n))
    if sh_degree is None:
        d["colors"] = g.uniform(0.0, 1.0, (n, 3))
    else:
        d["sh"] = g.normal(0.0, 0.4, (n, sh_k, 3))  # some colours clamp at 0: exercises that branch
    return {k: _t(v) for k, v in d.items()}


def loss_weights(h: int, w: int, seed: int):
    g = torch.Generator().manual_seed(1000 + seed)
    return (torch.randn(h, w, 3, generator=g, dtype=torch.float64),
            0.2 * torch.randn(h, w, generator=g, dtype=torch.float64),
            torch.randn(h, w, generator=g, dtype=torch.float64))


def run(scene: dict, cam: Camera, backend: Backend, sh_degree: int | None = 0, weights=None,
        **kw):
    """Render with fresh leaf copies of ``scene``; if ``weights``, backprop the weighted loss.
    Returns (RenderResult, {name: grad})."""
    p = {k: v.detach().clone().requires_grad_(weights is not None) for k, v in scene.items()}
    extra = dict(colors=p["colors"]) if "colors" in p else dict(sh=p["sh"], sh_degree=sh_degree)
    r = render(p["means"], p["quats"], p["scales"], p["opacities"], cam, background=BG,
               backend=backend, **extra, **kw)
    grads = {}
    if weights is not None:
        wc, wd, wa = weights
        loss = (r.color * wc).sum() + (r.depth * wd).sum() + (r.alpha * wa).sum()
        loss.backward()
        grads = {k: (v.grad if v.grad is not None else torch.zeros_like(v)) for k, v in p.items()}
    return r, grads


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    """||a - b|| / ||b|| (absolute when b is ~0)."""
    d = (a - b).norm().item()
    nb_ = b.norm().item()
    return d / nb_ if nb_ > 1e-12 else d


def assert_images_close(rc, rr, depth_scale: float):
    """Forward agreement of the float32 kernel with the float64 reference.

    Almost everywhere the difference is float32 rounding (~1e-7 .. 1e-6), hence the tight mean
    bound. A single pixel may legitimately differ by more: a Gaussian whose alpha sits within
    float32 rounding of the 1/255 cut-off, or whose Mahalanobis power sits at the 3-sigma cut-off
    (a jump of up to 0.99 * exp(-4.5) ~ 0.011 in alpha), or a pixel whose transmittance crosses
    1e-4 (stop), can be kept by one precision and dropped by the other. So the bound is robust:
    at most 0.1% of the pixels (and at least one) may exceed 1e-4 -- the spirit of "99.9th
    percentile < 1e-4", but meaningful for 32x24 images too -- and even those stay below
    2e-2 (the largest such jump with colours ~1). Depth differences scale with depth itself.
    """
    for name, scale in (("color", 1.0), ("depth", depth_scale), ("alpha", 1.0)):
        a, b = getattr(rc, name), getattr(rr, name)
        assert a.shape == b.shape and a.dtype == b.dtype == torch.float64, name
        d = (a - b).abs() / scale
        if d.dim() == 3:
            d = d.amax(-1)  # per pixel
        npix = d.numel()
        assert torch.isfinite(d).all(), name
        assert d.mean().item() < 1e-5, (name, d.mean().item())
        n_off = int((d > 1e-4).sum())
        assert n_off <= max(1, npix // 1000), (name, n_off, npix)
        assert d.max().item() < 2e-2, (name, d.max().item())


# ------------------------------------------------------------------------------------------
# end to end: CPU kernels vs the float64 torch reference
# ------------------------------------------------------------------------------------------

# (N, width, height, sh degree or None for direct colours, seed, scale range)
CASES = [
    (1, 32, 24, 0, 0, None),
    (1, 64, 64, None, 1, None),
    (1, 64, 64, 3, 2, (0.3, 1.0)),
    (50, 32, 24, 1, 3, None),
    (50, 64, 64, 3, 4, None),
    (50, 40, 72, 2, 5, None),          # tall
    (50, 64, 64, None, 6, None),
    (2000, 64, 64, 3, 7, None),
    (2000, 96, 40, None, 8, None),     # wide
    (2000, 32, 24, 2, 9, None),        # dense: many pixels reach the T < 1e-4 stop
    (2000, 64, 64, 1, 10, (0.03, 0.12)),  # dense and saturated
    (400, 37, 29, 2, 12, (0.005, 0.5)),   # all vector shapes (4x2 blocks, rows, narrowed spans), ragged tiles
]
CASE_IDS = [f"n{c[0]}-{c[1]}x{c[2]}-{'rgb' if c[3] is None else f'sh{c[3]}'}-s{c[4]}" for c in CASES]


@functools.lru_cache(maxsize=None)
def _case_results(case):
    n, w, h, deg, seed, srange = case
    # exact (deg+1)^2 coefficients on odd seeds, 16 on even ones
    scene = make_scene(n, seed, deg, srange, sh_k=16 if seed % 2 == 0 or deg is None else (deg + 1) ** 2)
    cam = make_camera(w, h)
    weights = loss_weights(h, w, seed)
    cpu = run(scene, cam, Backend.CPU, deg, weights)
    ref = run(scene, cam, Backend.TORCH, deg, weights)
    return scene, cam, cpu, ref


@pytest.mark.parametrize("case", CASES, ids=CASE_IDS)
def test_forward_matches_reference(case):
    scene, cam, (rc, _), (rr, _) = _case_results(case)
    assert torch.equal(rc.radii, rr.radii)
    assert rc.visible.any()
    assert_images_close(rc, rr, depth_scale=float(np.linalg.norm(EYE)) + 2.0)
    vis = rc.visible
    assert torch.allclose(rc.means2d[vis], rr.means2d[vis], rtol=1e-5, atol=1e-4)
    assert torch.allclose(rc.conics[vis], rr.conics[vis], rtol=1e-4, atol=1e-6)
    # composited over the background: untouched pixels are exactly the background
    empty = rc.alpha == 0
    if empty.any():
        assert torch.equal(rc.color[empty], torch.tensor(BG, dtype=torch.float64).expand(int(empty.sum()), 3))


@pytest.mark.parametrize("case", CASES, ids=CASE_IDS)
def test_backward_matches_reference(case):
    scene, cam, (_, gc), (_, gr) = _case_results(case)
    assert set(gc) == set(scene)
    for k in scene:
        assert gc[k].shape == scene[k].shape and torch.isfinite(gc[k]).all(), k
        assert gr[k].norm() > 0, k
        assert rel_err(gc[k], gr[k]) < 1e-3, (k, rel_err(gc[k], gr[k]))


@pytest.mark.parametrize("deg,wrt_means", [(0, True), (2, False)])
def test_torch_reference_gradcheck(deg, wrt_means):
    """Autograd through the reference itself is right (so it can be trusted as the oracle).

    The SH viewing direction is deliberately not differentiated (``dirs`` is detached, as in
    the CPU kernel), so with degree > 0 the numerical Jacobian w.r.t. the means would differ
    by design: that case checks the other inputs only."""
    scene = make_scene(3, 11, deg, (0.2, 0.5), sh_k=(deg + 1) ** 2)
    cam = make_camera(6, 5)
    keys = ("means", "quats", "scales", "opacities", "sh")
    inputs = tuple(scene[k].clone().requires_grad_(k != "means" or wrt_means) for k in keys)

    def f(m, q, s, o, sh):
        r = render(m, q, s, o, cam, sh=sh, sh_degree=deg, background=BG, backend=Backend.TORCH)
        return r.color, r.depth, r.alpha

    assert (f(*inputs)[2] > 0.05).any()
    # full Jacobians for degree 0; degree 2 (more inputs) in fast mode: random projections
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5, rtol=1e-3, fast_mode=deg > 0)


def _smooth_scene(seed: int, deg: int | None):
    """Three large semi-transparent Gaussians whose cut-off ellipses lie far outside a small
    image: every output is a smooth function of every parameter (no pixel near a threshold)."""
    g = np.random.default_rng(seed)
    d = dict(means=g.uniform(-0.2, 0.2, (3, 3)), quats=g.normal(size=(3, 4)),
             scales=g.uniform(2.5, 3.5, (3, 3)), opacities=g.uniform(0.3, 0.6, 3))
    if deg is None:
        d["colors"] = g.uniform(0.2, 0.9, (3, 3))
    else:
        sh = g.normal(0.0, 0.1, (3, 16, 3))
        sh[:, 0] = g.uniform(0.5, 1.5, (3, 3))  # colours stay well above the clamp at 0
        d["sh"] = sh
    return {k: _t(v) for k, v in d.items()}


@pytest.mark.parametrize("deg", [None, 2])
def test_cpu_finite_differences(deg):
    """Directional central differences of the float32 CPU path match its hand-written backward."""
    scene = _smooth_scene(12, deg)
    cam = make_camera(16, 12)
    weights = loss_weights(12, 16, 12)

    def loss(sc):
        r, _ = run(sc, cam, Backend.CPU, deg)
        wc, wd, wa = weights
        return ((r.color * wc).sum() + (r.depth * wd).sum() + (r.alpha * wa).sum()).item()

    r, grads = run(scene, cam, Backend.CPU, deg, weights)
    assert (r.alpha > 0.3).all()
    g = torch.Generator().manual_seed(5)
    h = 1e-3
    for k in scene:
        if k == "means" and deg is not None:
            continue  # the SH viewing direction is deliberately not differentiated
        v = torch.randn(scene[k].shape, generator=g, dtype=torch.float64)
        v /= v.norm()
        plus = dict(scene, **{k: scene[k] + h * v})
        minus = dict(scene, **{k: scene[k] - h * v})
        fd = (loss(plus) - loss(minus)) / (2 * h)
        an = (grads[k] * v).sum().item()
        assert abs(fd - an) <= 1e-2 * abs(an) + 2e-3, (k, fd, an)


# ------------------------------------------------------------------------------------------
# kernels one by one
# ------------------------------------------------------------------------------------------

def _np32(t: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().numpy(), dtype=np.float32)


def _projection_scene(cam: Camera, n: int, seed: int) -> dict:
    """Camera-space placement: random points in the frustum, points straddling the
    1.3 * tan(fov/2) clamp of the Jacobian (just inside / just outside, both axes and signs),
    far outside it, and behind the camera / inside the near plane."""
    g = np.random.default_rng(seed)
    limx = 1.3 * 0.5 * cam.width / cam.fx
    limy = 1.3 * 0.5 * cam.height / cam.fy
    z = g.uniform(1.0, 8.0, n)
    u = g.uniform(-0.5, 0.5, n) * cam.width / cam.fx
    v = g.uniform(-0.5, 0.5, n) * cam.height / cam.fy
    k = n // 6
    sgn = lambda m: g.choice([-1.0, 1.0], m)
    u[:k] = sgn(k) * limx * (1 + g.choice([-1.0, 1.0], k) * g.uniform(1e-4, 2e-2, k))
    v[k:2 * k] = sgn(k) * limy * (1 + g.choice([-1.0, 1.0], k) * g.uniform(1e-4, 2e-2, k))
    u[2 * k:3 * k] = sgn(k) * limx * g.uniform(1.05, 4.0, k)
    v[2 * k:3 * k] = sgn(k) * limy * g.uniform(1.05, 4.0, k)
    z[3 * k:4 * k] = g.uniform(-3.0, 0.01, k)  # behind / inside the near plane
    pc = np.stack([u * z, v * z, z], 1)
    means = pc @ cam.c2w[:3, :3].T + cam.c2w[:3, 3]
    return dict(means=_t(means), quats=_t(g.normal(size=(n, 4))),
                scales=_t(np.exp(g.uniform(math.log(0.005), math.log(0.5), (n, 3)))),
                opacities=_t(g.uniform(0.0, 1.0, n)))


FILTERS = [(project_cpu.MIP_FILTER_2D, True), (project_cpu.COV2D_BLUR, False)]


@pytest.mark.parametrize("filt", FILTERS, ids=["mip", "dilation"])
@pytest.mark.parametrize("seed,w,h", [(0, 64, 64), (1, 48, 32), (2, 20, 50)])
def test_project_kernels_match_torch(seed, w, h, filt):
    cam = make_camera(w, h, eye=(0.3, -3.0, 1.0), fov=60.0)
    sc = _projection_scene(cam, 600, seed)
    intr = (float(cam.fx), float(cam.fy), float(cam.cx), float(cam.cy))
    w2c = np.ascontiguousarray(cam.w2c)
    m32, q32, s32, o32 = (_np32(sc[k]) for k in ("means", "quats", "scales", "opacities"))
    m2, con, dep, radii, comps = project_cpu.project_fwd(m32, q32, s32, o32, w2c, *intr, w, h, cam.near, *filt)

    p = {k: v.clone().requires_grad_() for k, v in sc.items()}
    rm2, rcon, rdep, rradii, rcomps = project_torch(p["means"], p["quats"], p["scales"], p["opacities"],
                                                    torch.tensor(w2c), *intr, w, h, cam.near, *filt)
    assert np.array_equal(radii, rradii.numpy())
    vis = radii > 0
    np.testing.assert_allclose(comps, rcomps.detach().numpy(), rtol=1e-5, atol=1e-7)
    if filt[1]:   # sub-pixel Gaussians are dimmed, wide ones barely
        assert comps[vis].min() < 0.5 and comps[vis].max() > 0.95 and comps.max() <= 1
    else:
        assert np.all(comps == 1)
    assert (radii > 0).sum() > 50 and (radii == 0).sum() > 50
    np.testing.assert_allclose(m2, rm2.detach().numpy(), rtol=1e-6, atol=1e-4)
    np.testing.assert_allclose(dep, rdep.detach().numpy(), rtol=1e-6, atol=1e-6)
    # conics entries relative to each Gaussian's largest entry
    rc = rcon.detach().numpy()
    assert np.all(np.abs(con - rc) <= 1e-5 * np.abs(rc).max(1, keepdims=True) + 1e-9)

    g = np.random.default_rng(100 + seed)
    g_m2 = g.normal(size=(600, 2)).astype(np.float32)
    g_con = g.normal(size=(600, 3)).astype(np.float32)
    g_dep = g.normal(size=600).astype(np.float32)
    g_comp = g.normal(size=600).astype(np.float32)
    gm, gq, gs = project_cpu.project_bwd(m32, q32, s32, w2c, *intr, w, h, cam.near, *filt,
                                         g_m2, g_con, g_dep, g_comp)
    loss = ((rm2 * torch.from_numpy(g_m2).double()).sum() + (rcon * torch.from_numpy(g_con).double()).sum()
            + (rdep * torch.from_numpy(g_dep).double()).sum() + (rcomps * torch.from_numpy(g_comp).double()).sum())
    loss.backward()
    for name, got in (("means", gm), ("quats", gq), ("scales", gs)):
        want = p[name].grad
        assert rel_err(torch.from_numpy(got).double(), want) < 1e-5, name
        # per Gaussian too (the clamp region is a small subset of the total norm)
        per = (torch.from_numpy(got).double() - want).norm(dim=1) / (want.norm(dim=1) + 1e-6)
        assert per.max() < 1e-3, (name, per.max().item())
    # gradient through the clamp: d means2d/d x stops outside the clamp only in the Jacobian
    # (the centre itself is not clamped), so an x-offset gradient on means2d still flows
    assert np.abs(gm[:100]).sum() > 0


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
@pytest.mark.parametrize("exact_k", [False, True])
def test_sh_kernels_match_torch(degree, exact_k):
    g = np.random.default_rng(degree * 2 + exact_k)
    n = 500
    k = (degree + 1) ** 2 if exact_k else 16
    sh = _t(g.normal(0.0, 1.0, (n, k, 3)))
    means = _t(g.normal(size=(n, 3)))
    campos = np.array([0.3, -4.0, 1.0])
    colors = project_cpu.sh_fwd(_np32(sh), _np32(means), campos, degree)
    shr = sh.clone().requires_grad_()
    dirs = means - torch.tensor(campos)
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    ref = (eval_sh(shr, dirs, degree) + 0.5).clamp_min(0.0)
    np.testing.assert_allclose(colors, ref.detach().numpy(), rtol=1e-5, atol=1e-6)
    assert (colors == 0).any() and (colors > 0).any()  # both sides of the clamp
    g_col = g.normal(size=(n, 3)).astype(np.float32)
    gsh = project_cpu.sh_bwd(_np32(sh), _np32(means), campos, degree, colors, g_col)
    (ref * torch.from_numpy(g_col).double()).sum().backward()
    assert gsh.shape == (n, k, 3)
    assert rel_err(torch.from_numpy(gsh).double(), shr.grad) < 1e-5
    assert not gsh[:, (degree + 1) ** 2:].any()


def _bin_reference(rect, depths, width, height, tile):
    """Per tile, the Gaussians whose rect reaches it, in stable depth order (numpy)."""
    order = np.argsort(depths, kind="stable")
    ntx, nty = -(-width // tile), -(-height // tile)
    lists = [[] for _ in range(ntx * nty)]
    for g in order:
        x0, x1, y0, y1 = rect[g]
        if x0 > x1:
            continue
        for ty in range(y0 // tile, y1 // tile + 1):
            for tx in range(x0 // tile, x1 // tile + 1):
                lists[ty * ntx + tx].append(g)
    return lists


@pytest.mark.parametrize("kind", ["uniform", "ties", "signed", "special", "equal"])
@pytest.mark.parametrize("tile", [16, 8, 12])
def test_bin_matches_stable_sort(kind, tile):
    """Tile binning (radix sort of the depth bits) = a stable argsort: ties by index, -0 == +0,
    NaN last, negative depths ordered too."""
    from auto3r.core.render.raster_cpu import _bin
    g = np.random.default_rng(100 * len(kind) + tile)
    n, w, h = 3000, 70, 50
    d = {"uniform": lambda: g.uniform(0.01, 10, n), "ties": lambda: np.round(g.uniform(0, 3, n), 1),
         "signed": lambda: g.normal(0, 3, n), "equal": lambda: np.full(n, 2.5),
         "special": lambda: g.choice([0.0, -0.0, 1.0, -1.0, np.inf, -np.inf, np.nan, 1e-40, -1e-40, 3e38], n),
         }[kind]().astype(np.float32)
    x0 = g.integers(-5, w, n); y0 = g.integers(-5, h, n)
    rect = np.stack([np.maximum(x0, 0), np.minimum(x0 + g.integers(-3, 40, n), w - 1),
                     np.maximum(y0, 0), np.minimum(y0 + g.integers(0, 30, n), h - 1)], 1).astype(np.int32)
    rect[g.uniform(size=n) < 0.2, 1] = -1  # culled
    offsets, inst = _bin(rect, d, w, h, tile)
    want = _bin_reference(rect, d, w, h, tile)
    assert len(offsets) == len(want) + 1 and offsets[-1] == sum(map(len, want))
    for t, lst in enumerate(want):
        assert inst[offsets[t]:offsets[t + 1]].tolist() == lst, t


# ------------------------------------------------------------------------------------------
# edge cases
# ------------------------------------------------------------------------------------------

def _weights_for(cam: Camera):
    return loss_weights(cam.height, cam.width, 0)


def _assert_background_only(r, cam):
    assert torch.equal(r.alpha, torch.zeros(cam.height, cam.width, dtype=torch.float64))
    assert torch.equal(r.depth, torch.zeros(cam.height, cam.width, dtype=torch.float64))
    assert torch.equal(r.color, torch.tensor(BG, dtype=torch.float64).expand(cam.height, cam.width, 3))


@pytest.mark.parametrize("deg", [None, 3])
def test_zero_gaussians(deg):
    cam = make_camera(32, 24)
    scene = make_scene(0, 0, deg)
    r, grads = run(scene, cam, Backend.CPU, deg, _weights_for(cam))
    _assert_background_only(r, cam)
    assert r.radii.shape == (0,) and r.means2d.shape == (0, 2) and r.conics.shape == (0, 3)
    for k, v in scene.items():
        assert grads[k].shape == v.shape
    rt, _ = run(scene, cam, Backend.TORCH, deg)
    _assert_background_only(rt, cam)


def _camera_space_means(cam, pc):
    pc = np.asarray(pc, dtype=np.float64)
    return _t(pc @ cam.c2w[:3, :3].T + cam.c2w[:3, 3])


@pytest.mark.parametrize("where", ["behind", "offscreen"])
def test_nothing_visible(where):
    cam = make_camera(32, 24)
    scene = make_scene(40, 3, 2)
    g = np.random.default_rng(3)
    if where == "behind":
        pc = np.stack([g.uniform(-1, 1, 40), g.uniform(-1, 1, 40), g.uniform(-5, -0.1, 40)], 1)
    else:  # far to the sides of / above / below the frustum, in front of the camera
        z = g.uniform(1.0, 5.0, 40)
        ang = g.uniform(0, 2 * np.pi, 40)
        pc = np.stack([4 * np.cos(ang) * z, 4 * np.sin(ang) * z, z], 1)
    scene["means"] = _camera_space_means(cam, pc)
    scene["scales"] = _t(np.full((40, 3), 0.05))
    r, grads = run(scene, cam, Backend.CPU, 2, _weights_for(cam))
    assert not r.visible.any()
    _assert_background_only(r, cam)
    for k, v in grads.items():
        assert torch.equal(v, torch.zeros_like(v)), k
    rt, _ = run(scene, cam, Backend.TORCH, 2)
    _assert_background_only(rt, cam)


def _compare_cpu_torch(scene, cam, deg, weights=None, **kw):
    weights = weights or _weights_for(cam)
    rc, gc = run(scene, cam, Backend.CPU, deg, weights, **kw)
    rr, gr = run(scene, cam, Backend.TORCH, deg, weights, **kw)
    assert torch.equal(rc.radii, rr.radii)
    assert_images_close(rc, rr, depth_scale=10.0)
    for k in scene:
        assert torch.isfinite(gc[k]).all(), k
        assert rel_err(gc[k], gr[k]) < 1e-3, (k, rel_err(gc[k], gr[k]))
    return rc, gc


def test_huge_gaussian_covers_image():
    cam = make_camera(64, 48)
    scene = make_scene(20, 4, 1, (0.05, 0.2))
    scene["means"][0] = _t([0.05, 0.1, -0.05])
    scene["scales"][0] = _t([2.0, 2.5, 1.8])
    scene["opacities"][0] = 0.7
    rc, _ = _compare_cpu_torch(scene, cam, 1)
    assert rc.radii[0] > max(cam.width, cam.height)
    assert (rc.alpha > 0.3).all()


@pytest.mark.parametrize("antialias", [True, False])
@pytest.mark.parametrize("axes", [(0,), (1,), (2,), (0, 1), (0, 1, 2)])
def test_degenerate_scale(axes, antialias):
    cam = make_camera(32, 24)
    scene = make_scene(30, 5, 2, (0.05, 0.3))
    for a in axes:
        scene["scales"][:10, a] = _t(1e-8)
    scene["opacities"][:10] = _t(np.linspace(0.5, 0.99, 10))
    rc, _ = _compare_cpu_torch(scene, cam, 2, antialias=antialias)
    assert torch.isfinite(rc.conics).all()
    if antialias and len(axes) > 1:   # a needle or a point has no area on screen: the compensation
        assert rc.visible[:10].sum() <= 5   # all but hides it
    else:                               # a disc stays; the 0.3 px^2 screen blur keeps even a point
        assert rc.visible[:10].any()


def test_opacity_zero_and_one():
    cam = make_camera(32, 24)
    scene = make_scene(30, 6, None, (0.05, 0.3))
    scene["means"][0] = _t([0.0, 0.0, 0.0])   # image centre, in front of everything else ...
    scene["means"][0, 1] = -1.5               # ... towards the camera
    scene["scales"][0] = _t([1.0, 1.0, 1.0])
    scene["opacities"][0] = 1.0
    scene["opacities"][1:5] = 0.0
    rc, gc = _compare_cpu_torch(scene, cam, None)
    assert not rc.visible[1:5].any()
    assert torch.equal(gc["opacities"][1:5], torch.zeros(4, dtype=torch.float64))
    # the opaque one saturates at ALPHA_MAX in the middle (raw alpha > 0.99 there: no gradient
    # through the clamp, which the reference agrees with above)
    cy, cx = int(rc.means2d[0, 1]), int(rc.means2d[0, 0])
    assert rc.alpha[cy, cx].item() >= float(ALPHA_MAX) - 1e-6
    # and the zero-opacity Gaussians change nothing
    keep = [0] + list(range(5, 30))
    r2, _ = run({k: v[keep] for k, v in scene.items()}, cam, Backend.CPU, None)
    assert torch.equal(r2.color, rc.color) and torch.equal(r2.alpha, rc.alpha)


@pytest.mark.parametrize("deg", [None, 3])
def test_nonfinite_means_are_culled(deg):
    cam = make_camera(32, 24)
    scene = make_scene(30, 7, deg, (0.05, 0.3))
    inf, nan = float("inf"), float("nan")
    bad = [[nan, 0.0, 0.0], [0.0, nan, nan], [inf, 0.0, 0.0], [0.0, inf, 0.0], [0.0, -inf, 0.0],
           [inf, inf, inf], [0.0, inf, 0.6], [-inf, nan, inf]]
    nbad = len(bad)
    scene["means"][:nbad] = torch.tensor(bad, dtype=torch.float64)
    weights = _weights_for(cam)
    rc, gc = run(scene, cam, Backend.CPU, deg, weights)
    assert not rc.visible[:nbad].any() and rc.visible[nbad:].any()
    for name in ("color", "depth", "alpha"):
        assert torch.isfinite(getattr(rc, name)).all(), name
    # identical to rendering without them, and their own gradients are zero (not NaN)
    good = {k: v[nbad:] for k, v in scene.items()}
    r2, g2 = run(good, cam, Backend.CPU, deg, weights)
    assert torch.equal(rc.color, r2.color) and torch.equal(rc.depth, r2.depth)
    for k in scene:
        assert torch.isfinite(gc[k]).all(), k
        assert torch.equal(gc[k][nbad:], g2[k]), k
        assert not gc[k][:nbad].any(), k


@pytest.mark.parametrize("deg", [None, 2])
def test_gaussian_at_camera_centre(deg):
    cam = make_camera(32, 24)
    scene = make_scene(10, 8, deg, (0.05, 0.3))
    scene["means"][0] = _t(cam.center)
    scene["scales"][0] = _t([0.5, 0.5, 0.5])
    rc, gc = run(scene, cam, Backend.CPU, deg, _weights_for(cam))
    assert rc.radii[0] == 0 and rc.visible[1:].any()
    for name in ("color", "depth", "alpha", "means2d", "conics"):
        assert torch.isfinite(getattr(rc, name)).all(), name
    for k in scene:
        assert torch.isfinite(gc[k]).all(), k
    _compare_cpu_torch(scene, cam, deg)


# ------------------------------------------------------------------------------------------
# determinism, tiling, threads
# ------------------------------------------------------------------------------------------

DET_CASE = (2000, 64, 48, 3, 21, (0.02, 0.1))


def _det_run(tile=16):
    n, w, h, deg, seed, srange = DET_CASE
    return run(make_scene(n, seed, deg, srange), make_camera(w, h), Backend.CPU, deg,
               loss_weights(h, w, seed), tile=tile)


def _assert_identical(a, b):
    (ra, ga), (rb, gb) = a, b
    for name in ("color", "depth", "alpha", "means2d", "radii", "conics"):
        assert torch.equal(getattr(ra, name), getattr(rb, name)), name
    for k in ga:
        assert torch.equal(ga[k], gb[k]), k


def test_cpu_runs_are_bit_identical():
    _assert_identical(_det_run(), _det_run())


def test_independent_of_thread_count():
    """Gradients are reduced per (tile, Gaussian) instance without atomics, so the thread count
    cannot change a single bit."""
    before = numba.get_num_threads()
    try:
        a = _det_run()
        numba.set_num_threads(1)
        b = _det_run()
    finally:
        numba.set_num_threads(before)
    _assert_identical(a, b)


@pytest.mark.parametrize("tile", [8, 32])
def test_independent_of_tile_size(tile):
    (ra, ga), (rb, gb) = _det_run(16), _det_run(tile)
    # per pixel the same Gaussians are composited in the same order with the same arithmetic
    for name in ("color", "depth", "alpha"):
        assert torch.allclose(getattr(ra, name), getattr(rb, name), rtol=0, atol=1e-6), name
    # per-Gaussian gradients are summed over a different tiling: float32 re-association only
    for k in ga:
        assert rel_err(gb[k], ga[k]) < 1e-5, k


def _raster_inputs(n=400, w=37, h=29, seed=12):
    """2D Gaussians of all sizes (the rasterizer's inputs) over an image of ragged tiles."""
    scene = make_scene(n, seed, None, (0.005, 0.5))
    cam = make_camera(w, h)
    intr = (float(cam.fx), float(cam.fy), float(cam.cx), float(cam.cy))
    m2, con, dep, radii, comps = project_cpu.project_fwd(
        *(_np32(scene[k]) for k in ("means", "quats", "scales", "opacities")), np.ascontiguousarray(cam.w2c),
        *intr, w, h, cam.near, project_cpu.MIP_FILTER_2D, True)
    op = np.ascontiguousarray(_np32(scene["opacities"]) * comps)
    return m2, con, op, _np32(scene["colors"]), dep, radii, w, h


def test_vector_lanes_add_nothing_outside_a_gaussian():
    """The kernels work on 8 pixels at a time: the lanes outside a Gaussian add exactly nothing,
    even where they hold NaN (a NaN colour, a NaN pixel gradient)."""
    from auto3r.core.render.raster_cpu import CpuRasterizer, _pixel_rects
    m2, con, op, col, dep, radii, w, h = _raster_inputs()
    rect, _ = _pixel_rects(m2, con, op, col, dep, radii, w, h)
    g = np.random.default_rng(5)
    gc, gd, ga = (g.normal(size=s).astype(np.float32) for s in ((h, w, 3), (h, w), (h, w)))

    def run_raster(colors, g_color):
        r = CpuRasterizer()
        out = r.forward(m2, con, op, colors, dep, radii, w, h)
        return out, r.backward(g_color, gd, ga)

    (color, _, _), grad = run_raster(col, gc)
    # a NaN colour: the pixels outside that Gaussian's rectangle are untouched
    k = int(np.argmax((rect[:, 1] - rect[:, 0] + 1) * (rect[:, 3] - rect[:, 2] + 1) * (rect[:, 0] <= rect[:, 1])))
    bad = col.copy()
    bad[k] = np.nan
    (color2, _, _), _ = run_raster(bad, gc)
    x0, x1, y0, y1 = rect[k]
    inside = np.zeros((h, w), bool)
    inside[y0:y1 + 1, x0:x1 + 1] = True
    assert np.isnan(color2[inside]).any()
    assert np.array_equal(color2[~inside], color[~inside])
    # a NaN pixel gradient: the Gaussians whose rectangle misses that pixel are untouched
    py, px = h // 2, w // 2
    gc2 = gc.copy()
    gc2[py, px, 1] = np.nan
    _, grad2 = run_raster(col, gc2)
    covers = (rect[:, 0] <= px) & (px <= rect[:, 1]) & (rect[:, 2] <= py) & (py <= rect[:, 3])
    assert np.isnan(grad2[covers]).any() and covers.sum() < 0.5 * (rect[:, 0] <= rect[:, 1]).sum()
    assert np.array_equal(grad2[~covers], grad[~covers])


# ------------------------------------------------------------------------------------------
# the screen-space gradient densification reads
# ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("deg", [None, 3])
def test_means2d_grad_retained(deg):
    n, w, h = 300, 48, 32
    scene = make_scene(n, 30, deg)
    cam = make_camera(w, h)
    weights = loss_weights(h, w, 30)
    rc, _ = run(scene, cam, Backend.CPU, deg, weights, retain_means2d_grad=True)
    rr, _ = run(scene, cam, Backend.TORCH, deg, weights, retain_means2d_grad=True)
    gc, gr = rc.means2d.grad, rr.means2d.grad
    assert gc is not None and gc.shape == (n, 2) and torch.isfinite(gc).all()
    vis = rc.visible
    assert vis.sum() > 50
    assert (gc[vis].abs().sum(1) > 0).float().mean() > 0.9
    assert not gc[~vis].any()
    assert rel_err(gc, gr) < 1e-3


def test_loss_on_means2d_and_conics():
    """A loss on render()'s means2d and conics too: the CPU path's single Function adds their
    gradients to the rasterizer's before its one backward pass through projection and SH."""
    n, w, h = 300, 48, 32
    scene = make_scene(n, 31, 2)
    cam = make_camera(w, h)
    wc, wd, wa = loss_weights(h, w, 31)
    g = torch.Generator().manual_seed(7)
    w2, w3 = (torch.randn(n, k, generator=g, dtype=torch.float64) for k in (2, 3))
    grads = {}
    for backend in (Backend.CPU, Backend.TORCH):
        p = {k: v.detach().clone().requires_grad_() for k, v in scene.items()}
        r = render(p["means"], p["quats"], p["scales"], p["opacities"], cam, sh=p["sh"], sh_degree=2,
                   background=BG, backend=backend, retain_means2d_grad=True)
        vis = r.visible[:, None].double()
        loss = ((r.color * wc).sum() + (r.depth * wd).sum() + (r.alpha * wa).sum()
                + (r.means2d * w2 * vis).sum() + 1e-3 * (r.conics * w3 * vis).sum())
        loss.backward()
        grads[backend] = {k: v.grad for k, v in p.items()} | {"means2d": r.means2d.grad}
    for k, got in grads[Backend.CPU].items():
        assert rel_err(got, grads[Backend.TORCH][k]) < 1e-3, (k, rel_err(got, grads[Backend.TORCH][k]))


# ------------------------------------------------------------------------------------------
# the 2D filter: Mip-Splatting's mip filter (antialias, the default) or INRIA's dilation
# ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("case", [CASES[4], CASES[7], CASES[9]], ids=[CASE_IDS[4], CASE_IDS[7], CASE_IDS[9]])
def test_dilation_path_matches_reference(case):
    n, w, h, deg, seed, srange = case
    _compare_cpu_torch(make_scene(n, seed, deg, srange), make_camera(w, h), deg, loss_weights(h, w, seed),
                       antialias=False)


def test_torch_reference_gradcheck_compensation():
    """Autograd through the compensation on sub-pixel to few-pixel Gaussians (factors 0.2 .. 1)."""
    scene = make_scene(4, 13, None, (0.03, 0.3))
    cam = make_camera(10, 8)
    keys = ("means", "quats", "scales", "opacities", "colors")
    inputs = tuple(scene[k].clone().requires_grad_() for k in keys)
    w2c = torch.tensor(cam.w2c)
    comps = project_torch(*inputs[:4], w2c, cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height, cam.near)[4]
    assert comps.min() < 0.5

    def f(m, q, s, o, c):
        r = render(m, q, s, o, cam, colors=c, background=BG, backend=Backend.TORCH)
        return r.color, r.alpha

    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5, rtol=1e-3)


@pytest.mark.parametrize("antialias", [True, False])
def test_mip_filter_keeps_a_small_gaussians_energy(antialias):
    """A small Gaussian's summed alpha times the pixel area is its opacity times 2 pi sqrt(det cov)
    whatever the image size: the mip filter widens it and the compensation dims it by the same
    factor. The dilation adds 0.3 px^2 without compensating: 0.5 px wide at 64 px (2 px at 256),
    the Gaussian carries twice the energy."""
    scene = dict(means=_t([[0.0, 0.0, 0.0]]), quats=_t([[1.0, 0.0, 0.0, 0.0]]), scales=_t([[0.03] * 3]),
                 opacities=_t([0.9]), colors=_t([[1.0, 1.0, 1.0]]))
    energy = {}
    for px in (64, 256):
        cam = make_camera(px, px)
        r, _ = run(scene, cam, Backend.CPU, None, antialias=antialias)
        energy[px] = r.alpha.sum().item() / cam.fx ** 2   # per unit of image plane at unit depth
    ratio = energy[64] / energy[256]
    if antialias:
        assert abs(ratio - 1) < 0.03, ratio
    else:
        assert ratio > 1.8, ratio


# ------------------------------------------------------------------------------------------
# the tiled torch rasterizer (the CUDA path) against the dense reference, both float64
# ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("case", CASES, ids=CASE_IDS)
def test_tiled_torch_matches_the_dense_reference(case):
    """The same function as the dense reference: images and gradients agree to float64 rounding
    (the tiles only skip pairs the skip rules zero anyway)."""
    scene, cam, _, (rr, gr) = _case_results(case)
    rt, gt = run(scene, cam, Backend.TILED, case[3], loss_weights(cam.height, cam.width, case[4]))
    assert torch.equal(rt.radii, rr.radii)
    for name in ("color", "depth", "alpha"):
        assert (getattr(rt, name) - getattr(rr, name)).abs().max() < 1e-10, name
    for k in scene:
        assert rel_err(gt[k], gr[k]) < 1e-9, (k, rel_err(gt[k], gr[k]))


@pytest.mark.parametrize("tile,chunk", [(16, 1 << 22), (8, 300), (12, 1)])
def test_tiled_chunks_and_tile_sizes_give_the_same_image(tile, chunk):
    """Chunking (down to one tile a chunk, each under checkpointing) and the tile size change only
    how the work is split."""
    from auto3r.core.render import rasterize_tiled, rasterize_torch
    g = torch.Generator().manual_seed(3)
    n, w, h = 300, 45, 31
    means2d = (torch.rand(n, 2, generator=g, dtype=torch.float64) * torch.tensor([w, h])).requires_grad_()
    sx = torch.rand(n, generator=g, dtype=torch.float64) * 3 + 0.5
    conics = torch.stack([1 / sx ** 2, 0.1 / sx ** 2, 1 / (0.7 * sx) ** 2], 1).requires_grad_()
    ops = (torch.rand(n, generator=g, dtype=torch.float64) * 0.95 + 0.02).requires_grad_()
    cols = torch.rand(n, 3, generator=g, dtype=torch.float64).requires_grad_()
    deps = (torch.rand(n, generator=g, dtype=torch.float64) + 1).requires_grad_()
    radii = torch.full((n,), 12, dtype=torch.int32)
    wts = loss_weights(h, w, 4)
    out = []
    for fn, kw in ((rasterize_torch, {}), (rasterize_tiled, dict(tile=tile, chunk_pairs=chunk))):
        for p in (means2d, conics, ops, cols, deps):
            p.grad = None
        c, d, a = fn(means2d, conics, ops, cols, deps, radii, w, h, **kw)
        ((c * wts[0]).sum() + (d * wts[1]).sum() + (a * wts[2]).sum()).backward()
        out.append([c, d, a] + [p.grad.clone() for p in (means2d, conics, ops, cols, deps)])
    assert out[1][2].max() > 0.5                      # something is drawn
    for x, y in zip(*out):
        assert (x - y).abs().max() < 1e-10


# ------------------------------------------------------------------------------------------
# CUDA (skipped without a GPU; tools/gpu_check.sh runs these on a GPU machine)
# ------------------------------------------------------------------------------------------

@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("case", CASES, ids=CASE_IDS)
def test_cuda_render_matches_the_reference(case):
    """render() on a CUDA device (Backend.AUTO: the tiled torch rasterizer) gives the float64
    reference's images and gradients, and in float32 the CPU kernels' within their tolerances."""
    scene, cam, _, (rr, gr) = _case_results(case)
    cuda = {k: v.cuda() for k, v in scene.items()}
    wts = tuple(w.cuda() for w in loss_weights(cam.height, cam.width, case[4]))
    r64, g64 = run(cuda, cam, Backend.AUTO, case[3], wts)
    assert r64.color.device.type == "cuda" and torch.equal(r64.radii.cpu(), rr.radii)
    for name in ("color", "depth", "alpha"):
        assert (getattr(r64, name).cpu() - getattr(rr, name)).abs().max() < 1e-9, name
    for k in scene:
        assert rel_err(g64[k].cpu(), gr[k]) < 1e-8, (k, rel_err(g64[k].cpu(), gr[k]))
    r32, g32 = run({k: v.float() for k, v in cuda.items()}, cam, Backend.AUTO, case[3],
                   tuple(w.float() for w in wts))
    to64 = lambda r: type(r)(*(x.cpu().double() if x.is_floating_point() else x.cpu() for x in
                               (r.color, r.depth, r.alpha, r.means2d, r.radii, r.conics)))
    assert_images_close(to64(r32), rr, depth_scale=float(np.linalg.norm(EYE)) + 2.0)
    for k in scene:
        assert rel_err(g32[k].cpu().double(), gr[k]) < 1e-3, (k, rel_err(g32[k].cpu().double(), gr[k]))
