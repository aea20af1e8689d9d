"""The one mixture computation shared by EM (E-step) and robust least squares (IRLS weight).

For a mixture p(z) = sum_k w_k p_k(z), the responsibility of component k is
    gamma_k(z) = w_k p_k(z) / p(z)                                   (Bayes' rule)
EM's E-step uses all gamma_k; a mixture noise model's IRLS weight is gamma_inlier / sigma^2
(the gradient of -log p w.r.t. the inlier residual is gamma_inlier * r / sigma^2).
"""
from __future__ import annotations

import numpy as np

from factors.validate import positive_scalar

LOG_TINY = -745.0  # log of the smallest positive double: components with zero density


def log_mixture(log_weights: np.ndarray, log_components: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """log p(z) = logsumexp_k(log w_k + log p_k(z)) and responsibilities gamma_k(z).

    ``log_weights`` has shape (K,) or broadcasts against ``log_components`` of shape (K, ...).
    Returns (log_p with shape ..., gamma with shape (K, ...)); gamma sums to 1 over axis 0.
    """
    lw = np.asarray(log_weights, dtype=float)
    lc = np.asarray(log_components, dtype=float)
    if lw.ndim == 1:
        lw = lw.reshape((-1,) + (1,) * (lc.ndim - 1))
    joint = lw + lc
    if joint.shape[0] == 2:
        return _log_mixture2(joint[0], joint[1])
    m = np.max(joint, axis=0)
    m_safe = np.where(np.isfinite(m), m, 0.0)
    e = np.exp(joint - m_safe)
    s = e.sum(axis=0)
    with np.errstate(divide="ignore"):
        log_p = np.log(s) + m_safe
    gamma = e / np.where(s > 0, s, 1.0)
    return log_p, gamma


def _log_mixture2(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two components (the common inlier/outlier case): log p = logaddexp(a, b), gamma_k = exp(a_k - log p)."""
    log_p = np.logaddexp(a, b)
    safe = np.where(np.isfinite(log_p), log_p, 0.0)
    g = np.exp(np.stack([a, b]) - safe)
    if not np.isfinite(log_p).all():
        g[:, ~np.isfinite(log_p)] = 0.0
    return log_p, g


def log_normal(r: np.ndarray, sigma: float | np.ndarray) -> np.ndarray:
    """log N(r; 0, sigma^2) = -r^2 / (2 sigma^2) - log(sqrt(2 pi) sigma)."""
    r = np.asarray(r, dtype=float)
    return -0.5 * (r / sigma) ** 2 - np.log(np.sqrt(2.0 * np.pi) * sigma)


def gaussian_uniform(r: np.ndarray, sigma: float, w_inlier: float, outlier_density: float
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian + uniform sum-mixture: p(r) = w N(r; 0, sigma^2) + (1 - w) u.

    Returns (log p(r), inlier responsibility gamma(r)). This is the end-point model of the
    likelihood field (Thrun et al. 2005, table 6.3: z_hit p_hit + z_rand / z_max) and the
    Gaussian-uniform mixture noise model of the landmark factors.
    """
    sigma = positive_scalar("sigma", sigma)
    outlier_density = positive_scalar("outlier_density", outlier_density)
    w_inlier = float(w_inlier)
    if not 0.0 <= w_inlier <= 1.0:  # also rejects NaN; outside [0, 1] log(w) was a silent NaN
        raise ValueError(f"w_inlier: mixture weight must be in [0, 1], got {w_inlier}")
    lw = np.log(np.array([w_inlier, 1.0 - w_inlier]) + 1e-300)
    r = np.asarray(r, dtype=float)
    lc = np.stack([log_normal(r, sigma), np.full(r.shape, np.log(outlier_density))])
    log_p, gamma = log_mixture(lw, lc)
    return log_p, gamma[0]
