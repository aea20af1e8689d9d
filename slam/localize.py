"""Localization in a given map: Monte Carlo localization (MCL) with our measurement models.

The recursive Bayes filter bel(x_t) = eta p(z_t | x_t, m) int p(x_t | u_t, x_{t-1}) bel(x_{t-1}),
as a particle filter (Thrun, Burgard & Fox, *Probabilistic Robotics* 2005), one step per method
of :class:`MCL`::

    for each scan:
        predict     x_i ~ sample_motion_model_odometry(u_t, x_i)        (table 5.6, alpha1..4)
        if moved far enough since the last correction:
            correct     log w_i += log p(z_t | x_i, m)                   (any batch model of
                        factors.particles, e.g. the likelihood field, table 6.3)
                        w_slow, w_fast track the average likelihood      (augmented MCL, table 8.3)
            if the effective sample size fell below half:
                resample    low-variance resampling (table 4.4) of a KLD-sized set (Fox 2003),
                            a share max(0, 1 - w_fast / w_slow) drawn uniformly over free space
        estimate    weighted mean and covariance of the heaviest cluster of particles

The measurement model is any object with ``loglik(poses (N, 3), ranges (K,), angles (K,)) -> (N,)``
(``factors.particles.LikelihoodFieldBatch`` / ``BeamModelBatch``, or the sonar ring model).
MCL's laser parameters are Nav2 AMCL's defaults (the benchmark gives AMCL the same); the
factor-graph alternative (fixed-lag smoother over odometry and scan-to-map factors, started from
MCL once converged, :mod:`slam.localize_graph`) uses the end-point model learnt by EM on the log
itself (:func:`calibrate`: ``EndPointModel.fit`` at the poses of an MCL pass over the first scans).
The pipeline, :func:`localize`: model, calibrate, MCL or graph.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.special import logsumexp, ndtri

from factors.detection import wrap_angle
from factors.fields import DistanceField
from slam.se2 import compose, relative_pose


# ---------------------------------------------------------------------- configuration
@dataclass
class MotionNoise:
    """alpha1..alpha4 of Thrun et al. table 5.6 (rotation from rotation, rotation from translation,
    translation from translation, translation from rotation). Defaults: Nav2 AMCL's defaults
    (nav2_amcl ``alpha1``..``alpha4`` = 0.2, docs.nav2.org "AMCL" configuration guide)."""

    alpha1: float = 0.2
    alpha2: float = 0.2
    alpha3: float = 0.2
    alpha4: float = 0.2
    # heavy tail: this share of the particles moves with ``slip_scale`` times the noise std
    # (wheel slip, a bump: odometry that is wrong by far more than its Gaussian allows)
    slip_fraction: float = 0.1
    slip_scale: float = 5.0


@dataclass
class ParticleCount:
    """KLD-sampling (Fox 2003): enough particles that the K-L divergence between the sample-based
    and the true posterior stays below ``epsilon`` with probability ``1 - delta``; histogram bins of
    ``bin_xy`` x ``bin_xy`` m x ``bin_theta`` rad. Defaults: Nav2 AMCL's (pf_err 0.05, pf_z 0.99,
    bins 0.5 m / 10 deg, 500..2000 particles)."""

    min_particles: int = 500
    max_particles: int = 2000
    epsilon: float = 0.05
    delta: float = 0.01
    bin_xy: float = 0.5
    bin_theta: float = np.radians(10.0)


@dataclass
class Recovery:
    """Augmented MCL (Thrun et al. table 8.3): random particles at the rate max(0, 1 - w_fast/w_slow);
    0 < alpha_slow << alpha_fast. Defaults: the values suggested by the ROS amcl documentation
    (recovery_alpha_slow 0.001, recovery_alpha_fast 0.1). Off by default (plain MCL, as Nav2's
    defaults recovery_alpha_slow = recovery_alpha_fast = 0): on for global localization and the
    kidnapped robot."""

    enabled: bool = False
    alpha_slow: float = 0.001
    alpha_fast: float = 0.1


@dataclass
class MCLConfig:
    motion: MotionNoise = field(default_factory=MotionNoise)
    count: ParticleCount = field(default_factory=ParticleCount)
    recovery: Recovery = field(default_factory=Recovery)
    update_min_d: float = 0.02      # correct only after this translation (m) ...
    update_min_a: float = 0.02      # ... or rotation (rad) since the last correction
    resample_ess: float = 0.5       # resample when the effective sample size < this * N
    min_ess: float = 0.05           # adaptive tempering: a scan may not cut the ESS below this * N
    converged_xy: float = 0.2       # the filter calls itself converged below these std (m, rad)
    converged_theta: float = 0.1
    seed: int = 0
    progress: bool = True

    def check(self) -> "MCLConfig":
        c = self.count
        if int(c.min_particles) < 1 or int(c.max_particles) < int(c.min_particles):
            raise ValueError(f"particles: need 1 <= min_particles <= max_particles, got "
                             f"{c.min_particles}, {c.max_particles}")
        for name in ("alpha1", "alpha2", "alpha3", "alpha4"):
            v = getattr(self.motion, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"motion.{name}: must be a finite number >= 0, got {v!r}")
        if not 0 < c.epsilon < 1 or not 0 < c.delta < 1:
            raise ValueError(f"count: epsilon and delta must be in (0, 1), got {c.epsilon}, {c.delta}")
        r = self.recovery
        if r.enabled and not 0 < r.alpha_slow < r.alpha_fast <= 1:
            raise ValueError(f"recovery: need 0 < alpha_slow < alpha_fast <= 1, got {r.alpha_slow}, {r.alpha_fast}")
        if not 0 <= self.min_ess < 1:
            raise ValueError(f"min_ess: must be in [0, 1), got {self.min_ess}")
        if not 0 < self.resample_ess <= 1:
            raise ValueError(f"resample_ess: must be in (0, 1], got {self.resample_ess}")
        return self


# ---------------------------------------------------------------------- the building blocks
def sample_motion_model_odometry(particles: np.ndarray, odo_prev: np.ndarray, odo_now: np.ndarray,
                                 noise: MotionNoise, rng: np.random.Generator) -> np.ndarray:
    """Thrun et al. table 5.6 for all particles at once: decompose the odometry increment into
    rot1, trans, rot2, perturb each with zero-mean Gaussians of variance
        rot1: a1 rot1^2 + a2 trans^2,  trans: a3 trans^2 + a4 (rot1^2 + rot2^2),
        rot2: a1 rot2^2 + a2 trans^2,
    and apply them to every particle; a share ``slip_fraction`` of the particles draws its noise
    ``slip_scale`` times wider (a Gaussian scale mixture: the odometry's heavy tail). Below 1 cm of translation rot1 is taken as 0 (its atan2 is
    odometry noise), and a backward step uses the rotation to the reversed heading for the noise
    (as Nav2 AMCL does)."""
    dx, dy = odo_now[0] - odo_prev[0], odo_now[1] - odo_prev[1]
    trans = float(np.hypot(dx, dy))
    rot1 = 0.0 if trans < 0.01 else float(wrap_angle(np.arctan2(dy, dx) - odo_prev[2]))
    rot2 = float(wrap_angle(odo_now[2] - odo_prev[2] - rot1))
    # noise of a backward step: the smaller of rot1 and its reversal
    r1n = min(abs(rot1), abs(wrap_angle(rot1 - np.pi)))
    r2n = min(abs(rot2), abs(wrap_angle(rot2 - np.pi)))
    a = noise
    n = particles.shape[0]
    s_rot1 = np.sqrt(a.alpha1 * r1n ** 2 + a.alpha2 * trans ** 2)
    s_trans = np.sqrt(a.alpha3 * trans ** 2 + a.alpha4 * (r1n ** 2 + r2n ** 2))
    s_rot2 = np.sqrt(a.alpha1 * r2n ** 2 + a.alpha2 * trans ** 2)
    e = rng.standard_normal((3, n))
    if a.slip_fraction > 0:
        e[:, rng.random(n) < a.slip_fraction] *= a.slip_scale
    h1 = rot1 - s_rot1 * e[0]
    t = trans - s_trans * e[1]
    h2 = rot2 - s_rot2 * e[2]
    th = particles[:, 2] + h1
    out = np.empty_like(particles)
    out[:, 0] = particles[:, 0] + t * np.cos(th)
    out[:, 1] = particles[:, 1] + t * np.sin(th)
    out[:, 2] = wrap_angle(th + h2)
    return out


def low_variance_resample(weights: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of ``n`` draws by low-variance (systematic) resampling, Thrun et al. table 4.4:
    one random offset r in [0, 1/n), then the particles under r + k/n of the cumulative weights."""
    w = np.asarray(weights, dtype=float)
    c = np.cumsum(w)
    c /= c[-1]
    u = (rng.random() + np.arange(n)) / n
    return np.minimum(np.searchsorted(c, u, side="right"), w.size - 1)


