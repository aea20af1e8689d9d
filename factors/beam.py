"""Beam range-finder model: the four-component mixture of Thrun, Burgard & Fox,
*Probabilistic Robotics* (2005), table 6.1 / eqs. 6.4-6.12, and its EM learning (table 6.2).

    p(z | z*) = z_hit p_hit + z_short p_short + z_max p_max + z_rand p_rand          (6.12)

    p_hit   = eta N(z; z*, sigma_hit^2) on [0, z_max_range],
              eta = 1 / (Phi((R - z*)/sigma) - Phi(-z*/sigma))                       (6.4-6.6)
    p_short = lambda e^{-lambda z} / (1 - e^{-lambda z*}) on [0, z*]                  (6.7-6.9)
    p_max   = 1 / z_small on [R - z_small, R]   (a narrow uniform instead of the point mass
              of eq. 6.10, so that the mixture is a proper density on [0, R])
    p_rand  = 1 / R on [0, R]                                                         (6.11)

with R = ``range_max`` and z_small = ``max_width``. At z* = 0 (a pose inside an obstacle)
p_short has no support; there the mixture is renormalised over the other three components. Responsibilities (the E-step of EM, and the
IRLS weights of the factors built on this model) go through :func:`factors.mixture.log_mixture`.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.special import log_ndtr, ndtr, ndtri

from factors.mixture import log_mixture
from factors.validate import as_finite, mixture_weights, positive_scalar, same_length

COMPONENTS: tuple[str, ...] = ("hit", "short", "max", "rand")
WEIGHT_NAMES: tuple[str, ...] = ("z_hit", "z_short", "z_max", "z_rand")
_LOG_SQRT_2PI = 0.5 * np.log(2.0 * np.pi)
# |a| beyond this many sigmas: Phi(-a) < 1e-19, the truncation normaliser is exactly 1 in doubles
_TRUNC_SIGMAS = 9.0


# --------------------------------------------------------------------------------------------
# component log-densities, vectorised; sigma / lam may be scalars or per-reading arrays
# --------------------------------------------------------------------------------------------
def _log_ndtr_diff(b: np.ndarray, a: np.ndarray) -> np.ndarray:
    """log(Phi(b) - Phi(a)) for a <= b, stable in the lower tail."""
    lb = log_ndtr(b)
    la = log_ndtr(a)
    with np.errstate(divide="ignore"):
        return lb + np.log1p(-np.exp(la - lb))


def _boundary_mask(c: np.ndarray, sigma, R: float) -> np.ndarray:
    """Readings whose hit Gaussian is measurably truncated at 0 or R."""
    reach = _TRUNC_SIGMAS * np.asarray(sigma)
    return (c < reach) | (c > R - reach)


def _take(p, mask):
    p = np.asarray(p, dtype=float)
    return p if p.ndim == 0 else p[mask]


def _hit_log_norm(c: np.ndarray, sigma, R: float) -> np.ndarray:
    """log of the truncation mass Z = Phi((R - c)/sigma) - Phi(-c/sigma) (0 where no truncation)."""
    out = np.zeros(c.shape)
    m = _boundary_mask(c, sigma, R)
    if m.any():
        s = _take(sigma, m)
        cm = c[m]
        out[m] = _log_mass(-cm / s, (R - cm) / s)
    return out


def _log_mass(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """log(Phi(b) - Phi(a)) for a <= 0 (z* >= 0): direct where b >= 0 (Z >= Phi(b) - 1/2, no
    cancellation), in log space where b < 0 (z* beyond R)."""
    out = np.empty(a.shape)
    ok = b >= 0
    if ok.all():
        return np.log(ndtr(b) - ndtr(a))
    out[ok] = np.log(ndtr(b[ok]) - ndtr(a[ok]))
    out[~ok] = _log_ndtr_diff(b[~ok], a[~ok])
    return out


def _component_logs(z: np.ndarray, c: np.ndarray, sigma, lam, R: float, width: float,
                    out: np.ndarray | None = None) -> np.ndarray:
    """(4, ...) array of log p_hit, log p_short, log p_max, log p_rand (table 6.1)."""
    shape = np.broadcast(z, c).shape
    if out is None:
        out = np.empty((4,) + shape)
    r = z - c
    out[0] = -0.5 * (r / sigma) ** 2 - (np.log(sigma) + _LOG_SQRT_2PI) - _hit_log_norm(
        np.broadcast_to(c, shape), sigma, R)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        short = np.log(lam) - lam * z - np.log(-np.expm1(-lam * c))
    out[1] = np.where((z <= c) & (c > 0), short, -np.inf)
    out[2] = np.where(z >= R - width, -np.log(width), -np.inf)
    out[3] = -np.log(R)
    return out


def _gaussian_trunc_terms(c: np.ndarray, sigma, R: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """a, b = -c/sigma, (R-c)/sigma and Z = Phi(b) - Phi(a) (computed in log space)."""
    a = -c / sigma
    b = (R - c) / sigma
    Z = np.exp(_log_mass(a, b))
    return a, b, Z


def _phi(x: np.ndarray) -> np.ndarray:
    return np.exp(-0.5 * x * x - _LOG_SQRT_2PI)


def _renorm_zero(log_p: np.ndarray, c: np.ndarray, z_short) -> np.ndarray:
    """At z* = 0 p_short has no support (eq. 6.9's normaliser vanishes): there the mixture is
    renormalised over the other three components, so that it still integrates to 1."""
    zero = c == 0
    if not zero.any():
        return log_p
    zs = np.broadcast_to(z_short, c.shape)
    with np.errstate(divide="ignore"):
        corr = np.where(zero & (zs < 1), -np.log1p(-np.minimum(zs, 1.0)), 0.0)
    return log_p + np.where(zero & (zs >= 1), -np.inf, corr)


# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BeamMixture:
    """The beam model p(z | z*) of Thrun et al. table 6.1 / eq. 6.12 (see module docstring).

    ``z`` must lie in [0, range_max]; ``z_exp`` (the expected range z*, e.g. by ray casting) must
    be finite and >= 0. ``z`` and ``z_exp`` broadcast against each other.
    """

    z_hit: float
    z_short: float
    z_max: float
    z_rand: float
    sigma_hit: float
    lambda_short: float
    range_max: float
    max_width: float = 0.05

    def __post_init__(self) -> None:
        mixture_weights(WEIGHT_NAMES, self.weights)
        positive_scalar("sigma_hit", self.sigma_hit)
        positive_scalar("lambda_short", self.lambda_short)
        positive_scalar("range_max", self.range_max)
        positive_scalar("max_width", self.max_width)
        if self.max_width > self.range_max:
            raise ValueError(f"max_width: must be <= range_max={self.range_max}, got {self.max_width}")

    # ---------------------------------------------------------------- helpers
    @property
    def weights(self) -> np.ndarray:
        """(z_hit, z_short, z_max, z_rand)."""
        return np.array([self.z_hit, self.z_short, self.z_max, self.z_rand], dtype=float)

    @property
    def log_weights(self) -> np.ndarray:
        """log of (z_hit, z_short, z_max, z_rand) (-inf for a zero weight)."""
        with np.errstate(divide="ignore"):
            return np.log(self.weights)

    def params(self) -> dict[str, float]:
        """All parameters as a plain dict (JSON-ready)."""
        return {k: float(getattr(self, k)) for k in
                ("z_hit", "z_short", "z_max", "z_rand", "sigma_hit", "lambda_short",
                 "range_max", "max_width")}

    def _mix(self, lc: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        log_p, gamma = log_mixture(self.log_weights, lc)
        return _renorm_zero(log_p, c, self.z_short), gamma

    def _check(self, z, z_exp) -> tuple[np.ndarray, np.ndarray]:
        z = as_finite("z", z, nonnegative=True)
        c = as_finite("z_exp", z_exp, nonnegative=True)
        if (z > self.range_max).any():
            i = int(np.flatnonzero((z > self.range_max).ravel())[0])
            raise ValueError(f"z: value {z.ravel()[i]} at index {i} exceeds range_max={self.range_max}")
        try:
            np.broadcast(z, c)
        except ValueError:
            raise ValueError(f"z and z_exp: shapes {z.shape} and {c.shape} do not broadcast") from None
        return z, c

    # ---------------------------------------------------------------- densities
    def component_logpdf(self, z, z_exp) -> np.ndarray:
        """log p_hit, log p_short, log p_max, log p_rand (Thrun et al. eqs. 6.4-6.11), shape (4, ...)."""
        z, c = self._check(z, z_exp)
        return _component_logs(z, c, self.sigma_hit, self.lambda_short, self.range_max, self.max_width)

    def logpdf(self, z, z_exp) -> np.ndarray:
        """log p(z | z*) of the mixture (Thrun et al. eq. 6.12)."""
        z, c = self._check(z, z_exp)
        return self._mix(self.component_logpdf(z, c), c)[0]

    def pdf(self, z, z_exp) -> np.ndarray:
        """p(z | z*) of the mixture (Thrun et al. eq. 6.12)."""
        return np.exp(self.logpdf(z, z_exp))

    def responsibilities(self, z, z_exp) -> np.ndarray:
        """Posterior component probabilities gamma_k = z_k p_k / p (the E-step of table 6.2), (4, ...)."""
        z, c = self._check(z, z_exp)
        return self._mix(self.component_logpdf(z, c), c)[1]

    def logpdf_and_grad(self, z, z_exp) -> tuple[np.ndarray, np.ndarray]:
        """(log p(z | z*), d log p / d z*) with the analytic derivative
        sum_k gamma_k d log p_k / d z*:
            hit:   (z - z*)/sigma^2 - (phi(a) - phi(b)) / (sigma Z),  a = -z*/sigma, b = (R - z*)/sigma
            short: -lambda / (e^{lambda z*} - 1)
            max, rand: 0.
        The moving end of p_short's support (z <= z*) is a jump of the density, not differentiable;
        it is ignored (the derivative holds almost everywhere)."""
        z, c = self._check(z, z_exp)
        lc = _component_logs(z, c, self.sigma_hit, self.lambda_short, self.range_max, self.max_width)
        log_p, gamma = self._mix(lc, c)
        s = self.sigma_hit
        cb = np.broadcast_to(c, log_p.shape)
        a, b, Z = _gaussian_trunc_terms(cb, s, self.range_max)
        d_hit = (z - c) / s ** 2 - (_phi(a) - _phi(b)) / (s * Z)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            d_short = np.where(cb > 0, -self.lambda_short / np.expm1(self.lambda_short * cb), 0.0)
        d_short = np.where(gamma[1] > 0, d_short, 0.0)
        return log_p, gamma[0] * d_hit + gamma[1] * d_short

    def cdf(self, z, z_exp) -> np.ndarray:
        """P(Z <= z | z*) of the mixture (integral of eq. 6.12)."""
        z, c = self._check(z, z_exp)
        R, s, lam, w = self.range_max, self.sigma_hit, self.lambda_short, self.max_width
        Fa, Fb = ndtr(-c / s), ndtr((R - c) / s)
        f_hit = np.clip((ndtr((z - c) / s) - Fa) / (Fb - Fa), 0.0, 1.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            f_short = np.where(c > 0, np.expm1(-lam * np.minimum(z, c)) / np.expm1(-lam * c), 1.0)
        f_max = np.clip((z - (R - w)) / w, 0.0, 1.0)
        f_rand = z / R
        wt = self.weights
        F = wt[0] * f_hit + wt[1] * f_short + wt[2] * f_max + wt[3] * f_rand
        if (c == 0).any() and wt[1] < 1:  # no short readings possible: renormalised weights
            F0 = (wt[0] * f_hit + wt[2] * f_max + wt[3] * f_rand) / (1.0 - wt[1])
            F = np.where(c == 0, F0, F)
        return F

    def rvs(self, z_exp, size=None, random_state=None) -> np.ndarray:
        """Draw readings z ~ p(z | z*) (component by weight, then inverse-cdf sampling)."""
        c = as_finite("z_exp", z_exp, nonnegative=True)
        rng = np.random.default_rng(random_state)
        if size is None:
            shape = c.shape
        else:
            shape = (int(size),) if np.ndim(size) == 0 else tuple(int(s) for s in size)
        try:
            c = np.broadcast_to(c, shape)
        except ValueError:
            raise ValueError(f"size: {shape} does not broadcast with z_exp of shape {c.shape}") from None
        R, s, lam, w = self.range_max, self.sigma_hit, self.lambda_short, self.max_width
        k = rng.choice(4, size=shape, p=self.weights / self.weights.sum())
        redo = (k == 1) & (c == 0)
        if redo.any() and self.z_short < 1:  # z* = 0: short impossible, renormalised weights
            w3 = self.weights[[0, 2, 3]]
            k[redo] = np.array([0, 2, 3])[rng.choice(3, size=int(redo.sum()), p=w3 / w3.sum())]
        u = rng.random(shape)
        out = np.empty(shape)
        m = k == 0
        if m.any():
            cm = c[m]
            Fa, Fb = ndtr(-cm / s), ndtr((R - cm) / s)
            out[m] = np.clip(cm + s * ndtri(Fa + u[m] * (Fb - Fa)), 0.0, R)
        m = k == 1
        if m.any():
            cm = c[m]
            out[m] = np.minimum(-np.log1p(u[m] * np.expm1(-lam * cm)) / lam, cm)
        m = k == 2
        out[m] = R - w * u[m]
        m = k == 3
        out[m] = R * u[m]
        return out

    # ---------------------------------------------------------------- learning
    @classmethod
    def fit(cls, z, z_exp, range_max, *, groups=None, init=None, tol: float = 1e-6,
            max_iter: int = 200, max_width: float = 0.05, accelerate: bool = True) -> "BeamFit":
        """EM learning of the intrinsic parameters (Thrun et al. table 6.2,
        learn_intrinsic_parameters), one parameter set per distinct value of ``groups``.

        E-step: responsibilities e_k via :func:`log_mixture`. M-step: z_k = sum e_k / |Z|; sigma_hit
        and lambda_short maximise the expected log-likelihood *with* the truncation normalisers
        (the textbook closed forms sigma^2 = sum e (z - z*)^2 / sum e, lambda = sum e / sum e z are
        the starting point, then fixed-point / Newton steps on the exact stationarity equations).
        Stops when the change of the mean log-likelihood per reading between successive iterates
        is below ``tol``. ``accelerate`` (default) extrapolates the EM iterates by SQUAREM
        (Varadhan & Roland 2008), accepting a step only if it raises the likelihood; EM alone
        converges slowly on the short/rand split. ``n_iter`` counts E-steps.
        """
        R = positive_scalar("range_max", range_max)
        width = positive_scalar("max_width", max_width)
        if width > R:
            raise ValueError(f"max_width: must be <= range_max={R}, got {width}")
        z = as_finite("z", z, nonnegative=True, nonempty=True, ndim=1)
        c = as_finite("z_exp", z_exp, nonnegative=True, nonempty=True, ndim=1)
        if groups is not None:
            groups = np.asarray(groups)
            same_length(z=z, z_exp=c, groups=groups)
        else:
            same_length(z=z, z_exp=c)
        if (z > R).any():
            i = int(np.flatnonzero(z > R)[0])
            raise ValueError(f"z: value {z[i]} at index {i} exceeds range_max={R}")
        if (c > R).any():
            i = int(np.flatnonzero(c > R)[0])
            raise ValueError(f"z_exp: value {c[i]} at index {i} exceeds range_max={R} (an expected "
                             f"range beyond the sensor's reach: clip ray casting at range_max)")
        positive_scalar("tol", tol)
        if int(max_iter) < 1:
            raise ValueError(f"max_iter: must be >= 1, got {max_iter}")
        if groups is None:
            labels, g, G = None, None, 1
        else:
            labels, g = np.unique(groups, return_inverse=True)
            g = g.astype(np.intp).ravel()
            G = len(labels)
        _check_identifiable(z - c, g, labels)
        res = _em(z, c, R, width, g, G, labels, init, float(tol), int(max_iter), bool(accelerate))
        models = res.model.items() if isinstance(res.model, dict) else [(None, res.model)]
        for label, m in models:  # the hit Gaussian shrank onto single readings (likelihood unbounded)
            if m.sigma_hit < SIGMA_COLLAPSE * R:
                where = "" if label is None else f" (group {getattr(label, 'item', lambda: label)()!r})"
                raise ValueError(f"z, z_exp{where}: EM collapsed sigma_hit to {m.sigma_hit:.3g} m on "
                                 f"{res.n if label is None else int(np.sum(groups == label))} readings: the "
                                 f"readings do not determine the hit noise (too few distinct z - z_exp)")
        return res


# sigma_hit below this fraction of range_max (8 um at 8 m) is no sensor's noise but EM shrinking
# the hit Gaussian onto a few readings, where the mixture likelihood grows without bound
SIGMA_COLLAPSE = 1e-6


def _check_identifiable(d: np.ndarray, g: np.ndarray | None, labels) -> None:
    """Each group needs >= 2 distinct z - z_exp: on one reading, or identical ones, the maximum
    likelihood sigma_hit is 0 (the textbook EM "converges" onto its numerical floor)."""
    groups = [(None, d)] if g is None else [(labels[k], d[g == k]) for k in range(len(labels))]
    for label, dk in groups:
        if np.ptp(dk) == 0.0:
            where = "" if label is None else f" (group {getattr(label, 'item', lambda: label)()!r})"
            raise ValueError(f"z, z_exp{where}: {dk.size} reading(s), all with z - z_exp = {dk[0]:.6g}: "
                             f"sigma_hit is not identifiable (need readings that differ)")


@dataclass
class BeamFit:
    """Result of :meth:`BeamMixture.fit`: ``model`` (a BeamMixture, or a dict group -> BeamMixture
    when fitted with groups), ``loglik_history`` (total log-likelihood before each M-step and at
    the end), ``n_iter``, ``converged``."""

    model: BeamMixture | dict
    loglik_history: list = field(default_factory=list)
    n_iter: int = 0
    converged: bool = False
    n: int = 0

    @property
    def loglik(self) -> float:
        """Final total log-likelihood of the data under the fitted model(s)."""
        return float(self.loglik_history[-1])


# --------------------------------------------------------------------------------------------
# EM (table 6.2), vectorised over readings and groups
# --------------------------------------------------------------------------------------------
def _gsum(x: np.ndarray, g: np.ndarray | None, G: int) -> np.ndarray:
    if g is None:
        return np.array([x.sum()])
    return np.bincount(g, weights=x, minlength=G)


def _gather(p: np.ndarray, g: np.ndarray | None):
    return p[0] if g is None else p[g]


def _init_params(z, c, R, g, G, init):
    if init is None:
        r = np.abs(z - c)
        s0 = 1.4826 * np.median(r) if r.size else 0.1 * R
        s0 = float(np.clip(s0, 1e-3 * R, 0.2 * R))
        short = z[z < c]
        lam0 = 1.0 / max(float(np.mean(short)) if short.size else 0.25 * R, 1e-3 * R)
        w = np.array([0.7, 0.1, 0.1, 0.1])
        return np.tile(w, (G, 1)), np.full(G, s0), np.full(G, lam0)
    if isinstance(init, BeamMixture):
        init = init.params()
    w = mixture_weights(WEIGHT_NAMES, [init[k] for k in WEIGHT_NAMES])
    s = positive_scalar("init sigma_hit", init["sigma_hit"])
    lam = positive_scalar("init lambda_short", init["lambda_short"])
    return np.tile(w, (G, 1)), np.full(G, s), np.full(G, lam)


_CHUNK = 1 << 15  # E-step chunk: (4, chunk) doubles stay in cache, no 32 MB temporaries per pass


def _estep(z, c, r2, sig, lam, W, R, width, g, G, e_hit, e_short):
    """Chunked E-step: total log-likelihood, per-group sums of responsibilities (G, 4) and of
    e_hit (z - z*)^2; fills e_hit / e_short with the hit / short responsibilities."""
    n = z.size
    S = np.zeros((G, 4))
    Sr2 = np.zeros(G)
    ll = 0.0
    with np.errstate(divide="ignore"):
        logW = np.log(W)  # (G, 4)
    lc = np.empty((4, min(_CHUNK, n)))
    for lo in range(0, n, _CHUNK):
        sl = slice(lo, min(lo + _CHUNK, n))
        m = sl.stop - lo
        gk = None if g is None else g[sl]
        out = lc[:, :m]
        _component_logs(z[sl], c[sl], _gather(sig, gk), _gather(lam, gk), R, width, out=out)
        lw = logW[0] if g is None else logW[gk].T
        log_p, gam = log_mixture(lw, out)
        ll += float(_renorm_zero(log_p, c[sl], W[0, 1] if g is None else W[gk, 1]).sum())
        e_hit[sl] = gam[0]
        e_short[sl] = gam[1]
        for k in range(4):
            S[:, k] += _gsum(gam[k], gk, G)
        Sr2 += _gsum(gam[0] * r2[sl], gk, G)
    return ll, S, Sr2


def _em(z, c, R, width, g, G, labels, init, tol, max_iter, accelerate=True) -> BeamFit:
    n = z.size
    counts = _gsum(np.ones(n), g, G)
    r2 = (z - c) ** 2
    short_idx = np.flatnonzero((z <= c) & (c > 0))
    z_s, c_s = z[short_idx], c[short_idx]
    g_s = None if g is None else g[short_idx]
    e_hit, e_short = np.empty(n), np.empty(n)
    sig_min = 1e-9 * R

    def F(p):
        """One EM iteration: (log-likelihood at p, M-step parameters)."""
        W, sig, lam = p
        # ---- E-step
        ll, S, Sr2 = _estep(z, c, r2, sig, lam, W, R, width, g, G, e_hit, e_short)
        # ---- M-step: weights
        W = S / counts[:, None]
        # ---- sigma_hit: textbook weighted variance, then fixed point of the truncated stationarity
        #      sigma^2 = sum e r^2 / sum e (1 + (a phi(a) - b phi(b)) / Z)
        Sh = S[:, 0]
        ok = Sh > 0
        new_sig = sig.copy()
        new_sig[ok] = np.sqrt(np.maximum(Sr2[ok] / Sh[ok], sig_min ** 2))
        bidx = np.flatnonzero(_boundary_mask(c, float(new_sig.max()), R))
        c_b, e_b = c[bidx], e_hit[bidx]
        g_b = None if g is None else g[bidx]
        for _ in range(1 if bidx.size else 0):  # one step per EM iteration (generalised EM)
            a, b, Z = _gaussian_trunc_terms(c_b, _gather(new_sig, g_b), R)
            corr = np.where(Z > 0, (a * _phi(a) - b * _phi(b)) / np.where(Z > 0, Z, 1.0), 0.0)
            den = Sh + _gsum(e_b * corr, g_b, G)
            good = ok & (den > 0)
            new_sig[good] = np.sqrt(np.maximum(Sr2[good] / den[good], sig_min ** 2))
        # ---- lambda_short: Newton on the concave expected log-likelihood of the truncated
        #      exponential, h(l) = S/l - sum e z - sum e c / (e^{l c} - 1) = 0
        e_s = e_short[short_idx]
        Ss = S[:, 1]
        Sz = _gsum(e_s * z_s, g_s, G)
        okl = (Ss > 0) & (Sz > 0)
        new_lam = lam.copy()
        for _ in range(2):
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                em = -np.expm1(-_gather(new_lam, g_s) * c_s)      # 1 - e^{-l c}
                q = c_s * (1.0 - em) / em                          # c / (e^{l c} - 1)
            h = Ss / new_lam - Sz - _gsum(e_s * q, g_s, G)
            dh = -Ss / new_lam ** 2 + _gsum(e_s * q * q / (1.0 - em), g_s, G)
            with np.errstate(divide="ignore", invalid="ignore"):
                step = np.where(okl & (dh < 0) & np.isfinite(h) & np.isfinite(dh), h / dh, 0.0)
            cand = new_lam - step
            new_lam = np.where(cand > 0, cand, 0.5 * new_lam)
        return ll, (W, new_sig, np.clip(new_lam, 1e-9 / R, 1e9 / R))

    # SQUAREM (Varadhan & Roland 2008) on (log weights, log sigma, log lambda): two EM steps,
    # an extrapolated point, accepted only if it beats the plain EM step (so the likelihood
    # never decreases). accelerate=False is the plain EM of table 6.2.
    def T(p):
        W, sig, lam = p
        return np.concatenate([np.log(np.maximum(W, 1e-300)).ravel(), np.log(sig), np.log(lam)])

    def Tinv(v):
        lw = v[:4 * G].reshape(G, 4)
        W = np.exp(lw - lw.max(axis=1, keepdims=True))
        W /= W.sum(axis=1, keepdims=True)
        sig = np.clip(np.exp(np.clip(v[4 * G:5 * G], -700, 700)), sig_min, 1e3 * R)
        lam = np.clip(np.exp(np.clip(v[5 * G:], -700, 700)), 1e-9 / R, 1e9 / R)
        return W, sig, lam

    p0 = _init_params(z, c, R, g, G, init)
    hist: list[float] = []
    converged = False
    it = 1
    ll0, p1 = F(p0)
    hist.append(ll0)
    p = p1
    while it < max_iter:
        ll1, p2 = F(p1)
        it += 1
        if abs(ll1 - ll0) < tol * n:
            converged, p = True, p1
            hist.append(ll1)
            break
        hist.append(ll1)
        nxt = None
        if accelerate and it < max_iter:
            r = T(p1) - T(p0)
            v = T(p2) - T(p1) - r
            nv = float(np.linalg.norm(v))
            if nv > 0 and np.isfinite(nv):
                alpha = min(-float(np.linalg.norm(r)) / nv, -1.0)
                with np.errstate(over="ignore", invalid="ignore"):
                    q = Tinv(T(p0) - 2.0 * alpha * r + alpha * alpha * v)
                if all(np.isfinite(x).all() for x in q):
                    llq, q1 = F(q)
                    it += 1
                    if np.isfinite(llq) and llq >= ll1:
                        nxt = (llq, q, q1)
        if nxt is None:  # plain EM: p2 is the next iterate
            if it >= max_iter:
                p = p2
                break
            ll2, p3 = F(p2)
            it += 1
            nxt = (ll2, p2, p3)
        llx, px, px1 = nxt
        hist.append(llx)
        if abs(llx - hist[-2]) < tol * n:
            converged, p = True, px
            break
        ll0, p0, p1 = llx, px, px1
        p = p1
    if not converged:  # log-likelihood of the parameters returned
        hist.append(_estep(z, c, r2, *p[1:], p[0], R, width, g, G, e_hit, e_short)[0])
    W, sig, lam = p

    def make(k: int) -> BeamMixture:
        w = W[k] / W[k].sum()
        return BeamMixture(*map(float, w), sigma_hit=float(sig[k]), lambda_short=float(lam[k]),
                           range_max=R, max_width=width)

    model = make(0) if labels is None else {
        (lab.item() if hasattr(lab, "item") else lab): make(k) for k, lab in enumerate(labels)}
    return BeamFit(model=model, loglik_history=hist, n_iter=it, converged=converged, n=n)


# --------------------------------------------------------------------------------------------
def scan_loglik(model: BeamMixture, z, z_exp, *, subsample: int = 1, alpha: float = 1.0) -> np.ndarray:
    """Tempered beam-model log-likelihood of a whole scan,
        alpha * sum_{k = 0, s, 2s, ...} log p(z_k | z*_k),
    the product of Thrun et al. table 6.1 over every ``subsample``-th beam, raised to the power
    alpha in (0, 1] (against the overconfidence of treating beams as independent, sec. 6.3.4).
    Beams run along the last axis; leading axes of ``z_exp`` (e.g. particles) are kept."""
    if int(subsample) != subsample or subsample < 1:
        raise ValueError(f"subsample: must be an integer >= 1, got {subsample!r}")
    alpha = float(alpha)
    if not (np.isfinite(alpha) and 0.0 < alpha <= 1.0):
        raise ValueError(f"alpha: must be in (0, 1], got {alpha}")
    z = as_finite("z", z, nonnegative=True, nonempty=True)
    c = as_finite("z_exp", z_exp, nonnegative=True, nonempty=True)
    if z.shape[-1:] != c.shape[-1:]:
        raise ValueError(f"mismatched lengths: z has {z.shape[-1]} beams, z_exp has {c.shape[-1]}")
    s = int(subsample)
    return alpha * model.logpdf(z[..., ::s], c[..., ::s]).sum(axis=-1)


__all__ = ["BeamMixture", "BeamFit", "scan_loglik", "COMPONENTS", "WEIGHT_NAMES"]
