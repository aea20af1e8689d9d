"""factors.landmark: Jacobians vs numerical derivatives (2D and 3D, with and without
body_T_sensor), exp(-error) == detection density (table 6.4) up to a constant, the factors in
NonlinearFactorGraph with LM / GN / Dogleg / iSAM2 / IncrementalFixedLagSmoother, bad input."""
from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

from factors import landmark as lm
from factors import noise
from factors.beam import BeamMixture
from factors.detection import Detection2D
from slam.optimize import optimize

X = gtsam.symbol_shorthand.X
L = gtsam.symbol_shorthand.L
T2 = gtsam.Pose2(0.3, -0.1, 0.4)
T3 = gtsam.Pose3(gtsam.Rot3.RzRyRx(0.1, -0.2, 0.3), np.array([0.2, 0.1, -0.3]))


def _values(rng, three_d: bool) -> gtsam.Values:
    v = gtsam.Values()
    if three_d:
        v.insert(X(0), gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 0.7, 3)), rng.normal(0, 1, 3)))
        v.insert(L(0), rng.normal(0, 3, 3) + np.array([5.0, 1.0, 0.5]))
    else:
        v.insert(X(0), gtsam.Pose2(*rng.normal(0, [1, 1, 1])))
        v.insert(L(0), rng.normal(0, 3, 2) + np.array([5.0, 1.0]))
    return v


def _perturbed(v, key, d, three_d):
    w = gtsam.Values(v)
    if key == X(0):
        w.update(key, (v.atPose3(key) if three_d else v.atPose2(key)).retract(d))
    else:
        w.update(key, v.atVector(key) + d)
    return w


def _numerical_jacobian(fun, v, three_d, h=1e-6):
    """d fun(values) / d (pose tangent, point) by central differences."""
    cols = []
    for key, dim in ((X(0), 6 if three_d else 3), (L(0), 3 if three_d else 2)):
        for i in range(dim):
            d = np.zeros(dim)
            d[i] = h
            cols.append((np.atleast_1d(fun(_perturbed(v, key, d, three_d)))
                         - np.atleast_1d(fun(_perturbed(v, key, -d, three_d)))) / (2 * h))
    return np.stack(cols, axis=-1)


def _make(kind, three_d, T, rng, nm):
    kx, kl = X(0), L(0)
    r = float(rng.uniform(2, 8))
    if three_d:
        u = gtsam.Unit3(rng.normal(0, 1, 3))
        return {"range": lambda: lm.range_factor_3d(kx, kl, r, nm, body_T_sensor=T),
                "bearing": lambda: lm.bearing_factor_3d(kx, kl, u, nm, body_T_sensor=T),
                "bearing_range": lambda: lm.bearing_range_factor_3d(kx, kl, u, r, nm, body_T_sensor=T)}[kind]()
    b = float(rng.uniform(-3, 3))
    return {"range": lambda: lm.range_factor_2d(kx, kl, r, nm, body_T_sensor=T),
            "bearing": lambda: lm.bearing_factor_2d(kx, kl, b, nm, body_T_sensor=T),
            "bearing_range": lambda: lm.bearing_range_factor_2d(kx, kl, b, r, nm, body_T_sensor=T)}[kind]()


DIMS = {("range", False): 1, ("bearing", False): 1, ("bearing_range", False): 2,
        ("range", True): 1, ("bearing", True): 2, ("bearing_range", True): 3}


