"""Self-tuning mixture noise: EM on the residuals of a solved graph, re-solve, repeat.

API
---
``selftune(graph, initial, noise, factor_indices=None, *, method="lm", max_rounds=10,
           tol=1e-3, em_max_iter=100, graduated=True, prior_nu=2.0, posterior_variance=True,
           x_steps="irls", x_iterations=1, variance_samples=8, progress=False,
           **optimize_kwargs) -> SelfTuneResult``
    ``noise`` may also be a list of models (e.g. one for bearing factors, one for range factors),
    ``factor_indices`` then a list of index lists; each group is refitted on its own residuals
    and ``SelfTuneResult.noise`` is the list of refitted models.
    ``graph``: a gtsam.NonlinearFactorGraph whose mixture factors carry ``noise.model()`` (found
    by identity unless ``factor_indices`` is given; they are re-noised by
    ``cloneWithNewNoiseModel``), or a callable ``build(noise) -> (graph, factor_indices)`` (needed
    for CustomFactors, which gtsam cannot clone).
    ``noise``: a factors.noise model with ``.fit(residuals)`` (GaussianUniform, ScaleMixture,
    MaxMixture).
``SelfTuneResult(values, noise, rounds, loglik_history, noise_history, results, converged)``.
``em_bearing_range(base_graph, initial, readings, mixture, fit=True, ...) -> SelfTuneResult``:
    MAP under the joint hit / short / rand mixture of range-bearing readings
    (factors.noise.BearingRangeMixture) by EM, x-steps in gtsam's own BearingRangeFactor2D.

The loop (the libRSF idea of Pfeifer et al. 2021 for GTSAM), from the start a GTSAM user has:
    0. graduated start: each inlier component as wide as the residuals at the initial estimate
       (``wide_start``: 1.4826 x their median absolute value, half inliers), so dead reckoning
       lies inside the inlier basin; EM narrows it as the estimate improves (GNC's continuation,
       Yang et al. 2020, with the schedule given by the data instead of a fixed factor);
    1. an x-step with the current mixture: ``x_steps="irls"`` (default) takes ``x_iterations``
       Levenberg-Marquardt steps of the IRLS system, i.e. what gtsam's LM does on the mixture
       factors, vectorised: one C++ linearisation of the mixture factors cloned with Unit noise
       (every residual and Jacobian, ``_Probe``) and one of the others, the IRLS weights from
       the mixtures, one sparse LU per step (``_System``) and no Python call per factor;
       a generalised EM (an x-step need only raise the likelihood): the start's x-step runs to
       convergence (gtsam's relative tolerance), so EM narrows the mixtures from the optimum of
       the wide problem; each later round takes ``x_iterations`` steps, and the best round is
       iterated to convergence at the end. ``"solve"`` (and graphs gtsam cannot re-noise: CustomFactors)
       solves the rebuilt graph with slam.optimize(``method``) each round;
    2. E-step + M-step on the measurement residuals r_i = h_i(x) - z_i: ``noise.fit`` runs EM
       whose responsibilities come from factors.mixture.log_mixture — the same numbers the
       factors use as IRLS weights; MAP-EM guards against variance collapse: E[r_i^2] =
       r_i^2 + J_i Sigma J_i^T (``residual_variances``, the estimate's own uncertainty) and a
       weak conjugate prior on each sigma (factors.noise.SigmaPrior); with IRLS x-steps Sigma is
       the inverse of the last x-step's H (the same noise, one step behind in x, so the same
       fixed point; 8 samples: the M-step only sums them);
    3. the next x-step with the refitted mixture from the current estimate;
    stop when the joint log-likelihood  sum_i log p(r_i) - (other factors' error)  improves by
    less than ``tol`` per measurement, or after ``max_rounds``; the best round is returned.
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field
from typing import Callable

import gtsam
import numpy as np

from factors.noise import SigmaPrior
from slam.optimize import LAMBDA_INITIAL, LAMBDA_MAX, OptimizeResult, optimize



@dataclass
class SelfTuneResult:
    values: gtsam.Values
    noise: object
    rounds: int
    loglik_history: list[float] = field(default_factory=list)
    noise_history: list = field(default_factory=list)
    results: list[OptimizeResult] = field(default_factory=list)
    converged: bool = False

    def __str__(self) -> str:
        return (f"selftune: {self.rounds} rounds, log-likelihood {self.loglik_history[0]:.6g} -> "
                f"{max(self.loglik_history):.6g}, {'converged' if self.converged else 'capped'}; "
                f"noise {self.noise!r}")


def _find_indices(graph: gtsam.NonlinearFactorGraph, model) -> list[int]:
    out = []
    for i in range(graph.size()):
        f = graph.at(i)
        if f is not None and hasattr(f, "noiseModel") and f.noiseModel() is model:
            out.append(i)
    return out


def _renoise(graph: gtsam.NonlinearFactorGraph, groups: list[list[int]], noises) -> gtsam.NonlinearFactorGraph:
    which = {}
    for k, idx in enumerate(groups):
        for i in idx:
            which[i] = noises[k].model()
    g = gtsam.NonlinearFactorGraph()
    for i in range(graph.size()):
        f = graph.at(i)
        if i in which:
            try:
                f = f.cloneWithNewNoiseModel(which[i])
            except RuntimeError as e:
                raise TypeError(f"graph: factor {i} ({type(f).__name__}) cannot be re-noised by gtsam "
                                f"({e}); pass graph as a callable build(noise) -> (graph, indices)") from None
        g.add(f)
    return g


def residuals(graph: gtsam.NonlinearFactorGraph, indices: list[int], values: gtsam.Values) -> np.ndarray:
    """(n, dim) unwhitened residuals h(x) - z of the factors at ``indices``."""
    return np.array([np.atleast_1d(graph.at(i).unwhitenedError(values)) for i in indices])


def _sparse(lin: gtsam.GaussianFactorGraph, values: gtsam.Values, rows: int | None = None,
            dims_cache: dict | None = None):
    """gtsam's sparse Jacobian of ``lin``: (A as scipy CSR with columns in sorted-key order, b,
    sorted keys, their dimensions); ``rows`` when known (trailing zero rows are not listed);
    ``dims_cache``: a dict keeping the key dimensions between calls on one graph."""
    from scipy import sparse

    ij = lin.sparseJacobian_()
    keys = sorted(lin.keys())                       # sparseJacobian_'s column order: sorted keys
    sig = (len(keys), keys[0] if keys else None, keys[-1] if keys else None)
    dims = dims_cache.get(sig) if dims_cache is not None else None
    if dims is None:
        zero = values.zeroVectors()
        dims = [int(zero.at(k).size) for k in keys]
        if dims_cache is not None:
            dims_cache[sig] = dims
    col = int(sum(dims))
    i = ij[0].astype(np.int64) - 1
    j = ij[1].astype(np.int64) - 1
    if rows is None:
        rows = int(i.max()) + 1 if i.size else 0
    on_b = j == col
    b = np.zeros(rows)
    b[i[on_b]] = ij[2][on_b]
    A = sparse.csr_matrix((ij[2][~on_b], (i[~on_b], j[~on_b])), shape=(rows, col))
    return A, b, keys, dims


def _rhs(lin: gtsam.GaussianFactorGraph, rows: int, cols: int) -> np.ndarray:
    """b of a linearised graph of ``cols`` variable columns (the column after them in gtsam's
    sparse Jacobian)."""
    ij = lin.sparseJacobian_()
    last = ij[1].astype(np.int64) == cols + 1
    b = np.zeros(rows)
    b[ij[0][last].astype(np.int64) - 1] = ij[2][last]
    return b


class _Probe:
    """The mixture factors of a graph cloned with Unit noise: one C++ linearisation at x gives
    every residual r_i = h_i(x) - z_i (= -b of the Unit JacobianFactor) and every unwhitened
    Jacobian J_i, in place of a Python call per factor."""

    def __init__(self, graph: gtsam.NonlinearFactorGraph, groups: list[list[int]]):
        self.graph = gtsam.NonlinearFactorGraph()
        self.blocks: list[tuple[int, int, int]] = []        # (first row, n factors, dim) per group
        units: dict[int, object] = {}
        row = 0
        for idx in groups:
            d = int(graph.at(idx[0]).dim()) if idx else 1
            self.blocks.append((row, len(idx), d))
            for i in idx:
                f = graph.at(i)
                if int(f.dim()) != d:
                    raise ValueError(f"factor_indices: factor {i} has dimension {f.dim()}, its group {d}")
                if d not in units:
                    units[d] = gtsam.noiseModel.Unit.Create(d)
                self.graph.add(f.cloneWithNewNoiseModel(units[d]))
                row += d
        self.rows = row
        self._dims: dict = {}

    @classmethod
    def of(cls, graph: gtsam.NonlinearFactorGraph, groups: list[list[int]]) -> "_Probe | None":
        """The probe, or None when gtsam cannot clone a factor (CustomFactors)."""
        try:
            return cls(graph, groups)
        except RuntimeError:
            return None

    def linearize(self, values: gtsam.Values):
        """(residuals (n, dim) per group, (unwhitened Jacobian J as CSR, sorted keys of its
        columns, their dimensions)) at ``values``."""
        A, b, keys, dims = _sparse(self.graph.linearize(values), values, self.rows, self._dims)
        return self._split(b), (A, keys, dims)

    def _split(self, b: np.ndarray) -> list[np.ndarray]:
        return [-b[r0:r0 + n * d].reshape(n, d) for r0, n, d in self.blocks]


def _loglik(other: gtsam.NonlinearFactorGraph, values, noises, rs) -> float:
    """Joint log-likelihood up to a parameter-free constant: mixture terms exactly (their
    logpdf on the residuals), the other factors through -error (their noise does not change)."""
    lp = -float(other.error(values))
    for nz, r in zip(noises, rs):
        lp += float(np.sum(nz.logpdf(r if nz.dim > 1 else r[:, 0])))
    return lp


def _others(graph: gtsam.NonlinearFactorGraph, groups: list[list[int]]) -> gtsam.NonlinearFactorGraph:
    """The factors of ``graph`` outside the mixture groups."""
    mixed = {i for idx in groups for i in idx}
    g = gtsam.NonlinearFactorGraph()
    for i in range(graph.size()):
        if i not in mixed:
            g.add(graph.at(i))
    return g


def _whitened_jacobian(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values):
    """gtsam's whitened sparse Jacobian A of ``graph`` at ``values`` (scipy CSC), with each key's
    column offset and dimension."""
    A, _, keys, d = _sparse(graph.linearize(values), values)
    A = A.tocsc()
    dims = dict(zip(keys, d))
    offset = dict(zip(keys, np.concatenate([[0], np.cumsum(d)[:-1]]).astype(int).tolist()))
    return A, offset, dims


def _factorize(H):
    """Sparse LU of the symmetric positive definite information H: the minimum-degree ordering
    on H's own pattern (MMD_AT_PLUS_A: ~4x less fill than COLAMD for a pose chain seeing a few
    landmarks), diagonal pivots (symmetric mode; H needs no pivoting)."""
    from scipy.sparse.linalg import splu
    return splu(H, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})


def log_det_information(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> float | None:
    """log det H, H = A^T A (the Gauss-Newton information at ``values``): the Laplace evidence
    log p(z) ~ -error(x*) - 0.5 log det H + sum of the factors' normalisers. None when singular."""
    A, _, _ = _whitened_jacobian(graph, values)
    try:
        lu = _factorize((A.T @ A).tocsc())
    except RuntimeError:
        return None
    d = np.abs(lu.U.diagonal())
    return float(np.sum(np.log(d))) if np.all(d > 0) and np.all(np.isfinite(d)) else None


