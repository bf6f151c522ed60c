"""The Auto3R uncertainty networks (no bpy): two image-to-image networks,

* colour network: rendered RGB (3 channels)          -> U, predicted render uncertainty (1 - SSIM)
* depth network:  normalised rendered depth + alpha  -> d, predicted depth error

Backbones: ``light`` (default, a small U-Net, about 0.5M parameters per network, made for CPUs)
and ``resnet50`` (the paper's design: a ResNet-50 encoder without pool/fc, 1x1 conv 2048 -> 512,
five stride-2 transposed convolutions 512 -> 256 -> 128 -> 64 -> 32 -> 1 with BatchNorm + ReLU,
resized to the input). Outputs pass through a sigmoid, so they lie in [0, 1]. No pretrained
weights: everything is trained from scratch by the research pipeline (research/training.py).

Weight files hold both networks, their architecture and how they were trained; ``load_model``
gives a clear error for a missing, truncated or foreign file.
"""
from __future__ import annotations

import functools
import io
import os
from pathlib import Path

import torch
from torch import nn
import torch.nn.functional as F

WEIGHTS_FORMAT = "auto3r-uq/1"
DEFAULT_WEIGHTS = Path(__file__).resolve().parents[1] / "weights" / "auto3r_uq.pt"
BACKBONES = ("light", "resnet50")
LIGHT_WIDTHS = (8, 16, 32, 64, 128)
HEAD_BIAS = -2.0  # sigmoid(-2) = 0.12: start near the mean target (most pixels are well rendered)


# --- inputs ---------------------------------------------------------------------------------

def normalize_depth(depth: torch.Tensor, alpha: torch.Tensor, trim: float = 0.1, fg: float = 0.5) -> torch.Tensor:
    """The paper's robust per-view depth normalisation, batched: (B, H, W) -> (B, H, W).

    Expected depth z = depth / alpha on pixels that see the object (alpha > fg); the 10 %
    trimmed min/max of those pixels map z to [0, 1] (clipped), then (x + 0.5) / 1.5 maps it to
    [1/3, 1]. Pixels that do not see the object get 0. A view without any such pixel is all 0.
    """
    if depth.dim() == 2:
        return normalize_depth(depth[None], alpha[None], trim, fg)[0]
    z = depth / alpha.clamp_min(1e-6)
    mask = alpha > fg
    out = torch.zeros_like(z)
    for b in range(z.shape[0]):
        v = z[b][mask[b]]
        if v.numel() == 0:
            continue
        lo, hi = torch.quantile(v.float(), torch.tensor([trim, 1 - trim], dtype=torch.float32)).to(z.dtype)
        x = ((z[b] - lo) / (hi - lo).clamp_min(1e-8)).clamp(0, 1)
        out[b] = torch.where(mask[b], (x + 0.5) / 1.5, torch.zeros_like(x))
    return out


def color_input(rgb: torch.Tensor) -> torch.Tensor:
    """(B, H, W, 3) in [0, 1] -> network input (B, 3, H, W)."""
    return rgb.permute(0, 3, 1, 2) - 0.5


