"""Per-surface-point visibility (core/uncertainty/visibility.py) on an analytic unit sphere."""
from __future__ import annotations

import math

import numpy as np
import torch

from auto3r.core.cameras import Camera, look_at
from auto3r.core.uncertainty.visibility import observed_angle, unseen_weight

RES = 48


def _cam(azimuth_deg: float, elevation_deg: float = 0.0, dist: float = 4.0) -> Camera:
    a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
    eye = dist * np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
    return Camera.from_fov(look_at(eye, (0, 0, 0)), RES, RES, 40.0)


def _render(cam: Camera):
    """Planar depth and alpha of the unit sphere at the origin (a render's depth is alpha-weighted z)."""
    rays = cam.pixel_rays().reshape(-1, 3)
    d = rays @ cam.c2w[:3, :3].T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = cam.center
    b = d @ o
    disc = b * b - (o @ o - 1.0)
    hit = disc > 0
    t = -b - np.sqrt(np.where(hit, disc, 0.0))
    z = np.where(hit, t * (d @ cam.c2w[:3, 2]), 0.0)
    return torch.tensor(z.reshape(RES, RES)), torch.tensor(hit.reshape(RES, RES).astype(np.float64))


def _angles(cands, trains):
    cd, ca = zip(*[_render(c) for c in cands])
    td, ta = zip(*[_render(c) for c in trains])
    return observed_angle(cands, torch.stack(cd), torch.stack(ca), trains, torch.stack(td), torch.stack(ta), 1.0)


def test_a_captured_view_sees_all_it_shows_and_the_background_is_nan():
    cam = _cam(0)
    a = _angles([cam], [cam])[0]
    fg = ~torch.isnan(a)
    assert 0.3 < fg.double().mean() < 0.8            # the sphere fills part of the frame
    assert float(a[fg].abs().max()) < 1e-6
    assert float(unseen_weight(a, 20.0).max()) < 1e-6


def test_the_far_side_is_unseen_and_a_nearby_view_sees_at_its_angle():
    back = _angles([_cam(180)], [_cam(0)])[0]
    fg = ~torch.isnan(back)
    # every point of the far hemisphere projects into the front view behind its surface: occluded
    assert float((back[fg] > math.pi - 1e-9).double().mean()) > 0.97
    assert float(unseen_weight(back, 20.0)[fg].min()) > 0.99
    near = _angles([_cam(30)], [_cam(0)])[0]
    ok = ~torch.isnan(near) & (near < math.pi - 1e-9)
    assert float(ok.double().sum() / (~torch.isnan(near)).double().sum()) > 0.6  # most of it seen
    # seen from a surface point, two cameras 30 deg apart (from the centre) at 4 radii subtend
    # more than 30 deg near the middle of the view, and near 0 nowhere but close to the silhouette
    assert 20.0 < math.degrees(float(near[ok].median())) < 50.0


def test_more_captured_views_never_see_less():
    cand = [_cam(90, 20)]
    one = _angles(cand, [_cam(0)])[0]
    two = _angles(cand, [_cam(0), _cam(120, -10)])[0]
    fg = ~torch.isnan(one)
    assert torch.all(two[fg] <= one[fg] + 1e-9)
    assert float(unseen_weight(two, 20.0).mean()) < float(unseen_weight(one, 20.0).mean())
    none = observed_angle(cand, *[t[None] for t in _render(cand[0])], [], torch.zeros(0, RES, RES),
                          torch.zeros(0, RES, RES), 1.0)[0]
    assert torch.all(none[fg] == math.pi)
