"""One optimiser front door for every pipeline: LM, Gauss-Newton, Dogleg and iSAM2.

API
---
``optimize(graph, initial, method="lm", *, max_iterations=100, rel_tol=1e-5, abs_tol=1e-5,
           verbose=False, progress=False, python_loop=None) -> OptimizeResult``
    ``method`` in {"lm", "gn", "dogleg", "isam2"}. Returns
    ``OptimizeResult(values, iterations, initial_error, final_error, seconds, converged, method,
    backend, history)``; ``history`` holds the error after each iteration (index 0 = initial).
``Incremental(relinearize_threshold=0.1, relinearize_skip=1)``: a thin iSAM2 wrapper,
    ``inc.update(new_factors, new_values, iterations=1)``, ``inc.estimate()``, ``inc.error()``.
``has_custom_factors(graph) -> bool``.

Backends
--------
- A graph of built-in (C++) factors, including built-in factors with Python ``mEstimator.Custom``
  robust noise models, goes to gtsam's own C++ optimisers (``backend="gtsam"``), one
  ``iterate()`` per step so that iterations / convergence are reported exactly.
- A graph holding any ``gtsam.CustomFactor`` goes to a Python-driven loop over
  ``graph.linearize(values)`` → ``GaussianFactorGraph.optimize(ordering)`` →
  ``values.retract(delta)`` (``backend="python"``). gtsam's own optimisers evaluate
  CustomFactors on C++-owned Values, which pybind11 copies whole into Python for every callback
  (the "Values-copy trap" of DESIGN.md); the Python loop only ever hands Python-owned Values to
  the callbacks. LM damping is gtsam's own (Levenberg 1944, non-diagonal): a prior factor
  sqrt(lambda) I per variable, lambda x10 on rejection, /10 on acceptance; Dogleg is Powell's
  (Nocedal & Wright alg. 4.1 with the dogleg step of sec. 4.1). iSAM2 has no Python-loop form:
  for a CustomFactor graph it runs gtsam.ISAM2 (correct, but pays the copy per callback).

Convergence is gtsam's ``checkConvergence`` (relative or absolute decrease below tolerance),
except that an iteration that increased the error never counts as converged (GN continues);
a Python LM/Dogleg that can no longer decrease the error stops as converged only if the linear
model predicts a decrease below the tolerances, otherwise ``converged=False``.
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field

import gtsam
import numpy as np

METHODS = ("lm", "gn", "dogleg", "isam2")

LAMBDA_INITIAL = 1e-5
LAMBDA_FACTOR = 10.0
LAMBDA_MAX = 1e5
DELTA_INITIAL = 1.0  # Dogleg trust-region radius (gtsam's DoglegParams default)


@dataclass
class OptimizeResult:
    """Outcome of one optimisation: the estimate and how it was reached."""
    values: gtsam.Values
    iterations: int
    initial_error: float
    final_error: float
    seconds: float
    converged: bool
    method: str
    backend: str = "gtsam"
    history: list[float] = field(default_factory=list)

    def __str__(self) -> str:
        return (f"{self.method} ({self.backend}): {self.iterations} iterations, error "
                f"{self.initial_error:.6g} -> {self.final_error:.6g} in {self.seconds:.3f} s, "
                f"{'converged' if self.converged else 'NOT converged'}")


def has_custom_factors(graph: gtsam.NonlinearFactorGraph) -> bool:
    """True if any factor of ``graph`` is a Python ``gtsam.CustomFactor``."""
    for i in range(graph.size()):
        if isinstance(graph.at(i), gtsam.CustomFactor):
            return True
    return False


def _check_inputs(graph, initial, method, max_iterations, rel_tol, abs_tol) -> str:
    if not isinstance(graph, gtsam.NonlinearFactorGraph):
        raise TypeError(f"graph: expected gtsam.NonlinearFactorGraph, got {type(graph).__name__}")
    if not isinstance(initial, gtsam.Values):
        raise TypeError(f"initial: expected gtsam.Values, got {type(initial).__name__}")
    m = str(method).lower()
    if m not in METHODS:
        raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
    if int(max_iterations) < 1:
        raise ValueError(f"max_iterations: must be >= 1, got {max_iterations}")
    for name, v in (("rel_tol", rel_tol), ("abs_tol", abs_tol)):
        if not np.isfinite(v) or v < 0:
            raise ValueError(f"{name}: must be a finite number >= 0, got {v}")
    init_keys = set(initial.keys())
    graph_keys = set(graph.keyVector())
    missing = graph_keys - init_keys
    if missing:
        k = sorted(missing)[0]
        raise ValueError(f"initial: no value for key {gtsam.DefaultKeyFormatter(k)} "
                         f"({len(missing)} key(s) of the graph missing)")
    return m


def _progress_bar(enabled: bool, total: int, desc: str):
    if not enabled:
        return None
    from tqdm import tqdm
    return tqdm(total=total, desc=desc, file=sys.stderr, leave=False)


def optimize(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, method: str = "lm", *,
             max_iterations: int = 100, rel_tol: float = 1e-5, abs_tol: float = 1e-5,
             verbose: bool = False, progress: bool = False,
             python_loop: bool | None = None) -> OptimizeResult:
    """Minimise ``graph.error`` from ``initial`` with ``method`` (lm | gn | dogleg | isam2).

    ``python_loop=None`` picks the Python-driven loop iff the graph holds a CustomFactor;
    ``True``/``False`` forces it (for lm/gn/dogleg).
    """
    m = _check_inputs(graph, initial, method, max_iterations, rel_tol, abs_tol)
    use_python = has_custom_factors(graph) if python_loop is None else bool(python_loop)
    t0 = time.perf_counter()
    bar = _progress_bar(progress, max_iterations, f"optimize[{m}]")
    try:
        if m == "isam2":
            res = _isam2_batch(graph, initial, max_iterations, rel_tol, abs_tol, verbose, bar)
        elif use_python:
            res = _python_loop(graph, initial, m, max_iterations, rel_tol, abs_tol, verbose, bar)
        else:
            res = _gtsam_loop(graph, initial, m, max_iterations, rel_tol, abs_tol, verbose, bar)
    finally:
        if bar is not None:
            bar.close()
    res.seconds = time.perf_counter() - t0
    if not math.isfinite(res.final_error):
        raise FloatingPointError(f"optimize[{m}]: final error is {res.final_error} "
                                 "(a factor returned NaN/inf)")
    if verbose:
        print(res, file=sys.stderr)
    return res


def _tick(bar, err: float, verbose: bool, it: int, extra: str = "") -> None:
    if bar is not None:
        bar.update(1)
        bar.set_postfix_str(f"error={err:.6g}{extra}")
    if verbose:
        print(f"  iter {it}: error {err:.9g}{extra}", file=sys.stderr)


def _gtsam_loop(graph, initial, m, max_iterations, rel_tol, abs_tol, verbose, bar) -> OptimizeResult:
    """gtsam's C++ optimisers, stepped one iterate() at a time."""
    if m == "lm":
        p = gtsam.LevenbergMarquardtParams()
    elif m == "gn":
        p = gtsam.GaussNewtonParams()
    else:
        p = gtsam.DoglegParams()
    p.setMaxIterations(max_iterations)
    p.setRelativeErrorTol(rel_tol)
    p.setAbsoluteErrorTol(abs_tol)
    opt = {"lm": gtsam.LevenbergMarquardtOptimizer, "gn": gtsam.GaussNewtonOptimizer,
           "dogleg": gtsam.DoglegOptimizer}[m](graph, initial, p)
    err0 = float(opt.error())
    hist = [err0]
    cur = err0
    converged = cur <= 0.0
    it = 0
    while not converged and it < max_iterations:
        opt.iterate()
        it += 1
        new = float(opt.error())
        hist.append(new)
        _tick(bar, new, verbose, it)
        if not math.isfinite(new):
            break
        # checkConvergence also says True when the error increased: we do not (GN may recover)
        converged = new <= cur and bool(gtsam.checkConvergence(rel_tol, abs_tol, 0.0, cur, new))
        if m == "lm" and new == cur and opt.lambda_() >= p.getlambdaUpperBound():
            converged = True  # LM could not find a decreasing step: gtsam stops here too
        cur = new
    return OptimizeResult(gtsam.Values(opt.values()), it, err0, cur, 0.0, converged, m, "gtsam", hist)


