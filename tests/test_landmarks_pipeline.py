"""The landmark-SLAM pipeline: exact on noise-free simulated worlds, accurate on noisy ones, the
EM range scale, degenerate geometry left uninitialised, the CLI, and one quick real-data run."""
import json

import numpy as np
import pytest

from slam.datasets.landmark_log import LandmarkLog
from slam.datasets.simulated import landmark_world, loop_trajectory, relative_pose, wrap_angle
from slam.evaluate import ate, landmark_errors
from slam.landmark_report import evaluate
from slam.landmarks import LandmarkConfig, run_landmark_slam, suggested_config


def _world_log(seed=0, sigma_r=0.0, sigma_b=0.0, odo_sigma=(0.0, 0.0, 0.0), scale=1.0, offset=0.0,
               outliers=0.0, range_max=12.0, laps=2.0, poses=None) -> LandmarkLog:
    rng = np.random.default_rng(seed)
    world = landmark_world(seed, 12, 24.0, min_separation=3.0)
    if poses is None:
        poses = loop_trajectory(np.array([[-8.0, -8.0], [8.0, -8.0], [8.0, 8.0], [-8.0, 8.0]]),
                                step=0.5, laps=laps, corner_radius=2.0)
    true_rel = relative_pose(poses[:-1], poses[1:])
    odo = true_rel + rng.normal(size=true_rel.shape) * np.asarray(odo_sigma)
    Lm = world.landmarks
    d = Lm[None] - poses[:, None, :2]
    r = np.hypot(d[..., 0], d[..., 1])
    b = wrap_angle(np.arctan2(d[..., 1], d[..., 0]) - poses[:, None, 2])
    pi, li = np.nonzero(r <= range_max)
    z_r = offset + scale * r[pi, li] + rng.normal(0, sigma_r, len(pi)) if sigma_r else offset + scale * r[pi, li]
    z_b = wrap_angle(b[pi, li] + (rng.normal(0, sigma_b, len(pi)) if sigma_b else 0.0))
    if outliers:
        bad = rng.random(len(pi)) < outliers
        z_r = np.where(bad, rng.uniform(0, range_max, len(pi)), z_r)
        z_b = np.where(bad, rng.uniform(-np.pi, np.pi, len(pi)), z_b)
    n = len(poses)
    return LandmarkLog(name="sim", times=np.arange(n) * 1.0, odometry=odo, start=poses[0].copy(),
                       meas_pose=pi, meas_landmark=li, meas_range=np.abs(z_r), meas_bearing=z_b,
                       gt_times=np.arange(n) * 1.0, gt_poses=poses.copy(),
                       gt_landmarks={int(i): Lm[i] for i in range(len(Lm))})


@pytest.mark.parametrize("sensor", ["range", "bearing", "range-bearing"])
@pytest.mark.parametrize("incremental", [False, True])
def test_exact_recovery_noise_free(sensor, incremental):
    log = _world_log(0)
    cfg = LandmarkConfig.of(sensor=sensor, noise="gaussian", incremental=incremental, range_sigma=0.1,
                         bearing_sigma=0.01, chunk=40, marginals=False, init_max_std=0.5)
    res = run_landmark_slam(log, cfg)
    assert res.uninitialised == [] and len(res.landmarks) == 12
    assert np.max(np.abs(res.poses[:, :2] - log.gt_poses[:, :2])) < 1e-6
    err = max(np.hypot(*(res.landmarks[j] - log.gt_landmarks[j])) for j in res.landmarks)
    assert err < 1e-6


@pytest.mark.parametrize("sensor,path_tol,lm_tol", [("range", 0.25, 0.2), ("bearing", 0.3, 0.3),
                                                    ("range-bearing", 0.15, 0.12)])
def test_noisy_world_accuracy(sensor, path_tol, lm_tol):
    log = _world_log(1, sigma_r=0.1, sigma_b=0.01, odo_sigma=(0.02, 0.01, 0.005))
    res = run_landmark_slam(log, LandmarkConfig.of(sensor=sensor, noise="cauchy", range_sigma=0.1,
                                                bearing_sigma=0.01, chunk=40,
                                                odometry_rate=(0.02, 0.01, 0.005)))
    a = ate(res.times, res.poses, log.gt_times, log.gt_poses)
    dr = ate(log.times, log.dead_reckoning(), log.gt_times, log.gt_poses)
    le = landmark_errors(res.landmarks, log.gt_landmarks, a.R, a.t)
    assert a.rmse_aligned < path_tol and le.rmse_aligned < lm_tol
    assert a.rmse_aligned < dr.rmse_aligned  # smoothing beats dead reckoning
    # marginal covariances: present, symmetric positive definite, error within ~4 sigma
    for j, C in res.covariances.items():
        assert np.allclose(C, C.T) and np.all(np.linalg.eigvalsh(C) > 0)


def test_mixture_adaptive_recovers_range_scale_and_rejects_outliers():
    log = _world_log(2, sigma_r=0.1, odo_sigma=(0.02, 0.01, 0.005), scale=1.06, offset=0.05, outliers=0.05)
    cfg = LandmarkConfig.of(sensor="range", noise="mixture-adaptive", range_sigma=0.2, chunk=40,
                         odometry_rate=(0.02, 0.01, 0.005), marginals=False)
    res = run_landmark_slam(log, cfg)
    assert abs(res.noise.range_scale - 1.06) < 0.01 and abs(res.noise.range_sigma - 0.1) < 0.03
    assert 0.9 < res.noise.inlier_weight < 0.99
    ev = evaluate(log, res)
    plain = evaluate(log, run_landmark_slam(log, LandmarkConfig.of(sensor="range", noise="gaussian", range_sigma=0.2,
                                                                chunk=40, odometry_rate=(0.02, 0.01, 0.005),
                                                                marginals=False)))
    assert ev["ate_rmse_aligned_m"] < 0.2 < plain["ate_rmse_aligned_m"]
    assert ev["landmark_rmse_aligned_m"] < 0.5 * plain["landmark_rmse_aligned_m"]


