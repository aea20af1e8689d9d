"""Self-tuning mixture noise: EM on the residuals of a solved graph, re-solve, repeat.

API
---
``selftune(graph, initial, noise, factor_indices=None, *, method="lm", max_rounds=10,
           tol=1e-4, em_max_iter=100, progress=False, **optimize_kwargs) -> SelfTuneResult``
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

The loop (the libRSF idea of Pfeifer et al. 2021 for GTSAM):
    1. solve the graph with the current mixture (slam.optimize);
    2. E-step + M-step on the measurement residuals r_i = h_i(x) - z_i: ``noise.fit`` runs EM
       whose responsibilities come from factors.mixture.log_mixture — the same numbers the
       factors use as IRLS weights;
    3. re-solve with the refitted mixture from the current estimate;
    stop when the joint log-likelihood  sum_i log p(r_i) - (other factors' error)  improves by
    less than ``tol`` per measurement, or after ``max_rounds``; the best round is returned.
"""
from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from typing import Callable

import gtsam
import numpy as np

from slam.optimize import OptimizeResult, optimize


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


def _loglik(graph, groups, values, noises, rs) -> float:
    """Joint log-likelihood up to a parameter-free constant: mixture terms exactly, the other
    factors through -error (their noise does not change)."""
    mix_err = sum(graph.at(i).error(values) for idx in groups for i in idx)
    other = graph.error(values) - mix_err
    lp = 0.0
    for nz, r in zip(noises, rs):
        lp += float(np.sum(nz.logpdf(r if nz.dim > 1 else r[:, 0])))
    return lp - other


def selftune(graph, initial: gtsam.Values, noise, factor_indices=None, *,
             method: str = "lm", max_rounds: int = 10, tol: float = 1e-4, em_max_iter: int = 100,
             progress: bool = False, verbose: bool = False, **optimize_kwargs) -> SelfTuneResult:
    """Alternate optimisation and EM refits of ``noise`` (see module docstring)."""
    if int(max_rounds) < 1:
        raise ValueError(f"max_rounds: must be >= 1, got {max_rounds}")
    if not math.isfinite(tol) or tol < 0:
        raise ValueError(f"tol: must be a finite number >= 0, got {tol}")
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

    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=int(max_rounds), desc="selftune", file=sys.stderr, leave=False)

    cur = noises0
    g, groups_ = build(cur)
    res = optimize(g, initial, method, **optimize_kwargs)
    values = res.values
    rs = [residuals(g, idx, values) for idx in groups_]
    n = max(sum(len(idx) for idx in groups_), 1)
    hist = [_loglik(g, groups_, values, cur, rs)]
    noise_hist = [cur if multi else cur[0]]
    results = [res]
    best = (hist[0], values, cur)
    converged = False
    rounds = 0
    for _ in range(int(max_rounds)):
        rounds += 1
        new = [nz.fit(r, max_iter=em_max_iter) for nz, r in zip(cur, rs)]
        g, groups_ = build(new)
        res = optimize(g, values, method, **optimize_kwargs)
        rs = [residuals(g, idx, res.values) for idx in groups_]
        ll = _loglik(g, groups_, res.values, new, rs)
        hist.append(ll)
        noise_hist.append(new if multi else new[0])
        results.append(res)
        if bar is not None:
            bar.update(1)
            bar.set_postfix_str(f"loglik={ll:.6g}")
        if verbose:
            print(f"  selftune round {rounds}: loglik {ll:.9g} noise {new!r}", file=sys.stderr)
        improved = ll - hist[-2]
        if ll > best[0]:
            best = (ll, res.values, new)
        cur, values = new, res.values
        if improved < tol * n:
            converged = True
            break
    if bar is not None:
        bar.close()
    return SelfTuneResult(best[1], best[2] if multi else best[2][0], rounds, hist, noise_hist,
                          results, converged)
