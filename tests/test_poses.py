"""Per-view pose refinement (core/training/poses.py): its gradient against finite differences of
the real renderer's loss, and training that recovers perturbed camera poses."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from auto3r.core.cameras import Camera, look_at
from auto3r.core.render import render
from auto3r.core.training.losses import photometric_loss
from auto3r.core.training.poses import PoseConfig, PoseRefiner, correction_matrix, orientation_gradient
from auto3r.core.training.trainer import Trainer, TrainConfig
from auto3r.core.training.densify import DefaultStrategy
from auto3r.core.viewpoints import fibonacci_directions
from auto3r.core.assets.captures import View

RES, DIST, FOV = 48, 3.0, 50.0


@pytest.fixture(scope="module", autouse=True)
def single_thread(one_kernel_thread):
    yield


def _scene(n=400, seed=5):
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=g)
    d = d / d.norm(dim=1, keepdim=True) * (0.5 + 0.3 * torch.rand(n, 1, generator=g))
    return dict(means=d, quats=torch.randn(n, 4, generator=g), scales=torch.full((n, 3), 0.08),
                opacities=torch.full((n,), 0.9), colors=0.1 + 0.8 * torch.rand(n, 3, generator=g))


def _render(s, cam, means=None):
    return render(s["means"] if means is None else means, s["quats"], s["scales"], s["opacities"], cam,
                  colors=s["colors"], background=(1.0, 1.0, 1.0))


def _view(s, cam, name):
    with torch.no_grad():
        r = _render(s, cam)
    a = r.alpha.numpy()
    rgb = np.clip((r.color.numpy() - (1 - a[..., None])) / np.maximum(a, 1e-6)[..., None], 0, 1)
    return View(cam, rgb, a, np.zeros_like(a), name)


def test_pose_gradient_matches_finite_differences():
    """The correction's gradient from the means' and the quaternions' gradients points where the
    loss of a re-rendered, moved camera falls: per axis within 15 % of central differences for
    translation and for rotation."""
    s = _scene()
    true = Camera.from_fov(look_at(np.array([DIST, 0.4, 0.8]), np.zeros(3)), RES, RES, FOV)
    gt = _render(s, true).color.detach()
    off = replace(true, c2w=true.c2w @ correction_matrix(np.array([0.03, -0.02, 0.02, 0.01, -0.015, 0.01])))
    means = s["means"].clone().requires_grad_(True)
    quats = s["quats"].clone().requires_grad_(True)
    r = render(means, quats, s["scales"], s["opacities"], off, colors=s["colors"], background=(1.0, 1.0, 1.0))
    photometric_loss(r.color, gt, 0.0).backward()
    ref = PoseRefiner(PoseConfig(start=0.0, lr_translation=1.0, lr_rotation=1.0, final_factor=1.0), 10)
    ref._m, ref._v = {}, {}
    # the gradient the refiner would step on: one Adam step from zero moments is -lr*sign(g)
    c = torch.as_tensor(off.center, dtype=torch.float32)
    g = means.grad
    R = off.c2w[:3, :3]
    w = torch.linalg.cross(g, means.detach() - c).sum(0) + orientation_gradient(quats.detach(), quats.grad)
    analytic = np.concatenate([R.T @ (-g.sum(0)).double().numpy(), R.T @ w.double().numpy()])
    h = 1e-3
    fd = np.zeros(6)
    for k in range(6):
        e = np.zeros(6)
        e[k] = h
        lp = photometric_loss(_render(s, replace(off, c2w=off.c2w @ correction_matrix(e))).color, gt, 0.0).item()
        lm = photometric_loss(_render(s, replace(off, c2w=off.c2w @ correction_matrix(-e))).color, gt, 0.0).item()
        fd[k] = (lp - lm) / (2 * h)
    np.testing.assert_allclose(analytic[:3], fd[:3], rtol=0.15, atol=0.02 * np.abs(fd[:3]).max())
    assert np.all(np.sign(analytic[3:]) == np.sign(fd[3:])), (analytic, fd)
    np.testing.assert_allclose(analytic[3:], fd[3:], rtol=0.15, atol=0.02 * np.abs(fd[3:]).max())
    ref.update(0, off, means.detach(), g, step=0, quats=quats.detach(), quats_grad=quats.grad)
    assert np.all(np.sign(ref.delta[0]) == -np.sign(analytic)), "a step goes down the gradient"


def _perturbed_views(s, n, seed, t_err, r_err_deg):
    rng = np.random.default_rng(seed)
    views, truth = [], []
    for i, d in enumerate(fibonacci_directions(n)):
        cam = Camera.from_fov(look_at(DIST * d, np.zeros(3)), RES, RES, FOV)
        v = _view(s, cam, f"v{i}")
        e = np.concatenate([rng.normal(0, t_err, 3), np.radians(rng.normal(0, r_err_deg, 3))])
        v.camera = replace(cam, c2w=cam.c2w @ correction_matrix(e))   # the pose training is told
        views.append(v)
        truth.append(cam)
    return views, truth


def _reprojection_px(cams, truth, points):
    """Mean image distance (px) between where ``cams`` and the true cameras see the scene's points."""
    p = points.numpy().astype(np.float64)
    return float(np.mean([np.linalg.norm(a.project(p)[0] - b.project(p)[0], axis=1).mean()
                          for a, b in zip(cams, truth)]))


