"""Graduated self-tuning (slam.selftune) and the MAP-EM guards of factors.noise."""
from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

from factors import landmark as lm
from factors import noise
from factors.detection import Detection2D
from slam.optimize import optimize
from slam.selftune import residual_variances, selftune, spread, wide_start

X, L = gtsam.symbol_shorthand.X, gtsam.symbol_shorthand.L
SO_TH = 0.08   # rad per step: heading drift that leaves dead reckoning metres off


# ------------------------------------------------------------------------------ M-step guards
def test_sigma_prior_is_the_posterior_mode_and_stops_collapse():
    rng = np.random.default_rng(0)
    r = rng.normal(0, 0.2, 50)
    pure = noise.GaussianUniform(1.0, 1.0, 0.0)          # w = 1: a plain Gaussian
    prior = noise.SigmaPrior(0.5, nu=4.0)
    fit = pure.fit(r, prior=prior, max_iter=3)
    expect = math.sqrt((np.sum(r ** 2) + 4.0 * 0.25) / (50 + 4.0 + 2.0))
    assert fit.sigma[0] == pytest.approx(expect, rel=1e-9)
    # ML EM collapses onto readings an estimate fits exactly; the prior keeps sigma away from 0
    r0 = np.zeros(40)
    ml = noise.GaussianUniform(0.1, 0.5, 1 / 10).fit(r0)
    mp = noise.GaussianUniform(0.1, 0.5, 1 / 10).fit(r0, prior=noise.SigmaPrior(0.1, nu=2.0))
    assert ml.sigma[0] < 1e-6
    assert mp.sigma[0] >= 0.1 * math.sqrt(2.0 / (40 + 4.0)) - 1e-12
    with pytest.raises(ValueError, match="nu"):
        noise.SigmaPrior(0.1, nu=0.0)
    with pytest.raises(ValueError, match="s0"):
        noise.SigmaPrior(-1.0)


def test_fit_adds_the_residual_variance_to_r_squared():
    rng = np.random.default_rng(1)
    r = rng.normal(0, 0.1, 200)
    v = np.full(200, 0.02 ** 2)
    fit = noise.GaussianUniform(1.0, 1.0, 0.0).fit(r, variance=v, max_iter=3)
    assert fit.sigma[0] == pytest.approx(math.sqrt(np.mean(r ** 2 + v)), rel=1e-9)
    with pytest.raises(ValueError, match="variance"):
        noise.GaussianUniform(1.0, 1.0, 0.0).fit(r, variance=-v)


def test_wide_start_spans_the_residuals():
    r = np.concatenate([np.random.default_rng(2).normal(0, 2.0, 300), [50.0, -80.0]])
    m = wide_start(noise.GaussianUniform(0.01, 0.95, 0.01), r)
    assert m.sigma[0] == pytest.approx(spread(r[:, None])[0]) and 1.5 < m.sigma[0] < 2.5
    assert m.w_inlier == pytest.approx(0.5)
    assert wide_start(noise.GaussianUniform(10.0, 0.9, 0.01), r).sigma[0] == 10.0  # never narrower


# ------------------------------------------------------------------------------ posterior variance
def _chain(n=30, seed=0):
    """Poses on an arc, 3 landmarks, one range-bearing reading per pose, odometry; Gaussian."""
    rng = np.random.default_rng(seed)
    poses = [gtsam.Pose2(0.3 * i, 0.02 * i * i, 0.05 * i) for i in range(n)]
    lms = np.array([[2.0, 4.0], [6.0, -3.0], [9.0, 5.0]])
    sb, sr, so = 0.02, 0.05, np.array([0.02, 0.02, 0.01])
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorPose2(X(0), poses[0], gtsam.noiseModel.Isotropic.Sigma(3, 1e-3)))
    v = gtsam.Values()
    cur = poses[0]
    nm_o = gtsam.noiseModel.Diagonal.Sigmas(so)
    for i in range(n):
        if i:
            d = poses[i - 1].between(poses[i]).compose(gtsam.Pose2(*rng.normal(0, so)))
            g.add(gtsam.BetweenFactorPose2(X(i - 1), X(i), d, nm_o))
            cur = cur.compose(d)
        v.insert(X(i), cur)
    det = Detection2D(sr, sb)
    readings = []
    for i, p in enumerate(poses):
        j = i % 3
        z = det.rvs(det.expected(p, lms[j]), random_state=rng)
        readings.append((i, j, z))
    for j, m in enumerate(lms):
        v.insert(L(j), gtsam.Point2(*(m + rng.normal(0, 0.1, 2))))
    return g, v, readings, (sb, sr, so)


