"""Regenerate tests/data/replay_suzanne/: real Cycles renders of the default object made by the
project's own capture code (24 candidate views + 4 test views, 32 px, 8 samples).

    .venv/bin/python tests/data/make_replay.py
"""
import json
import os
from pathlib import Path

HERE = Path(__file__).resolve().parent / "replay_suzanne"


def main():
    from auto3r.auto3r_addon import api
    from auto3r.core.views import save_views
    opts = api.ScanOptions(out="", views=8, eval_views=4, resolution=32, samples=8, candidates=24,
                           policy="random")
    with api.open_target(opts) as t:
        cands = [t.capture(i) for i in range(len(t.candidates))]
        tests = t.capture_eval()
        meta = {"box_min": t.box_min.tolist(), "box_max": t.box_max.tolist(), "center": t.center.tolist(),
                "radius": t.radius, "distance": t.distance}
    save_views(cands, HERE / "candidates")
    save_views(tests, HERE / "test")
    (HERE / "meta.json").write_text(json.dumps(meta, indent=1))
    print(f"wrote {HERE}")
    os._exit(0)


if __name__ == "__main__":
    main()
