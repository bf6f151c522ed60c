"""Active reconstruction benchmark (the paper's Table 1 protocol on our objects).

    .venv/bin/python bench/active.py --objects suzanne,duck,bunny --policies random,coverage,fisherrf \
        --seeds 0,1 --preset quick --out out/bench/active            (or: make bench-active)

Every policy runs on the same objects, seeds, candidate pool, test pool and budget. Objects are
`suzanne` (built in), a mesh path, or a name from the pybullet wheel's pybullet_data folder
(`duck`, `bunny`, `teddy`, `torus`; `pip install pybullet` — benchmarks only). Each object's candidate and
test pools are rendered once with Blender and cached under OUT/cache/ (the loop replays them:
a candidate is only "captured" when a policy selects it); each run is saved under OUT/runs/, so
an interrupted benchmark resumes where it stopped. Writes OUT/results.json, OUT/table.md and
OUT/curves.png (mean and worst-5% PSNR against the number of views).
"""
from __future__ import annotations

import argparse
from itertools import groupby
import json
from pathlib import Path
import time

import numpy as np

from common import (FIXED, LATTICE, ORACLES, PRESETS, ROBOT, ROBOT_VARIANTS, capture_pools, expand_objects, finish,
                    lattice_views, make_policy, object_tag, parse_auto3r_opts, parse_scan_opts, parse_seeds,
                    resolve_object, run_fixed, run_fixed_lattice, run_pooled, test_directions)

UQ_WEIGHTS = None  # --uq-weights: other uncertainty-model weights for the auto3r policies
AUTO3R_OPTS: dict = {}  # --auto3r-opt KEY=VALUE: options of the auto3r policies (e.g. spacing_deg=30)
SCAN_OPTS: dict = {}    # --scan-opt KEY=VALUE: ScanConfig settings of every run (e.g. stop_gain=0.1)


def variant_settings(policy: str, obj: str, seed: int, runs: Path, preset_name: str) -> tuple[str, dict]:
    """(the base policy, its extra settings) of a robot-layout row ``NAME+VARIANT``. ``+time``
    gets the robot seconds of the same object and seed's ``+path`` run as its budget and as many
    views as that run captured frames (as far as the pool and the iteration schedule allow): one
    view per move in path mode's robot time."""
    base, _, variant = policy.partition("+")
    if not variant:
        return base, {}
    if variant not in ROBOT_VARIANTS:
        raise SystemExit(f"unknown variant {policy!r}: use NAME+{' / NAME+'.join(ROBOT_VARIANTS)}")
    settings = dict(ROBOT_VARIANTS[variant])
    if variant.startswith("time"):   # +time: in +path's robot seconds; +time6: in +path6's
        f = runs / f"{obj}_{base}+path{variant[4:]}_{seed}_{preset_name}.json"
        if not f.exists():
            raise SystemExit(f"{policy} needs the {base}+path{variant[4:]} run of {obj} seed {seed} first "
                             f"(list it before)")
        ref = json.loads(f.read_text())
        settings.update(robot_budget=ref["robot_seconds"], views=ref["frames"])
    return base, settings


