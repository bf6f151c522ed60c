"""Similarity transforms of Gaussian assets (no bpy): an object's placement baked into its splats,
and the axis conventions of the formats, exactly: positions, scales, rotations and every SH band.

A transform ``x -> s R x + t`` (``R`` a rotation, ``s`` > 0) moves each Gaussian's mean, adds
``log s`` to its log scales, turns its rotation by ``R`` and rotates its view-dependent colour:
the colour it shows towards ``d`` afterwards is the one it showed towards ``R^T d``. For real
spherical harmonics that is a block-diagonal linear map per band (:func:`sh_rotation`), found
here exactly by least squares on the renderer's own basis (core.render.eval_sh), so no sign or
ordering convention is written twice. Non-uniform scale, shear and mirroring have no exact
Gaussian-splat equivalent with SH and are refused (:class:`TransformError`).
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from .asset import SH_REST_COUNT, GaussianAsset

# File axes from Blender's (x right, y forward, z up), as Niantic's SPZ library names them: the 3DGS
# convention RDF (x right, y down, z forward: file = (x, -z, y); the INRIA training code's camera
# frame, which PLY files use and splat-transform converts SPZ to), and SPZ's RUB (x right, y up, z
# back: file = (x, z, -y), as Blender 5.3's SPZ importer reads it). RDF and RUB differ by a half
# turn about x, so an .spz and a .ply of the same asset agree in every reader that follows SPZ's
# spec. (PlayCanvas's Blender extension writes (-x, -z, -y) instead: RDF turned half a turn about
# the vertical, so SuperSplat opens it facing its camera; upright either way.)
AXES = {
    "blender": np.eye(3),
    "3dgs": np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]),
    "rub": np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]]),
}


class TransformError(ValueError):
    """The transform cannot be baked into Gaussians exactly; the message says what to do."""


def _directions(n: int = 64) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    r = np.sqrt(1 - z * z)
    phi = np.pi * (3 - np.sqrt(5)) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)


def sh_basis(dirs: np.ndarray, degree: int) -> np.ndarray:
    """(N, K) values of the K non-DC SH basis functions of ``degree`` at unit ``dirs``, exactly as
    the renderer evaluates them (core.render.eval_sh)."""
    import torch
    from ..render import eval_sh
    k = SH_REST_COUNT[degree]
    n = len(dirs)
    sh = torch.zeros(n * k, k + 1, 3, dtype=torch.float64)
    sh[torch.arange(n * k), 1 + torch.arange(n * k) % k, 0] = 1.0
    d = torch.as_tensor(np.repeat(np.asarray(dirs, np.float64), k, 0))
    return eval_sh(sh, d, degree)[:, 0].reshape(n, k).numpy()


@lru_cache(maxsize=64)
def _sh_rotation(key: bytes, degree: int) -> np.ndarray:
    R = np.frombuffer(key, np.float64).reshape(3, 3)
    D = _directions()
    M, *_ = np.linalg.lstsq(sh_basis(D, degree), sh_basis(D @ R, degree), rcond=None)
    return M


def sh_rotation(R, degree: int) -> np.ndarray:
    """(K, K) matrix ``M`` with ``rest' = M @ rest`` (per colour channel) for Gaussians turned by
    rotation ``R``: colour'(d) = colour(R^T d)."""
    if degree == 0:
        return np.zeros((0, 0))
    return _sh_rotation(np.ascontiguousarray(R, np.float64).tobytes(), int(degree))


