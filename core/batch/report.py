"""A batch's report (no bpy, no torch): ``summary.csv`` and a self-contained ``report.html``
(thumbnails inlined as data URIs, the curves as inline SVG: it opens with no network), built
from the object folders alone, so a batch gathered from several machines reports the same.
"""
from __future__ import annotations

import base64
import csv
import html
import io
import json
from pathlib import Path
import time

import numpy as np

from ..fileio import atomic_path, atomic_write_text
from ..scan.folder import ASSET_FILES

THUMB_GT, THUMB_RECON = "thumb_gt.png", "thumb_recon.png"
COLUMNS = ("name", "source", "status", "error", "psnr_mean", "psnr_worst5", "ssim_mean", "gaussians", "views",
           "iterations", "seconds", "peak_memory_mb", "asset_ply_bytes", "asset_splat_bytes", "asset_spz_bytes",
           "attempts", "folder")


def write_thumbnails(out: Path) -> list[str]:
    """thumb_gt.png (the first held-out view, on white) and thumb_recon.png (the reconstruction
    of the same view, from compare.png's first row); returns the files written."""
    from PIL import Image
    out = Path(out)
    evals = sorted((out / "captures" / "eval").glob("*.png"))
    if not evals:
        return []
    rgba = np.asarray(Image.open(evals[0]).convert("RGBA"), np.float32) / 255
    gt = rgba[..., :3] * rgba[..., 3:] + (1 - rgba[..., 3:])
    h, w = gt.shape[:2]
    written = []
    with atomic_path(out / THUMB_GT) as tmp:
        Image.fromarray((gt * 255 + 0.5).astype(np.uint8)).save(tmp, format="PNG")
    written.append(THUMB_GT)
    if (out / "compare.png").exists():
        grid = np.asarray(Image.open(out / "compare.png").convert("RGB"))
        if grid.shape[0] >= h and grid.shape[1] >= 2 * w + 2:
            with atomic_path(out / THUMB_RECON) as tmp:
                Image.fromarray(grid[:h, w + 2:2 * w + 2]).save(tmp, format="PNG")
            written.append(THUMB_RECON)
    return written


def read_json(p: Path) -> dict:
    """A JSON object from a file; {} when it is missing, damaged or not an object."""
    try:
        d = json.loads(p.read_text())
        return d if isinstance(d, dict) else {}
    except (OSError, ValueError):
        return {}


def object_row(name: str, key: str, folder: Path) -> dict:
    """One object's row from its folder (its marker, metrics.json and files)."""
    from .runner import MARKER
    marker = read_json(folder / MARKER)
    metrics = read_json(folder / "metrics.json") if marker.get("status") == "ok" else {}
    row = {c: None for c in COLUMNS}
    row.update(name=name, source=key, folder=f"objects/{name}", status=marker.get("status", "pending"),
               error=marker.get("error"), seconds=marker.get("seconds"), peak_memory_mb=marker.get("peak_memory_mb"),
               attempts=marker.get("attempts"))
    for k in ("psnr_mean", "psnr_worst5", "ssim_mean", "gaussians", "views", "iterations"):
        row[k] = metrics.get(k)
    for f in ASSET_FILES:
        p = folder / f
        row[f"{f.replace('.', '_')}_bytes"] = p.stat().st_size if marker.get("status") == "ok" and p.exists() else None
    row["_curve"] = metrics.get("curve") or []
    row["_thumbs"] = [folder / t for t in (THUMB_GT, THUMB_RECON)]
    return row


def rows_for(out: Path, manifest: dict, running: set | frozenset = frozenset()) -> list[dict]:
    from .inputs import OBJECTS_DIR
    rows = [object_row(name, key, out / OBJECTS_DIR / name) for key, name in manifest["objects"].items()]
    for r in rows:
        if r["name"] in running:
            r["status"] = "running"
    return rows


def _fmt(v, digits=2) -> str:
    if v is None or v == "":
        return ""
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def write_summary(out: Path, rows: list[dict]) -> Path:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({c: ("" if r[c] is None else (f"{r[c]:.4f}" if isinstance(r[c], float) else r[c])) for c in COLUMNS})
    return atomic_write_text(Path(out) / "summary.csv", buf.getvalue())