def kld_bound(k: np.ndarray | int, epsilon: float, delta: float) -> np.ndarray:
    """Number of particles KLD-sampling needs for k occupied bins (Fox 2003, eq. 12 with the
    Wilson-Hilferty approximation of the chi-square quantile):
        n = (k - 1) / (2 eps) * (1 - 2/(9(k-1)) + sqrt(2/(9(k-1))) z_{1-delta})^3."""
    k = np.asarray(k, dtype=float)
    z = ndtri(1.0 - delta)
    km1 = np.maximum(k - 1.0, 1.0)
    b = 2.0 / (9.0 * km1)
    n = km1 / (2.0 * epsilon) * (1.0 - b + np.sqrt(b) * z) ** 3
    return np.where(k <= 1, 1.0, np.ceil(n))


def _ess_fraction(log_w: np.ndarray) -> float:
    w = np.exp(log_w - logsumexp(log_w))
    return float(1.0 / (np.sum(w * w) * w.size))


def adaptive_exponent(prior: np.ndarray, ll: np.ndarray, min_ess: float) -> float:
    """The largest beta in (0, 1] with ESS(prior + beta ll) >= min_ess N (bisection): adaptive
    tempering of sequential Monte Carlo (Jasra et al. 2011, "Inference for Levy-driven stochastic
    volatility models via adaptive sequential Monte Carlo"). A scan that would leave almost all
    weight on a handful of particles of a spread-out cloud (global localization) is applied only
    partly, against premature convergence to a wrong mode; a tracking filter keeps beta = 1."""
    finite = np.isfinite(ll)
    if not finite.all():
        ll = np.where(finite, ll, ll[finite].min() - 1e3)
    if min_ess <= 0 or _ess_fraction(prior + ll) >= min_ess:
        return 1.0
    lo, hi = 0.0, 1.0
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        if _ess_fraction(prior + mid * ll) >= min_ess:
            lo = mid
        else:
            hi = mid
    return max(lo, 1e-6)