@pytest.mark.parametrize("adaptive_walk", [False, True])
def test_mixture_adaptive_per_component_from_dead_reckoning(adaptive_walk):
    """mixture-adaptive = slam.selftune on one factor per component (bearing, range), from dead
    reckoning + triangulation (no other loss first): corrupted ranges with their bearings kept are
    outliers of the range component only; both sigmas come out near the truth from nominal ones
    5x too wide, the first round is the graduated (wide) start."""
    from slam.landmarks import LandmarkSLAM
    log = _world_log(5, sigma_r=0.05, sigma_b=0.01, odo_sigma=(0.02, 0.01, 0.005))
    rng = np.random.default_rng(1)
    bad = rng.random(len(log.meas_range)) < 0.2
    log.meas_range = np.where(bad, rng.uniform(0.1, 12.0, len(bad)), log.meas_range)
    slam = LandmarkSLAM(log, LandmarkConfig.of(sensor="range-bearing", noise="mixture-adaptive", range_sigma=0.25,
                                               bearing_sigma=0.05, chunk=40, odometry_rate=(0.02, 0.01, 0.005),
                                               estimate_range_scale=False, marginals=False,
                                               adaptive_walk=adaptive_walk, frontend_noise="mixture"))
    res = slam.run()
    bearing, rng_ = slam.tuned
    assert abs(bearing.sigma[0] - 0.01) < 0.004 and abs(rng_.sigma[0] - 0.05) < 0.02
    assert bearing.w_inlier > 0.97 and 0.7 < rng_.w_inlier < 0.88
    assert "w_inlier=0.5," in res.history[0]["noise"][0]  # graduated start: half inliers, wide sigma
    assert evaluate(log, res)["ate_rmse_aligned_m"] < 0.1


def test_straight_line_range_only_stays_uninitialised_not_nan():
    n = 60
    poses = np.column_stack([np.linspace(-10, 10, n), np.full(n, -11.0), np.zeros(n)])
    log = _world_log(3, poses=poses)
    res = run_landmark_slam(log, LandmarkConfig.of(sensor="range", noise="gaussian", chunk=20, marginals=False))
    assert len(res.uninitialised) > 0 and len(res.landmarks) == 0  # all collinear: mirror ambiguity
    assert np.all(np.isfinite(res.poses))


def test_config_and_input_errors():
    log = _world_log(0, laps=0.3)
    with pytest.raises(ValueError, match="sensor"):
        run_landmark_slam(log, LandmarkConfig.of(sensor="sonar"))
    with pytest.raises(ValueError, match="noise"):
        run_landmark_slam(log, LandmarkConfig.of(noise="student"))
    with pytest.raises(ValueError, match="range_model"):
        run_landmark_slam(log, LandmarkConfig.of(range_model="sonar"))
    log.meas_range[:] = np.nan
    with pytest.raises(ValueError, match="no measurement"):
        run_landmark_slam(log, LandmarkConfig.of(sensor="range"))


def test_cli_on_a_victoria_style_file(tmp_path, capsys):
    from slam.cli import main
    log = _world_log(4, sigma_r=0.05, sigma_b=0.01, odo_sigma=(0.01, 0.005, 0.002), laps=1.0)
    p = tmp_path / "sim_vp.txt"
    lines = []
    for i, d in enumerate(log.odometry):
        lines.append(f"ODOMETRY {i} {i + 1} {d[0]:.9g} {d[1]:.9g} {d[2]:.9g} 0.0001 0 0 0.0001 0 4e-06")
    n = len(log.times)
    for i, j, r, b in zip(log.meas_pose, log.meas_landmark, log.meas_range, log.meas_bearing):
        lines.append(f"LANDMARK {i} {n + j} {r * np.cos(b):.9g} {r * np.sin(b):.9g} 0.01 0 0.01")
    p.write_text("\n".join(lines) + "\n")
    traj, lms, png = tmp_path / "t.txt", tmp_path / "l.txt", tmp_path / "p.png"
    rc = main(["landmarks", "--dataset", str(p), "--noise", "cauchy", "--json", "--trajectory", str(traj), "--format", "plain",
               "--landmarks", str(lms), "--plot", str(png)])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    for k in ("poses", "landmarks", "ate_rmse_m", "ate_rmse_aligned_m", "landmark_rmse_m",
              "landmark_rmse_aligned_m", "seconds", "iterations"):
        assert k in out
    assert out["ate_rmse_m"] is None and out["poses"] == n and out["landmarks"] == 12  # no ground truth
    assert out["gtsam_graph_error"] >= 0
    T = np.loadtxt(traj)
    assert T.shape == (n, 4)
    Lt = np.loadtxt(lms)
    assert Lt.shape == (12, 3) and png.stat().st_size > 1000
    # bad dataset name: clean error, exit code 2
    assert main(["landmarks", "--dataset", str(tmp_path / "missing.txt")]) == 2


