"""The arm's part of a robot-layout scan (no bpy): every captured view is reached by a planned
move, the moves add up to the scan's :class:`~..robot.trajectory.Trajectory`, and selection
can weigh a view's score against the robot seconds it costs.

Travel-aware selection (``travel`` = tau seconds, any policy): the policy's scores of the
available candidates, min-max normalised to [0, 1], are divided by 1 + t / tau with t the
planned move time from the arm's current pose, so a view tau seconds away counts half. A
robot-seconds budget drops every candidate whose move and capture would end past it. A
candidate no collision-free move reaches from here is never chosen.

Path mode (``path_frames`` = N): the paper's Auto3R-extension. From the current pose, the moves
to every reachable candidate (or the ``path_candidates`` nearest in move time; the benchmark
found the nearest 6 clustering the views, 0.7 dB worse) are each sampled at N frames
along the planned joint path (the last at the candidate), the frames are rendered from the
current Gaussians and scored by the policy, a path scores the mean of its frames, and the arm
takes the best path capturing its N frames as it moves.
"""
from __future__ import annotations

import math

import numpy as np

from ..cameras import Camera
from ..robot.planning import Planner, PlanningError, TrajectoryBuilder
from ..robot.piper import camera_pose


class RobotScan:
    def __init__(self, config, setup):
        r = setup.robot
        self.setup, self.robot = setup, r
        self.planner = Planner(r.obstacles, r.mount, config.robot_speed, config.robot_roll,
                               nodes=np.concatenate([r.home[None], r.joints]))
        self.builder = TrajectoryBuilder(r.home, r.mount, r.base_world)
        self.travel, self.budget = float(config.travel), float(config.robot_budget)
        self.path_frames, self.path_candidates = int(config.path_frames), int(config.path_candidates)

    # --- moves ---------------------------------------------------------------------------------
    @property
    def seconds(self) -> float:
        return self.builder.time

    def move_times(self, available) -> np.ndarray:
        q = self.builder.q
        return np.array([self.planner.move_time(q, self.robot.joints[i]) for i in available])

    def go(self, idx: int, name: str) -> None:
        """Move to candidate ``idx`` and hold there for its capture."""
        move = self.planner.plan(self.builder.q, self.robot.joints[idx])
        self.builder.add_move(move, name)
        self.builder.capture_here(name)

    def tour(self, indices) -> list[int]:
        """``indices`` in the order the arm visits them fastest from home (a planned tour, the
        fixed-mode baseline of the robot layout): nearest neighbour by planned move time, then
        2-opt until no reversal shortens it. Unreachable views go last, in their order."""
        idx = [int(i) for i in indices]
        q = np.concatenate([self.robot.home[None], self.robot.joints[idx]])
        n = len(idx) + 1
        t = np.array([[0.0 if a == b else self.planner.move_time(q[a], q[b]) for b in range(n)] for a in range(n)])
        order, left = [0], set(range(1, n))
        while left:
            nxt = min(left, key=lambda b: (t[order[-1], b], b))
            if not math.isfinite(t[order[-1], nxt]):
                break
            order.append(nxt)
            left.discard(nxt)
        def cost(o):
            return sum(t[a, b] for a, b in zip(o[:-1], o[1:]))
        best, improved = cost(order), True
        while improved:                                 # 2-opt on the open path from home
            improved = False
            for i in range(1, len(order) - 1):
                for j in range(i + 1, len(order)):
                    trial = order[:i] + order[i:j + 1][::-1] + order[j + 1:]
                    c = cost(trial)
                    if c < best - 1e-9:                 # strictly shorter: it ends
                        order, best, improved = trial, c, True
        return [idx[k - 1] for k in order[1:]] + [idx[k - 1] for k in sorted(left)]

    # --- selection ------------------------------------------------------------------------------
    def adjust(self, available, scores, rec: dict) -> np.ndarray:
        """The scores selection takes the argmax of (see the module's docstring); ``rec`` gets
        each candidate's move time."""
        t = self.move_times(available)
        rec["move_seconds"] = {int(i): float(v) for i, v in zip(available, t)}
        s = np.where(np.isfinite(scores), np.asarray(scores, np.float64), -np.inf)
        if self.travel > 0:
            fin = np.isfinite(s)
            lo, hi = (s[fin].min(), s[fin].max()) if fin.any() else (0.0, 1.0)
            s = np.where(fin, (s - lo) / max(hi - lo, 1e-12) + 1e-6, -np.inf) / (1.0 + t / self.travel)
        s = np.where(np.isfinite(t) & self.within_budget(t), s, -np.inf)
        return s

    def within_budget(self, move_seconds) -> np.ndarray:
        t = np.asarray(move_seconds, np.float64)
        if self.budget <= 0:
            return np.ones(t.shape, bool)
        return self.seconds + t + self.builder.dwell <= self.budget + 1e-9

    # --- path mode ------------------------------------------------------------------------------
    def path_options(self, available, like: Camera, frame) -> list[dict]:
        """The candidate paths: for each of the nearest candidates, its move and its frames'
        cameras (scan frame, the intrinsics of ``like``)."""
        t = self.move_times(available)
        ok = np.isfinite(t) & self.within_budget(t)
        order = [int(available[k]) for k in np.argsort(t) if ok[k]][:self.path_candidates or None]
        out = []
        for idx in order:
            move = self.planner.plan(self.builder.q, self.robot.joints[idx])
            n = max(1, int(math.ceil(move.duration / self.builder.dt - 1e-9)))
            # frame k at sample round(k n / N): the last is the move's end (the candidate itself)
            offsets = [n - int(round(k * n / self.path_frames)) for k in range(1, self.path_frames + 1)]
            times = [(n - o) * self.builder.dt for o in offsets]
            q = move.joints(np.minimum(np.array(times), move.duration))
            cams = []
            for T in camera_pose(q, self.robot.mount):   # the frames' cameras, in the scan frame
                c2w = frame.camera_to_local(Camera(like.width, like.height, like.fx, like.fy, like.cx, like.cy,
                                                   self.robot.base_world @ T)).c2w
                cams.append(Camera(like.width, like.height, like.fx, like.fy, like.cx, like.cy, c2w,
                                   like.near, like.far))
            out.append({"index": idx, "move": move, "offsets": offsets, "cameras": cams, "joints": q,
                        "times": times, "seconds": move.duration})
        return out

    def take_path(self, option: dict, names: list[str]) -> None:
        """Move along ``option``'s path, capturing its frames as the arm passes them."""
        self.builder.add_move(option["move"], names[-1])
        for off, name in zip(option["offsets"], names):
            self.builder.capture(name, off)

    # --- results --------------------------------------------------------------------------------
    def trajectory(self):
        return self.builder.build()

    def metrics(self) -> dict:
        b = self.builder
        return {"robot_seconds": b.time, "moves": len(b.moves),
                "move_seconds": [m.duration for m in b.moves],
                "reachable": self.robot.reachable, "lattice": self.robot.lattice}


__all__ = ["RobotScan", "PlanningError"]
