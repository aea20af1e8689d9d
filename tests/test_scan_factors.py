"""Scan factors (factors/scan.py): error = -log-likelihood + const, Jacobians vs numerical, shapes, bad input."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest

from factors.fields import DistanceField, EndPointModel
from factors.scan import (EndPointResidual, ScanToMap, ScanToScan, ScoreGrid, correlative_search, refine,
                          scan_points, scan_to_map_factor, scan_to_scan_factor)


def _ellipse_ranges(x, y, th, ang, a=4.0, b=2.0):
    """Exact ranges from (x, y, th) to an ellipse wall (x/a)^2 + (y/b)^2 = 1."""
    t = th + ang
    dx, dy = np.cos(t), np.sin(t)
    A = (dx / a) ** 2 + (dy / b) ** 2
    B = 2 * (x * dx / a ** 2 + y * dy / b ** 2)
    C = (x / a) ** 2 + (y / b) ** 2 - 1
    return (-B + np.sqrt(B * B - 4 * A * C)) / (2 * A)


@pytest.fixture(scope="module")
def room():
    rng = np.random.default_rng(1)
    t = np.linspace(0, 2 * np.pi, 3000)
    field = DistanceField.from_points(np.c_[4 * np.cos(t), 2 * np.sin(t)], 0.03, max_dist=0.5)
    ang = np.linspace(-np.pi / 2, np.pi / 2, 181)
    r = _ellipse_ranges(0.3, 0.2, 0.1, ang) + rng.normal(0, 0.02, ang.size)
    r[::17] = 81.83  # no-return beams
    return field, ang, r


def _numerical(fun, pose: gtsam.Pose2, h=1e-7):
    cols = []
    for i in range(3):
        d = np.zeros(3)
        d[i] = h
        cols.append((fun(pose.retract(d)) - fun(pose.retract(-d))) / (2 * h))
    return np.stack(cols, axis=1)


def test_scan_points_skips_max_range_and_subsamples(room):
    _, ang, r = room
    p = scan_points(r, ang, max_range=80.0)
    assert p.shape == (int((r < 80).sum()), 2)
    p2 = scan_points(r, ang, max_range=80.0, subsample=2)
    assert p2.shape[0] == int((r[::2] < 80).sum())
    # sensor offset: a beam at angle 0 of range 1 from a laser at (0.1, 0.2, pi/2) -> (0.1, 1.2)
    q = scan_points(np.array([1.0]), np.array([0.0]), max_range=5.0, sensor_offset=(0.1, 0.2, np.pi / 2))
    np.testing.assert_allclose(q, [[0.1, 1.2]], atol=1e-12)


def test_error_is_tempered_negative_log_likelihood_plus_constant(room):
    field, ang, r = room
    rng = np.random.default_rng(2)
    alpha = 0.3
    model = EndPointModel(sigma_hit=0.05, z_hit=0.9, z_rand=0.1, max_dist=0.5, range_max=80.0)
    f = scan_to_map_factor(7, field, r, ang, max_range=80.0, sigma=0.05, z_hit=0.9, alpha=alpha,
                           sensor_offset=(0.1, -0.05, 0.02))
    pts = scan_points(r, ang, max_range=80.0, sensor_offset=(0.1, -0.05, 0.02))
    diffs = []
    for _ in range(8):
        x = rng.normal([0.2, 0.2, 0.05], 0.1)
        v = gtsam.Values()
        v.insert(7, gtsam.Pose2(*x))
        c, s = np.cos(x[2]), np.sin(x[2])
        pw = pts @ np.array([[c, s], [-s, c]]) + x[:2]
        d, _ = field.interpolate(pw)
        nll = -alpha * model.logpdf(d).sum()
        diffs.append(f.error(v) - nll)
    # the constant is n * alpha * log p(0): same for every pose
    np.testing.assert_allclose(diffs, diffs[0], atol=1e-9)
    lp0 = model.logpdf(np.zeros(1))[0]
    np.testing.assert_allclose(diffs[0], alpha * pts.shape[0] * lp0, rtol=1e-9)


@pytest.mark.parametrize("offset", [(0.0, 0.0, 0.0), (0.15, -0.05, 0.1)])
def test_scan_to_map_jacobian_matches_numerical(room, offset):
    field, ang, r = room
    rng = np.random.default_rng(3)
    core = ScanToMap.from_scan(field, r, ang, max_range=80.0, sigma=0.05, alpha=0.5, sensor_offset=offset)
    mismatched = total = 0
    for _ in range(10):
        p = gtsam.Pose2(*rng.normal([0.2, 0.2, 0.05], [0.2, 0.2, 0.1]))
        e, J = core.error_vector(p)
        assert J.shape == (core.dim, 3) and e.shape == (core.dim,)
        Jn = _numerical(lambda q: core.error_vector(q, False)[0], p)
        bad = np.abs(J - Jn).max(axis=1) > 1e-4 * (1 + np.abs(J).max())
        mismatched += int(bad.sum())
        total += core.dim
    # beams whose end point lies within h of a cell-centre line see the bilinear kink: a few at most
    assert mismatched <= 0.005 * total, (mismatched, total)


def test_custom_factor_linearisation_equals_core_jacobian(room):
    field, ang, r = room
    core = ScanToMap.from_scan(field, r, ang, max_range=80.0, subsample=2)
    f = core.factor(3)
    v = gtsam.Values()
    v.insert(3, gtsam.Pose2(0.25, 0.15, 0.08))
    A, b = f.linearize(v).jacobian()
    e, J = core.error_vector(v.atPose2(3))
    assert A.shape == (core.dim, 3)
    np.testing.assert_allclose(A, J, atol=1e-12)
    np.testing.assert_allclose(b, -e, atol=1e-12)
    np.testing.assert_allclose(f.error(v), 0.5 * e @ e, rtol=1e-12)


def test_scan_to_scan_jacobians_and_error():
    rng = np.random.default_rng(4)
    ang = np.linspace(-np.pi / 2, np.pi / 2, 181)
    x1, x2 = np.array([0.1, 0.0, 0.05]), np.array([0.4, 0.1, 0.12])
    r1 = _ellipse_ranges(*x1, ang) + rng.normal(0, 0.01, ang.size)
    r2 = _ellipse_ranges(*x2, ang) + rng.normal(0, 0.01, ang.size)
    core = ScanToScan.from_scans(r1, ang, r2, ang, max_range=80.0, sigma=0.05, alpha=0.7)
    f = scan_to_scan_factor(1, 2, r1, ang, r2, ang, max_range=80.0, sigma=0.05, alpha=0.7)
    mism = tot = 0
    for _ in range(6):
        p1 = gtsam.Pose2(*(x1 + rng.normal(0, [0.05, 0.05, 0.03])))
        p2 = gtsam.Pose2(*(x2 + rng.normal(0, [0.05, 0.05, 0.03])))
        e, J1, J2 = core.error_vector(p1, p2)
        assert J1.shape == J2.shape == (core.dim, 3)
        n1 = _numerical(lambda q: core.error_vector(q, p2, False)[0], p1)
        n2 = _numerical(lambda q: core.error_vector(p1, q, False)[0], p2)
        tol = 1e-4 * (1 + np.abs(J1).max())
        mism += int((np.abs(J1 - n1).max(axis=1) > tol).sum() + (np.abs(J2 - n2).max(axis=1) > tol).sum())
        tot += 2 * core.dim
        v = gtsam.Values()
        v.insert(1, p1)
        v.insert(2, p2)
        np.testing.assert_allclose(f.error(v), 0.5 * e @ e, rtol=1e-9)
        # error depends only on the relative pose: -log-lik of scan 2 in the field of scan 1
        assert abs(core.nll(p1, p2) - core.inner.nll(p1.between(p2))) < 1e-9
    assert mism <= 0.005 * tot


def test_refine_recovers_pose_in_gtsam_graph_and_numpy(room):
    field, ang, r = room
    core = ScanToMap.from_scan(field, r, ang, max_range=80.0, sigma=0.05)
    m = refine(core, (0.4, 0.1, 0.0))
    np.testing.assert_allclose(m.pose, [0.3, 0.2, 0.1], atol=0.01)
    assert m.inlier_fraction > 0.9
    # same optimum through a gtsam graph with the CustomFactor and slam.optimize's Python loop
    from slam.optimize import optimize
    g = gtsam.NonlinearFactorGraph()
    g.add(core.factor(0))
    v = gtsam.Values()
    v.insert(0, gtsam.Pose2(0.4, 0.1, 0.0))
    res = optimize(g, v, "lm")
    p = res.values.atPose2(0)
    np.testing.assert_allclose([p.x(), p.y(), p.theta()], m.pose, atol=2e-3)


def test_correlative_search_finds_offset_pose(room):
    field, ang, r = room
    pts = scan_points(r, ang, max_range=80.0)
    res = EndPointResidual.make(sigma=0.1, max_dist=0.5)
    grid = ScoreGrid(field, res.model, pad=40)
    poses, scores = correlative_search(grid, pts, (0.0, 0.0, 0.0), window_xy=0.6, window_th=0.3,
                                       step_th=0.01, step_cells=1, top=3)
    assert poses.shape == (3, 3) and scores[0] >= scores[1]
    np.testing.assert_allclose(poses[0], [0.3, 0.2, 0.1], atol=0.05)


def test_bad_inputs_raise_named_errors(room):
    field, ang, r = room
    with pytest.raises(ValueError, match="ranges"):
        scan_points(np.r_[r[:-1], np.nan], ang, max_range=80.0)
    with pytest.raises(ValueError, match="ranges"):
        scan_points(np.r_[r[:-1], -1.0], ang, max_range=80.0)
    with pytest.raises(ValueError, match="mismatched"):
        scan_points(r[:-1], ang, max_range=80.0)
    with pytest.raises(ValueError, match="no usable beam"):
        ScanToMap.from_scan(field, np.full(ang.size, 81.83), ang, max_range=80.0)
    with pytest.raises(ValueError, match="alpha"):
        EndPointResidual.make(alpha=1.5)
    with pytest.raises(ValueError, match="subsample"):
        scan_points(r, ang, max_range=80.0, subsample=0)
    with pytest.raises(ValueError, match="z_hit"):
        EndPointResidual.make(z_hit=1.2)
    with pytest.raises(ValueError, match="key2"):  # a factor between a pose and itself
        scan_to_scan_factor(1, 1, r, ang, r, ang, max_range=80.0)


def test_correlative_search_bad_inputs_raise_named_errors(room):
    field, _, _ = room
    grid = ScoreGrid(field, EndPointModel(sigma_hit=0.05, z_hit=0.9, z_rand=0.1, max_dist=0.5, range_max=80.0))
    pts = np.array([[1.0, 0.0], [0.0, 1.0]])
    kw = dict(window_xy=0.2, window_th=0.1, step_th=0.05)
    with pytest.raises(ValueError, match="step_th"):
        correlative_search(grid, pts, (0, 0, 0), **{**kw, "step_th": 0.0})
    with pytest.raises(ValueError, match="points"):
        correlative_search(grid, np.r_[pts, [[np.nan, 0.0]]], (0, 0, 0), **kw)
    with pytest.raises(ValueError, match="points"):  # an empty scan would "match" with score 0
        correlative_search(grid, np.zeros((0, 2)), (0, 0, 0), **kw)
    with pytest.raises(ValueError, match="window_xy"):
        correlative_search(grid, pts, (0, 0, 0), **{**kw, "window_xy": -1.0})
    with pytest.raises(ValueError, match="step_cells"):
        correlative_search(grid, pts, (0, 0, 0), step_cells=0, **kw)


def test_lattice_covariance_sees_corridor_ambiguity():
    """Two long parallel walls (a corridor along x): the score surface is a ridge along x, so the
    lattice posterior std along x is much larger than across (y)."""
    from factors.scan import lattice_covariance
    x = np.linspace(-10, 10, 2000)
    walls = np.r_[np.c_[x, np.full_like(x, 1.0)], np.c_[x, np.full_like(x, -1.0)]]
    field = DistanceField.from_points(walls, 0.05, max_dist=0.5)
    res = EndPointResidual.make(sigma=0.1, max_dist=0.5)
    grid = ScoreGrid(field, res.model, pad=20)
    ang = np.linspace(-np.pi / 2, np.pi / 2, 91)
    # beams of a robot at the origin heading along x hitting the walls (ranges to y = +-1)
    r = np.where(np.abs(np.sin(ang)) > 0.15, 1.0 / np.maximum(np.abs(np.sin(ang)), 1e-9), 81.83)
    pts = scan_points(r, ang, max_range=80.0)
    cov = lattice_covariance(grid, pts, (0.0, 0.0, 0.0), window_xy=0.4, window_th=0.1, step_th=0.01)
    assert cov.shape == (3, 3) and np.allclose(cov, cov.T)
    assert np.sqrt(cov[0, 0]) > 0.15 > 0.03 > np.sqrt(cov[1, 1])
    # rotated robot (heading 90 deg in a corridor along y): the ridge is along the body x again
    cov_r = lattice_covariance(ScoreGrid(DistanceField.from_points(walls[:, ::-1], 0.05, max_dist=0.5),
                                         res.model, pad=20), pts, (0.0, 0.0, np.pi / 2),
                               window_xy=0.4, window_th=0.1, step_th=0.01)
    assert np.sqrt(cov_r[0, 0]) > 0.15 > 0.03 > np.sqrt(cov_r[1, 1])