@pytest.mark.parametrize("three_d", [False, True])
@pytest.mark.parametrize("kind", ["range", "bearing", "bearing_range"])
@pytest.mark.parametrize("with_T", [False, True])
def test_jacobians_vs_numerical(kind, three_d, with_T):
    rng = np.random.default_rng(11 + 7 * three_d + 3 * with_T)
    dim = DIMS[(kind, three_d)]
    sig = rng.uniform(0.05, 0.3, dim)
    if three_d and kind != "range":
        sig[1] = sig[0]  # the Unit3 tangent basis is arbitrary: only isotropic bearing noise is meaningful
    gauss = gtsam.noiseModel.Diagonal.Sigmas(sig)
    mix = noise.GaussianUniform(sig, 0.8, 1e-3)
    T = (T3 if three_d else T2) if with_T else None
    gtsam_unit3_basis = three_d and kind != "range" and not with_T
    for _ in range(6):
        v = _values(rng, three_d)
        f = _make(kind, three_d, T, rng, gauss)
        A, b = f.linearize(v).jacobian()
        J = _numerical_jacobian(lambda w: f.unwhitenedError(w) / sig, v, three_d)
        if not gtsam_unit3_basis:
            assert np.allclose(A, J, rtol=1e-5, atol=1e-6), (A, J)
        # gradient of the error: holds for every factor, including gtsam's Unit3 ones whose error
        # vector lives in the moving tangent basis of the prediction (|e| is basis-free)
        g = _numerical_jacobian(lambda w: f.error(w), v, three_d)
        assert np.allclose(-A.T @ b, g.ravel(), rtol=1e-5, atol=1e-6)
        # the same factor with the mixture noise model: gradient-exact IRLS linearisation
        fm = _make(kind, three_d, T, np.random.default_rng(5), mix.model())
        Am, bm = fm.linearize(v).jacobian()
        gm = _numerical_jacobian(lambda w: fm.error(w), v, three_d)
        assert np.allclose(-Am.T @ bm, gm.ravel(), rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("three_d", [False, True])
@pytest.mark.parametrize("kind", ["bearing", "bearing_range"])
def test_custom_with_identity_offset_equals_builtin(kind, three_d):
    rng = np.random.default_rng(3)
    dim = DIMS[(kind, three_d)]
    nm = gtsam.noiseModel.Isotropic.Sigma(dim, 0.1)
    T = gtsam.Pose3() if three_d else gtsam.Pose2()
    for _ in range(5):
        v = _values(rng, three_d)
        seed = int(rng.integers(1 << 30))
        fb = _make(kind, three_d, None, np.random.default_rng(seed), nm)
        fc = _make(kind, three_d, T, np.random.default_rng(seed), nm)
        assert isinstance(fc, gtsam.CustomFactor) and not isinstance(fb, gtsam.CustomFactor)
        assert fc.error(v) == pytest.approx(fb.error(v), rel=1e-10)


@pytest.mark.parametrize("three_d", [False, True])
@pytest.mark.parametrize("with_T", [False, True])
def test_beam_factor_jacobian(three_d, with_T):
    beam = BeamMixture(0.7, 0.15, 0.05, 0.1, sigma_hit=0.3, lambda_short=0.2, range_max=40.0)
    rng = np.random.default_rng(21)
    T = (T3 if three_d else T2) if with_T else None
    make = lm.beam_range_factor_3d if three_d else lm.beam_range_factor_2d
    n_checked = 0
    for _ in range(8):
        v = _values(rng, three_d)
        pose = v.atPose3(X(0)) if three_d else v.atPose2(X(0))
        sensor = pose if T is None else pose.compose(T)
        pt = v.atPoint3(L(0)) if three_d else v.atPoint2(L(0))
        z_exp = sensor.range(pt)
        z = float(np.clip(z_exp + rng.choice([-1, 1]) * rng.uniform(0.05, 1.0), 0.1, 39.0))
        br = noise.BeamRange(beam, z)
        f = make(X(0), L(0), br, body_T_sensor=T)
        assert f.error(v) == pytest.approx(float(-beam.logpdf(z, z_exp)) - br.l_min, abs=1e-9)
        A, _ = f.linearize(v).jacobian()
        J = _numerical_jacobian(lambda w: f.unwhitenedError(w), v, three_d)
        assert np.allclose(A, J, rtol=1e-4, atol=1e-6)
        n_checked += 1
    assert n_checked == 8


def test_error_matches_detection_density():
    """exp(-error) of the Gaussian bearing-range factor == Detection2D density (table 6.4) x const."""
    rng = np.random.default_rng(4)
    sr, sb = 0.15, 0.04
    det = Detection2D(sr, sb)
    nm = gtsam.noiseModel.Diagonal.Sigmas(np.array([sb, sr]))
    for T in (None, T2):
        consts = []
        for _ in range(40):
            v = _values(rng, False)
            pose, pt = v.atPose2(X(0)), v.atPoint2(L(0))
            sensor = pose if T is None else pose.compose(T)
            z_exp = det.expected(sensor, pt)
            z = det.rvs(z_exp, random_state=rng)
            f = lm.bearing_range_factor_2d(X(0), L(0), z[1], z[0], nm, body_T_sensor=T)
            consts.append(f.error(v) + float(det.logpdf(z, z_exp)))
            # the range-only and bearing-only factors: the marginal densities
            fr = lm.range_factor_2d(X(0), L(0), z[0], gtsam.noiseModel.Isotropic.Sigma(1, sr), body_T_sensor=T)
            fb = lm.bearing_factor_2d(X(0), L(0), z[1], gtsam.noiseModel.Isotropic.Sigma(1, sb), body_T_sensor=T)
            assert fr.error(v) + fb.error(v) == pytest.approx(f.error(v), rel=1e-10)
        consts = np.array(consts)
        expect = -(math.log(sr) + math.log(sb) + math.log(2 * math.pi))  # log of the two normalisers
        assert np.allclose(consts, expect, atol=1e-9)


# ------------------------------------------------------------------------------ in graphs
def _slam_2d(outlier_rate=0.2, seed=0, n_poses=25, n_lm=12):
    """A loop of poses, landmarks, bearing-range readings with outliers, odometry."""
    rng = np.random.default_rng(seed)
    poses = [gtsam.Pose2(6 * math.cos(a), 6 * math.sin(a), a + math.pi / 2)
             for a in np.linspace(0, 2 * math.pi, n_poses, endpoint=False)]
    lms = rng.uniform(-10, 10, (n_lm, 2))
    sb, sr, zmax = 0.03, 0.1, 25.0
    det = Detection2D(sr, sb)
    odo = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.05, 0.05, 0.02]))
    meas = []
    for i, p in enumerate(poses):
        for j, m in enumerate(lms):
            z_exp = det.expected(p, m)
            if z_exp[0] > 12:
                continue
            z = det.rvs(z_exp, random_state=rng)
            out = rng.random() < outlier_rate
            if out:
                z = np.array([rng.uniform(0, zmax), rng.uniform(-math.pi, math.pi)])
            meas.append((i, j, z, out))
    init = gtsam.Values()
    odos = []
    cur = poses[0]
    for i in range(n_poses):
        if i > 0:
            d = poses[i - 1].between(poses[i]).compose(gtsam.Pose2(*rng.normal(0, [0.05, 0.05, 0.02])))
            odos.append((i - 1, i, d))
            cur = cur.compose(d)
        init.insert(X(i), cur)
    for j, m in enumerate(lms):
        init.insert(L(j), m + rng.normal(0, 0.5, 2))
    return poses, lms, meas, odos, odo, init, (sb, sr, zmax)