class _Damping:
    """Cached LM damping graphs: one prior factor sqrt(lambda) I on every variable."""

    def __init__(self, values: gtsam.Values, keys):
        zero = values.zeroVectors()
        self.dims = [(k, zero.at(k).shape[0]) for k in keys]
        self.cache: dict[float, gtsam.GaussianFactorGraph] = {}

    def graph(self, lam: float) -> gtsam.GaussianFactorGraph:
        g = self.cache.get(lam)
        if g is None:
            g = gtsam.GaussianFactorGraph()
            s = math.sqrt(lam)
            unit = {d: gtsam.noiseModel.Unit.Create(d) for _, d in self.dims}
            for k, d in self.dims:
                g.push_back(gtsam.JacobianFactor(k, s * np.eye(d), np.zeros(d), unit[d]))
            self.cache[lam] = g
        return g


def _python_loop(graph, initial, m, max_iterations, rel_tol, abs_tol, verbose, bar) -> OptimizeResult:
    """LM / GN / Dogleg driven from Python over graph.linearize (no Values copy per callback)."""
    values = gtsam.Values(initial)
    err0 = float(graph.error(values))
    hist = [err0]
    cur = err0
    ordering = graph.orderingCOLAMD()
    damping = _Damping(values, sorted(set(graph.keyVector()))) if m == "lm" else None
    lam = LAMBDA_INITIAL
    delta_tr = DELTA_INITIAL
    converged = cur <= 0.0
    it = 0
    while not converged and it < max_iterations:
        gfg = graph.linearize(values)
        zero = values.zeroVectors()
        e_lin0 = gfg.error(zero)
        it += 1
        accepted = False
        tol = max(abs_tol, rel_tol * cur)
        if m == "gn":
            delta = gfg.optimize(ordering)
            new_values = values.retract(delta)
            new = float(graph.error(new_values))
            accepted = True
        elif m == "lm":
            gn_pred = None
            while lam <= LAMBDA_MAX:
                damped = gfg.clone()
                damped.push_back(damping.graph(lam))
                delta = damped.optimize(ordering)
                new_values = values.retract(delta)
                new = float(graph.error(new_values))
                if math.isfinite(new) and new < cur:
                    accepted = True
                    lam = max(lam / LAMBDA_FACTOR, 1e-12)
                    break
                if gn_pred is None:
                    try:
                        gn_pred = e_lin0 - gfg.error(gfg.optimize(ordering))
                    except RuntimeError:  # undamped system indeterminate: keep damping
                        gn_pred = math.inf
                    if gn_pred <= tol:
                        break  # at a minimum up to the tolerances: the model predicts ~nothing
                lam *= LAMBDA_FACTOR
            if not accepted:
                converged = gn_pred is not None and gn_pred <= tol
                hist.append(cur)
                _tick(bar, cur, verbose, it, f" (no decreasing step, lambda={lam:.1e})")
                break
        else:  # dogleg
            d_gn = gfg.optimize(ordering)
            g = gfg.gradientAtZero()
            gg = g.dot(g)
            # ||A g||^2 from the quadratic model: E(g) - E(0) = 0.5 ||A g||^2 + ||g||^2
            agag = 2.0 * (gfg.error(g) - e_lin0 - gg)
            alpha = gg / agag if agag > 0 else 0.0
            d_sd = g.scale(-alpha)
            n_gn = d_gn.norm()
            n_sd = d_sd.norm()
            while delta_tr > 1e-10:
                if n_gn <= delta_tr:
                    delta = d_gn
                elif n_sd >= delta_tr:
                    delta = d_sd.scale(delta_tr / n_sd)
                else:  # point on the segment d_sd + tau (d_gn - d_sd) with norm delta_tr
                    diff = d_gn.subtract(d_sd)
                    a = diff.dot(diff)
                    b = 2.0 * d_sd.dot(diff)
                    c = n_sd ** 2 - delta_tr ** 2
                    tau = (-b + math.sqrt(max(b * b - 4 * a * c, 0.0))) / (2 * a)
                    delta = d_sd.add(diff.scale(tau))
                pred = e_lin0 - gfg.error(delta)
                new_values = values.retract(delta)
                new = float(graph.error(new_values))
                rho = (cur - new) / pred if pred > 0 else -1.0
                if math.isfinite(new) and rho > 0.75 and delta.norm() > 0.99 * delta_tr:
                    delta_tr *= 2.0
                elif not math.isfinite(new) or rho < 0.25:
                    delta_tr *= 0.5
                if math.isfinite(new) and new < cur:
                    accepted = True
                    break
                if pred <= tol:
                    break
            if not accepted:
                converged = e_lin0 - gfg.error(d_gn) <= tol
                hist.append(cur)
                _tick(bar, cur, verbose, it, " (no decreasing step)")
                break
        hist.append(new)
        _tick(bar, new, verbose, it, f" lambda={lam:.1e}" if m == "lm" else "")
        if not math.isfinite(new):
            cur = new
            break
        converged = new <= cur and bool(gtsam.checkConvergence(rel_tol, abs_tol, 0.0, cur, new))
        values = new_values
        cur = new
    return OptimizeResult(values, it, err0, cur, 0.0, converged, m, "python", hist)