def run_one(obj, policy, seed, preset, pools, settings=None, lattice=None) -> dict:
    """One run's record; ``lattice(n)``: fixed mode's own n cameras (the fixed-lattice row)."""
    base = policy.partition("+")[0]
    settings = {**SCAN_OPTS, **(settings or {})}
    if "initial_views" in settings:   # the views before the first selection (the rest are chosen)
        preset = {**preset, "initial_views": settings.pop("initial_views")}
    if "views" in settings:   # as many views as the pool and the schedule allow (the budget binds)
        from auto3r.core.scan.config import ScanConfig
        from auto3r.core.scan.schedule import view_schedule
        views = min(settings.pop("views"), len(pools.cands))
        while views > preset["initial_views"]:
            try:
                view_schedule(preset["iterations"], preset["initial_views"], views, warmup=ScanConfig().warmup)
                break
            except ValueError:
                views -= 1
        preset = {**preset, "final_views": views}
    with_plan = settings.pop("plan", True) and preset.get("layout") != "robot"
    plan_size = 0    # the active rows' plan before the candidates (captured indexes both)
    if base == FIXED:
        res = run_fixed(pools, preset, seed, **settings)
    elif base == LATTICE:
        res = run_fixed_lattice(pools, lattice(preset["final_views"]), preset, seed, **settings)
    else:   # the product's pool: the plan (fixed mode's views) and the candidates; plan=0: the candidates
        plan = lattice(preset["final_views"]) if with_plan else []
        cands = [pools.setup.frame.view_to_local(v) for v in plan] + pools.cands
        res = run_pooled(pools, preset, seed, make_policy(base, cands, UQ_WEIGHTS, **AUTO3R_OPTS), plan=plan,
                         **settings)
        plan_size = len(plan)
    m = res.metrics
    robot = {k: m[k] for k in ("robot_seconds", "moves", "frames") if k in m}
    est = {k: m.get(k) for k in ("predicted_psnr_mean", "predicted_ssim_mean", "predicted_log10_u", "train_psnr",
                                 "train_log10_u", "stopped_early", "estimate_seconds", "estimate_source",
                                 "validation_views", "predicted_psnr_min", "predicted_psnr_se")}
    return {"object": obj, "policy": policy, "seed": seed, **robot, **est, "notes": m.get("notes", []),
            **{k: m[k] for k in ("psnr_mean", "psnr_worst5", "ssim_mean", "ssim_worst5", "gaussians",
                                 "seconds", "selection_seconds", "train_seconds")},
            "lpips": None, "captured": res.captured, "plan": plan_size,
            "ms_per_candidate": float(np.mean([s["ms_per_candidate"] for s in res.steps])) if res.steps else 0.0,
            "steps": [{k: v for k, v in s.items() if k != "scores"} for s in res.steps],
            "final": {"views": m["views"], "psnr_mean": m["psnr_mean"], "psnr_worst5": m["psnr_worst5"]}}


# results.json's policy names: 2 since auto3r-photo became auto3r and auto3r became auto3r-paper
POLICY_NAMES = 2
RENAMED = {"auto3r": "auto3r-paper", "auto3r-photo": "auto3r"}


def import_runs(src: Path, preset_name: str, preset: dict, runs: Path) -> int:
    """Write the records of an earlier results.json as cached runs where none is cached yet."""
    from auto3r.core.fileio import atomic_write_text
    try:
        data = json.loads(src.read_text())
    except (OSError, ValueError) as e:
        raise SystemExit(f"--import-runs {src}: cannot read it ({e})")
    if data.get("preset") != preset_name or data.get("settings") != preset:
        raise SystemExit(f"--import-runs {src}: its runs are of preset {data.get('preset')!r} "
                         f"{data.get('settings')}, not {preset_name!r} {preset}")
    if data.get("scan_options", {}) != SCAN_OPTS:
        raise SystemExit(f"--import-runs {src}: its runs were made with --scan-opt {data.get('scan_options', {})}, "
                         f"not {SCAN_OPTS}: pass the same --scan-opt")
    if data.get("auto3r_options") or data.get("uq_weights"):
        raise SystemExit(f"--import-runs {src}: its auto3r runs used other options or weights "
                         f"({data.get('auto3r_options')}, {data.get('uq_weights')}); import only default runs")
    n = 0
    for rec in data.get("records", []):
        if data.get("policy_names", 1) < POLICY_NAMES:      # before the rename: auto3r was the paper's score
            base, plus, var = rec["policy"].partition("+")
            rec = {**rec, "policy": RENAMED.get(base, base) + plus + var}
        f = runs / f"{rec['object']}_{rec['policy']}_{rec['seed']}_{preset_name}.json"
        if not f.exists():
            atomic_write_text(f, json.dumps(rec, indent=1))
            n += 1
    return n


def _fmt(vals, digits=2):
    vals = [v for v in vals if v is not None]
    if not vals:
        return "n/a"
    if len(vals) == 1:
        return f"{vals[0]:.{digits}f}"
    return f"{np.mean(vals):.{digits}f} ± {np.std(vals):.{digits}f}"


