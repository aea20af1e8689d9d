"""Per-beam end-point sigmas from the incidence (slam.frontend2d.beam_scales, FrontEndConfig.incidence_sigma)."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest

from factors.fields import DistanceField
from factors.scan import EndPointResidual, ScanToMap
from slam.datasets.carmen import LaserScan
from slam.frontend2d import (FrontEndConfig, LocalMap, beam_scales, end_point_sigmas, incidence_cosines,
                             scan_end_points)
from slam.laser2d import LaserConfig, run_laser_slam


def _wall(y: float, deg: np.ndarray) -> np.ndarray:
    """End points of beams at bearings ``deg`` on the wall y = const (sensor at the origin)."""
    a = np.deg2rad(deg)
    return np.c_[y / np.tan(a), np.full(a.size, y)]


def test_incidence_cosines_of_a_wall_and_at_a_depth_jump():
    """On the wall y = 2 a beam at bearing phi meets the wall's normal at cos(a) = |sin(phi)|; at a
    depth jump each edge point takes its tangent from its own surface (the nearer neighbour)."""
    deg = np.arange(20.0, 161.0, 1.0)
    cos = incidence_cosines(_wall(2.0, deg))
    assert cos == pytest.approx(np.abs(np.sin(np.deg2rad(deg))), abs=0.01)
    near = np.c_[np.full(5, 1.0), np.linspace(-0.2, 0.2, 5)]     # wall x = 1, head-on
    far = np.c_[np.full(5, 6.0), np.linspace(0.6, 1.8, 5)]       # wall x = 6, beside it
    pts = np.r_[near, far]
    cos = incidence_cosines(pts)
    expect = np.abs(pts[:, 0]) / np.hypot(pts[:, 0], pts[:, 1])  # normal of both walls: the x axis
    assert cos == pytest.approx(expect, abs=0.02)
    assert incidence_cosines(np.array([[3.0, 0.0]])) == pytest.approx([1.0])


def test_beam_scales_are_the_hit_sigma_over_the_footprint_sigma():
    """sigma / sigma_along of ``end_point_sigmas``: ~1 head-on near the sensor, small far along a
    wall at grazing incidence, falling as the incidence grows."""
    cfg = FrontEndConfig()
    dphi = np.deg2rad(1.0)
    deg = np.arange(5.0, 91.0, 1.0)
    pts = _wall(3.0, deg)
    s = beam_scales(pts, dphi, cfg)
    r = np.hypot(pts[:, 0], pts[:, 1])
    along, _ = end_point_sigmas(r, incidence_cosines(pts), dphi, cfg.sigma)
    assert s == pytest.approx(cfg.sigma / along)
    assert s[-1] > 0.99                      # head-on at 3 m
    assert s[0] < 0.1                        # 34 m along the wall at 5 degrees
    assert np.all(np.diff(s[1:-1]) >= -1e-3)  # the steeper the beam, the larger its weight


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


@pytest.mark.parametrize("incidence", [False, True])
def test_a_straight_corridor_at_grazing_incidence_has_no_heading_bias(incidence):
    """Front end alone along 16 m of an asymmetric corridor whose far walls are seen at grazing
    incidence (end points up to 1.7 m apart along them, the point map's corrugation): the
    heading stays within 0.05 degrees with and without the incidence sigmas. (The heading bias of
    fr-clinic's corridor needs a scan whose walls bend with the range, BENCHMARKS.md issue 9, slope.)"""
    xs = 0.2 * np.arange(80)
    rng = np.random.default_rng(0)
    scans = [_corridor_scan(x, rng=rng) for x in xs]
    odo = np.c_[xs, np.zeros((xs.size, 2))]
    cfg = LaserConfig(progress=False, loop_closing=False, front_end=FrontEndConfig(incidence_sigma=incidence))
    P = np.asarray(run_laser_slam(scans, cfg, odometry=odo).poses)
    assert abs(np.degrees(P[-1, 2] - P[0, 2])) < 0.05      # measured 0.013 both ways
    assert np.abs(P[:, 1]).max() < 0.03                    # measured 0.017 / 0.018 m


def test_incidence_sigmas_widen_the_heading_a_grazing_corridor_match_claims():
    """The match's covariance with the incidence sigmas is wider in heading than without: the far
    grazing beams, which carry the lever arm, count for what their footprint lets them tell."""
    fe_on, fe_off = FrontEndConfig(incidence_sigma=True), FrontEndConfig()
    xs = 0.25 * np.arange(12)
    out = {}
    for name, fe in (("on", fe_on), ("off", fe_off)):
        lm = LocalMap(fe)
        lm.rebuild([np.array([x, 0.0, 0.0]) for x in xs], [scan_end_points(_corridor_scan(x), fe, dense=True) for x in xs],
                   np.array([3.0, 0.0, 0.0]))
        assert (lm.core(scan_end_points(_corridor_scan(3.0), fe)).scale is not None) == (name == "on")
        pose, cov = lm.match(scan_end_points(_corridor_scan(3.0), fe), np.array([3.0, 0.0, 0.0]), dphi=np.deg2rad(1.0))
        assert abs(pose[1]) < 0.01 and abs(pose[2]) < np.sqrt(cov[2, 2])   # across and heading: within its claim
        out[name] = cov
    assert np.sqrt(out["on"][2, 2]) > 1.5 * np.sqrt(out["off"][2, 2])   # measured 0.0064 / 0.0036 rad
