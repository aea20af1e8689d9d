"""Moving objects out of the front end's local map (slam.frontend2d.static_points)."""
from __future__ import annotations

import numpy as np
import pytest

from slam.frontend2d import FrontEndConfig, LocalMap, scan_end_points, static_points, transform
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


@pytest.mark.parametrize("rule", ["majority", "confirmed"])
def test_a_surface_moving_with_the_robot_leaves_the_local_map(rule):
    """Twelve keyframes 0.25 m apart along a corridor; a wall across it 10 m ahead moves with the
    robot (a trolley, a group of people), another one at x = 15 m stands still. The moving copies
    are seen through by the later keyframes (older ones) or confirmed by none (the newest one):
    none is static; the side walls and the standing wall are."""
    fe = FrontEndConfig()
    xs = 0.25 * np.arange(12)
    poses = [np.array([x, 0.0, 0.0]) for x in xs]
    points = [scan_end_points(_scan(x, [x + 10.0, 15.0]), fe, dense=True) for x in xs]
    keep = static_points(poses, points, 3.0 * fe.sigma, rule)
    world = [transform(p, q) for p, q in zip(poses, points)]
    for x, w, k in zip(xs, world, keep):
        moving = np.isclose(w[:, 0], x + 10.0, atol=1e-6) & (np.abs(w[:, 1]) < 3.0)
        standing = np.isclose(w[:, 0], 15.0, atol=1e-6) & (np.abs(w[:, 1]) < 3.0)
        side = np.isclose(np.abs(w[:, 1]), 3.5, atol=1e-6) & (w[:, 0] < 14.0)
        assert moving.sum() > 20 and not k[moving].any()
        if standing.any():
            assert k[standing].mean() > 0.9
        assert k[side].mean() > 0.9


def test_the_match_follows_the_walls_not_the_moving_surface():
    """Along a corridor the only surface across it moves with the robot: against a local map that
    keeps it, the match is pulled back onto the surface's older copies; with the static map the
    match keeps the odometry's guess (5 cm short of the truth) along the corridor."""
    xs = 0.25 * np.arange(12)
    truth = np.array([3.0, 0.0, 0.0])
    out = {}
    for static in (False, True):
        fe = FrontEndConfig(static_map="majority" if static else "off")
        lm = LocalMap(fe)
        lm.rebuild([np.array([x, 0.0, 0.0]) for x in xs],
                   [scan_end_points(_scan(x, [x + 10.0]), fe, dense=True) for x in xs], truth)
        out[static], _ = lm.match(scan_end_points(_scan(3.0, [13.0]), fe), truth + np.array([-0.05, 0.01, 0.0]))
    assert out[False][0] - truth[0] < -0.2                         # dragged onto the newest copy
    assert abs(out[True][0] - (truth[0] - 0.05)) < 0.01            # the guess along the corridor
    assert abs(out[True][1]) < 0.02 and abs(out[True][2]) < 0.002


def test_a_match_that_disagrees_with_the_odometry_gets_its_doubt_as_covariance():
    """OdometryNoise.gate: a corridor match 0.3 m short of the odometry (a moving surface
    dragged it) fails the chi-square test against Sigma_match + Sigma_odo; its covariance becomes
    Sigma_match + d d^T, so that the disagreement is within one sigma; agreeing matches keep theirs."""
    from factors.noise import GaussianUniform
    from slam.frontend2d import OdometryNoise, _GATE_3SIGMA
    from slam.se2 import compose, logmap, relative_pose
    on = OdometryNoise(FrontEndConfig())
    odo = np.array([0.4, 0.0, 0.0])
    cov = np.diag([0.02, 0.001, 0.001]) ** 2
    assert on.gate(odo, odo, cov) is cov                          # no fit yet: unchanged
    on.model = GaussianUniform(np.array([0.05, 0.03, 0.02]), 0.9, 1.0, dim=3)
    near = compose(odo, np.array([0.03, 0.002, 0.001]))[0]
    np.testing.assert_array_equal(on.gate(odo, near, cov), cov)
    far = compose(odo, np.array([-0.3, 0.0, 0.0]))[0]
    d = logmap(relative_pose(odo, far))[0]
    S = cov + np.diag(on.model.sigma ** 2)
    assert d @ np.linalg.solve(S, d) > _GATE_3SIGMA
    wide = on.gate(odo, far, cov)
    np.testing.assert_allclose(wide, cov + np.outer(d, d))
    assert d @ np.linalg.solve(wide + np.diag(on.model.sigma ** 2), d) < 1.0
    assert on.suspect == 1


def test_static_points_rejects_an_unknown_rule():
    with pytest.raises(ValueError, match="rule"):
        static_points([np.zeros(3)], [np.zeros((3, 2))], 0.15, "median")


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


def test_gate_pose_keeps_the_heading_through_a_view_filled_by_a_near_object():
    """fr-clinic scan 5101 (BENCHMARKS.md): an object right in front of the laser for two scans
    turns the match by ~20 deg where the odometry goes straight, and the front end keeps that
    heading. With ``gate_pose`` the keyframe step that fails the odometry gate takes the
    odometry's step, with ``degenerate_odometry`` the degenerate scan does: the
    heading error after them stays small (simulated room, no loop closing). The defaults are
    ``degenerate_odometry``'s."""
    from slam.demos import simulated_scans
    from slam.laser2d import LaserConfig, run_laser_slam
    from slam.se2 import relative_pose
    scans, truth = simulated_scans(seed=0, laps=0.34)             # 192 scans
    for k in (150, 151):
        scans[k].ranges = 0.8 + 0.3 * np.sin(3 * scans[k].angles)
    err = {}
    for name, fe in (("match", FrontEndConfig(degenerate_odometry=False)), ("gate_pose", FrontEndConfig(odometry_gate=True, gate_pose=True)),
                     ("degenerate", FrontEndConfig(degenerate_odometry=True)), ("defaults", FrontEndConfig())):
        P = np.asarray(run_laser_slam(scans, LaserConfig(progress=False, loop_closing=False, front_end=fe)).poses)
        e = relative_pose(truth[140], truth[140:]) - relative_pose(P[140], P[140:])
        err[name] = np.degrees(np.abs((e[:, 2] + np.pi) % (2 * np.pi) - np.pi).max())
    assert err["match"] > 10.0 and err["gate_pose"] < 3.0 and err["degenerate"] < 3.0, err
    assert err["defaults"] == err["degenerate"], err              # on by default (issue 9's 8 draws)
