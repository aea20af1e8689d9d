"""slam.optimize: every method reaches the same optimum, on built-in and CustomFactor graphs."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest

from slam.optimize import Incremental, OptimizeResult, has_custom_factors, optimize

X = gtsam.symbol_shorthand.X
L = gtsam.symbol_shorthand.L
ODO = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.05, 0.05, 0.02]))
PRIOR = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.01, 0.01, 0.005]))
BR = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.02, 0.1]))


def _between_custom(measured: gtsam.Pose2):
    """A CustomFactor equal to BetweenFactorPose2 (for the Python-loop backend)."""
    def error(this, values, H):
        k0, k1 = this.keys()
        H1 = np.zeros((3, 3), order="F")
        H2 = np.zeros((3, 3), order="F")
        rel = values.atPose2(k0).between(values.atPose2(k1), H1, H2)
        Hl = np.zeros((3, 3), order="F")
        r = gtsam.Pose2.Logmap(measured.between(rel), Hl)
        if H is not None:
            H[0] = Hl @ H1
            H[1] = Hl @ H2
        return r
    return error


def _problem(n_poses=30, n_lm=8, custom=False, seed=0):
    """A small 2D landmark SLAM problem (odometry + bearing-range), perturbed initial values."""
    rng = np.random.default_rng(seed)
    poses = [gtsam.Pose2(0.5 * i, 0.3 * np.sin(0.2 * i), 0.05 * i) for i in range(n_poses)]
    lms = rng.uniform([-2, -4], [17, 6], size=(n_lm, 2))
    g = gtsam.NonlinearFactorGraph()
    v = gtsam.Values()
    g.add(gtsam.PriorFactorPose2(X(0), poses[0], PRIOR))
    for i in range(n_poses - 1):
        meas = poses[i].between(poses[i + 1])
        if custom:
            g.add(gtsam.CustomFactor(ODO, [X(i), X(i + 1)], _between_custom(meas)))
        else:
            g.add(gtsam.BetweenFactorPose2(X(i), X(i + 1), meas, ODO))
    for i, p in enumerate(poses):
        for j, l in enumerate(lms):
            if np.hypot(*(p.translation() - l)) < 8:
                g.add(gtsam.BearingRangeFactor2D(X(i), L(j), p.bearing(l), p.range(l), BR))
    for i, p in enumerate(poses):
        v.insert(X(i), p.compose(gtsam.Pose2(*rng.normal(0, [0.2, 0.2, 0.05]))))
    for j, l in enumerate(lms):
        v.insert(L(j), l + rng.normal(0, 0.3, 2))
    return g, v, poses, lms


@pytest.fixture(scope="module")
def reference():
    g, v, poses, lms = _problem()
    p = gtsam.LevenbergMarquardtParams()
    p.setRelativeErrorTol(1e-10)
    p.setAbsoluteErrorTol(1e-12)
    est = gtsam.LevenbergMarquardtOptimizer(g, v, p).optimize()
    return g, v, est


def _max_diff(a: gtsam.Values, b: gtsam.Values) -> float:
    return float(np.max(np.abs(a.localCoordinates(b).vector())))


@pytest.mark.parametrize("method,python_loop", [(m, False) for m in ("lm", "gn", "dogleg", "isam2")]
                         + [(m, True) for m in ("lm", "gn", "dogleg")])  # iSAM2 has no Python-loop form
def test_methods_reach_reference(reference, method, python_loop):
    g, v, est = reference
    r = optimize(g, v, method, max_iterations=200, rel_tol=1e-10, abs_tol=1e-12,
                 python_loop=python_loop)
    assert isinstance(r, OptimizeResult)
    assert r.method == method
    assert r.backend == ("python" if python_loop else "gtsam")
    assert r.converged
    assert r.iterations >= 1 and len(r.history) == r.iterations + 1
    assert r.history[0] == pytest.approx(g.error(v))
    assert r.initial_error == pytest.approx(g.error(v))
    assert r.final_error == pytest.approx(g.error(r.values), rel=1e-9, abs=1e-12)
    assert r.final_error <= g.error(est) * (1 + 1e-6) + 1e-9
    assert _max_diff(r.values, est) < 1e-5
    assert r.seconds > 0


def test_custom_factor_graph_uses_python_loop_and_matches_builtin():
    gb, vb, _, _ = _problem(custom=False, seed=3)
    gc, vc, _, _ = _problem(custom=True, seed=3)
    assert not has_custom_factors(gb)
    assert has_custom_factors(gc)
    assert gc.error(vc) == pytest.approx(gb.error(vb), rel=1e-12)
    rb = optimize(gb, vb, "lm", rel_tol=1e-10, abs_tol=1e-12)
    for method in ("lm", "gn", "dogleg"):
        rc = optimize(gc, vc, method, rel_tol=1e-10, abs_tol=1e-12)
        assert rc.backend == "python" and rc.converged
        assert _max_diff(rc.values, rb.values) < 1e-5
        assert rc.final_error == pytest.approx(rb.final_error, rel=1e-5, abs=1e-9)
    ri = optimize(gc, vc, "isam2", rel_tol=1e-10, abs_tol=1e-12)  # gtsam.ISAM2 (no Python-loop form)
    assert ri.backend == "gtsam" and ri.converged
    assert _max_diff(ri.values, rb.values) < 1e-5
    # LM iterates like gtsam's LM (same damping schedule)
    rc = optimize(gc, vc, "lm", rel_tol=1e-10, abs_tol=1e-12)
    assert abs(rc.iterations - rb.iterations) <= 2


def test_not_converged_when_capped():
    g, v, _, _ = _problem(seed=5)
    r = optimize(g, v, "lm", max_iterations=1, rel_tol=0.0, abs_tol=0.0)
    assert r.iterations == 1 and not r.converged
    assert r.final_error < r.initial_error


def test_incremental_matches_batch(reference):
    g, v, est = reference
    # feed pose by pose: the factors whose keys are all known so far
    inc = Incremental(relinearize_threshold=0.01)
    known: set[int] = set()
    added = [False] * g.size()
    pose_keys = sorted(k for k in v.keys() if gtsam.Symbol(k).chr() == ord("x"))
    lm_keys = [k for k in v.keys() if gtsam.Symbol(k).chr() == ord("l")]
    for xk in pose_keys:
        nv = gtsam.Values()
        nv.insert(xk, v.atPose2(xk))
        new_keys = {xk}
        nf = gtsam.NonlinearFactorGraph()
        for i in range(g.size()):
            if added[i]:
                continue
            keys = set(g.at(i).keys())
            for lk in keys & set(lm_keys):
                if lk not in known and lk not in new_keys:
                    nv.insert(lk, v.atPoint2(lk))
                    new_keys.add(lk)
            if keys <= known | new_keys:
                nf.add(g.at(i))
                added[i] = True
        inc.update(nf, nv)
        known |= new_keys
    assert all(added)
    inc.update(iterations=5)
    assert _max_diff(inc.estimate(), est) < 1e-3
    assert inc.error() == pytest.approx(g.error(inc.estimate()))


def test_bad_inputs():
    g, v, _, _ = _problem(n_poses=5, n_lm=2)
    with pytest.raises(ValueError, match="method"):
        optimize(g, v, "bfgs")
    with pytest.raises(ValueError, match="max_iterations"):
        optimize(g, v, max_iterations=0)
    with pytest.raises(ValueError, match="rel_tol"):
        optimize(g, v, rel_tol=float("nan"))
    with pytest.raises(TypeError, match="graph"):
        optimize([], v)
    v2 = gtsam.Values()
    v2.insert(X(0), gtsam.Pose2())
    with pytest.raises(ValueError, match="initial: no value for key"):
        optimize(g, v2)
    inc = Incremental()
    f = gtsam.NonlinearFactorGraph()
    f.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(), PRIOR))
    with pytest.raises(ValueError, match="new_factors"):
        inc.update(f)
    inc.update(f, v2)
    with pytest.raises(ValueError, match="already"):
        inc.update(None, v2)
    with pytest.raises(ValueError, match="relinearize_threshold"):
        Incremental(relinearize_threshold=-1)


@pytest.mark.parametrize("python_loop", [False, True])
@pytest.mark.parametrize("method", ["lm", "gn", "dogleg"])
def test_extra_values_not_in_graph_are_kept(method, python_loop):
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(1, 2, 0.3), PRIOR))
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose2())
    v.insert(X(5), gtsam.Pose2(4, 4, 0))
    r = optimize(g, v, method, python_loop=python_loop)
    assert r.converged and r.final_error < 1e-12
    assert r.values.atPose2(X(5)).equals(gtsam.Pose2(4, 4, 0), 1e-12)


@pytest.mark.parametrize("python_loop", [False, True])
def test_progress_and_verbose_report_to_stderr(capsys, python_loop):
    g, v, _, _ = _problem(n_poses=8, n_lm=3, seed=2)
    r = optimize(g, v, "lm", progress=True, verbose=True, python_loop=python_loop)
    err = capsys.readouterr().err
    assert "iter 1: error" in err and ("converged" in err)
    assert str(r).startswith("lm (")
