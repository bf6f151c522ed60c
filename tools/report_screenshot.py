#!/usr/bin/env python3
"""Open a batch's report.html in headless Chromium (Debian's package: apt install chromium),
check that it renders and that every image loads, and save a screenshot.

    .venv/bin/python tools/report_screenshot.py OUT/report.html [--png docs/batch_report.png]

Offline by construction: the network is switched off (a self-contained report needs none).
Exit status 0 when every image loaded; 1 (and the count) when one did not.
"""
from __future__ import annotations

import argparse
from pathlib import Path
import re
import shutil
import subprocess
import sys
import tempfile

ROOT = Path(__file__).resolve().parents[1]
OFFLINE = ["--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", "--no-first-run",
           "--proxy-server=http://127.0.0.1:9", "--proxy-bypass-list=<-loopback>"]


def chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        if shutil.which(name):
            return shutil.which(name)
    raise SystemExit("Chromium not found: install Debian's package (apt install chromium)")


def images_loaded(report: Path) -> tuple[int, int]:
    """(loaded, total) images, read from the attribute the report's own script sets on load."""
    with tempfile.TemporaryDirectory() as profile:
        dom = subprocess.run([chromium(), *OFFLINE, f"--user-data-dir={profile}", "--dump-dom", report.resolve().as_uri()],
                             capture_output=True, text=True, timeout=120).stdout
    m = re.search(r'data-images-loaded="(\d+)/(\d+)"', dom)
    if not m:
        raise SystemExit(f"{report}: the page did not finish loading in Chromium")
    return int(m.group(1)), int(m.group(2))


def screenshot(report: Path, png: Path, width: int, height: int) -> None:
    with tempfile.TemporaryDirectory() as profile:
        subprocess.run([chromium(), *OFFLINE, f"--user-data-dir={profile}", f"--window-size={width},{height}",
                        f"--screenshot={png.resolve()}", report.resolve().as_uri()],
                       capture_output=True, timeout=120, check=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("report", type=Path)
    ap.add_argument("--png", type=Path, default=ROOT / "docs" / "batch_report.png")
    ap.add_argument("--width", type=int, default=1300)
    ap.add_argument("--height", type=int, default=900)
    args = ap.parse_args(argv)
    loaded, total = images_loaded(args.report)
    print(f"{args.report}: {loaded} of {total} images loaded")
    screenshot(args.report, args.png, args.width, args.height)
    print(f"wrote {args.png}")
    return 0 if loaded == total else 1


if __name__ == "__main__":
    sys.exit(main())