def test_residual_variances_match_joint_marginals():
    g, v, readings, (sb, sr, so) = _chain()
    nm = gtsam.noiseModel.Diagonal.Sigmas(np.array([sb, sr]))
    idx = []
    for i, j, z in readings:
        idx.append(g.size())
        g.add(lm.bearing_range_factor_2d(X(i), L(j), z[1], z[0], nm))
    est = optimize(g, v, "lm").values
    var = residual_variances(g, [idx], est, samples=4000, seed=3)[0]
    _assert_variances_are_marginals(g, idx, est, var)


def test_posterior_variance_prevents_odometry_sigma_collapse():
    """Tuning odometry and readings together, ML EM lets the estimate absorb the odometry noise
    (sigma -> 0); E[r^2] = r^2 + J Sigma J^T keeps each sigma near the truth."""
    g0, v, readings, (sb, sr, so) = _chain(n=60, seed=4)
    no = noise.GaussianUniform(so * 3, 1.0, 0.0)
    nr = noise.GaussianUniform([sb * 3, sr * 3], 1.0, 0.0)
    g = gtsam.NonlinearFactorGraph()
    g.add(g0.at(0))
    io, ir = [], []
    for k in range(1, g0.size()):
        f = g0.at(k)
        io.append(g.size())
        g.add(f.cloneWithNewNoiseModel(no.model()))
    for i, j, z in readings:
        ir.append(g.size())
        g.add(lm.bearing_range_factor_2d(X(i), L(j), z[1], z[0], nr))
    kw = dict(max_rounds=12, graduated=False, prior_nu=0.0)
    ml = selftune(g, v, [no, nr], [io, ir], posterior_variance=False, **kw)
    pv = selftune(g, v, [no, nr], [io, ir], posterior_variance=True, **kw)
    ml_o, pv_o = ml.noise[0].sigma, pv.noise[0].sigma
    assert np.all(ml_o < 0.75 * so), ml_o                          # collapses
    # holds: within a factor 2 of the truth (60 poses, one reading each: odometry and reading
    # noise trade off against each other, so neither is pinned more tightly by this data)
    for fit, true in ((pv_o, so), (pv.noise[1].sigma, np.array([sb, sr]))):
        assert np.all((fit > 0.5 * true) & (fit < 2.0 * true)), (fit, true)


# ------------------------------------------------------------------------------ graduated start
def _drifting(seed=6, n=80):
    """A loop with strong odometry drift (dead reckoning metres off), 10 landmarks, range-bearing
    readings with 20 % random range outliers; each landmark started at its first sighting."""
    rng = np.random.default_rng(seed)
    poses = [gtsam.Pose2(8 * math.cos(a), 8 * math.sin(a), a + math.pi / 2)
             for a in np.linspace(0, 2 * math.pi, n, endpoint=False)]
    lms = rng.uniform(-12, 12, (10, 2))
    sb, sr = 0.02, 0.05
    so = np.array([0.05, 0.05, SO_TH])
    det = Detection2D(sr, sb)
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorPose2(X(0), poses[0], gtsam.noiseModel.Isotropic.Sigma(3, 1e-3)))
    v = gtsam.Values()
    cur = poses[0]
    dr = [cur]
    for i in range(1, n):
        d = poses[i - 1].between(poses[i]).compose(gtsam.Pose2(*rng.normal(0, so)))
        g.add(gtsam.BetweenFactorPose2(X(i - 1), X(i), d, gtsam.noiseModel.Diagonal.Sigmas(so)))
        cur = cur.compose(d)
        dr.append(cur)
    for i, p in enumerate(dr):
        v.insert(X(i), p)
    reads = []
    for i, p in enumerate(poses):
        for j, m in enumerate(lms):
            ze = det.expected(p, m)
            if ze[0] < 9:
                z = det.rvs(ze, random_state=rng)
                if rng.random() < 0.2:
                    z[0] = rng.uniform(0, 10.0)
                reads.append((i, j, z))
    seen = set()
    for i, j, z in reads:
        if j not in seen:
            seen.add(j)
            v.insert(L(j), dr[i].transformFrom(z[0] * np.array([math.cos(z[1]), math.sin(z[1])])))
    return g, v, reads, poses, (sb, sr)


