"""Inverse kinematics of the Piper for a camera pose (no bpy): a position and a viewing
direction, the roll about the optical axis free within a range or fixed.

Damped least squares on the analytic Jacobian, batched over targets and seeds (the current
joints, fixed spread poses and random ones); joints are clamped to their limits at every step.
Of the solutions that converge, the one nearest the reference joints in move time is kept.
"""
from __future__ import annotations

import math

import numpy as np

from .piper import JOINT_MAX, JOINT_MIN, VELOCITY_LIMIT, CameraMount, link_frames

POSITION_TOL = 2e-4      # m: a converged solution is within 0.2 mm ...
DIRECTION_TOL = 1e-3     # ... and 0.06 deg of the target
ITERATIONS = 80
# spread starting poses (rad): reaching forward, up, to each side, folded
SEEDS = np.array([[0.0, 1.2, -1.0, 0.0, 0.6, 0.0], [0.0, 0.6, -1.6, 0.0, 0.9, 0.0],
                  [0.0, 1.8, -0.6, 0.0, -0.6, 0.0], [0.8, 1.2, -1.2, 0.0, 0.5, 0.0],
                  [-0.8, 1.2, -1.2, 0.0, 0.5, 0.0], [0.0, 1.0, -2.0, 1.2, 1.0, 0.0],
                  [0.0, 1.0, -2.0, -1.2, -1.0, 0.0], [0.0, 2.4, -1.8, 0.0, 0.6, 0.0]])


class IKError(ValueError):
    """The camera pose is out of the arm's reach (or outside its joint limits)."""


def upright_axes(direction) -> tuple[np.ndarray, np.ndarray]:
    """The camera x (right) and y (down) axes of an upright camera looking along ``direction``
    (as :func:`core.cameras.look_at`), (..., 3) each."""
    d = np.asarray(direction, np.float64)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    right = np.cross(d, [0.0, 0.0, 1.0])
    n = np.linalg.norm(right, axis=-1, keepdims=True)
    alt = np.cross(d, [0.0, 1.0, 0.0])
    right = np.where(n > 1e-6, right, alt)
    right /= np.linalg.norm(right, axis=-1, keepdims=True)
    return right, np.cross(d, right)


def camera_roll(c2w) -> np.ndarray:
    """The camera's roll about its optical axis relative to upright (rad), (...,)."""
    c2w = np.asarray(c2w, np.float64)
    right, down = upright_axes(c2w[..., :3, 2])
    x = c2w[..., :3, 0]
    return np.arctan2((x * down).sum(-1), (x * right).sum(-1))


def _solve_spd(A, b):
    """Batched A x = b for small symmetric positive-definite A (B,m,m), b (B,m): Gaussian
    elimination without pivoting, vectorised over the batch (numpy's batched LAPACK call costs
    more per tiny matrix)."""
    M = np.concatenate([A, b[..., None]], -1).copy()
    m = A.shape[-1]
    for k in range(m):
        M[:, k] /= M[:, k, k:k + 1]
        if k + 1 < m:
            M[:, k + 1:] -= M[:, k + 1:, k:k + 1] * M[:, k:k + 1]
    x = np.empty_like(b)
    for k in range(m - 1, -1, -1):
        x[:, k] = M[:, k, m] - (M[:, k, k + 1:m] * x[:, k + 1:]).sum(-1)
    return x


def _solve(q, pos, dirn, xaxis, mount_T, iters: int):
    """Batched DLS; q (B,6), targets (B,3); xaxis (B,3) or None (roll free). Returns q, errors."""
    lam = 0.02
    for _ in range(iters):
        F = link_frames(q)
        cam = F[:, 6] @ mount_T
        p, z, x = cam[:, :3, 3], cam[:, :3, 2], cam[:, :3, 0]
        axes, origins = F[:, 1:, :3, 2], F[:, 1:, :3, 3]          # joint i's axis and origin
        Jp = np.cross(axes, p[:, None, :] - origins)              # (B,6,3)
        Jz = np.cross(axes, z[:, None, :])
        rows, res = [Jp, Jz], [pos - p, dirn - z]
        if xaxis is not None:
            rows.append(np.cross(axes, x[:, None, :]))
            res.append(xaxis - x)
        J = np.concatenate(rows, -1).transpose(0, 2, 1)           # (B,m,6)
        r = np.concatenate(res, -1)                               # (B,m)
        JJt = J @ J.transpose(0, 2, 1) + lam ** 2 * np.eye(J.shape[1])
        dq = (J.transpose(0, 2, 1) @ _solve_spd(JJt, r)[..., None])[..., 0]
        step = np.abs(dq).max(-1, keepdims=True)
        dq *= np.minimum(1.0, 0.5 / np.maximum(step, 1e-12))      # at most 0.5 rad a step
        q = np.clip(q + dq, JOINT_MIN, JOINT_MAX)
    cam = link_frames(q)[:, 6] @ mount_T
    pe = np.linalg.norm(cam[:, :3, 3] - pos, axis=-1)
    de = np.linalg.norm(cam[:, :3, 2] - dirn, axis=-1)
    if xaxis is not None:
        de = np.maximum(de, np.linalg.norm(cam[:, :3, 0] - xaxis, axis=-1))
    return q, pe, de


