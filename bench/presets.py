"""Artist resolution on a CPU: the quality presets on the same object, end to end.

    .venv/bin/python bench/presets.py --objects suzanne,duck --qualities standard,high,artist \
        --json out/bench/presets.json --out out/bench/presets                 (make bench-presets)

Each (object, quality) is one complete headless scan through the library's front end
(auto3r_addon.api.scan: Cycles captures, active selection with the auto3r policy, training,
evaluation, asset export), timed as a user waits for it. Reports wall time, held-out PSNR and
SSIM (at each preset's own resolution: a 512 px test image holds detail a 128 px one cannot
show, so PSNR across resolutions compares the assets as each is seen at its size), the
predicted PSNR, Gaussians and the asset's size, and LPIPS-Alex (bench/perceptual.py). When the
hero preset (1024 px) is among the qualities, every preset's asset is also scored at 1024 px
against the hero scan's held-out views (the same ground truth for all), and the compare image
shows one held-out view at 1024 px (the middle 512 px at 1:1: the ground truth, then each preset);
otherwise it is every preset at 512 px beside the artist scan's 512 px ground truth. Scans are
cached in OUT/OBJECT_QUALITY (delete to rerun).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
import time

import numpy as np

from common import finish, parse_scan_opts, render_asset, resolve_object, score_asset, write_json



def scan(obj: str, quality: str, out: Path, opts: dict | None = None) -> dict:
    from auto3r.auto3r_addon import api
    from auto3r.core.scan import ScanConfig
    done = out / "bench_record.json"
    if done.exists():
        return with_lpips(json.loads(done.read_text()), out)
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
    return with_lpips(rec, out)


def with_lpips(rec: dict, out: Path) -> dict:
    """LPIPS against the scan's own held-out views, added to its record (not in its wall time)."""
    if "lpips_mean" not in rec:
        from auto3r.core.assets.captures import load_views
        rec["lpips_mean"] = score_asset(out / "asset.ply", load_views(out / "captures" / "eval"))["lpips_mean"]
        write_json(out / "bench_record.json", rec)
    return rec


def at_truth(rec: dict, scan_dir: Path, truth: Path) -> dict:
    """The asset's scores against ``truth``'s held-out views (cached in its record)."""
    key = f"at_{truth.name}"
    if key not in rec:
        from auto3r.core.assets.captures import load_views
        rec[key] = score_asset(scan_dir / "asset.ply", load_views(truth / "captures" / "eval"))
        write_json(scan_dir / "bench_record.json", rec)
    return rec[key]


def compare(obj: str, qualities: list[str], root: Path, path: Path) -> Path | None:
    """One held-out view of the finest preset's scan: its ground truth and every preset's asset at
    that size; at 1024 px the middle 512 px at 1:1, else the whole view at 512 px."""
    from PIL import Image, ImageDraw
    from auto3r.core.assets.captures import load_views
    from auto3r.core.assets.formats import read_ply
    names = [q.split("+")[0] for q in qualities]
    ref = next((qualities[names.index(q)] for q in ("hero", "artist") if q in names), qualities[-1])
    ev = root / f"{obj}_{ref}" / "captures" / "eval"
    tests = load_views(ev) if ev.exists() else []
    if not tests:
        return None
    v = tests[len(tests) // 3]
    tiles = [(np.clip(v.composite((1, 1, 1)), 0, 1), "ground truth")]
    tiles += [(render_asset(read_ply(root / f"{obj}_{q}" / "asset.ply"), v.camera), q) for q in qualities]
    ims = []
    for img, label in tiles:
        im = Image.fromarray((np.asarray(img) * 255).round().astype(np.uint8))
        if im.width >= 1024:
            x0, y0 = (im.width - 512) // 2, (im.height - 512) // 2
            im = im.crop((x0, y0, x0 + 512, y0 + 512))
        else:
            im = im.resize((512, 512), Image.LANCZOS)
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
    if "hero" in qualities:   # every asset against the same 1024 px ground truth
        for r in records:
            tag_dir = root / f"{r['object']}_{r['quality']}{tag}"
            r["at_1024"] = at_truth(r, tag_dir, root / f"{r['object']}_hero{tag}")
    images = {}
    for o in objects:
        p = compare(o, [q + tag for q in qualities], root, Path(args.compare) if args.compare and o == objects[0] else root / f"compare_{o}.png")
        if p:
            images[o] = str(p)
    print("\n| object | preset | px | wall min | PSNR | SSIM | LPIPS | at 1024 px: PSNR / SSIM / LPIPS | predicted PSNR "
          "| Gaussians | asset MB | views |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in records:
        pred = "-" if r["predicted_psnr_mean"] is None else f"{r['predicted_psnr_mean']:.2f}"
        hi = r.get("at_1024")
        hi = f"{hi['psnr_mean']:.2f} / {hi['ssim_mean']:.4f} / {hi['lpips_mean']:.4f}" if hi else "-"
        print(f"| {r['object']} | {r['quality']} | {r['resolution']} | {r['wall_seconds'] / 60:.1f} | {r['psnr_mean']:.2f} | "
              f"{r['ssim_mean']:.4f} | {r['lpips_mean']:.4f} | {hi} | {pred} | {r['gaussians']} | {r['asset_mb']:.1f} | "
              f"{r['views']} |")
    print(f"wrote {write_json(args.json, {'benchmark': 'presets', 'records': records, 'compare': images})}")
    finish()


if __name__ == "__main__":
    main()