def residual_variances(graph: gtsam.NonlinearFactorGraph, groups: list[list[int]], values: gtsam.Values,
                       samples: int = 32, seed: int = 0, probe=None) -> list[np.ndarray] | None:
    """Var(h_i(x)) = J_i Sigma J_i^T for each factor of each group, (n, dim) per group: the part
    of E[r_i^2] that the estimate's own uncertainty adds. Sigma = H^-1, H = A^T A of the graph
    linearised at ``values`` (gtsam's whitened sparse Jacobian A); estimated from ``samples``
    draws dx = H^-1 A^T e, e ~ N(0, I) (so Cov dx = H^-1, pose-landmark cross-covariances kept,
    no marginal formed), seeded; J_i is the unwhitened Jacobian (all of them from one
    linearisation of the Unit-noise clones, ``_Probe``). None when H is singular or a factor
    cannot be cloned (CustomFactors). ``probe``: a ``_Probe.linearize(values)[1]`` to reuse."""
    if probe is None:
        p = _Probe.of(graph, groups)
        if p is None:
            return None
        probe = p.linearize(values)[1]
    J, jkeys, jdims = probe
    A, offset, dims = _whitened_jacobian(graph, values)
    rows = A.shape[0]
    try:
        lu = _factorize((A.T @ A).tocsc())
    except RuntimeError:
        return None
    rng = np.random.default_rng(int(seed))
    dx = lu.solve(np.asarray(A.T @ rng.standard_normal((rows, int(samples)))))   # (col, samples)
    if not np.isfinite(dx).all():
        return None
    cols = np.concatenate([np.arange(offset[k], offset[k] + d) for k, d in zip(jkeys, jdims)])
    v = np.mean(np.asarray(J @ dx[cols]) ** 2, axis=1)
    out, r0 = [], 0
    for idx in groups:
        d = int(graph.at(idx[0]).dim()) if idx else 1
        out.append(v[r0:r0 + len(idx) * d].reshape(len(idx), d))
        r0 += len(idx) * d
    return out