def _graph(poses, meas, odos, odo, nm, factor_T=None):
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorPose2(X(0), poses[0], gtsam.noiseModel.Isotropic.Sigma(3, 1e-3)))
    for a, b, d in odos:
        g.add(gtsam.BetweenFactorPose2(X(a), X(b), d, odo))
    for i, j, z, _ in meas:
        g.add(lm.bearing_range_factor_2d(X(i), L(j), z[1], z[0], nm, body_T_sensor=factor_T))
    return g


def _ate(values, poses):
    return math.sqrt(np.mean([np.sum((values.atPose2(X(i)).translation() - p.translation()) ** 2)
                              for i, p in enumerate(poses)]))


@pytest.fixture(scope="module")
def slam2d():
    poses, lms, meas, odos, odo, init, (sb, sr, zmax) = _slam_2d()
    mix = noise.GaussianUniform([sb, sr], 0.8, 1 / (2 * math.pi * zmax))
    g_mix = _graph(poses, meas, odos, odo, mix)
    gauss = gtsam.noiseModel.Diagonal.Sigmas(np.array([sb, sr]))
    g_gauss = _graph(poses, meas, odos, odo, gauss)
    # the reference: Gaussian noise on the same readings with the outliers removed
    g_clean = _graph(poses, [m for m in meas if not m[3]], odos, odo, gauss)
    ate_clean = _ate(optimize(g_clean, init, "lm").values, poses)
    return poses, meas, odos, odo, init, g_mix, g_gauss, ate_clean


