"""A view filled by a near object (fr-clinic scan 5101): the degenerate match takes the odometry's
step (``FrontEndConfig.degenerate_odometry``)."""
from __future__ import annotations

import numpy as np

from slam.frontend2d import FrontEndConfig, LocalMap, scan_end_points
from slam.datasets.carmen import LaserScan


def _scan(x: float, obstacles: list[float]) -> LaserScan:
    """Scan of a robot at (x, 0, 0) in a 7 m wide corridor (walls y = +-3.5), with walls across it
    (x = each of ``obstacles``, |y| < 3): 181 beams, 1 degree apart, as the clinic's laser."""
    a = np.deg2rad(np.arange(-90.0, 90.5, 1.0))
    c, s = np.cos(a), np.sin(a)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(s != 0, 3.5 / np.abs(s), np.inf)
        for xo in obstacles:
            t = (xo - x) / c
            hit = (c > 1e-9) & (t > 0) & (np.abs(t * s) < 3.0)
            r = np.where(hit & (t < r), t, r)
    r = np.minimum(r, 81.91)
    return LaserScan(stamp="0", time=0.0, ranges=r, angles=a, max_range=81.9, pose=np.array([x, 0, 0.0]),
                     odom=np.array([x, 0, 0.0]))


def test_a_view_filled_by_a_near_object_is_a_degenerate_match():
    """fr-clinic scan 5101 (BENCHMARKS.md): an object right in front of the laser; no pose makes
    ``recover_below`` of the beams agree with the corridor's local map. ``LocalMap.match`` returns
    the guess without covariance (the odometry's step); a scan of the corridor itself is matched."""
    fe = FrontEndConfig()
    xs = 0.25 * np.arange(12)
    guess = np.array([3.0, 0.02, 0.01])
    near = _scan(3.0, [3.8])
    near.ranges = 0.8 + 0.3 * np.sin(3 * near.angles)
    out = {}
    for on in (True, False):
        lm = LocalMap(FrontEndConfig(degenerate_odometry=on))
        lm.rebuild([np.array([x, 0.0, 0.0]) for x in xs], [scan_end_points(_scan(x, [15.0]), fe, dense=True) for x in xs], guess)
        out[on] = lm.match(scan_end_points(near, fe), guess)
        if on:
            assert lm.stats["degenerate"] == 1 and lm.stats["recoveries"] == 1
            pose, cov = lm.match(scan_end_points(_scan(3.0, [15.0]), fe), guess)
            assert cov is not None and abs(pose[1]) < abs(guess[1]) and abs(pose[2]) < abs(guess[2])
            assert lm.stats["degenerate"] == 1
    np.testing.assert_array_equal(out[True][0], guess)
    assert out[True][1] is None
    assert out[False][1] is not None                              # off: the match keeps its covariance


def test_the_degenerate_scan_keeps_the_heading_through_a_view_filled_by_a_near_object():
    """fr-clinic scan 5101 (BENCHMARKS.md): an object right in front of the laser for two scans
    turns the match by ~20 deg where the odometry goes straight, and the front end keeps that
    heading. With ``degenerate_odometry`` the degenerate scan takes the odometry's step: the
    heading error after it stays small (simulated room, no loop closing). The defaults are
    ``degenerate_odometry``'s."""
    from slam.demos import simulated_scans
    from slam.laser2d import LaserConfig, run_laser_slam
    from slam.se2 import relative_pose
    scans, truth = simulated_scans(seed=0, laps=0.34)             # 192 scans
    for k in (150, 151):
        scans[k].ranges = 0.8 + 0.3 * np.sin(3 * scans[k].angles)
    err = {}
    for name, fe in (("match", FrontEndConfig(degenerate_odometry=False)),
                     ("degenerate", FrontEndConfig(degenerate_odometry=True)), ("defaults", FrontEndConfig())):
        P = np.asarray(run_laser_slam(scans, LaserConfig(progress=False, loop_closing=False, front_end=fe)).poses)
        e = relative_pose(truth[140], truth[140:]) - relative_pose(P[140], P[140:])
        err[name] = np.degrees(np.abs((e[:, 2] + np.pi) % (2 * np.pi) - np.pi).max())
    assert err["match"] > 10.0 and err["degenerate"] < 3.0, err
    assert err["defaults"] == err["degenerate"], err              # on by default (issue 9's 8 draws)