def _isam2_batch(graph, initial, max_iterations, rel_tol, abs_tol, verbose, bar) -> OptimizeResult:
    """Batch solve with iSAM2: one update with everything, then relinearising updates."""
    inc = Incremental(relinearize_threshold=0.0, relinearize_skip=1)
    err0 = float(graph.error(initial))
    hist = [err0]
    inc.update(graph, initial)
    cur = inc.error()
    hist.append(cur)
    _tick(bar, cur, verbose, 1)
    it = 1
    converged = cur <= err0 and bool(gtsam.checkConvergence(rel_tol, abs_tol, 0.0, err0, cur))
    while not converged and it < max_iterations:
        inc.update()
        it += 1
        new = inc.error()
        hist.append(new)
        _tick(bar, new, verbose, it)
        converged = new <= cur and bool(gtsam.checkConvergence(rel_tol, abs_tol, 0.0, cur, new))
        cur = new
    return OptimizeResult(inc.estimate(), it, err0, cur, 0.0, converged, "isam2", "gtsam", hist)


class Incremental:
    """iSAM2 (Kaess et al. 2012) behind two calls: ``update(new_factors, new_values)`` and
    ``estimate()``. ``iterations`` > 1 runs extra relinearising updates after adding."""

    def __init__(self, relinearize_threshold: float = 0.1, relinearize_skip: int = 1,
                 params: gtsam.ISAM2Params | None = None):
        if params is None:
            if not np.isfinite(relinearize_threshold) or relinearize_threshold < 0:
                raise ValueError(f"relinearize_threshold: must be >= 0, got {relinearize_threshold}")
            if int(relinearize_skip) < 1:
                raise ValueError(f"relinearize_skip: must be >= 1, got {relinearize_skip}")
            params = gtsam.ISAM2Params()
            params.setRelinearizeThreshold(float(relinearize_threshold))
            params.relinearizeSkip = int(relinearize_skip)
        self.isam = gtsam.ISAM2(params)
        self.graph = gtsam.NonlinearFactorGraph()
        self._keys: set[int] = set()
        self.updates = 0
        self.seconds = 0.0

    def update(self, new_factors: gtsam.NonlinearFactorGraph | None = None,
               new_values: gtsam.Values | None = None, *, iterations: int = 1) -> "Incremental":
        """Add factors and the initial values of NEW variables; run ``iterations`` updates."""
        t0 = time.perf_counter()
        f = new_factors if new_factors is not None else gtsam.NonlinearFactorGraph()
        v = new_values if new_values is not None else gtsam.Values()
        if int(iterations) < 1:
            raise ValueError(f"iterations: must be >= 1, got {iterations}")
        new_keys = set(v.keys())
        dup = new_keys & self._keys
        if dup:
            raise ValueError(f"new_values: key {gtsam.DefaultKeyFormatter(sorted(dup)[0])} "
                             "already in the estimate (only new variables may be added)")
        missing = set(f.keyVector()) - self._keys - new_keys
        if missing:
            raise ValueError(f"new_factors: key {gtsam.DefaultKeyFormatter(sorted(missing)[0])} "
                             "has no value (add it to new_values)")
        self.isam.update(f, v)
        for _ in range(int(iterations) - 1):
            self.isam.update()
        self._keys |= new_keys
        self.graph.push_back(f)
        self.updates += 1
        self.seconds += time.perf_counter() - t0
        return self

    def estimate(self) -> gtsam.Values:
        """The current iSAM2 estimate of all variables."""
        return self.isam.calculateEstimate()

    def error(self) -> float:
        """Nonlinear error of all factors added so far, at the current estimate."""
        return float(self.graph.error(self.estimate()))