@pytest.mark.parametrize("method", ["lm", "gn", "dogleg", "isam2"])
def test_mixture_factors_with_gtsam_optimizers(slam2d, method):
    poses, meas, odos, odo, init, g_mix, g_gauss, ate_clean = slam2d
    r = optimize(g_mix, init, method, max_iterations=100)
    assert r.backend == "gtsam"  # built-in factors: gtsam's C++ optimisers
    assert r.final_error < r.initial_error
    ate_mix = _ate(r.values, poses)
    ate_gauss = _ate(optimize(g_gauss, init, "lm").values, poses)
    assert ate_mix < 1.3 * ate_clean, (ate_mix, ate_clean)  # 20 % outliers cost < 30 % accuracy
    assert ate_mix < 0.5 * ate_gauss, (ate_mix, ate_gauss)


def test_mixture_factors_with_plain_gtsam_classes(slam2d):
    """Straight gtsam, no slam.optimize: LevenbergMarquardt, GaussNewton, Dogleg, ISAM2."""
    poses, meas, odos, odo, init, g_mix, _, ate_clean = slam2d
    for opt in (gtsam.LevenbergMarquardtOptimizer(g_mix, init),
                gtsam.GaussNewtonOptimizer(g_mix, init),
                gtsam.DoglegOptimizer(g_mix, init)):
        assert _ate(opt.optimize(), poses) < 1.3 * ate_clean
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(0.01)
    params.relinearizeSkip = 1
    isam = gtsam.ISAM2(params)
    isam.update(g_mix, init)
    for _ in range(5):
        isam.update()
    assert _ate(isam.calculateEstimate(), poses) < 1.3 * ate_clean


def _fixed_lag(poses, meas, odos, odo, nm, lag=6.0) -> np.ndarray:
    """Run gtsam.IncrementalFixedLagSmoother pose by pose; per-step position errors."""
    smoother = gtsam.IncrementalFixedLagSmoother(lag)
    seen_lm: set[int] = set()
    est = None
    errs = []
    for i, p in enumerate(poses):
        f = gtsam.NonlinearFactorGraph()
        v = gtsam.Values()
        ts = gtsam.FixedLagSmootherKeyTimestampMap()
        if i == 0:
            f.add(gtsam.PriorFactorPose2(X(0), p, gtsam.noiseModel.Isotropic.Sigma(3, 1e-3)))
            v.insert(X(0), p)
        else:
            a, b, d = odos[i - 1]
            f.add(gtsam.BetweenFactorPose2(X(a), X(b), d, odo))
            v.insert(X(i), est.atPose2(X(i - 1)).compose(d))
        ts.insert((X(i), float(i)))
        for (ii, j, z, _) in meas:
            if ii != i:
                continue
            if j in seen_lm and not est.exists(L(j)):
                continue  # marginalised out of the lag window: its readings are dropped
            if j not in seen_lm:
                # new landmark: initialise from this reading through the current pose guess
                v.insert(L(j), v.atPose2(X(i)).transformFrom(z[0] * np.array([math.cos(z[1]), math.sin(z[1])])))
                seen_lm.add(j)
            ts.insert((L(j), float(i)))
            f.add(lm.bearing_range_factor_2d(X(i), L(j), z[1], z[0], nm))
        smoother.update(f, v, ts)
        est = smoother.calculateEstimate()
        errs.append(float(np.linalg.norm(est.atPose2(X(i)).translation() - p.translation())))
    return np.array(errs)


def test_mixture_factors_in_incremental_fixed_lag_smoother():
    poses, lms, meas, odos, odo, init, (sb, sr, zmax) = _slam_2d(outlier_rate=0.2, seed=1)
    mix = noise.GaussianUniform([sb, sr], 0.8, 1 / (2 * math.pi * zmax))
    gauss = gtsam.noiseModel.Diagonal.Sigmas(np.array([sb, sr]))
    e_mix = _fixed_lag(poses, meas, odos, odo, mix)
    e_clean = _fixed_lag(poses, [m for m in meas if not m[3]], odos, odo, gauss)
    assert np.sqrt(np.mean(e_mix ** 2)) < 1.3 * np.sqrt(np.mean(e_clean ** 2)), (e_mix, e_clean)
    assert e_mix.max() < 0.3


