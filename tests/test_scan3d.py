"""Pose3 likelihood-field factors: Jacobians vs numerical derivatives, error == -loglik + const,
and ``align`` on the real HDL-32 pair."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest

from factors.fields3d import EndPointModel3D, NearestPlaneField
from factors.scan3d import (ScanToMap3D, ScanToScan3D, align, relative_error, scan_to_map_factor_3d,
                            scan_to_scan_factor_3d, whiten)

X = gtsam.symbol_shorthand.X


class SpheresField:
    """Smooth analytic field: distance to the nearest of a few spheres (clamped)."""

    def __init__(self, max_dist=1.5):
        self.max_dist = max_dist
        self.c = np.array([[2.0, 0, 0], [-1, 2, 0.5], [0, -2, -1]])
        self.rad = np.array([1.0, 0.7, 1.2])

    def distance(self, q):
        d = np.linalg.norm(q[:, None, :] - self.c[None], axis=2) - self.rad
        j = np.abs(d).argmin(axis=1)
        r = d[np.arange(len(q)), j]
        g = q - self.c[j]
        g /= np.linalg.norm(g, axis=1, keepdims=True)
        ok = np.abs(r) < self.max_dist
        return np.where(ok, r, self.max_dist), np.where(ok[:, None], g, 0.0)


def _random_pose(rng, scale=0.3):
    return gtsam.Pose3.Expmap(rng.normal(scale=scale, size=6))


def _numerical_jacobian(f, values, key, h=1e-6):
    pose = values.atPose3(key)
    cols = []
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        vp, vm = gtsam.Values(values), gtsam.Values(values)
        vp.update(key, pose.retract(d))
        vm.update(key, pose.retract(-d))
        cols.append((f.unwhitenedError(vp) - f.unwhitenedError(vm)) / (2 * h))
    return np.stack(cols, axis=1)


def _surface_points(field, rng, n=60, noise=0.2):
    """Points near the spheres (mostly inliers, a few at the uniform part)."""
    j = rng.integers(0, 3, n)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return field.c[j] + u * (field.rad[j] + rng.normal(scale=noise, size=n))[:, None]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_scan_to_map_jacobian(seed):
    rng = np.random.default_rng(seed)
    field = SpheresField()
    T = _random_pose(rng, 0.1)
    pts_world = _surface_points(field, rng)
    pts = np.asarray([T.transformTo(p) for p in pts_world])
    fac = scan_to_map_factor_3d(X(0), field, pts, sigma=0.15, w_hit=0.8)
    v = gtsam.Values()
    v.insert(X(0), T.retract(rng.normal(scale=0.02, size=6)))
    A, b = fac.linearize(v).jacobian()
    assert A.shape == (len(pts), 6)
    np.testing.assert_allclose(A, _numerical_jacobian(fac, v, X(0)), atol=1e-5, rtol=1e-5)
    np.testing.assert_allclose(-b, fac.unwhitenedError(v))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_scan_to_scan_jacobians(seed):
    rng = np.random.default_rng(seed)
    field = SpheresField()
    Ta, Tb = _random_pose(rng), _random_pose(rng)
    pts_a = _surface_points(field, rng)  # expressed in frame a
    pts_b = np.asarray([Tb.transformTo(Ta.transformFrom(p)) for p in pts_a])
    fac = ScanToScan3D.from_field(field, pts_b, sigma=0.15, w_hit=0.8).factor(X(0), X(1))
    v = gtsam.Values()
    v.insert(X(0), Ta.retract(rng.normal(scale=0.02, size=6)))
    v.insert(X(1), Tb.retract(rng.normal(scale=0.02, size=6)))
    A, _ = fac.linearize(v).jacobian()
    num = np.hstack([_numerical_jacobian(fac, v, X(0)), _numerical_jacobian(fac, v, X(1))])
    np.testing.assert_allclose(A, num, atol=1e-5, rtol=1e-5)


def test_error_is_negative_log_likelihood_plus_constant():
    rng = np.random.default_rng(7)
    field = SpheresField()
    pts = _surface_points(field, rng, n=200, noise=0.4)
    core = ScanToMap3D(field, pts, sigma=0.1, w_hit=0.7)
    fac = core.factor(X(0))
    for _ in range(5):
        T = _random_pose(rng, 0.2)
        v = gtsam.Values()
        v.insert(X(0), T)
        nll = -core.likelihood.log_likelihood(core.world_points(T))  # -sum log p, by the density
        assert np.isclose(core.nll(T), nll, rtol=1e-12)
        assert np.isclose(fac.error(v), nll + core.constant(), rtol=1e-10, atol=1e-8)


def test_whitened_derivative_near_zero():
    model = EndPointModel3D(sigma=0.1, w_hit=0.9, max_dist=1.0)
    r = np.array([-0.3, -1e-12, 0.0, 1e-12, 0.05, 0.3])
    e, de, _, _ = whiten(model, r)
    h = 1e-7
    num = (whiten(model, r + h)[0] - whiten(model, r - h)[0]) / (2 * h)
    np.testing.assert_allclose(de, num, rtol=1e-4)


def test_align_recovers_a_known_pose():
    rng = np.random.default_rng(3)
    # a room: floor, walls, a box -- all planar
    n = 6000
    pts = rng.uniform([-5, -4, 0], [5, 4, 3], size=(n, 3))
    face = rng.integers(0, 7, n)
    pts[face == 0, 2] = 0
    pts[face == 1, 2] = 3
    pts[face == 2, 0] = -5
    pts[face == 3, 0] = 5
    pts[face == 4, 1] = -4
    pts[face == 5, 1] = 4
    box = face == 6
    pts[box] = rng.uniform([1, 1, 0], [2, 1.5, 1], size=(box.sum(), 3))
    pts[box, 0] = 1
    T_true = gtsam.Pose3.Expmap([0.02, -0.01, 0.08, 0.3, -0.2, 0.05])
    src = np.asarray([T_true.transformTo(p) for p in pts[::2]]) + rng.normal(scale=0.01, size=(n // 2, 3))
    res = align(src, pts[1::2], voxel=None, target_voxel=None)
    t_err, r_err = relative_error(res.pose, T_true)
    assert t_err < 0.01 and r_err < 0.1
    assert res.converged and res.covariance.shape == (6, 6)
    assert np.all(np.linalg.eigvalsh(res.covariance) > 0)


def test_align_bad_input():
    with pytest.raises(ValueError, match="source"):
        align(np.zeros((0, 3)), np.zeros((10, 3)))
    with pytest.raises(ValueError, match="initial"):
        align(np.ones((10, 3)), NearestPlaneField(np.random.default_rng(0).normal(size=(50, 3))),
              initial=np.eye(3))
    pts = np.random.default_rng(0).normal(size=(50, 3))
    with pytest.raises(ValueError, match="key2"):  # a factor between a pose and itself
        scan_to_scan_factor_3d(1, 1, pts, pts)


def test_align_real_hdl32_pair(shared_data):
    from slam.datasets.pointclouds import read_cloud, read_matrix4

    src = read_cloud(shared_data("lidar3d_hdl32_pair", "251371071.pcd"))
    tgt = read_cloud(shared_data("lidar3d_hdl32_pair", "251370668.pcd"))
    ref = read_matrix4(shared_data("lidar3d_hdl32_pair", "relative.txt"))
    res = align(src, tgt)
    t_err, r_err = relative_error(res.pose, ref)
    assert t_err < 0.02 and r_err < 0.1, (t_err, r_err)


def _room(rng, n=4000):
    pts = rng.uniform([-5, -4, 0], [5, 4, 3], size=(n, 3))
    face = rng.integers(0, 7, n)
    for f, (ax, v) in enumerate([(2, 0), (2, 3), (0, -5), (0, 5), (1, -4), (1, 4)]):
        pts[face == f, ax] = v
    box = face == 6
    pts[box] = rng.uniform([1, 1, 0], [2, 1.5, 1], size=(box.sum(), 3))
    pts[box, 0] = 1
    return pts


def test_scan_to_scan_factor_in_a_graph():
    """Prior on X0 + one scan-to-scan factor through slam.optimize recovers the relative pose."""
    from slam.optimize import optimize

    rng = np.random.default_rng(11)
    pts = _room(rng)
    T_ab = gtsam.Pose3.Expmap([0.01, 0.02, -0.05, 0.2, 0.1, -0.05])
    field_a = NearestPlaneField(pts[::2], max_dist=1.0)
    pts_b = np.asarray([T_ab.transformTo(p) for p in pts[1::2][:800]])
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    graph.add(scan_to_scan_factor_3d(X(0), X(1), None, pts_b, field=field_a, sigma=0.05, w_hit=0.9))
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose3())
    v.insert(X(1), gtsam.Pose3())
    res = optimize(graph, v, method="lm")
    t_err, r_err = relative_error(res.values.atPose3(X(0)).between(res.values.atPose3(X(1))), T_ab)
    assert t_err < 0.01 and r_err < 0.2, (t_err, r_err)
