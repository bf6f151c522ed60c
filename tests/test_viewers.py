"""Exported assets in a real web viewer: Spark (three.js) in headless Chromium draws what the core
rasterizer draws, from the same camera, for the .ply (3DGS axes) and the .spz (RUB) the product
writes (tools/webview/spark_render.py; bench/viewers.py measures it on a trained scan).

Skipped, with the reason, where Chromium or node/npm is missing (or the pinned node modules cannot
be installed); about 10-20 s with the modules installed."""
from __future__ import annotations

import sys

import numpy as np
import pytest
import torch

from auto3r.core.assets.asset import GaussianAsset
from auto3r.core.assets.formats import write_gaussians
from auto3r.core.cameras import Camera, look_at
from auto3r.core.metrics import psnr
from auto3r.core.render import render

from conftest import REPO

sys.path.insert(0, str(REPO / "tools" / "webview"))
import spark_render as SR  # noqa: E402


def _asset(n: int = 400, seed: int = 0) -> GaussianAsset:
    """An asymmetric blob whose colour follows position (a flipped or mirrored axis shows), SH
    degree 1 (view-dependent colour)."""
    rng = np.random.default_rng(seed)
    means = rng.uniform(-1, 1, (n, 3)) * [1.0, 0.6, 0.8] + [0.2, 0.0, 0.3] * (rng.random((n, 1)) > 0.7)
    rgb = np.clip(0.5 + 0.45 * means / np.abs(means).max(0), 0.05, 0.95)
    q = rng.normal(size=(n, 4))
    return GaussianAsset(means=means, scales_log=np.log(rng.uniform(0.04, 0.12, (n, 3))),
                         quats=q / np.linalg.norm(q, axis=1, keepdims=True),
                         opacity_logit=rng.uniform(-1.0, 3.0, n), sh_dc=(rgb - 0.5) / 0.28209479177387814,
                         sh_rest=rng.normal(0, 0.08, (n, 3, 3)))


def _rasterize(a: GaussianAsset, cam: Camera) -> np.ndarray:
    t = lambda x: torch.as_tensor(np.ascontiguousarray(x, np.float32))  # noqa: E731
    sh = np.concatenate([a.sh_dc[:, None], a.sh_rest], 1)
    return render(t(a.means), t(a.quats), t(a.scales), t(a.opacity), cam, sh=t(sh), sh_degree=a.sh_degree,
                  background=(1.0, 1.0, 1.0)).color.numpy()


def test_spark_draws_what_the_rasterizer_draws(tmp_path):
    if SR.find_chromium() is None:
        pytest.skip("Chromium is not installed (apt-get install chromium): no browser to run Spark in")
    try:
        SR.ensure_modules()
    except SR.SparkUnavailable as e:
        pytest.skip(f"Spark's node modules are unavailable: {e}")
    asset = _asset()
    cams = [Camera.from_fov(look_at(eye, [0.0, 0.0, 0.0]), 256, 256, 45.0)
            for eye in ([2.6, -3.2, 1.6], [-3.0, 1.0, -1.5])]
    refs = [_rasterize(asset, c) for c in cams]
    for name, axes in (("asset.ply", "3dgs"), ("asset.spz", "rub")):
        path = write_gaussians(tmp_path / name, asset)
        assert SR.axes_of(path) == axes
        imgs = SR.render_many(path, cams)
        for img, ref, cam in zip(imgs, refs, cams):
            assert img.shape == (cam.height, cam.width, 3)
            assert psnr(img, ref) >= 25.0, f"{name}: Spark {psnr(img, ref):.2f} dB against the rasterizer"
            assert (img < 0.9).any(axis=-1).mean() > 0.05      # the object is in view, not a blank frame
