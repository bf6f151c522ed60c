"""The single rendering entry point for 3D Gaussians: :func:`render`.

Stages: spherical harmonics -> colour, EWA projection to 2D Gaussians (the 2D filter is
Mip-Splatting's mip filter with opacity compensation, or INRIA's fixed dilation with
``antialias=False``), 2D rasterization, compositing over the background. On the CPU one
``torch.autograd.Function`` runs them all as numba kernels with hand-written backwards (the
per-Gaussian stages fused into one pass each way); elsewhere (CUDA) plain torch: ``eval_sh`` and
``project_torch``, then the tiled rasterizer (``rasterize_tiled``: work and memory follow the
pixel-Gaussian pairs of each tile). The dense ``rasterize_torch`` is the reference the tests
differentiate with autograd.
"""
from __future__ import annotations

from dataclasses import dataclass
import enum
import weakref

import numpy as np
import torch

from ..cameras import Camera
from . import kernel_cache
kernel_cache.install()   # before the kernel modules: one compiled copy per user
from . import project_cpu  # noqa: E402
from .project_cpu import COV2D_BLUR, MIP_FILTER_2D, MIP_RATIO_MIN, SH_C0, SH_C1, SH_C2, SH_C3
from .raster_cpu import ALPHA_MIN, CpuRasterizer
from .raster_tiled import rasterize_tiled
from .raster_torch import rasterize_torch


class Backend(enum.Enum):
    AUTO = "auto"        # numba kernel for CPU tensors, the tiled torch rasterizer on CUDA
    CPU = "cpu"          # numba kernel
    TILED = "tiled"      # plain torch, tiled and checkpointed (raster_tiled.py): any device, any dtype
    TORCH = "torch"      # plain-torch dense reference (any device, any dtype): the tests' brute force


@dataclass
class RenderResult:
    color: torch.Tensor    # (H, W, 3) composited over the background
    depth: torch.Tensor    # (H, W) expected planar depth sum z_i a_i T_i (paper eq. 2)
    alpha: torch.Tensor    # (H, W) accumulated opacity
    means2d: torch.Tensor  # (N, 2) projected centres in pixels (grad retained if asked)
    radii: torch.Tensor    # (N,) int32 screen radius in px, 0 = culled
    conics: torch.Tensor   # (N, 3) inverse 2D covariance (a, b, c)

    @property
    def visible(self) -> torch.Tensor:
        return self.radii > 0


