"""Train the two uncertainty networks on data from ``uq-data`` (no bpy).

    python -m auto3r.research uq-train --data DIR --out WEIGHTS.pt [--epochs E] [--minutes M]

L1 loss on both maps (as the paper); optionally (``--rank-weight``) a ranking term: batches are
then whole snapshots (every held-out view rendered from one reconstruction state), and a pairwise
logistic loss asks the full Auto3R view score (core/uncertainty/score.py, from both predicted maps) to order
those views as their true error (1 - SSIM) does, since the policy only uses that order. AdamW with
a cosine learning-rate decay, random flips and 90-degree rotations. Several data folders (e.g.
``--mode subsets`` and ``--mode active`` data) can be combined; ``--init`` fine-tunes.

Every 8th object is the validation set (never trained on). A checkpoint (``WEIGHTS.ckpt``: both
networks, optimisers, epoch, best validation loss) is written atomically after every epoch, so an
interrupted run resumes; the weights file keeps the epoch with the best validation loss, with how
it was made in ``info``.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import io
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from . import data as UD
from ..core.fileio import atomic_write_bytes, atomic_write_text
from ..core.uncertainty.network import UQModel, color_input, depth_input, load_model, n_params, normalize_depth, save_model
from ..core.uncertainty.score import LAM2_DIVISOR, view_scores


def _roots(data) -> list[Path]:
    if isinstance(data, (str, Path)):
        data = [d for d in str(data).split(",") if d]
    return [Path(d) for d in data]


def load_dataset(data, split: str) -> dict:
    """Stack every object's samples of one split ("train" / "val") as tensors; ``data`` is a folder,
    a comma-separated list of folders, or a list. ``group`` numbers the snapshots (one
    reconstruction state), ``lam2`` is the score's depth weight at the snapshot's iteration."""
    rgb, dn, alpha, r_t, d_t, ssim, group, lam2 = [], [], [], [], [], [], [], []
    n_obj, n_groups = 0, 0
    for root in _roots(data):
        files = UD.list_objects(root)
        budget = float(json.loads((root / "manifest.json").read_text())["config"]["iterations"])
        keep = [f for f in files if UD.is_validation(int(f.stem.split("_")[1])) == (split == "val")]
        n_obj += len(keep)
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
            key = z["subset"].astype(np.int64) * 1_000_000 + z["iteration"].astype(np.int64)
            _, inv = np.unique(key, return_inverse=True)
            group.append(torch.from_numpy(inv.reshape(-1) + n_groups))
            n_groups += int(inv.max()) + 1
            # the policy's lam2: the iteration on the paper's 30k scale / 40000
            lam2.append(torch.from_numpy(z["iteration"].astype(np.float32) * (30000.0 / budget) / LAM2_DIVISOR))
    if not n_obj:
        raise ValueError(f"no {split} objects in {', '.join(map(str, _roots(data)))}: generate at least 8 objects")
    return {"rgb": torch.cat(rgb), "dn": torch.cat(dn), "alpha": torch.cat(alpha), "r": torch.cat(r_t),
            "d": torch.cat(d_t), "ssim": torch.cat(ssim), "group": torch.cat(group), "lam2": torch.cat(lam2),
            "objects": n_obj, "groups": n_groups}


def full_scores(u: torch.Tensor, dd: torch.Tensor, dn: torch.Tensor, lam2: torch.Tensor) -> torch.Tensor:
    """The policy's full Auto3R score per view, as a per-pixel mean (u, dd: (B,1,H,W))."""
    return view_scores(u[:, 0], dd[:, 0], dn, 0.0, "full", lam2=lam2[:, None, None]) / (dn.shape[-1] * dn.shape[-2])