def test_training_recovers_perturbed_poses_and_state_round_trips():
    """Views told poses 4 cm and 0.8 degrees off (the object's radius is 0.8): refined, their
    reprojection error falls by more than 30 % and the held-out views gain more than 1 dB."""
    s = _scene()
    views, truth = _perturbed_views(s, 10, 1, 0.04, 0.8)
    before = _reprojection_px([v.camera for v in views], truth, s["means"])

    def run(refine):
        # 600 iterations from random Gaussians: the poses start moving at 60 (the default 2 % of a
        # 3000-iteration scan is 60 too)
        cfg = TrainConfig(iterations=600, reference_iterations=3000, init_points=400, seed=0,
                          strategy=DefaultStrategy(max_gaussians=1500), pose_refine=refine,
                          pose=PoseConfig(start=0.1))
        t = Trainer(cfg, [-1.1] * 3, [1.1] * 3, DIST, views)
        t.train(600)
        return t
    t = run(True)
    after = _reprojection_px([t.poses.camera(i, v.camera) for i, v in enumerate(views)], truth, s["means"])
    assert after < 0.7 * before, (before, after)
    plain = run(False)
    held = [Camera.from_fov(look_at(DIST * d, np.zeros(3)), RES, RES, FOV)
            for d in fibonacci_directions(4, offset=0.25, rotation=1.0)]

    def psnr(tr):
        with torch.no_grad():
            return np.mean([-10 * np.log10(((tr.render(c).color - _render(s, c).color) ** 2).mean().item())
                            for c in held])
    assert psnr(t) > psnr(plain) + 1.0, (psnr(t), psnr(plain))
    # a checkpoint keeps the corrections and their Adam state
    st = t.state()
    t2 = Trainer(t.config, [-1.1] * 3, [1.1] * 3, DIST, views)
    t2.load_state(st)
    assert t2.poses.delta.keys() == t.poses.delta.keys()
    assert all(np.array_equal(t2.poses.delta[k], t.poses.delta[k]) for k in t.poses.delta)
    assert t.poses.summary()["views"] == 10


def test_a_shared_mount_error_is_recovered():
    """Every view off by the same camera-frame transform (a camera mount 3.7 cm and 0.7 degrees
    from where it was measured, the object's radius 0.8) plus a little of its own: with the
    defaults, the shared correction takes most of it, the reprojection error falls by more than
    half and the held-out views gain more than 2.5 dB."""
    s = _scene()
    rng = np.random.default_rng(3)
    shared = np.concatenate([[0.03, -0.02, 0.01], np.radians([0.5, -0.4, 0.3])])
    views, truth = [], []
    for i, d in enumerate(fibonacci_directions(12)):
        cam = Camera.from_fov(look_at(DIST * d, np.zeros(3)), RES, RES, FOV)
        v = _view(s, cam, f"v{i}")
        e = shared + np.concatenate([rng.normal(0, 0.004, 3), np.radians(rng.normal(0, 0.05, 3))])
        v.camera = replace(cam, c2w=cam.c2w @ np.linalg.inv(correction_matrix(e)))
        views.append(v)
        truth.append(cam)
    held = [Camera.from_fov(look_at(DIST * d, np.zeros(3)), RES, RES, FOV)
            for d in fibonacci_directions(4, offset=0.25, rotation=1.0)]

    def run(refine):
        t = Trainer(TrainConfig(iterations=800, reference_iterations=3000, init_points=400, seed=0,
                                strategy=DefaultStrategy(max_gaussians=1500), pose_refine=refine),
                    [-1.1] * 3, [1.1] * 3, DIST, views)
        t.train(800)
        with torch.no_grad():
            p = np.mean([-10 * np.log10(((t.render(c).color - _render(s, c).color) ** 2).mean().item()) for c in held])
        return t, p
    t, refined = run(True)
    _, plain = run(False)
    before = _reprojection_px([v.camera for v in views], truth, s["means"])
    after = _reprojection_px([t.poses.camera(i, v.camera) for i, v in enumerate(views)], truth, s["means"])
    assert after < 0.5 * before and refined > plain + 2.5, (before, after, plain, refined)
    assert t.poses.summary()["shared_rotation_deg"] > 0.3