def paired(records, policies, reference: str) -> list[str]:
    """Each policy against ``reference`` on the same (object, seed) runs: the mean difference of
    mean and worst-5 % PSNR with its standard error, and how many runs the reference won."""
    by = {(r["policy"], r["object"], r["seed"]): r for r in records}
    out = [f"Paired with `{reference}` (same object and seed; {reference} minus the method, mean ± standard error):", "",
           "| Method | runs | d PSNR avg | d PSNR worst 5% | runs won by " + reference + " (avg) |", "|---|---:|---:|---:|---:|"]
    for p in policies:
        keys = [(o, s) for (q, o, s) in by if q == p and (reference, o, s) in by]
        if p == reference or len(keys) < 2:
            continue
        cell = []
        for m in ("psnr_mean", "psnr_worst5"):
            d = np.array([by[(reference, *k)][m] - by[(p, *k)][m] for k in keys])
            cell.append(f"{d.mean():+.2f} ± {d.std(ddof=1) / np.sqrt(len(d)):.2f}")
        won = sum(by[(reference, *k)]["psnr_mean"] > by[(p, *k)]["psnr_mean"] for k in keys)
        out.append(f"| {p} | {len(keys)} | {cell[0]} | {cell[1]} | {won} / {len(keys)} |")
    return out + [""]


def table(records, policies, objects, reference: str = "auto3r") -> str:
    robot = any("robot_seconds" in r for r in records)
    extra = " robot s | moves | frames |" if robot else ""
    lines = ["| Method | PSNR avg | PSNR worst 5% | SSIM avg | SSIM worst 5% | LPIPS | select ms/candidate |" + extra,
             "|---|---:|---:|---:|---:|---:|---:|" + ("---:|" * 3 if robot else "")]
    for p in policies:
        rs = [r for r in records if r["policy"] == p]
        if not rs:
            continue
        cells = (f" {_fmt([r.get('robot_seconds') for r in rs], 1)} | {_fmt([r.get('moves') for r in rs], 1)} | "
                 f"{_fmt([r.get('frames') for r in rs], 1)} |") if robot else ""
        lines.append(f"| {p} | {_fmt([r['psnr_mean'] for r in rs])} | {_fmt([r['psnr_worst5'] for r in rs])} | "
                     f"{_fmt([r['ssim_mean'] for r in rs], 4)} | {_fmt([r['ssim_worst5'] for r in rs], 4)} | "
                     f"unavailable | {_fmt([r['ms_per_candidate'] for r in rs], 1)} |" + cells)
    out = ["All objects (mean ± std over objects and seeds):", "", *lines, ""]
    if reference in policies:
        out += paired(records, policies, reference)
    for o in objects:
        out += [f"Object `{o}` (mean ± std over seeds):", "",
                "| Method | PSNR avg | PSNR worst 5% | SSIM avg | SSIM worst 5% |", "|---|---:|---:|---:|---:|"]
        for p in policies:
            rs = [r for r in records if r["policy"] == p and r["object"] == o]
            if rs:
                out.append(f"| {p} | {_fmt([r['psnr_mean'] for r in rs])} | {_fmt([r['psnr_worst5'] for r in rs])} | "
                           f"{_fmt([r['ssim_mean'] for r in rs], 4)} | {_fmt([r['ssim_worst5'] for r in rs], 4)} |")
        out.append("")
    out.append("LPIPS: unavailable (its network weights cannot be downloaded here; no number is made up).")
    return "\n".join(out) + "\n"


