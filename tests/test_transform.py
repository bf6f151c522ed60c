"""Similarity transforms of Gaussian assets (core/assets/transform.py) against their definitions:
SH bands rotate so the colour towards R d is the old colour towards d, and a moved, turned and
scaled asset renders from the moved camera exactly what the original renders from the original."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from auto3r.core.assets.asset import GaussianAsset
from auto3r.core.assets.transform import (AXES, TransformError, from_axes, quat_mul, quat_of, sh_basis,
                                          sh_rotation, similarity, to_axes, transform_asset)
from auto3r.core.cameras import Camera, look_at
from auto3r.core.render import eval_sh, render
from auto3r.core.mathutil import sigmoid


def _rotation(seed: int) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _asset(n=300, degree=3, seed=0) -> GaussianAsset:
    rng = np.random.default_rng(seed)
    k = {0: 0, 1: 3, 2: 8, 3: 15}[degree]
    return GaussianAsset(means=rng.normal(size=(n, 3)) * 0.4, scales_log=rng.uniform(-3.5, -2.2, (n, 3)),
                         quats=rng.normal(size=(n, 4)), opacity_logit=rng.uniform(-1, 3, n),
                         sh_dc=rng.normal(size=(n, 3)) * 0.5, sh_rest=rng.normal(size=(n, k, 3)) * 0.3)


@pytest.mark.parametrize("degree", [1, 2, 3])
def test_sh_rotation_turns_the_colour_with_the_splat(degree):
    R = _rotation(degree)
    M = sh_rotation(R, degree)
    rng = np.random.default_rng(7)
    a = rng.normal(size=M.shape[0])
    d = rng.normal(size=(50, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    # the new colour towards R d is the old colour towards d
    np.testing.assert_allclose(sh_basis(d @ R.T, degree) @ (M @ a), sh_basis(d, degree) @ a, atol=1e-10)
    # block diagonal per band, orthogonal (real SH are an orthonormal basis), the identity for R = I
    bands = {1: [3], 2: [3, 5], 3: [3, 5, 7]}[degree]
    edges = np.cumsum([0] + bands)
    for i, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
        off = np.delete(M[lo:hi], np.s_[lo:hi], axis=1)
        assert np.abs(off).max(initial=0) < 1e-10, i
        np.testing.assert_allclose(M[lo:hi, lo:hi] @ M[lo:hi, lo:hi].T, np.eye(hi - lo), atol=1e-10)
    np.testing.assert_allclose(sh_rotation(np.eye(3), degree), np.eye(M.shape[0]), atol=1e-12)


def _render(asset, cam):
    t = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float32)
    r = render(t(asset.means), t(asset.quats), t(np.exp(asset.scales_log)), t(sigmoid(asset.opacity_logit)), cam,
               sh=torch.cat([t(asset.sh_dc)[:, None], t(asset.sh_rest)], 1), sh_degree=3)
    return r.color.numpy()


def test_a_moved_turned_scaled_asset_renders_the_same_from_the_moved_camera():
    asset = _asset()
    cam = Camera.from_fov(look_at(np.array([2.2, -1.4, 1.1]), np.zeros(3)), 64, 48, 45)
    s, R, t = 2.0, _rotation(11), np.array([10.0, -3.0, 0.5])
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = s * R, t
    moved = transform_asset(asset, m)
    c2w = cam.c2w.copy()
    c2w[:3, :3] = R @ c2w[:3, :3]
    c2w[:3, 3] = s * R @ c2w[:3, 3] + t
    mcam = Camera(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, c2w, near=cam.near * s, far=cam.far * s)
    a, b = _render(asset, cam), _render(moved, mcam)
    assert a.std() > 0.05                               # the asset is in view, with view-dependent colour
    np.testing.assert_allclose(b, a, atol=2e-4)
    # and back: the inverse transform restores the asset
    back = transform_asset(moved, np.linalg.inv(m))
    np.testing.assert_allclose(back.means, asset.means, atol=1e-5)
    np.testing.assert_allclose(back.sh_rest, asset.sh_rest, atol=1e-5)
    np.testing.assert_allclose(back.scales_log, asset.scales_log, atol=1e-6)
    qa = asset.quats / np.linalg.norm(asset.quats, axis=1, keepdims=True)
    qb = back.quats / np.linalg.norm(back.quats, axis=1, keepdims=True)
    np.testing.assert_allclose(np.abs((qa * qb).sum(1)), 1.0, atol=1e-5)   # q and -q are one rotation


@pytest.mark.parametrize("axes", sorted(AXES))
def test_axis_conventions_are_rotations_and_round_trip(axes):
    A = AXES[axes]
    assert np.allclose(A @ A.T, np.eye(3)) and np.isclose(np.linalg.det(A), 1.0)
    asset = _asset(50)
    there = to_axes(asset, axes)
    np.testing.assert_allclose(there.means, asset.means @ A.T, atol=1e-6)
    back = from_axes(there, axes)
    np.testing.assert_allclose(back.means, asset.means, atol=1e-6)
    np.testing.assert_allclose(back.sh_rest, asset.sh_rest, atol=1e-5)


def test_the_3dgs_and_spz_axes_are_the_documented_maps():
    p = np.array([[1.0, 2.0, 3.0]])
    assert np.allclose(p @ AXES["3dgs"].T, [[1.0, -3.0, 2.0]])      # file = (x, -z, y): RDF, y down
    assert np.allclose(AXES["3dgs"] @ AXES["rub"].T, np.diag([1.0, -1.0, -1.0]))  # RDF = RUB, y and z flipped
    assert np.allclose(p @ AXES["rub"].T, [[1.0, 3.0, -2.0]])       # file = (x, z, -y): RUB, y up
    assert np.allclose(quat_of(np.eye(3)), [1, 0, 0, 0])
    R = _rotation(3)
    q = quat_of(R)
    qv = quat_mul(quat_mul(q, [0, 1, 0, 0]), q * [1, -1, -1, -1])
    assert np.allclose(qv[1:], R[:, 0])                             # q rotates x as R does


@pytest.mark.parametrize("bad, msg", [(np.diag([1.0, 2.0, 1.0, 1.0]), "not uniform"),
                                      (np.diag([-1.0, 1.0, 1.0, 1.0]), "mirrored"),
                                      (np.diag([0.0, 1.0, 1.0, 1.0]), "zero"),
                                      (np.array([[1.0, 0.5, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
                                       "sheared")])
def test_transforms_splats_cannot_take_are_refused_with_one_line(bad, msg):
    with pytest.raises(TransformError, match=msg) as e:
        similarity(bad)
    assert "\n" not in str(e.value)
    s, R, t = similarity(np.diag([3.0, 3.0, 3.0, 1.0]))
    assert s == pytest.approx(3.0) and np.allclose(R, np.eye(3)) and np.allclose(t, 0)
