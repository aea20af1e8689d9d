"""factors.detection: table 6.4 densities integrate to 1, samples match, angles wrap."""
from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest
from scipy import integrate, stats

from factors.detection import (Detection2D, Detection3D, log_wrapped_normal, wrap_angle,
                               wrapped_normal_cdf)


def test_wrap_angle():
    assert wrap_angle(math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)
    assert wrap_angle(0.0) == 0.0
    a = np.random.default_rng(0).uniform(-50, 50, 1000)
    w = wrap_angle(a)
    assert np.all(w > -math.pi) and np.all(w <= math.pi)
    assert np.allclose(np.cos(w), np.cos(a)) and np.allclose(np.sin(w), np.sin(a))


@pytest.mark.parametrize("sigma", [0.05, 0.7, 2.5])
def test_wrapped_normal_integrates_to_one(sigma):
    val, _ = integrate.quad(lambda d: math.exp(float(log_wrapped_normal(d, sigma))), -math.pi, math.pi,
                            limit=200, points=[0.0])
    assert val == pytest.approx(1.0, abs=1e-8)
    assert float(wrapped_normal_cdf(math.pi, sigma)) == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("seed", range(3))
def test_detection2d_integrates_to_one(seed):
    rng = np.random.default_rng(seed)
    sr, sb = rng.uniform(0.05, 1.5), rng.uniform(0.05, 2.0)
    rhat = rng.uniform(0.0, 3.0)  # near 0: the range truncation matters
    phat = rng.uniform(-math.pi, math.pi)
    det = Detection2D(sr, sb)
    f = lambda phi, r: float(det.pdf(np.array([r, phi]), np.array([rhat, phat])))
    val, _ = integrate.dblquad(f, 0.0, rhat + 12 * sr, -math.pi, math.pi, epsabs=1e-9)
    assert val == pytest.approx(1.0, abs=1e-6)


def _grid_integral(pdf, axes) -> float:
    """Simpson's rule of a vectorised pdf over a product grid."""
    mesh = np.meshgrid(*axes, indexing="ij")
    vals = pdf(np.stack(mesh, axis=-1))
    for ax in reversed(axes):
        vals = integrate.simpson(vals, x=ax, axis=-1)
    return float(vals)


def test_detection2d_signature_integrates_to_one():
    det = Detection2D(0.3, 0.4, sigma_signature=0.5)
    c = np.array([2.0, 3.0, 1.0])
    axes = [np.linspace(0, 6, 97), np.linspace(-math.pi, math.pi, 97), np.linspace(-5, 7, 97)]
    assert _grid_integral(lambda z: det.pdf(z, c), axes) == pytest.approx(1.0, abs=1e-6)


def test_detection3d_integrates_to_one():
    det = Detection3D(0.4, 0.6, 0.5)
    c = np.array([1.0, 3.0, 1.2])  # elevation near pi/2 and range near 0: truncation matters
    axes = [np.linspace(0, 6, 97), np.linspace(-math.pi, math.pi, 97),
            np.linspace(-math.pi / 2, math.pi / 2, 97)]
    assert _grid_integral(lambda z: det.pdf(z, c), axes) == pytest.approx(1.0, abs=1e-6)


def test_detection2d_ks():
    det = Detection2D(0.3, 0.8)
    c = np.array([0.5, 3.0])  # range truncated at 0, bearing wraps across pi
    z = det.rvs(c, size=20000, random_state=1)
    assert np.all(z[:, 0] >= 0) and np.all(z[:, 1] > -math.pi) and np.all(z[:, 1] <= math.pi)
    tn = stats.truncnorm(-c[0] / 0.3, np.inf, loc=c[0], scale=0.3)
    assert stats.kstest(z[:, 0], tn.cdf).pvalue > 1e-3
    d = wrap_angle(z[:, 1] - c[1])
    assert stats.kstest(d, lambda x: wrapped_normal_cdf(x, 0.8)).pvalue > 1e-3


