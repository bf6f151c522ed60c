"""Viewpoint sets around an object (no bpy): Fibonacci spheres / hemispheres looking at the centre.
Below both scan/ (the candidate and test pools) and robot/ (the arm's lattice of views)."""
from __future__ import annotations

import math

import numpy as np

from .cameras import Camera, distance_to_fit, look_at

GOLDEN_ANGLE = math.pi * (3.0 - math.sqrt(5.0))


def fibonacci_directions(n: int, hemisphere: bool = False, offset: float = 0.5,
                         rotation: float = 0.0) -> np.ndarray:
    """``n`` well-spread unit vectors (z up). ``offset`` in (0, 1) shifts the lattice along z and
    ``rotation`` (radians) about z, so two sets with different values never coincide."""
    if n <= 0:
        raise ValueError(f"need at least one viewpoint, got {n}")
    i = np.arange(n, dtype=np.float64)
    t = (i + offset) / n
    z = (1.0 - t) if hemisphere else (1.0 - 2.0 * t)
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, 1.0))
    phi = i * GOLDEN_ANGLE + rotation
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], -1)


def orbit_cameras(directions: np.ndarray, center, distance: float, width: int, height: int,
                  fov_x_deg: float) -> list[Camera]:
    """Cameras at ``center + distance * d`` looking at ``center``."""
    center = np.asarray(center, dtype=np.float64)
    cams = []
    for d in np.asarray(directions, dtype=np.float64):
        eye = center + distance * d
        cams.append(Camera.from_fov(look_at(eye, center), width, height, fov_x_deg))
    return cams


def fit_distance(radius: float, fov_x_deg: float, margin: float = 1.1) -> float:
    """Camera distance at which the object's bounding sphere fills the view with a margin."""
    return distance_to_fit(radius, math.radians(fov_x_deg), margin)


def farthest_point_order(positions: np.ndarray, first: int = 0, k: int | None = None) -> list[int]:
    """Indices chosen by farthest-point sampling, starting with ``first``."""
    pos = np.asarray(positions, dtype=np.float64)
    k = len(pos) if k is None else min(k, len(pos))
    chosen = [first]
    d = np.linalg.norm(pos - pos[first], axis=1)
    while len(chosen) < k:
        nxt = int(np.argmax(d))
        chosen.append(nxt)
        d = np.minimum(d, np.linalg.norm(pos - pos[nxt], axis=1))
    return chosen


def candidate_directions(n: int, layout: str = "sphere", plan: int = 0) -> np.ndarray:
    """The pool's ``n`` directions: the first ``plan`` of them fixed mode's lattice of ``plan``
    views (ScanConfig.plan_size), then a lattice of the other ``n - plan`` (paper: 256)."""
    hemi = getattr(layout, "value", layout) == "hemisphere"
    if not 0 <= plan <= n:
        raise ValueError(f"a pool of {n} cannot hold a plan of {plan} views")
    if not plan:
        return fibonacci_directions(n, hemisphere=hemi)
    parts = [fibonacci_directions(k, hemisphere=hemi) for k in (plan, n - plan) if k]
    return np.concatenate(parts)


PLAN_CELL = 0.5   # a plan view's cell: the cameras nearest it, within this x the plan's spacing


def plan_cells(positions, center, plan: int, hemisphere: bool = False,
               frac: float = PLAN_CELL) -> tuple[np.ndarray, np.ndarray]:
    """For each camera of a pool whose first ``plan`` cameras are the plan (fixed mode's views):
    the plan view nearest it (by angle from ``center``), and whether it lies within ``frac`` x
    the plan's spacing sqrt(area / plan) of it (72 deg for 8 views on the sphere, 32 for 40)."""
    d = np.asarray(positions, np.float64) - np.asarray(center, np.float64)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    ang = np.degrees(np.arccos(np.clip(d @ d[:plan].T, -1.0, 1.0)))
    spacing = np.degrees(np.sqrt((2.0 if hemisphere else 4.0) * np.pi / plan))
    return ang.argmin(1), ang.min(1) <= frac * spacing


LATTICE_TURNS = 48     # the held-out lattices' turns about z tried at setup
MIN_APART_DEG = 3.0    # ... each of their views at least this far from every other camera
TEST_LATTICE = 2       # 1: the fixed test lattice (records before 2026-12-24); 2: turned at setup


def test_directions(n: int, layout: str = "sphere", train=None) -> np.ndarray:
    """The separate test pool: a shifted lattice (never a candidate's) turned about z so that its
    views lie as near the training directions ``train`` (the layout's candidates; fixed mode: the
    views) as a random direction does, each at least MIN_APART_DEG from them; without ``train``,
    the first turn."""
    return _turned(n, layout, train, None, offset=0.25, first=1.0)


def validation_directions(n: int, layout: str = "sphere", train=None, apart=None) -> np.ndarray:
    """The validation pool (the scan's own held-out views): a z-symmetric lattice turned like the
    test lattice, each view also at least MIN_APART_DEG from ``apart`` (the test views)."""
    return _turned(n, layout, train, apart, offset=0.5, first=2.0)


def _turned(n: int, layout: str, train, apart, offset: float, first: float) -> np.ndarray:
    """A Fibonacci lattice of ``n`` views turned about z (LATTICE_TURNS turns from ``first``) to
    lie as near ``train`` as a random direction does on average, every view at least
    MIN_APART_DEG from ``train`` and ``apart`` (where no turn is, the one farthest from them). A
    held-out set nearer the training views than random reads high, a farther one low
    (bench/view_lattices.py)."""
    hemi = layout == "hemisphere"
    turns = np.arange(LATTICE_TURNS) * (2 * math.pi / LATTICE_TURNS) + first
    if train is None or not len(train):
        return fibonacci_directions(n, hemisphere=hemi, offset=offset, rotation=float(turns[0]))
    train = np.asarray(train, np.float64)
    others = np.concatenate([train] + ([np.asarray(apart, np.float64)] if apart is not None and len(apart) else []))
    random = nearest_degrees(fibonacci_directions(2000, hemisphere=hemi, rotation=0.123), train).mean()
    best = None
    for t in turns:
        d = fibonacci_directions(n, hemisphere=hemi, offset=offset, rotation=float(t))
        sep = nearest_degrees(d, others).min()
        off = abs(nearest_degrees(d, train).mean() / random - 1)
        key = (0, off) if sep >= MIN_APART_DEG else (1, -sep)
        if best is None or key < best[0]:
            best = (key, d)
    return best[1]


def nearest_degrees(held: np.ndarray, others: np.ndarray) -> np.ndarray:
    """Each of ``held``'s directions' angle (degrees) to the nearest of ``others``."""
    return np.degrees(np.arccos(np.clip((held @ np.asarray(others).T).max(1), -1.0, 1.0)))