def eval_sh(sh: torch.Tensor, dirs: torch.Tensor, degree: int) -> torch.Tensor:
    """sh: (N, K, 3) with K >= (degree+1)^2, dirs: (N, 3) unit vectors -> (N, 3) colour."""
    out = SH_C0 * sh[:, 0]
    if degree < 1:
        return out
    x, y, z = dirs[:, 0:1], dirs[:, 1:2], dirs[:, 2:3]
    out = out - SH_C1 * y * sh[:, 1] + SH_C1 * z * sh[:, 2] - SH_C1 * x * sh[:, 3]
    if degree < 2:
        return out
    xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
    out = (out + SH_C2[0] * xy * sh[:, 4] + SH_C2[1] * yz * sh[:, 5]
           + SH_C2[2] * (2 * zz - xx - yy) * sh[:, 6] + SH_C2[3] * xz * sh[:, 7]
           + SH_C2[4] * (xx - yy) * sh[:, 8])
    if degree < 3:
        return out
    return (out + SH_C3[0] * y * (3 * xx - yy) * sh[:, 9] + SH_C3[1] * xy * z * sh[:, 10]
            + SH_C3[2] * y * (4 * zz - xx - yy) * sh[:, 11]
            + SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy) * sh[:, 12]
            + SH_C3[4] * x * (4 * zz - xx - yy) * sh[:, 13] + SH_C3[5] * z * (xx - yy) * sh[:, 14]
            + SH_C3[6] * x * (xx - 3 * yy) * sh[:, 15])


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """(N, 4) quaternions (w, x, y, z), any norm -> (N, 3, 3)."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1).reshape(-1, 3, 3)


def project_torch(means, quats, scales, opacities, w2c: torch.Tensor, fx, fy, cx, cy, width, height,
                  near: float = 0.01, filter2d: float = MIP_FILTER_2D, compensate: bool = True):
    """EWA projection (torch reference) of cov2d + filter2d * I. Returns means2d (N,2), conics (N,3),
    depths (N,), radii (N,) int32 (0 = culled: behind the camera, degenerate, transparent or
    off-screen) and comps (N,), the opacity factor sqrt(det(cov2d) / det(cov2d + filter2d I))
    (floored at MIP_RATIO_MIN; 1 without ``compensate``), which the extent and culling include."""
    R, t = w2c[:3, :3], w2c[:3, 3]
    pc = means @ R.T + t
    z = pc[:, 2]
    in_front = z > near
    zs = torch.where(in_front, z, torch.ones_like(z))
    limx = 1.3 * 0.5 * width / fx
    limy = 1.3 * 0.5 * height / fy
    tx = (pc[:, 0] / zs).clamp(-limx, limx) * zs
    ty = (pc[:, 1] / zs).clamp(-limy, limy) * zs
    zero = torch.zeros_like(zs)
    J = torch.stack([fx / zs, zero, -fx * tx / (zs * zs),
                     zero, fy / zs, -fy * ty / (zs * zs)], -1).reshape(-1, 2, 3)
    M = quat_to_rotmat(quats) * scales[:, None, :]
    TW = J @ R  # (N, 2, 3)
    TM = TW @ M
    cov = TM @ TM.transpose(1, 2)
    a0, b, c0 = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
    a = a0 + filter2d
    c = c0 + filter2d
    det = a * c - b * b
    det_ok = det > 1e-12
    det_s = torch.where(det_ok, det, torch.ones_like(det))
    conics = torch.stack([c / det_s, -b / det_s, a / det_s], -1)
    if compensate:
        comps = torch.where(det_ok, ((a0 * c0 - b * b) / det_s).clamp_min(MIP_RATIO_MIN).sqrt(), torch.ones_like(det))
    else:
        comps = torch.ones_like(det)
    means2d = torch.stack([fx * pc[:, 0] / zs + cx, fy * pc[:, 1] / zs + cy], -1)
    with torch.no_grad():
        mid = 0.5 * (a + c)
        lam = mid + torch.sqrt((mid * mid - det).clamp_min(0.1))
        # extent: 3 sigma, or less where low opacity makes alpha < 1/255 sooner
        op = opacities * comps
        k = torch.sqrt(2 * torch.log((op / ALPHA_MIN).clamp_min(1.0))).clamp(max=3.0)
        radii = torch.ceil(k * torch.sqrt(lam))
        m2 = means2d.detach()
        on_screen = ((m2[:, 0] + radii > 0) & (m2[:, 0] - radii < width)
                     & (m2[:, 1] + radii > 0) & (m2[:, 1] - radii < height))
        ok = in_front & det_ok & (op > ALPHA_MIN) & on_screen & torch.isfinite(radii)
        radii = torch.where(ok, radii, torch.zeros_like(radii)).to(torch.int32)
    return means2d, conics, z, radii, comps


def _np32(x: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(x.detach().cpu().numpy(), dtype=np.float32)


_NO_SH = np.zeros((0, 1, 3), np.float32)
_NO_COLORS = np.zeros((0, 3), np.float32)


class _RenderCPU(torch.autograd.Function):
    """render() on the CPU as one Function: projection, colours (SH or given) and the
    rasterizer's records in one numba pass (project_cpu.render_fwd), rasterization, compositing
    over the background; backward: the rasterizer's, then one pass through the rest
    (project_cpu.render_bwd)."""

    @staticmethod
    def forward(ctx, means, quats, scales, opacities, sh_or_colors, degree, campos, w2c, intr, width, height,
                near, filter2d, compensate, bg, tile, means2d_ref):
        dt = means.dtype
        sh_np, col_np = (_np32(sh_or_colors), _NO_COLORS) if degree >= 0 else (_NO_SH, _np32(sh_or_colors))
        args = (_np32(means), _np32(quats), _np32(scales), _np32(opacities), sh_np, degree)
        cam = (campos, w2c, *intr, width, height, near, filter2d, compensate)
        m2, con, dep, radii, comps, colors, rect, grec = project_cpu.render_fwd(*args, col_np, *cam)
        r = CpuRasterizer(tile)
        color, depth, alpha = r.forward_rects(rect, grec, dep, width, height)
        color = torch.from_numpy(color).to(dt)
        alpha = torch.from_numpy(alpha).to(dt)
        color.addcmul_((1 - alpha)[..., None], torch.as_tensor(bg, dtype=dt))
        radii_t = torch.from_numpy(radii)
        ctx.mark_non_differentiable(radii_t)
        ctx.set_materialize_grads(False)   # unused outputs: None, no zero tensors
        ctx.saved = (r, args, colors, cam, comps, bg, means2d_ref)
        ctx.dtype = dt
        return color, torch.from_numpy(depth).to(dt), alpha, torch.from_numpy(m2).to(dt), \
            torch.from_numpy(con).to(dt), radii_t

    @staticmethod
    def backward(ctx, g_color, g_depth, g_alpha, g_m2, g_con, _g_radii):
        r, args, colors, cam, comps, bg, means2d_ref = ctx.saved
        ctx.saved = None
        h, w = r.saved[7], r.saved[6]
        zeros = lambda *shape: np.zeros(shape, np.float32)
        g_color = zeros(h, w, 3) if g_color is None else _np32(g_color)
        g_alpha = zeros(h, w) if g_alpha is None else _np32(g_alpha)
        # colour + (1 - alpha) bg: the background's share of dL/dalpha
        g_alpha = g_alpha - g_color @ np.asarray(bg, np.float32)
        grad = r.backward(g_color, zeros(h, w) if g_depth is None else _np32(g_depth), g_alpha)
        if g_m2 is not None:
            grad[:, 0:2] += _np32(g_m2)
        if g_con is not None:
            grad[:, 2:5] += _np32(g_con)
        t = lambda x: torch.from_numpy(x).to(ctx.dtype)
        if means2d_ref and means2d_ref[0]() is not None:   # retain_means2d_grad
            means2d_ref[0]().grad = t(np.ascontiguousarray(grad[:, 0:2]))
        gm, gq, gs, gop, gsh = project_cpu.render_bwd(*args, colors, *cam, comps, grad)
        g_sh_or_colors = t(gsh) if args[5] >= 0 else t(np.ascontiguousarray(grad[:, 6:9]))
        return (t(gm), t(gq), t(gs), t(gop), g_sh_or_colors) + (None,) * 12


class _RasterizeCPU(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, opacities, colors, depths, radii, width, height, tile):
        r = CpuRasterizer(tile)
        color, depth, alpha = r.forward(_np32(means2d), _np32(conics), _np32(opacities), _np32(colors),
                                        _np32(depths), np.ascontiguousarray(radii.cpu().numpy(), np.int32),
                                        width, height)
        ctx.r = r
        ctx.dtype = means2d.dtype
        ctx.n = means2d.shape[0]
        dt = means2d.dtype
        return (torch.from_numpy(color).to(dt), torch.from_numpy(depth).to(dt),
                torch.from_numpy(alpha).to(dt))

    @staticmethod
    def backward(ctx, g_color, g_depth, g_alpha):
        r = ctx.r
        w, h = r.saved[6], r.saved[7]
        prep = lambda g, shape: np.zeros(shape, np.float32) if g is None else _np32(g)
        out = torch.from_numpy(r.backward(prep(g_color, (h, w, 3)), prep(g_depth, (h, w)),
                                          prep(g_alpha, (h, w)))).to(ctx.dtype)
        ctx.r = None
        need = ctx.needs_input_grad
        return (out[:, 0:2] if need[0] else None, out[:, 2:5] if need[1] else None,
                out[:, 5] if need[2] else None, out[:, 6:9] if need[3] else None,
                out[:, 9] if need[4] else None, None, None, None, None)


def rasterize(means2d, conics, opacities, colors, depths, radii, width: int, height: int,
              backend: Backend = Backend.AUTO, tile: int = 16):
    """2D stage only: (color premultiplied (H,W,3), depth (H,W), alpha (H,W))."""
    if backend is Backend.AUTO:
        backend = Backend.CPU if means2d.device.type == "cpu" else Backend.TILED
    if backend is Backend.CPU:
        return _RasterizeCPU.apply(means2d, conics, opacities, colors, depths, radii, width, height, tile)
    if backend is Backend.TILED:
        return rasterize_tiled(means2d, conics, opacities, colors, depths, radii, width, height, tile)
    return rasterize_torch(means2d, conics, opacities, colors, depths, radii, width, height)


def _check(name, x, shape):
    if x.dim() != len(shape) or any(s is not None and x.shape[i] != s for i, s in enumerate(shape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"render: {name} must have shape {want}, got {tuple(x.shape)}")


def render(means: torch.Tensor, quats: torch.Tensor, scales: torch.Tensor, opacities: torch.Tensor,
           camera: Camera, *, sh: torch.Tensor | None = None, sh_degree: int = 0,
           colors: torch.Tensor | None = None, background=(1.0, 1.0, 1.0),
           backend: Backend = Backend.AUTO, retain_means2d_grad: bool = False,
           tile: int = 16, antialias: bool = True) -> RenderResult:
    """Render Gaussians into ``camera``.

    means (N,3) world positions; quats (N,4) w,x,y,z; scales (N,3) activated (not log);
    opacities (N,) activated in [0,1]; either ``sh`` (N,K,3) SH coefficients evaluated up to
    ``sh_degree`` or ``colors`` (N,3) directly; background: RGB the image is composited over.
    antialias: Mip-Splatting's 2D mip filter (cov2d + MIP_FILTER_2D I, opacity times
    sqrt(det cov2d / det(cov2d + MIP_FILTER_2D I))); False: INRIA's dilation, cov2d + COV2D_BLUR I.
    """
    n = means.shape[0]
    _check("means", means, (None, 3))
    _check("quats", quats, (n, 4))
    _check("scales", scales, (n, 3))
    _check("opacities", opacities, (n,))
    dev, dt = means.device, means.dtype
    if backend is Backend.AUTO:
        backend = Backend.CPU if dev.type == "cpu" else Backend.TILED
    if colors is None:
        if sh is None:
            raise ValueError("render: pass sh (N,K,3) or colors (N,3)")
        _check("sh", sh, (n, None, 3))
        if sh.shape[1] < (sh_degree + 1) ** 2:
            raise ValueError(f"render: sh has {sh.shape[1]} coefficients, degree {sh_degree} needs {(sh_degree + 1) ** 2}")
    else:
        _check("colors", colors, (n, 3))
    intr = (float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy))
    filt = (MIP_FILTER_2D, True) if antialias else (COV2D_BLUR, False)
    if backend is Backend.CPU:
        ref = [] if retain_means2d_grad else None
        color, depth, alpha, means2d, conics, radii = _RenderCPU.apply(
            means, quats, scales, opacities, sh if colors is None else colors, sh_degree if colors is None else -1,
            camera.center.astype(np.float64), np.ascontiguousarray(camera.w2c, dtype=np.float64), intr,
            camera.width, camera.height, camera.near, *filt, tuple(float(v) for v in background), tile, ref)
        if ref is not None and means2d.requires_grad:   # its backward sets means2d.grad
            means2d.retain_grad()
            ref.append(weakref.ref(means2d))
        return RenderResult(color, depth, alpha, means2d, radii, conics)
    if colors is None:
        center = torch.as_tensor(camera.center, device=dev, dtype=dt)
        dirs = means.detach() - center
        dirs = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        colors = (eval_sh(sh, dirs, sh_degree) + 0.5).clamp_min(0.0)
    w2c = torch.as_tensor(camera.w2c, device=dev, dtype=dt)
    means2d, conics, depths, radii, comps = project_torch(means, quats, scales, opacities, w2c, *intr,
                                                          camera.width, camera.height, camera.near, *filt)
    if retain_means2d_grad and means2d.requires_grad:
        means2d.retain_grad()
    if antialias:
        opacities = opacities * comps
    if backend is Backend.TILED:
        color, depth, alpha = rasterize_tiled(means2d, conics, opacities, colors, depths, radii,
                                              camera.width, camera.height, tile)
    else:
        color, depth, alpha = rasterize_torch(means2d, conics, opacities, colors, depths, radii,
                                              camera.width, camera.height)
    bg = torch.as_tensor(background, device=dev, dtype=dt)
    color = color + (1 - alpha)[..., None] * bg
    return RenderResult(color, depth, alpha, means2d, radii, conics)