def _with_split_readings(g0, reads, nb, nr):
    """g0 + each reading as gtsam's BearingFactor2D and RangeFactor2D, each with its own mixture;
    returns (graph, bearing factor indices, range factor indices)."""
    g = gtsam.NonlinearFactorGraph(g0)
    ib, ir = [], []
    for i, j, z in reads:
        ib.append(g.size())
        g.add(lm.bearing_factor_2d(X(i), L(j), z[1], nb))
        ir.append(g.size())
        g.add(lm.range_factor_2d(X(i), L(j), z[0], nr))
    return g, ib, ir


def _assert_variances_are_marginals(g, idx, est, var):
    """Residual variances diag(J Sigma J^T) against gtsam.Marginals' joint covariances."""
    marg = gtsam.Marginals(g, est)
    for k in (0, 7, 19, 29):
        f = g.at(idx[k]).cloneWithNewNoiseModel(gtsam.noiseModel.Unit.Create(2)).linearize(est)
        A, _ = f.jacobian()
        S = marg.jointMarginalCovariance(gtsam.KeyVector(list(f.keys()))).fullMatrix()
        np.testing.assert_allclose(var[k], np.diag(A @ S @ A.T), rtol=0.12)


def _ate(values, poses):
    return math.sqrt(np.mean([np.sum((values.atPose2(X(i)).translation() - p.translation()) ** 2)
                              for i, p in enumerate(poses)]))


def test_graduated_selftune_converges_from_dead_reckoning():
    g0, v, reads, poses, (sb, sr) = _drifting()
    nb = noise.GaussianUniform(sb, 0.9, 1 / (2 * math.pi))     # the sensor's nominal sigmas
    nr = noise.GaussianUniform(sr, 0.9, 1 / 12.0)
    g, ib, ir = _with_split_readings(g0, reads, nb, nr)
    dr = _ate(v, poses)
    plain = selftune(g, v, [nb, nr], [ib, ir], graduated=False, max_rounds=10)
    grad = selftune(g, v, [nb, nr], [ib, ir], max_rounds=10)
    a_plain, a_grad = _ate(plain.values, poses), _ate(grad.values, poses)
    assert dr > 1.0, dr
    assert a_grad < 0.15, (a_grad, a_plain, dr)
    assert a_grad < 0.5 * a_plain, (a_grad, a_plain, dr)
    fb, fr = grad.noise
    assert fr.w_inlier == pytest.approx(0.8, abs=0.08)   # 20 % range outliers found
    assert fb.w_inlier > 0.95                             # bearings were kept clean


def test_log_det_information_matches_dense_gauss_newton_hessian():
    import gtsam
    from slam.selftune import log_det_information
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(0, 0, 0), gtsam.noiseModel.Diagonal.Sigmas(np.array([0.1, 0.2, 0.05]))))
    v = gtsam.Values()
    v.insert(0, gtsam.Pose2(0.01, -0.02, 0.003))
    for i in range(1, 4):
        g.add(gtsam.BetweenFactorPose2(i - 1, i, gtsam.Pose2(1.0, 0.1, 0.2),
                                       gtsam.noiseModel.Diagonal.Sigmas(np.array([0.05, 0.03, 0.01 * i]))))
        v.insert(i, gtsam.Pose2(i * 1.0, 0.1 * i, 0.2 * i + 0.01))
    A, _ = g.linearize(v).jacobian()
    sign, ref = np.linalg.slogdet(A.T @ A)
    assert sign > 0 and abs(log_det_information(g, v) - ref) < 1e-8 * max(1.0, abs(ref))