def _bins(particles: np.ndarray, c: ParticleCount) -> np.ndarray:
    """One integer key per particle for its (x, y, theta) histogram bin."""
    ix = np.floor(particles[:, 0] / c.bin_xy).astype(np.int64)
    iy = np.floor(particles[:, 1] / c.bin_xy).astype(np.int64)
    it = np.floor((particles[:, 2] + np.pi) / c.bin_theta).astype(np.int64)
    return (ix * 1_000_003 + iy) * 1009 + it


def kld_sample(particles: np.ndarray, weights: np.ndarray, c: ParticleCount,
               rng: np.random.Generator, random_rate: float = 0.0, free=None) -> tuple[np.ndarray, int]:
    """KLD-sampling (Fox 2003, table 1) with low-variance draws and augmented MCL's random
    particles (Thrun et al. table 8.3): a sequence of max_particles draws, each one a uniform
    pose of ``free`` with probability ``random_rate`` and a resampled particle otherwise, visited
    in random order; keep the first n with n >= kld_bound(bins occupied so far) (and >= min).
    Random particles occupy new bins, so a high recovery rate also raises the particle count
    (as in AMCL's pf_update_resample). Returns (particles, number of random ones kept)."""
    idx = low_variance_resample(weights, c.max_particles, rng)
    rng.shuffle(idx)
    drawn = particles[idx]
    rand = np.zeros(drawn.shape[0], bool)
    if random_rate > 0 and free is not None:
        rand = rng.random(drawn.shape[0]) < random_rate
        drawn[rand] = free.sample(int(rand.sum()), rng)
    keys = _bins(drawn, c)
    _, first = np.unique(keys, return_index=True)
    new_bin = np.zeros(keys.size, bool)
    new_bin[first] = True
    k = np.cumsum(new_bin)                       # bins occupied by the first i+1 draws
    need = np.maximum(kld_bound(k, c.epsilon, c.delta), c.min_particles)
    ok = np.flatnonzero(np.arange(1, keys.size + 1) >= need)
    n = int(ok[0]) + 1 if ok.size else keys.size
    return drawn[:n], int(rand[:n].sum())