def test_offset_factors_in_graph_with_python_loop():
    """CustomFactors (body_T_sensor bearing-range) solve through slam.optimize's Python loop."""
    poses, lms, meas, odos, odo, init, (sb, sr, zmax) = _slam_2d(outlier_rate=0.1, seed=2, n_poses=15)
    # re-express the readings in a sensor frame at T2
    meas_T = []
    det = Detection2D(sr, sb)
    rng = np.random.default_rng(9)
    for i, j, z, out in meas:
        if out:
            meas_T.append((i, j, np.array([rng.uniform(0, zmax), rng.uniform(-math.pi, math.pi)]), True))
        else:
            meas_T.append((i, j, det.rvs(det.expected(poses[i].compose(T2), lms[j]), random_state=rng), False))
    mix = noise.GaussianUniform([sb, sr], 0.9, 1 / (2 * math.pi * zmax))
    g = _graph(poses, meas_T, odos, odo, mix, factor_T=T2)
    r = optimize(g, init, "lm")
    assert r.backend == "python" and r.converged
    g_clean = _graph(poses, [m for m in meas_T if not m[3]], odos, odo,
                     gtsam.noiseModel.Diagonal.Sigmas(np.array([sb, sr])), factor_T=T2)
    assert _ate(r.values, poses) < 1.3 * _ate(optimize(g_clean, init, "lm").values, poses)


def test_beam_range_only_localisation():
    """Range-only: known beacons, exact beam factors, short readings; LM via slam.optimize."""
    beam = BeamMixture(0.6, 0.3, 0.0, 0.1, sigma_hit=0.05, lambda_short=0.3, range_max=30.0)
    rng = np.random.default_rng(5)
    beacons = np.array([[0, 0], [10, 0], [0, 10], [10, 10], [5, -3], [-3, 5]], float)
    truth = gtsam.Pose2(4.0, 3.0, 0.3)
    g = gtsam.NonlinearFactorGraph()
    g_rob = gtsam.NonlinearFactorGraph()
    g_gau = gtsam.NonlinearFactorGraph()
    v = gtsam.Values()
    start = gtsam.Pose2(4.08, 2.95, 0.3)  # robust losses need a start inside the basin (2 sigma)
    v.insert(X(0), start)
    for j, b in enumerate(beacons):
        v.insert(L(j), b)
        for gg in (g, g_rob, g_gau):
            gg.add(gtsam.PriorFactorPoint2(L(j), b, gtsam.noiseModel.Isotropic.Sigma(2, 1e-4)))
        zs = beam.rvs(np.full(8, truth.range(b)), random_state=rng)
        for br in noise.BeamRange.many(beam, zs):
            g.add(lm.beam_range_factor_2d(X(0), L(j), br))
            g_rob.add(lm.range_factor_2d(X(0), L(j), br.z, br))
            g_gau.add(lm.range_factor_2d(X(0), L(j), br.z, gtsam.noiseModel.Isotropic.Sigma(1, 0.05)))
    g.add(gtsam.PriorFactorPose2(X(0), start, gtsam.noiseModel.Diagonal.Sigmas(np.array([10, 10, 1.0]))))
    r = optimize(g, v, "lm")
    assert r.backend == "python"
    err = float(np.linalg.norm(r.values.atPose2(X(0)).translation() - truth.translation()))
    err_gauss = float(np.linalg.norm(optimize(g_gau, v, "lm").values.atPose2(X(0)).translation()
                                     - truth.translation()))
    err_rob = float(np.linalg.norm(optimize(g_rob, v, "lm").values.atPose2(X(0)).translation()
                                   - truth.translation()))
    assert err < 0.03, err
    assert err < 0.5 * err_gauss, (err, err_gauss)
    assert err < 3 * err_rob + 0.01, (err, err_rob)