# ------------------------------------------------------------------------------ IRLS x-steps
def _split(seed=6):
    """_drifting with one GaussianUniform per reading component, each started 3x wide."""
    g0, v, reads, poses, (sb, sr) = _drifting(seed=seed)
    nb = noise.GaussianUniform(3 * sb, 0.7, 1 / (2 * math.pi))
    nr = noise.GaussianUniform(3 * sr, 0.7, 1 / 12.0)
    g, ib, ir = _with_split_readings(g0, reads, nb, nr)
    return g, v, [nb, nr], [ib, ir], poses


def test_irls_system_is_gtsams_linearisation_of_the_mixture_graph():
    """_System's H and undamped step equal gtsam's own linearisation of the mixture factors
    (Robust(Custom) noise: sqrt(weight) whitening) at a point away from the optimum."""
    from slam.selftune import _others, _Probe, _System, _whitened_jacobian
    g, v, noises, groups, _ = _split()
    system = _System(_Probe(g, groups), _others(g, groups), v)
    pt = system.at(v)
    w = system._weights(pt, noises)
    H = system._information(pt, w)
    A, _, _ = _whitened_jacobian(g, v)
    np.testing.assert_allclose(H.toarray(), (A.T @ A).toarray(), rtol=1e-9, atol=1e-9 * abs(H).max())
    b_m = -np.concatenate([r.ravel() for r in pt.rs])
    dx = np.linalg.solve(H.toarray(), pt.A_o.T @ pt.b_o + pt.J.T @ (w * b_m))
    delta = g.linearize(v).optimize()
    ref = np.concatenate([delta.at(k) for k in system.keys])
    np.testing.assert_allclose(dx, ref, atol=1e-8 * np.abs(ref).max())
    # the joint log-likelihood is the graph's -error up to a constant (the mixtures' log p(0))
    n0 = sum(len(idx) * nz._lp0 for nz, idx in zip(noises, groups))
    assert system.loglik(pt, noises) == pytest.approx(n0 - g.error(v), rel=1e-9)


def test_irls_x_steps_reach_the_estimate_of_full_lm_solves():
    """The vectorised IRLS rounds and x_steps="solve" (a full slam.optimize LM solve per round,
    what graphs of CustomFactors take) find the same noise and estimate from the same start."""
    import slam.selftune as st_mod
    g, v, noises, groups, poses = _split()
    fast = selftune(g, v, noises, groups)
    assert fast.results[-1].backend == "scipy"
    slow = selftune(g, v, noises, groups, x_steps="solve")
    assert slow.results[-1].backend == "gtsam"
    for a, b in zip(fast.noise, slow.noise):
        assert a.sigma[0] == pytest.approx(b.sigma[0], rel=0.05)
        assert a.w_inlier == pytest.approx(b.w_inlier, abs=0.02)
    a_fast, a_slow = _ate(fast.values, poses), _ate(slow.values, poses)
    assert a_fast < 0.15 and abs(a_fast - a_slow) < 0.01, (a_fast, a_slow)
    # the returned estimate is a minimum of the user's graph at the returned noise: LM from it
    # (gtsam's own, on the mixture factors' true -log p) finds nothing to gain
    final = st_mod._renoise(g, groups, list(fast.noise))
    polished = optimize(final, fast.values, "lm")
    assert polished.initial_error - polished.final_error < 1e-3 * len(groups[0] + groups[1])


def test_irls_variances_match_joint_marginals():
    """_System.variances (from an x-step's factorisation) = J_i Sigma J_i^T of gtsam's Marginals."""
    from slam.selftune import _others, _Probe, _System
    g, v, readings, (sb, sr, so) = _chain()
    nz = noise.GaussianUniform([sb, sr], 1.0, 0.0)
    idx = []
    for i, j, z in readings:
        idx.append(g.size())
        g.add(lm.bearing_range_factor_2d(X(i), L(j), z[1], z[0], nz.model()))
    est = optimize(g, v, "lm").values
    system = _System(_Probe(g, [idx]), _others(g, [idx]), est)
    _, _, _, fac = system.x_step(system.at(est), [nz])
    var = system.variances(fac, samples=4000, seed=3)[0]
    _assert_variances_are_marginals(g, idx, est, var)

