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
