"""factors.noise: mixture noise models inside gtsam's own (expression) factors.

error() == -log p + const exactly, IRLS weight == loss'(s)/s == inlier responsibility,
linearisation gradient-exact, densities proper, EM recovers parameters, bad input raises.
"""
from __future__ import annotations

import math
import zlib

import gtsam
import numpy as np
import pytest
from scipy import integrate, stats

from factors import landmark, noise
from factors.beam import BeamMixture
from factors.mixture import gaussian_uniform, log_mixture

X = gtsam.symbol_shorthand.X
L = gtsam.symbol_shorthand.L


# ------------------------------------------------------------------------------ gtsam semantics
def test_gtsam_robust_error_is_loss_of_whitened_norm():
    """What gtsam 4.3 computes: error = loss(|whitened|) (no 1/2), A and b scaled by sqrt(w)."""
    seen = []
    est = gtsam.noiseModel.mEstimator.Custom.Create(
        lambda s: 0.25, lambda s: (seen.append(s), 7.0 * s)[1], None, None,
        gtsam.noiseModel.mEstimator.Base.ReweightScheme.Block, "probe")
    base = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.1, 0.5]))
    f_rob = gtsam.BearingRangeFactor2D(X(0), L(0), gtsam.Rot2(0.2), 2.0, gtsam.noiseModel.Robust.Create(est, base))
    f_gau = gtsam.BearingRangeFactor2D(X(0), L(0), gtsam.Rot2(0.2), 2.0, base)
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose2(0.1, 0.2, 0.3))
    v.insert(L(0), np.array([3.0, 1.0]))
    s = float(np.linalg.norm(f_rob.unwhitenedError(v) / np.array([0.1, 0.5])))
    assert f_rob.error(v) == pytest.approx(7.0 * s, rel=1e-12)
    assert seen[-1] == pytest.approx(s, rel=1e-12)
    A_r, b_r = f_rob.linearize(v).jacobian()
    A_g, b_g = f_gau.linearize(v).jacobian()
    assert np.allclose(A_r, 0.5 * A_g) and np.allclose(b_r, 0.5 * b_g)


# ------------------------------------------------------------------------------ models
def _models():
    return {
        "gu1": noise.GaussianUniform(0.2, 0.8, 1 / 50.0),
        "gu2": noise.GaussianUniform([0.05, 0.3], 0.7, 1 / (2 * math.pi * 50.0)),
        "gu3": noise.GaussianUniform([0.02, 0.03, 0.2], 0.9, 1e-4),
        "max1": noise.MaxMixture(0.1, [1.0, 8.0], [0.8, 0.2]),
        "max2": noise.MaxMixture([0.05, 0.2], [1.0, 5.0, 30.0], [0.6, 0.3, 0.1]),
        "scale2": noise.ScaleMixture([0.05, 0.2], [1.0, 6.0], [0.7, 0.2], outlier_density=1e-3),
    }


def _random_setup(rng, dim):
    """A factor of the given residual dimension (gtsam's own classes) and a Values."""
    v = gtsam.Values()
    if dim == 3:
        v.insert(X(0), gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 0.5, 3)), rng.normal(0, 1, 3)))
        v.insert(L(0), rng.normal(0, 4, 3) + np.array([6.0, 0, 0]))
    else:
        v.insert(X(0), gtsam.Pose2(*rng.normal(0, [1, 1, 0.5])))
        v.insert(L(0), rng.normal(0, 4, 2) + np.array([6.0, 0]))
    return v


def _factor(dim, nm, rng):
    if dim == 1:
        return gtsam.RangeFactor2D(X(0), L(0), float(rng.uniform(2, 10)), nm)
    if dim == 2:
        return gtsam.BearingRangeFactor2D(X(0), L(0), gtsam.Rot2(rng.uniform(-3, 3)), float(rng.uniform(2, 10)), nm)
    return gtsam.BearingRangeFactor3D(X(0), L(0), gtsam.Unit3(rng.normal(0, 1, 3)), float(rng.uniform(2, 10)), nm)


def _lp(model, r) -> float:
    """logpdf of ONE residual vector r (dim,)."""
    r = np.asarray(r, dtype=float)
    return float(np.ravel(model.logpdf(r[None] if model.dim > 1 else r))[0])