def depth_input(dn: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """normalised depth (B, H, W) and alpha (B, H, W) -> network input (B, 2, H, W)."""
    return torch.stack([dn, alpha], 1) - 0.5


# --- light U-Net ------------------------------------------------------------------------------

def _block(cin, cout):
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
                         nn.Conv2d(cout, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class LightUNet(nn.Module):
    """A U-Net (five levels by default); any input size (padded internally)."""

    def __init__(self, in_ch: int, widths=LIGHT_WIDTHS):
        super().__init__()
        self.widths = tuple(int(w) for w in widths)
        w = self.widths
        self.stem = nn.Sequential(nn.Conv2d(in_ch, w[0], 3, padding=1, bias=False), nn.BatchNorm2d(w[0]),
                                  nn.ReLU(inplace=True))
        self.down = nn.ModuleList([_block(w[i], w[i + 1]) for i in range(len(w) - 1)])
        self.up = nn.ModuleList([_block(w[i + 1] + w[i], w[i]) for i in reversed(range(len(w) - 1))])
        self.head = nn.Conv2d(w[0], 1, 1)
        nn.init.constant_(self.head.bias, HEAD_BIAS)

    def forward(self, x):
        return self.decode(self.encode(x), x.shape[-2:])

    def encode(self, x) -> list:
        """The encoder's features per level, finest first (the input padded to a multiple of the
        deepest stride); the last is the bottleneck. ``decode`` turns them into the output."""
        h, wd = x.shape[-2:]
        m = 2 ** (len(self.widths) - 1)
        ph, pw = (-h) % m, (-wd) % m
        if ph or pw:
            x = F.pad(x, (0, pw, 0, ph), mode="replicate")
        skips = [self.stem(x)]
        for d in self.down:
            skips.append(d(F.max_pool2d(skips[-1], 2)))
        return skips

    def decode(self, skips: list, size) -> torch.Tensor:
        """``encode``'s features -> the output (B, 1, H, W) for an input of ``size`` (H, W)."""
        skips = list(skips)
        y = skips.pop()
        for u in self.up:
            s = skips.pop()
            y = u(torch.cat([F.interpolate(y, size=s.shape[-2:], mode="bilinear", align_corners=False), s], 1))
        return torch.sigmoid(self.head(y))[..., :size[0], :size[1]]


# --- ResNet-50 (the paper's backbone) ----------------------------------------------------------

class _Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, cin, width, stride):
        super().__init__()
        cout = width * 4
        self.body = nn.Sequential(
            nn.Conv2d(cin, width, 1, bias=False), nn.BatchNorm2d(width), nn.ReLU(inplace=True),
            nn.Conv2d(width, width, 3, stride, 1, bias=False), nn.BatchNorm2d(width), nn.ReLU(inplace=True),
            nn.Conv2d(width, cout, 1, bias=False), nn.BatchNorm2d(cout))
        self.skip = (nn.Identity() if stride == 1 and cin == cout else
                     nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout)))

    def forward(self, x):
        return F.relu(self.body(x) + self.skip(x))


class ResNet50UQ(nn.Module):
    """ResNet-50 encoder (stride 32) + 1x1 2048->512 + five ConvTranspose2d(k4, s2, p1) up to 1."""

    def __init__(self, in_ch: int):
        super().__init__()
        layers = [nn.Conv2d(in_ch, 64, 7, 2, 3, bias=False), nn.BatchNorm2d(64), nn.ReLU(inplace=True),
                  nn.MaxPool2d(3, 2, 1)]
        cin = 64
        for width, n, stride in ((64, 3, 1), (128, 4, 2), (256, 6, 2), (512, 3, 2)):
            for i in range(n):
                layers.append(_Bottleneck(cin, width, stride if i == 0 else 1))
                cin = width * 4
        self.encoder = nn.Sequential(*layers)
        self.reduce = nn.Conv2d(2048, 512, 1)
        dec, chans = [], (512, 256, 128, 64, 32, 1)
        for i in range(5):
            dec.append(nn.ConvTranspose2d(chans[i], chans[i + 1], 4, 2, 1))
            if i < 4:
                dec += [nn.BatchNorm2d(chans[i + 1]), nn.ReLU(inplace=True)]
        self.decoder = nn.Sequential(*dec)
        nn.init.constant_(dec[-1].bias, HEAD_BIAS)

    def forward(self, x):
        h, w = x.shape[-2:]
        y = self.decoder(self.reduce(self.encoder(x)))
        return torch.sigmoid(F.interpolate(y, size=(h, w), mode="bilinear", align_corners=False))


def make_net(backbone: str, in_ch: int, widths=None) -> nn.Module:
    if backbone == "light":
        return LightUNet(in_ch, widths or LIGHT_WIDTHS)
    if backbone == "resnet50":
        return ResNet50UQ(in_ch)
    raise ValueError(f"unknown backbone {backbone!r}; choose one of {', '.join(BACKBONES)}")


