"""Mixture noise models for ANY gtsam NoiseModelFactor, gtsam's own expression factors included.

API
---
``GaussianUniform(sigma, w_inlier, outlier_density, dim=1)``   sum-mixture  w N(0, S) + (1-w) u
``ScaleMixture(sigma, scales, weights, outlier_density=0.0)``   sum of Gaussians N(0, c_k^2 S)
                                                                 (+ uniform with the rest weight)
``MaxMixture(sigma, scales, weights, outlier_density=0.0)``     max_k w_k N(0, c_k^2 S)
                                                                 (Olson & Agarwal 2013)
    S = diag(sigma^2); ``sigma`` is a scalar (isotropic, needs ``dim``) or one sigma per
    dimension (e.g. (sigma_bearing, sigma_range) for BearingRangeFactor2D).
    ``.model()`` -> gtsam noise model (``noiseModel.Robust``) for RangeFactor2D/3D,
        BearingFactor2D/3D, BearingRangeFactor2D/3D, BetweenFactor, ... any NoiseModelFactor.
    ``.logpdf(r)``, ``.pdf(r)`` of residuals r (n, dim) (or (n,) if dim 1), metric units;
    ``.responsibilities(r)`` (K, n) via factors.mixture.log_mixture; ``.weight(s)``, ``.loss(s)``
    (scalars, whitened norm s = |S^{-1/2} r|); ``.fit(r, prior=None, variance=None)`` -> refitted
    model (EM; MAP-EM with ``SigmaPrior(s0, nu)``, a conjugate prior on each sigma; ``variance``:
    per-residual extra variance, E[r^2] = r^2 + var, e.g. the estimate's J Sigma J^T);
    ``.rvs(size, random_state)`` where the mixture is a proper density.
``BeamRange(beam, z)``: the beam mixture of factors.beam.BeamMixture for ONE range reading z:
    ``.model()``       Robust approximation (see below),
    ``.whiten(z_exp)`` -> (e, de/dz_exp): the exact square-root form used by
        factors.landmark.beam_range_factor_2d/3d.
``robust_model(kind, sigma, k=None)``: gtsam's own Huber / Cauchy / DCS / ... for comparisons.
``BearingRangeMixture(sigma_bearing, sigma_range, w_hit, w_short, w_rand, range_max)``: the
    joint hit / short / rand density of a range-bearing reading (short: good bearing, range
    uniform on [0, z*]); ``logpdf / responsibilities / irls_sigmas(r_b, r_r, z)``, ``fit``; not
    norm-based, so it is solved by EM (slam.selftune.em_bearing_range) on gtsam's own factors.

Mechanism and its exactness
---------------------------
``model()`` is ``noiseModel.Robust(mEstimator.Custom(weight, loss, Block), Diagonal(sigma))``.
In gtsam 4.3 ``NoiseModelFactor.error() = loss(|whitened error|)`` (no factor 1/2, checked in
tests/test_noise.py), and linearisation multiplies the whitened system by sqrt(weight(s)).
With  loss(s) = -log p(r) + log p(0)  the factor error is  -log p(z | x) + const  exactly, and
with  weight(s) = loss'(s) / s  the linearised system is the gradient-exact IRLS system. For
the Gaussian-uniform mixture, loss'(s)/s = gamma_inlier(s), the posterior responsibility of the
inlier component — the same number the E-step of EM computes (factors.mixture.log_mixture); for
a scale mixture it is sum_k gamma_k / c_k^2, for a max-mixture 1/c_k*^2 of the winning k*.

The callbacks run once per factor per error/linearize from C++, so they are scalar and use
``math``: ``_joint_logs_scalar`` is the scalar form of the log_mixture call of ``.logpdf``
(tests check they agree to 1e-12).

Where Robust cannot carry the density: the beam model's p(z | z*) depends on the sign of
z - z* (p_short lives on z <= z* only) and on z itself; Robust's loss sees only |z - z*| / sigma.
``BeamRange.model()`` therefore uses the symmetrised density  p~(s) = (p(z | z + sigma s) +
p(z | z - sigma s)) / 2  (exact only where the density is symmetric); the exact factor uses
e = sign(z* - z*_min) sqrt(2 (L(z*) - L_min)),  L = -log p(z | z*),  so 0.5 e^2 = -log p + const
for every z*, with de/dz* = -d log p / dz* / e (factors.beam.BeamMixture.logpdf_and_grad).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass

import gtsam
import numpy as np
from scipy import integrate
from scipy.special import gammaln

from factors.mixture import log_mixture
from factors.validate import as_finite, positive_scalar

_LOG_2PI = math.log(2.0 * math.pi)
_BLOCK = gtsam.noiseModel.mEstimator.Base.ReweightScheme.Block


def _sigma_vector(sigma, dim: int | None) -> np.ndarray:
    s = as_finite("sigma", sigma, positive=True)
    if s.ndim == 0:
        d = 1 if dim is None else int(dim)
        if d < 1:
            raise ValueError(f"dim: must be >= 1, got {dim}")
        return np.full(d, float(s))
    if s.ndim != 1 or s.size == 0:
        raise ValueError(f"sigma: expected a scalar or a 1-D array of per-dimension sigmas, got shape {s.shape}")
    if dim is not None and int(dim) != s.size:
        raise ValueError(f"dim: {dim} does not match the {s.size} sigmas given")
    return s


@dataclass(frozen=True)
class SigmaPrior:
    """Conjugate (scaled inverse-chi^2) prior on each inlier variance, for MAP-EM:
    p(sigma^2) ∝ (sigma^2)^-(nu/2 + 1) exp(-nu s0^2 / (2 sigma^2)), i.e. ``nu`` pseudo-residuals
    of spread ``s0`` (a scalar or one per dimension). The M-step becomes
        sigma^2 = (sum_i g_i r_i^2 + nu s0^2) / (sum_i g_i + nu + 2)
    (the posterior mode), so sigma cannot collapse onto the few residuals an estimate fits
    exactly: with sum g -> 0 it tends to s0 nu / (nu + 2), not to 0."""
    s0: object
    nu: float = 2.0

    def __post_init__(self):
        s = as_finite("s0", self.s0, positive=True)
        object.__setattr__(self, "s0", s)
        if not (math.isfinite(self.nu) and self.nu > 0):
            raise ValueError(f"nu: must be a finite number > 0, got {self.nu!r}")

    def map_terms(self, num: np.ndarray, den: float) -> tuple[np.ndarray, float]:
        """(numerator, denominator) of the MAP variance from the ML ones (per dimension)."""
        return num + self.nu * np.asarray(self.s0) ** 2, den + self.nu + 2.0

    def log_density(self, sigma) -> float:
        """log p(sigma^2) up to a constant, summed over the dimensions."""
        v = np.asarray(sigma, dtype=float) ** 2
        return float(np.sum(-(0.5 * self.nu + 1.0) * np.log(v) - 0.5 * self.nu * np.asarray(self.s0) ** 2 / v))


class _MixtureNoise:
    """Common machinery: isotropic-in-whitened-units mixtures of Gaussians (+ uniform)."""

    kind = "sum"

    def __init__(self, sigma, scales, weights, outlier_density: float = 0.0, dim: int | None = None):
        self.sigma = _sigma_vector(sigma, dim)
        self.dim = int(self.sigma.size)
        c = as_finite("scales", np.atleast_1d(scales), positive=True, nonempty=True, ndim=1)
        w = as_finite("weights", np.atleast_1d(weights), nonnegative=True, ndim=1)
        if w.size != c.size:
            raise ValueError(f"weights: {w.size} weights for {c.size} scales")
        if (w > 1).any():
            raise ValueError(f"weights: each must be in [0, 1], got {w.tolist()}")
        wsum = float(w.sum())
        if wsum > 1 + 1e-9 or wsum <= 0:
            raise ValueError(f"weights: Gaussian weights must sum to a value in (0, 1], got {wsum:.9g}")
        w_out = max(0.0, 1.0 - wsum)
        u = float(outlier_density)
        if not math.isfinite(u) or u < 0:
            raise ValueError(f"outlier_density: must be a finite number >= 0, got {outlier_density!r}")
        if w_out > 1e-9 and u <= 0:
            raise ValueError(f"outlier_density: must be > 0 when the Gaussian weights sum to {wsum:.6g} < 1")
        self.scales = c
        self.weights = w
        self.w_outlier = w_out if u > 0 else 0.0
        self.outlier_density = u
        # log of the constant part of each component in metric units: log w_k N_k(0)
        self._log_norm0 = -0.5 * self.dim * _LOG_2PI - float(np.log(self.sigma).sum())
        with np.errstate(divide="ignore"):
            self._la = (np.log(w) - self.dim * np.log(c) + self._log_norm0).tolist()
            self._lb = math.log(self.w_outlier * u) if self.w_outlier > 0 else -math.inf
        self._inv_c2 = (1.0 / c ** 2).tolist()
        self._half_inv_c2 = (0.5 / c ** 2).tolist()
        self._lp0 = self._log_p_scalar(0.0)
        self._model = None

    # ------------------------------------------------------------------ scalar (callbacks)
    def _joint_logs_scalar(self, s: float) -> list[float]:
        """log(w_k N_k(r)) for each Gaussian k (+ log of the outlier term) at whitened norm s."""
        s2 = s * s
        out = [la - h * s2 for la, h in zip(self._la, self._half_inv_c2)]
        if self._lb > -math.inf:
            out.append(self._lb)
        return out

    def _log_p_scalar(self, s: float) -> float:
        j = self._joint_logs_scalar(s)
        m = max(j)
        if self.kind == "max":
            return m
        return m + math.log(sum(math.exp(x - m) for x in j))

    def loss(self, s: float) -> float:
        """-log p(r) + log p(0) at whitened norm s (gtsam's NoiseModelFactor error)."""
        return self._lp0 - self._log_p_scalar(_not_nan(s))

    def weight(self, s: float) -> float:
        """IRLS weight loss'(s)/s: sum_k gamma_k(s) / c_k^2 (max: 1/c_k*^2 of the winner)."""
        j = self._joint_logs_scalar(_not_nan(s))
        m = max(j)
        if self.kind == "max":
            k = j.index(m)
            return self._inv_c2[k] if k < len(self._inv_c2) else 0.0
        e = [math.exp(x - m) for x in j]
        tot = sum(e)
        return sum(ei * ic for ei, ic in zip(e, self._inv_c2)) / tot

    # ------------------------------------------------------------------ gtsam
    def base(self) -> gtsam.noiseModel.Diagonal:
        """The Gaussian base model Diagonal(sigma) that Robust wraps."""
        return gtsam.noiseModel.Diagonal.Sigmas(self.sigma.copy())

    def _callbacks(self):
        """(weight, loss) scalar callables handed to gtsam (overridden by fast closed forms)."""
        return self.weight, self.loss

    def model(self, base: gtsam.noiseModel.Gaussian | None = None) -> gtsam.noiseModel.Robust:
        """The gtsam noise model: Robust(mEstimator.Custom(weight, loss, Block), Diagonal(sigma)).

        The estimator's name is ``model_name(self)``: the class and its constructor arguments, so
        the model says what it is when printed and factors.io can save it.
        ``base``: a Gaussian noise model (e.g. a full covariance) whose whitening replaces
        Diagonal(sigma); the mixture is then on that base's whitened norm (use sigma = 1 and an
        outlier density in whitened units)."""
        if base is not None:
            if base.dim() != self.dim or not np.all(self.sigma == 1.0):
                raise ValueError(f"base: needs dim {self.dim} and a mixture with sigma = 1, "
                                 f"got dim {base.dim()}, sigma {self.sigma.tolist()}")
            weight, loss = self._callbacks()
            est = gtsam.noiseModel.mEstimator.Custom.Create(weight, loss, None, None, _BLOCK,
                                                            model_name(self))
            return gtsam.noiseModel.Robust.Create(est, base)
        if self._model is None:
            weight, loss = self._callbacks()
            est = gtsam.noiseModel.mEstimator.Custom.Create(weight, loss, None, None, _BLOCK,
                                                            model_name(self))
            self._model = gtsam.noiseModel.Robust.Create(est, self.base())
        return self._model

    def init_args(self) -> dict:
        """Constructor keyword arguments (JSON-ready) rebuilding this model: type(self)(**args)."""
        return {"sigma": self.sigma.tolist(), "scales": self.scales.tolist(),
                "weights": self.weights.tolist(), "outlier_density": self.outlier_density}

    def __getstate__(self) -> dict:
        """Pickle / deepcopy state without the cached gtsam model (its Python callbacks do not
        survive gtsam's serialisation); ``model()`` rebuilds it on demand."""
        state = self.__dict__.copy()
        state["_model"] = None
        return state

    # ------------------------------------------------------------------ vectorised densities
    def whitened_norm(self, r) -> np.ndarray:
        """s = |S^{-1/2} r| of residuals r (n, dim) (or (n,) if dim 1)."""
        r = as_finite("r", r)
        if self.dim == 1 and (r.ndim == 0 or r.shape[-1:] != (1,)):
            return np.abs(r) / self.sigma[0]
        if r.shape[-1:] != (self.dim,):
            raise ValueError(f"r: expected (..., {self.dim}) residuals, got shape {r.shape}")
        return np.linalg.norm(r / self.sigma, axis=-1)

    def _log_components(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(log weights, log component densities (K, ...)) in metric units at whitened norm s."""
        c = self.scales.reshape((-1,) + (1,) * s.ndim)
        lc = -0.5 * (s[None] / c) ** 2 - self.dim * np.log(c) + self._log_norm0
        lw = np.log(self.weights + 1e-300)
        if self.w_outlier > 0:
            lc = np.concatenate([lc, np.full((1,) + s.shape, math.log(self.outlier_density))])
            lw = np.append(lw, math.log(self.w_outlier))
        return lw, lc

    def logpdf(self, r) -> np.ndarray:
        """log p(r) of residuals r (metric units), via factors.mixture.log_mixture."""
        s = self.whitened_norm(r)
        lw, lc = self._log_components(s)
        if self.kind == "max":
            return np.max(lw.reshape((-1,) + (1,) * s.ndim) + lc, axis=0) - self.log_normalizer
        return log_mixture(lw, lc)[0]

    def pdf(self, r) -> np.ndarray:
        """p(r) = exp(logpdf(r))."""
        return np.exp(self.logpdf(r))

    def responsibilities(self, r) -> np.ndarray:
        """Posterior component probabilities gamma_k(r), (K[+1 outlier], ...) via log_mixture."""
        s = self.whitened_norm(r)
        return log_mixture(*self._log_components(s))[1]

    def weights_irls(self, r) -> np.ndarray:
        """Vectorised IRLS weight (what ``weight`` gives the C++ side) for residuals r."""
        g = self.responsibilities(r)
        K = self.scales.size
        if self.kind == "max":
            k = np.argmax(g, axis=0)
            inv = np.append(1.0 / self.scales ** 2, 0.0)
            return inv[k]
        return np.tensordot(1.0 / self.scales ** 2, g[:K], axes=1)

    @property
    def log_normalizer(self) -> float:
        """log of the normaliser that logpdf subtracts (0 for sum mixtures, already normalised)."""
        return 0.0

    # ------------------------------------------------------------------ EM
    def _em(self, r, *, fit_sigma: bool, fit_scales: bool, fit_weights: bool, max_iter: int,
            tol: float, prior: "SigmaPrior | None" = None, variance=None):
        """EM over the residuals r (n, dim): E-step gamma by log_mixture, M-step closed forms
        (MAP under ``prior`` when given, see SigmaPrior; ``variance`` (n, dim): extra variance of
        each residual, added to r^2 in the sigma update: E[r^2] = r^2 + var when r is itself
        uncertain). Returns (sigma, scales, weights, loglik history)."""
        r = as_finite("residuals", r, nonempty=True)
        if self.dim == 1 and r.ndim == 1:
            r = r[:, None]
        if r.ndim != 2 or r.shape[1] != self.dim:
            raise ValueError(f"residuals: expected shape (n, {self.dim}), got {r.shape}")
        n = r.shape[0]
        r2 = r ** 2
        if variance is not None:
            v = as_finite("variance", variance, nonnegative=True)
            r2 = r2 + v.reshape(r.shape)
        sigma = self.sigma.copy()
        scales = self.scales.copy()
        weights = self.weights.copy()
        K = scales.size
        hist = []
        for _ in range(int(max_iter)):
            m = self._replace(sigma, scales, weights)
            s = m.whitened_norm(r)
            lw, lc = m._log_components(s)
            log_p, g = log_mixture(lw, lc)
            hist.append(float(log_p.sum()))
            if len(hist) > 1 and abs(hist[-1] - hist[-2]) <= tol * n:
                break
            Nk = g.sum(axis=1)
            if fit_weights:
                w_all = Nk / n
                weights = np.clip(w_all[:K], 1e-6, 1.0)
                if m.w_outlier > 0:
                    weights = weights * min(1.0, (1 - 1e-6) / weights.sum())
                else:
                    weights = weights / weights.sum()
            if fit_sigma:
                # per-dimension inlier variance, component k scaled by c_k
                gk = g[:K] / scales[:, None] ** 2               # (K, n)
                num = (gk.sum(axis=0)[:, None] * r2).sum(axis=0)
                den = g[:K].sum()
                if prior is not None:
                    num, den = prior.map_terms(num, den)
                sigma = np.sqrt(np.maximum(num / max(den, 1e-300), 1e-24))
            if fit_scales and K > 1:
                s_base = np.linalg.norm(r / sigma, axis=1) ** 2
                for k in range(1 if fit_sigma else 0, K):
                    if Nk[k] > 1e-9:
                        scales[k] = math.sqrt(max(float(g[k] @ s_base) / (self.dim * Nk[k]), 1e-12))
        return sigma, scales, weights, hist

    def _replace(self, sigma, scales, weights):
        raise NotImplementedError

    _fit_scales = True  # GaussianUniform: a single Gaussian, no scales to learn

    def fit(self, residuals, *, max_iter: int = 100, tol: float = 1e-8, prior: "SigmaPrior | None" = None,
            variance=None):
        """EM refit (soft E-step via log_mixture) of weights, base sigma and, unless the model has
        a single Gaussian, the other scales; the outlier density stays (it is the measurement
        support, not a learnable shape). ``prior``: MAP-EM with a conjugate prior on each sigma
        (SigmaPrior), the guard against variance collapse; ``variance``: see ``_em``. Returns a new
        model with ``loglik_history``."""
        sigma, scales, weights, hist = self._em(residuals, fit_sigma=True, fit_scales=self._fit_scales,
                                                fit_weights=True, max_iter=max_iter, tol=tol, prior=prior,
                                                variance=variance)
        out = self._replace(sigma, scales, weights)
        out.loglik_history = hist
        return out


class ScaleMixture(_MixtureNoise):
    """p(r) = sum_k w_k N(r; 0, c_k^2 S) + (1 - sum w) u  (a scale mixture of Gaussians)."""

    kind = "sum"

    def __init__(self, sigma, scales, weights, outlier_density: float = 0.0, dim: int | None = None):
        super().__init__(sigma, scales, weights, outlier_density, dim)

    def _replace(self, sigma, scales, weights):
        return type(self)(sigma, scales, weights, self.outlier_density)

    def rvs(self, size: int, random_state=None) -> np.ndarray:
        """Samples of r; needs outlier weight 0 (a uniform on R^d is not a density)."""
        if self.w_outlier > 0:
            raise ValueError("rvs: the uniform outlier component has no bounded support here")
        rng = np.random.default_rng(random_state)
        k = rng.choice(self.scales.size, size=int(size), p=self.weights / self.weights.sum())
        r = rng.standard_normal((int(size), self.dim)) * self.sigma * self.scales[k, None]
        return r[:, 0] if self.dim == 1 else r

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(sigma={self.sigma.tolist()}, scales={self.scales.tolist()}, "
                f"weights={self.weights.tolist()}, outlier_density={self.outlier_density})")


def _not_nan(s: float) -> float:
    """The whitened norm s, or ValueError if it is NaN (inf is a valid, far outlier)."""
    s = float(s)
    if s != s:
        raise ValueError("s: whitened norm is NaN (a NaN residual or sigma upstream)")
    return s


class GaussianUniform(ScaleMixture):
    """p(r) = w N(r; 0, S) + (1 - w) u: Gaussian inliers, uniform outliers of density u on the
    measurement support (e.g. u = 1/z_max for ranges, 1/(2 pi) for bearings). The end-point
    model of Thrun et al. table 6.3 applied to a landmark residual; factors.mixture.gaussian_uniform."""

    def __init__(self, sigma, w_inlier: float, outlier_density: float, dim: int | None = None):
        w = float(w_inlier)
        if not (0.0 < w <= 1.0):
            raise ValueError(f"w_inlier: must be in (0, 1], got {w_inlier!r}")
        if w < 1.0:
            positive_scalar("outlier_density", outlier_density)
        super().__init__(sigma, [1.0], [w], outlier_density, dim)

    @property
    def w_inlier(self) -> float:
        """Weight w of the Gaussian (inlier) component."""
        return float(self.weights[0])

    def init_args(self) -> dict:
        """Constructor keyword arguments (JSON-ready) rebuilding this model."""
        return {"sigma": self.sigma.tolist(), "w_inlier": self.w_inlier,
                "outlier_density": self.outlier_density}

    def _callbacks(self):
        """Closed forms of loss / weight for one Gaussian + uniform (the hot path: called per
        factor per error / linearize from C++): with a = w N(0), b = (1 - w) u,
        loss(s) = log(a + b) - log(a e^{-s^2/2} + b),  weight(s) = a e^{-s^2/2} / (a e^{-s^2/2} + b)
        (== gamma_inlier of log_mixture; tests check both against the vectorised path)."""
        exp, log = math.exp, math.log
        a = math.exp(self._la[0])
        b = self.w_outlier * self.outlier_density
        if b <= 0 or a <= 0 or not math.isfinite(a):
            return self.weight, self.loss
        lp0 = log(a + b)

        def loss(s: float) -> float:
            return lp0 - log(a * exp(-0.5 * s * s) + b)

        def weight(s: float) -> float:
            t = a * exp(-0.5 * s * s)
            return t / (t + b)

        return weight, loss

    def _replace(self, sigma, scales, weights):
        return GaussianUniform(sigma, float(weights[0]), self.outlier_density)

    _fit_scales = False

    def rvs(self, size: int, random_state=None, half_width: float | None = None) -> np.ndarray:
        """Samples; outliers uniform on the cube of side 2 * half_width centred at 0 (the
        default half_width makes the cube's density equal outlier_density)."""
        rng = np.random.default_rng(random_state)
        n = int(size)
        h = half_width if half_width is not None else 0.5 * self.outlier_density ** (-1.0 / self.dim)
        inl = rng.random(n) < self.w_inlier
        r = np.where(inl[:, None], rng.standard_normal((n, self.dim)) * self.sigma,
                     rng.uniform(-h, h, (n, self.dim)))
        return r[:, 0] if self.dim == 1 else r

    def __repr__(self) -> str:
        return (f"GaussianUniform(sigma={self.sigma.tolist()}, w_inlier={self.w_inlier:.6g}, "
                f"outlier_density={self.outlier_density:.6g})")


class MaxMixture(_MixtureNoise):
    """Max-mixture p(r) ∝ max_k w_k N(r; 0, c_k^2 S) (Olson & Agarwal, IJRR 2013).

    Not a normalised density as written; ``logpdf`` divides by its normaliser (computed once by
    radial quadrature), a constant, so factor errors are unchanged."""

    kind = "max"

    def __init__(self, sigma, scales, weights, outlier_density: float = 0.0, dim: int | None = None):
        super().__init__(sigma, scales, weights, outlier_density, dim)
        if self.w_outlier > 0:
            self._log_z = 0.0  # with a uniform floor the max is not integrable on R^d: unnormalised
        else:
            self._log_z = self._radial_log_normalizer()

    def _radial_log_normalizer(self) -> float:
        d = self.dim
        # integral over R^d of max_k w_k N_k = area(S^{d-1}) prod(sigma) int_0^inf s^{d-1} q(s) ds
        log_area = math.log(2.0) + 0.5 * d * math.log(math.pi) - gammaln(0.5 * d)
        smax = 40.0 * float(self.scales.max())
        f = lambda s: s ** (d - 1) * math.exp(self._log_p_scalar(s) - self._log_norm0)
        breaks = sorted(set(float(x) for x in self.scales))
        val, _ = integrate.quad(f, 0.0, smax, points=breaks, limit=200)
        return log_area + math.log(val) + self._log_norm0 + float(np.log(self.sigma).sum())

    @property
    def log_normalizer(self) -> float:
        """log of the integral of max_k w_k N_k over R^d (0 with a uniform floor: unnormalised)."""
        return self._log_z

    def _replace(self, sigma, scales, weights):
        return MaxMixture(sigma, scales, weights, self.outlier_density)

    def __repr__(self) -> str:
        return (f"MaxMixture(sigma={self.sigma.tolist()}, scales={self.scales.tolist()}, "
                f"weights={self.weights.tolist()})")


def model_name(noise) -> str:
    """``"<class> <JSON constructor arguments>"``: the name our mEstimator.Custom models carry
    (gtsam prints it; factors.io reads it back, with full float precision)."""
    return f"{type(noise).__name__} {json.dumps(noise.init_args(), allow_nan=False)}"


def robust_model(kind: str, sigma, k: float | None = None, dim: int | None = None):
    """gtsam's own robust losses around Diagonal(sigma): kind in huber, cauchy, dcs, tukey,
    geman_mcclure, welsch, gaussian (k = the estimator's tuning constant, in whitened units)."""
    base = gtsam.noiseModel.Diagonal.Sigmas(_sigma_vector(sigma, dim))
    kind = kind.lower()
    me = gtsam.noiseModel.mEstimator
    # 95 %-efficiency constants (Zhang 1997) for huber / cauchy / tukey / welsch; DCS Phi = 1
    # (Agarwal et al. 2013); Geman-McClure c = 1
    defaults = {"huber": 1.345, "cauchy": 2.3849, "dcs": 1.0, "tukey": 4.6851, "geman_mcclure": 1.0,
                "welsch": 2.9846}
    if kind == "gaussian":
        return base
    if kind not in defaults:
        raise ValueError(f"kind: expected one of gaussian, {', '.join(defaults)}, got {kind!r}")
    kk = defaults[kind] if k is None else positive_scalar("k", k)
    cls = {"huber": me.Huber, "cauchy": me.Cauchy, "dcs": me.DCS, "tukey": me.Tukey,
           "geman_mcclure": me.GemanMcClure, "welsch": me.Welsch}[kind]
    return gtsam.noiseModel.Robust.Create(cls.Create(kk), base)


# ------------------------------------------------------------------------------------------
# beam mixture for one range reading
# ------------------------------------------------------------------------------------------
_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0


def _golden_min(f, lo: np.ndarray, hi: np.ndarray, iters: int = 60) -> np.ndarray:
    """Vectorised golden-section minimisation of f on [lo, hi] (elementwise), f evaluated on
    both interior points each round (simple and robust; 2 * iters vectorised evaluations)."""
    a, b = lo.copy(), hi.copy()
    for _ in range(iters):
        x1 = b - _GOLDEN * (b - a)
        x2 = a + _GOLDEN * (b - a)
        left = f(x1) < f(x2)
        b = np.where(left, x2, b)
        a = np.where(left, a, x1)
    return 0.5 * (a + b)


def beam_minimizers(beam, z) -> tuple[np.ndarray, np.ndarray]:
    """For readings z (n,): z*_min = argmin_{z*} L(z*) with L = -log p(z | z*), and L_min.

    L is piecewise smooth in z* with one jump at z* = z (p_short switches on); each side is
    minimised by golden section over +-12 sigma_hit, the better side wins."""
    z = as_finite("z", np.atleast_1d(z), nonnegative=True, ndim=1)
    s = beam.sigma_hit
    L = lambda c: -beam.logpdf(z, np.maximum(c, 0.0))
    lo_l = np.maximum(z - 12 * s, 0.0)
    hi_l = np.maximum(z - 1e-12 * max(1.0, beam.range_max), 0.0)
    lo_r = z.copy()
    hi_r = z + 12 * s
    cands = [z.copy()]
    cands.append(_golden_min(L, lo_r, hi_r))
    cands.append(_golden_min(L, lo_l, np.maximum(hi_l, lo_l)))
    vals = np.stack([L(c) for c in cands])
    k = np.argmin(vals, axis=0)
    zc = np.stack(cands)[k, np.arange(z.size)]
    return zc, vals[k, np.arange(z.size)]


class BeamRange:
    """The beam mixture (factors.beam.BeamMixture, Thrun et al. eq. 6.12) as the noise of ONE
    range reading z, in two forms: ``model()`` (Robust approximation, symmetrised density) and
    ``whiten(z_exp)`` (exact square-root residual for a custom factor)."""

    def __init__(self, beam, z: float, *, z_star: float | None = None, l_min: float | None = None):
        self.beam = beam
        zz = float(z)
        if not math.isfinite(zz) or zz < 0 or zz > beam.range_max:
            raise ValueError(f"z: range reading must be in [0, range_max={beam.range_max}], got {z!r}")
        self.z = zz
        self.sigma = float(beam.sigma_hit)
        if z_star is None or l_min is None:
            zs, lm = beam_minimizers(beam, np.array([zz]))
            z_star, l_min = float(zs[0]), float(lm[0])
        self.z_star = float(z_star)
        self.l_min = float(l_min)
        zarr = np.array([zz])
        # Robust (symmetrised) form, in whitened units s = |z* - z| / sigma
        self._lp0 = math.log(self._p_sym(0.0))
        self._z = zarr
        self._model = None

    @classmethod
    def many(cls, beam, z) -> list["BeamRange"]:
        """One BeamRange per reading, with the minimisers computed vectorised."""
        z = as_finite("z", np.atleast_1d(z), nonnegative=True, ndim=1)
        zs, lm = beam_minimizers(beam, z)
        return [cls(beam, float(a), z_star=float(b), l_min=float(c)) for a, b, c in zip(z, zs, lm)]

    # ---------------------------------------------------------------- exact form
    def neg_log_p(self, z_exp) -> np.ndarray:
        """L(z*) = -log p(z | z*)."""
        return -self.beam.logpdf(self.z, np.maximum(np.asarray(z_exp, dtype=float), 0.0))

    def whiten(self, z_exp: float) -> tuple[float, float]:
        """(e, de/dz*) with 0.5 e^2 = -log p(z | z*) - L_min, e signed by z* - z*_min."""
        c = max(float(z_exp), 0.0)
        lp, g = self.beam.logpdf_and_grad(self.z, c)
        lp = float(lp)
        g = float(g)
        q = max(2.0 * (-lp - self.l_min), 0.0)
        e = math.copysign(math.sqrt(q), c - self.z_star)
        if abs(e) > 1e-7:
            de = -g / e
        else:  # limit at the minimiser: sqrt of the curvature of the hit Gaussian
            de = math.sqrt(max(float(self.beam.responsibilities(self.z, c)[0]), 1e-12)) / self.sigma
        if float(z_exp) < 0:
            de = 0.0
        return e, de

    # ---------------------------------------------------------------- Robust form
    def _p_sym(self, s: float) -> float:
        c = np.array([self.z + self.sigma * s, max(self.z - self.sigma * s, 0.0)])
        return 0.5 * float(np.exp(self.beam.logpdf(self.z, c)).sum())

    def loss(self, s: float) -> float:
        """-log p~(s) + log p~(0), p~ the density symmetrised over the sign of z* - z."""
        return self._lp0 - math.log(max(self._p_sym(s), 1e-300))

    def weight(self, s: float) -> float:
        """loss'(s)/s for the symmetrised density (>= 0)."""
        if s < 1e-9:
            s = 1e-9
        zp, zm = self.z + self.sigma * s, max(self.z - self.sigma * s, 0.0)
        lp, g = self.beam.logpdf_and_grad(self.z, np.array([zp, zm]))
        p = np.exp(lp)
        dp_ds = 0.5 * self.sigma * (p[0] * g[0] - (p[1] * g[1] if self.z - self.sigma * s > 0 else 0.0))
        w = -dp_ds / (0.5 * p.sum() * s)
        return float(max(w, 0.0))

    def model(self) -> gtsam.noiseModel.Robust:
        """Robust(mEstimator.Custom(weight, loss), Isotropic(sigma_hit)): the symmetrised density
        (the estimator is named ``model_name(self)``)."""
        if self._model is None:
            est = gtsam.noiseModel.mEstimator.Custom.Create(self.weight, self.loss, None, None,
                                                            _BLOCK, model_name(self))
            self._model = gtsam.noiseModel.Robust.Create(
                est, gtsam.noiseModel.Isotropic.Sigma(1, self.sigma))
        return self._model

    def init_args(self) -> dict:
        """Constructor keyword arguments (JSON-ready; ``beam`` as BeamMixture.params())."""
        return {"beam": self.beam.params(), "z": self.z, "z_star": self.z_star, "l_min": self.l_min}

    def __getstate__(self) -> dict:
        """Pickle / deepcopy state without the cached gtsam model (rebuilt by ``model()``)."""
        state = self.__dict__.copy()
        state["_model"] = None
        return state


# ------------------------------------------------------------------------------------------
# range-bearing reading: hit / short / rand mixture on the joint residual (beam-model components)
# ------------------------------------------------------------------------------------------
class BearingRangeMixture:
    """p(z_b, z_r | x) of one range-bearing landmark reading, the beam model's components
    (Thrun et al. eq. 6.12) carried over to a detection (table 6.4):

        hit    w_hit   N(r_b; 0, s_b^2) N(r_r; 0, s_r^2)          the detection of table 6.4
        short  w_short N(r_b; 0, s_b^2) 1/z*  on z <= z*           an occluder on the line of sight
        rand   w_rand  1/(2 pi) 1/z_max                            a spurious detection

    with r_b = wrap(b* - b) (bearing), r_r = z* - z (range), z* = the predicted range. The density
    depends on the sign of r_r (short only for z <= z*) and on each dimension separately, so no
    norm-based Robust loss can carry it; it is used through EM (slam.selftune.em_bearing_range),
    whose E-step is ``responsibilities`` (factors.mixture.log_mixture) and whose x-step is gtsam's
    own BearingRangeFactor2D with per-reading sigmas s_b / sqrt(g_hit + g_short), s_r / sqrt(g_hit).
    """

    def __init__(self, sigma_bearing: float, sigma_range: float, w_hit: float, w_short: float,
                 w_rand: float, range_max: float):
        from factors.validate import mixture_weights
        self.sigma_bearing = positive_scalar("sigma_bearing", sigma_bearing)
        self.sigma_range = positive_scalar("sigma_range", sigma_range)
        self.weights = mixture_weights(("w_hit", "w_short", "w_rand"), [w_hit, w_short, w_rand])
        self.range_max = positive_scalar("range_max", range_max)

    def __repr__(self) -> str:
        w = self.weights
        return (f"BearingRangeMixture(sigma_bearing={self.sigma_bearing:.6g}, sigma_range={self.sigma_range:.6g}, "
                f"w_hit={w[0]:.4f}, w_short={w[1]:.4f}, w_rand={w[2]:.4f}, range_max={self.range_max:g})")

    def _check(self, r_bearing, r_range, z):
        rb = as_finite("r_bearing", np.atleast_1d(r_bearing))
        rr = as_finite("r_range", np.atleast_1d(r_range))
        zz = as_finite("z", np.atleast_1d(z), nonnegative=True)
        try:
            shape = np.broadcast_shapes(rb.shape, rr.shape, zz.shape)
        except ValueError:
            raise ValueError(f"r_bearing, r_range, z: shapes {rb.shape}, {rr.shape}, {zz.shape} do not broadcast") from None
        return np.broadcast_to(rb, shape), np.broadcast_to(rr, shape), np.broadcast_to(zz, shape)

    def log_components(self, r_bearing, r_range, z) -> np.ndarray:
        """(3, n) log densities of hit, short, rand for residuals (r_b, r_r) of readings z."""
        rb, rr, zz = self._check(r_bearing, r_range, z)
        sb, sr = self.sigma_bearing, self.sigma_range
        lb = -0.5 * (rb / sb) ** 2 - math.log(sb) - 0.5 * _LOG_2PI
        lr = -0.5 * (rr / sr) ** 2 - math.log(sr) - 0.5 * _LOG_2PI
        zs = zz + rr  # predicted range z*
        with np.errstate(divide="ignore", invalid="ignore"):
            short = np.where((rr >= 0) & (zs > 0), lb - np.log(np.where(zs > 0, zs, 1.0)), -np.inf)
        rand = np.full(rb.shape, -math.log(2 * math.pi) - math.log(self.range_max))
        return np.stack([lb + lr, short, rand])

    def logpdf(self, r_bearing, r_range, z) -> np.ndarray:
        """log p of (bearing, range) residuals of readings z: log sum_k w_k p_k (log_mixture)."""
        with np.errstate(divide="ignore"):
            return log_mixture(np.log(self.weights), self.log_components(r_bearing, r_range, z))[0]

    def responsibilities(self, r_bearing, r_range, z) -> np.ndarray:
        """(3, n) posterior probabilities of hit, short, rand (the E-step; the IRLS weights)."""
        with np.errstate(divide="ignore"):
            return log_mixture(np.log(self.weights), self.log_components(r_bearing, r_range, z))[1]

    def irls_sigmas(self, r_bearing, r_range, z, floor: float = 1e-9) -> np.ndarray:
        """(n, 2) per-reading (bearing, range) sigmas of the x-step: s_b / sqrt(g_hit + g_short),
        s_r / sqrt(g_hit)."""
        g = self.responsibilities(r_bearing, r_range, z)
        return np.stack([self.sigma_bearing / np.sqrt(np.maximum(g[0] + g[1], floor)),
                         self.sigma_range / np.sqrt(np.maximum(g[0], floor))], axis=1)

    def fit(self, r_bearing, r_range, z, *, max_iter: int = 100, tol: float = 1e-8) -> "BearingRangeMixture":
        """EM for (weights, sigma_bearing, sigma_range) at fixed residuals; closed-form M-step:
        w_k = mean g_k, s_b^2 = sum (g_hit + g_short) r_b^2 / sum (g_hit + g_short),
        s_r^2 = sum g_hit r_r^2 / sum g_hit."""
        rb, rr, zz = self._check(r_bearing, r_range, z)
        m = self
        n = rb.size
        hist = []
        for _ in range(int(max_iter)):
            with np.errstate(divide="ignore"):
                lp, g = log_mixture(np.log(m.weights), m.log_components(rb, rr, zz))
            hist.append(float(lp.sum()))
            if len(hist) > 1 and abs(hist[-1] - hist[-2]) <= tol * n:
                break
            w = np.clip(g.sum(axis=1) / n, 1e-6, None)
            w = w / w.sum()
            gb = g[0] + g[1]
            sb = math.sqrt(max(float(gb @ rb ** 2) / max(float(gb.sum()), 1e-300), 1e-24))
            sr = math.sqrt(max(float(g[0] @ rr ** 2) / max(float(g[0].sum()), 1e-300), 1e-24))
            m = BearingRangeMixture(sb, sr, *w, self.range_max)
        m.loglik_history = hist
        return m