def ranking_loss(s: torch.Tensor, err: torch.Tensor, group: torch.Tensor, margin: float = 0.005) -> torch.Tensor:
    """Pairwise logistic loss within snapshots: a view with more true error should score higher.
    Scores are scaled by their snapshot's spread (detached), pairs weighted by the error gap."""
    same = group[:, None] == group[None, :]
    gap = err[:, None] - err[None, :]
    w = torch.where(same & (gap > margin), gap, torch.zeros_like(gap))
    if w.sum() <= 0:
        return s.sum() * 0
    _, g = torch.unique(group, return_inverse=True)
    sd = s.detach()
    hi = torch.full((int(g.max()) + 1,), -torch.inf).scatter_reduce(0, g, sd, "amax")
    lo = torch.full((int(g.max()) + 1,), torch.inf).scatter_reduce(0, g, sd, "amin")
    spread = hi - lo
    scale = (spread[g] + 1e-3)[:, None]
    x = (s[:, None] - s[None, :]) / scale
    return (w * F.softplus(-4 * x)).sum() / w.sum()


def group_batches(group: torch.Tensor, batch: int, rng: np.random.Generator) -> list[torch.Tensor]:
    """Batches of whole snapshots, about ``batch`` samples each, in random order."""
    order = rng.permutation(int(group.max()) + 1)
    members = [[] for _ in range(len(order))]
    for i, g in enumerate(group.tolist()):
        members[g].append(i)
    out, cur = [], []
    for g in order:
        cur += members[g]
        if len(cur) >= batch:
            out.append(torch.tensor(cur))
            cur = []
    if cur:
        out.append(torch.tensor(cur))
    return out


def within_snapshot_spearman(score: np.ndarray, err: np.ndarray, group: np.ndarray):
    """Mean Spearman(score, true error) over snapshots, and how often the argmax is a top-2 view
    (None, None when no snapshot has 3 views with different errors)."""
    from scipy.stats import spearmanr
    rhos, hits = [], []
    for g in np.unique(group):
        m = group == g
        if m.sum() < 3 or np.ptp(err[m]) == 0:
            continue
        rhos.append(spearmanr(score[m], err[m]).statistic)
        top2 = np.argsort(-err[m])[:2]
        hits.append(float(np.argmax(score[m]) in top2))
    if not hits:
        return None, None
    return float(np.nanmean(rhos)), float(np.mean(hits))


def _num(x, digits=3) -> str:
    return "n/a" if x is None else f"{x:.{digits}f}"


def _augment(x: torch.Tensor, k: int, flip: bool) -> torch.Tensor:
    x = torch.rot90(x, k, (-2, -1))
    return torch.flip(x, (-1,)) if flip else x


def _batch_inputs(ds, idx):
    rgb = ds["rgb"][idx].float() / 255
    return color_input(rgb), depth_input(ds["dn"][idx], ds["alpha"][idx]), ds["r"][idx][:, None], ds["d"][idx][:, None]


@torch.no_grad()
def predict_maps(model: UQModel, ds: dict, batch: int = 128) -> tuple[torch.Tensor, torch.Tensor]:
    """Both networks on every sample of ``ds``: the predicted U and d maps, (N, 1, H, W)."""
    model.eval()
    U, d = [], []
    for i in range(0, len(ds["rgb"]), batch):
        xc, xd, _, _ = _batch_inputs(ds, torch.arange(i, min(len(ds["rgb"]), i + batch)))
        U.append(model.color(xc))
        d.append(model.depth(xd))
    return torch.cat(U), torch.cat(d)


@torch.no_grad()
def evaluate(model: UQModel, ds: dict, batch: int = 128) -> dict:
    U, D = predict_maps(model, ds, batch)
    lu, ld, pred_u, pred_m = 0.0, 0.0, [], []
    n = len(ds["rgb"])
    for i in range(0, n, batch):
        idx = torch.arange(i, min(n, i + batch))
        u, dd = U[idx], D[idx]
        lu += F.l1_loss(u, ds["r"][idx][:, None], reduction="sum").item()
        ld += F.l1_loss(dd, ds["d"][idx][:, None], reduction="sum").item()
        pred_u.append(u.mean((1, 2, 3)))
        pred_m.append(full_scores(u, dd, ds["dn"][idx], ds["lam2"][idx]))
    px = n * ds["rgb"].shape[1] * ds["rgb"].shape[2]
    pu, pm = torch.cat(pred_u).numpy(), torch.cat(pred_m).numpy()
    err = 1 - ds["ssim"].numpy()
    from scipy.stats import spearmanr
    rho_in, top2 = within_snapshot_spearman(pm, err, ds["group"].numpy())
    return {"l1_color": lu / px, "l1_depth": ld / px,
            "spearman_view_u": float(spearmanr(pu, err).statistic) if n > 2 else float("nan"),
            "spearman_within": rho_in, "top2_hit": top2}