# ------------------------------------------ posterior variance, one reading per pose (MR.CLAM)
def _one_reading_per_pose(n=150, seed=11):
    """A loop, 5 landmarks, ONE bearing and ONE range reading per pose (MR.CLAM's regime: each
    pose's heading can absorb its bearing), loose odometry heading at its true sigma.
    Returns (build, start values, poses, true sigmas)."""
    rng = np.random.default_rng(seed)
    poses = [gtsam.Pose2(6 * math.cos(a), 6 * math.sin(a), a + math.pi / 2)
             for a in np.linspace(0, 2 * math.pi, n, endpoint=False)]
    lms = np.array([[0.0, 0.0], [9.0, 2.0], [-8.0, 3.0], [1.0, -9.0], [2.0, 8.5]])
    sb, sr, so = 0.02, 0.05, np.array([0.03, 0.03, 0.05])
    det = Detection2D(sr, sb)
    odo, cur, v = [], poses[0], gtsam.Values()
    v.insert(X(0), cur)
    for i in range(1, n):
        d = poses[i - 1].between(poses[i]).compose(gtsam.Pose2(*rng.normal(0, so)))
        odo.append(d)
        cur = cur.compose(d)
        v.insert(X(i), cur)
    reads = []
    for i, p in enumerate(poses):
        j = i % len(lms)
        reads.append((i, j, det.rvs(det.expected(p, lms[j]), random_state=rng)))
    for j, m in enumerate(lms):
        v.insert(L(j), gtsam.Point2(*(m + rng.normal(0, 0.2, 2))))

    def build(nzs):
        nb, nr = nzs
        g = gtsam.NonlinearFactorGraph()
        g.add(gtsam.PriorFactorPose2(X(0), poses[0], gtsam.noiseModel.Isotropic.Sigma(3, 1e-3)))
        for i, d in enumerate(odo):
            g.add(gtsam.BetweenFactorPose2(X(i), X(i + 1), d, gtsam.noiseModel.Diagonal.Sigmas(so)))
        ib, ir = [], []
        for i, j, z in reads:
            ib.append(g.size())
            g.add(gtsam.BearingFactor2D(X(i), L(j), gtsam.Rot2(float(z[1])), nb.model()))
            ir.append(g.size())
            g.add(gtsam.RangeFactor2D(X(i), L(j), float(z[0]), nr.model()))
        return g, [ib, ir]

    return build, v, poses, (sb, sr)


def test_posterior_variance_recovers_sigmas_with_one_reading_per_pose():
    """With the odometry noise at its true value, EM with E[r^2] = r^2 + J Sigma J^T recovers the
    bearing and range sigmas within 30 % when each pose sees one reading (measured at fb182d7:
    0.0165 / 0.0543 for 0.02 / 0.05, the 40 rounds used up: EM is slow where the heading absorbs
    the bearing); plain ML EM lets the headings absorb the bearings (-> 1e-8). With the odometry
    heading sigma assumed 0.5x / 1.5x / 2x its truth the same EM ends at 0.038 / 0.010 / 0.011:
    the bearing sigma is only as right as the odometry heading model (BENCHMARKS.md, MR.CLAM)."""
    build, v, poses, (sb, sr) = _one_reading_per_pose()
    nzs = [noise.GaussianUniform(3 * sb, 0.9, 1 / (2 * math.pi)), noise.GaussianUniform(3 * sr, 0.9, 1 / 12.0)]
    kw = dict(max_rounds=40, tol=1e-6, prior_nu=0.0)
    pv = selftune(build, v, nzs, **kw)
    ml = selftune(build, v, nzs, posterior_variance=False, **kw)
    fb, fr = (float(nz.sigma[0]) for nz in pv.noise)
    assert 0.7 * sb < fb < 1.3 * sb, (fb, sb)
    assert 0.7 * sr < fr < 1.3 * sr, (fr, sr)
    assert float(ml.noise[0].sigma[0]) < 0.8 * fb, (ml.noise[0].sigma, fb)   # the collapse without
