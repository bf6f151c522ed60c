"""One scan for every front end: the operator and the Python API give the same outputs, and the
layers import one way (operators/ and panels/ use auto3r_addon/, never the reverse)."""
from __future__ import annotations

import ast
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TIMING = {"seconds", "train_seconds", "selection_seconds", "total_seconds", "selection_ms", "capture_ms",
          "ms_per_candidate", "estimate_seconds", "environment", "object"}


def _files(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())


def _strip(x):
    """metrics.json without wall-clock times, the environment and the object's spelling."""
    if isinstance(x, dict):
        return {k: _strip(v) for k, v in x.items() if k not in TIMING}
    if isinstance(x, list):
        return [_strip(v) for v in x]
    return x


@pytest.mark.blender
def test_operator_and_api_give_the_same_scan(blender, tmp_path):
    bpy = blender
    import auto3r
    from auto3r.auto3r_addon import api, jobs
    from auto3r.auto3r_addon.scene import build_default_object
    from auto3r.auto3r_addon.settings import config_from_settings
    auto3r.register()
    try:
        s = bpy.context.scene.auto3r
        s.quality, s.resolution, s.iterations, s.samples = 'CUSTOM', 32, 80, 4
        s.views, s.candidates, s.eval_views, s.method = 6, 10, 3, 'AUTO3R'
        s.output_dir = str(tmp_path / "operator")
        config, out = config_from_settings(s)
        # the Python API first: it resets the scene and builds its own Suzanne
        metrics = api.scan(config, str(tmp_path / "api"), "suzanne", progress=None)
        build_default_object()
        s = bpy.context.scene.auto3r
        s.quality, s.resolution, s.iterations, s.samples = 'CUSTOM', 32, 80, 4
        s.views, s.candidates, s.eval_views, s.method = 6, 10, 3, 'AUTO3R'
        s.output_dir = str(tmp_path / "operator")
        assert bpy.ops.auto3r.start_scan(mode='BLOCKING') == {'FINISHED'}
        assert jobs.last_job(bpy.context.scene.name).state == "DONE"
    finally:
        jobs.cancel_all()
        auto3r.unregister()
    a, b = tmp_path / "api", tmp_path / "operator"
    assert _files(a) == _files(b) and "captures/transforms.json" in _files(a)
    ma, mb = (json.loads((d / "metrics.json").read_text()) for d in (a, b))
    assert ma["format_version"] == mb["format_version"] == 1
    assert _strip(ma) == _strip(mb)
    assert ma["psnr_mean"] == metrics["psnr_mean"] and len(ma["captured"]) == 6
    # the same scan, bit for bit: captures, cameras and the assets
    for rel in ("asset.ply", "asset.splat", "captures/transforms.json", "captures/train/cameras.json",
                "captures/eval/cameras.json", "compare.png"):
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel


def _imports(path: Path) -> list[str]:
    """Absolute module names a file imports (relative imports resolved inside the package)."""
    pkg = ["auto3r", *path.relative_to(ROOT).with_suffix("").parts]
    if pkg[-1] == "__init__":
        pkg = pkg[:-1]
    else:
        pkg = pkg[:-1]
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = pkg[:len(pkg) - node.level + 1] if node.level else []
            mod = ".".join(base + ([node.module] if node.module else []))
            out += [mod] + [f"{mod}.{a.name}" for a in node.names]
    return out


def test_layers_import_one_way():
    """auto3r_addon/ and core/ never import the UI layers; core/ never imports auto3r_addon/; no
    product module imports the research pipeline or the benchmarks (they stay out of the zip)."""
    research = ("auto3r.research", "research_policies", "common")
    rules = {"auto3r_addon": ("auto3r.operators", "auto3r.panels") + research,
             "core": ("auto3r.operators", "auto3r.panels", "auto3r.auto3r_addon") + research,
             "operators": research, "panels": research}
    offenders = []
    for folder, banned in rules.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            for name in _imports(path):
                if name.startswith(banned):
                    offenders.append(f"{path.relative_to(ROOT)} imports {name}")
    assert not offenders, "\n".join(offenders)


def test_import_walker_resolves_relative_imports(tmp_path):
    """The walker is real: it sees a relative import of the UI from auto3r_addon/."""
    assert "auto3r.operators.scan" in _imports(ROOT / "__init__.py")
    assert "auto3r.auto3r_addon.scene" in _imports(ROOT / "research" / "procedural.py")   # research -> product
    assert any(n.startswith("auto3r.core.scan") for n in _imports(ROOT / "auto3r_addon" / "api.py"))


def test_architecture_page_names_every_module():
    """docs/architecture.md matches the folders: every package and module is named."""
    arch = (ROOT / "docs" / "architecture.md").read_text(encoding="utf-8")
    missing = []
    for folder in ("core", "auto3r_addon", "operators", "panels", "research"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            rel = path.relative_to(ROOT)
            if path.name == "__init__.py":
                if f"{rel.parent.name}/" not in arch:
                    missing.append(str(rel.parent))
            elif path.stem not in arch:
                missing.append(str(rel))
    assert not missing, f"docs/architecture.md does not mention: {missing}"


_POOLED = """
import json, os, sys
sys.path.insert(0, {bench!r})
import common
preset = dict(resolution=24, candidates=8, test_views=2, iterations=60, samples=2, initial_views=3,
              final_views=5)
cache = __import__("pathlib").Path({cache!r})
pools = common.capture_pools("suzanne", preset, cache) if {render} else common.load_pools(cache)
res = common.run_pooled(pools, preset, 0, common.make_policy("auto3r", pools.cands))
print("RESULT", json.dumps({{"psnr": res.metrics["psnr_mean"], "captured": res.captured,
                           "means": float(res.trainer.gaussians.means.sum())}}))
sys.stdout.flush(); os._exit(0)
"""


@pytest.mark.blender
def test_pooled_run_does_not_depend_on_rendering_in_the_same_process(tmp_path):
    """A benchmark run gives the same result whether its pools were just rendered (Blender and
    Cycles ran in this process) or are loaded from the cache by a fresh process."""
    import subprocess
    import sys
    pytest.importorskip("bpy")
    out = []
    for render in (True, False):
        code = _POOLED.format(bench=str(ROOT / "bench"), cache=str(tmp_path / "cache"), render=render)
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600,
                           env={**__import__("os").environ, "NUMBA_NUM_THREADS": "1"})
        line = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
        assert line, r.stdout[-2000:] + r.stderr[-2000:]
        out.append(json.loads(line[-1][7:]))
    assert out[0] == out[1] and len(out[0]["captured"]) == 5
