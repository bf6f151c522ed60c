"""The current Gaussians rendered as the uncertainty networks (and the policies' visibility
terms) see them (no bpy)."""
from __future__ import annotations

import torch

from ..cameras import Camera


@torch.no_grad()
def render_views(trainer, cams: list[Camera], resolution: int = 64):
    """(rgb (B,H,W,3), depth (B,H,W), alpha (B,H,W)) of the trainer's renders, long side ``resolution``
    (0: as the cameras are), on the CPU: the uncertainty networks' input."""
    rgb, dep, alp = [], [], []
    for cam in cams:
        if resolution:
            cam = cam.scaled_long_side(resolution)
        r = trainer.render(cam)
        rgb.append(r.color.clamp(0, 1).float().cpu())
        dep.append(r.depth.float().cpu())
        alp.append(r.alpha.clamp(0, 1).float().cpu())
    return torch.stack(rgb), torch.stack(dep), torch.stack(alp)
