"""FrontEndConfig.footprint_map: each keyframe end point as the strip of wall its beam covers."""
from __future__ import annotations

import numpy as np

from factors.fields import DistanceField
from slam.frontend2d import FrontEndConfig, footprint_points


def _wall_scan(y: float = 1.2, n: int = 180, rmax: float = 20.0):
    a = np.linspace(-np.pi / 2, np.pi / 2, n, endpoint=False) + np.pi / (2 * n)
    a = a[a > 0.01]
    r = y / np.sin(a)
    keep = r < rmax
    return np.c_[r[keep] * np.cos(a[keep]), r[keep] * np.sin(a[keep])]


def test_strips_tile_a_grazing_wall_and_reach_past_its_last_sample():
    fe = FrontEndConfig()
    pts = _wall_scan()
    filled = footprint_points(pts, np.pi / 180, fe)
    assert np.allclose(filled[:, 1], 1.2, atol=1e-9)            # every strip lies on the wall
    f_pts = DistanceField.from_points(pts, fe.resolution, max_dist=fe.max_dist)
    f_fill = DistanceField.from_points(filled, fe.resolution, max_dist=fe.max_dist)
    far = pts[pts[:, 0] > 8.0]
    mid = 0.5 * (far[1:] + far[:-1])                             # halfway between far samples
    assert f_pts.interpolate(mid, check=False)[0].max() > 0.2    # a point map's field rises there
    assert f_fill.interpolate(mid, check=False)[0].max() <= fe.resolution
    last = pts[np.argmax(pts[:, 0])]
    beyond = np.array([[last[0] + 0.2, 1.2]])                    # a scan 0.2 m further on sees this
    assert f_fill.interpolate(beyond, check=False)[0][0] <= fe.resolution
    assert f_pts.interpolate(beyond, check=False)[0][0] > 0.15


def test_a_lone_return_stays_a_point():
    fe = FrontEndConfig()
    pts = _wall_scan()[:40]
    lone = np.array([[0.8, -0.3]])
    mixed = np.r_[pts[:20], lone, pts[20:]]
    out = footprint_points(mixed, np.pi / 180, fe)
    near = np.hypot(*(out - lone).T) < 0.5
    assert near.sum() == 1


def test_three_returns_in_a_line_are_no_wall():
    """A strip needs four neighbouring end points in a line (three collinear returns of furniture
    are not a wall that goes on): three in a line between scattered returns stay points."""
    fe = FrontEndConfig()
    three = np.array([[3.0, 8.0], [3.0, 8.3], [3.0, 8.6]])          # 0.3 m apart: grazing, far
    scatter = np.array([[1.0, -2.0], [8.0, 2.0], [-2.0, 6.0], [7.0, -1.0]])
    pts = np.r_[scatter[:2], three, scatter[2:]]
    out = footprint_points(pts, np.pi / 180, fe)
    assert out.shape == pts.shape
    wall = np.c_[np.full(4, 3.0), 8.0 + 0.3 * np.arange(4)]                  # four: strips drawn
    pts4 = np.r_[scatter[:2], wall, scatter[2:]]
    assert footprint_points(pts4, np.pi / 180, fe).shape[0] > pts4.shape[0]
