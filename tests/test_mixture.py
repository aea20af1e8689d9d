"""factors.mixture: the one responsibilities computation (EM E-step == IRLS weight)."""
import numpy as np
import pytest
from scipy.special import logsumexp

from factors.mixture import gaussian_uniform, log_mixture, log_normal


@pytest.mark.parametrize("K", [2, 3, 4])
def test_log_mixture_matches_logsumexp(K):
    rng = np.random.default_rng(K)
    w = rng.dirichlet(np.ones(K))
    lc = rng.normal(scale=30.0, size=(K, 500))
    lc[0, :5] = -np.inf  # a component with zero density
    log_p, gamma = log_mixture(np.log(w), lc)
    ref = logsumexp(np.log(w)[:, None] + lc, axis=0)
    np.testing.assert_allclose(log_p, ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(gamma.sum(axis=0), 1.0, atol=1e-12)
    np.testing.assert_allclose(gamma, np.exp(np.log(w)[:, None] + lc - ref), atol=1e-12)


def test_all_components_zero_density_gives_minus_inf_not_nan():
    log_p, gamma = log_mixture(np.log([0.5, 0.5]), np.full((2, 3), -np.inf))
    assert np.all(np.isneginf(log_p)) and not np.isnan(gamma).any()


def test_gaussian_uniform_is_the_textbook_mixture():
    r = np.linspace(-3, 3, 101)
    log_p, g = gaussian_uniform(r, 0.5, 0.8, 0.1)
    p_in = 0.8 * np.exp(log_normal(r, 0.5))
    np.testing.assert_allclose(np.exp(log_p), p_in + 0.2 * 0.1, rtol=1e-12)
    np.testing.assert_allclose(g, p_in / (p_in + 0.02), rtol=1e-9, atol=1e-15)


def test_gaussian_uniform_bad_parameters_raise_named_errors():
    # each of these gave a silent NaN (divide by zero, log of a negative weight)
    with pytest.raises(ValueError, match="sigma"):
        gaussian_uniform(np.ones(3), 0.0, 0.8, 0.1)
    with pytest.raises(ValueError, match="w_inlier"):
        gaussian_uniform(np.ones(3), 0.5, 1.5, 0.1)
    with pytest.raises(ValueError, match="w_inlier"):
        gaussian_uniform(np.ones(3), 0.5, float("nan"), 0.1)
    with pytest.raises(ValueError, match="outlier_density"):
        gaussian_uniform(np.ones(3), 0.5, 0.8, -0.1)


from hypothesis import given, settings, strategies as st  # noqa: E402
from hypothesis.extra.numpy import arrays  # noqa: E402


@settings(max_examples=200, deadline=None)
@given(st.integers(2, 5).flatmap(lambda K: st.tuples(
    arrays(float, K, elements=st.floats(0.01, 1.0)),
    arrays(float, (K, 7), elements=st.floats(-700.0, 50.0)))))
def test_log_mixture_property(args):
    """For any weights and component log-densities: log p == logsumexp, gamma >= 0 sums to 1."""
    w, lc = args
    w = w / w.sum()
    log_p, gamma = log_mixture(np.log(w), lc)
    np.testing.assert_allclose(log_p, logsumexp(np.log(w)[:, None] + lc, axis=0), rtol=1e-10, atol=1e-10)
    assert np.all(gamma >= 0) and np.allclose(gamma.sum(axis=0), 1.0)


@settings(max_examples=100, deadline=None)
@given(st.floats(0.01, 5.0), st.floats(0.01, 0.99), st.floats(1e-3, 1.0),
       arrays(float, 9, elements=st.floats(-50.0, 50.0)))
def test_gaussian_uniform_responsibility_is_bayes(sigma, w, u, r):
    """gamma_inlier(r) = w N(r) / (w N(r) + (1 - w) u) for any parameters (Bayes' rule)."""
    log_p, g = gaussian_uniform(r, sigma, w, u)
    p_in = w * np.exp(log_normal(r, sigma))
    np.testing.assert_allclose(np.exp(log_p), p_in + (1 - w) * u, rtol=1e-9)
    np.testing.assert_allclose(g, p_in / (p_in + (1 - w) * u), rtol=1e-7, atol=1e-300)
