"""Joint-space moves between camera poses (no bpy): collision-checked, within the joint,
velocity and acceleration limits, time-parameterised, and sampled into a :class:`Trajectory`.

A move is a straight line in joint space when that line is collision-free; otherwise it
takes the quickest chain of straight moves through the roadmap's nodes (the rest pose and
every candidate's joints, collision-free by construction) or, failing that, detours through
waypoints on an arc around the object (at the views' distance, then over the top), each
solved by IK next to the one before. Each straight segment follows a
trapezoidal velocity profile shared by every joint (they start and stop together), so every
joint's speed and acceleration are bounded by construction; a detour stops at its waypoints.
The plan uses ``speed`` x :data:`PLAN_MARGIN` of the limits: sampling and the SDK's 0.001-degree
integers add a little on top.
"""
from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np

from .collision import Obstacles
from .ik import IKError, solve_ik
from .piper import ACCELERATION_LIMIT, VELOCITY_LIMIT, CameraMount, camera_pose
from .trajectory import SAMPLE_RATE, RobotCapture, RobotMove, Trajectory

PLAN_MARGIN = 0.9
CHECK_STEP = math.radians(1.0)   # collision checks every degree of the fastest joint
DWELL = 0.5                      # s the arm holds still at a view for its capture


class PlanningError(ValueError):
    """No collision-free move joins two poses."""


def limits(speed: float) -> tuple[np.ndarray, np.ndarray]:
    """The velocity and acceleration limits a plan at ``speed`` (a fraction of the arm's) uses."""
    f = max(1e-3, min(1.0, float(speed))) * PLAN_MARGIN
    return VELOCITY_LIMIT * f, ACCELERATION_LIMIT * f


@dataclass
class Segment:
    """A straight joint move q0 -> q1 on a trapezoidal profile."""
    q0: np.ndarray
    q1: np.ndarray
    vs: float         # peak path speed (fraction of the segment per second)
    acc: float        # path acceleration (fraction per second^2)
    duration: float

    @classmethod
    def between(cls, q0, q1, velocity, acceleration) -> "Segment":
        q0, q1 = np.asarray(q0, np.float64), np.asarray(q1, np.float64)
        d = np.abs(q1 - q0)
        if d.max() < 1e-12:
            return cls(q0, q1, 1.0, 1.0, 0.0)
        vs = float(np.min(velocity / np.maximum(d, 1e-12)))
        acc = float(np.min(acceleration / np.maximum(d, 1e-12)))
        if vs * vs / acc >= 1.0:          # never reaches full speed: a triangle
            vs = math.sqrt(acc)
            duration = 2.0 / vs
        else:
            duration = 1.0 / vs + vs / acc
        return cls(q0, q1, vs, acc, duration)

    def fraction(self, t) -> np.ndarray:
        """Path position in [0, 1] at times ``t`` (s from the segment's start)."""
        t = np.clip(np.asarray(t, np.float64), 0.0, self.duration)
        if self.duration == 0.0:
            return np.ones_like(t)
        ta = self.vs / self.acc
        up = 0.5 * self.acc * t ** 2
        cruise = 0.5 * self.acc * ta ** 2 + self.vs * (t - ta)
        td = self.duration - t
        down = 1.0 - 0.5 * self.acc * td ** 2
        return np.where(t < ta, up, np.where(td < ta, down, cruise))

    def joints(self, t) -> np.ndarray:
        s = self.fraction(t)[..., None]
        return self.q0 + s * (self.q1 - self.q0)


@dataclass
class Move:
    segments: list[Segment]

    @property
    def duration(self) -> float:
        return sum(s.duration for s in self.segments)

    @property
    def waypoints(self) -> int:
        return len(self.segments) + 1

    @property
    def end(self) -> np.ndarray:
        return self.segments[-1].q1

    def joints(self, t) -> np.ndarray:
        """Joints at times ``t`` (s from the move's start), (..., 6)."""
        t = np.asarray(t, np.float64)
        out = np.empty(t.shape + (6,))
        start = 0.0
        for k, seg in enumerate(self.segments):
            last = k == len(self.segments) - 1
            sel = (t >= start) & ((t < start + seg.duration) | last)
            if k == 0:
                sel |= t < start
            out[sel] = seg.joints(t[sel] - start)
            start += seg.duration
        return out


def segment_free(q0, q1, obstacles: Obstacles, mount: CameraMount) -> bool:
    q0, q1 = np.asarray(q0, np.float64), np.asarray(q1, np.float64)
    n = int(math.ceil(np.abs(q1 - q0).max() / CHECK_STEP)) + 1
    s = np.linspace(0.0, 1.0, max(2, n))[:, None]
    return bool(obstacles.free(q0 + s * (q1 - q0), mount).all())