def quat_of(R: np.ndarray) -> np.ndarray:
    """The unit quaternion (w, x, y, z) of rotation ``R`` (Shepperd's method: exact for
    half-turns too, where w = 0)."""
    m = np.asarray(R, np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    i = int(np.argmax([tr, m[0, 0], m[1, 1], m[2, 2]]))
    if i == 0:
        r = np.sqrt(1 + tr)
        q = [r / 2, (m[2, 1] - m[1, 2]) / (2 * r), (m[0, 2] - m[2, 0]) / (2 * r), (m[1, 0] - m[0, 1]) / (2 * r)]
    else:
        a = i - 1
        b, c = (a + 1) % 3, (a + 2) % 3
        r = np.sqrt(1 + m[a, a] - m[b, b] - m[c, c])
        q = [0.0] * 4
        q[0] = (m[c, b] - m[b, c]) / (2 * r)
        q[1 + a] = r / 2
        q[1 + b] = (m[a, b] + m[b, a]) / (2 * r)
        q[1 + c] = (m[a, c] + m[c, a]) / (2 * r)
    q = np.array(q)
    return q if q[0] >= 0 else -q


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products a * b of (w, x, y, z) quaternions (broadcast over rows)."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, np.float64), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, np.float64), -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def similarity(matrix) -> tuple[float, np.ndarray, np.ndarray]:
    """(s, R, t) of a 4x4 (or 3x4) matrix ``s R x + t``; TransformError for anything else."""
    m = np.asarray(matrix, np.float64)
    if m.shape not in ((4, 4), (3, 4)) or not np.all(np.isfinite(m)):
        raise TransformError(f"expected a finite 4x4 transform, got shape {m.shape}")
    if m.shape == (4, 4) and not np.allclose(m[3], [0, 0, 0, 1], atol=1e-9):
        raise TransformError("the transform has a projective part; apply it to the mesh first")
    a, t = m[:3, :3], m[:3, 3].copy()
    sv = np.linalg.svd(a, compute_uv=False)
    if sv.min() <= 1e-12 * max(sv.max(), 1e-300):
        raise TransformError("the object's scale is zero along an axis; give it a non-zero scale")
    if sv.max() - sv.min() > 1e-5 * sv.max():
        raise TransformError(f"the object's scale is not uniform (or it is sheared: {', '.join(f'{v:.4g}' for v in sv)}); "
                             f"Gaussians with view-dependent colour cannot be stretched exactly: apply the scale "
                             f"(Ctrl+A) to a uniform one or reset it")
    if np.linalg.det(a) < 0:
        raise TransformError("the object is mirrored (a negative scale); splats cannot be mirrored exactly: "
                             "make its scale positive")
    s = float(sv.mean())
    u, _, vt = np.linalg.svd(a / s)
    return s, u @ vt, t


def _moved(asset: GaussianAsset, s: float, R: np.ndarray, t) -> GaussianAsset:
    q = quat_mul(quat_of(R)[None], asset.quats.astype(np.float64))
    rest = asset.sh_rest
    if rest.shape[1]:
        degree = {v: k for k, v in SH_REST_COUNT.items()}[rest.shape[1]]
        rest = np.einsum("jk,nkc->njc", sh_rotation(R, degree), rest.astype(np.float64))
    scales = asset.scales_log if s == 1.0 else asset.scales_log + np.float32(np.log(s))
    return GaussianAsset(means=asset.means.astype(np.float64) @ (s * R).T + t, scales_log=scales, quats=q,
                         opacity_logit=asset.opacity_logit, sh_dc=asset.sh_dc, sh_rest=rest)


def transform_asset(asset: GaussianAsset, matrix) -> GaussianAsset:
    """``asset`` moved by the similarity ``matrix`` (4x4): means, scales, rotations and SH."""
    return _moved(asset, *similarity(matrix))


def check_axes(axes: str) -> str:
    if axes not in AXES:
        raise ValueError(f"unknown axes {axes!r}; expected one of {', '.join(AXES)}")
    return axes


def to_axes(asset: GaussianAsset, axes: str) -> GaussianAsset:
    """``asset`` (Blender's axes) in a file convention of :data:`AXES` (exact: a signed permutation)."""
    if check_axes(axes) == "blender":
        return asset
    return _moved(asset, 1.0, AXES[axes], 0.0)


def from_axes(asset: GaussianAsset, axes: str) -> GaussianAsset:
    """``asset`` read in the file convention ``axes``, back in Blender's axes."""
    if check_axes(axes) == "blender":
        return asset
    return _moved(asset, 1.0, AXES[axes].T, 0.0)


# A PLY says which axes it was written in with this header comment (other writers do not; their
# files are taken to be in the 3DGS convention, the one nearly every Gaussian PLY uses).
PLY_AXES_COMMENT = "comment axes={} (Auto3R; blender: x right, y forward, z up; 3dgs: file = (x, -z, y) of that)"


def ply_header_axes(header: str) -> str | None:
    """The axes a PLY header's :data:`PLY_AXES_COMMENT` names, or None."""
    for line in header.splitlines():
        words = line.split()
        if len(words) >= 2 and words[0] == "comment" and words[1].startswith("axes="):
            return check_axes(words[1][5:])
    return None