def weighted_estimate(particles: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted mean (circular mean for theta) and covariance (theta deviations wrapped)."""
    w = weights / weights.sum()
    th = np.arctan2(w @ np.sin(particles[:, 2]), w @ np.cos(particles[:, 2]))
    mean = np.array([w @ particles[:, 0], w @ particles[:, 1], th])
    d = particles - mean
    d[:, 2] = wrap_angle(d[:, 2])
    cov = (d * w[:, None]).T @ d
    return mean, cov


def cluster_estimate(particles: np.ndarray, weights: np.ndarray, c: ParticleCount
                     ) -> tuple[np.ndarray, np.ndarray]:
    """The estimate of a possibly multi-modal cloud: weighted mean / covariance of the heaviest
    cluster, clusters being the connected sets of occupied histogram bins (26-neighbourhood,
    theta wrapping around), as AMCL reports its heaviest kd-tree cluster."""
    from scipy import ndimage
    ix = np.floor(particles[:, 0] / c.bin_xy).astype(np.int64)
    iy = np.floor(particles[:, 1] / c.bin_xy).astype(np.int64)
    nt = int(np.ceil(2 * np.pi / c.bin_theta))
    it = np.floor((wrap_angle(particles[:, 2]) + np.pi) / c.bin_theta).astype(np.int64) % nt
    ix -= ix.min()
    iy -= iy.min()
    if ix.max() * iy.max() * nt > 20_000_000:      # a cloud spread over a huge map: no clusters
        return weighted_estimate(particles, weights)
    occ = np.zeros((ix.max() + 1, iy.max() + 1, nt), bool)
    occ[ix, iy, it] = True
    lab, n = ndimage.label(occ, structure=np.ones((3, 3, 3), bool))
    if n > 1:                                      # join clusters across theta = +-pi
        a, b = lab[:, :, 0].ravel(), lab[:, :, -1].ravel()
        parent = np.arange(n + 1)
        for u, v in {(int(u), int(v)) for u, v in zip(a, b) if u and v and u != v}:
            while parent[u] != u:
                u = parent[u]
            while parent[v] != v:
                v = parent[v]
            parent[max(u, v)] = min(u, v)
        for k in range(n + 1):
            r = k
            while parent[r] != r:
                r = parent[r]
            parent[k] = r
        lab = parent[lab]
    pl = lab[ix, iy, it]
    best = np.argmax(np.bincount(pl, weights=weights))
    sel = pl == best
    return weighted_estimate(particles[sel], weights[sel])


class FreeSpace:
    """Uniform poses over the free cells of an occupancy grid (global localization, injection)."""

    def __init__(self, free: np.ndarray, resolution: float, origin) -> None:
        ii, jj = np.nonzero(np.asarray(free, bool))
        if ii.size == 0:
            raise ValueError("free: the map has no free cell")
        self.cells = np.stack([ii, jj], axis=1)
        self.resolution = float(resolution)
        self.origin = np.asarray(origin, dtype=float)[:2]

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        k = rng.integers(0, self.cells.shape[0], n)
        u = rng.random((n, 3))
        x = self.origin[0] + (self.cells[k, 1] + u[:, 0]) * self.resolution
        y = self.origin[1] + (self.cells[k, 0] + u[:, 1]) * self.resolution
        return np.stack([x, y, (2.0 * u[:, 2] - 1.0) * np.pi], axis=1)


# ---------------------------------------------------------------------- the filter
class MCL:
    """Augmented, KLD-sampling Monte Carlo localization (see the module docstring)."""

    def __init__(self, model, free: FreeSpace, config: MCLConfig | None = None) -> None:
        self.cfg = (config or MCLConfig()).check()
        self.model = model
        self.free = free
        self.rng = np.random.default_rng(self.cfg.seed)
        self.particles = np.zeros((0, 3))
        self.log_w = np.zeros(0)
        self.log_w_slow: float | None = None
        self.log_w_fast: float | None = None
        self.since_update = np.zeros(2)
        self.updates = 0
        self.injected = 0
        self.beta = 1.0

    # ------------------------------------------------------------------ initialisation
    def start_at(self, pose, cov) -> None:
        """Known start: max_particles drawn from N(pose, cov)."""
        n = self.cfg.count.max_particles
        p = self.rng.multivariate_normal(np.asarray(pose, float), np.asarray(cov, float), n)
        p[:, 2] = wrap_angle(p[:, 2])
        self._set(p)

    def start_uniform(self, n: int | None = None) -> None:
        """Global localization: n (default max_particles) poses uniform over free space."""
        self._set(self.free.sample(n or self.cfg.count.max_particles, self.rng))

    def _set(self, p: np.ndarray) -> None:
        self.particles = p
        self.log_w = np.full(p.shape[0], -np.log(p.shape[0]))
        self.since_update[:] = np.inf      # the first scan corrects

    @property
    def weights(self) -> np.ndarray:
        w = np.exp(self.log_w - self.log_w.max())
        return w / w.sum()

    # ------------------------------------------------------------------ the steps
    def predict(self, odo_prev: np.ndarray, odo_now: np.ndarray) -> None:
        """Motion update with the odometry increment (Thrun et al. table 5.6)."""
        d = relative_pose(odo_prev, odo_now)[0]
        if not np.any(d):
            return
        self.particles = sample_motion_model_odometry(self.particles, odo_prev, odo_now,
                                                      self.cfg.motion, self.rng)
        self.since_update += (np.hypot(d[0], d[1]), abs(d[2]))

    def due(self) -> bool:
        """Correct only after the robot moved (repeated scans of a still robot are not independent)."""
        d, a = self.since_update
        return bool(d >= self.cfg.update_min_d or a >= self.cfg.update_min_a)

    def correct(self, ranges: np.ndarray, angles: np.ndarray) -> None:
        """Importance weights w_i *= p(z | x_i, m); track w_slow / w_fast of the average
        likelihood w_avg = sum_i w_i p(z | x_i) (table 8.3, lines 5-8, in log space)."""
        ll = self.model.loglik(self.particles, ranges, angles)
        if not np.isfinite(ll).any():
            raise ValueError("correct: the measurement model gives no particle a finite log-likelihood")
        ll = np.where(np.isfinite(ll), ll, -np.inf)
        prior = self.log_w - logsumexp(self.log_w)
        self.beta = adaptive_exponent(prior, ll, self.cfg.min_ess)
        ll = self.beta * ll
        log_avg = float(logsumexp(prior + ll))                  # log sum_i w_i p(z | x_i)
        self.log_w = prior + ll
        self.log_w -= logsumexp(self.log_w)
        per_beam = log_avg
        r = self.cfg.recovery
        if self.log_w_slow is None:
            self.log_w_slow = self.log_w_fast = per_beam
        else:
            self.log_w_slow = float(np.logaddexp(np.log1p(-r.alpha_slow) + self.log_w_slow,
                                                 np.log(r.alpha_slow) + per_beam))
            self.log_w_fast = float(np.logaddexp(np.log1p(-r.alpha_fast) + self.log_w_fast,
                                                 np.log(r.alpha_fast) + per_beam))
        self.since_update[:] = 0.0
        self.updates += 1

    def injection_rate(self) -> float:
        """max(0, 1 - w_fast / w_slow) of augmented MCL (0 when recovery is disabled)."""
        if not self.cfg.recovery.enabled or self.log_w_slow is None:
            return 0.0
        return max(0.0, 1.0 - float(np.exp(self.log_w_fast - self.log_w_slow)))

    def ess(self) -> float:
        w = self.weights
        return float(1.0 / np.sum(w * w))

    def resample(self, force: bool = False) -> bool:
        """KLD-sized low-variance resampling plus random injection, when the ESS is low."""
        rate = self.injection_rate()
        n = self.particles.shape[0]
        if not force and rate <= 0 and self.ess() >= self.cfg.resample_ess * n:
            return False
        new, m = kld_sample(self.particles, self.weights, self.cfg.count, self.rng, rate, self.free)
        self.injected += m
        if m:      # restart the short-term average after an injection (AMCL restarts both),
            self.log_w_fast = self.log_w_slow   # else the random particles' low likelihood runs away
        self._set_resampled(new)
        return True

    def _set_resampled(self, p: np.ndarray) -> None:
        self.particles = p
        self.log_w = np.full(p.shape[0], -np.log(p.shape[0]))

    def estimate(self) -> tuple[np.ndarray, np.ndarray]:
        """Pose estimate and its covariance (the heaviest cluster's weighted mean / covariance)."""
        return cluster_estimate(self.particles, self.weights, self.cfg.count)

    def converged(self, cov: np.ndarray) -> bool:
        c = self.cfg
        return bool(np.sqrt(max(cov[0, 0], cov[1, 1])) < c.converged_xy
                    and np.sqrt(cov[2, 2]) < c.converged_theta)

    def step(self, odo_prev: np.ndarray | None, odo_now: np.ndarray, ranges: np.ndarray,
             angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One scan: predict, correct and resample when due, estimate."""
        if odo_prev is not None:
            self.predict(odo_prev, odo_now)
        if self.due():
            self.correct(ranges, angles)
            est = self.estimate()
            self.resample()
            return est
        return self.estimate()


# ---------------------------------------------------------------------- a run over a log
@dataclass
class LocalizationResult:
    stamps: list[str]
    poses: np.ndarray                 # (N, 3) estimate per scan
    covariances: np.ndarray           # (N, 3, 3)
    particles: np.ndarray             # (N,) particle count per scan
    converged: np.ndarray             # (N,) bool: the filter's own convergence test
    seconds: float
    snapshots: dict = field(default_factory=dict)   # scan index -> particles (n, 3)
    stats: dict = field(default_factory=dict)


@dataclass
class Scan:
    """The part of a laser scan localization needs."""
    stamp: str
    ranges: np.ndarray
    angles: np.ndarray
    max_range: float = np.inf


def run_mcl(mcl: MCL, scans: list, odometry: np.ndarray, *, start=None, start_cov=None,
            snapshots: tuple[int, ...] = (), progress: bool | None = None) -> LocalizationResult:
    """MCL over a log: ``start`` (x, y, theta) with ``start_cov`` for tracking, None for global
    localization (uniform over free space). ``scans`` have ``stamp``, ``ranges``, ``angles``."""
    t0 = time.perf_counter()
    n = len(scans)
    odometry = np.asarray(odometry, dtype=float)
    if odometry.shape != (n, 3):
        raise ValueError(f"odometry: expected shape {(n, 3)}, got {odometry.shape}")
    if start is None:
        mcl.start_uniform()
    else:
        mcl.start_at(start, np.diag([0.1, 0.1, 0.05]) ** 2 if start_cov is None else start_cov)
    poses, covs = np.empty((n, 3)), np.empty((n, 3, 3))
    count, conv = np.empty(n, int), np.empty(n, bool)
    snaps = {}
    show = mcl.cfg.progress if progress is None else progress
    it = range(n)
    if show:
        from tqdm import tqdm
        it = tqdm(it, desc="mcl", unit="scan", file=sys.stderr, mininterval=1.0)
    for i in it:
        s = scans[i]
        count[i] = mcl.particles.shape[0]
        poses[i], covs[i] = mcl.step(odometry[i - 1] if i else None, odometry[i], s.ranges, s.angles)
        conv[i] = mcl.converged(covs[i])
        if i in snapshots:
            snaps[i] = mcl.particles.copy()
    return LocalizationResult([s.stamp for s in scans], poses, covs, count, conv,
                              time.perf_counter() - t0, snaps,
                              {"updates": mcl.updates, "injected": mcl.injected})


def kidnapped(scans: list, odometry: np.ndarray, at: int, to: int) -> tuple[list, np.ndarray, np.ndarray]:
    """The kidnapped robot: scans[:at] followed by scans[to:], the robot carried from where it
    was at scan ``at - 1`` to where it is at scan ``to`` without its odometry noticing (a zero
    increment there; every other increment is the log's own). Returns (scans, odometry,
    order) with ``order`` the original index of each scan (for the reference)."""
    n = len(scans)
    if not 0 < int(at) < int(to) < n:
        raise ValueError(f"kidnapped: need 0 < at < to < {n} scans, got at={at}, to={to}")
    odometry = np.asarray(odometry, dtype=float)
    order = np.r_[np.arange(0, at), np.arange(to, n)]
    inc = relative_pose(odometry[order[:-1]], odometry[order[1:]])
    inc[at - 1] = 0.0                                  # the jump the odometry did not see
    out = np.empty((order.size, 3))
    out[0] = odometry[0]
    for k in range(1, order.size):
        out[k] = compose(out[k - 1:k], inc[k - 1:k])[0]
    return [scans[i] for i in order], out, order


# ---------------------------------------------------------------------- the measurement model
@dataclass
class SensorConfig:
    """The measurement model: ``model`` "field" (likelihood field, table 6.3) or "beam" (table
    6.1, ray cast); ``beams`` per scan used (evenly subsampled to at most this; Nav2 AMCL's
    max_beams 60); tempering ``alpha``; field clamp ``max_dist`` (Nav2's
    laser_likelihood_max_dist 2 m). MCL's noise parameters are Nav2 AMCL's defaults
    (z_hit 0.5, z_short 0.05, z_max 0.05, z_rand 0.5, sigma_hit 0.2 m, lambda_short 0.1; weights
    renormalised to sum to 1); EM on the first ``calibration_scans`` scans of the log
    (:func:`calibrate`) learns the end-point model of the graph method's scan factors."""

    model: str = "field"
    beams: int = 60
    alpha: float = 0.2
    max_dist: float = 2.0
    min_range: float = 0.05
    calibration_scans: int = 300
    sigma_hit: float = 0.2
    z_hit: float = 0.5
    z_short: float = 0.05
    z_max: float = 0.05
    z_rand: float = 0.5
    lambda_short: float = 0.1

    def check(self) -> "SensorConfig":
        if self.model not in ("field", "beam"):
            raise ValueError(f"model: expected 'field' or 'beam', got {self.model!r}")
        if int(self.beams) < 1:
            raise ValueError(f"beams: must be >= 1, got {self.beams!r}")
        if not 0 < self.alpha <= 1:
            raise ValueError(f"alpha: tempering exponent must be in (0, 1], got {self.alpha!r}")
        if int(self.calibration_scans) < 0:
            raise ValueError(f"calibration_scans: must be >= 0, got {self.calibration_scans!r}")
        return self


def map_distance_field(grid, max_dist: float):
    """The likelihood field of a map: outside obstacles the distance to the nearest occupied cell
    (DistanceField's EDT), inside them the depth below their surface layer, EDT to the nearest
    free cell minus one cell. The plain field is 0 everywhere inside an obstacle, so an end point
    may sink into a wall at no cost: scans then slide toward the walls ahead of the robot (the
    pose runs ahead by up to a wall's thickness). Occupied surface cells stay at 0, where a
    map built from end points puts them."""
    from scipy import ndimage
    occ = np.asarray(grid.occupied(), bool)
    res = float(grid.resolution)
    if not occ.any():
        return DistanceField(occ, res, grid.origin, max_dist=max_dist)
    outside = ndimage.distance_transform_edt(~occ, sampling=res)
    inside = np.maximum(ndimage.distance_transform_edt(occ, sampling=res) - res, 0.0) if (~occ).any() \
        else np.full(occ.shape, max_dist)
    d = np.minimum(np.where(occ, inside, outside), max_dist)
    return DistanceField.from_distance(d, res, grid.origin, max_dist=max_dist)


def subsample_for(n_beams: int, beams: int) -> int:
    """Every k-th beam so that at most ``beams`` of ``n_beams`` are used."""
    return max(1, int(np.ceil(n_beams / int(beams))))


def make_model(grid, cfg: SensorConfig, range_max: float, n_beams: int, field_=None,
               params: dict | None = None):
    """The batch measurement model of ``cfg`` on ``grid`` (an OccupancyGrid), with the noise
    parameters ``params`` (default: cfg's initial ones)."""
    from factors.beam import BeamMixture
    from factors.fields import DistanceField, EndPointModel
    from factors.particles import BeamModelBatch, LikelihoodFieldBatch
    sub = subsample_for(n_beams, cfg.beams)
    if cfg.model == "field":
        f = field_ if field_ is not None else map_distance_field(grid, cfg.max_dist)
        if params is None:
            w = cfg.z_hit + cfg.z_rand
            params = dict(sigma_hit=cfg.sigma_hit, z_hit=cfg.z_hit / w, z_rand=cfg.z_rand / w)
        m = EndPointModel(sigma_hit=params["sigma_hit"], z_hit=params["z_hit"], z_rand=params["z_rand"],
                          z_max=params.get("z_max", 0.0), max_dist=cfg.max_dist, range_max=range_max)
        return LikelihoodFieldBatch(f, m, subsample=sub, alpha=cfg.alpha, min_range=cfg.min_range)
    if params is None:
        w = np.array([cfg.z_hit, cfg.z_short, cfg.z_max, cfg.z_rand])
        w = w / w.sum()
        params = dict(z_hit=w[0], z_short=w[1], z_max=w[2], z_rand=w[3], sigma_hit=cfg.sigma_hit,
                      lambda_short=cfg.lambda_short)
    m = BeamMixture(**{k: float(params[k]) for k in ("z_hit", "z_short", "z_max", "z_rand",
                                                    "sigma_hit", "lambda_short")}, range_max=range_max)
    return BeamModelBatch(m, grid, subsample=sub, alpha=cfg.alpha)


def fit_model(model, scans: list, poses: np.ndarray) -> dict:
    """EM of a likelihood field's end-point model (``EndPointModel.fit``) on the end-point
    distances of ``scans`` seen from ``poses``: sigma_hit, z_hit, z_rand (max-range beams skipped)."""
    from factors.fields import EndPointModel
    d = []
    for s, p in zip(scans, poses):
        local = model.endpoints_local(s.ranges, s.angles)
        d.append(model.distances(p[None], local)[0])
    d = np.clip(np.concatenate(d), 0.0, model.model.max_dist)
    m = model.model
    fitted, _ = EndPointModel.fit(d, m.max_dist, m.range_max, init={"z_hit": m.z_hit, "sigma_hit": m.sigma_hit})
    return dict(sigma_hit=fitted.sigma_hit, z_hit=fitted.z_hit, z_rand=fitted.z_rand, n=int(d.size))


# ---------------------------------------------------------------------- the pipeline
@dataclass
class LocalizeConfig:
    """``method`` "mcl" or "graph" (slam.localize_graph: fixed-lag smoother started from MCL);
    the known start is N(start, diag(start_sigma^2)) (m, m, rad)."""
    sensor: SensorConfig = field(default_factory=SensorConfig)
    mcl: MCLConfig = field(default_factory=MCLConfig)
    method: str = "mcl"
    graph: object = None                    # slam.localize_graph.GraphConfig (None: its defaults)
    start_sigma: tuple = (0.1, 0.1, 0.05)


@dataclass
class Localization:
    result: LocalizationResult
    model: object
    calibration: dict


def localize(grid, scans: list, odometry: np.ndarray, config: LocalizeConfig | None = None, *,
             start=None, snapshots: tuple[int, ...] = ()) -> Localization:
    """Localize a log in a given map (an OccupancyGrid): the measurement model, its EM
    calibration on the first scans, then MCL (or the fixed-lag smoother started from MCL) over
    the whole log from a known ``start`` pose, or global (``start=None``)."""
    cfg = config or LocalizeConfig()
    cfg.sensor.check()
    if cfg.method not in ("mcl", "graph"):
        raise ValueError(f"method: expected 'mcl' or 'graph', got {cfg.method!r}")
    range_max = max(float(s.max_range) for s in scans)
    # readings beyond the sensor's maximum (SICK no-returns, 81.83 m in the Intel log) are
    # max-range readings: the beam model scores them as such, the likelihood field skips them
    scans = [Scan(s.stamp, np.minimum(s.ranges, range_max), s.angles, range_max) for s in scans]
    free = FreeSpace(grid.free(), grid.resolution, grid.origin)
    model = make_model(grid, cfg.sensor, range_max, scans[0].ranges.size)
    calib = calibrate(model, free, scans, odometry, cfg, start) if cfg.method == "graph" else \
        {"scans": 0, "params": None}                 # MCL runs on Nav2's laser parameters
    start_cov = np.diag(np.square(cfg.start_sigma))
    mcl = MCL(model, free, cfg.mcl)
    if cfg.method == "mcl":
        result = run_mcl(mcl, scans, odometry, start=start, start_cov=start_cov, snapshots=snapshots)
    else:
        result = _run_graph(grid, model, mcl, calib, scans, odometry, cfg, start, start_cov, range_max,
                            snapshots)
    return Localization(result, model, calib)


def _run_graph(grid, model, mcl, calib, scans, odometry, cfg, start, start_cov, range_max, snapshots):
    from slam.localize_graph import GraphConfig, GraphLocalizer, run_graph
    gc = cfg.graph or GraphConfig(progress=cfg.mcl.progress)
    fld = model.field if hasattr(model, "field") else map_distance_field(grid, cfg.sensor.max_dist)
    params = calib.get("params") or {"sigma_hit": cfg.sensor.sigma_hit,
                                     "z_hit": cfg.sensor.z_hit / (cfg.sensor.z_hit + cfg.sensor.z_rand)}
    loc = GraphLocalizer(fld, params["sigma_hit"], params["z_hit"], range_max, cfg.mcl.motion, gc,
                         min_range=cfg.sensor.min_range)
    return run_graph(mcl, loc, scans, odometry, start=start, start_cov=start_cov, snapshots=snapshots)


class _Grid:
    """A GridView seen as an OccupancyGrid (occupied() as a method)."""
    def __init__(self, g) -> None:
        self.g, self.resolution, self.origin = g, g.resolution, g.origin

    def occupied(self) -> np.ndarray:
        return self.g.occupied


def first_convergence(mcl: MCL, scans: list, odometry: np.ndarray) -> tuple | None:
    """Global localization until the filter first calls itself converged (its covariance test,
    after at least one correction): (scan index, estimate, covariance), or None."""
    mcl.start_uniform()
    for i, s in enumerate(scans):
        est, cov = mcl.step(odometry[i - 1] if i else None, odometry[i], s.ranges, s.angles)
        if mcl.updates > 0 and mcl.converged(cov):
            return i, est, cov
    return None


def calibrate(model, free: FreeSpace, scans: list, odometry: np.ndarray, cfg: LocalizeConfig,
              start) -> dict:
    """EM of the likelihood field's end-point model (EndPointModel.fit) at the poses of an MCL
    pass over the first ``calibration_scans`` scans (only those where that filter had converged):
    the scan-to-map factors of the graph method use it. Global localization (``start`` None):
    the same tracking pass, from the scan where global MCL first converged, at its estimate and
    covariance (the poses of a cloud still spread over the map would widen the fit).
    Returns {"scans", "params" or None, "from_scan" (None: global MCL never converged)}."""
    from factors.fields import DistanceField, EndPointModel
    from factors.particles import LikelihoodFieldBatch
    n = min(int(cfg.sensor.calibration_scans), len(scans))
    if n == 0:
        return {"scans": 0, "params": None, "from_scan": 0}
    first, start_cov = 0, np.diag(np.square(cfg.start_sigma))
    if start is None:
        found = first_convergence(MCL(model, free, cfg.mcl), scans, odometry)
        if found is None:
            return {"scans": 0, "params": None, "from_scan": None}
        first, start, start_cov = found
        n = min(n, len(scans) - first)
    mcl = MCL(model, free, cfg.mcl)
    res = run_mcl(mcl, scans[first:first + n], odometry[first:first + n], start=start,
                  start_cov=start_cov, progress=False)
    ok = np.flatnonzero(res.converged)
    if ok.size < 10:
        return {"scans": int(ok.size), "params": None, "from_scan": first}
    ok_scans = [scans[first + i] for i in ok]
    lf = model
    if not isinstance(model, LikelihoodFieldBatch):
        f = map_distance_field(_Grid(model.grid), cfg.sensor.max_dist)
        lf = LikelihoodFieldBatch(f, EndPointModel(sigma_hit=cfg.sensor.sigma_hit, z_hit=0.5, z_rand=0.5,
                                                   max_dist=cfg.sensor.max_dist,
                                                   range_max=model.model.range_max),
                                  subsample=model.subsample, min_range=cfg.sensor.min_range)
    params = fit_model(lf, ok_scans, res.poses[ok])
    return {"scans": int(ok.size), "seconds": res.seconds, "params": params, "from_scan": first}


__all__ = ["MotionNoise", "ParticleCount", "Recovery", "MCLConfig", "MCL", "FreeSpace",
           "sample_motion_model_odometry", "low_variance_resample", "kld_bound", "kld_sample",
           "weighted_estimate", "cluster_estimate", "run_mcl", "LocalizationResult", "Scan",
           "kidnapped", "SensorConfig", "map_distance_field", "make_model", "fit_model", "LocalizeConfig", "Localization", "localize", "calibrate",
           "first_convergence"]
