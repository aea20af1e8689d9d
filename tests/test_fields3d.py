"""3D likelihood fields: distances vs brute force, gradients vs finite differences, density."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import integrate
from scipy.spatial.distance import cdist

from factors.fields3d import (EndPointModel3D, LikelihoodField3D, NearestPlaneField, NearestPointField,
                              VoxelDistanceField, estimate_normals, voxel_downsample)


def _box_cloud(rng, n=3000):
    """Points on the faces of a 4 x 3 x 2 m box."""
    p = rng.uniform([0, 0, 0], [4, 3, 2], size=(n, 3))
    face = rng.integers(0, 6, n)
    ax = face % 3
    p[np.arange(n), ax] = np.where(face < 3, 0.0, np.array([4, 3, 2])[ax])
    return p


def test_voxel_field_matches_brute_force():
    rng = np.random.default_rng(1)
    pts = _box_cloud(rng)
    f = VoxelDistanceField(pts, resolution=0.05, max_dist=0.8)
    q = rng.uniform([-0.5, -0.5, -0.5], [4.5, 3.5, 2.5], size=(400, 3))
    r, _ = f.distance(q)
    brute = np.minimum(cdist(q, pts).min(axis=1), 0.8)
    # voxel quantisation (half a diagonal) + sampling of the faces by the points
    assert np.abs(r - brute).max() < 0.12
    assert np.median(np.abs(r - brute)) < 0.03
    far, g = f.distance(np.array([[100.0, 0, 0]]))
    assert far[0] == 0.8 and not g.any()


def test_voxel_gradient_is_exact_derivative_of_interpolant():
    rng = np.random.default_rng(2)
    f = VoxelDistanceField(_box_cloud(rng), resolution=0.1, max_dist=1.0)
    q = rng.uniform([0.2, 0.2, 0.2], [3.8, 2.8, 1.8], size=(200, 3))
    # stay away from cell faces, where the trilinear gradient jumps
    u = (q - f.origin) / f.resolution
    q = f.origin + (np.floor(u) + rng.uniform(0.2, 0.8, size=u.shape)) * f.resolution
    _, g = f.distance(q)
    h = 1e-6
    num = np.stack([(f.distance(q + h * e)[0] - f.distance(q - h * e)[0]) / (2 * h)
                    for e in np.eye(3)], axis=1)
    np.testing.assert_allclose(g, num, atol=1e-6)


def test_nearest_point_field_brute_force():
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(800, 3))
    f = NearestPointField(pts, max_dist=0.5)
    q = rng.normal(size=(300, 3)) * 1.5
    r, g = f.distance(q)
    d = cdist(q, pts)
    np.testing.assert_allclose(r, np.minimum(d.min(axis=1), 0.5))
    j = d.argmin(axis=1)
    hit = d.min(axis=1) < 0.5
    np.testing.assert_allclose(g[hit], (q[hit] - pts[j[hit]]) / d.min(axis=1)[hit, None])
    assert not g[~hit].any()


def test_nearest_plane_field_on_a_plane():
    rng = np.random.default_rng(4)
    pts = np.c_[rng.uniform(-5, 5, (4000, 2)), np.zeros(4000)]
    n, planarity = estimate_normals(pts, k=15)
    assert np.allclose(np.abs(n[:, 2]), 1.0) and np.median(planarity) > 0.5
    line = np.c_[np.linspace(0, 10, 500), 1e-4 * rng.normal(size=(500, 2))]
    assert np.median(estimate_normals(line, k=15)[1]) < 0.01
    f = NearestPlaneField(pts, max_dist=1.0)
    q = np.c_[rng.uniform(-4, 4, (200, 2)), rng.uniform(-0.9, 0.9, 200)]
    r, g = f.distance(q)
    sign = np.sign(f.normals[0, 2])  # one PCA sign for the whole plane is not guaranteed:
    np.testing.assert_allclose(np.abs(r), np.abs(q[:, 2]), atol=1e-9)
    np.testing.assert_allclose(np.abs(g[:, 2]), 1.0)
    assert sign != 0


def test_voxel_downsample():
    pts = np.array([[0.01, 0.01, 0.01], [0.03, 0.03, 0.03], [1.05, 0, 0]])
    out = voxel_downsample(pts, 0.1)
    assert len(out) == 2
    assert np.allclose(sorted(out[:, 0]), [0.02, 1.05])


@pytest.mark.parametrize("sigma,w,m", [(0.1, 0.9, 1.0), (0.05, 0.5, 0.3), (0.3, 0.99, 2.0)])
def test_end_point_density_integrates_to_one(sigma, w, m):
    model = EndPointModel3D(sigma=sigma, w_hit=w, max_dist=m)
    inner, _ = integrate.quad(lambda r: model.pdf(np.array([r]))[0], -m, m, points=[0.0], limit=200)
    tails = 2 * integrate.quad(lambda r: model.pdf(np.array([r]))[0], m, m + 20 * sigma)[0]
    assert abs(inner + tails - 1.0) < 1e-6
    x = model.rvs(20000, rng=0)
    assert np.all(np.abs(x[np.abs(x) > m]) < m + 8 * sigma)


def test_responsibility_is_bayes_rule():
    model = EndPointModel3D(sigma=0.1, w_hit=0.8, max_dist=1.0)
    r = np.linspace(-0.95, 0.95, 39)
    g = model.responsibility(r)
    hit = 0.8 * np.exp(-0.5 * (r / 0.1) ** 2) / (np.sqrt(2 * np.pi) * 0.1)
    np.testing.assert_allclose(g, hit / (hit + 0.2 * 0.5))
    # -d log p / dr = gamma r / sigma^2
    h = 1e-6
    dlp = (model.logpdf(r + h) - model.logpdf(r - h)) / (2 * h)
    np.testing.assert_allclose(-dlp, g * r / 0.01, rtol=1e-5, atol=1e-6)


def test_bad_input_names_argument():
    with pytest.raises(ValueError, match="points"):
        VoxelDistanceField(np.array([[0, 0, np.nan]]))
    with pytest.raises(ValueError, match="points"):
        NearestPointField(np.zeros((0, 3)))
    with pytest.raises(ValueError, match="resolution"):
        VoxelDistanceField(np.array([[0, 0, 0], [1000, 1000, 1000]]), resolution=0.01)
    with pytest.raises(ValueError, match="w_hit"):
        EndPointModel3D(w_hit=1.5)
    with pytest.raises(ValueError, match="sigma"):
        EndPointModel3D(sigma=-1)
    with pytest.raises(ValueError, match="padding"):  # would index voxels outside the grid
        VoxelDistanceField(np.array([[0, 0, 0], [1, 1, 1.0]]), padding=-0.5)
    with pytest.raises(ValueError, match="normals"):  # would give NaN distances
        NearestPlaneField(np.eye(3), normals=np.zeros((3, 3)))


def test_likelihood_field_log_likelihood_is_sum_of_logpdf():
    rng = np.random.default_rng(5)
    pts = _box_cloud(rng, 1000)
    lf = LikelihoodField3D(NearestPointField(pts, max_dist=0.5), sigma=0.05, w_hit=0.9)
    q = pts[:100] + rng.normal(scale=0.03, size=(100, 3))
    r, _, lp, gamma = lf.evaluate(q)
    assert np.isclose(lf.log_likelihood(q), lp.sum())
    assert (gamma > 0).all() and (gamma <= 1).all()
