"""The path-level (video) uncertainty network (research/video_net.py), its data and training
(research/video_*.py) and the auto3r-video research policy (bench/research_policies.py)."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from auto3r.core.uncertainty.network import UQModel, color_input, load_model, save_model
from auto3r.research.video_net import (TemporalMix, VideoUQNet, VideoWeightsError, load_video_model,
                                           save_video_model)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from test_active import _context, replay  # noqa: E402,F401  (the replayed suzanne pools)


@pytest.fixture(autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _randomise_temporal(net: VideoUQNet, seed: int = 0) -> VideoUQNet:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in net.temporal:
            m.proj.weight.copy_(0.05 * torch.randn(m.proj.weight.shape, generator=g))
    return net


@pytest.mark.parametrize("t, size", [(1, (16, 16)), (4, (24, 20)), (8, (64, 64))])
def test_video_net_is_the_image_net_at_initialisation(t, size):
    image = load_model().color
    net = VideoUQNet.from_image(image).eval()
    rgb = torch.rand(2, t, *size, 3, generator=torch.Generator().manual_seed(t))
    with torch.no_grad():
        ref = image(color_input(rgb.flatten(0, 1)))[:, 0].reshape(2, t, *size)
    u = net.predict(rgb)
    assert u.shape == (2, t, *size)
    assert torch.equal(u, ref)


def test_image_net_forward_is_encode_then_decode():
    net = UQModel().color.eval()
    x = torch.randn(3, 3, 20, 28)
    with torch.no_grad():
        assert torch.equal(net(x), net.decode(net.encode(x), x.shape[-2:]))


def test_gradient_reaches_the_temporal_layers():
    net = VideoUQNet.from_image(UQModel().color)
    opt = torch.optim.SGD(net.parameters(), lr=0.1)
    x = torch.randn(2, 4, 3, 16, 16)
    for step in range(2):
        opt.zero_grad()
        net(x).square().mean().backward()
        grads = [(m.proj.weight.grad.abs().sum().item(), m.tconv.weight.grad.abs().sum().item()) for m in net.temporal]
        assert all(p > 0 for p, _ in grads)      # the zero output layer learns first ...
        if step:
            assert all(c > 0 for _, c in grads)  # ... then the temporal conv behind it
        opt.step()


def test_temporal_mix_mixes_only_within_a_sequence():
    m = TemporalMix(4)
    torch.nn.init.normal_(m.proj.weight)
    x = torch.randn(6, 4, 2, 2)                     # 2 sequences of 3 frames
    y = m(x, 3)
    x2 = x.clone()
    x2[3:] += 1.0                                   # change the second sequence only
    assert torch.equal(m(x2, 3)[:3], y[:3])


def test_bad_video_weights_are_one_clear_value_error(tmp_path):
    missing = tmp_path / "none.pt"
    with pytest.raises(ValueError, match="not found"):
        load_video_model(missing)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a torch file")
    with pytest.raises(VideoWeightsError, match="corrupt or unreadable"):
        load_video_model(junk)
    image = save_model(UQModel(), tmp_path / "image.pt")          # an image model is not a video model
    with pytest.raises(ValueError, match="not an Auto3R video uncertainty model"):
        load_video_model(image)
    good = save_video_model(VideoUQNet(), tmp_path / "v.pt")
    blob = torch.load(good, weights_only=True)
    blob["state"].pop(next(iter(blob["state"])))
    torch.save(blob, tmp_path / "cut.pt")
    with pytest.raises(ValueError, match="does not match"):
        load_video_model(tmp_path / "cut.pt")


def test_save_load_round_trip(tmp_path):
    net = _randomise_temporal(VideoUQNet.from_image(load_model().color, info={"note": "x"}))
    back = load_video_model(save_video_model(net, tmp_path / "v.pt"))
    rgb = torch.rand(1, 3, 16, 16, 3)
    assert back.info == {"note": "x"} and torch.equal(back.predict(rgb), net.predict(rgb))


def test_paths_slerp_to_a_near_view():
    from auto3r.research.video_data import VideoDataConfig, make_paths
    rng = np.random.default_rng(0)
    d = rng.normal(size=(20, 3))
    eyes = 2.0 * d / np.linalg.norm(d, axis=1, keepdims=True) + np.array([0, 0, 1.0])
    paths = make_paths(eyes, np.array([0, 0, 1.0]), VideoDataConfig(paths=5, frames=6), rng)
    assert len(paths) == 5
    for s, e, fr in paths:
        assert fr.shape == (6, 3) and s != e
        np.testing.assert_allclose(fr[-1], eyes[e], atol=1e-9)                      # ends at the end view
        np.testing.assert_allclose(np.linalg.norm(fr - [0, 0, 1.0], axis=1), 2.0, rtol=1e-9)


# --- the research policy --------------------------------------------------------------------

@pytest.fixture
def video_policy():
    from auto3r.core.scan.policies import registry
    import research_policies
    names = research_policies.register_all()
    yield research_policies
    for n in names:
        registry._REGISTRY.pop(n, None)


def test_auto3r_video_scores_a_path_mode_context(video_policy, replay, tmp_path):
    from auto3r.core.scan.policies import get_policy
    zero = save_video_model(VideoUQNet.from_image(load_model().color), tmp_path / "zero.pt")
    mixed = save_video_model(_randomise_temporal(VideoUQNet.from_image(load_model().color)), tmp_path / "mixed.pt")
    ctx = _context(replay, [0, 5, 11])
    ctx.available = ctx.available[:12]                  # 3 paths of 4 frames
    paper = get_policy("auto3r-paper").score(ctx)
    np.testing.assert_array_equal(get_policy("auto3r-video", video_weights=str(mixed)).score(ctx), paper)  # views
    ctx.sequence = 4
    # the same maps, batched by whole paths instead (float rounding may differ in the last digits)
    np.testing.assert_allclose(get_policy("auto3r-video", video_weights=str(zero)).score(ctx), paper, rtol=1e-6)
    s = get_policy("auto3r-video", video_weights=str(mixed), batch=6).score(ctx)   # batches of whole paths
    assert s.shape == paper.shape and np.all(np.isfinite(s)) and not np.allclose(s, paper)
    # deterministic, and the same for any batch of whole paths (up to float rounding)
    np.testing.assert_array_equal(s, get_policy("auto3r-video", video_weights=str(mixed), batch=6).score(ctx))
    np.testing.assert_allclose(s, get_policy("auto3r-video", video_weights=str(mixed)).score(ctx), rtol=1e-6)
    with pytest.raises(ValueError, match="video uncertainty"):
        get_policy("auto3r-video", video_weights=str(tmp_path / "none.pt"))


# --- data and training end to end (Blender) -------------------------------------------------

@pytest.mark.blender
def test_video_data_tiny_end_to_end_then_train_and_resume(blender, tmp_path):
    from auto3r.research.__main__ import run
    from auto3r.research import video_data as VD
    from auto3r.research import video_training as VT
    out = tmp_path / "data"
    args = ["uq-video-data", "--out", str(out), "--objects", "2", "--start", "6", "--resolution", "16",
            "--samples", "1", "--views", "8", "--paths", "2", "--frames", "4", "--subsets", "1",
            "--iterations", "20", "--snapshots", "5,20", "--max-train", "3", "--init-points", "200"]
    assert run(args) == 0
    files = VD.list_objects(out)
    assert [f.stem for f in files] == ["obj_00006", "obj_00007"]      # 7: a validation object
    z = VD.load_object(files[0])
    assert z["rgb"].shape == (4, 4, 16, 16, 3) and z["r_target"].shape == (4, 4, 16, 16)
    assert z["ssim"].shape == (4, 4) and np.all((z["ssim"] > -1) & (z["ssim"] <= 1))
    stamp = files[0].stat().st_mtime_ns
    assert run(args) == 0 and files[0].stat().st_mtime_ns == stamp      # resumed: nothing redone
    w = tmp_path / "video.pt"
    state = VT.train(out, w, VT.VideoTrainConfig(epochs=2, batch=2, minutes=1e-9))   # stops after epoch 1
    assert state["epoch"] == 1 and w.exists() and w.with_suffix(".ckpt").exists()
    val = state["history"][-1]["val"]
    assert set(val) == {"T4", "T2"} and np.isfinite(val["T4"]["video"]["l1"])
    assert load_video_model(w).info["epoch"] == 1
    said = []
    state = VT.train(out, w, VT.VideoTrainConfig(epochs=2, batch=2), say=said.append)
    assert state["epoch"] == 2 and any("resuming after epoch 1" in s for s in said)
    with pytest.raises(ValueError, match="another run"):
        VT.train(out, w, VT.VideoTrainConfig(epochs=2, batch=3))