def totals(rows: list[dict]) -> dict:
    ok = [r for r in rows if r["status"] == "ok"]
    ps = [r["psnr_mean"] for r in ok if r["psnr_mean"] is not None]
    return {"objects": len(rows), "ok": len(ok),
            "failed": sum(r["status"] not in ("ok", "pending", "running") for r in rows),
            "pending": sum(r["status"] in ("pending", "running") for r in rows),
            "psnr_mean": float(np.mean(ps)) if ps else None,
            "seconds": float(sum(r["seconds"] or 0 for r in rows)),
            "gaussians": int(sum(r["gaussians"] or 0 for r in ok)),
            "asset_bytes": int(sum(r["asset_spz_bytes"] or 0 for r in ok))}


def _data_uri(p: Path) -> str | None:
    try:
        return "data:image/png;base64," + base64.b64encode(p.read_bytes()).decode("ascii")
    except OSError:
        return None


def _curve_svg(curve: list[dict], w: int = 220, h: int = 90) -> str:
    pts = [(c["iteration"], c["psnr_mean"]) for c in curve if c.get("psnr_mean") is not None]
    if len(pts) < 2:
        return '<span class="dim">no curve</span>'
    xs, ys = np.array([p[0] for p in pts], float), np.array([p[1] for p in pts], float)
    x0, x1 = xs.min(), max(xs.max(), xs.min() + 1)
    y0, y1 = np.floor(ys.min()), np.ceil(ys.max()) + (np.ceil(ys.max()) == np.floor(ys.min()))
    px = 30 + (xs - x0) / (x1 - x0) * (w - 36)
    py = 8 + (1 - (ys - y0) / (y1 - y0)) * (h - 24)
    line = " ".join(f"{a:.1f},{b:.1f}" for a, b in zip(px, py))
    dots = "".join(f'<circle cx="{a:.1f}" cy="{b:.1f}" r="2"/>' for a, b in zip(px, py))
    return (f'<svg class="curve" width="{w}" height="{h}" viewBox="0 0 {w} {h}" role="img" '
            f'aria-label="held-out PSNR against iteration">'
            f'<line x1="30" y1="{h - 16}" x2="{w - 4}" y2="{h - 16}" class="axis"/>'
            f'<line x1="30" y1="6" x2="30" y2="{h - 16}" class="axis"/>'
            f'<text x="26" y="12" text-anchor="end">{y1:.0f}</text><text x="26" y="{h - 16}" text-anchor="end">{y0:.0f}</text>'
            f'<text x="30" y="{h - 3}">{x0:.0f}</text><text x="{w - 4}" y="{h - 3}" text-anchor="end">{x1:.0f} it</text>'
            f'<polyline points="{line}"/>{dots}</svg>')


def _size(n) -> str:
    if n is None:
        return ""
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1024 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return ""


_CSS = """
body{font:14px/1.4 system-ui,sans-serif;margin:24px;color:#222;background:#fafafa}
h1{font-size:20px;margin:0 0 4px} .dim{color:#888}
.totals{display:flex;gap:12px;flex-wrap:wrap;margin:12px 0 20px}
.totals div{background:#fff;border:1px solid #ddd;border-radius:6px;padding:8px 14px}
.totals b{display:block;font-size:20px}
table{border-collapse:collapse;background:#fff;width:100%}
th,td{border-bottom:1px solid #e4e4e4;padding:6px 8px;text-align:left;vertical-align:top}
th{background:#f0f0f0;position:sticky;top:0}
td.num{text-align:right;font-variant-numeric:tabular-nums;white-space:nowrap}
td.thumbs{white-space:nowrap} img.thumb{width:96px;margin-right:3px;height:auto;image-rendering:pixelated;border:1px solid #ccc;background:#fff}
.status{font-weight:600;border-radius:4px;padding:1px 6px}
.ok{background:#d9f2dc;color:#14631f} .pending{background:#eee;color:#555} .failed{background:#fbdcdc;color:#8a1111}
a{color:#2663c4} .err{color:#8a1111;min-width:14em;max-width:28em;font-size:12px;word-break:break-word}
svg.curve polyline{fill:none;stroke:#2663c4;stroke-width:1.5} svg.curve circle{fill:#2663c4}
svg.curve .axis{stroke:#999} svg.curve text{font-size:9px;fill:#666}
"""

