"""Beam mixture (Thrun et al. table 6.1) and its EM learning (table 6.2)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import stats
from scipy.integrate import quad

from factors.beam import BeamMixture, scan_loglik
from factors.mixture import log_mixture


def random_model(rng, R=None) -> BeamMixture:
    w = rng.dirichlet(np.ones(4))
    R = float(rng.uniform(2.0, 30.0)) if R is None else R
    return BeamMixture(*w, sigma_hit=float(rng.uniform(0.02, 1.0)),
                       lambda_short=float(rng.uniform(0.05, 3.0)), range_max=R,
                       max_width=float(rng.uniform(0.01, 0.2)))


def _integrate(f, R, c, w):
    pts = sorted({p for p in (c, R - w) if 0 < p < R})
    return quad(f, 0.0, R, points=pts or None, limit=400, epsabs=1e-11, epsrel=1e-10)[0]


@pytest.mark.parametrize("seed", range(6))
def test_components_and_mixture_integrate_to_one(seed):
    rng = np.random.default_rng(seed)
    m = random_model(rng)
    R, w = m.range_max, m.max_width
    for c in (float(rng.uniform(0.01, R)), 0.5 * m.sigma_hit, R, R - 0.3 * w, 0.0):
        for k in range(4):
            if k == 1 and c == 0:
                continue  # p_short has no support at z* = 0 (mixture renormalised instead)
            total = _integrate(lambda z: np.exp(m.component_logpdf(z, c)[k]), R, c, w)
            assert total == pytest.approx(1.0, abs=1e-6), (k, c)
        assert _integrate(lambda z: m.pdf(z, c), R, c, w) == pytest.approx(1.0, abs=1e-6), c


def test_logpdf_matches_textbook_formula():
    m = BeamMixture(0.6, 0.2, 0.1, 0.1, sigma_hit=0.3, lambda_short=0.7, range_max=8.0, max_width=0.1)
    z, c = 2.5, 3.0
    eta = 1.0 / (stats.norm.cdf(8.0, c, 0.3) - stats.norm.cdf(0.0, c, 0.3))
    p = (0.6 * eta * stats.norm.pdf(z, c, 0.3)
         + 0.2 * 0.7 * np.exp(-0.7 * z) / (1 - np.exp(-0.7 * c)) + 0.1 / 8.0)
    assert m.pdf(z, c) == pytest.approx(p, rel=1e-12)
    assert m.pdf(7.95, c) == pytest.approx(0.6 * eta * stats.norm.pdf(7.95, c, 0.3) + 0.1 / 0.1 + 0.1 / 8,
                                           rel=1e-12)


def test_responsibilities_are_log_mixture_and_sum_to_one():
    rng = np.random.default_rng(1)
    m = random_model(rng, R=10.0)
    c = rng.uniform(0.0, 10.0, 500)
    z = m.rvs(c, random_state=2)
    g = m.responsibilities(z, c)
    assert g.shape == (4, 500)
    np.testing.assert_allclose(g.sum(axis=0), 1.0, atol=1e-12)
    lp, g2 = log_mixture(m.log_weights, m.component_logpdf(z, c))
    np.testing.assert_allclose(g, g2)


@pytest.mark.parametrize("seed", range(5))
def test_grad_matches_numerical_derivative(seed):
    rng = np.random.default_rng(seed)
    m = random_model(rng)
    R = m.range_max
    c = rng.uniform(0.05, R, 200)
    z = m.rvs(c, random_state=seed)
    # stay away from the jumps of p_short (z = z*) and p_max (z = R - width)
    h = 1e-6 * R
    keep = (np.abs(z - c) > 10 * h) & (np.abs(z - (R - m.max_width)) > 10 * h) & (c > 10 * h)
    z, c = z[keep], c[keep]
    lp, grad = m.logpdf_and_grad(z, c)
    np.testing.assert_allclose(lp, m.logpdf(z, c))
    num = (m.logpdf(z, c + h) - m.logpdf(z, c - h)) / (2 * h)
    np.testing.assert_allclose(grad, num, rtol=1e-5, atol=1e-6 * (1 + np.abs(num).max()))


@pytest.mark.parametrize("c", [0.0, 0.4, 3.7, 9.99, 10.0])
def test_rvs_matches_cdf_ks(c):
    m = BeamMixture(0.55, 0.2, 0.1, 0.15, sigma_hit=0.4, lambda_short=0.8, range_max=10.0, max_width=0.2)
    z = m.rvs(c, size=20_000, random_state=7)
    assert z.min() >= 0 and z.max() <= 10.0
    res = stats.kstest(z, lambda v: m.cdf(v, c))
    assert res.pvalue > 1e-3, res
    # cdf is the integral of pdf
    if c > 0:
        assert m.cdf(6.0, c) == pytest.approx(_integrate(lambda v: m.pdf(v, c) * (v <= 6.0), 10.0, c, 0.2)
                                              , abs=1e-5)


def test_rvs_broadcast_shapes_and_seed():
    m = BeamMixture(0.7, 0.1, 0.1, 0.1, sigma_hit=0.1, lambda_short=1.0, range_max=5.0)
    c = np.linspace(0.5, 5, 7)
    assert m.rvs(c).shape == (7,)
    assert m.rvs(c, size=(3, 7)).shape == (3, 7)
    np.testing.assert_array_equal(m.rvs(c, random_state=3), m.rvs(c, random_state=3))
    with pytest.raises(ValueError, match="size"):
        m.rvs(c, size=5)


def _simulate(true: BeamMixture, n: int, rng, lo=0.5):
    R = true.range_max
    c = rng.uniform(lo, R, n)
    c[: n // 20] = R  # beams that see nothing: z* = range_max
    return true.rvs(c, random_state=rng), c


def _assert_recovers(fit: BeamMixture, true: BeamMixture):
    for k in ("z_hit", "z_short", "z_max", "z_rand"):
        assert abs(getattr(fit, k) - getattr(true, k)) < 0.01, (k, getattr(fit, k), getattr(true, k))
    assert fit.sigma_hit == pytest.approx(true.sigma_hit, rel=0.05)
    assert fit.lambda_short == pytest.approx(true.lambda_short, rel=0.05)


def test_em_recovers_truth_100k():
    true = BeamMixture(0.75, 0.15, 0.05, 0.05, sigma_hit=0.1, lambda_short=1.0, range_max=10.0)
    z, c = _simulate(true, 100_000, np.random.default_rng(11))
    res = BeamMixture.fit(z, c, 10.0)
    assert res.converged and res.n_iter < 200
    _assert_recovers(res.model, true)
    h = np.array(res.loglik_history)
    assert res.loglik == h[-1] and len(h) <= res.n_iter + 1
    assert np.all(np.diff(h) > -1e-6 * abs(h[-1]))  # EM never decreases the likelihood
    # the fit is at least as likely as the truth (it is the maximum-likelihood estimate)
    assert res.loglik >= true.logpdf(z, c).sum() - 1e-6 * abs(res.loglik)
    assert res.loglik == pytest.approx(res.model.logpdf(z, c).sum(), rel=1e-9)


def test_em_recovers_truth_under_heavy_truncation():
    """Broad hit Gaussian near z* = 0 and z* = R: the truncation normalisers matter here."""
    true = BeamMixture(0.7, 0.15, 0.05, 0.1, sigma_hit=0.3, lambda_short=2.0, range_max=3.0)
    z, c = _simulate(true, 100_000, np.random.default_rng(5), lo=0.05)
    fit = BeamMixture.fit(z, c, 3.0).model
    _assert_recovers(fit, true)
    # the textbook closed forms (no normalisers) are visibly biased on the same data
    g = true.responsibilities(z, c)
    sigma_textbook = np.sqrt((g[0] * (z - c) ** 2).sum() / g[0].sum())
    assert abs(sigma_textbook / 0.3 - 1) > abs(fit.sigma_hit / 0.3 - 1)


def test_em_groups():
    rng = np.random.default_rng(3)
    a = BeamMixture(0.75, 0.15, 0.05, 0.05, sigma_hit=0.1, lambda_short=1.0, range_max=10.0)
    b = BeamMixture(0.6, 0.1, 0.1, 0.2, sigma_hit=0.25, lambda_short=0.6, range_max=10.0)
    za, ca = _simulate(a, 100_000, rng)
    zb, cb = _simulate(b, 100_000, rng)
    z, c = np.r_[za, zb], np.r_[ca, cb]
    groups = np.array(["steep"] * za.size + ["flat"] * zb.size)
    perm = rng.permutation(z.size)
    res = BeamMixture.fit(z[perm], c[perm], 10.0, groups=groups[perm], tol=1e-9)
    assert set(res.model) == {"steep", "flat"}
    _assert_recovers(res.model["steep"], a)
    _assert_recovers(res.model["flat"], b)
    # one joint EM over the groups == separate EMs per group
    sa, sb = BeamMixture.fit(za, ca, 10.0, tol=1e-9), BeamMixture.fit(zb, cb, 10.0, tol=1e-9)
    for k, v in sb.model.params().items():
        assert res.model["flat"].params()[k] == pytest.approx(v, rel=1e-3, abs=1e-4), k
    assert res.loglik == pytest.approx(sa.loglik + sb.loglik, rel=1e-8)


def test_em_init_and_max_iter():
    true = BeamMixture(0.75, 0.15, 0.05, 0.05, sigma_hit=0.1, lambda_short=1.0, range_max=10.0)
    z, c = _simulate(true, 20_000, np.random.default_rng(2))
    res = BeamMixture.fit(z, c, 10.0, init=true, max_iter=3, tol=1e-12)
    assert res.n_iter == 3 and not res.converged
    plain = BeamMixture.fit(z, c, 10.0, accelerate=False, tol=1e-10, max_iter=2000)
    fast = BeamMixture.fit(z, c, 10.0, tol=1e-10)
    assert fast.n_iter < plain.n_iter  # SQUAREM needs fewer E-steps to the same optimum
    assert fast.loglik == pytest.approx(plain.loglik, abs=1e-3)


def test_scan_loglik_subsample_and_tempering():
    m = BeamMixture(0.75, 0.15, 0.05, 0.05, sigma_hit=0.1, lambda_short=1.0, range_max=10.0)
    rng = np.random.default_rng(0)
    c = rng.uniform(1, 10, 360)
    z = m.rvs(c, random_state=1)
    full = m.logpdf(z, c).sum()
    assert scan_loglik(m, z, c) == pytest.approx(full)
    assert scan_loglik(m, z, c, subsample=3, alpha=0.5) == pytest.approx(0.5 * m.logpdf(z[::3], c[::3]).sum())
    particles = np.stack([c, c + 0.5])
    out = scan_loglik(m, z, particles)
    assert out.shape == (2,) and out[0] == pytest.approx(full) and out[0] > out[1]
    for bad in (dict(alpha=0.0), dict(alpha=1.5), dict(subsample=0), dict(subsample=1.5)):
        with pytest.raises(ValueError, match=next(iter(bad))):
            scan_loglik(m, z, c, **bad)
    with pytest.raises(ValueError, match="mismatched lengths"):
        scan_loglik(m, z, c[:-1])


def test_bad_inputs_raise():
    m = BeamMixture(0.7, 0.1, 0.1, 0.1, sigma_hit=0.1, lambda_short=1.0, range_max=5.0)
    with pytest.raises(ValueError, match="z: non-finite"):
        m.logpdf(np.nan, 1.0)
    with pytest.raises(ValueError, match="z_exp: non-finite"):
        m.pdf(1.0, np.inf)
    with pytest.raises(ValueError, match="z: negative"):
        m.logpdf(-0.1, 1.0)
    with pytest.raises(ValueError, match="z: value 6.0 .* exceeds range_max"):
        m.logpdf([1.0, 6.0], 1.0)
    with pytest.raises(ValueError, match="z_exp: negative"):
        m.rvs(-1.0)
    with pytest.raises(ValueError, match="do not broadcast"):
        m.logpdf(np.ones(3), np.ones(4))
    with pytest.raises(ValueError, match="must sum to 1"):
        BeamMixture(0.7, 0.1, 0.1, 0.2, sigma_hit=0.1, lambda_short=1.0, range_max=5.0)
    with pytest.raises(ValueError, match="z_short"):
        BeamMixture(0.5, -0.1, 0.3, 0.3, sigma_hit=0.1, lambda_short=1.0, range_max=5.0)
    with pytest.raises(ValueError, match="sigma_hit"):
        BeamMixture(0.7, 0.1, 0.1, 0.1, sigma_hit=0.0, lambda_short=1.0, range_max=5.0)
    with pytest.raises(ValueError, match="max_width"):
        BeamMixture(0.7, 0.1, 0.1, 0.1, sigma_hit=0.1, lambda_short=1.0, range_max=5.0, max_width=6.0)
    fit = BeamMixture.fit
    with pytest.raises(ValueError, match="mismatched lengths"):
        fit(np.ones(5), np.ones(4), 5.0)
    with pytest.raises(ValueError, match="z: is empty"):
        fit([], [], 5.0)
    with pytest.raises(ValueError, match="z: non-finite"):
        fit([1.0, np.nan], [1.0, 1.0], 5.0)
    with pytest.raises(ValueError, match="z_exp: negative"):
        fit([1.0, 1.0], [1.0, -1.0], 5.0)
    with pytest.raises(ValueError, match="exceeds range_max"):
        fit([1.0, 7.0], [1.0, 1.0], 5.0)
    with pytest.raises(ValueError, match="range_max"):
        fit([1.0], [1.0], 0.0)
    with pytest.raises(ValueError, match="groups"):
        fit([1.0, 2.0], [1.0, 2.0], 5.0, groups=[0])
    with pytest.raises(ValueError, match="must sum to 1"):
        fit([1.0, 2.5], [1.0, 2.0], 5.0, init=dict(z_hit=0.5, z_short=0.1, z_max=0.1, z_rand=0.1,
                                                   sigma_hit=0.1, lambda_short=1.0))