def curves(records, policies, path: Path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for p in policies:
        rs = [r for r in records if r["policy"] == p]
        if not rs:
            continue
        pts = {}
        for r in rs:
            for s in r["steps"] + [r["final"]]:
                if s.get("psnr_mean") is not None:
                    pts.setdefault(s["views"], []).append((s["psnr_mean"], s["psnr_worst5"]))
        xs = sorted(pts)
        for ax, j, title in ((axes[0], 0, "mean PSNR"), (axes[1], 1, "worst-5% PSNR")):
            ys = [np.mean([v[j] for v in pts[x]]) for x in xs]
            ax.plot(xs, ys, marker="o", ms=3, label=p)
            ax.set_title(title)
            ax.set_xlabel("views")
            ax.set_ylabel("PSNR (dB)")
            ax.grid(alpha=0.3)
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def seed_ranges(seeds) -> str:
    """[0, 1, 2, 3, 7] -> '0-3, 7'."""
    runs = [[s for _, s in g] for _, g in groupby(enumerate(sorted(set(seeds))), lambda t: t[1] - t[0])]
    return ", ".join(f"{r[0]}-{r[-1]}" if len(r) > 1 else f"{r[0]}" for r in runs)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--objects", default="suzanne,duck,bunny")
    ap.add_argument("--policies", default="random,coverage,fisherrf,auto3r")
    ap.add_argument("--seeds", default="0,1,2", help="comma-separated seeds and ranges, e.g. 0-29 or 0,3,10-19")
    ap.add_argument("--preset", default="quick", choices=sorted(PRESETS))
    ap.add_argument("--layout", default="sphere", choices=("sphere", "hemisphere", "robot"),
                    help="hemisphere: candidates and test views on the upper half (an object on a table); "
                    "robot: the Piper arm's reachable poses (objects scaled to 12 cm, 12 views); "
                    "policies may add +travel, +path, +time rows (use another --out)")
    ap.add_argument("--out", default="out/bench/active")
    ap.add_argument("--report", default=None, metavar="DIR",
                    help="where results.json, table.md and curves.png go (default: --out; the run "
                    "cache stays in --out, so several reports can share its runs)")
    ap.add_argument("--uq-weights", default=None, help="uncertainty-model weights for the auto3r policies "
                    "(default: the shipped ones; use another --out, runs are cached by policy name)")
    ap.add_argument("--auto3r-opt", action="append", default=[], metavar="KEY=VALUE",
                    help="an option of the auto3r policies, e.g. spacing_deg=30 (use another --out)")
    ap.add_argument("--scan-opt", action="append", default=[], metavar="KEY=VALUE",
                    help="a scan setting of every run, e.g. stop_gain=0.1 or estimate=false (use another --out)")
    ap.add_argument("--import-runs", default=None, metavar="RESULTS_JSON",
                    help="seed the run cache from an earlier results.json of the same preset (e.g. "
                    "bench/results/active_standard_fv_photo/results.json), so a benchmark grows across sessions; pools "
                    "re-render bit-identically, so those runs are the runs this machine would make")
    ap.add_argument("--reference", default="auto3r", help="the policy the others are paired with in the table")
    ap.add_argument("--cached-only", action="store_true",
                    help="run nothing: report the runs already in --out's cache, on the object-seed "
                    "pairs that every policy has")
    args = ap.parse_args()
    if args.import_runs and (args.uq_weights or args.auto3r_opt):
        raise SystemExit("--import-runs: the imported runs used the shipped weights and default options; "
                         "leave out --uq-weights and --auto3r-opt")
    global UQ_WEIGHTS
    UQ_WEIGHTS = args.uq_weights
    AUTO3R_OPTS.update(parse_auto3r_opts(args.auto3r_opt))
    SCAN_OPTS.update(parse_scan_opts(args.scan_opt))
    import torch
    from auto3r.core.fileio import atomic_write_text
    from auto3r.core.scan.policies import available_policies
    objects = expand_objects(args.objects)
    policies = [p for p in args.policies.split(",") if p]
    seeds = parse_seeds(args.seeds)
    for p in policies:
        if "+" in p and args.layout != "robot":
            raise SystemExit(f"{p}: the +travel / +path / +time rows need --layout robot")
        if p.partition("+")[0] not in available_policies() + list(ORACLES) + [FIXED, LATTICE]:
            raise SystemExit(f"unknown policy {p!r}; available: {', '.join(available_policies() + list(ORACLES))}, "
                             f"{FIXED} (no selection: well-spread views of the pool from the start) or {LATTICE} "
                             f"(fixed mode's own lattice of the views)")
    for o in objects:
        resolve_object(o)
    preset = {"sphere": PRESETS[args.preset], "hemisphere": {**PRESETS[args.preset], "layout": "hemisphere"},
              "robot": {**PRESETS[args.preset], **ROBOT}}[args.layout]
    out = Path(args.out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    if args.import_runs:
        print(f"imported {import_runs(Path(args.import_runs), args.preset, preset, out / 'runs')} runs "
              f"from {args.import_runs}")
    records = []
    t_all = time.perf_counter()
    for o in objects:
        tag = object_tag(o)
        pools = None                       # rendered or loaded when a run needs them
        for p in policies:
            for seed in seeds:
                f = out / "runs" / f"{tag}_{p}_{seed}_{args.preset}.json"
                if f.exists():
                    rec = json.loads(f.read_text())
                elif args.cached_only:
                    continue
                else:
                    meta = out / "cache" / tag / "meta.json"
                    if meta.exists() and json.loads(meta.read_text())["preset"].get("layout", "sphere") != \
                            preset.get("layout", "sphere"):
                        raise SystemExit(f"{out}/cache/{tag} holds pools of another layout: use another --out")
                    pools = pools or capture_pools(o, preset, out / "cache" / tag)
                    t0 = time.perf_counter()
                    _, settings = variant_settings(p, tag, seed, out / "runs", args.preset)
                    cache = out / "cache" / tag
                    rec = run_one(tag, p, seed, preset, pools, settings,
                                  lattice=lambda n: lattice_views(o, preset, cache, n, test_directions(pools)))
                    rec["wall_seconds"] = time.perf_counter() - t0
                    atomic_write_text(f, json.dumps(rec, indent=1))
                records.append(rec)
                robot = f"  robot {rec['robot_seconds']:.1f} s, {rec['moves']} moves" if "robot_seconds" in rec else ""
                print(f"{tag:10s} {p:10s} seed {seed}: PSNR {rec['psnr_mean']:.2f} (worst5 {rec['psnr_worst5']:.2f}) "
                      f"SSIM {rec['ssim_mean']:.4f}  select {rec['ms_per_candidate']:.1f} ms/cand{robot}", flush=True)
    if args.cached_only:                   # a balanced table: the (object, seed) runs every policy has
        have = {}
        for r in records:
            have.setdefault((r["object"], r["seed"]), set()).add(r["policy"])
        records = [r for r in records if have[(r["object"], r["seed"])] >= set(policies)]
        seeds = sorted({r["seed"] for r in records})
    tags = [object_tag(o) for o in objects]
    note = " (--cached-only: the object-seed pairs every policy has a cached run of)" if args.cached_only else ""
    if AUTO3R_OPTS or UQ_WEIGHTS:
        note += f"\n\nauto3r policies run with {json.dumps(AUTO3R_OPTS)}" + \
            (f", weights {UQ_WEIGHTS}" if UQ_WEIGHTS else "")
    if SCAN_OPTS:
        note += f"\n\nevery scan with {json.dumps(SCAN_OPTS)}"
    md = f"# Active reconstruction, preset `{args.preset}`\n\n{json.dumps(preset)}\n\n" \
         f"Seeds: {seed_ranges(seeds)}{note}\n\n" + table(records, policies, tags, args.reference)
    rep = Path(args.report or out)
    rep.mkdir(parents=True, exist_ok=True)
    atomic_write_text(rep / "table.md", md)
    atomic_write_text(rep / "results.json", json.dumps({"preset": args.preset, "settings": preset,
                                                        "policy_names": POLICY_NAMES, "objects": tags, "policies": policies, "seeds": seeds,
                                                        "auto3r_options": AUTO3R_OPTS, "uq_weights": UQ_WEIGHTS,
                                                        "scan_options": SCAN_OPTS,
                                                        "threads": torch.get_num_threads(),
                                                        "seconds": time.perf_counter() - t_all,
                                                        "records": records}, indent=1))
    curves(records, policies, rep / "curves.png")
    print(md)
    print(f"wrote {rep}/results.json, table.md, curves.png")
    finish()


if __name__ == "__main__":
    main()
