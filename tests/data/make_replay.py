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
    from auto3r.core.assets.captures import save_views
    from auto3r.core.scan import Pool, ScanConfig
    config = ScanConfig(views=8, eval_views=4, resolution=32, samples=8, candidates=24, policy="random")
    with api.open_target(config) as (setup, capture):
        cands = [capture(Pool.CANDIDATE, i) for i in range(len(setup.candidates))]
        tests = [capture(Pool.TEST, i) for i in range(len(setup.test_cameras))]
        meta = setup.summary()
    save_views(cands, HERE / "candidates")
    save_views(tests, HERE / "test")
    (HERE / "meta.json").write_text(json.dumps(meta, indent=1))
    print(f"wrote {HERE}")
    os._exit(0)


if __name__ == "__main__":
    main()
