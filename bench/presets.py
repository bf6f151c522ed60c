"""Artist resolution on a CPU: the quality presets on the same object, end to end.

    .venv/bin/python bench/presets.py --objects suzanne,duck --qualities standard,high,artist \
        --json out/bench/presets.json --out out/bench/presets                 (make bench-presets)

Each (object, quality) is one complete headless scan through the library's front end
(auto3r_addon.api.scan: Cycles captures, active selection with the auto3r policy, training,
evaluation, asset export), timed as a user waits for it. Reports wall time, held-out PSNR and
SSIM (at each preset's own resolution: a 512 px test image holds detail a 128 px one cannot
show, so PSNR across resolutions compares the assets as each is seen at its size), the
predicted PSNR, Gaussians and the asset's size, and writes a side-by-side compare image of one
held-out view (every preset rendered at 512 px beside the 512 px ground truth). Scans are
cached in OUT/OBJECT_QUALITY (delete to rerun).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
import time

import numpy as np

from common import finish, parse_scan_opts, resolve_object, write_json



def scan(obj: str, quality: str, out: Path, opts: dict | None = None) -> dict:
    from auto3r.auto3r_addon import api
    from auto3r.core.scan import ScanConfig
    done = out / "bench_record.json"
    if done.exists():
        return json.loads(done.read_text())
    t0 = time.perf_counter()
    m = api.scan(ScanConfig(quality=quality, **(opts or {})), object=resolve_object(obj), out=str(out), overwrite=True)
    wall = time.perf_counter() - t0
    ply = out / "asset.ply"
    rec = {"object": obj, "quality": quality, "options": opts or {}, "wall_seconds": wall, "resolution": ScanConfig(quality=quality).resolved().resolution,
           **{k: m.get(k) for k in ("psnr_mean", "psnr_worst5", "ssim_mean", "ssim_worst5", "predicted_psnr_mean",
                                    "gaussians", "views", "iterations", "train_seconds", "selection_seconds",
                                    "estimate_seconds", "seconds")},
           "asset_mb": ply.stat().st_size / 2 ** 20 if ply.exists() else None}
    write_json(done, rec)
    return rec


def compare(obj: str, qualities: list[str], root: Path, path: Path) -> Path | None:
    """One held-out view: the 512 px ground truth and every preset's asset rendered at 512 px."""
    from PIL import Image, ImageDraw
    import torch
    from auto3r.core.assets.captures import load_views
    from auto3r.core.assets.formats import read_ply
    from auto3r.core.render import render
    from auto3r.core.training.gaussians import Gaussians
    ref = next((q for q in qualities if q == "artist"), qualities[-1])
    tests = load_views(root / f"{obj}_{ref}" / "captures" / "eval") if (root / f"{obj}_{ref}" / "captures" / "eval").exists() else []
    if not tests:
        return None
    v = tests[len(tests) // 3]
    cam = v.camera.scaled_long_side(512)
    tiles = [(np.clip(v.composite((1, 1, 1)), 0, 1), "ground truth")]
    for q in qualities:
        a = read_ply(root / f"{obj}_{q}" / "asset.ply")
        g = Gaussians.from_asset(a)
        with torch.no_grad():
            r = render(g.means, g.quats, g.scales, g.opacities, cam, sh=g.sh, sh_degree=a.sh_degree,
                       background=(1, 1, 1))
        tiles.append((r.color.clamp(0, 1).numpy(), q))
    ims = []
    for img, label in tiles:
        im = Image.fromarray((np.asarray(img) * 255).round().astype(np.uint8)).resize((512, 512), Image.LANCZOS)
        ImageDraw.Draw(im).text((8, 8), label, fill=(0, 0, 0))
        ims.append(im)
    sheet = Image.new("RGB", (512 * len(ims) + 4 * (len(ims) - 1), 512), "white")
    for k, im in enumerate(ims):
        sheet.paste(im, (k * 516, 0))
    path.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(path)
    return path


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--objects", default="suzanne,duck")
    ap.add_argument("--qualities", default="standard,high,artist")
    ap.add_argument("--out", default="out/bench/presets")
    ap.add_argument("--json", default="out/bench/presets.json")
    ap.add_argument("--scan-opt", action="append", default=[], metavar="KEY=VALUE",
                    help="a ScanConfig setting of every scan (e.g. densify=mcmc, antialias=true); the scans "
                         "are then cached under OUT/OBJECT_QUALITY+KEY=VALUE")
    ap.add_argument("--compare", default=None, help="write the compare image of the first object here "
                    "(default: OUT/compare_OBJECT.png)")
    args = ap.parse_args()
    root = Path(args.out)
    objects = [o for o in args.objects.split(",") if o]
    qualities = [q for q in args.qualities.split(",") if q]
    opts = parse_scan_opts(args.scan_opt)
    tag = "".join(f"+{o}" for o in args.scan_opt)
    records = []
    for o in objects:
        for q in qualities:
            rec = scan(o, q, root / f"{o}_{q}{tag}", opts)
            records.append(rec)
            print(f"{o:8s} {q:9s}: {rec['wall_seconds'] / 60:5.1f} min  PSNR {rec['psnr_mean']:.2f}  SSIM "
                  f"{rec['ssim_mean']:.4f}  {rec['gaussians']} Gaussians  {rec['asset_mb']:.1f} MB", flush=True)
    images = {}
    for o in objects:
        p = compare(o, [q + tag for q in qualities], root, Path(args.compare) if args.compare and o == objects[0] else root / f"compare_{o}.png")
        if p:
            images[o] = str(p)
    print("\n| object | preset | px | wall min | PSNR | SSIM | predicted PSNR | Gaussians | asset MB | views |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in records:
        pred = "-" if r["predicted_psnr_mean"] is None else f"{r['predicted_psnr_mean']:.2f}"
        print(f"| {r['object']} | {r['quality']} | {r['resolution']} | {r['wall_seconds'] / 60:.1f} | {r['psnr_mean']:.2f} | "
              f"{r['ssim_mean']:.4f} | {pred} | {r['gaussians']} | {r['asset_mb']:.1f} | {r['views']} |")
    print(f"wrote {write_json(args.json, {'benchmark': 'presets', 'records': records, 'compare': images})}")
    finish()


if __name__ == "__main__":
    main()