@dataclass
class UQTrainConfig:
    backbone: str = "light"          # "light" (U-Net) or "resnet50" (the paper's)
    epochs: int = 30
    batch: int = 32
    lr: float = 1e-3                 # AdamW, cosine schedule over all epochs
    minutes: float = 0.0             # stop (resumably) after this many minutes; 0: no limit
    seed: int = 0
    widths: tuple | None = None      # U-Net channel widths (None: the network's default)
    rank_weight: float = 0.0         # within-snapshot ranking term (0: the paper's L1 only)
    init: str | None = None          # start from these weights (fine-tune) instead of from scratch


def _new_model(cfg: UQTrainConfig) -> UQModel:
    if not cfg.init:
        return UQModel(cfg.backbone, cfg.widths)
    src = load_model(cfg.init)
    if src.backbone != cfg.backbone or (src.widths and tuple(src.widths) != tuple(cfg.widths or src.widths)):
        raise ValueError(f"{cfg.init} is a {src.backbone} model of other widths; it cannot start this run")
    model = UQModel(cfg.backbone, src.widths)
    model.color.load_state_dict(src.color.state_dict())
    model.depth.load_state_dict(src.depth.state_dict())
    return model


def _batches(tr: dict, cfg: UQTrainConfig, rng) -> list:
    if cfg.rank_weight:
        return group_batches(tr["group"], cfg.batch, rng)
    perm = torch.from_numpy(rng.permutation(len(tr["rgb"])))
    return [perm[s * cfg.batch:(s + 1) * cfg.batch] for s in range(max(1, len(tr["rgb"]) // cfg.batch))]


def _train_epoch(model, opt, sched, tr: dict, cfg: UQTrainConfig, rng) -> float:
    """One epoch over ``tr``; returns the summed training loss."""
    model.train()
    run = 0.0
    for idx in _batches(tr, cfg, rng):
        xc, xd, r, d = _batch_inputs(tr, idx)
        dn = tr["dn"][idx]
        k, flip = int(rng.integers(4)), bool(rng.integers(2))
        xc, xd, r, d, dn = (_augment(t, k, flip) for t in (xc, xd, r, d, dn))
        u, dd = model.color(xc), model.depth(xd)
        loss = F.l1_loss(u, r) + F.l1_loss(dd, d)
        if cfg.rank_weight:
            s_view = full_scores(u, dd, dn, tr["lam2"][idx])
            loss = loss + cfg.rank_weight * ranking_loss(s_view, 1 - tr["ssim"][idx], tr["group"][idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        run += loss.item()
    return run


def _resume(ckpt_path: Path, cfg: UQTrainConfig, model, opt, sched, say) -> dict | None:
    """The run state of a checkpoint of this run (restoring model and optimiser), or None."""
    if not ckpt_path.exists():
        return None
    ck = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    widths = list(cfg.widths) if cfg.widths else None
    if ck.get("backbone") != cfg.backbone or ck.get("epochs") != cfg.epochs or ck.get("widths") != widths:
        raise ValueError(f"{ckpt_path} belongs to another run (backbone/epochs/widths differ); delete it to start over")
    model.color.load_state_dict(ck["color"])
    model.depth.load_state_dict(ck["depth"])
    opt.load_state_dict(ck["opt"])
    sched.load_state_dict(ck["sched"])
    torch.set_rng_state(ck["rng"])
    say(f"[auto3r] uq-train: resuming after epoch {ck['state']['epoch']}")
    return ck["state"]


def _save_checkpoint(ckpt_path: Path, cfg: UQTrainConfig, model, opt, sched, state: dict) -> None:
    buf = io.BytesIO()
    torch.save({"backbone": cfg.backbone, "epochs": cfg.epochs, "widths": list(cfg.widths) if cfg.widths else None,
                "color": model.color.state_dict(),
                "depth": model.depth.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
                "state": state, "rng": torch.get_rng_state()}, buf)
    atomic_write_bytes(ckpt_path, buf.getvalue())


def _run_info(model, cfg: UQTrainConfig, data, tr: dict, va: dict, state: dict) -> dict:
    """What the model card's numbers come from (stored beside the weights)."""
    return {"backbone": cfg.backbone, "params_color": n_params(model.color), "params_depth": n_params(model.depth),
            "train_samples": len(tr["rgb"]), "train_objects": tr["objects"], "val_samples": len(va["rgb"]),
            "val_objects": va["objects"], "epochs": state["epoch"], "batch": cfg.batch, "lr": cfg.lr,
            "rank_weight": cfg.rank_weight, "init": str(cfg.init) if cfg.init else None,
            "train_seconds": state["seconds"], "history": state["history"],
            "data": [str(r) for r in _roots(data)],
            "data_config": [json.loads((r / "manifest.json").read_text()).get("config") for r in _roots(data)]}


def train(data, out, config: UQTrainConfig | None = None, say=print, **options) -> dict:
    """Train both networks on the data folder(s) ``data`` and write the best weights to ``out``
    (and ``out``.json); an atomic checkpoint every epoch makes a rerun resume. ``options``
    override fields of ``config``."""
    cfg = replace(config or UQTrainConfig(), **options)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    ckpt_path = out.with_suffix(".ckpt")
    t_start = time.perf_counter()
    torch.manual_seed(cfg.seed)
    tr, va = load_dataset(data, "train"), load_dataset(data, "val")
    say(f"[auto3r] uq-train: {len(tr['rgb'])} training samples from {tr['objects']} objects, "
        f"{len(va['rgb'])} validation samples from {va['objects']} objects")
    model = _new_model(cfg)
    opt = torch.optim.AdamW(list(model.color.parameters()) + list(model.depth.parameters()), lr=cfg.lr,
                            weight_decay=1e-4)
    steps_per_epoch = len(_batches(tr, cfg, np.random.default_rng(0)))
    total = cfg.epochs * steps_per_epoch
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.5 * (1 + math.cos(math.pi * min(s, total) / total)))
    state = _resume(ckpt_path, cfg, model, opt, sched, say) or {
        "epoch": 0, "best": float("inf"), "history": [], "seconds": 0.0, "best_epoch": -1}
    rng = np.random.default_rng(cfg.seed + state["epoch"])
    info = {}
    while state["epoch"] < cfg.epochs:
        t0 = time.perf_counter()
        run = _train_epoch(model, opt, sched, tr, cfg, rng)
        val = evaluate(model, va)
        state["epoch"] += 1
        state["seconds"] += time.perf_counter() - t0
        state["history"].append({"epoch": state["epoch"], "train_loss": run / steps_per_epoch, **val})
        say(f"[auto3r] uq-train epoch {state['epoch']}/{cfg.epochs}: train {run / steps_per_epoch:.4f}  val L1 "
            f"colour {val['l1_color']:.4f} depth {val['l1_depth']:.4f}  view Spearman {val['spearman_view_u']:.3f}  "
            f"within-snapshot {_num(val['spearman_within'])} (top-2 hit {_num(val['top2_hit'], 2)})  "
            f"({time.perf_counter() - t0:.0f}s)")
        info = _run_info(model, cfg, data, tr, va, state)
        if val["l1_color"] + val["l1_depth"] < state["best"]:
            state["best"], state["best_epoch"] = val["l1_color"] + val["l1_depth"], state["epoch"]
            model.info = {**info, "best_epoch": state["epoch"], "val": val}
            save_model(model, out)
        _save_checkpoint(ckpt_path, cfg, model, opt, sched, state)
        if cfg.minutes and (time.perf_counter() - t_start) > 60 * cfg.minutes and state["epoch"] < cfg.epochs:
            say(f"[auto3r] uq-train: time limit reached after epoch {state['epoch']}; rerun to resume")
            break
    atomic_write_text(out.with_suffix(".json"), json.dumps({**info, "best_epoch": state["best_epoch"],
                                                            "best_val_loss": state["best"]}, indent=1))
    return state