# ------------------------------------------------------------------------------ bad input
def test_bad_inputs():
    nm1 = gtsam.noiseModel.Isotropic.Sigma(1, 0.1)
    nm2 = gtsam.noiseModel.Isotropic.Sigma(2, 0.1)
    with pytest.raises(ValueError, match="dimension 1, this factor needs 2"):
        lm.bearing_range_factor_2d(X(0), L(0), 0.1, 2.0, nm1)
    with pytest.raises(ValueError, match="range"):
        lm.bearing_range_factor_2d(X(0), L(0), 0.1, -2.0, nm2)
    with pytest.raises(ValueError, match="measured"):
        lm.range_factor_2d(X(0), L(0), float("nan"), nm1)
    with pytest.raises(ValueError, match="bearing"):
        lm.bearing_range_factor_2d(X(0), L(0), float("inf"), 2.0, nm2)
    with pytest.raises(ValueError, match="bearing"):
        lm.bearing_factor_3d(X(0), L(0), np.zeros(3), nm2)
    with pytest.raises(TypeError, match="pose_key"):
        lm.range_factor_2d("x0", L(0), 1.0, nm1)
    with pytest.raises(TypeError, match="body_T_sensor"):
        lm.range_factor_2d(X(0), L(0), 1.0, nm1, body_T_sensor=gtsam.Pose3())
    with pytest.raises(TypeError, match="noise"):
        lm.range_factor_2d(X(0), L(0), 1.0, 0.1)
    with pytest.raises(ValueError, match="dimension 2, this factor needs 1"):
        lm.range_factor_3d(X(0), L(0), 1.0, noise.GaussianUniform([0.1, 0.1], 0.9, 0.01))
    with pytest.raises(TypeError, match="beam_range"):
        lm.beam_range_factor_2d(X(0), L(0), nm1)


# ------------------------------------------------------------------------------ self-tuning
def test_selftune_recovers_mixture_and_improves_estimate():
    from slam.selftune import selftune
    poses, lms, meas, odos, odo, init, (sb, sr, zmax) = _slam_2d(outlier_rate=0.3, seed=3, n_poses=40)
    u = 1 / (2 * math.pi * zmax)
    wrong = noise.GaussianUniform([3 * sb, 3 * sr], 0.5, u)
    g = _graph(poses, meas, odos, odo, wrong)
    fixed = optimize(g, init, "lm")
    # a start inside the basin (3 x sigma): plain EM (the graduated default: tests/test_selftune.py)
    st = selftune(g, init, wrong, max_rounds=8, graduated=False)
    h = st.loglik_history
    assert all(b >= a - 1e-6 * abs(a) for a, b in zip(h, h[1:])), h
    assert st.converged and st.rounds <= 8
    true_w = 1 - np.mean([m[3] for m in meas])
    assert st.noise.w_inlier == pytest.approx(true_w, abs=0.05)
    assert np.allclose(st.noise.sigma, [sb, sr], rtol=0.2), st.noise.sigma
    # the estimate is as good as with the true mixture (an oracle); a fixed wrong mixture may be
    # better or worse on one seed, so it is not a reference
    oracle = optimize(_graph(poses, meas, odos, odo, noise.GaussianUniform([sb, sr], true_w, u)), init, "lm")
    assert _ate(st.values, poses) <= 1.05 * _ate(oracle.values, poses)
    assert fixed.converged


def test_selftune_with_custom_factors_via_build():
    from slam.selftune import selftune
    poses, lms, meas, odos, odo, init, (sb, sr, zmax) = _slam_2d(outlier_rate=0.2, seed=4, n_poses=12)
    start = noise.GaussianUniform([2 * sb, 2 * sr], 0.6, 1 / (2 * math.pi * zmax))

    def build(nz):
        g = _graph(poses, meas, odos, odo, nz, factor_T=gtsam.Pose2())  # CustomFactors
        return g, list(range(g.size() - len(meas), g.size()))

    with pytest.raises(TypeError, match="cannot be re-noised"):
        g0, idx0 = build(start)
        selftune(g0, init, start, idx0)
    st = selftune(build, init, start, max_rounds=5)
    assert st.loglik_history[-1] > st.loglik_history[0]
    assert st.results[-1].backend == "python"


