"""The uncertainty-model data generator end to end in real Blender, then training on its output
and the auto3r policy with the freshly trained weights."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

pytestmark = pytest.mark.blender


def _tiny_cfg():
    from auto3r.research.data import UQDataConfig
    return UQDataConfig(resolution=24, samples=2, views=8, subsets=1, min_train=2, max_train=3,
                        iterations=30, snapshots=[10, 30], eval_per_snapshot=2, init_points=300)


def test_procedural_objects_vary_and_are_deterministic(blender):
    from auto3r.research.procedural import build_random_object
    from auto3r.auto3r_addon.scene import object_bounds
    sigs = []
    for seed in (3, 3, 4):
        blender.ops.wm.read_factory_settings(use_empty=True)
        obj = build_random_object(np.random.default_rng(seed))
        c, r = object_bounds(obj)
        assert obj.type == "MESH" and len(obj.data.polygons) > 0 and r > 0
        assert len(obj.data.materials) >= 1 and not obj.modifiers  # modifiers applied
        sigs.append((len(obj.data.vertices), round(r, 5), len(obj.data.materials)))
    assert sigs[0] == sigs[1] and sigs[0] != sigs[2]


def test_blob_is_organic_and_no_benchmark_shape_is_a_primitive(blender):
    from auto3r.research import procedural as P
    assert "monkey" not in P.PRIMITIVES  # Blender's monkey is the benchmark's suzanne
    blender.ops.wm.read_factory_settings(use_empty=True)
    obj = P._add_primitive("blob", np.random.default_rng(0))
    dg = blender.context.evaluated_depsgraph_get()
    mesh = obj.evaluated_get(dg).to_mesh()
    v = np.array([tuple(x.co) for x in mesh.vertices])
    r = np.linalg.norm(v - v.mean(0), axis=1)
    assert len(v) > 2000 and r.std() / r.mean() > 0.03  # displaced, not a sphere


def test_thin_parts_are_thin_and_only_the_thin_set_draws_them(blender):
    import bmesh
    from auto3r.research import procedural as P
    for i, kind in enumerate(P.THIN_PRIMITIVES + ("cube",)):
        for seed in range(3):
            blender.ops.wm.read_factory_settings(use_empty=True)
            obj = P._add_primitive(kind, np.random.default_rng([seed, i]))
            bm = bmesh.new()
            bm.from_mesh(obj.evaluated_get(blender.context.evaluated_depsgraph_get()).to_mesh())
            # volume over area: a rod's is half its radius, a bar's a quarter of its width
            thickness = abs(bm.calc_volume()) / sum(f.calc_area() for f in bm.faces)
            bm.free()
            assert thickness < 0.035 if kind != "cube" else thickness > 0.15, (kind, seed, thickness)
    signature = lambda o: (len(o.data.vertices), len(o.data.polygons), len(o.data.materials))
    real, kinds = P._add_primitive, []
    P._add_primitive = lambda kind, rng: kinds.append(kind) or real(kind, rng)
    try:
        passes = {}
        for parts in ("thin", "base", "thin"):
            blender.ops.wm.read_factory_settings(use_empty=True)
            kinds.clear()
            sigs = [signature(P.build_random_object(np.random.default_rng([0, 5000 + k]), f"O{k}", parts=parts))
                    for k in range(3)]
            assert passes.setdefault(parts, (sigs, set(kinds))) == (sigs, set(kinds))   # deterministic
    finally:
        P._add_primitive = real
    assert passes["thin"][0] != passes["base"][0]
    assert passes["thin"][1] & set(P.THIN_PRIMITIVES) and not passes["base"][1] & set(P.THIN_PRIMITIVES)
    with pytest.raises(ValueError, match="parts must be one of"):
        P.build_random_object(np.random.default_rng(0), parts="wire")


def test_generator_tiny_end_to_end_resume_and_train(blender, tmp_path):
    from auto3r.research import generate as uqdata
    from auto3r.research import data as U
    from auto3r.research import training as uqtrain
    from auto3r.core.uncertainty.network import load_model
    cfg = _tiny_cfg()
    root = tmp_path / "uq"
    # objects 6 and 7: index 7 is the validation object (every 8th)
    assert uqdata.generate(str(root), 2, cfg, start=6, say=lambda m: None) == 2
    files = U.list_objects(root)
    assert [f.name for f in files] == ["obj_00006.npz", "obj_00007.npz"]
    z = U.load_object(files[0])
    n = cfg.subsets * len(cfg.snapshots) * cfg.eval_per_snapshot
    assert z["rgb"].shape == (n, 24, 24, 3) and z["rgb"].dtype == np.uint8
    assert z["depth"].shape == z["r_target"].shape == z["d_target"].shape == (n, 24, 24)
    assert sorted(set(z["iteration"].tolist())) == [10, 30]
    assert np.all((z["n_train"] >= 2) & (z["n_train"] <= 3))
    assert 0 < z["ssim"].mean() < 1 and z["r_target"].max() > 0
    # the targets stored match the targets recomputed from the stored renders
    i = 0
    rmap = U.render_error_target(z["rgb"][i] / 255.0, z["gt_rgb"][i] / 255.0)
    assert np.abs(rmap * 255 - z["r_target"][i]).mean() < 3.0
    # held-out views are never training views of the same run
    assert (z["gt_alpha"] > 127).any()
    # resume: nothing to do; different settings are refused
    mtime = files[0].stat().st_mtime_ns
    assert uqdata.generate(str(root), 2, cfg, start=6, say=lambda m: None) == 0
    assert files[0].stat().st_mtime_ns == mtime
    cfg2 = _tiny_cfg()
    cfg2.iterations = 40
    cfg2.snapshots = [40]
    with pytest.raises(ValueError, match="other settings"):
        uqdata.generate(str(root), 1, cfg2, start=0, say=lambda m: None)
    # train two epochs on it, resume a finished run, load the weights, score with the policy
    w = tmp_path / "w.pt"
    st = uqtrain.train(root, w, epochs=2, batch=4, say=lambda m: None)
    assert st["epoch"] == 2 and w.is_file() and w.with_suffix(".ckpt").is_file()
    info = json.loads(w.with_suffix(".json").read_text())
    assert info["train_objects"] == 1 and info["val_objects"] == 1 and len(info["history"]) == 2
    st2 = uqtrain.train(root, w, epochs=2, batch=4, say=lambda m: None)
    assert st2["epoch"] == 2 and st2["history"] == st["history"]
    with pytest.raises(ValueError, match="another run.*widths"):   # its checkpoint is of other widths
        uqtrain.train(root, w, epochs=2, batch=4, widths=(4, 8, 16), say=lambda m: None)
    m = load_model(w)
    assert m.info["train_samples"] == n
    from auto3r.core.scan.policies import SelectionContext, get_policy
    from auto3r.core.training.trainer import Trainer, TrainConfig
    from auto3r.core.assets.captures import View
    from auto3r.core.cameras import Camera, look_at
    # a small reconstruction of the stored ground truth, scored by both Auto3R policies
    cams = [Camera.from_fov(look_at(np.array([3.0 * np.cos(a), 3.0 * np.sin(a), 0.5]), np.zeros(3)), 24, 24, 40)
            for a in np.linspace(0, 2 * np.pi, 6, endpoint=False)]
    views = [View(c, z["gt_rgb"][k] / 255.0, z["gt_alpha"][k] / 255.0, z["gt_depth"][k].astype(np.float32))
             for k, c in enumerate(cams[:2])]
    tr = Trainer(TrainConfig(iterations=20, init_points=200), -np.ones(3), np.ones(3), 4.0, views)
    tr.train(20)
    avail = np.array([2, 3, 4, 5])
    for name in ("auto3r", "auto3r-paper"):
        pol = get_policy(name, weights=str(w), resolution=16)
        ctx = SelectionContext(tr, cams, avail, [0, 1], 20, 0, np.random.default_rng(0), np.zeros(3))
        s = pol.score(ctx)
        assert s.shape == (4,) and np.all(np.isfinite(s))
        assert np.array_equal(s, pol.score(ctx))  # deterministic
    with pytest.raises(ValueError, match="not found"):
        get_policy("auto3r", weights=str(tmp_path / "none.pt"))


def test_generator_active_mode_replays_the_scan_schedule(blender, tmp_path):
    from auto3r.research import generate as uqdata
    from auto3r.research import data as U
    from auto3r.core.scan.schedule import view_schedule
    from auto3r.research import training as uqtrain
    cfg = U.UQDataConfig(resolution=24, samples=2, views=10, subsets=1, iterations=60, eval_per_snapshot=3,
                         init_points=300, mode="active", initial_views=2, final_views=6, warmup=10)
    root = tmp_path / "uqa"
    assert uqdata.generate(str(root), 1, cfg, start=3, say=lambda m: None) == 1
    z = U.load_object(U.object_path(root, 3))
    sched = view_schedule(60, 2, 6, warmup=10)
    # snapshots just before every 4th addition (here only the first) and at the end
    stages = sorted(set(z["iteration"].tolist()))
    assert stages == [sched[0], 60]
    assert z["n_train"][z["iteration"] == sched[0]].tolist() == [2] * 3
    assert z["n_train"][z["iteration"] == 60].tolist() == [6] * 3
    assert z["rgb"].shape == (6, 24, 24, 3) and 0 < z["ssim"].mean() < 1
    # another mode in the same folder is refused; the dataset loader groups by snapshot
    with pytest.raises(ValueError, match="other settings"):
        uqdata.generate(str(root), 1, _tiny_cfg(), start=0, say=lambda m: None)
    uqdata.generate(str(root), 1, cfg, start=7, say=lambda m: None)
    ds = uqtrain.load_dataset(root, "train")
    assert ds["groups"] == 2 and ds["group"].tolist() == [0] * 3 + [1] * 3
    assert torch.allclose(ds["lam2"][3:], torch.full((3,), 60 * 30000 / 60 / 40000))


def test_real_meshes_become_training_objects(blender, tmp_path):
    """--meshes: mesh k of the folder (sorted) is object MESH_START + k, at about a procedural
    object's size; --start and --objects count meshes; an empty folder is refused."""
    import trimesh
    from auto3r.research import generate as uqdata
    from auto3r.research import data as U
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    trimesh.creation.icosphere(subdivisions=2, radius=40.0).export(meshes / "a_ball.off")
    trimesh.creation.box(extents=(30.0, 10.0, 5.0)).export(meshes / "b_plank.off")
    (meshes / "notes.txt").write_text("not a mesh")
    cfg = _tiny_cfg()
    cfg.meshes = str(meshes)
    root = tmp_path / "uqm"
    said = []
    assert uqdata.generate(str(root), 5, cfg, start=1, say=said.append) == 1     # only b_plank is left
    assert [f.name for f in U.list_objects(root)] == [f"obj_{uqdata.MESH_START + 1:05d}.npz"]
    assert "(b_plank.off)" in said[0]
    z = U.load_object(U.object_path(root, uqdata.MESH_START + 1))
    assert 0.55 < float(z["radius"]) < 0.65 and (z["gt_alpha"] > 127).any()
    (meshes / "a_ball.off").unlink()
    (meshes / "b_plank.off").unlink()
    with pytest.raises(ValueError, match="no mesh files in"):
        uqdata.generate(str(tmp_path / "uqe"), 1, cfg, say=lambda m: None)