def segments_free(Q0, Q1, obstacles: Obstacles, mount: CameraMount, chunk: int = 20000) -> np.ndarray:
    """:func:`segment_free` of many segments at once, (M,) bool."""
    Q0, Q1 = np.asarray(Q0, np.float64).reshape(-1, 6), np.asarray(Q1, np.float64).reshape(-1, 6)
    n = np.maximum(2, np.ceil(np.abs(Q1 - Q0).max(1) / CHECK_STEP).astype(int) + 1)
    seg = np.repeat(np.arange(len(Q0)), n)
    t = np.concatenate([np.linspace(0.0, 1.0, k) for k in n])[:, None] if len(n) else np.zeros((0, 1))
    q = Q0[seg] + t * (Q1[seg] - Q0[seg])
    ok = np.concatenate([obstacles.free(q[i:i + chunk], mount) for i in range(0, len(q), chunk)] or [np.zeros(0, bool)])
    bad = np.zeros(len(Q0), bool)
    np.logical_or.at(bad, seg, ~ok)
    return ~bad


class Planner:
    """Plans moves for one workspace; ``speed`` is the fraction of the arm's limits to use."""

    def __init__(self, obstacles: Obstacles, mount: CameraMount = CameraMount(), speed: float = 0.5,
                 roll_limit_deg: float = 180.0, nodes=None):
        self.obstacles, self.mount, self.roll_limit_deg = obstacles, mount, roll_limit_deg
        self.velocity, self.acceleration = limits(speed)
        self.center = 0.5 * (np.asarray(obstacles.box_min) + np.asarray(obstacles.box_max))
        self.nodes = np.zeros((0, 6)) if nodes is None else np.asarray(nodes, np.float64).reshape(-1, 6)
        self._cache: dict = {}
        self._edges: dict = {}
        if len(self.nodes) > 1:   # every straight move between two nodes, checked at once
            i, j = np.triu_indices(len(self.nodes), 1)
            free = segments_free(self.nodes[i], self.nodes[j], obstacles, self.mount)
            for a, b, f in zip(i.tolist(), j.tolist(), free):
                self._edges[(a, b)] = self.straight_time(self.nodes[a], self.nodes[b]) if f else math.inf

    def straight(self, q0, q1) -> Move:
        return Move([Segment.between(q0, q1, self.velocity, self.acceleration)])

    def straight_time(self, q0, q1) -> float:
        return self.straight(q0, q1).duration

    def plan(self, q0, q1) -> Move:
        """A collision-free move from q0 to q1; :class:`PlanningError` if none is found."""
        key = (np.asarray(q0, np.float64).round(9).tobytes(), np.asarray(q1, np.float64).round(9).tobytes())
        if key in self._cache:
            return self._cache[key]
        move = self._plan(np.asarray(q0, np.float64), np.asarray(q1, np.float64))
        self._cache[key] = move
        return move

    def move_time(self, q0, q1) -> float:
        """Seconds of the planned move (inf when none is found)."""
        try:
            return self.plan(q0, q1).duration
        except PlanningError:
            return math.inf

    def _plan(self, q0, q1) -> Move:
        free = self.obstacles.free(np.stack([q0, q1]), self.mount)
        if not free.all():
            which = "start" if not free[0] else "goal"
            raise PlanningError(f"the move's {which} pose touches the object or the table")
        if segment_free(q0, q1, self.obstacles, self.mount):
            return self.straight(q0, q1)
        path = self.roadmap_path(q0, q1)
        if path is not None:
            return self._chain(path)
        for path in self._detours(q0, q1):
            if all(segment_free(a, b, self.obstacles, self.mount) for a, b in zip(path[:-1], path[1:])):
                return self._chain(path)
        raise PlanningError("no collision-free move between the two poses (straight, around the object "
                            "or over it)")

    def _chain(self, path) -> Move:
        return Move([Segment.between(a, b, self.velocity, self.acceleration) for a, b in zip(path[:-1], path[1:])])

    def _edge(self, a: int, b: int, pts) -> float:
        """Seconds of the straight move between roadmap points a and b (inf: it collides)."""
        key = (min(a, b), max(a, b))
        if key not in self._edges:
            free = segment_free(pts[a], pts[b], self.obstacles, self.mount)
            self._edges[key] = self.straight_time(pts[a], pts[b]) if free else math.inf
        return self._edges[key]

    def roadmap_path(self, q0, q1):
        """The quickest chain of collision-free straight moves q0 -> nodes ... -> q1 (Dijkstra), or None."""
        import heapq
        if not len(self.nodes):
            return None
        pts = np.concatenate([self.nodes, np.stack([q0, q1])])
        n = len(pts)
        start, goal = n - 2, n - 1
        saved = {k: v for k, v in self._edges.items() if max(k) < len(self.nodes)}
        best, prev, heap = {start: 0.0}, {}, [(0.0, start)]
        while heap:
            d, u = heapq.heappop(heap)
            if u == goal:
                break
            if d > best.get(u, math.inf):
                continue
            for v in range(n):
                if v == u or v == start:
                    continue
                nd = d + self._edge(u, v, pts)
                if nd < best.get(v, math.inf):
                    best[v], prev[v] = nd, u
                    heapq.heappush(heap, (nd, v))
        self._edges = saved       # edges to q0 / q1 are this query's only
        if goal not in prev:
            return None
        path, u = [], goal
        while u != start:
            path.append(pts[u])
            u = prev[u]
        return [pts[start]] + path[::-1]

    def connected(self, q) -> np.ndarray:
        """Which roadmap nodes a chain of collision-free straight moves joins to ``q``."""
        pts = np.concatenate([self.nodes, np.asarray(q, np.float64)[None]])
        seen, todo = {len(pts) - 1}, [len(pts) - 1]
        while todo:
            u = todo.pop()
            for v in range(len(pts)):
                if v not in seen and math.isfinite(self._edge(u, v, pts)):
                    seen.add(v)
                    todo.append(v)
        self._edges = {k: v for k, v in self._edges.items() if max(k) < len(self.nodes)}
        return np.array([i in seen for i in range(len(self.nodes))])

    def _detours(self, q0, q1):
        """Joint waypoint paths q0 .. q1 through camera poses on arcs around the object."""
        c0, c1 = camera_pose(q0, self.mount), camera_pose(q1, self.mount)
        u0, u1 = c0[:3, 3] - self.center, c1[:3, 3] - self.center
        r = max(np.linalg.norm(u0), np.linalg.norm(u1))
        up = np.array([0.0, 0.0, 1.0])
        for lift, via in ((1.0, None), (1.15, None), (1.15, up)):
            dirs = _arc(u0, u1, via, n=6)
            path, q = [q0], q0
            try:
                for d in dirs[1:-1]:
                    pos = self.center + lift * r * d
                    q = solve_ik(pos, self.center - pos, q, self.mount, self.roll_limit_deg,
                                 accept=lambda Q: self.obstacles.free(Q, self.mount))
                    path.append(q)
            except IKError:
                continue
            yield path + [q1]