@dataclass
class _Point:
    """The linearised graph at one estimate: mixture residuals per group and their unwhitened
    Jacobian J, the other factors' whitened Jacobian A_o, right-hand side b_o and error."""
    values: gtsam.Values
    rs: list[np.ndarray]
    J: object
    A_o: object
    b_o: np.ndarray
    other_error: float


HALVINGS = (1.0, 0.5)
LAMBDA_TRIALS = 5      # damping increases per x-step before it counts as converged
LAMBDA_FLOOR = 1e-9


class _System:
    """The graph as one sparse least-squares system, assembled from two C++ linearisations (the
    Unit-noise ``_Probe`` of the mixture factors and the other factors with their own noise).
    With the mixtures' IRLS weights W (responsibilities / sigma^2, factors.mixture.log_mixture)
    H = A_o^T A_o + J^T W J is both the Gauss-Newton matrix of an IRLS x-step (what one LM
    iteration of gtsam on the mixture factors solves) and the information whose inverse gives
    the posterior samples of ``variances``: one sparse factorisation, no Python call per factor."""

    def __init__(self, probe: _Probe, others: gtsam.NonlinearFactorGraph, values: gtsam.Values):
        self.probe, self.others = probe, others
        keys = sorted(set(probe.graph.keyVector()) | set(others.keyVector()))
        zero = values.zeroVectors()
        self.keys = keys
        self.dims = [int(zero.at(k).size) for k in keys]
        off = np.concatenate([[0], np.cumsum(self.dims)]).astype(int)
        self.offsets = off[:-1].tolist()
        self.offset = dict(zip(keys, self.offsets))
        self.ncol = int(off[-1])
        self._cols: dict = {}
        self._dims: dict = {}
        self.lam = LAMBDA_INITIAL
        pkeys = set(probe.graph.keyVector())
        self.probe_cols = int(sum(d for k, d in zip(keys, self.dims) if k in pkeys))

    def _global(self, M, keys, dims):
        """M (columns: its own graph's sorted keys) with the system's columns."""
        from scipy import sparse
        sig = tuple(keys)
        cols = self._cols.get(sig)
        if cols is None:
            cols = (np.concatenate([np.arange(self.offset[k], self.offset[k] + d) for k, d in zip(keys, dims)])
                    if keys else np.zeros(0, dtype=int))
            self._cols[sig] = cols
        return sparse.csr_matrix((M.data, cols[M.indices], M.indptr), shape=(M.shape[0], self.ncol))

    def residuals_at(self, values: gtsam.Values) -> tuple[list[np.ndarray], float, gtsam.GaussianFactorGraph]:
        """What a trial step needs: the mixture residuals and the other factors' error (and the
        probe's linearisation, kept for ``at``)."""
        lin = self.probe.graph.linearize(values)
        return (self.probe._split(_rhs(lin, self.probe.rows, self.probe_cols)), float(self.others.error(values)),
                lin)

    def at(self, values: gtsam.Values, lin: gtsam.GaussianFactorGraph | None = None) -> _Point:
        from scipy import sparse
        if lin is None:
            rs, (J, jk, jd) = self.probe.linearize(values)
        else:
            J, b, jk, jd = _sparse(lin, values, self.probe.rows, self.probe._dims)
            rs = self.probe._split(b)
        if self.others.size():
            A_o, b_o, ok, od = _sparse(self.others.linearize(values), values, None, self._dims)
            A_o = self._global(A_o, ok, od)
        else:
            A_o, b_o = sparse.csr_matrix((0, self.ncol)), np.zeros(0)
        return _Point(values, rs, self._global(J, jk, jd), A_o, b_o, float(self.others.error(values)))

    def probe_blocks_rs(self, noises) -> list[range]:
        """One placeholder per mixture factor of each group (their counts)."""
        return [range(n) for _, n, _ in self.probe.blocks]

    @staticmethod
    def loglik(pt: _Point, noises) -> float:
        """The joint log-likelihood of ``_loglik`` at the point."""
        lp = -pt.other_error
        for nz, r in zip(noises, pt.rs):
            lp += float(np.sum(nz.logpdf(r if nz.dim > 1 else r[:, 0])))
        return lp

    @staticmethod
    def _weights(pt: _Point, noises) -> np.ndarray:
        """Per-row IRLS weight of the mixture rows: gamma-weighted 1 / (c_k sigma)^2."""
        return np.concatenate([(nz.weights_irls(r if nz.dim > 1 else r[:, 0]).reshape(-1, 1)
                                / nz.sigma[None, :] ** 2).ravel() for nz, r in zip(noises, pt.rs)])

    def _information(self, pt: _Point, w: np.ndarray):
        from scipy import sparse
        return (pt.A_o.T @ pt.A_o + pt.J.T @ sparse.diags(w) @ pt.J).tocsc()

    def retract(self, values: gtsam.Values, dx: np.ndarray) -> gtsam.Values:
        vv = gtsam.VectorValues()
        for k, o, d in zip(self.keys, self.offsets, self.dims):
            vv.insert(k, dx[o:o + d])
        return values.retract(vv)

    def x_step(self, pt: _Point, noises, min_gain: float = 0.0) -> tuple[_Point, float, bool, "_Factor"]:
        """One Levenberg-Marquardt step of the IRLS system at fixed noise: minimise
        sum_o |A_o dx - b_o|^2 + sum_i w_i |J_i dx + r_i|^2 + lambda |dx|^2, lambda as gtsam's LM
        keeps it (from 1e-5, x10 on a step that lowers the joint log-likelihood, /10 on one that
        raises it, carried from step to step). Returns (the new point or pt, its
        log-likelihood, whether it moved, the factorisation at pt). No step when the undamped
        quadratic model predicts a gain below ``min_gain`` (converged)."""
        from scipy import sparse
        w = self._weights(pt, noises)
        b_m = -np.concatenate([r.ravel() for r in pt.rs])
        H = self._information(pt, w)
        g = pt.A_o.T @ pt.b_o + pt.J.T @ (w * b_m)
        base = self.loglik(pt, noises)
        q_base = -0.5 * float(w @ b_m ** 2) - pt.other_error   # the E-step's Q at pt
        eye = sparse.identity(self.ncol, format="csc")
        fac = _Factor(pt, w, None, 0.0)
        for _ in range(LAMBDA_TRIALS):
            try:
                lu = _factorize((H + self.lam * eye).tocsc())
            except RuntimeError:
                self.lam *= 10.0
                continue
            if fac.lu is None:
                fac = _Factor(pt, w, lu, self.lam, float(H.diagonal().min()))
            dx = lu.solve(g)
            pred = float(g @ dx) - 0.5 * float(dx @ (H @ dx))
            if not np.isfinite(dx).all():
                self.lam *= 10.0
                continue
            if pred <= min_gain:
                return pt, base, False, fac
            for scale in HALVINGS:   # the step, then half of it: a second trial without a new LU
                x_new = self.retract(pt.values, scale * dx)
                rs, other, lin = self.residuals_at(x_new)
                q = -0.5 * float(w @ np.concatenate([r.ravel() for r in rs]) ** 2) - other
                if q > q_base:       # EM: Q rises => the log-likelihood rises (Jensen)
                    ll = self.loglik(_Point(x_new, rs, None, None, None, other), noises)
                    if scale == 1.0 and q - q_base > 0.5 * pred:   # the model held: trust it more
                        self.lam = max(self.lam / 10.0, LAMBDA_FLOOR)
                    return self.at(x_new, lin), ll, True, fac
            self.lam = min(self.lam * 10.0, LAMBDA_MAX)
        return pt, base, False, fac

    def variances(self, fac: "_Factor", samples: int, seed: int = 0) -> list[np.ndarray] | None:
        """``residual_variances`` from the factorisation of an x-step: Var(J_i dx),
        dx = H^-1 A^T e, e ~ N(0, I), with J, A, H of the point that step started from."""
        pt, w = fac.point, fac.w
        lu = fac.lu
        # the posterior needs the undamped H; a damping below 1e-5 of every diagonal entry of
        # H moves the summed variances by < 0.1 % (MR.CLAM stress: lambda 1e-2 on diag >= 4450)
        if lu is None or fac.lam > 1e-5 * fac.min_diag:
            try:
                lu = _factorize(self._information(pt, w))
            except RuntimeError:
                return None
        rng = np.random.default_rng(int(seed))
        rhs = pt.A_o.T @ rng.standard_normal((pt.A_o.shape[0], int(samples))) + \
            pt.J.T @ (np.sqrt(w)[:, None] * rng.standard_normal((pt.J.shape[0], int(samples))))
        dx = lu.solve(np.asarray(rhs))
        if not np.isfinite(dx).all():
            return None
        v = np.mean(np.asarray(pt.J @ dx) ** 2, axis=1)
        return [v[r0:r0 + n * d].reshape(n, d) for r0, n, d in self.probe.blocks]