# ------------------------------------------------------------------ checked marginals
# A marginal standard deviation above this (in the variable's units: m, rad) is not an uncertainty
# but numerically zero information: e.g. a landmark whose mixture factors all sit in the outlier
# tail (weights ~ exp(-s^2 / 2)) gets covariances of 1e288 from gtsam.Marginals without complaint.
MAX_MARGINAL_STD = 1e6


class IllConditionedError(ValueError):
    """The linearised graph does not determine some variable (marginal covariance unusable)."""


def check_covariance(cov: np.ndarray, what: str) -> np.ndarray:
    """``cov`` if it is a finite, symmetric positive (semi-)definite covariance with every standard
    deviation <= MAX_MARGINAL_STD; else IllConditionedError naming ``what``."""
    c = np.asarray(cov, dtype=float)
    if not np.all(np.isfinite(c)):
        raise IllConditionedError(f"{what}: marginal covariance is not finite")
    ev = np.linalg.eigvalsh(0.5 * (c + c.T))
    top = float(ev.max()) if ev.size else 0.0
    if ev.size and ev.min() < -1e-9 * max(abs(top), 1e-300):
        raise IllConditionedError(f"{what}: marginal covariance is not positive semi-definite "
                                  f"(eigenvalue {ev.min():.3g})")
    if top > MAX_MARGINAL_STD ** 2:
        raise IllConditionedError(f"{what}: marginal standard deviation {math.sqrt(top):.3g} > "
                                  f"{MAX_MARGINAL_STD:g}: the graph does not determine it (a robust or "
                                  f"mixture factor far in its outlier tail?)")
    return c


def checked_marginals(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> gtsam.Marginals:
    """``gtsam.Marginals(graph, values)``; an indeterminate system raises IllConditionedError."""
    try:
        return gtsam.Marginals(graph, values)
    except RuntimeError as e:
        raise IllConditionedError(f"marginals: {' '.join(str(e).split())[:300]}") from None


def marginal_covariances(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, keys,
                         ) -> tuple[dict[int, np.ndarray], list[int]]:
    """Checked marginal covariances of ``keys``: ({key: covariance} of the determined ones, [keys
    the graph does not determine]). A whole indeterminate system flags every key."""
    keys = [int(k) for k in keys]
    try:
        marg = checked_marginals(graph, values)
    except IllConditionedError:
        return {}, keys
    good: dict[int, np.ndarray] = {}
    bad: list[int] = []
    for k in keys:
        try:
            good[k] = check_covariance(marg.marginalCovariance(k), gtsam.DefaultKeyFormatter(k))
        except (IllConditionedError, RuntimeError):
            bad.append(k)
    return good, bad