def test_selftune_groups_split_bearing_and_range():
    """Two noise groups (bearing factors, range factors), each refitted on its own residuals."""
    from slam.selftune import selftune
    poses, lms, meas, odos, odo, init, (sb, sr, zmax) = _slam_2d(outlier_rate=0.3, seed=6, n_poses=40)
    nb = noise.GaussianUniform(5 * sb, 0.5, 1 / (2 * math.pi))
    nr = noise.GaussianUniform(5 * sr, 0.5, 1 / zmax)
    g, _ = _graph(poses, [], odos, odo, None), None
    ib, ir = [], []
    for i, j, z, _ in meas:
        ib.append(g.size())
        g.add(lm.bearing_factor_2d(X(i), L(j), z[1], nb))
        ir.append(g.size())
        g.add(lm.range_factor_2d(X(i), L(j), z[0], nr))
    # a start inside the basin (5 x sigma): plain EM (the graduated default: tests/test_selftune.py)
    st = selftune(g, init, [nb, nr], [ib, ir], max_rounds=10, graduated=False)
    fb, fr = st.noise
    h = st.loglik_history
    assert all(b >= a - 1e-6 * abs(a) for a, b in zip(h, h[1:])), h
    assert fb.sigma[0] == pytest.approx(sb, rel=0.2) and fr.sigma[0] == pytest.approx(sr, rel=0.2)
    true_w = 1 - np.mean([m[3] for m in meas])
    assert fb.w_inlier == pytest.approx(true_w, abs=0.06) and fr.w_inlier == pytest.approx(true_w, abs=0.06)
    with pytest.raises(ValueError, match="index lists"):
        selftune(g, init, [nb, nr], [ib])


# ------------------------------------------------------------------------------ 3D az/el/range
@pytest.mark.parametrize("with_T", [False, True])
def test_azimuth_elevation_range_factor_jacobian_and_detection3d(with_T):
    from factors.detection import Detection3D
    rng = np.random.default_rng(31 + with_T)
    s_az, s_el, s_r = 0.03, 0.02, 0.1
    det = Detection3D(s_r, s_az, s_el)
    nm = gtsam.noiseModel.Diagonal.Sigmas(np.array([s_az, s_el, s_r]))
    T = T3 if with_T else None
    consts = []
    for _ in range(15):
        v = _values(rng, True)
        pose, pt = v.atPose3(X(0)), v.atPoint3(L(0))
        sensor = pose if T is None else pose.compose(T)
        z_exp = det.expected(sensor, pt)
        z = det.rvs(z_exp, random_state=rng)
        f = lm.azimuth_elevation_range_factor_3d(X(0), L(0), z[1], z[2], z[0], nm, body_T_sensor=T)
        A, _ = f.linearize(v).jacobian()
        J = _numerical_jacobian(lambda w: f.unwhitenedError(w) / np.array([s_az, s_el, s_r]), v, True)
        assert np.allclose(A, J, rtol=1e-5, atol=1e-6)
        if z_exp[0] > 9 * s_r and abs(z_exp[2]) < math.pi / 2 - 9 * s_el:
            consts.append(f.error(v) + float(det.logpdf(z, z_exp)))
    assert len(consts) >= 10
    expect = -(math.log(s_r) + math.log(s_az) + math.log(s_el) + 1.5 * math.log(2 * math.pi))
    assert np.allclose(consts, expect, atol=1e-9)
    # the azimuth residual wraps across the cut at +-pi
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose3())
    v.insert(L(0), np.array([-5.0, 0.01, 0.0]))
    f = lm.azimuth_elevation_range_factor_3d(X(0), L(0), -math.pi + 0.01, 0.0, 5.0, nm)
    assert abs(f.unwhitenedError(v)[0]) < 0.02
    with pytest.raises(ValueError, match="elevation"):
        lm.azimuth_elevation_range_factor_3d(X(0), L(0), 0.0, 2.0, 5.0, nm)


@pytest.mark.parametrize("kind", ["max", "scale"])
def test_max_and_scale_mixtures_in_graph(slam2d, kind):
    poses, meas, odos, odo, init, _, g_gauss, ate_clean = slam2d
    sig = [0.03, 0.1]
    if kind == "max":
        nm = noise.MaxMixture(sig, [1.0, 100.0], [0.8, 0.2])
    else:
        nm = noise.ScaleMixture(sig, [1.0, 100.0], [0.75, 0.2], outlier_density=1 / (2 * math.pi * 25))
    g = _graph(poses, meas, odos, odo, nm)
    ate_gauss = _ate(optimize(g_gauss, init, "lm").values, poses)
    ates = []
    for method in ("lm", "gn", "dogleg"):
        r = optimize(g, init, method)
        assert r.converged
        ates.append(_ate(r.values, poses))
    assert np.ptp(ates) < 1e-4  # the three optimisers find the same optimum
    # the max-mixture's broad Gaussian keeps a little pull from far outliers (measured 0.107 m
    # vs 0.065 clean here); the sum-mixture with a uniform floor does not
    assert ates[0] < (1.3 if kind == "scale" else 2.0) * ate_clean
    assert ates[0] < 0.1 * ate_gauss