def ik_solutions(positions, directions, mount: CameraMount = CameraMount(), q_ref=None,
                 roll_limit_deg: float = 180.0, random_seeds: int = 4, seed: int = 0,
                 iterations: int = ITERATIONS, retries: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Every seed's solution for camera targets (N,3) looking along (N,3) (base frame, m).

    ``roll_limit_deg``: the camera's roll about its optical axis stays within +- this of
    upright (180: free; 0: upright). Targets no seed reaches are tried ``retries`` more times
    from fresh random seeds. Returns joints (N,S,6) and a mask (N,S) of the solutions
    that reach the pose within the tolerances, the joint limits and the roll range."""
    pos = np.atleast_2d(np.asarray(positions, np.float64))
    dirn = np.atleast_2d(np.asarray(directions, np.float64))
    dirn = dirn / np.linalg.norm(dirn, axis=-1, keepdims=True)
    n = len(pos)
    rng = np.random.default_rng(seed)
    seeds = [SEEDS] + ([np.asarray(q_ref, np.float64)[None]] if q_ref is not None else [])
    seeds.append(rng.uniform(JOINT_MIN, JOINT_MAX, (random_seeds, 6)))
    seeds = np.clip(np.concatenate(seeds), JOINT_MIN, JOINT_MAX)
    s = len(seeds)
    q0 = np.broadcast_to(seeds, (n, s, 6)).reshape(-1, 6).copy()
    P, D = np.repeat(pos, s, 0), np.repeat(dirn, s, 0)
    T = mount.matrix
    q, pe, de = _solve(q0, P, D, None, T, iterations)
    for _ in range(retries):   # targets no seed reached: fresh random seeds
        miss = ~((pe <= POSITION_TOL) & (de <= DIRECTION_TOL)).reshape(n, s).any(1)
        if not miss.any():
            break
        rows = np.repeat(miss, s)
        q[rows], pe[rows], de[rows] = _solve(rng.uniform(JOINT_MIN, JOINT_MAX, (int(rows.sum()), 6)),
                                             P[rows], D[rows], None, T, iterations)
    limit = math.radians(min(180.0, max(0.0, roll_limit_deg)))
    if limit < math.pi:
        roll = camera_roll(link_frames(q)[:, 6] @ T)
        out = np.abs(roll) > limit + 1e-6
        if out.any():   # solve again with the roll held at the nearest end of the range
            target = np.clip(roll[out], -limit, limit)
            right, down = upright_axes(D[out])
            xaxis = np.cos(target)[:, None] * right + np.sin(target)[:, None] * down
            q[out], pe[out], de[out] = _solve(q[out], P[out], D[out], xaxis, T, iterations)
    ok = (pe <= POSITION_TOL) & (de <= DIRECTION_TOL)
    return q.reshape(n, s, 6), ok.reshape(n, s)


def nearest(solutions: np.ndarray, ok: np.ndarray, q_ref) -> tuple[np.ndarray, np.ndarray]:
    """Per target, the valid solution nearest ``q_ref`` in move time (then in joint distance):
    (joints (N,6), found (N,))."""
    dq = np.abs(solutions - np.asarray(q_ref, np.float64))
    cost = (dq / VELOCITY_LIMIT).max(-1) + 1e-3 * np.linalg.norm(dq, axis=-1)
    cost = np.where(ok, cost, np.inf)
    best = cost.argmin(-1)
    idx = np.arange(len(solutions))
    return solutions[idx, best], np.isfinite(cost[idx, best])


def solve_ik(position, direction, q_current=None, mount: CameraMount = CameraMount(),
             roll_limit_deg: float = 180.0, accept=None) -> np.ndarray:
    """The joints (6,) that put the camera at ``position`` looking along ``direction`` (base
    frame, m), nearest ``q_current``; ``accept(Q) -> mask`` filters solutions (collisions).
    :class:`IKError` when no solution reaches the pose."""
    q_ref = np.zeros(6) if q_current is None else np.asarray(q_current, np.float64)
    Q, ok = ik_solutions(position, direction, mount, q_ref, roll_limit_deg)
    if accept is not None:
        ok = ok & np.asarray(accept(Q.reshape(-1, 6))).reshape(ok.shape)
    q, found = nearest(Q, ok, q_ref)
    if not found[0]:
        p = np.asarray(position, np.float64).reshape(3)
        raise IKError(f"the camera pose at ({', '.join(f'{v * 1e3:.0f}' for v in p)}) mm from the robot base "
                      f"is out of the arm's reach ({np.linalg.norm(p - [0, 0, 0.123]) * 1e3:.0f} mm from its "
                      f"shoulder; the Piper reaches about 630 mm) or outside its joint limits")
    return q[0]