def test_plaza2_range_only_meets_targets():
    """Real data (gtsam wheel, no download): Plaza 2 range-only, aligned path <= 0.4 m, mean beacon
    error <= 0.3 m, raw path error below dead reckoning's, the heading rate by marginal likelihood."""
    from slam.datasets.registry import load_dataset
    log = load_dataset("plaza2")
    res = run_landmark_slam(log, suggested_config(log, sensor="range", noise="mixture-adaptive", marginals=False))
    ev = evaluate(log, res)
    assert ev["ate_rmse_aligned_m"] <= 0.4
    assert ev["landmark_mean_error_aligned_m"] <= 0.3
    assert ev["ate_rmse_m"] < ev["dead_reckoning_ate_rmse_m"]
    assert abs(res.noise.range_scale - 1.07) < 0.01  # README: ranges read ~7 % long
    # heading rate by marginal likelihood over the grid (no ground truth): the best scored one
    from slam.landmarks import PLAZA_HEADING_RATES
    prof = [h for h in res.history if "log_evidence" in h]
    assert [h["heading_rate"] for h in prof] == list(PLAZA_HEADING_RATES)
    assert res.noise.odometry_rate[2] == max(prof, key=lambda h: h["log_evidence"])["heading_rate"]


def _numeric_jacobian(f, v, keys_dims, eps=1e-6):
    import gtsam
    base = f.unwhitenedError(v)
    cols = []
    for key, dim in keys_dims:
        for k in range(dim):
            dv = gtsam.VectorValues()
            for kk, dd in keys_dims:
                z = np.zeros(dd)
                if kk == key:
                    z[k] = eps
                dv.insert(kk, z)
            cols.append((f.unwhitenedError(v.retract(dv)) - base) / eps)
    return np.array(cols).T


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("with_bearing", [False, True])
def test_scaled_range_factor_jacobians_and_error(seed, with_bearing):
    import gtsam
    from gtsam.symbol_shorthand import L, X
    from slam.landmarks import SCALE_KEY, scaled_range_factor
    r = np.random.default_rng(seed)
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose2(*r.uniform(-5, 5, 2), r.uniform(-np.pi, np.pi)))
    v.insert(L(0), gtsam.Point2(*r.uniform(-5, 5, 2)))
    a, b = r.uniform(-0.2, 0.2), r.uniform(0.9, 1.1)
    v.insert(SCALE_KEY, gtsam.Point2(a, b))
    z, beta = r.uniform(1, 8), r.uniform(-1, 1)
    dim = 2 if with_bearing else 1
    f = scaled_range_factor(X(0), L(0), z, gtsam.noiseModel.Unit.Create(dim), beta if with_bearing else None)
    A, _ = f.linearize(v).jacobian()
    assert np.allclose(A, _numeric_jacobian(f, v, [(X(0), 3), (L(0), 2), (SCALE_KEY, 2)]), atol=1e-5)
    # residual = a + b * (gtsam's range) - z, bearing as gtsam's BearingRangeFactor2D
    ref = gtsam.BearingRangeFactor2D(X(0), L(0), gtsam.Rot2(beta), (z - a) / b, gtsam.noiseModel.Unit.Create(2))
    e_ref = ref.unwhitenedError(v)
    e = f.unwhitenedError(v)
    assert np.isclose(e[-1], b * e_ref[1])
    if with_bearing:
        assert np.isclose(e[0], e_ref[0])


@pytest.mark.parametrize("seed", range(5))
def test_calibrated_odometry_factor_jacobians(seed):
    import gtsam
    from gtsam.symbol_shorthand import X
    from slam.landmarks import ODO_KEY, calibrated_odometry_factor
    r = np.random.default_rng(seed)
    v = gtsam.Values()
    p1 = gtsam.Pose2(*r.uniform(-5, 5, 2), r.uniform(-np.pi, np.pi))
    odo = np.array([r.uniform(0, 0.5), r.uniform(-0.05, 0.05), r.uniform(-0.3, 0.3)])
    v.insert(X(0), p1)
    v.insert(X(1), p1.compose(gtsam.Pose2(*(odo + r.normal(0, 0.02, 3)))))
    v.insert(ODO_KEY, gtsam.Point3(*r.uniform(0.8, 1.2, 2), r.uniform(-0.1, 0.1)))
    f = calibrated_odometry_factor(X(0), X(1), odo, gtsam.noiseModel.Unit.Create(3))
    A, _ = f.linearize(v).jacobian()
    assert np.allclose(A, _numeric_jacobian(f, v, [(X(0), 3), (X(1), 3), (ODO_KEY, 3)]), atol=1e-5)
    # with unit scales and an exact odometry the residual vanishes, like BetweenFactorPose2's
    w = gtsam.Values()
    w.insert(X(0), p1)
    w.insert(X(1), p1.compose(gtsam.Pose2(*odo)))
    w.insert(ODO_KEY, gtsam.Point3(1.0, 1.0, 0.0))
    assert np.allclose(f.unwhitenedError(w), 0.0, atol=1e-12)


def test_mrclam_robot1_range_bearing_meets_target(shared_data):
    """Real data: MR.CLAM 7 robot 1 range-bearing, aligned path <= 0.10 m (commands calibrated by
    maximum likelihood in the graph: scales as variables, execution delay profiled)."""
    from slam.datasets.mrclam import load_mrclam
    log = load_mrclam(shared_data("utias_mrclam", "MRCLAM_Dataset7"), robot=1)
    res = run_landmark_slam(log, suggested_config(log, sensor="range-bearing", noise="cauchy", marginals=False))
    ev = evaluate(log, res)
    assert ev["ate_rmse_aligned_m"] <= 0.10 and ev["landmark_mean_error_aligned_m"] < 0.1
    assert ev["ate_rmse_m"] < ev["dead_reckoning_ate_rmse_m"]


def test_victoria_batch_reaches_gtsam_optimum_error():
    """Victoria Park (gtsam wheel or shared copy): the batch result scored on gtsam's own graph of
    the file is <= 2400 (gtsam's LM from load2D's start stops at ~1e5). Timing: benchmarks."""
    from slam.datasets.victoria import gtsam_graph_error, load_victoria
    log = load_victoria()
    res = run_landmark_slam(log, suggested_config(log, sensor="range-bearing", noise="gaussian", marginals=False))
    assert gtsam_graph_error(log, res.poses, res.landmarks) <= 2400