@pytest.mark.parametrize("name", list(_models()))
def test_factor_error_is_neg_logpdf_plus_const(name):
    model = _models()[name]
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    nm = model.model()
    consts = []
    for _ in range(30):
        f = _factor(model.dim, nm, rng)
        v = _random_setup(rng, model.dim)
        r = np.atleast_1d(f.unwhitenedError(v))  # (bearing tangent,) range: metric residual
        consts.append(f.error(v) + _lp(model, r))
    consts = np.array(consts)
    assert np.ptp(consts) < 1e-9 * max(1.0, abs(consts).max())
    assert consts[0] == pytest.approx(_lp(model, np.zeros(model.dim)), abs=1e-9)


@pytest.mark.parametrize("name", list(_models()))
def test_weight_is_loss_derivative_over_s_and_scalar_matches_log_mixture(name):
    model = _models()[name]
    s = np.concatenate([np.linspace(0.01, 12, 60), [30.0, 80.0]])
    h = 1e-6
    for si in s:
        d = (model.loss(si + h) - model.loss(si - h)) / (2 * h)
        assert model.weight(si) == pytest.approx(d / si, rel=1e-5, abs=1e-9)
    # scalar callbacks == the vectorised log_mixture path
    r = np.zeros((s.size, model.dim))
    r[:, 0] = s * model.sigma[0]
    lp = model.logpdf(r if model.dim > 1 else r[:, 0])
    lp0 = _lp(model, np.zeros(model.dim))
    assert np.allclose([model.loss(x) for x in s], lp0 - lp, rtol=1e-12, atol=1e-10)
    assert np.allclose([model.weight(x) for x in s], model.weights_irls(r if model.dim > 1 else r[:, 0]),
                       rtol=1e-10, atol=1e-14)
    # the callables handed to gtsam (closed forms for GaussianUniform) == the same numbers
    cw, cl = model._callbacks()
    assert np.allclose([cl(x) for x in s], [model.loss(x) for x in s], rtol=1e-12, atol=1e-12)
    assert np.allclose([cw(x) for x in s], [model.weight(x) for x in s], rtol=1e-12, atol=1e-300)


def test_gaussian_uniform_weight_is_inlier_responsibility():
    gu = noise.GaussianUniform(0.3, 0.75, 0.02)
    r = np.linspace(-5, 5, 101)
    _, gamma = gaussian_uniform(r, 0.3, 0.75, 0.02)
    assert np.allclose([gu.weight(abs(x) / 0.3) for x in r], gamma, rtol=1e-12, atol=1e-300)
    assert np.allclose(gu.responsibilities(r)[0], gamma)
    assert np.allclose(gu.logpdf(r), gaussian_uniform(r, 0.3, 0.75, 0.02)[0])


def _num_grad(f, v, keys_dims):
    """Numerical gradient of f.error over (key, dim, kind) with retractions."""
    g = []
    for key, dim, kind in keys_dims:
        for i in range(dim):
            d = np.zeros(dim)
            d[i] = 1e-6
            vp, vm = gtsam.Values(v), gtsam.Values(v)
            if kind == "pose2":
                vp.update(key, v.atPose2(key).retract(d))
                vm.update(key, v.atPose2(key).retract(-d))
            elif kind == "pose3":
                vp.update(key, v.atPose3(key).retract(d))
                vm.update(key, v.atPose3(key).retract(-d))
            else:
                vp.update(key, v.atVector(key) + d)
                vm.update(key, v.atVector(key) - d)
            g.append((f.error(vp) - f.error(vm)) / 2e-6)
    return np.array(g)


@pytest.mark.parametrize("name", ["gu1", "gu2", "gu3", "max2", "scale2"])
def test_linearization_is_gradient_exact(name):
    """The whitened Jacobian of the Robust wrapper: A^T b == -grad error (IRLS exactness)."""
    model = _models()[name]
    rng = np.random.default_rng(7)
    nm = model.model()
    kind, ldim = ("pose3", 3) if model.dim == 3 else ("pose2", 2)
    pdim = 6 if model.dim == 3 else 3
    for _ in range(10):
        f = _factor(model.dim, nm, rng)
        v = _random_setup(rng, model.dim)
        A, b = f.linearize(v).jacobian()
        grad = _num_grad(f, v, [(X(0), pdim, kind), (L(0), ldim, "vec")])
        assert np.allclose(-A.T @ b, grad, rtol=1e-4, atol=1e-6 * max(1, np.abs(grad).max()))