def _slerp(a, b, t):
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    om = math.acos(float(np.clip(a @ b, -1.0, 1.0)))
    if om < 1e-6:
        return a
    if abs(om - math.pi) < 1e-6:   # opposite: go round through any perpendicular
        perp = np.cross(a, [0.0, 0.0, 1.0])
        perp = perp if np.linalg.norm(perp) > 1e-6 else np.cross(a, [0.0, 1.0, 0.0])
        perp /= np.linalg.norm(perp)
        return math.cos(math.pi * t) * a + math.sin(math.pi * t) * perp
    return (math.sin((1 - t) * om) * a + math.sin(t * om) * b) / math.sin(om)


def _arc(u0, u1, via, n: int) -> list[np.ndarray]:
    """Unit directions from u0 to u1 (n+1 of them), optionally through ``via``."""
    if via is None:
        return [_slerp(u0, u1, t) for t in np.linspace(0, 1, n + 1)]
    half = n // 2
    return ([_slerp(u0, via, t) for t in np.linspace(0, 1, half + 1)] +
            [_slerp(via, u1, t) for t in np.linspace(0, 1, n - half + 1)][1:])


class TrajectoryBuilder:
    """Strings moves and capture dwells together on the sample grid (each move starts on a
    sample, so every capture lands on one)."""

    def __init__(self, q_start, mount: CameraMount, base_world=None, dt: float = 1.0 / SAMPLE_RATE,
                 dwell: float = DWELL):
        self.dt, self.dwell, self.mount = dt, dwell, mount
        self.base_world = np.eye(4) if base_world is None else np.asarray(base_world, np.float64)
        self.samples: list[np.ndarray] = [np.asarray(q_start, np.float64)[None]]
        self.captures: list[RobotCapture] = []
        self.moves: list[RobotMove] = []

    @property
    def q(self) -> np.ndarray:
        return self.samples[-1][-1]

    @property
    def time(self) -> float:
        return (sum(len(s) for s in self.samples) - 1) * self.dt

    def hold(self, seconds: float) -> None:
        n = int(math.ceil(seconds / self.dt - 1e-9))
        if n > 0:
            self.samples.append(np.repeat(self.q[None], n, 0))

    def add_move(self, move: Move, to_view: str) -> None:
        start = self.time
        n = int(math.ceil(move.duration / self.dt - 1e-9))
        if n > 0:
            self.samples.append(move.joints(np.arange(1, n + 1) * self.dt))
        self.moves.append(RobotMove(start, move.duration, to_view, move.waypoints))

    def capture(self, name: str, sample_offset: int = 0) -> RobotCapture:
        """Record a capture at the current sample (or ``sample_offset`` samples before it)."""
        flat = np.concatenate(self.samples)
        i = len(flat) - 1 - sample_offset
        q = flat[i]
        cap = RobotCapture(i * self.dt, name, q.copy(), camera_pose(q, self.mount))
        self.captures.append(cap)
        return cap

    def capture_here(self, name: str) -> RobotCapture:
        """A capture at rest: hold for the dwell, the capture at its middle."""
        half = int(math.ceil(0.5 * self.dwell / self.dt))
        self.hold(2 * half * self.dt)
        return self.capture(name, half)

    def build(self) -> Trajectory:
        self.samples = [np.concatenate(self.samples)]
        return Trajectory(self.dt, self.samples[0].copy(), list(self.captures), list(self.moves), self.mount,
                          self.base_world.copy())