_SCRIPT = """
addEventListener('load',function(){var im=document.images,n=0;for(var i=0;i<im.length;i++)
if(im[i].complete&&im[i].naturalWidth>0)n++;document.body.setAttribute('data-images-loaded',n+'/'+im.length);});
"""


def write_report_html(out: Path, rows: list[dict], title: str = "Auto3R batch") -> Path:
    t = totals(rows)
    cards = [("objects", t["objects"]), ("scanned", t["ok"]), ("failed", t["failed"])]
    if t["pending"]:
        cards.append(("not finished", t["pending"]))
    cards += [("mean PSNR", f"{t['psnr_mean']:.2f} dB" if t["psnr_mean"] is not None else "-"),
              ("scan time", f"{t['seconds'] / 60:.1f} min"), ("Gaussians", f"{t['gaussians']:,}"),
              ("assets (.spz)", _size(t["asset_bytes"]))]
    head = "".join(f"<div><b>{html.escape(str(v))}</b>{html.escape(k)}</div>" for k, v in cards)
    body = []
    for r in rows:
        imgs = []
        for p, alt in zip(r["_thumbs"], ("ground truth", "reconstruction")):
            uri = _data_uri(p) if p.exists() and r["status"] == "ok" else None
            if uri:
                imgs.append(f'<img class="thumb" src="{uri}" alt="{alt}" title="{alt}">')
        st = r["status"]
        cls = "ok" if st == "ok" else ("pending" if st in ("pending", "running") else "failed")
        sizes = "<br>".join(f"{f.split('.')[1]} {_size(r[f.replace('.', '_') + '_bytes'])}" for f in ASSET_FILES
                            if r[f.replace('.', '_') + '_bytes'] is not None)
        err = f'<div class="err">{html.escape(r["error"])}</div>' if r["error"] else ""
        gauss = "" if r["gaussians"] is None else f"{r['gaussians']:,}"
        secs = "" if r["seconds"] is None else f"{r['seconds']:.0f} s"
        mem = "" if r["peak_memory_mb"] is None else f"{r['peak_memory_mb']:.0f} MB"
        curve = _curve_svg(r["_curve"]) if st == "ok" else ""
        body.append(
            f'<tr id="{html.escape(r["name"])}"><td class="thumbs">{"".join(imgs) or "<span class=dim>no images</span>"}</td>'
            f'<td><b>{html.escape(r["name"])}</b><br><span class="dim">{html.escape(r["source"])}</span><br>'
            f'<a href="{html.escape(r["folder"])}/">folder</a> &middot; <a href="{html.escape(r["folder"])}/log.txt">log</a></td>'
            f'<td><span class="status {cls}">{html.escape(st)}</span>{err}</td>'
            f'<td class="num">{_fmt(r["psnr_mean"])}<br><span class="dim">{_fmt(r["psnr_worst5"])}</span></td>'
            f'<td class="num">{_fmt(r["ssim_mean"], 4)}</td><td>{curve}</td>'
            f'<td class="num">{_fmt(r["views"])}</td><td class="num">{gauss}</td>'
            f'<td class="num">{secs}<br><span class="dim">{mem}</span></td><td class="num">{sizes}</td></tr>')
    doc = (f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>'
           f'<style>{_CSS}</style><script>{_SCRIPT}</script></head><body>'
           f'<h1>{html.escape(title)}</h1><div class="dim">{html.escape(str(out))} &middot; '
           f'updated {time.strftime("%Y-%m-%d %H:%M")}</div><div class="totals">{head}</div>'
           '<table><thead><tr><th>ground truth | reconstruction</th><th>object</th><th>status</th>'
           '<th>PSNR dB<br><span class="dim">worst 5 %</span></th><th>SSIM</th><th>held-out PSNR per step</th>'
           '<th>views</th><th>Gaussians</th><th>time<br><span class="dim">peak memory</span></th><th>asset files</th>'
           f'</tr></thead><tbody>{"".join(body)}</tbody></table></body></html>')
    return atomic_write_text(Path(out) / "report.html", doc)


def write_report(out: Path, manifest: dict, running: set | frozenset = frozenset()) -> list[dict]:
    rows = rows_for(Path(out), manifest, running)
    write_summary(out, rows)
    write_report_html(out, rows)
    return rows