@dataclass
class _Factor:
    """The sparse LU of H at a point with the IRLS weights it was formed with (None: singular)."""
    point: _Point
    w: np.ndarray
    lu: object
    lam: float
    min_diag: float = 0.0


def spread(r: np.ndarray) -> np.ndarray:
    """Robust per-dimension spread of residuals (n, dim): 1.4826 x the median absolute value
    (the Gaussian sigma that median implies; outliers move it little)."""
    r = np.asarray(r, dtype=float).reshape(len(r), -1)
    return np.maximum(1.4826 * np.median(np.abs(r), axis=0), 1e-12)


def wide_start(noise, r: np.ndarray):
    """The graduated start: the inlier component as wide as the residuals at the initial
    estimate (never narrower than the model given), half of the readings inliers."""
    s = np.maximum(spread(r), noise.sigma)
    w = noise.weights * (0.5 / noise.weights.sum()) if noise.outlier_density > 0 else noise.weights
    return noise._replace(s, noise.scales, w)


def refit(noise, r: np.ndarray, prior=None, max_iter: int = 100, variance=None, two_starts: bool = True):
    """The M-step of one round: EM on the residuals r from two starts, the current model and
    ``wide_start`` at the spread of r (a wide Gaussian that explains every residual is a fixed
    point EM leaves only slowly); the fit of higher (MAP) log-likelihood wins. ``variance``:
    the residuals' variance from the estimate's uncertainty (``residual_variances``).
    ``two_starts=False``: EM from the current model only (plain EM)."""
    kw = dict(max_iter=max_iter, prior=prior, variance=variance)
    fits = [noise.fit(r, **kw)]
    if two_starts:
        fits.append(wide_start(noise._replace(np.full(noise.dim, 1e-12), noise.scales, noise.weights), r).fit(r, **kw))
    if len(fits) == 1:
        return fits[0]
    rr = r if noise.dim > 1 else r[:, 0]
    score = [float(np.sum(f.logpdf(rr))) + (prior.log_density(f.sigma) if prior is not None else 0.0)
             for f in fits]
    return fits[int(np.argmax(score))]