def test_em_bearing_range_with_short_and_random_outliers():
    from slam.selftune import em_bearing_range
    poses, lms, meas, odos, odo, init, (sb, sr, zmax) = _slam_2d(outlier_rate=0.0, seed=7, n_poses=40)
    rng = np.random.default_rng(8)
    det = Detection2D(sr, sb)
    bad = []
    for k, (i, j, z, _) in enumerate(meas):
        if rng.random() < 0.3:
            if rng.random() < 0.5:  # short: an occluder in front, the bearing is still right
                meas[k] = (i, j, np.array([rng.uniform(0, det.expected(poses[i], lms[j])[0]), z[1]]), True)
            else:
                meas[k] = (i, j, np.array([rng.uniform(0, zmax), rng.uniform(-math.pi, math.pi)]), True)
    base = _graph(poses, [], odos, odo, None)
    readings = [(X(i), L(j), z[1], z[0]) for i, j, z, _ in meas]
    start = noise.BearingRangeMixture(10 * sb, 10 * sr, 0.5, 0.25, 0.25, zmax)
    st = em_bearing_range(base, init, readings, start, max_rounds=40)
    assert st.converged
    assert st.loglik_history[-1] > st.loglik_history[0]
    clean = _graph(poses, [m for m in meas if not m[3]], odos, odo,
                   gtsam.noiseModel.Diagonal.Sigmas(np.array([sb, sr])))
    ate_clean = _ate(optimize(clean, init, "lm").values, poses)
    ate_gauss = _ate(optimize(_graph(poses, meas, odos, odo, gtsam.noiseModel.Diagonal.Sigmas(
        np.array([sb, sr]))), init, "lm").values, poses)
    # measured here: 0.119 m vs 0.071 m with the outliers removed and 0.068 m for the norm-based
    # GaussianUniform; the MAP of this model has a higher likelihood than the truth (checked
    # below) - on one small problem ATE differences of this size are estimator variance
    assert _ate(st.values, poses) < 2.0 * ate_clean
    assert _ate(st.values, poses) < 0.2 * ate_gauss
    frac_bad = np.mean([m[3] for m in meas])
    assert st.noise.weights[0] == pytest.approx(1 - frac_bad, abs=0.06)
    assert st.results[-1].backend == "gtsam"  # x-steps: gtsam's own factors, C++ optimiser
    # the estimate is a maximum of the fitted model's likelihood: better than the truth's
    truth = gtsam.Values()
    for i, p in enumerate(poses):
        truth.insert(X(i), p)
    for j in range(len(lms)):
        truth.insert(L(j), lms[j])
    probes = [lm.bearing_range_factor_2d(a, b, c, d, gtsam.noiseModel.Unit.Create(2)) for a, b, c, d in readings]
    zr = np.array([d for *_, d in readings])

    def loglik(v):
        r = np.array([f.unwhitenedError(v) for f in probes])
        return float(np.sum(st.noise.logpdf(r[:, 0], r[:, 1], zr))) - base.error(v)
    assert loglik(st.values) > loglik(truth)
    # graduated continuation: converges only after the widening has reached 1
    sta = em_bearing_range(base, init, readings, start, max_rounds=40, anneal=30.0)
    assert sta.converged and sta.rounds >= 6  # 30 * 0.5^k > 1 for k < 5
    assert _ate(sta.values, poses) < 0.2 * ate_gauss
    with pytest.raises(ValueError, match="anneal"):
        em_bearing_range(base, init, readings, start, anneal=0.5)
    with pytest.raises(ValueError, match="readings"):
        em_bearing_range(base, init, [], start)
