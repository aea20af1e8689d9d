"""Likelihood field (Thrun et al. table 6.3): distance grid, interpolation gradient, end-point density."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import integrate, ndimage

from factors.fields import (DistanceField, EndPointModel, LikelihoodFieldModel, clamped_edt, endpoints)


def brute_force_distance(occ: np.ndarray, res: float, max_dist: float) -> np.ndarray:
    """Nearest occupied cell centre, by checking every pair."""
    oi, oj = np.nonzero(occ)
    ii, jj = np.indices(occ.shape)
    d2 = (ii.ravel()[:, None] - oi[None]) ** 2 + (jj.ravel()[:, None] - oj[None]) ** 2
    return np.minimum(np.sqrt(d2.min(axis=1)).reshape(occ.shape) * res, max_dist)


@pytest.mark.parametrize("seed", range(5))
def test_distance_grid_equals_brute_force(seed):
    rng = np.random.default_rng(seed)
    h, w = rng.integers(5, 40, size=2)
    occ = rng.random((h, w)) < rng.uniform(0.01, 0.2)
    occ[rng.integers(h), rng.integers(w)] = True
    res = rng.uniform(0.02, 0.5)
    max_dist = rng.uniform(0.5, 5.0)
    f = DistanceField(occ, res, origin=rng.normal(size=2), max_dist=max_dist)
    np.testing.assert_allclose(f.distance, brute_force_distance(occ, res, max_dist), atol=1e-12)
    assert f.distance.max() <= max_dist


def test_empty_grid_is_max_dist():
    f = DistanceField(np.zeros((4, 5), bool), 0.1, max_dist=1.5)
    assert np.all(f.distance == 1.5)


def _random_field(seed: int) -> DistanceField:
    rng = np.random.default_rng(seed)
    occ = rng.random((30, 40)) < 0.03
    return DistanceField(occ, 0.1, origin=(-1.0, 2.0), max_dist=1.0)


def test_interpolation_at_centres_and_vs_map_coordinates():
    f = _random_field(1)
    xc, yc = f.cell_centres()
    X, Y = np.meshgrid(xc, yc)
    d, _ = f.interpolate(np.c_[X.ravel(), Y.ravel()])
    np.testing.assert_allclose(d, f.distance.ravel(), atol=1e-12)
    rng = np.random.default_rng(2)
    x0, x1, y0, y1 = f.extent
    p = np.c_[rng.uniform(x0, x1, 5000), rng.uniform(y0, y1, 5000)]
    d, _ = f.interpolate(p)
    u = (p[:, 0] - f.origin[0]) / f.resolution - 0.5
    v = (p[:, 1] - f.origin[1]) / f.resolution - 0.5
    ref = ndimage.map_coordinates(f.distance, [v, u], order=1, mode="nearest")
    np.testing.assert_allclose(d, ref, atol=1e-12)


def test_interpolation_gradient_matches_numerical_derivative():
    f = _random_field(3)
    rng = np.random.default_rng(4)
    x0, x1, y0, y1 = f.extent
    p = np.c_[rng.uniform(x0 - 0.3, x1 + 0.3, 3000), rng.uniform(y0 - 0.3, y1 + 0.3, 3000)]
    # stay away from cell-centre lines and the extent boundary, where the patch switches
    uc = (p - f.origin) / f.resolution - 0.5
    ue = (p - f.origin) / f.resolution
    away = (np.abs(uc - np.round(uc)) > 1e-3).all(axis=1) & (np.abs(ue - np.round(ue)) > 1e-3).all(axis=1)
    p = p[away]
    _, g = f.interpolate(p)
    h = 1e-6
    for k in range(2):
        e = np.zeros(2)
        e[k] = h
        num = (f(p + e) - f(p - e)) / (2 * h)
        np.testing.assert_allclose(g[:, k], num, atol=1e-6)
    assert np.abs(g).max() > 0.5  # the test exercises a non-trivial field


def test_outside_points_get_max_dist_zero_gradient():
    f = _random_field(5)
    x0, x1, y0, y1 = f.extent
    p = np.array([[x0 - 0.01, 0.5 * (y0 + y1)], [x1 + 5, y1 + 5], [x1, y0], [0.5 * (x0 + x1), y1]])
    d, g = f.interpolate(p)
    np.testing.assert_array_equal(d, f.max_dist)
    np.testing.assert_array_equal(g, 0.0)


def test_from_points_matches_grid_distance():
    rng = np.random.default_rng(6)
    pts = rng.uniform(-2, 3, size=(200, 2))
    f = DistanceField.from_points(pts, resolution=0.05, max_dist=0.8)
    x0, x1, y0, y1 = f.extent
    assert x0 <= pts[:, 0].min() - 0.8 + 1e-9 and x1 >= pts[:, 0].max() + 0.8
    assert y0 <= pts[:, 1].min() - 0.8 + 1e-9 and y1 >= pts[:, 1].max() + 0.8
    q = rng.uniform(-2.5, 3.5, size=(2000, 2))
    d = f(q)
    true = np.minimum(np.sqrt(((q[:, None] - pts[None]) ** 2).sum(-1)).min(axis=1), 0.8)
    # rasterisation error: at most a cell diagonal (interpolated distances between centres)
    assert np.abs(d - true).max() < 1.5 * 0.05 * np.sqrt(2)
    assert np.all(f(pts) < 0.05 * np.sqrt(2))


def test_bad_field_inputs_raise():
    with pytest.raises(ValueError, match="resolution"):
        DistanceField(np.zeros((3, 3), bool), 0.0)
    with pytest.raises(ValueError, match="occupied"):
        DistanceField(np.zeros(3, bool), 0.1)
    with pytest.raises(ValueError, match="points_xy"):
        DistanceField.from_points(np.zeros((0, 2)), 0.1)
    with pytest.raises(ValueError, match="points_xy"):
        DistanceField.from_points([[0.0, np.nan]], 0.1)
    with pytest.raises(ValueError, match="points"):
        _random_field(0).interpolate(np.array([[0.0, np.inf]]))
    with pytest.raises(ValueError, match="ranges"):  # was a silent NaN end point
        endpoints((0.0, 0.0, 0.0), [np.nan], [0.0])
    with pytest.raises(ValueError, match="mismatched"):
        endpoints((0.0, 0.0, 0.0), [1.0, 2.0], [0.0, 0.1, 0.2])


# ---------------------------------------------------------------------- end-point density
@pytest.mark.parametrize("seed", range(6))
def test_end_point_density_integrates_to_one(seed):
    rng = np.random.default_rng(seed)
    z_max = rng.uniform(0, 0.2)
    z_hit = rng.uniform(0.3, 1 - z_max)
    m = EndPointModel(sigma_hit=rng.uniform(0.02, 0.8), z_hit=z_hit, z_rand=1 - z_max - z_hit,
                      z_max=z_max, max_dist=rng.uniform(0.5, 3.0), range_max=30.0)
    mass, _ = integrate.quad(m.pdf, 0, m.max_dist, points=[m.sigma_hit], limit=200)
    assert mass + m.z_max == pytest.approx(1.0, abs=1e-8)
    assert m.pdf(np.array([-0.1, m.max_dist + 0.1])).max() == 0.0


def test_end_point_samples_match_pdf():
    from scipy import stats
    m = EndPointModel(sigma_hit=0.2, z_hit=0.8, z_rand=0.2, max_dist=1.0, range_max=30.0)
    x = m.rvs(20000, random_state=0)
    grid = np.linspace(0, 1, 2001)
    cdf = np.concatenate([[0], np.cumsum(0.5 * (m.pdf(grid[1:]) + m.pdf(grid[:-1])) * np.diff(grid))])
    res = stats.kstest(x, lambda t: np.interp(t, grid, cdf))
    assert res.pvalue > 1e-3


def test_end_point_gradient_and_responsibility():
    m = EndPointModel(sigma_hit=0.15, z_hit=0.7, z_rand=0.3, max_dist=1.0, range_max=10.0)
    d = np.linspace(0.01, 0.99, 50)
    lp, dlp, g = m.logpdf_and_grad(d)
    h = 1e-6
    num = (m.logpdf_and_grad(d + h)[0] - m.logpdf_and_grad(d - h)[0]) / (2 * h)
    np.testing.assert_allclose(dlp, num, rtol=1e-5, atol=1e-7)
    assert np.all((g > 0) & (g < 1)) and g[0] > g[-1]


def test_textbook_variant_is_table_6_3():
    m = EndPointModel(sigma_hit=0.2, z_hit=0.9, z_rand=0.1, max_dist=2.0, range_max=8.0,
                      normalized=False)
    d = np.array([0.0, 0.1, 0.5])
    ref = 0.9 * np.exp(-0.5 * (d / 0.2) ** 2) / np.sqrt(2 * np.pi * 0.04) + 0.1 / 8.0
    np.testing.assert_allclose(m.pdf(d), ref, rtol=1e-12)


def test_bad_weights_raise():
    with pytest.raises(ValueError, match="sum to 1"):
        EndPointModel(sigma_hit=0.2, z_hit=0.8, z_rand=0.3, max_dist=1.0, range_max=10.0)
    with pytest.raises(ValueError, match="z_rand"):
        EndPointModel(sigma_hit=0.2, z_hit=0.9, z_rand=-0.1, z_max=0.2, max_dist=1.0, range_max=10.0)
    with pytest.raises(ValueError, match="sigma_hit"):
        EndPointModel(sigma_hit=0.0, z_hit=0.8, z_rand=0.2, max_dist=1.0, range_max=10.0)


# ---------------------------------------------------------------------- scan log-likelihood
def _room():
    occ = np.zeros((60, 80), bool)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    occ[20:40, 50] = True
    field = DistanceField(occ, 0.1, origin=(0.0, 0.0), max_dist=1.0)
    model = EndPointModel(sigma_hit=0.1, z_hit=0.8, z_rand=0.15, z_max=0.05, max_dist=1.0,
                          range_max=6.0)
    return LikelihoodFieldModel(field, model)


def _scan_from(pose, n=180):
    """End points on the room walls by marching (a private reference caster for the test)."""
    lf = _room()
    angles = np.linspace(-np.pi, np.pi, n, endpoint=False)
    t = np.arange(0, 6.0, 0.005)
    pts = endpoints(pose, t[None, :].repeat(n, 0).ravel(), np.repeat(angles, len(t)))
    d = lf.field(pts).reshape(n, len(t))
    hit = d < 0.02
    r = np.where(hit.any(axis=1), t[np.argmax(hit, axis=1)], 6.0)
    return r, angles


def test_scan_loglik_peaks_at_true_pose_and_gradient():
    lf = _room()
    pose = np.array([3.0, 3.0, 0.3])
    r, a = _scan_from(pose)
    ll0 = lf.scan_loglik(pose, r, a)
    for dp in ([0.1, 0, 0], [0, -0.1, 0], [0, 0, 0.05]):
        assert lf.scan_loglik(pose + dp, r, a) < ll0
    # tempering and subsampling
    assert lf.scan_loglik(pose, r, a, alpha=0.5) == pytest.approx(0.5 * ll0)
    l2 = lf.scan_loglik(pose, r, a, subsample=2)
    assert l2 == pytest.approx(lf.scan_loglik(pose, r[::2], a[::2]))
    # max-range beams are skipped, or scored log z_max
    r_max = r.copy()
    r_max[:10] = 6.0
    used = r[10:] < 6.0
    ref = lf.scan_loglik(pose, r[10:][used], a[10:][used])
    assert lf.scan_loglik(pose, r_max, a) == pytest.approx(ref)
    n_max = int((r_max >= 6.0).sum())
    assert lf.scan_loglik(pose, r_max, a, score_max_range=True) == pytest.approx(
        ref + n_max * np.log(0.05))
    # gradient vs numerical, world and body frames
    p1 = pose + [0.037, -0.021, 0.013]
    _, g = lf.scan_loglik_and_grad(p1, r, a)
    h = 1e-6
    num = [(lf.scan_loglik(p1 + h * e, r, a) - lf.scan_loglik(p1 - h * e, r, a)) / (2 * h)
           for e in np.eye(3)]
    np.testing.assert_allclose(g, num, rtol=1e-4, atol=1e-4)
    _, gb = lf.scan_loglik_and_grad(p1, r, a, frame="body")
    c, s = np.cos(p1[2]), np.sin(p1[2])
    np.testing.assert_allclose(gb, [c * g[0] + s * g[1], -s * g[0] + c * g[1], g[2]])


def test_sensor_offset():
    pose = np.array([1.0, 2.0, np.pi / 2])
    p = endpoints(pose, [1.0], [0.0], sensor_offset=(0.5, 0.0, 0.0))
    np.testing.assert_allclose(p, [[1.0, 3.5]], atol=1e-12)


def test_bad_scan_inputs_raise():
    lf = _room()
    pose = np.array([3.0, 3.0, 0.0])
    a = np.zeros(3)
    with pytest.raises(ValueError, match="ranges"):
        lf.scan_loglik(pose, [1.0, np.nan, 1.0], a)
    with pytest.raises(ValueError, match="ranges"):
        lf.scan_loglik(pose, [1.0, -1.0, 1.0], a)
    with pytest.raises(ValueError, match="empty"):
        lf.scan_loglik(pose, [], [])
    with pytest.raises(ValueError, match="mismatched"):
        lf.scan_loglik(pose, [1.0, 1.0], a)
    with pytest.raises(ValueError, match="alpha"):
        lf.scan_loglik(pose, [1.0] * 3, a, alpha=1.5)
    with pytest.raises(ValueError, match="subsample"):
        lf.scan_loglik(pose, [1.0] * 3, a, subsample=0)
    with pytest.raises(ValueError, match="pose"):
        lf.scan_loglik([1.0, np.nan, 0.0], [1.0] * 3, a)
    no_max = LikelihoodFieldModel(lf.field, EndPointModel(sigma_hit=0.1, z_hit=0.8, z_rand=0.2,
                                                          max_dist=1.0, range_max=6.0))
    with pytest.raises(ValueError, match="z_max"):
        no_max.scan_loglik(pose, [1.0, 7.0, 1.0], a, score_max_range=True)
    with pytest.raises(ValueError, match="max_dist"):
        LikelihoodFieldModel(lf.field, EndPointModel(sigma_hit=0.1, z_hit=0.8, z_rand=0.2,
                                                     max_dist=2.0, range_max=6.0))


def test_prepared_scan_fast_path_matches_and_spans_chunks():
    """loglik_and_grad on a prepare()-d scan == scan_loglik_and_grad, also past one block."""
    from factors import fields
    lf = _room()
    rng = np.random.default_rng(9)
    n = fields._CHUNK + 1234
    a = rng.uniform(-np.pi, np.pi, n)
    r = rng.uniform(0.1, 7.0, n)                      # some beyond range_max = 6 (skipped)
    pose = np.array([3.0, 2.5, -0.4])
    scan = lf.prepare(r, a, subsample=1)
    assert scan.local.shape[1] == int((r < 6.0).sum()) and scan.n_max == int((r >= 6.0).sum())
    ll, g = lf.loglik_and_grad(pose, scan)
    ll2, g2 = lf.scan_loglik_and_grad(pose, r, a)
    assert ll == pytest.approx(ll2, rel=1e-12)
    np.testing.assert_allclose(g, g2, rtol=1e-10)
    # reference: direct evaluation of the density at the interpolated end-point distances
    used = r < 6.0
    d = lf.field(endpoints(pose, r[used], a[used]))
    assert ll == pytest.approx(float(lf.model.logpdf(d).sum()), rel=1e-10)


@pytest.mark.parametrize("sigma,z_hit,md", [(0.1, 0.85, 1.0), (0.25, 0.7, 1.0)])
def test_end_point_fit_recovers_parameters(sigma, z_hit, md):
    true = EndPointModel(sigma_hit=sigma, z_hit=z_hit * 0.95, z_rand=(1 - z_hit) * 0.95,
                         z_max=0.05, max_dist=md, range_max=10.0)
    d = true.rvs(100_000, random_state=1)
    n_max = int(round(0.05 / 0.95 * d.size))
    fit, hist = EndPointModel.fit(d, md, 10.0, n_max=n_max)
    assert np.all(np.diff(hist) > -1e-6 * d.size)          # EM never decreases the likelihood
    assert fit.z_hit == pytest.approx(true.z_hit, abs=0.01)
    assert fit.z_rand == pytest.approx(true.z_rand, abs=0.01)
    assert fit.z_max == pytest.approx(0.05, abs=1e-3)
    assert fit.sigma_hit == pytest.approx(sigma, rel=0.05)
    with pytest.raises(ValueError, match="max_dist"):
        EndPointModel.fit(np.array([0.1, md + 1]), md, 10.0)


def test_clamped_edt_is_the_full_edt_clamped_and_field_is_unchanged():
    """The tiled EDT (only tiles near an occupied cell) equals min(EDT, max_dist) exactly, and
    the field's sparse patch table interpolates exactly as the dense one (every patch) would."""
    rng = np.random.default_rng(3)
    occ = np.zeros((700, 540), bool)
    t = np.linspace(0.0, 1.0, 4000)
    for _ in range(6):                                    # walls: random segments, plus clutter
        a, b = rng.integers(0, occ.shape, 2), rng.integers(0, occ.shape, 2)
        occ[(a[0] + t * (b[0] - a[0])).astype(int), (a[1] + t * (b[1] - a[1])).astype(int)] = True
    occ[rng.random(occ.shape) < 2e-5] = True
    for res, md in ((0.025, 0.5), (0.05, 0.3)):
        ref = np.minimum(ndimage.distance_transform_edt(~occ, sampling=res), md)
        np.testing.assert_array_equal(clamped_edt(occ, res, md), ref)
    f = DistanceField(occ, 0.025, (1.0, -2.0), max_dist=0.5)
    p = np.pad(f.distance, 1, mode="edge")
    a, b, c, d = p[:-1, :-1], p[:-1, 1:], p[1:, :-1], p[1:, 1:]
    q = np.c_[rng.uniform(0.5, 15.0, 20000), rng.uniform(-2.5, 16.0, 20000)]
    u, v = (q[:, 0] - 1.0) / 0.025 + 0.5, (q[:, 1] + 2.0) / 0.025 + 0.5
    inside = (u >= 0.5) & (u < occ.shape[1] + 0.5) & (v >= 0.5) & (v < occ.shape[0] + 0.5)
    j, i = np.floor(u).astype(int), np.floor(v).astype(int)
    fu, fv = u - j, v - i
    i, j = np.where(inside, i, 0), np.where(inside, j, 0)
    dense = a[i, j] + (b[i, j] - a[i, j]) * fu + (c[i, j] - a[i, j]) * fv + (a[i, j] - b[i, j] - c[i, j] + d[i, j]) * fu * fv
    np.testing.assert_allclose(f(q), np.where(inside, dense, 0.5), atol=1e-12)
    assert f._coef.shape[0] < 0.5 * a.size                # most patches are far from any wall
