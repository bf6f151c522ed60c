"""Train the two uncertainty networks on data from ``auto3r uq-data`` (no bpy).

    auto3r uq-train --data DIR --out WEIGHTS.pt [--epochs E] [--minutes M]

L1 loss on both maps (as the paper), AdamW with a cosine learning-rate decay, random flips and
90-degree rotations. Every 8th object is the validation set (never trained on). A checkpoint
(``WEIGHTS.ckpt``: both networks, optimisers, epoch, best validation loss) is written atomically
after every epoch, so an interrupted run resumes; the weights file keeps the epoch with the best
validation loss, with how it was made in ``info``.
"""
from __future__ import annotations

import io
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from . import uqdata as UD
from .fileio import atomic_write_bytes, atomic_write_text
from .uqnet import UQModel, color_input, depth_input, n_params, normalize_depth, save_model


def load_dataset(root, split: str) -> dict:
    """Stack every object's samples of one split ("train" / "val") as tensors."""
    files = UD.list_objects(root)
    keep = [f for f in files if UD.is_validation(int(f.stem.split("_")[1])) == (split == "val")]
    if not keep:
        raise ValueError(f"no {split} objects in {root}: generate at least 8 objects")
    rgb, dn, alpha, r_t, d_t, ssim = [], [], [], [], [], []
    for f in keep:
        z = UD.load_object(f)
        a = torch.from_numpy(z["alpha"].astype(np.float32) / 255)
        dep = torch.from_numpy(z["depth"].astype(np.float32))
        rgb.append(torch.from_numpy(z["rgb"]))
        alpha.append(a)
        dn.append(normalize_depth(dep, a))
        r_t.append(torch.from_numpy(z["r_target"].astype(np.float32) / 255))
        dt = UD.depth_error_target(z["depth"].astype(np.float32), z["alpha"].astype(np.float32) / 255,
                                   z["gt_depth"].astype(np.float32), z["gt_alpha"].astype(np.float32) / 255,
                                   float(z["radius"]))
        d_t.append(torch.from_numpy(dt))
        ssim.append(torch.from_numpy(z["ssim"].astype(np.float32)))
    return {"rgb": torch.cat(rgb), "dn": torch.cat(dn), "alpha": torch.cat(alpha), "r": torch.cat(r_t),
            "d": torch.cat(d_t), "ssim": torch.cat(ssim), "objects": len(keep)}


def _augment(x: torch.Tensor, k: int, flip: bool) -> torch.Tensor:
    x = torch.rot90(x, k, (-2, -1))
    return torch.flip(x, (-1,)) if flip else x


def _batch_inputs(ds, idx):
    rgb = ds["rgb"][idx].float() / 255
    return color_input(rgb), depth_input(ds["dn"][idx], ds["alpha"][idx]), ds["r"][idx][:, None], ds["d"][idx][:, None]


@torch.no_grad()
def evaluate(model: UQModel, ds: dict, batch: int = 128) -> dict:
    model.eval()
    lu, ld, pred_u, pred_d = 0.0, 0.0, [], []
    n = len(ds["rgb"])
    for i in range(0, n, batch):
        idx = torch.arange(i, min(n, i + batch))
        xc, xd, r, d = _batch_inputs(ds, idx)
        u, dd = model.color(xc), model.depth(xd)
        lu += F.l1_loss(u, r, reduction="sum").item()
        ld += F.l1_loss(dd, d, reduction="sum").item()
        pred_u.append(u.mean((1, 2, 3)))
        pred_d.append(dd.mean((1, 2, 3)))
    px = n * ds["rgb"].shape[1] * ds["rgb"].shape[2]
    pu = torch.cat(pred_u).numpy()
    err = 1 - ds["ssim"].numpy()
    from scipy.stats import spearmanr
    return {"l1_color": lu / px, "l1_depth": ld / px,
            "spearman_view_u": float(spearmanr(pu, err).statistic) if n > 2 else float("nan")}


