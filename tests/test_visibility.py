"""Per-surface-point visibility (core/uncertainty/visibility.py) on an analytic unit sphere."""
from __future__ import annotations

import math

import numpy as np
import torch

from auto3r.core.cameras import Camera, look_at
from auto3r.core.uncertainty.visibility import observed_angle, photo_error, reprojected, unseen_weight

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


def _colour(cam: Camera, depth, alpha, tint=(0.0, 0.0, 0.0)):
    """A Lambertian sphere whose colour is a function of the surface point (stripes, plus
    ``tint``), white background: what every camera sees of a point agrees."""
    rays = torch.tensor(cam.pixel_rays().reshape(-1, 3))
    X = (rays * depth.reshape(-1, 1)) @ torch.tensor(cam.c2w[:3, :3]).T + torch.tensor(cam.c2w[:3, 3])
    col = (0.5 + 0.4 * torch.sin(6 * X) + torch.tensor(tint)).clamp(0, 1)
    a = alpha.reshape(-1, 1)
    return (col * a + (1 - a)).reshape(RES, RES, 3)


def _scene(cams, tint=(0.0, 0.0, 0.0)):
    d, a = zip(*[_render(c) for c in cams])
    return [_colour(c, x, y, tint) for c, x, y in zip(cams, d, a)], torch.stack(d), torch.stack(a)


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


def test_reprojection_finds_each_points_colour_in_the_views_that_see_it():
    cand, trains = [_cam(40, 10)], [_cam(0), _cam(80, -10)]
    crgb, cd, ca = _scene(cand)
    trgb, td, ta = _scene(trains)
    ang, col, std = reprojected(cand, cd, ca, trains, td, ta, torch.stack(trgb), 1.0)
    ok = ~torch.isnan(col[0, ..., 0])
    assert torch.equal(ok, ang[0] < math.pi)           # a colour exactly where a view sees the point
    assert float(ok.double().sum() / ca[0].sum()) > 0.8
    # a point's colour is the same from every side: the captured views give the candidate's own
    # colour, except where the sample lies at a captured view's silhouette (mixed with its background)
    err = (col[0][ok] - crgb[0].double()[ok]).abs().max(-1).values
    assert float(err.median()) < 0.01 and float((err < 0.05).double().mean()) > 0.6
    both = ~torch.isnan(std[0])
    assert both.any() and float(std[0][both].median()) < 0.01


def test_photo_error_is_low_where_the_render_agrees_and_high_where_it_does_not():
    cand, trains = [_cam(40, 10)], [_cam(0), _cam(80, -10)]
    crgb, cd, ca = _scene(cand)
    trgb, td, ta = _scene(trains)
    wrong, _, _ = _scene(cand, tint=(0.3, -0.3, 0.2))  # a render whose colours are off
    rgb = torch.stack([crgb[0], wrong[0]])
    args = (cand * 2, rgb, cd.repeat(2, 1, 1), ca.repeat(2, 1, 1), trains, td, ta, torch.stack(trgb), 1.0)
    err, ok = photo_error(*args)
    assert torch.equal(ok[0], ok[1]) and ok[0].any()
    med = [float(err[i][ok[i]].median()) for i in range(2)]
    assert med[0] < 0.5 * med[1]                        # the rim, mixed with the background, counts too
    # away from the captured silhouettes a correct render shows no error at all
    err, ok = photo_error(*args, sample_fg=0.95)
    med = [float(err[i][ok[i]].median()) for i in range(2)]
    assert med[0] < 0.01 and med[1] > 0.1
    # nothing captured sees the far side: no evidence there, and no error counted
    back = [_cam(220, -10)]
    brgb, bd, ba = _scene(back)
    _, bok = photo_error(back, torch.stack(brgb), bd, ba, trains[:1], td[:1], ta[:1], torch.stack(trgb[:1]), 1.0)
    assert float(bok.double().sum() / ba.sum()) < 0.1