def selftune(graph, initial: gtsam.Values, noise, factor_indices=None, *,
             method: str = "lm", max_rounds: int = 10, tol: float = 1e-3, em_max_iter: int = 100,
             graduated: bool = True, prior_nu: float = 2.0, posterior_variance: bool = True,
             x_steps: str = "irls", x_iterations: int | None = 1, variance_samples: int = 8,
             progress: bool = False, verbose: bool = False, **optimize_kwargs) -> SelfTuneResult:
    """Alternate optimisation and EM refits of ``noise`` (see module docstring).

    ``graduated`` (default): before the first solve each mixture is replaced by ``wide_start``
    on the residuals at ``initial``, so a start far from the optimum (dead reckoning) sits inside
    the inlier basin; EM then narrows it round by round as the estimate improves. ``prior_nu``:
    MAP-EM with a weak conjugate prior (factors.noise.SigmaPrior, ``prior_nu`` pseudo-residuals
    at the sigma of the model given, not at the graduated start) against variance collapse; 0 = plain ML EM. ``posterior_variance``
    (default): the M-step takes E[r^2] = r^2 + J Sigma J^T (``residual_variances``), EM with
    the estimate as a latent variable (Laplace); without it an estimate that bends to fit the
    readings (one bearing per pose, a free heading) drives sigma to 0; ``variance_samples``
    draws estimate it. ``x_steps``: "irls" (vectorised LM steps of the IRLS system, module
    docstring; ``method`` and the optimiser arguments other than ``max_iterations`` are then
    unused) or "solve" (slam.optimize(method, **optimize_kwargs) per round; also taken when a
    mixture factor cannot be cloned). ``x_iterations``: IRLS steps per round after the first,
    which runs to convergence (generalised EM: a
    round's x-step need only raise the likelihood, not reach its optimum, so EM refits the noise
    while the estimate moves instead of after each full solve); the best round is then iterated
    to convergence at its noise (at most ``max_iterations`` steps; the last entry of
    ``results`` / ``loglik_history`` / ``noise_history``); None: every round to convergence.
    ``tol``: stop when a round raises the joint log-likelihood by less than ``tol`` per mixture
    factor. A ``build`` callable is called once on the IRLS path: its factors' measurement
    functions must not depend on the noise."""
    if int(max_rounds) < 1:
        raise ValueError(f"max_rounds: must be >= 1, got {max_rounds}")
    if not math.isfinite(tol) or tol < 0:
        raise ValueError(f"tol: must be a finite number >= 0, got {tol}")
    if x_steps not in ("irls", "solve"):
        raise ValueError(f"x_steps: expected 'irls' or 'solve', got {x_steps!r}")
    if x_iterations is not None and int(x_iterations) < 1:
        raise ValueError(f"x_iterations: must be >= 1 or None, got {x_iterations}")
    if int(variance_samples) < 1:
        raise ValueError(f"variance_samples: must be >= 1, got {variance_samples}")
    multi = isinstance(noise, (list, tuple))
    noises0 = list(noise) if multi else [noise]
    if not noises0:
        raise ValueError("noise: empty list")
    for nz in noises0:
        if not hasattr(nz, "fit") or not hasattr(nz, "model"):
            raise TypeError(f"noise: expected a factors.noise mixture with fit() and model(), got {type(nz).__name__}")

    if callable(graph) and not isinstance(graph, gtsam.NonlinearFactorGraph):
        user_build = graph

        def build(nzs):
            g, idx = user_build(nzs if multi else nzs[0])
            return g, ([list(x) for x in idx] if multi else [list(idx)])
    else:
        if not isinstance(graph, gtsam.NonlinearFactorGraph):
            raise TypeError(f"graph: expected gtsam.NonlinearFactorGraph or a callable, got {type(graph).__name__}")
        base_graph = graph
        if factor_indices is None:
            groups = [_find_indices(graph, nz.model()) for nz in noises0]
        else:
            groups = [list(x) for x in factor_indices] if multi else [list(factor_indices)]
        if len(groups) != len(noises0):
            raise ValueError(f"factor_indices: {len(groups)} index lists for {len(noises0)} noise models")
        for k, idx in enumerate(groups):
            if not idx:
                raise ValueError(f"factor_indices: no factor of the graph carries noise model {k}; pass the indices")
            for i in idx:
                if not 0 <= i < graph.size():
                    raise ValueError(f"factor_indices: {i} out of range for a graph of {graph.size()} factors")

        def build(nzs):
            if all(a is b for a, b in zip(nzs, noises0)):
                return base_graph, groups
            return _renoise(base_graph, groups, nzs), groups

    fixed_aux = None
    if not (callable(graph) and not isinstance(graph, gtsam.NonlinearFactorGraph)):
        fixed_aux = (_Probe.of(graph, groups), _others(graph, groups))   # re-noising keeps both

    def aux_of(g, groups_):
        """(probe of the mixture factors or None, graph of the other factors)."""
        return fixed_aux if fixed_aux is not None else (_Probe.of(g, groups_), _others(g, groups_))

    # the prior sits at the sigmas of the models given (the user's nominal noise), not at the
    # graduated start's width: nu pseudo-residuals of the wide spread would hold sigma up
    # (sigma^2 >= nu s_wide^2 / n, e.g. 0.06 rad instead of 0.02 on MR.CLAM's bearings)
    priors = [SigmaPrior(nz.sigma, prior_nu) if prior_nu > 0 else None for nz in noises0]
    g, groups_ = build(noises0)
    aux = aux_of(g, groups_)
    n = max(sum(len(idx) for idx in groups_), 1)
    em = _EM(priors, em_max_iter, graduated, posterior_variance, int(variance_samples), tol * n,
             int(max_rounds), progress, verbose, float(optimize_kwargs.get("rel_tol", 1e-5)),
             float(optimize_kwargs.get("abs_tol", 1e-5)))
    if x_steps == "irls" and aux[0] is not None:
        system = _System(aux[0], aux[1], initial)
        out = em.run_irls(system, initial, noises0, x_iterations,
                          int(optimize_kwargs.get("max_iterations", 100)))
    else:
        out = em.run_solves(build, aux_of, g, groups_, aux, initial, noises0, method, optimize_kwargs)
    rounds, hist, noise_hist, results, values, best_noise, converged = out
    unwrap = (lambda x: x) if multi else (lambda x: x[0])
    return SelfTuneResult(values, unwrap(best_noise), rounds, hist, [unwrap(x) for x in noise_hist],
                          results, converged)


