"""A per-beam scale of the end-point distances (factors.scan.ScanToMap ``scale``), and the front end
along a corridor whose far walls are seen at grazing incidence."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest

from factors.fields import DistanceField
from factors.scan import EndPointResidual, ScanToMap
from slam.datasets.carmen import LaserScan
from slam.frontend2d import FrontEndConfig
from slam.laser2d import LaserConfig, run_laser_slam


def _field():
    pts = np.c_[np.linspace(-3, 3, 241), np.full(241, 1.5)]
    return DistanceField.from_points(pts, 0.025, margin=0.5, max_dist=0.5)


def test_scan_to_map_scale_multiplies_the_distances():
    """With a per-beam scale s the error is the residual of s d and the Jacobian follows it (finite
    differences); a scale of ones changes nothing."""
    field, res = _field(), EndPointResidual.make(0.05, 0.9, 0.5, 80.0, 0.1)
    pts = np.c_[np.linspace(-1, 1, 30), np.full(30, 1.45)]
    pose = np.array([0.01, 0.02, 0.01])
    plain = ScanToMap(field, pts, res)
    ones = ScanToMap(field, pts, res, np.ones(30))
    for a, b in zip(plain.error_vector(pose), ones.error_vector(pose)):
        assert a == pytest.approx(b)
    s = np.linspace(0.2, 1.0, 30)
    core = ScanToMap(field, pts, res, s)
    e, J = core.error_vector(pose)
    d, _ = field.interpolate(np.c_[pts[:, 0] * np.cos(0.01) - pts[:, 1] * np.sin(0.01) + 0.01,
                                   pts[:, 0] * np.sin(0.01) + pts[:, 1] * np.cos(0.01) + 0.02])
    assert e == pytest.approx(res(d * s)[0])
    h = 1e-6
    for k in range(3):
        dx = np.zeros(3)
        dx[k] = h
        p1 = gtsam.Pose2(*pose).retract(dx)
        e1, _ = core.error_vector(np.array([p1.x(), p1.y(), p1.theta()]), jacobian=False)
        assert (e1 - e) / h == pytest.approx(J[:, k], rel=1e-3, abs=1e-3)
    assert core.nll(pose) == pytest.approx(res.nll(d * s))
    with pytest.raises(ValueError, match="scale"):
        ScanToMap(field, pts, res, np.ones(29))
    with pytest.raises(ValueError, match="scale"):
        ScanToMap(field, pts, res, np.r_[0.0, np.ones(29)])


def _corridor_scan(x: float, left: float = 5.5, right: float = -2.6, rng=None) -> LaserScan:
    """A robot at (x, 0, 0) between two walls (y = left, y = right; fr-clinic's top corridor of the
    right loop: 5.5 m and 2.6 m), 181 beams 1 degree apart, as the clinic's laser; range noise 1 cm
    with ``rng``."""
    a = np.deg2rad(np.arange(-90.0, 90.5, 1.0))
    s = np.sin(a)
    with np.errstate(divide="ignore"):
        r = np.where(s > 0, left / s, np.where(s < 0, right / s, np.inf))
    if rng is not None:
        r = r + rng.normal(0.0, 0.01, r.size)
    return LaserScan(stamp=f"{x:.3f}", time=float(x), ranges=np.minimum(r, 81.91), angles=a, max_range=81.9,
                     pose=np.array([x, 0, 0.0]), odom=np.array([x, 0, 0.0]))


def test_a_straight_corridor_at_grazing_incidence_has_no_heading_bias():
    """Front end alone along 16 m of an asymmetric corridor whose far walls are seen at grazing
    incidence (end points up to 1.7 m apart along them, the point map's corrugation): the
    heading stays within 0.05 degrees. (The heading bias of
    fr-clinic's corridor needs a scan whose walls bend with the range, BENCHMARKS.md issue 9, slope.)"""
    xs = 0.2 * np.arange(80)
    rng = np.random.default_rng(0)
    scans = [_corridor_scan(x, rng=rng) for x in xs]
    odo = np.c_[xs, np.zeros((xs.size, 2))]
    cfg = LaserConfig(progress=False, loop_closing=False, front_end=FrontEndConfig())
    P = np.asarray(run_laser_slam(scans, cfg, odometry=odo).poses)
    assert abs(np.degrees(P[-1, 2] - P[0, 2])) < 0.05      # measured 0.013
    assert np.abs(P[:, 1]).max() < 0.03                    # measured 0.017 m