# ------------------------------------------------------------------------------ densities
def test_gaussian_uniform_integrates_to_one():
    sigma, w, zmax = 0.4, 0.7, 20.0
    gu = noise.GaussianUniform(sigma, w, 1 / zmax)
    h = zmax / 2
    val, _ = integrate.quad(lambda r: float(gu.pdf(r)), -h, h, points=[0.0], limit=200)
    # inside [-h, h]: all of the uniform, all but the (negligible) Gaussian tail mass
    assert val == pytest.approx(1.0 - w * 2 * stats.norm.sf(h / sigma), abs=1e-9)


def test_scale_and_max_mixtures_integrate_to_one():
    sm = noise.ScaleMixture(0.3, [1.0, 4.0], [0.6, 0.4])
    assert integrate.quad(lambda r: float(sm.pdf(r)), -np.inf, np.inf)[0] == pytest.approx(1.0, abs=1e-9)
    mm = noise.MaxMixture(0.3, [1.0, 4.0], [0.6, 0.4])
    assert integrate.quad(lambda r: float(mm.pdf(r)), -40, 40, points=[0.0], limit=200)[0] == pytest.approx(1.0, abs=1e-7)
    mm2 = noise.MaxMixture([0.2, 0.5], [1.0, 6.0], [0.9, 0.1])
    x = np.linspace(-12, 12, 801)
    y = np.linspace(-30, 30, 801)
    XX, YY = np.meshgrid(x, y, indexing="ij")
    vals = mm2.pdf(np.stack([XX, YY], -1))
    val = integrate.simpson(integrate.simpson(vals, x=y, axis=1), x=x)
    assert val == pytest.approx(1.0, abs=1e-4)


def test_scale_mixture_rvs_ks():
    sm = noise.ScaleMixture(0.3, [1.0, 4.0], [0.6, 0.4])
    r = sm.rvs(20000, random_state=0)
    cdf = lambda x: 0.6 * stats.norm.cdf(x, 0, 0.3) + 0.4 * stats.norm.cdf(x, 0, 1.2)
    assert stats.kstest(r, cdf).pvalue > 1e-3


def test_em_recovers_gaussian_uniform():
    true = noise.GaussianUniform([0.05, 0.2], 0.7, 1.0 / 400.0)
    r = true.rvs(100_000, random_state=1)  # outliers uniform on a 20 x 20 square
    start = noise.GaussianUniform([0.2, 0.5], 0.5, 1.0 / 400.0)
    fit = start.fit(r)
    assert fit.w_inlier == pytest.approx(0.7, abs=0.01)
    assert np.allclose(fit.sigma, [0.05, 0.2], rtol=0.03)
    h = fit.loglik_history
    assert all(b >= a - 1e-6 * abs(a) for a, b in zip(h, h[1:]))


def test_em_max_mixture_finds_scales():
    rng = np.random.default_rng(2)
    r = np.concatenate([rng.normal(0, 0.1, 60000), rng.normal(0, 1.0, 40000)])
    fit = noise.MaxMixture(0.3, [1.0, 2.0], [0.5, 0.5]).fit(r)
    assert fit.sigma[0] == pytest.approx(0.1, rel=0.05)
    assert fit.sigma[0] * fit.scales[1] == pytest.approx(1.0, rel=0.05)
    assert fit.weights[0] == pytest.approx(0.6, abs=0.02)


# ------------------------------------------------------------------------------ beam
BEAM = BeamMixture(z_hit=0.7, z_short=0.15, z_max=0.05, z_rand=0.1, sigma_hit=0.2,
                   lambda_short=0.3, range_max=30.0)