@dataclass
class _EM:
    """The round loop of ``selftune``: E-step + MAP M-step (``refit``), then an x-step, until a
    round gains less than ``gain_tol``; two x-step engines (``run_irls``, ``run_solves``)."""
    priors: list
    em_max_iter: int
    graduated: bool
    posterior_variance: bool
    samples: int
    gain_tol: float
    max_rounds: int
    progress: bool
    verbose: bool
    rel_tol: float = 1e-5
    abs_tol: float = 1e-5

    def refit(self, noises, rs, var):
        return [refit(nz, r, pr, self.em_max_iter, None if var is None else v, two_starts=self.graduated)
                for nz, r, pr, v in zip(noises, rs, self.priors, var or [None] * len(noises))]

    def _bar(self):
        if not self.progress:
            return None
        from tqdm import tqdm
        return tqdm(total=self.max_rounds, desc="selftune", file=sys.stderr, leave=False)

    def _report(self, bar, rounds, ll, new):
        if bar is not None:
            bar.update(1)
            bar.set_postfix_str(f"loglik={ll:.6g}")
        if self.verbose:
            print(f"  selftune round {rounds}: loglik {ll:.9g} noise {new!r}", file=sys.stderr)

    def run_irls(self, system: "_System", initial, noises, x_iterations, polish_steps):
        """Graphs of gtsam's own factors: each x-step is ``x_iterations`` vectorised IRLS steps
        (``_System.x_step``: the weights from the refitted mixtures, one sparse solve each; a
        generalised EM, the step need only raise the likelihood); the best round's estimate is
        then iterated to convergence at its noise (last entry of the histories)."""
        k_round = polish_steps if x_iterations is None else int(x_iterations)

        def gtsam_rule(nzs):
            """gtsam's LM convergence: a step gains less than rel_tol x the graph's error
            (error = sum of n log p(0) over the mixtures - log-likelihood; scale-free, so it
            also holds for the flat likelihood of a wide start)."""
            lp0 = sum(len(r) * nz._lp0 for nz, r in zip(nzs, system.probe_blocks_rs(nzs)))
            return lambda ll: max(self.rel_tol * max(lp0 - ll, 0.0), self.abs_tol)

        def advance(pt, nzs, steps, threshold):
            """Up to ``steps`` x-steps at noise nzs, fewer once a step gains less than
            threshold(log-likelihood) or none raises it: (point, log-likelihood, OptimizeResult
            with error = -log-likelihood, last factorisation)."""
            t0 = time.perf_counter()
            ll0 = ll = system.loglik(pt, nzs)
            it, done, fac = 0, False, None
            for _ in range(int(steps)):
                thr = threshold(ll)
                pt, new, ok, fac = system.x_step(pt, nzs, thr)
                it += 1
                done = (not ok) or new - ll < thr
                ll = new
                if done:
                    break
            return pt, ll, OptimizeResult(pt.values, it, -ll0, -ll, time.perf_counter() - t0, done,
                                          "irls", "scipy"), fac

        pt = system.at(initial)
        cur = [wide_start(nz, r) for nz, r in zip(noises, pt.rs)] if self.graduated else list(noises)
        # the start's x-step runs to convergence: EM narrows the mixtures only from the optimum
        # of the wide problem (else a landmark still far off is called an outlier and stays)
        pt, ll, res, fac = advance(pt, cur, polish_steps, gtsam_rule(cur))
        hist, noise_hist, results = [ll], [cur], [res]
        best = (ll, pt, cur)
        bar, rounds, converged = self._bar(), 0, False
        for _ in range(self.max_rounds):
            rounds += 1
            # H of the last x-step (the same noise, one step behind in x: the same fixed point)
            var = system.variances(fac, self.samples) if self.posterior_variance else None
            new = self.refit(cur, pt.rs, var)
            pt, ll, res, fac = advance(pt, new, k_round, gtsam_rule(new))
            hist.append(ll)
            noise_hist.append(new)
            results.append(res)
            self._report(bar, rounds, ll, new)
            if ll > best[0]:
                best = (ll, pt, new)
            improved, cur = ll - hist[-2], new
            if abs(improved) < self.gain_tol:   # a round that lost is no convergence: go on
                converged = True
                break
        if bar is not None:
            bar.close()
        pt, ll, res, _ = advance(best[1], best[2], polish_steps, lambda ll: self.gain_tol)
        hist.append(ll)
        noise_hist.append(best[2])
        results.append(res)
        if ll >= best[0]:
            best = (ll, pt, best[2])
        return rounds, hist, noise_hist, results, best[1].values, best[2], converged

    def run_solves(self, build, aux_of, g, groups_, aux, initial, noises, method, optimize_kwargs):
        """Graphs gtsam cannot re-noise (CustomFactors, through ``build``): each x-step is a
        full slam.optimize solve of the rebuilt graph from the current estimate."""

        def measure(g, groups_, values):
            return [residuals(g, idx, values) for idx in groups_]

        cur = list(noises)
        if self.graduated:
            cur = [wide_start(nz, r) for nz, r in zip(cur, measure(g, groups_, initial))]
            g, groups_ = build(cur)
            aux = aux_of(g, groups_)
        res = optimize(g, initial, method, **optimize_kwargs)
        values = res.values
        rs = measure(g, groups_, values)
        hist, noise_hist, results = [_loglik(aux[1], values, cur, rs)], [cur], [res]
        best = (hist[0], values, cur)
        bar, rounds, converged = self._bar(), 0, False
        for _ in range(self.max_rounds):
            rounds += 1
            var = residual_variances(g, groups_, values, samples=self.samples) if self.posterior_variance else None
            new = self.refit(cur, rs, var)
            g, groups_ = build(new)
            aux = aux_of(g, groups_)
            res = optimize(g, values, method, **optimize_kwargs)
            rs = measure(g, groups_, res.values)
            ll = _loglik(aux[1], res.values, new, rs)
            hist.append(ll)
            noise_hist.append(new)
            results.append(res)
            self._report(bar, rounds, ll, new)
            if ll > best[0]:
                best = (ll, res.values, new)
            improved, cur, values = ll - hist[-2], new, res.values
            if abs(improved) < self.gain_tol:   # a round that lost is no convergence: go on
                converged = True
                break
        if bar is not None:
            bar.close()
        return rounds, hist, noise_hist, results, best[1], best[2], converged


