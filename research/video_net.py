"""The path-level (video) uncertainty network (no bpy): the paper's sequence model (sec. 4.3),
made small for CPUs.

The shipped colour network (network.py's LightUNet: rendered RGB -> U, predicted 1 - SSIM per
pixel) runs on every frame of a sequence, and its encoder's features are mixed over the frames
at the bottleneck and the deepest skip level: features (B*T, C, h, w) -> (B, C, T, h, w) ->
a temporal convolution (kernel 3 over T, replicate padding) -> ReLU -> a 1x1 convolution,
added residually. The 1x1 convolution starts at zero, so an untrained video network gives
exactly the image network's U maps. Input (B, T, 3, H, W), output U maps (B, T, H, W) in [0, 1];
any T >= 1.

Weight files hold the network and how it was trained (``info``); ``load_video_model`` gives one
clear ValueError for a missing, corrupt or foreign file.
"""
from __future__ import annotations

import functools
import io
import os
from pathlib import Path

import torch
from torch import nn
import torch.nn.functional as F

from ..core.uncertainty.network import LIGHT_WIDTHS, LightUNet, color_input

VIDEO_FORMAT = "auto3r-uq-video/1"
DEFAULT_VIDEO_WEIGHTS = Path(__file__).resolve().parents[1] / "core" / "weights" / "auto3r_video.pt"  # none shipped


class TemporalMix(nn.Module):
    """x + proj(relu(tconv(x))) over the frames of each sequence; proj starts at zero."""

    def __init__(self, channels: int, kernel: int = 3):
        super().__init__()
        self.kernel = int(kernel)
        self.tconv = nn.Conv3d(channels, channels, (self.kernel, 1, 1))
        self.proj = nn.Conv3d(channels, channels, 1)
        nn.init.zeros_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)

    def forward(self, x: torch.Tensor, frames: int) -> torch.Tensor:
        bt, c, h, w = x.shape
        y = x.view(bt // frames, frames, c, h, w).transpose(1, 2)          # (B, C, T, h, w)
        p = self.kernel // 2
        z = self.proj(F.relu(self.tconv(F.pad(y, (0, 0, 0, 0, p, p), mode="replicate"))))
        return x + z.transpose(1, 2).reshape(bt, c, h, w)


class VideoUQNet(nn.Module):
    """The image colour net with temporal mixing on its ``levels`` deepest encoder levels."""

    def __init__(self, widths=LIGHT_WIDTHS, levels: int = 2, info: dict | None = None):
        super().__init__()
        self.widths = tuple(int(w) for w in widths)
        self.levels = int(levels)
        if not 0 <= self.levels <= len(self.widths):      # 0: no mixing (a control: the image net alone)
            raise ValueError(f"levels must be in 0..{len(self.widths)}, got {levels}")
        self.image = LightUNet(3, self.widths)
        self.temporal = nn.ModuleList([TemporalMix(w) for w in reversed(self.widths[len(self.widths) - self.levels:])])
        self.info = dict(info or {})

    @classmethod
    def from_image(cls, color_net: LightUNet, levels: int = 2, info: dict | None = None) -> "VideoUQNet":
        """A video net whose image part is a copy of ``color_net`` (network.UQModel.color)."""
        if not isinstance(color_net, LightUNet):
            raise ValueError("the video network starts from a light U-Net colour network")
        net = cls(color_net.widths, levels, info)
        net.image.load_state_dict(color_net.state_dict())
        return net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, T, 3, H, W) network inputs (network.color_input per frame) -> U (B, T, H, W)."""
        b, t = x.shape[:2]
        size = x.shape[-2:]
        skips = self.image.encode(x.flatten(0, 1))
        for k, mix in enumerate(self.temporal):          # bottleneck first
            skips[-1 - k] = mix(skips[-1 - k], t)
        return self.image.decode(skips, size)[:, 0].reshape(b, t, *size)

    @torch.no_grad()
    def predict(self, rgb: torch.Tensor) -> torch.Tensor:
        """rgb (B, T, H, W, 3) in [0, 1] -> U (B, T, H, W)."""
        self.eval()
        dev = next(self.parameters()).device
        b, t = rgb.shape[:2]
        x = color_input(rgb.flatten(0, 1).to(dev)).reshape(b, t, 3, *rgb.shape[2:4])
        return self(x).cpu()


def train_mode(net: VideoUQNet, frozen_bn: bool = True) -> VideoUQNet:
    """Training mode; ``frozen_bn`` keeps the image part's BatchNorm statistics (frames of one
    sequence are alike, so batch statistics would drift from the image net's)."""
    net.train()
    if frozen_bn:
        for m in net.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.eval()
    return net


# --- weight files -------------------------------------------------------------------------------

def save_video_model(net: VideoUQNet, path: str | os.PathLike) -> Path:
    from ..core.fileio import atomic_write_bytes
    buf = io.BytesIO()
    torch.save({"format": VIDEO_FORMAT, "widths": list(net.widths), "levels": net.levels,
                "state": {k: v.cpu() for k, v in net.state_dict().items()}, "info": net.info}, buf)
    return atomic_write_bytes(path, buf.getvalue())


class VideoWeightsError(ValueError):
    """A video weight file is missing, corrupt or not an Auto3R video uncertainty model."""


def load_video_model(path: str | os.PathLike | None = None, device: str | torch.device = "cpu") -> VideoUQNet:
    path = Path(path) if path else DEFAULT_VIDEO_WEIGHTS
    if not path.is_file():
        raise VideoWeightsError(f"video uncertainty weights not found at {path}; train them with "
                                f"'python -m auto3r.research uq-video-train --data DIR --out {path}'")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated zip, pickle garbage, wrong file type ...
        raise VideoWeightsError(f"video uncertainty weights at {path} are corrupt or unreadable "
                                f"({type(e).__name__}); retrain them ('python -m auto3r.research uq-video-train')") from None
    if not isinstance(blob, dict) or blob.get("format") != VIDEO_FORMAT:
        raise VideoWeightsError(f"{path} is not an Auto3R video uncertainty model (expected format {VIDEO_FORMAT})")
    try:
        net = VideoUQNet(blob["widths"], blob["levels"], blob.get("info"))
        net.load_state_dict(blob["state"])
    except (KeyError, RuntimeError, ValueError, TypeError) as e:
        raise VideoWeightsError(f"{path} does not match the video network's architecture: {e}") from None
    return net.to(device).eval()


@functools.lru_cache(maxsize=4)
def _cached(path: str, mtime: float, device: str) -> VideoUQNet:
    return load_video_model(path, device)


def cached_video_model(weights=None, device="cpu") -> VideoUQNet:
    """``load_video_model``, kept while the file is unchanged."""
    path = os.fspath(weights or DEFAULT_VIDEO_WEIGHTS)
    mtime = os.path.getmtime(path) if os.path.exists(path) else 0.0
    return _cached(path, mtime, str(device))