def n_params(m: nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


class UQModel(nn.Module):
    """Both networks. ``predict`` takes renders and returns (U, d) maps in [0, 1]."""

    def __init__(self, backbone: str = "light", widths=None, info: dict | None = None):
        super().__init__()
        self.backbone = backbone
        self.widths = tuple(widths) if widths else None
        self.color = make_net(backbone, 3, widths)
        self.depth = make_net(backbone, 2, widths)
        self.info = dict(info or {})

    @torch.no_grad()
    def predict(self, rgb: torch.Tensor, depth: torch.Tensor, alpha: torch.Tensor, batch: int = 64, tta: int = 1):
        """rgb (B,H,W,3), depth (B,H,W) (alpha-weighted, as rendered), alpha (B,H,W) ->
        (U (B,H,W), d (B,H,W), normalised depth (B,H,W)). ``tta`` 2 or 4: the mean over the
        image and its flips (horizontal; and vertical, both), as the training augmented them."""
        if tta not in TTA_FLIPS:
            raise ValueError(f"tta must be one of {', '.join(map(str, TTA_FLIPS))}, got {tta}")
        self.eval()
        dev = next(self.parameters()).device
        dn = normalize_depth(depth, alpha)
        us, ds = [], []
        for i in range(0, rgb.shape[0], batch):
            sl = slice(i, i + batch)
            r, z, a = rgb[sl].to(dev), dn[sl].to(dev), alpha[sl].to(dev)
            u = dd = 0.0
            for f in TTA_FLIPS[tta]:   # dims 1, 2 are H, W of the (B,H,W) maps and the (B,H,W,3) rgb
                def fl(x):
                    return x.flip(f) if f else x
                u = u + fl(self.color(color_input(fl(r)))[:, 0])
                dd = dd + fl(self.depth(depth_input(fl(z), fl(a)))[:, 0])
            us.append((u / len(TTA_FLIPS[tta])).cpu())
            ds.append((dd / len(TTA_FLIPS[tta])).cpu())
        return torch.cat(us), torch.cat(ds), dn


# test-time augmentation: the flips (dims of a (B,H,W) map) whose predictions are averaged
TTA_FLIPS = {1: [()], 2: [(), (2,)], 4: [(), (2,), (1,), (1, 2)]}


# --- weight files -------------------------------------------------------------------------------

def save_model(model: UQModel, path: str | os.PathLike) -> Path:
    from ..fileio import atomic_write_bytes
    buf = io.BytesIO()
    torch.save({"format": WEIGHTS_FORMAT, "backbone": model.backbone, "widths": model.widths,
                "color": {k: v.cpu() for k, v in model.color.state_dict().items()},
                "depth": {k: v.cpu() for k, v in model.depth.state_dict().items()},
                "info": model.info}, buf)
    return atomic_write_bytes(path, buf.getvalue())


class WeightsError(ValueError):
    """A weight file is missing, corrupt or not an Auto3R uncertainty model."""


def load_model(path: str | os.PathLike | None = None, device: str | torch.device = "cpu") -> UQModel:
    path = Path(path) if path else DEFAULT_WEIGHTS
    if not path.is_file():
        raise WeightsError(f"uncertainty model weights not found at {path}; train them with "
                           f"'python -m auto3r.research uq-train --data DIR --out {path}' or reinstall Auto3R")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated zip, pickle garbage, wrong file type ...
        raise WeightsError(f"uncertainty model weights at {path} are corrupt or unreadable "
                           f"({type(e).__name__}); retrain them ('python -m auto3r.research uq-train') or reinstall Auto3R") from None
    if not isinstance(blob, dict) or blob.get("format") != WEIGHTS_FORMAT:
        raise WeightsError(f"{path} is not an Auto3R uncertainty model (expected format {WEIGHTS_FORMAT})")
    try:
        model = UQModel(blob["backbone"], blob.get("widths"), blob.get("info"))
        model.color.load_state_dict(blob["color"])
        model.depth.load_state_dict(blob["depth"])
    except (KeyError, RuntimeError, ValueError) as e:
        raise WeightsError(f"{path} does not match the {blob.get('backbone')!r} architecture: {e}") from None
    return model.to(device).eval()


@functools.lru_cache(maxsize=4)
def _cached(path: str, mtime: float, device: str) -> UQModel:
    return load_model(path, device)


def cached_model(weights=None, device="cpu") -> UQModel:
    """``load_model``, kept while the file is unchanged (policies and the estimate share one copy)."""
    path = os.fspath(weights or DEFAULT_WEIGHTS)
    mtime = os.path.getmtime(path) if os.path.exists(path) else 0.0
    return _cached(path, mtime, str(device))