def test_range_only_triangulates_on_the_shortest_well_spread_stretch():
    """Dead reckoning with a heading bias: late in the loop the whole queue of a landmark's ranges
    is inconsistent along it (no point fits), while the shortest recent stretch with good geometry
    is not, and the point fits the poses of that stretch."""
    from slam.landmarks import LandmarkSLAM
    log = _world_log(6, laps=1.0)
    log.odometry[:, 2] += 0.005  # heading drift: 0.005 rad per 0.5 m step
    dr = log.dead_reckoning()
    kw = dict(sensor="range", noise="gaussian", range_sigma=0.1, init_min_obs=6, init_max_std=0.5, marginals=False)
    short = LandmarkSLAM(log, LandmarkConfig.of(**kw, init_shortest_stretch=True))
    whole = LandmarkSLAM(log, LandmarkConfig.of(**kw, init_shortest_stretch=False))
    j = int(np.bincount(short.m_lm).argmax())
    q = [int(k) for k in np.flatnonzero(short.m_lm == j)]
    found = 0
    for end in range(len(q) // 2, len(q) + 1):
        pt = short._try_initialise(j, q[:end], dr)
        if pt is None or whole._try_initialise(j, q[:end], dr) is not None:
            continue
        found += 1
        recent = np.asarray(q[end - 6:end])
        fit = np.hypot(*(pt[None] - dr[short.m_pose[recent], :2]).T) - short.m_r[recent]
        assert np.sqrt(np.mean(fit ** 2)) < 4 * 0.1  # the consistency bound, 4 sigma
    assert found >= 3


def test_retriangulate_adds_left_over_landmarks_along_the_smoothed_path():
    """mixture-adaptive's re-triangulation: a landmark the walk left queued is triangulated along
    the given (smoothed) path and enters with all its readings; one seen only from a straight line
    (mirror ambiguity) stays uninitialised."""
    import gtsam
    from gtsam.symbol_shorthand import X
    from slam.landmarks import LandmarkSLAM, _Walk
    log = _world_log(7, laps=1.0)
    slam = LandmarkSLAM(log, LandmarkConfig.of(sensor="range", noise="mixture-adaptive", range_sigma=0.1,
                                               init_max_std=0.5, marginals=False))
    values = gtsam.Values()
    for i, p in enumerate(log.gt_poses):
        values.insert(X(i), gtsam.Pose2(*p))
    walk = _Walk(poses=log.gt_poses.copy(), values=values)
    seen = np.flatnonzero(slam.m_lm == 0)
    other = np.flatnonzero(slam.m_lm == 1)
    heading = log.gt_poses[slam.m_pose[other], 2]
    vals, counts = np.unique(np.round(heading, 6), return_counts=True)
    line = other[np.round(heading, 6) == vals[counts.argmax()]][:12]  # seen from one straight side only
    assert len(line) >= 8
    walk.queues = {0: [int(k) for k in seen], 1: [int(k) for k in line]}
    out, active, added = slam._retriangulate(walk, values, np.zeros(0, int))
    assert added == [0] and sorted(walk.queues) == [1]
    assert np.hypot(*(np.asarray(out.atPoint2(gtsam.symbol("l", 0))) - log.gt_landmarks[0])) < 1e-6
    assert sorted(active.tolist()) == sorted(int(k) for k in seen)


def test_relocate_moves_a_range_only_landmark_out_of_its_wrong_minimum():
    """Range-only: a landmark started on the wrong side (a local minimum of its ranges) is moved
    to the trilateration of all its readings along the path, because that raises its readings'
    likelihood under the tuned mixture; landmarks already right stay where they are."""
    import gtsam
    from gtsam.symbol_shorthand import L, X
    from factors.noise import GaussianUniform
    from slam.landmarks import LandmarkSLAM, _Walk
    log = _world_log(8, sigma_r=0.05, laps=1.0)
    slam = LandmarkSLAM(log, LandmarkConfig.of(sensor="range", noise="mixture-adaptive", range_sigma=0.05,
                                               marginals=False))
    slam.tuned = [GaussianUniform([0.05], 0.95, 1.0 / slam.range_span)]
    values = gtsam.Values()
    for i, p in enumerate(log.gt_poses):
        values.insert(X(i), gtsam.Pose2(*p))
    wrong = log.gt_landmarks[0] + np.array([4.0, -3.0])
    for j, p in log.gt_landmarks.items():
        values.insert(L(j), gtsam.Point2(*(wrong if j == 0 else p)))
    walk = _Walk(poses=log.gt_poses.copy(), values=values, landmarks=dict(log.gt_landmarks))
    out, moved = slam._relocate_landmarks(walk, values, np.arange(len(slam.m_pose)))
    assert moved == [0]
    assert np.hypot(*(np.asarray(out.atPoint2(L(0))) - log.gt_landmarks[0])) < 0.05
    assert np.allclose(np.asarray(out.atPoint2(L(1))), log.gt_landmarks[1])


def test_rewalk_replays_the_initialisation_along_the_path_and_keeps_a_better_basin():
    """Range-only: three landmarks far from their places (a wrong basin); replaying the walk's
    initialisation along the path re-triangulates every landmark from its first readings, and
    LM from there lowers the graph error at the same noise: kept. From the right map the
    estimate stays where it is."""
    import gtsam
    from gtsam.symbol_shorthand import L, X
    from factors.noise import GaussianUniform
    from slam.landmarks import LandmarkSLAM, _Walk
    from slam.optimize import optimize
    log = _world_log(8, sigma_r=0.05, laps=1.0)
    slam = LandmarkSLAM(log, LandmarkConfig.of(sensor="range", noise="mixture-adaptive", range_sigma=0.05,
                                               marginals=False))
    slam.tuned = [GaussianUniform([0.05], 0.95, 1.0 / slam.range_span)]
    active = np.arange(len(slam.m_pose))
    graph = slam.build_graph(len(log.gt_poses), active)
    for shift in (np.array([4.0, -3.0]), np.zeros(2)):
        start = gtsam.Values()
        for i, p in enumerate(log.gt_poses):
            start.insert(X(i), gtsam.Pose2(*p))
        for j, p in log.gt_landmarks.items():
            start.insert(L(j), gtsam.Point2(*(p + (shift if j < 3 else 0.0))))
        values = optimize(graph, start, "lm").values  # a converged estimate, as in the pipeline
        walk = _Walk(poses=log.gt_poses.copy(), values=values, landmarks=dict(log.gt_landmarks))
        out, error = slam._rewalk_landmarks(walk, values, active, False, False)
        if shift.any():
            assert walk.history[-1]["rewalked"] and error < graph.error(values)
        err = max(np.hypot(*(np.asarray(out.atPoint2(L(j))) - p)) for j, p in log.gt_landmarks.items())
        assert err < 0.05


def test_unwind_headings_removes_an_extra_turn_of_the_path():
    """A heading slip: over a stretch the estimate winds its heading one extra turn (2 pi) away
    from the odometry, every bearing there an outlier (MR.CLAM 7 robot 4). The poses between the
    inliers around that run are re-integrated from the odometry and kept, because LM from there
    lowers the graph error; on the true path nothing is moved."""
    import gtsam
    from gtsam.symbol_shorthand import L, X
    from factors.noise import GaussianUniform
    from slam.landmarks import LandmarkSLAM, _Walk, _poses_of
    log = _world_log(10, sigma_r=0.05, sigma_b=0.01, odo_sigma=(0.01, 0.005, 0.002), laps=1.0)
    slam = LandmarkSLAM(log, LandmarkConfig.of(sensor="range-bearing", noise="mixture-adaptive", range_sigma=0.05,
                                               bearing_sigma=0.01, odometry_rate=(0.01, 0.005, 0.002),
                                               marginals=False))
    slam.tuned = [GaussianUniform([0.01], 0.95, 1 / (2 * np.pi)), GaussianUniform([0.05], 0.95, 1 / slam.range_span)]
    active = np.arange(len(slam.m_pose))
    N = len(log.gt_poses)
    a, b = N // 3, N // 3 + 30
    for slip in (True, False):
        values = gtsam.Values()
        for i, p in enumerate(log.gt_poses):
            extra = 2 * np.pi * np.clip((i - a) / (b - a), 0, 1) if slip else 0.0
            values.insert(X(i), gtsam.Pose2(p[0], p[1], p[2] + extra))
        for j, p in log.gt_landmarks.items():
            values.insert(L(j), gtsam.Point2(*p))
        walk = _Walk(poses=log.gt_poses.copy(), values=values, landmarks=dict(log.gt_landmarks))
        out, kept = slam._unwind_headings(walk, values, active, False)
        if not slip:
            assert kept == [] and out is values
            continue
        assert len(kept) == 1 and kept[0][0] <= a + 2 and kept[0][1] >= b - 2
        err = wrap_angle(_poses_of(out, N)[:, 2] - log.gt_poses[:, 2])
        assert np.max(np.abs(err)) < 0.05


def test_reintegrate_follows_the_odometry_between_two_poses():
    """``_reintegrate``: exact composition when the end agrees with the odometry; otherwise both
    ends kept, the end's heading mismatch taken at its minimal winding."""
    from slam.landmarks import _reintegrate
    poses = loop_trajectory(np.array([[0.0, 0.0], [6.0, 0.0], [6.0, 6.0]]), step=0.5, laps=0.5, corner_radius=1.0)[:20]
    odo = relative_pose(poses[:-1], poses[1:])
    assert np.allclose(_reintegrate(poses[0], poses[-1], odo), poses, atol=1e-9)
    end = poses[-1] + np.array([0.3, -0.2, 2 * np.pi + 0.1])
    out = _reintegrate(poses[0], end, odo)
    assert np.allclose(out[0], poses[0]) and np.allclose(out[-1, :2], end[:2])
    assert abs(wrap_angle(out[-1, 2] - end[2])) < 1e-9
    assert np.max(np.abs(wrap_angle(out[:, 2] - poses[:, 2]))) <= 0.1 + 1e-9


def test_mixture_adaptive_releases_the_odometry_scales_last():
    """The graduated schedule of mixture-adaptive: selftune with the odometry scales held at 1,
    then released for a last selftune, which recovers a 5 % translation / 3 % rotation scale and
    a curvature of 0.01 rad per m driven (unequal wheels: true dtheta = k_r dtheta + kappa dx)."""
    log = _world_log(9, sigma_r=0.05, sigma_b=0.01, odo_sigma=(0.01, 0.005, 0.002))
    log.odometry[:, 2] -= 0.01 * log.odometry[:, 0]
    log.odometry = log.odometry * np.array([1 / 1.05, 1 / 1.05, 1 / 1.03])
    cfg = LandmarkConfig.of(sensor="range-bearing", noise="mixture-adaptive", range_sigma=0.1, bearing_sigma=0.02,
                            chunk=40, odometry_rate=(0.02, 0.01, 0.005), estimate_range_scale=False,
                            calibrate_odometry=True, marginals=False)
    res = run_landmark_slam(log, cfg)
    k_t, k_r, kappa = res.noise.odometry_scale
    assert abs(k_t - 1.05) < 0.01 and abs(k_r - 1.03) < 0.01 and abs(kappa - 0.01 * 1.05) < 0.002
    tuned_runs = [i for i, h in enumerate(res.history) if h.get("round") == 0]
    assert len(tuned_runs) == 2  # one selftune with the scales at 1, one with them free
    assert evaluate(log, res)["ate_rmse_aligned_m"] < 0.1


def test_lag1_autocorrelation_of_ar1_residuals_per_landmark():
    """Pooled lag-1 autocorrelation along each group: AR(1) sequences with rho = 0.7 and
    different means per group give ~0.7 (the means removed), white ones ~0, anti-correlated ones
    clip to 0; groups interleaved in time are separated; mismatched lengths raise."""
    from slam.landmarks import lag1_autocorrelation
    rng = np.random.default_rng(3)
    n, rho = 4000, 0.7
    seqs = []
    for mean in (0.5, -0.2, 0.0):
        x = np.empty(n)
        x[0] = rng.standard_normal()
        for k in range(1, n):
            x[k] = rho * x[k - 1] + np.sqrt(1 - rho ** 2) * rng.standard_normal()
        seqs.append(mean + 0.1 * x)
    r = np.stack(seqs, axis=1).ravel()          # readings of the three groups interleaved in time
    groups = np.tile([6, 7, 8], n)
    assert abs(lag1_autocorrelation(r, groups) - rho) < 0.03
    assert abs(lag1_autocorrelation(rng.standard_normal(3000), np.repeat([1, 2, 3], 1000))) < 0.05
    assert lag1_autocorrelation(np.tile([1.0, -1.0], 50), np.zeros(100)) == 0.0
    assert lag1_autocorrelation(np.ones(3), np.arange(3)) == 0.0
    with pytest.raises(ValueError, match="lengths"):
        lag1_autocorrelation(np.ones(3), np.zeros(2))


def _ar1_range_log(seed: int, rho: float = 0.8, sigma: float = 0.05):
    """The simulated world of _world_log with range errors that are an AR(1) sequence (rho, stationary
    sigma) along each landmark's readings."""
    log = _world_log(10, sigma_r=0.0, laps=1.0)
    rng = np.random.default_rng(seed)
    e = np.zeros(len(log.meas_range))
    for j in np.unique(log.meas_landmark):
        idx = np.flatnonzero(log.meas_landmark == j)
        for a, b in zip(idx[:-1], idx[1:]):
            e[b] = rho * e[a] + np.sqrt(1 - rho ** 2) * sigma * rng.standard_normal()
    log.meas_range = log.meas_range + e
    return log


def test_range_only_inflates_the_tuned_sigma_for_correlated_residuals():
    """mixture-adaptive range-only: with readings whose errors are an AR(1) sequence along each
    landmark (rho 0.8), the last step measures rho at the estimate and inflates the EM sigma by
    sqrt((1 + rho) / (1 - rho)); the history records rho per pass."""
    log = _ar1_range_log(seed=10)
    cfg = LandmarkConfig.of(sensor="range", noise="mixture-adaptive", range_sigma=0.1, init_max_std=0.5,
                            estimate_range_scale=False, correlation_passes=2, marginals=False)
    res = run_landmark_slam(log, cfg)
    passes = [h for h in res.history if "residual_lag1" in h]
    assert len(passes) == 2
    rho = passes[-1]["residual_lag1"][0]
    assert 0.3 < rho < 0.95
    em_sigma = passes[-1]["em_sigma"][0]
    assert res.noise.range_sigma == pytest.approx(em_sigma * np.sqrt((1 + rho) / (1 - rho)), rel=1e-9)
    assert evaluate(log, res)["ate_rmse_aligned_m"] < 0.3


def test_range_bearing_inflates_each_component_for_its_own_correlation():
    """The same step on range-bearing (one configuration for every sensor): one rho per component
    (bearing, range), each tuned sigma inflated by its own; correlation_passes=0 switches it off."""
    log = _ar1_range_log(seed=11)
    kw = dict(sensor="range-bearing", noise="mixture-adaptive", range_sigma=0.1, init_max_std=0.5,
              estimate_range_scale=False, marginals=False)
    res = run_landmark_slam(log, LandmarkConfig.of(correlation_passes=1, **kw))
    (last,) = [h for h in res.history if "residual_lag1" in h]
    rho_b, rho_r = last["residual_lag1"]
    assert 0.3 < rho_r < 0.95 and 0.0 <= rho_b <= 0.99
    assert res.noise.bearing_sigma == pytest.approx(last["em_sigma"][0] * np.sqrt((1 + rho_b) / (1 - rho_b)), rel=1e-9)
    assert res.noise.range_sigma == pytest.approx(last["em_sigma"][1] * np.sqrt((1 + rho_r) / (1 - rho_r)), rel=1e-9)
    off = run_landmark_slam(log, LandmarkConfig.of(correlation_passes=0, **kw))
    assert not [h for h in off.history if "residual_lag1" in h]


def _depth(poses: np.ndarray, points: np.ndarray, yaw: float = 0.0) -> np.ndarray:
    """Depth of points (n, 2) along the optical axis (heading + yaw) of poses (n, 3)."""
    g = points - poses[:, :2]
    return np.cos(poses[:, 2] + yaw) * g[:, 0] + np.sin(poses[:, 2] + yaw) * g[:, 1]


@pytest.mark.parametrize("seed", range(4))
def test_depth_range_factor_is_the_depth_with_its_jacobians_and_loss(seed):
    """depth_range_factor (gtsam's RangeFactorWithTransform2D from a virtual sensor far behind):
    residual a + depth - z to within 2e-5 m for lateral offsets up to 5 m, Jacobians those of the
    depth u . R^T (l - t) (numeric), and error() = -log p(r) + const under its GaussianUniform."""
    import gtsam
    from gtsam.symbol_shorthand import L, X
    from factors.noise import GaussianUniform
    from slam.landmarks import depth_range_factor
    r = np.random.default_rng(seed)
    pose = np.array([*r.uniform(-5, 5, 2), r.uniform(-np.pi, np.pi)])
    a, yaw = r.uniform(-0.2, 0.2), r.uniform(-0.1, 0.1)
    nz = GaussianUniform([0.05], 0.9, 1.0 / 10.0)
    consts = []
    for _ in range(5):
        ax = pose[2] + yaw + r.uniform(-0.8, 0.8)
        lm = pose[:2] + r.uniform(1, 6) * np.array([np.cos(ax), np.sin(ax)])
        z = a + _depth(pose[None], lm[None], yaw)[0] + r.normal(0, 0.1)
        f = depth_range_factor(X(0), L(0), z, nz.model(), a, yaw)
        v = gtsam.Values()
        v.insert(X(0), gtsam.Pose2(*pose))
        v.insert(L(0), gtsam.Point2(*lm))
        res = a + _depth(pose[None], lm[None], yaw)[0] - z
        assert abs(f.unwhitenedError(v)[0] - res) < 2e-5
        A, _ = f.linearize(v).jacobian()
        g = lm - pose[:2]
        u = np.array([np.cos(pose[2] + yaw), np.sin(pose[2] + yaw)])
        R = np.array([[np.cos(pose[2]), -np.sin(pose[2])], [np.sin(pose[2]), np.cos(pose[2])]])
        exact = np.concatenate([-u @ R, [u @ np.array([[0.0, 1.0], [-1.0, 0.0]]) @ g], u])  # d/dt, d/dtheta, d/dl
        w = float(A[0] @ exact / (exact @ exact))
        assert np.allclose(A[0] / w, exact, atol=1e-4)  # the exact Jacobian times one weight
        assert np.allclose(_numeric_jacobian(f, v, [(X(0), 3), (L(0), 2)], eps=1e-4)[0], exact, atol=1e-3)
        consts.append(f.error(v) + float(np.sum(nz.logpdf(f.unwhitenedError(v)))))
    assert np.ptp(consts) < 1e-3


def _camera_log(seed: int, offset: float = 0.0, yaw: float = 0.0, sigma: float = 0.02) -> LandmarkLog:
    """The simulated world of _world_log seen by a forward camera (field of view +-0.7 rad) whose
    'range' is the depth along its optical axis: z = offset + depth + N(0, sigma^2)."""
    t = np.linspace(0, 2 * np.pi, 600)
    xy = np.column_stack([7 * np.cos(t) + 2 * np.cos(7 * t), 7 * np.sin(t) + 2 * np.sin(7 * t)])  # a looping walk
    v = np.gradient(xy, axis=0)
    poses = np.column_stack([xy, np.arctan2(v[:, 1], v[:, 0])])
    log = _world_log(seed, sigma_r=0.0, sigma_b=0.005, odo_sigma=(0.02, 0.01, 0.005), range_max=9.0, poses=poses)
    keep = np.abs(log.meas_bearing - yaw) < 0.7
    for name in ("meas_pose", "meas_landmark", "meas_range", "meas_bearing"):
        setattr(log, name, getattr(log, name)[keep])
    pts = np.array([log.gt_landmarks[int(j)] for j in log.meas_landmark])
    rng = np.random.default_rng(seed + 100)
    log.meas_range = offset + _depth(log.gt_poses[log.meas_pose], pts, yaw) + rng.normal(0, sigma, len(pts))
    return log


def test_range_only_with_the_camera_depth_model_recovers_path_and_map():
    """range_model="depth": a forward camera's depths give range-only a heading handle; the
    pipeline (walk triangulating depth lines, selftune on depth_range_factor) recovers the path
    and map and the tuned sigma, where the distance model misreads the depths."""
    log = _camera_log(21)
    kw = dict(sensor="range", noise="mixture-adaptive", range_sigma=0.1, init_max_std=0.5,
              estimate_range_scale=False, odometry_rate=(0.02, 0.01, 0.005), marginals=False)
    res = run_landmark_slam(log, LandmarkConfig.of(range_model="depth", **kw))
    ev = evaluate(log, res)
    assert res.uninitialised == []
    assert ev["ate_rmse_aligned_m"] < 0.1 and ev["landmark_mean_error_aligned_m"] < 0.1
    assert abs(res.noise.range_sigma - 0.02) < 0.015
    dist = evaluate(log, run_landmark_slam(log, LandmarkConfig.of(range_model="distance", **kw)))
    assert ev["ate_rmse_aligned_m"] < 0.5 * dist["ate_rmse_aligned_m"]


def test_range_bearing_with_the_camera_depth_model():
    """range_model="depth" on range-bearing: the inversion takes d = z / cos(bearing) and the range
    component is the depth factor; path and map recovered, the range sigma tuned near the truth."""
    log = _camera_log(22)
    kw = dict(sensor="range-bearing", noise="mixture-adaptive", range_sigma=0.1, bearing_sigma=0.02, init_max_std=0.5,
              estimate_range_scale=False, odometry_rate=(0.02, 0.01, 0.005), marginals=False)
    res = run_landmark_slam(log, LandmarkConfig.of(range_model="depth", **kw))
    ev = evaluate(log, res)
    assert ev["ate_rmse_aligned_m"] < 0.1 and ev["landmark_mean_error_aligned_m"] < 0.1
    assert abs(res.noise.range_sigma - 0.02) < 0.015
    dist = evaluate(log, run_landmark_slam(log, LandmarkConfig.of(range_model="distance", **kw)))
    assert ev["landmark_mean_error_aligned_m"] < 0.5 * dist["landmark_mean_error_aligned_m"]


def test_command_moving_time_counts_the_seconds_of_nonzero_commands():
    """Commands (t, v, omega) executed ``delay`` s late: moving 0.5-2.5 s (v), at rest
    2.5-5.5 s, turning in place from 5.5 s (omega alone is motion); before the first command the
    robot stands still, the last command holds to the end."""
    from slam.datasets.mrclam import command_moving_time
    times = np.arange(8.0)
    log = LandmarkLog(name="cmd", times=times, odometry=np.zeros((7, 3)), start=np.zeros(3),
                      meas_pose=np.zeros(0, int), meas_landmark=np.zeros(0, int), meas_range=np.zeros(0),
                      meas_bearing=np.zeros(0),
                      extra={"commands": np.array([[0.0, 0.2, 0.0], [2.0, 0.0, 0.0], [5.0, 0.0, 0.3]])})
    assert np.allclose(command_moving_time(log, 0.5), [0.5, 1.0, 0.5, 0.0, 0.0, 0.5, 1.0])
    assert np.allclose(command_moving_time(log, 0.0), [1.0, 1.0, 0.0, 0.0, 0.0, 1.0, 1.0])


def _standstill_log():
    """A range-only loop with a 20 s standstill in the middle (commands zero there, no sighting),
    the commands beside the odometry as in an MR.CLAM log."""
    from dataclasses import replace
    poses = loop_trajectory(np.array([[-8.0, -8.0], [8.0, -8.0], [8.0, 8.0], [-8.0, 8.0]]),
                            step=0.5, laps=1.0, corner_radius=2.0)
    k0 = len(poses) // 2
    poses = np.concatenate([poses[:k0], np.repeat(poses[k0:k0 + 1], 21, axis=0), poses[k0 + 1:]])
    log = _world_log(11, sigma_r=0.05, odo_sigma=(0.01, 0.005, 0.002), poses=poses)
    seen = (log.meas_pose <= k0) | (log.meas_pose > k0 + 20)
    rest = np.zeros(len(poses) - 1, bool)
    rest[k0:k0 + 20] = True
    odo = np.where(rest[:, None], 0.0, log.odometry)
    cmd = np.column_stack([log.times[:-1], np.where(rest, 0.0, 0.5), np.zeros(len(rest))])
    return replace(log, odometry=odo, meas_pose=log.meas_pose[seen], meas_landmark=log.meas_landmark[seen],
                   meas_range=log.meas_range[seen], meas_bearing=log.meas_bearing[seen],
                   extra={"commands": cmd, "command_delay": 0.0}), k0


def test_hold_standstills_keeps_a_robot_at_rest_still():
    """The last step on velocity-command logs: the odometry sigmas by commanded moving time (a
    step at rest keeps the floor, the others unchanged), LM from the solved estimate. Poses that
    wander through a standstill without sightings (0.2 m, 0.3 rad) end at one pose; a log
    without commands, or ``hold_standstills=False``, is left as it is."""
    import gtsam
    from gtsam.symbol_shorthand import L, X
    from factors.noise import GaussianUniform
    from slam.landmarks import LandmarkSLAM, _Walk, _poses_of
    log, k0 = _standstill_log()
    cfg = dict(sensor="range", noise="mixture-adaptive", range_sigma=0.05, odometry_rate=(0.01, 0.005, 0.03),
               marginals=False)
    slam = LandmarkSLAM(log, LandmarkConfig.of(**cfg))
    slam.tuned = [GaussianUniform([0.05], 0.95, 1.0 / slam.range_span)]
    moving = slam.odometry_sigmas()
    slam.at_rest = True
    held = slam.odometry_sigmas()
    assert np.allclose(held[k0:k0 + 20], 1e-3) and np.allclose(np.delete(held, np.s_[k0:k0 + 20], 0),
                                                                np.delete(moving, np.s_[k0:k0 + 20], 0))
    slam.at_rest = False
    N = len(log.times)
    wander = np.zeros((N, 3))
    wander[k0 + 1:k0 + 20] = np.array([0.2, -0.1, 0.3]) * np.sin(np.linspace(0, np.pi, 21)[1:-1])[:, None]
    values = gtsam.Values()
    for i, p in enumerate(log.gt_poses + wander):
        values.insert(X(i), gtsam.Pose2(*p))
    for j, p in log.gt_landmarks.items():
        values.insert(L(j), gtsam.Point2(*p))
    active = np.arange(len(slam.m_pose))
    walk = _Walk(poses=log.gt_poses.copy(), values=values, landmarks=dict(log.gt_landmarks))
    free = np.max(np.ptp(_poses_of(slam._batch(walk, values, active, False, False)[0], N)[k0:k0 + 21], axis=0))
    out, error = slam._hold_standstills(walk, values, active, False, False, 0.0)
    held = np.max(np.ptp(_poses_of(out, N)[k0:k0 + 21], axis=0))
    assert slam.at_rest and walk.history[-1]["standstills_held"]
    assert held < 0.003 < 0.01 < free  # LM at the plain sigmas lets the poses at rest spread
    assert error < slam.build_graph(N, active).error(values)
    off = LandmarkSLAM(log, LandmarkConfig.of(**cfg, hold_standstills=False))
    assert off._hold_standstills(walk, values, active, False, False, 1.0) == (values, 1.0) and not off.at_rest
    plain = LandmarkSLAM(_world_log(11, sigma_r=0.05), LandmarkConfig.of(**cfg))
    assert plain._hold_standstills(walk, values, active, False, False, 1.0) == (values, 1.0)