def test_detection3d_ks():
    det = Detection3D(0.2, 0.5, 0.3)
    c = np.array([4.0, -3.0, 1.3])
    z = det.rvs(c, size=20000, random_state=2)
    assert np.all(np.abs(z[:, 2]) <= math.pi / 2)
    lo, hi = (-math.pi / 2 - 1.3) / 0.3, (math.pi / 2 - 1.3) / 0.3
    assert stats.kstest(z[:, 2], stats.truncnorm(lo, hi, loc=1.3, scale=0.3).cdf).pvalue > 1e-3
    d = wrap_angle(z[:, 1] - c[1])
    assert stats.kstest(d, lambda x: wrapped_normal_cdf(x, 0.5)).pvalue > 1e-3


def test_expected_matches_gtsam():
    rng = np.random.default_rng(3)
    det2 = Detection2D(0.1, 0.05)
    det3 = Detection3D(0.1, 0.05, 0.05)
    for _ in range(20):
        p = gtsam.Pose2(*rng.uniform([-5, -5, -4], [5, 5, 4]))
        m = rng.uniform(-10, 10, 2)
        r, b = det2.expected(p, m)
        assert r == pytest.approx(p.range(m))
        assert b == pytest.approx(p.bearing(m).theta())
        P = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 1, 3)), rng.normal(0, 3, 3))
        m3 = rng.normal(0, 5, 3)
        r3, az, el = det3.expected(P, m3)
        q = P.transformTo(m3)
        assert r3 == pytest.approx(P.range(m3))
        assert az == pytest.approx(math.atan2(q[1], q[0]))
        assert el == pytest.approx(math.asin(q[2] / np.linalg.norm(q)))
    # vectorised over poses
    P = rng.uniform(-3, 3, (7, 3))
    M = rng.uniform(-3, 3, (7, 2))
    E = det2.expected(P, M)
    for i in range(7):
        assert np.allclose(E[i], det2.expected(gtsam.Pose2(*P[i]), M[i]))


def test_logpdf_wrapping_is_periodic():
    det = Detection2D(0.2, 0.3)
    z = np.array([2.0, math.pi - 0.05])
    c = np.array([2.1, -math.pi + 0.05])
    # the bearing residual is 0.1 rad across the cut, not 2 pi - 0.1
    expect = (stats.norm.logpdf(2.0, 2.1, 0.2) + stats.norm.logpdf(-0.1, 0, 0.3))
    assert float(det.logpdf(z, c)) == pytest.approx(expect, abs=1e-9)
    assert float(det.logpdf(z + [0, 2 * math.pi], c)) == pytest.approx(expect, abs=1e-9)


def test_table_6_4():
    det = Detection2D(0.2, 0.1, sigma_signature=0.5)
    pose = np.array([1.0, 2.0, 0.3])
    m = np.array([4.0, 6.0])
    rhat = 5.0
    phat = math.atan2(4, 3) - 0.3
    z = np.array([5.1, phat - 0.02, 2.5])
    q = (stats.norm.pdf(5.1 - rhat, 0, 0.2) * stats.norm.pdf(-0.02, 0, 0.1)
         * stats.norm.pdf(2.5 - 2.0, 0, 0.5))
    assert math.exp(det.landmark_model_known_correspondence(z, pose, m, signature=2.0)) == pytest.approx(q, rel=1e-9)


def test_bad_inputs():
    with pytest.raises(ValueError, match="sigma_range"):
        Detection2D(0.0, 0.1)
    with pytest.raises(ValueError, match="sigma_bearing"):
        Detection2D(0.1, float("nan"))
    det = Detection2D(0.1, 0.1)
    with pytest.raises(ValueError, match="z:"):
        det.logpdf(np.array([1.0, np.nan]), np.array([1.0, 0.0]))
    with pytest.raises(ValueError, match="columns"):
        det.logpdf(np.array([1.0, 0.0, 1.0]), np.array([1.0, 0.0]))
    with pytest.raises(ValueError, match="pose"):
        det.expected(np.zeros(2), np.zeros(2))
    with pytest.raises(ValueError, match="signature"):
        Detection2D(0.1, 0.1, 0.1).expected(np.zeros(3), np.ones(2))
    with pytest.raises(ValueError, match="landmark"):
        Detection3D(0.1, 0.1, 0.1).expected(np.eye(4), np.zeros(3))
    assert det.logpdf(np.array([-1.0, 0.0]), np.array([1.0, 0.0])) == -np.inf