def train(data, out, backbone: str = "light", epochs: int = 30, batch: int = 32, lr: float = 1e-3,
          minutes: float = 0.0, seed: int = 0, widths=None, say=print) -> dict:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    ckpt_path = out.with_suffix(".ckpt")
    t_start = time.perf_counter()
    torch.manual_seed(seed)
    tr, va = load_dataset(data, "train"), load_dataset(data, "val")
    say(f"[auto3r] uq-train: {len(tr['rgb'])} training samples from {tr['objects']} objects, "
        f"{len(va['rgb'])} validation samples from {va['objects']} objects")
    model = UQModel(backbone, widths)
    params = list(model.color.parameters()) + list(model.depth.parameters())
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=1e-4)
    steps_per_epoch = max(1, len(tr["rgb"]) // batch)
    total = epochs * steps_per_epoch
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.5 * (1 + math.cos(math.pi * min(s, total) / total)))
    state = {"epoch": 0, "best": float("inf"), "history": [], "seconds": 0.0, "best_epoch": -1}
    if ckpt_path.exists():
        ck = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        if ck.get("backbone") != backbone or ck.get("epochs") != epochs:
            raise ValueError(f"{ckpt_path} belongs to another run (backbone/epochs differ); delete it to start over")
        model.color.load_state_dict(ck["color"])
        model.depth.load_state_dict(ck["depth"])
        opt.load_state_dict(ck["opt"])
        sched.load_state_dict(ck["sched"])
        state = ck["state"]
        torch.set_rng_state(ck["rng"])
        say(f"[auto3r] uq-train: resuming after epoch {state['epoch']}")
    rng = np.random.default_rng(seed + state["epoch"])
    info = {}
    while state["epoch"] < epochs:
        t0 = time.perf_counter()
        model.train()
        perm = torch.from_numpy(rng.permutation(len(tr["rgb"])))
        run = 0.0
        for s in range(steps_per_epoch):
            idx = perm[s * batch:(s + 1) * batch]
            xc, xd, r, d = _batch_inputs(tr, idx)
            k, flip = int(rng.integers(4)), bool(rng.integers(2))
            xc, xd, r, d = (_augment(t, k, flip) for t in (xc, xd, r, d))
            loss = F.l1_loss(model.color(xc), r) + F.l1_loss(model.depth(xd), d)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            run += loss.item()
        val = evaluate(model, va)
        state["epoch"] += 1
        state["seconds"] += time.perf_counter() - t0
        val_loss = val["l1_color"] + val["l1_depth"]
        state["history"].append({"epoch": state["epoch"], "train_loss": run / steps_per_epoch, **val})
        say(f"[auto3r] uq-train epoch {state['epoch']}/{epochs}: train {run / steps_per_epoch:.4f}  val L1 colour "
            f"{val['l1_color']:.4f} depth {val['l1_depth']:.4f}  view Spearman {val['spearman_view_u']:.3f}  "
            f"({time.perf_counter() - t0:.0f}s)")
        info = {"backbone": backbone, "params_color": n_params(model.color), "params_depth": n_params(model.depth),
                "train_samples": len(tr["rgb"]), "train_objects": tr["objects"], "val_samples": len(va["rgb"]),
                "val_objects": va["objects"], "epochs": state["epoch"], "batch": batch, "lr": lr,
                "train_seconds": state["seconds"], "history": state["history"], "data": str(data),
                "data_config": json.loads((Path(data) / "manifest.json").read_text()).get("config")}
        if val_loss < state["best"]:
            state["best"], state["best_epoch"] = val_loss, state["epoch"]
            model.info = {**info, "best_epoch": state["epoch"], "val": val}
            save_model(model, out)
        buf = io.BytesIO()
        torch.save({"backbone": backbone, "epochs": epochs, "color": model.color.state_dict(),
                    "depth": model.depth.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
                    "state": state, "rng": torch.get_rng_state()}, buf)
        atomic_write_bytes(ckpt_path, buf.getvalue())
        if minutes and (time.perf_counter() - t_start) > 60 * minutes and state["epoch"] < epochs:
            say(f"[auto3r] uq-train: time limit reached after epoch {state['epoch']}; rerun to resume")
            break
    atomic_write_text(out.with_suffix(".json"), json.dumps({**info, "best_epoch": state["best_epoch"],
                                                            "best_val_loss": state["best"]}, indent=1))
    return state