# ------------------------------------------------------------------------------------------
# EM with the joint hit / short / rand mixture of range-bearing readings
# ------------------------------------------------------------------------------------------
def em_bearing_range(base_graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, readings,
                     mixture, *, fit: bool = True, max_rounds: int = 30, tol: float = 1e-5,
                     method: str = "lm", body_T_sensor=None, verbose: bool = False,
                     em_steps: int = 1, anneal: float = 1.0, anneal_rate: float = 0.5,
                     **optimize_kwargs) -> SelfTuneResult:
    """MAP estimate under factors.noise.BearingRangeMixture by EM.

    ``base_graph``: the other factors (priors, odometry); ``readings``: (pose_key, point_key,
    bearing, range) tuples. Each round: E-step responsibilities g = mixture.responsibilities
    (log_mixture) at the current estimate; M-step of the mixture parameters (``fit``); x-step:
    base_graph + gtsam's own BearingRangeFactor2D per reading with Diagonal sigmas
    (s_b / sqrt(g_hit + g_short), s_r / sqrt(g_hit)) — the expected complete-data negative
    log-likelihood, all in C++ factors — solved by slam.optimize from the current estimate.
    ``em_steps`` M-steps of the mixture per round (1 = plain EM, which lets the sigmas shrink
    together with the estimate: a continuation from a broad start). Stops when the mixture
    log-likelihood (+ base factors' -error) improves by < ``tol`` per reading; returns the best
    round. ``anneal`` > 1: graduated continuation (as in GNC): round k uses the sigmas multiplied
    by max(1, anneal * anneal_rate^k), so early rounds see a wide inlier basin; convergence is
    only declared once the factor has reached 1. (The short component's 1/z* normaliser is evaluated in the
    E-step and the likelihood, and held fixed in the x-step.)"""
    from factors import landmark as lmf

    if int(max_rounds) < 1:
        raise ValueError(f"max_rounds: must be >= 1, got {max_rounds}")
    rd = list(readings)
    if not rd:
        raise ValueError("readings: empty")
    keys_x = [int(r[0]) for r in rd]
    keys_l = [int(r[1]) for r in rd]
    bear = np.array([float(r[2]) for r in rd])
    rng_ = np.array([float(r[3]) for r in rd])
    unit = gtsam.noiseModel.Unit.Create(2)
    probes = [lmf.bearing_range_factor_2d(kx, kl, b, z, unit, body_T_sensor=body_T_sensor)
              for kx, kl, b, z in zip(keys_x, keys_l, bear, rng_)]

    def resid(values):
        r = np.array([f.unwhitenedError(values) for f in probes])
        return r[:, 0], r[:, 1]

    def loglik(values, mix, rb, rr):
        return float(np.sum(mix.logpdf(rb, rr, rng_))) - float(base_graph.error(values))

    def x_step(values, mix, rb, rr):
        sig = mix.irls_sigmas(rb, rr, rng_)
        g = gtsam.NonlinearFactorGraph(base_graph)
        for kx, kl, b, z, s in zip(keys_x, keys_l, bear, rng_, sig):
            g.add(lmf.bearing_range_factor_2d(kx, kl, b, z, gtsam.noiseModel.Diagonal.Sigmas(s),
                                              body_T_sensor=body_T_sensor))
        return optimize(g, values, method, **optimize_kwargs)

    values = gtsam.Values(initial)
    mix = mixture
    rb, rr = resid(values)
    hist = [loglik(values, mix, rb, rr)]
    noise_hist = [mix]
    results: list[OptimizeResult] = []
    best = (hist[0], values, mix)
    converged = False
    rounds = 0
    n = len(rd)
    if not math.isfinite(anneal) or anneal < 1:
        raise ValueError(f"anneal: must be >= 1, got {anneal}")
    if not 0 < anneal_rate < 1:
        raise ValueError(f"anneal_rate: must be in (0, 1), got {anneal_rate}")
    from factors.noise import BearingRangeMixture

    def widened(m, k):
        f = max(1.0, anneal * anneal_rate ** k)
        if f == 1.0:
            return m, 1.0
        return BearingRangeMixture(m.sigma_bearing * f, m.sigma_range * f, *m.weights, m.range_max), f

    for k in range(int(max_rounds)):
        rounds += 1
        if fit:
            mix = mix.fit(rb, rr, rng_, max_iter=em_steps)
        wide, factor = widened(mix, k)
        res = x_step(values, wide, rb, rr)
        values = res.values
        rb, rr = resid(values)
        ll = loglik(values, mix, rb, rr)
        hist.append(ll)
        noise_hist.append(mix)
        results.append(res)
        if verbose:
            print(f"  em round {rounds}: loglik {ll:.9g} {mix!r}", file=sys.stderr)
        if ll > best[0]:
            best = (ll, values, mix)
        if factor == 1.0 and abs(ll - hist[-2]) < tol * n:
            converged = True
            break
    return SelfTuneResult(best[1], best[2], rounds, hist, noise_hist, results, converged)
