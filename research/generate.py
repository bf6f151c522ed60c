"""Generate the uncertainty model's training data (Blender side; main thread).

    python -m auto3r.research uq-data --out DIR --objects N

For object i (seeded by (seed, i)): a random procedural object (procedural.py) under a random
bundled world HDRI (random rotation and strength), ``views`` random viewpoints on a sphere
around it rendered with Cycles, then data.object_samples trains 3DGS on random subsets
and stores render/target pairs. One file per object, written atomically: rerunning the command
resumes where it stopped. The benchmark objects (suzanne, duck, bunny) are never generated.

With ``--meshes DIR`` the objects are real meshes instead (bench/heldout_meshes.py
--train-meshes writes CGAL's), object ``MESH_START + k`` the k-th file (sorted): scaled to the procedural
objects' size, turned at random, and with probability 0.7 given a random material (else the
default grey, as a mesh without materials renders).
"""
from __future__ import annotations

import math
from pathlib import Path
import time
from typing import Callable

import bpy
import numpy as np

from . import data as U
from ..core import viewpoints as VP
from ..core.cameras import look_at
from ..core.fileio import ensure_writable_dir
from ..core.scan.setup import EXTENT_FACTOR, padded_box
from ..auto3r_addon import scene as S
from ..core.scan.config import HDRI_NAMES
from ..auto3r_addon.capture import BlenderCapturer, RenderSettings
from .procedural import build_random_object, random_material


def random_directions(n: int, rng: np.random.Generator) -> np.ndarray:
    d = rng.normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


MESH_START = 7000      # object index of the first real mesh (procedural indices stay below)


def mesh_files(cfg: U.UQDataConfig) -> list[Path]:
    from ..core.assets.meshfiles import SUPPORTED_MESH_EXTENSIONS
    files = sorted(p for p in Path(cfg.meshes).iterdir() if p.suffix.lower() in SUPPORTED_MESH_EXTENSIONS)
    if not files:
        raise ValueError(f"no mesh files in {cfg.meshes}")
    return files


def real_mesh_object(path: Path, rng: np.random.Generator, name: str):
    """A real mesh as a training object: about a procedural object's size, turned at random."""
    from mathutils import Euler, Matrix
    obj = S.import_mesh(path)
    obj.name = name
    me = obj.data
    geom = S.object_geometry(obj)
    me.transform(Matrix.Translation(tuple(-float(c) for c in geom.center)))
    me.transform(Matrix.Scale(0.6 / geom.radius, 4))
    me.transform(Euler(tuple(float(a) for a in rng.uniform(-math.pi, math.pi, 3))).to_matrix().to_4x4())
    me.update()
    if rng.random() < 0.7:
        me.polygons.foreach_set("use_smooth", np.ones(len(me.polygons), dtype=bool))
    if rng.random() < 0.7:
        me.materials.clear()
        me.materials.append(random_material(f"{name}_mat", rng))
    bpy.context.view_layer.update()
    return obj


def render_object(index: int, cfg: U.UQDataConfig, mesh: Path | None = None):
    """Build object ``index`` (procedural, or the real ``mesh``) and render its views:
    (views, box_min, box_max, extent, radius, info)."""
    rng = np.random.default_rng([cfg.seed, index])
    S.reset_scene()
    if mesh is not None:
        obj = real_mesh_object(mesh, rng, f"UQObject{index:05d}")
    else:
        obj = build_random_object(rng, f"UQObject{index:05d}", parts=cfg.parts)
    geom = S.object_geometry(obj)
    center, radius = geom.center, geom.radius
    settings = RenderSettings(resolution=cfg.resolution, samples=cfg.samples, hdri=str(rng.choice(HDRI_NAMES)),
                              hdri_strength=float(rng.uniform(0.5, 1.8)),
                              hdri_rotation_deg=float(rng.uniform(0, 360)), seed=index)
    with BlenderCapturer(bpy.context.scene, settings) as cap:
        fov = math.degrees(cap.camera(np.eye(4)).fov_x)
        base = VP.fit_distance(radius, fov)
        dists = base * rng.uniform(1.0, 1.3, cfg.views)
        views = [cap.capture(cap.camera(look_at(center + r * d, center)), f"v{j:02d}")
                 for j, (d, r) in enumerate(zip(random_directions(cfg.views, rng), dists))]
    info = {"mesh": mesh.name if mesh is not None else None, "hdri": settings.hdri, "hdri_strength": settings.hdri_strength, "faces": len(obj.data.polygons),
            "materials": len(obj.data.materials)}
    return views, *padded_box(geom), EXTENT_FACTOR * float(dists.mean()), radius, info


def generate(out: str, objects: int, cfg: U.UQDataConfig | None = None, start: int = 0,
             say: Callable[[str], None] = print, should_stop: Callable[[], bool] = lambda: False) -> int:
    """Generate objects start..start+objects-1 that are not on disk yet; returns how many were made."""
    cfg = cfg or U.UQDataConfig()
    cfg.validate()
    meshes = mesh_files(cfg) if cfg.meshes else None
    if meshes is not None:     # mesh k is object MESH_START + k; --start and --objects count meshes
        objects = min(objects or len(meshes), len(meshes) - start)
        start += MESH_START
    if objects < 1:
        raise ValueError("--objects must be at least 1")
    root = ensure_writable_dir(out)
    (Path(root) / "objects").mkdir(exist_ok=True)
    U.write_manifest(root, cfg)
    made = 0
    for i in range(start, start + objects):
        path = U.object_path(root, i)
        if path.exists():
            continue
        if should_stop():
            break
        t0 = time.perf_counter()
        views, bmin, bmax, extent, radius, info = render_object(i, cfg, meshes[i - MESH_START] if meshes else None)
        t1 = time.perf_counter()
        arrays = U.object_samples(views, bmin, bmax, extent, radius, cfg, seed=int(1_000_003 * cfg.seed + i),
                                  should_stop=should_stop)
        if arrays is None:
            break
        U.save_object(path, arrays)
        made += 1
        say(f"[auto3r] uq-data object {i}{' (' + info['mesh'] + ')' if info['mesh'] else ''}: {len(arrays['rgb'])} samples, mean SSIM "
            f"{arrays['ssim'].mean():.3f}, {info['hdri']}, render {t1 - t0:.1f}s, "
            f"train {time.perf_counter() - t1:.1f}s")
    return made