@pytest.mark.parametrize("z", [3.0, 12.0, 0.3])
def test_beam_range_exact_whitening(z):
    br = noise.BeamRange(BEAM, z)
    c = np.linspace(max(z - 2.0, 0.01), z + 2.0, 57)
    L_ = -BEAM.logpdf(z, c)
    assert L_.min() >= br.l_min - 1e-9  # l_min really is the minimum
    for ci, li in zip(c, L_):
        e, de = br.whiten(ci)
        assert 0.5 * e * e == pytest.approx(li - br.l_min, abs=1e-10)
        if abs(ci - z) > 1e-3 and abs(ci - br.z_star) > 1e-3:  # away from the jump of p_short's support
            h = 1e-6
            num = (br.whiten(ci + h)[0] - br.whiten(ci - h)[0]) / (2 * h)
            assert de == pytest.approx(num, rel=1e-4, abs=1e-7)


def test_beam_robust_loses_the_sign_exact_factor_keeps_it():
    """Robust can only see |z* - z|: it gives a short (z < z*) and a long (z > z*) reading the
    same error; the exact factor gives them their true -log p difference."""
    z, d = 8.0, 0.5
    br = noise.BeamRange(BEAM, z)
    v_short, v_long = gtsam.Values(), gtsam.Values()
    for vv, lx in ((v_short, z + d), (v_long, z - d)):
        vv.insert(X(0), gtsam.Pose2())
        vv.insert(L(0), np.array([lx, 0.0]))
    f_rob = gtsam.RangeFactor2D(X(0), L(0), z, br.model())
    f_ex = landmark.beam_range_factor_2d(X(0), L(0), br)
    assert f_rob.error(v_short) == pytest.approx(f_rob.error(v_long), rel=1e-12)
    true_diff = float(-BEAM.logpdf(z, z + d) + BEAM.logpdf(z, z - d))
    assert abs(true_diff) > 0.05  # the asymmetry is real at this geometry
    assert f_ex.error(v_short) - f_ex.error(v_long) == pytest.approx(true_diff, abs=1e-10)
    # the Robust form is the symmetrised density
    s = d / BEAM.sigma_hit
    p_sym = 0.5 * float(BEAM.pdf(z, z + d) + BEAM.pdf(z, z - d))
    p_sym0 = float(BEAM.pdf(z, z))
    assert f_rob.error(v_short) == pytest.approx(math.log(p_sym0) - math.log(p_sym), rel=1e-10)
    h = 1e-6
    assert br.weight(s) == pytest.approx((br.loss(s + h) - br.loss(s - h)) / (2 * h) / s, rel=1e-5)


def test_beam_many_matches_single():
    zs = np.array([1.0, 5.0, 29.0])
    many = noise.BeamRange.many(BEAM, zs)
    for z, b in zip(zs, many):
        one = noise.BeamRange(BEAM, z)
        assert b.z_star == pytest.approx(one.z_star) and b.l_min == pytest.approx(one.l_min)


# ------------------------------------------------------------------------------ gtsam losses
@pytest.mark.parametrize("kind", ["gaussian", "huber", "cauchy", "dcs", "tukey", "geman_mcclure", "welsch"])
def test_robust_model_kinds(kind):
    m = noise.robust_model(kind, [0.1, 0.2])
    assert m.dim() == 2


# ------------------------------------------------------------------------------ bad input
def test_bad_parameters():
    with pytest.raises(ValueError, match="sigma"):
        noise.GaussianUniform(0.0, 0.9, 0.1)
    with pytest.raises(ValueError, match="sigma"):
        noise.GaussianUniform(float("nan"), 0.9, 0.1)
    with pytest.raises(ValueError, match="w_inlier"):
        noise.GaussianUniform(0.1, 1.5, 0.1)
    with pytest.raises(ValueError, match="w_inlier"):
        noise.GaussianUniform(0.1, 0.0, 0.1)
    with pytest.raises(ValueError, match="outlier_density"):
        noise.GaussianUniform(0.1, 0.9, 0.0)
    with pytest.raises(ValueError, match="dim"):
        noise.GaussianUniform([0.1, 0.2], 0.9, 0.1, dim=3)
    with pytest.raises(ValueError, match="weights"):
        noise.MaxMixture(0.1, [1, 2], [0.7, 0.7])
    with pytest.raises(ValueError, match="weights"):
        noise.MaxMixture(0.1, [1, 2], [0.7])
    with pytest.raises(ValueError, match="scales"):
        noise.ScaleMixture(0.1, [1, -2], [0.5, 0.5])
    with pytest.raises(ValueError, match="outlier_density"):
        noise.ScaleMixture(0.1, [1, 2], [0.5, 0.3])
    with pytest.raises(ValueError, match="kind"):
        noise.robust_model("lorentz", 0.1)
    with pytest.raises(ValueError, match="z"):
        noise.BeamRange(BEAM, 31.0)
    with pytest.raises(ValueError, match="residuals"):
        noise.GaussianUniform([0.1, 0.2], 0.9, 0.1).fit(np.zeros((5, 3)))
    with pytest.raises(ValueError, match="residuals"):
        noise.GaussianUniform(0.1, 0.9, 0.1).fit([np.nan, 1.0])


