"""Train the video uncertainty network on data from ``uq-video-data`` (no bpy).

    python -m auto3r.research uq-video-train --data DIR --out WEIGHTS.pt [--epochs E]

Starts from the shipped image model's colour net (research/video_net.py: the temporal layers
start at zero, so epoch 0 is the image net). L1 on the R maps (1 - SSIM per pixel), AdamW with a
cosine decay, the same random flip and 90-degree rotation on every frame of a sequence; half of
the batches take every second frame (4 of 8, ending at the path's end, as path mode's 4 frames).
BatchNorm statistics stay the image net's. Every 8th object is the validation set. A checkpoint
(WEIGHTS.ckpt) is written atomically after every epoch, so a rerun resumes; the weights file
keeps the epoch with the best validation L1.

The validation report compares the video net with the image net applied frame by frame (the
baseline path mode uses today): per-frame L1, the Spearman over all paths between the path's
mean predicted U and its true mean error (1 - mean SSIM of its frames), and within each
snapshot (one reconstruction state, its 8 paths): the mean Spearman and how often the top path
is the truly worst, for the mean U and for the policy's full score (the depth net's maps from
the image model in both).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, replace
import io
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from . import video_data as VD
from ..core.fileio import atomic_write_bytes, atomic_write_text
from ..core.uncertainty.network import color_input, depth_input, load_model, n_params, normalize_depth
from ..core.uncertainty.score import LAM2_DIVISOR, view_scores
from .video_net import VideoUQNet, save_video_model, train_mode

STRIDES = (1, 2)   # evaluated (and trained) frame strides: all 8 frames, and every second (4)


@dataclass
class VideoTrainConfig:
    epochs: int = 4
    batch: int = 4                  # sequences per batch
    lr: float = 3e-4                # AdamW, cosine schedule over all epochs
    minutes: float = 0.0            # stop (resumably) after this many minutes; 0: no limit
    seed: int = 0
    init: str | None = None         # the image model (default: the shipped weights)
    levels: int = 2                 # temporal mixing levels (0: a control, the image net fine-tuned alone)
    freeze_image: bool = False      # train only the temporal layers
    subsample: float = 0.5          # share of batches on every second frame


def load_split(root, split: str) -> dict:
    """Every sequence of one split ("train" / "val"): uint8 images, targets, groups."""
    rows = {k: [] for k in ("rgb", "r", "depth", "alpha", "ssim", "group", "iteration")}
    root = Path(root)
    budget = float(json.loads((root / "manifest.json").read_text())["config"]["iterations"])
    n_obj = n_groups = 0
    for f in VD.list_objects(root):
        if VD.is_validation(int(f.stem.split("_")[1])) != (split == "val"):
            continue
        z = VD.load_object(f)
        n_obj += 1
        for k, src in (("rgb", "rgb"), ("r", "r_target"), ("alpha", "alpha"), ("ssim", "ssim")):
            rows[k].append(torch.from_numpy(z[src]))
        rows["depth"].append(torch.from_numpy(z["depth"].astype(np.float32)))
        key = z["subset"].astype(np.int64) * 1_000_000 + z["iteration"].astype(np.int64)
        _, inv = np.unique(key, return_inverse=True)
        rows["group"].append(torch.from_numpy(inv.reshape(-1) + n_groups))
        n_groups += int(inv.max()) + 1
        rows["iteration"].append(torch.from_numpy(z["iteration"].astype(np.float32) * (30000.0 / budget)))
    if not n_obj:
        raise ValueError(f"no {split} objects in {root}: generate at least 8 objects")
    out = {k: torch.cat(v) for k, v in rows.items()}
    out.update(objects=n_obj, groups=n_groups)
    return out


def frames_of(t: int, stride: int) -> list[int]:
    """The frames a stride keeps, ending at the last (the path's end)."""
    return list(range(t - 1, -1, -stride))[::-1]


def _inputs(ds, idx, frames):
    rgb = ds["rgb"][idx][:, frames].float() / 255                 # (B, T, H, W, 3)
    b, t = rgb.shape[:2]
    x = color_input(rgb.flatten(0, 1)).reshape(b, t, 3, *rgb.shape[2:4])
    return x, ds["r"][idx][:, frames].float() / 255


def _augment(x: torch.Tensor, k: int, flip: bool) -> torch.Tensor:
    x = torch.rot90(x, k, (-2, -1))
    return torch.flip(x, (-1,)) if flip else x


def _train_epoch(net, opt, sched, tr, cfg: VideoTrainConfig, rng) -> float:
    train_mode(net)
    perm = torch.from_numpy(rng.permutation(len(tr["rgb"])))
    n, run, t = max(1, len(perm) // cfg.batch), 0.0, tr["rgb"].shape[1]
    for s in range(n):
        frames = frames_of(t, 2 if rng.random() < cfg.subsample else 1)
        x, r = _inputs(tr, perm[s * cfg.batch:(s + 1) * cfg.batch], frames)
        k, flip = int(rng.integers(4)), bool(rng.integers(2))
        x, r = _augment(x, k, flip), _augment(r, k, flip)
        loss = F.l1_loss(net(x), r)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        run += loss.item()
    return run / n


@torch.no_grad()
def predict_u(net, ds, frames, batch: int = 8) -> torch.Tensor:
    """U maps (S, T', H, W) of every sequence (the frames ``frames``)."""
    net.eval()
    out = []
    for i in range(0, len(ds["rgb"]), batch):
        x, _ = _inputs(ds, torch.arange(i, min(len(ds["rgb"]), i + batch)), frames)
        out.append(net(x))
    return torch.cat(out)


@torch.no_grad()
def depth_maps(image_model, ds, batch: int = 64) -> tuple[torch.Tensor, torch.Tensor]:
    """The image model's depth-net maps d and the normalised depth D, (S, T, H, W) each."""
    image_model.eval()
    s, t, h, w = ds["depth"].shape
    a = ds["alpha"].float().reshape(-1, h, w) / 255
    dn = normalize_depth(ds["depth"].reshape(-1, h, w), a)
    d = torch.cat([image_model.depth(depth_input(dn[i:i + batch], a[i:i + batch]))[:, 0]
                   for i in range(0, len(dn), batch)])
    return d.reshape(s, t, h, w), dn.reshape(s, t, h, w)


def within_snapshot(score: np.ndarray, err: np.ndarray, group: np.ndarray) -> dict:
    """Per snapshot (its paths): Spearman(score, true error), whether the top-scored path is the
    truly worst (top-1) or among the worst two (top-2), and the regret (the worst path's true
    error minus the chosen one's); means and the per-snapshot Spearman values."""
    from scipy.stats import spearmanr
    rhos, top1, top2, regret = [], [], [], []
    for g in np.unique(group):
        m = group == g
        if m.sum() < 3 or np.ptp(err[m]) == 0:
            continue
        rhos.append(float(spearmanr(score[m], err[m]).statistic))
        order = np.argsort(-err[m])
        pick = int(np.argmax(score[m]))
        top1.append(float(pick == order[0]))
        top2.append(float(pick in order[:2]))
        regret.append(float(err[m][order[0]] - err[m][pick]))
    return {"rho": float(np.nanmean(rhos)) if rhos else None, "top1": float(np.mean(top1)) if top1 else None,
            "top2": float(np.mean(top2)) if top2 else None, "regret": float(np.mean(regret)) if regret else None,
            "rhos": rhos}


def path_metrics(U: torch.Tensor, ds: dict, frames, d: torch.Tensor, dn: torch.Tensor) -> dict:
    """Validation metrics of the U maps ``U`` (S, T', H, W) of the frames ``frames``."""
    from scipy.stats import spearmanr
    R = ds["r"][:, frames].float() / 255
    err = (1 - ds["ssim"][:, frames].double().mean(1)).numpy()      # the path's true mean error
    mean_u = U.double().mean((1, 2, 3)).numpy()
    s, t, h, w = U.shape
    lam2 = (ds["iteration"][:, None].expand(s, t).reshape(-1) / LAM2_DIVISOR)[:, None, None]
    full = view_scores(U.reshape(-1, h, w), d[:, frames].reshape(-1, h, w), dn[:, frames].reshape(-1, h, w),
                       0.0, "full", lam2=lam2).reshape(s, t).double().mean(1).numpy()
    group = ds["group"].numpy()
    return {"l1": float((U - R).abs().mean()), "spearman_paths": float(spearmanr(mean_u, err).statistic),
            "within_mean_u": within_snapshot(mean_u, err, group), "within_full": within_snapshot(full, err, group)}


def evaluate(net, image_net, va: dict, depth: tuple) -> dict:
    """Both networks on the validation sequences, for every stride: {stride: {video, image}}."""
    t = va["rgb"].shape[1]
    out = {}
    for stride in STRIDES:
        fr = frames_of(t, stride)
        out[f"T{len(fr)}"] = {"video": path_metrics(predict_u(net, va, fr), va, fr, *depth),
                              "image": path_metrics(predict_u(image_net, va, fr), va, fr, *depth)}
    return out


def _resume(ckpt_path: Path, cfg: VideoTrainConfig, net, opt, sched, say) -> dict | None:
    if not ckpt_path.exists():
        return None
    ck = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    if ck.get("config") != asdict(cfg) | {"minutes": ck.get("config", {}).get("minutes")}:
        raise ValueError(f"{ckpt_path} belongs to another run (settings differ); delete it to start over")
    net.load_state_dict(ck["net"])
    opt.load_state_dict(ck["opt"])
    sched.load_state_dict(ck["sched"])
    torch.set_rng_state(ck["rng"])
    say(f"[auto3r] uq-video-train: resuming after epoch {ck['state']['epoch']}")
    return ck["state"]


def _save_checkpoint(ckpt_path: Path, cfg: VideoTrainConfig, net, opt, sched, state: dict) -> None:
    buf = io.BytesIO()
    torch.save({"config": asdict(cfg), "net": net.state_dict(), "opt": opt.state_dict(),
                "sched": sched.state_dict(), "state": state, "rng": torch.get_rng_state()}, buf)
    atomic_write_bytes(ckpt_path, buf.getvalue())


def _num(x) -> str:
    return "n/a" if x is None or not np.isfinite(x) else f"{x:.3f}"


def _brief(ev: dict) -> str:
    parts = []
    for key, row in ev.items():
        v, i = row["video"], row["image"]
        parts.append(f"{key}: L1 {v['l1']:.4f}/{i['l1']:.4f} path rho {_num(v['spearman_paths'])}/"
                     f"{_num(i['spearman_paths'])} within(full) {_num(v['within_full']['rho'])}/"
                     f"{_num(i['within_full']['rho'])}")
    return "  ".join(parts) + "  (video/image)"


def _setup(data, cfg: VideoTrainConfig, say):
    tr, va = load_split(data, "train"), load_split(data, "val")
    say(f"[auto3r] uq-video-train: {len(tr['rgb'])} training sequences from {tr['objects']} objects, "
        f"{len(va['rgb'])} validation sequences from {va['objects']} objects")
    image_model = load_model(cfg.init)
    image_net = VideoUQNet.from_image(image_model.color, levels=0)
    net = VideoUQNet.from_image(image_model.color, levels=cfg.levels)
    params = list(net.temporal.parameters()) if cfg.freeze_image else list(net.parameters())
    if not params:
        raise ValueError("nothing to train: levels 0 with freeze_image")
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=1e-4)
    total = cfg.epochs * max(1, len(tr["rgb"]) // cfg.batch)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.5 * (1 + math.cos(math.pi * min(s, total) / total)))
    return tr, va, image_model, image_net, net, opt, sched


def train(data, out, config: VideoTrainConfig | None = None, say=print, **options) -> dict:
    """Train the video net on ``data`` and write the best epoch's weights to ``out`` (and the
    validation report to ``out``.json); a checkpoint every epoch makes a rerun resume."""
    cfg = replace(config or VideoTrainConfig(), **options)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    ckpt_path = out.with_suffix(".ckpt")
    t_start = time.perf_counter()
    torch.manual_seed(cfg.seed)
    tr, va, image_model, image_net, net, opt, sched = _setup(data, cfg, say)
    depth = depth_maps(image_model, va)
    state = _resume(ckpt_path, cfg, net, opt, sched, say)
    if state is None:
        ev = evaluate(net, image_net, va, depth)
        say(f"[auto3r] uq-video-train epoch 0 (the image net): {_brief(ev)}")
        state = {"epoch": 0, "best": float("inf"), "best_epoch": 0, "seconds": 0.0, "history": [{"epoch": 0, "val": ev}]}
    rng = np.random.default_rng(cfg.seed + state["epoch"])
    while state["epoch"] < cfg.epochs:
        t0 = time.perf_counter()
        loss = _train_epoch(net, opt, sched, tr, cfg, rng)
        ev = evaluate(net, image_net, va, depth)
        state["epoch"] += 1
        state["seconds"] += time.perf_counter() - t0
        state["history"].append({"epoch": state["epoch"], "train_loss": loss, "val": ev})
        say(f"[auto3r] uq-video-train epoch {state['epoch']}/{cfg.epochs}: train {loss:.4f}  {_brief(ev)}  "
            f"({time.perf_counter() - t0:.0f}s)")
        val = float(np.mean([row["video"]["l1"] for row in ev.values()]))
        if val < state["best"]:
            state["best"], state["best_epoch"] = val, state["epoch"]
            net.info = {"config": asdict(cfg), "data": str(data), "train_sequences": len(tr["rgb"]),
                        "train_objects": tr["objects"], "val_objects": va["objects"], "epoch": state["epoch"],
                        "params": n_params(net), "val": ev}
            save_video_model(net, out)
        _save_checkpoint(ckpt_path, cfg, net, opt, sched, state)
        if cfg.minutes and (time.perf_counter() - t_start) > 60 * cfg.minutes and state["epoch"] < cfg.epochs:
            say(f"[auto3r] uq-video-train: time limit reached after epoch {state['epoch']}; rerun to resume")
            break
    atomic_write_text(out.with_suffix(".json"), json.dumps({"config": asdict(cfg), "best_epoch": state["best_epoch"],
                                                            "best_val_l1": state["best"], "seconds": state["seconds"],
                                                            "history": state["history"]}, indent=1))
    return state
