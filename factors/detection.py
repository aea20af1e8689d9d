"""Landmark detection model with known correspondence (Thrun, Burgard & Fox 2005, table 6.4).

API
---
``wrap_angle(a)``: angles to (-pi, pi].
``Detection2D(sigma_range, sigma_bearing, sigma_signature=None)``
    ``.expected(pose, landmark[, signature])`` -> z_exp (..., 2 or 3): (range, bearing[, s])
        from poses (..., 3) = (x, y, theta) or gtsam.Pose2, landmarks (..., 2).
    ``.logpdf(z, z_exp)``, ``.pdf(z, z_exp)``, ``.rvs(z_exp, size=None, random_state=None)``
    ``.landmark_model_known_correspondence(z, pose, landmark[, signature])`` = table 6.4 (as a
        probability density, log-space: returns log q).
``Detection3D(sigma_range, sigma_azimuth, sigma_elevation)``: z = (range, azimuth, elevation)
    of a landmark in the sensor frame of a Pose3 (azimuth about z from x, elevation from the
    x-y plane); same methods, poses (..., 4, 4) homogeneous matrices or gtsam.Pose3.

The density (table 6.4: q = prob(r - r^, s_r) prob(phi - phi^, s_phi) prob(s - s^, s_s)),
made proper on its support:
- range: Gaussian N(r; r^, s_r^2) truncated to r >= 0 (normaliser Phi(r^/s_r), == 1 in double
  precision once r^ > 9 s_r);
- bearing / azimuth: the wrapped normal sum_k N(wrap(phi - phi^) + 2 pi k; 0, s^2) on (-pi, pi]
  (equal to the plain Gaussian of the wrapped residual to < 1e-200 relative for s <= 0.3 rad
  away from |residual| = pi);
- elevation: Gaussian truncated to [-pi/2, pi/2];
- signature: Gaussian (optional).
So -logpdf equals gtsam's Gaussian bearing-range factor error 0.5 (dr/s_r)^2 + 0.5 (dphi/s_phi)^2
up to a constant wherever those normalisers are constant; Detection3D likewise matches
factors.landmark.azimuth_elevation_range_factor_3d (both tested in tests/test_landmark_factors.py;
gtsam's own BearingRangeFactor3D uses a Unit3 tangent-plane bearing instead of az/el).
Wrap-image sums go through factors.mixture.log_mixture (equal weights).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import log_ndtr, ndtr, ndtri

from factors.mixture import log_mixture
from factors.validate import as_finite, positive_scalar

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
TWO_PI = 2.0 * math.pi


def wrap_angle(a):
    """Wrap angles to (-pi, pi] (pi maps to pi, -pi to pi)."""
    a = np.asarray(a, dtype=float)
    return math.pi - np.mod(math.pi - a, TWO_PI)


def _log_norm(r, sigma):
    return -0.5 * (r / sigma) ** 2 - math.log(sigma) - _LOG_SQRT_2PI


def _n_wraps(sigma: float) -> int:
    # images up to |k| <= K cover >= 12 sigma beyond the (-pi, pi] window
    return int(math.ceil(12.0 * sigma / TWO_PI)) + 1


def log_wrapped_normal(d, sigma: float):
    """log of the wrapped normal density of the angle residual d on (-pi, pi]."""
    d = wrap_angle(d)
    K = _n_wraps(sigma)
    ks = np.arange(-K, K + 1).reshape((-1,) + (1,) * d.ndim)
    lc = _log_norm(d[None] + TWO_PI * ks, sigma)
    return log_mixture(np.zeros(2 * K + 1), lc)[0]


def wrapped_normal_cdf(d, sigma: float):
    """P(D <= d) for D the wrapped-normal residual on (-pi, pi]."""
    d = np.asarray(d, dtype=float)
    K = _n_wraps(sigma)
    out = np.zeros(d.shape)
    for k in range(-K, K + 1):
        out += ndtr((d + TWO_PI * k) / sigma) - ndtr((-math.pi + TWO_PI * k) / sigma)
    return out


def _log_trunc_normal(x, mu, sigma, lo, hi):
    """log N(x; mu, sigma^2) truncated to [lo, hi] (-inf outside)."""
    a = (lo - mu) / sigma
    b = (hi - mu) / sigma
    lb = log_ndtr(b)
    with np.errstate(divide="ignore"):
        log_z = lb + np.log1p(-np.exp(log_ndtr(a) - lb))
    out = _log_norm(x - mu, sigma) - log_z
    return np.where((x >= lo) & (x <= hi), out, -np.inf)


def _sample_trunc_normal(rng, mu, sigma, lo, hi, shape):
    fa = ndtr((lo - mu) / sigma)
    fb = ndtr((hi - mu) / sigma)
    u = rng.random(shape)
    return np.clip(mu + sigma * ndtri(fa + u * (fb - fa)), lo, hi)


def _pose2_array(pose) -> np.ndarray:
    if hasattr(pose, "theta"):
        return np.array([pose.x(), pose.y(), pose.theta()])
    if isinstance(pose, (list, tuple)) and pose and hasattr(pose[0], "theta"):
        return np.array([[p.x(), p.y(), p.theta()] for p in pose])
    p = as_finite("pose", pose)
    if p.shape[-1:] != (3,):
        raise ValueError(f"pose: expected (..., 3) = (x, y, theta) or gtsam.Pose2, got shape {p.shape}")
    return p


def _pose3_array(pose) -> np.ndarray:
    if hasattr(pose, "matrix"):
        return np.asarray(pose.matrix())
    if isinstance(pose, (list, tuple)) and pose and hasattr(pose[0], "matrix"):
        return np.stack([p.matrix() for p in pose])
    p = as_finite("pose", pose)
    if p.shape[-2:] != (4, 4):
        raise ValueError(f"pose: expected (..., 4, 4) homogeneous matrices or gtsam.Pose3, got shape {p.shape}")
    return p


def _rvs_shape(z_exp: np.ndarray, size, ncol: int) -> tuple[int, ...]:
    if size is None:
        return z_exp.shape
    shape = (int(size),) if np.ndim(size) == 0 else tuple(int(s) for s in size)
    shape = shape + (ncol,)
    try:
        np.broadcast_shapes(shape, z_exp.shape)
    except ValueError:
        raise ValueError(f"size: {shape[:-1]} does not broadcast with z_exp of shape {z_exp.shape}") from None
    return shape


@dataclass(frozen=True)
class Detection2D:
    """Range-bearing(-signature) landmark detection density (Thrun et al. table 6.4), 2D."""

    sigma_range: float
    sigma_bearing: float
    sigma_signature: float | None = None

    def __post_init__(self) -> None:
        positive_scalar("sigma_range", self.sigma_range)
        positive_scalar("sigma_bearing", self.sigma_bearing)
        if self.sigma_signature is not None:
            positive_scalar("sigma_signature", self.sigma_signature)

    @property
    def ncol(self) -> int:
        """Columns of a reading: (range, bearing) or (range, bearing, signature)."""
        return 2 if self.sigma_signature is None else 3

    def expected(self, pose, landmark, signature=None) -> np.ndarray:
        """(r^, phi^[, s^]) = (|m - x|, atan2(m_y - y, m_x - x) - theta[, s_j]) (table 6.4, lines 2-3)."""
        p = _pose2_array(pose)
        m = as_finite("landmark", landmark)
        if m.shape[-1:] != (2,):
            raise ValueError(f"landmark: expected (..., 2), got shape {m.shape}")
        dx = m[..., 0] - p[..., 0]
        dy = m[..., 1] - p[..., 1]
        r = np.hypot(dx, dy)
        phi = wrap_angle(np.arctan2(dy, dx) - p[..., 2])
        cols = [r, phi]
        if self.sigma_signature is not None:
            if signature is None:
                raise ValueError("signature: required when sigma_signature is set")
            cols.append(np.broadcast_to(as_finite("signature", signature), r.shape))
        return np.stack(cols, axis=-1)

    def _check(self, z, z_exp):
        z = as_finite("z", z)
        c = as_finite("z_exp", z_exp)
        for name, a in (("z", z), ("z_exp", c)):
            if a.shape[-1:] != (self.ncol,):
                raise ValueError(f"{name}: expected (..., {self.ncol}) columns (range, bearing"
                                 f"{', signature' if self.ncol == 3 else ''}), got shape {a.shape}")
        if (c[..., 0] < 0).any():
            raise ValueError("z_exp: negative expected range")
        try:
            np.broadcast_shapes(z.shape, c.shape)
        except ValueError:
            raise ValueError(f"z and z_exp: shapes {z.shape} and {c.shape} do not broadcast") from None
        return z, c

    def logpdf(self, z, z_exp) -> np.ndarray:
        """log q of table 6.4: truncated-normal range x wrapped-normal bearing (x normal signature)."""
        z, c = self._check(z, z_exp)
        out = _log_trunc_normal(z[..., 0], c[..., 0], self.sigma_range, 0.0, np.inf)
        out = out + log_wrapped_normal(z[..., 1] - c[..., 1], self.sigma_bearing)
        if self.sigma_signature is not None:
            out = out + _log_norm(z[..., 2] - c[..., 2], self.sigma_signature)
        return out

    def pdf(self, z, z_exp) -> np.ndarray:
        """p(z | z_exp) = exp(logpdf)."""
        return np.exp(self.logpdf(z, z_exp))

    def landmark_model_known_correspondence(self, z, pose, landmark, signature=None) -> np.ndarray:
        """Thrun et al. table 6.4 in log space: log q = logpdf(z, expected(pose, landmark))."""
        return self.logpdf(z, self.expected(pose, landmark, signature))

    def rvs(self, z_exp, size=None, random_state=None) -> np.ndarray:
        """Sample detections z ~ q(. | z_exp); bearings wrapped to (-pi, pi]."""
        c = as_finite("z_exp", z_exp)
        if c.shape[-1:] != (self.ncol,):
            raise ValueError(f"z_exp: expected (..., {self.ncol}) columns, got shape {c.shape}")
        rng = np.random.default_rng(random_state)
        shape = _rvs_shape(c, size, self.ncol)
        c = np.broadcast_to(c, shape)
        out = np.empty(shape)
        out[..., 0] = _sample_trunc_normal(rng, c[..., 0], self.sigma_range, 0.0, np.inf, shape[:-1])
        out[..., 1] = wrap_angle(c[..., 1] + self.sigma_bearing * rng.standard_normal(shape[:-1]))
        if self.sigma_signature is not None:
            out[..., 2] = c[..., 2] + self.sigma_signature * rng.standard_normal(shape[:-1])
        return out


@dataclass(frozen=True)
class Detection3D:
    """Range-azimuth-elevation detection density, the 3D variant of table 6.4.

    Azimuth: wrapped normal on (-pi, pi]; elevation: normal truncated to [-pi/2, pi/2]; range:
    normal truncated to r >= 0. A density in (r, az, el) coordinates (integrates to 1 over
    [0, inf) x (-pi, pi] x [-pi/2, pi/2])."""

    sigma_range: float
    sigma_azimuth: float
    sigma_elevation: float

    def __post_init__(self) -> None:
        positive_scalar("sigma_range", self.sigma_range)
        positive_scalar("sigma_azimuth", self.sigma_azimuth)
        positive_scalar("sigma_elevation", self.sigma_elevation)

    def expected(self, pose, landmark) -> np.ndarray:
        """(r^, az^, el^) of landmark m in the frame of pose T: q = R^T (m - t)."""
        T = _pose3_array(pose)
        m = as_finite("landmark", landmark)
        if m.shape[-1:] != (3,):
            raise ValueError(f"landmark: expected (..., 3), got shape {m.shape}")
        R = T[..., :3, :3]
        t = T[..., :3, 3]
        q = np.einsum("...ji,...j->...i", R, m - t)
        r = np.linalg.norm(q, axis=-1)
        if (r == 0).any():
            raise ValueError("landmark: coincides with the sensor position (bearing undefined)")
        az = np.arctan2(q[..., 1], q[..., 0])
        el = np.arctan2(q[..., 2], np.hypot(q[..., 0], q[..., 1]))
        return np.stack([r, az, el], axis=-1)

    def _check(self, z, z_exp):
        z = as_finite("z", z)
        c = as_finite("z_exp", z_exp)
        for name, a in (("z", z), ("z_exp", c)):
            if a.shape[-1:] != (3,):
                raise ValueError(f"{name}: expected (..., 3) columns (range, azimuth, elevation), got shape {a.shape}")
        if (c[..., 0] < 0).any():
            raise ValueError("z_exp: negative expected range")
        if (np.abs(c[..., 2]) > math.pi / 2).any():
            raise ValueError("z_exp: elevation outside [-pi/2, pi/2]")
        return z, c

    def logpdf(self, z, z_exp) -> np.ndarray:
        """log p(z | z_exp) of readings (range, azimuth, elevation): range normal truncated to
        r >= 0, azimuth wrapped normal, elevation normal truncated to [-pi/2, pi/2]."""
        z, c = self._check(z, z_exp)
        out = _log_trunc_normal(z[..., 0], c[..., 0], self.sigma_range, 0.0, np.inf)
        out = out + log_wrapped_normal(z[..., 1] - c[..., 1], self.sigma_azimuth)
        out = out + _log_trunc_normal(z[..., 2], c[..., 2], self.sigma_elevation, -math.pi / 2, math.pi / 2)
        return out

    def pdf(self, z, z_exp) -> np.ndarray:
        """p(z | z_exp) = exp(logpdf)."""
        return np.exp(self.logpdf(z, z_exp))

    def landmark_model_known_correspondence(self, z, pose, landmark) -> np.ndarray:
        """log p(z | x, m) of readings z of a landmark at ``landmark`` from ``pose`` (table 6.4)."""
        return self.logpdf(z, self.expected(pose, landmark))

    def rvs(self, z_exp, size=None, random_state=None) -> np.ndarray:
        """Readings (range, azimuth, elevation) sampled from the density around z_exp."""
        c = as_finite("z_exp", z_exp)
        if c.shape[-1:] != (3,):
            raise ValueError(f"z_exp: expected (..., 3) columns, got shape {c.shape}")
        rng = np.random.default_rng(random_state)
        shape = _rvs_shape(c, size, 3)
        c = np.broadcast_to(c, shape)
        out = np.empty(shape)
        out[..., 0] = _sample_trunc_normal(rng, c[..., 0], self.sigma_range, 0.0, np.inf, shape[:-1])
        out[..., 1] = wrap_angle(c[..., 1] + self.sigma_azimuth * rng.standard_normal(shape[:-1]))
        out[..., 2] = _sample_trunc_normal(rng, c[..., 2], self.sigma_elevation, -math.pi / 2,
                                           math.pi / 2, shape[:-1])
        return out