# ------------------------------------------------------------------------------ range-bearing mixture
BRM = noise.BearingRangeMixture(0.05, 0.2, w_hit=0.6, w_short=0.25, w_rand=0.15, range_max=15.0)


def test_bearing_range_mixture_integrates_to_one():
    """As a density of the reading (b, z) given the prediction (b*, z*): over (-pi, pi] x [0, z_max]."""
    zs = 6.0
    b = np.linspace(-math.pi, math.pi, 1201)
    # the range integral split at z* (the short component's support ends there)
    z1 = np.linspace(0.0, zs, 1201)
    z2 = np.linspace(zs, 15.0, 1201)
    tot = 0.0
    for z in (z1, z2):
        B_, Z = np.meshgrid(b, z, indexing="ij")
        p = np.exp(BRM.logpdf(B_.ravel(), (zs - Z).ravel(), Z.ravel())).reshape(B_.shape)
        tot += integrate.simpson(integrate.simpson(p, x=z, axis=1), x=b)
    # missing: the hit Gaussian's mass outside [0, z_max] (negligible) -> 1
    assert tot == pytest.approx(1.0, abs=2e-4)


def test_bearing_range_mixture_asymmetry_and_responsibilities():
    rb = np.zeros(2)
    rr = np.array([1.0, -1.0])          # z* - z: +1 = reading 1 m short, -1 = 1 m long
    z = np.array([5.0, 7.0])
    g = BRM.responsibilities(rb, rr, z)
    assert np.allclose(g.sum(axis=0), 1.0)
    assert g[1, 0] > 0.9 and g[1, 1] == 0.0   # short only when the reading is shorter than predicted
    lc = BRM.log_components(rb, rr, z)
    lp, gg = log_mixture(np.log(BRM.weights), lc)
    assert np.allclose(gg, g) and np.allclose(lp, BRM.logpdf(rb, rr, z))
    s = BRM.irls_sigmas(rb, rr, z)
    assert s[0, 0] == pytest.approx(0.05 / math.sqrt(g[0, 0] + g[1, 0]))
    assert s[0, 1] == pytest.approx(0.2 / math.sqrt(g[0, 0]))


def test_bearing_range_mixture_em_recovers_parameters():
    rng = np.random.default_rng(3)
    n = 100_000
    zs = rng.uniform(2, 14, n)                               # predicted ranges z*
    k = rng.choice(3, n, p=BRM.weights)
    b = rng.normal(0, 0.05, n)
    z = zs + rng.normal(0, 0.2, n)
    z = np.where(k == 1, rng.uniform(0, zs), z)
    b = np.where(k == 2, rng.uniform(-math.pi, math.pi, n), b)
    z = np.where(k == 2, rng.uniform(0, 15.0, n), z)
    start = noise.BearingRangeMixture(0.5, 1.0, 0.4, 0.3, 0.3, 15.0)
    fit = start.fit(b, zs - z, z, max_iter=500)
    assert np.allclose(fit.weights, BRM.weights, atol=0.01)
    assert fit.sigma_bearing == pytest.approx(0.05, rel=0.03)
    assert fit.sigma_range == pytest.approx(0.2, rel=0.03)
    with pytest.raises(ValueError, match="sum to 1"):
        noise.BearingRangeMixture(0.05, 0.2, 0.6, 0.6, 0.1, 15.0)
    with pytest.raises(ValueError, match="sigma_range"):
        noise.BearingRangeMixture(0.05, -0.2, 0.6, 0.3, 0.1, 15.0)
    with pytest.raises(ValueError, match="r_range"):
        BRM.logpdf(0.0, np.nan, 3.0)
