"""Laser SLAM pipeline (slam/laser2d.py) and its CLI on a subset of the Intel log."""
from __future__ import annotations

import json

import gtsam
import numpy as np
import pytest

from slam.cli import main
from slam.datasets.carmen import laser_poses, read_carmen, read_relations
from slam.evaluate import relations_error
from slam.laser2d import LaserConfig, LaserSLAM, odometry_at_scans, run_laser_slam
from slam.posegraph import LoopClosure
from slam.se2 import compose, expmap, logmap, relative_pose


def test_intel_subset_accuracy(shared_data):
    """First 1500 Intel scans; the 166 relations inside that window. Measured: 0.019 +- 0.012 m,
    0.21 +- 0.17 deg (raw odometry there: 0.017 m, 1.33 deg: the robot hardly moves early on)."""
    log = read_carmen(shared_data("intel_lab", "intel.clf.bz2"), max_scans=1500)
    rel = read_relations(shared_data("intel_lab", "intel.relations")).within(log.stamps())
    assert len(rel) == 166
    res = run_laser_slam(log.scans, LaserConfig(progress=False))
    assert res.poses.shape == (1500, 3) and np.isfinite(res.poses).all()
    e = relations_error((res.stamps, res.robot_poses), rel)
    o = relations_error((res.stamps, res.robot_odometry), rel)
    assert e["trans_mean_m"] < 0.025 and e["rot_mean_deg"] < 0.3
    assert e["rot_mean_deg"] < 0.3 * o["rot_mean_deg"]
    assert len(res.keyframes) > 100


def test_false_loop_closure_is_switched_off():
    """A chain of poses, accurate odometry, one true and one false (2 m off) closure that both
    entered the graph: the mixture noise gives the false closure ~zero responsibility and the map
    stays right."""
    rng = np.random.default_rng(0)
    n = 40
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    truth = np.c_[5 * np.cos(t), 5 * np.sin(t), t + np.pi / 2]
    slam = LaserSLAM(LaserConfig(progress=False))
    est = truth[0].copy()
    for k in range(n):
        if k:
            est = compose(est, relative_pose(truth[k - 1], truth[k])[0] + rng.normal(0, [0.01, 0.01, 0.005]))[0]
        slam.add_keyframe(k, est, _scan(), np.zeros((1, 2)), np.diag([1e-4, 1e-4, 2.5e-5]))
    cov = np.diag([1e-4, 1e-4, 1e-5])
    # a false match uniform over a 1.2 m / 0.35 rad search window, in whitened units
    u = np.sqrt(np.linalg.det(cov + np.diag(np.asarray(slam.cfg.loops.floor) ** 2))) / ((2 * 1.2) ** 2 * 0.7)
    slam.closures.append(LoopClosure(0, n - 1, relative_pose(truth[0], truth[n - 1])[0], cov, outlier_density=u))
    wrong = relative_pose(truth[10], truth[30])[0] + np.array([2.0, -1.0, 0.3])
    slam.closures.append(LoopClosure(10, 30, wrong, cov, outlier_density=u))
    slam.smooth(final=True)
    good, bad = slam.closures
    assert good.gamma > 0.9 and bad.gamma < 0.01
    err = np.hypot(*(np.array(slam.kf_pose)[:, :2] - truth[:, :2]).T)
    assert err.max() < 0.1


def _scan(n: int = 181, start: float = -np.pi / 2, fov: float = np.pi, r: float = 3.0):
    from slam.datasets.carmen import LaserScan
    a = start + fov * np.arange(n) / (n - 1)
    return LaserScan(stamp="0.000000", time=0.0, ranges=np.full(n, r), angles=a, max_range=80.0,
                     pose=np.zeros(3), odom=np.zeros(3))


def test_odometry_from_odom_lines_is_interpolated():
    from slam.datasets.carmen import LaserScan
    scans = [LaserScan(stamp=str(t), time=t, ranges=np.ones(3), angles=np.zeros(3), max_range=80.0,
                       pose=np.zeros(3), odom=np.zeros(3)) for t in (1.5, 2.25)]
    odo = odometry_at_scans(scans, np.array([1.0, 2.0, 3.0]),
                            np.array([[0.0, 0.0, 3.0], [1.0, 2.0, -3.0], [2.0, 4.0, -3.0]]), "odom")
    # heading unwrapped across +-pi: halfway between 3.0 and -3.0 (= 2 pi - 3) is pi
    np.testing.assert_allclose(odo[0][:2], [0.5, 1.0], atol=1e-9)
    assert abs(np.angle(np.exp(1j * (odo[0][2] - np.pi)))) < 1e-9  # pi and -pi are one heading
    np.testing.assert_allclose(odo[1, :2], [1.25, 2.5])
    # ODOM lines stamped 0 in corrected logs (GMapping's poses written back) are not odometry
    odo2 = odometry_at_scans(scans, np.array([1.0, 0.0, 2.0, 0.0, 3.0]),
                             np.array([[0.0, 0.0, 3.0], [9.0, 9.0, 0.0], [1.0, 2.0, -3.0], [9.0, 9.0, 0.0],
                                       [2.0, 4.0, -3.0]]), "odom")
    np.testing.assert_allclose(odo2, odo)
    with pytest.raises(ValueError, match="odometry"):
        odometry_at_scans(scans, mode="imu")
    with pytest.raises(ValueError, match="no laser scan"):
        run_laser_slam([])


def test_odometry_from_odom_lines_refuses_stamps_that_carry_no_time():
    """MIT Killian's corrected log stamps 1937 of 1941 scans 4.29497e+09: interpolating would give
    every scan one pose (a star-shaped map that only looks like a result)."""
    from slam.datasets.carmen import LaserScan

    def scans_at(times):
        return [LaserScan(stamp=repr(t), time=t, ranges=np.ones(3), angles=np.zeros(3), max_range=80.0,
                          pose=np.zeros(3), odom=np.zeros(3), line=i + 1) for i, t in enumerate(times)]
    ot, op = np.array([0.0, 10.0]), np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="distinct laser time stamps"):
        odometry_at_scans(scans_at([5.0] * 10), ot, op, "odom")
    with pytest.raises(ValueError, match="decrease 9 times, first at line 2"):
        odometry_at_scans(scans_at(list(np.linspace(9.0, 1.0, 10))), ot, op, "odom")
    with pytest.raises(ValueError, match="outside the ODOM lines' time span"):
        odometry_at_scans(scans_at(list(np.linspace(5.0, 20.0, 10))), ot, op, "odom")
    # one stray glitch in a long log (Intel's corrected log has one) is tolerated
    t = list(np.linspace(0.0, 10.0, 200))
    t[100], t[101] = t[101], t[100]
    assert odometry_at_scans(scans_at(t), ot, op, "odom").shape == (200, 3)
    # the ODOM lines are the robot's poses: with the laser's mount they give the laser's
    robot = odometry_at_scans(scans_at(t), ot, op, "odom")
    np.testing.assert_allclose(odometry_at_scans(scans_at(t), ot, op, "odom", np.array([0.22, 0.0, 0.0])),
                               laser_poses(robot, np.array([0.22, 0.0, 0.0])), atol=1e-12)


def _drive(n: int = 60, dt: float = 0.2, v: float = 1.0, w: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """Times and poses of a robot on an arc at v m/s, w rad/s, one sample every dt s."""
    t = 100.0 + dt * np.arange(n)
    th = w * (t - t[0])
    return t, np.stack([v / w * np.sin(th), v / w * (1.0 - np.cos(th)), th], axis=1)


def test_stalled_odometry_that_catches_up_is_retimed():
    """Samples 20-23 repeat sample 19 (the odometry stalled), sample 24 catches up: 5 x 0.2 m in one
    0.2 s step, 5 m/s where the robot drives 1 m/s. Those samples are re-timed between 18 and 24
    (constant speed: back on the true path); a real standstill (the robot stops, then starts
    slowly) and a log without stalls stay as logged."""
    from slam.laser2d import retime_stale, stale_odometry
    from slam.se2 import expmap
    t, truth = _drive()
    logged = truth.copy()
    logged[20:24] = truth[19]
    stale = stale_odometry(t, logged)
    np.testing.assert_array_equal(np.flatnonzero(stale), [19, 20, 21, 22, 23])
    fixed = retime_stale(t, logged)
    np.testing.assert_allclose(fixed, truth, atol=1e-9)    # constant velocity: back on the true arc
    v = np.array([[0.3, -0.2, 1.1], [0.5, 0.1, 1e-12], [-0.4, 0.2, -2.9]])
    np.testing.assert_allclose(expmap(v), [[p.x(), p.y(), p.theta()] for p in map(gtsam.Pose2.Expmap, v)], atol=1e-12)
    np.testing.assert_allclose(logmap(expmap(v)), v, atol=1e-12)
    np.testing.assert_array_equal(fixed[~stale], logged[~stale])
    step = np.hypot(*relative_pose(fixed[:-1], fixed[1:])[:, :2].T)
    np.testing.assert_allclose(step, 0.2, atol=1e-3)      # no 1 m jump, no zero steps
    # the heading alone stalls (translation goes on): its catch-up is found the same way
    head = truth.copy()
    head[40:43, 2] = truth[39, 2]
    np.testing.assert_array_equal(np.flatnonzero(stale_odometry(t, head)), [39, 40, 41, 42])
    # a real standstill: the robot stops at sample 30, stands for 5 samples, starts at 0.1 m/s
    still = np.concatenate([truth[:31], np.repeat(truth[30:31], 5, axis=0),
                            compose(truth[30], np.c_[0.02 * np.arange(1, 25), np.zeros((24, 2))])])
    ts = 100.0 + 0.2 * np.arange(len(still))
    assert not stale_odometry(ts, still).any()
    np.testing.assert_array_equal(retime_stale(ts, still), still)
    assert not stale_odometry(t, truth).any()
    # a step whose time stamps do not increase carries no speed: it is no catch-up
    t_bad = t.copy()
    t_bad[24] = t_bad[23]
    assert not stale_odometry(t_bad, logged).any()
    # the laser lines' and the ODOM lines' odometry re-time with ``stalls`` (the pipeline's default: on)
    from slam.datasets.carmen import LaserScan
    scans = [LaserScan(stamp=f"{x:.6f}", time=x, ranges=np.ones(3), angles=np.zeros(3), max_range=80.0,
                       pose=p, odom=p) for x, p in zip(t, logged)]
    np.testing.assert_allclose(odometry_at_scans(scans, stalls=True), fixed)
    np.testing.assert_array_equal(odometry_at_scans(scans), logged)
    np.testing.assert_allclose(odometry_at_scans(scans, t, logged, "odom", stalls=True), fixed, atol=1e-9)
    assert LaserConfig().retime_stalls
    np.testing.assert_allclose(LaserSLAM(LaserConfig())._odometry(scans, None), fixed)
    np.testing.assert_array_equal(LaserSLAM(LaserConfig(retime_stalls=False))._odometry(scans, None), logged)


def test_mit_csail_stall_at_scans_321_to_325_is_retimed(shared_data):
    """The real log (lines 324-329): the FLASER pose stands still at scans 321-324 and moves
    0.855 m / 0.867 rad at scan 325 (one 0.21 s step); re-timed, scans 320-325 move 0.16 m each
    (the 0.96 m of the interval over its six steps, at one velocity) and the log is as written after."""
    log = read_carmen(shared_data("mit_csail", "mit-csail.clf.bz2"), max_scans=400)
    raw = np.array([s.pose for s in log.scans])
    assert log.scans[321].line == 325 and np.all(raw[321:325] == raw[320])
    odo = odometry_at_scans(log.scans, stalls=True)
    changed = np.flatnonzero(np.any(odo != raw, axis=1))
    np.testing.assert_array_equal(changed, [320, 321, 322, 323, 324])
    step = logmap(relative_pose(odo[319:325], odo[320:326]))
    dt = np.diff([s.time for s in log.scans[319:326]])
    np.testing.assert_allclose(step / dt[:, None], np.tile(step[0] / dt[0], (6, 1)), atol=1e-9)  # one velocity
    np.testing.assert_allclose(np.hypot(step[:, 0], step[:, 1]), 0.165, atol=0.01)
    np.testing.assert_allclose(step[:, 2], 0.175, atol=0.01)
    np.testing.assert_array_equal(odo[326:], raw[326:])


def test_cli_json_trajectory_and_map(shared_data, tmp_path, capsys):
    log = shared_data("intel_lab", "intel.clf.bz2")
    rel = shared_data("intel_lab", "intel.relations")
    traj = tmp_path / "traj.txt"
    rc = main(["laser", "--log", str(log), "--relations", str(rel), "--max-scans", "400", "--json",
               "--no-progress", "--trajectory", str(traj), "--map", str(tmp_path / "map")])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("scans", "keyframes", "loop_closures", "trans_err_mean_m", "trans_err_std_m",
                "rot_err_mean_deg", "rot_err_std_deg", "seconds"):
        assert key in out
    assert out["scans"] == 400 and out["relations"] > 0 and out["trans_err_mean_m"] < 0.05
    lines = [ln for ln in traj.read_text().splitlines() if not ln.startswith("#")]
    assert len(lines) == 400
    stamps = read_carmen(log, max_scans=400).stamps()
    assert [ln.split()[0] for ln in lines] == stamps          # exactly as in the log
    assert all(len(ln.split()) == 8 for ln in lines)           # TUM: timestamp x y z qx qy qz qw
    for ext in ("pgm", "yaml", "png"):
        assert (tmp_path / f"map.{ext}").stat().st_size > 0


def test_cli_trajectory_is_the_robots(shared_data, tmp_path, capsys):
    """fr-clinic's laser sits 0.22 m ahead of the robot's reference point: --trajectory writes the
    robot's poses (the frame of relations and ground truth), the JSON says which mount it used."""
    from slam.datasets.carmen import robot_poses
    from slam.trajectory import read_trajectory
    log = shared_data("fr_clinic", "fr-clinic_robotlaser.clf.bz2")
    traj = tmp_path / "traj.txt"
    assert main(["laser", "--log", str(log), "--max-scans", "40", "--json", "--no-progress",
                 "--trajectory", str(traj)]) == 0
    out = json.loads(capsys.readouterr().out)
    np.testing.assert_allclose(out["laser_mount"], [0.22, 0.0, 0.0], atol=1e-6)
    scans = read_carmen(log, max_scans=40).scans
    res = run_laser_slam(scans, LaserConfig(progress=False))
    written = read_trajectory(traj, "tum").pose2()
    np.testing.assert_allclose(written, robot_poses(res.poses, res.mount), atol=1e-6)
    ahead = relative_pose(res.poses, written)      # each robot pose 0.22 m behind its laser pose
    np.testing.assert_allclose(ahead, np.tile([-0.22, 0.0, 0.0], (40, 1)), atol=1e-6)


def test_cli_bad_log_is_a_clean_error(tmp_path, capsys):
    p = tmp_path / "bad.clf"
    p.write_text("FLASER 2 1.0 oops 0 0 0 0 0 0 1.0 h 1.0\n")
    assert main(["laser", "--log", str(p), "--no-progress"]) == 2
    assert "bad.clf:1:" in capsys.readouterr().err


def _corridor_scan(y0: float = 0.0, half_width: float = 1.0125, n: int = 181, max_range: float = 20.0):
    """A laser in an endless straight corridor along x (walls at y = +-half_width: on likelihood-
    field cell centres, where the rasterised field of a wall has no offset)."""
    from slam.datasets.carmen import LaserScan
    a = -np.pi / 2 + np.pi * np.arange(n) / (n - 1)
    with np.errstate(divide="ignore"):
        r = np.where(np.sin(a) > 0, (half_width - y0) / np.sin(a), (-half_width - y0) / np.sin(a))
    r = np.where(np.isfinite(r) & (r > 0) & (r < max_range), r, max_range + 1.0)
    return LaserScan(stamp="0.000000", time=0.0, ranges=r, angles=a, max_range=max_range + 1.0,
                     pose=np.zeros(3), odom=np.zeros(3))


def test_match_covariance_is_elongated_along_a_corridor():
    """In a corridor the scan fixes y and theta, not x: the match covariance says so."""
    from slam.frontend2d import FrontEndConfig, LocalMap, scan_end_points
    fe = FrontEndConfig()
    lm = LocalMap(fe)
    scan = _corridor_scan()
    xs = np.arange(-25.0, 25.0, 0.01)                              # the map: both walls, densely
    walls = np.r_[np.c_[xs, np.full_like(xs, 1.0125)], np.c_[xs, np.full_like(xs, -1.0125)]]
    lm.rebuild([np.zeros(3)], [walls], np.zeros(3))
    pose, cov = lm.match(scan_end_points(scan, fe), np.array([0.1, 0.05, 0.02]))
    assert abs(pose[1]) < 0.005 and abs(pose[2]) < 0.002          # across: fixed
    sd = np.sqrt(np.diag(cov))
    assert sd[0] > 100 * sd[1] and sd[0] > 1.0                     # along: free
    w, V = np.linalg.eigh(cov[:2, :2])
    assert abs(V[0, 1]) > 0.99                                     # major axis = x, the corridor


def test_relative_bound_equals_the_chain_marginal():
    """On a chain (no loop) the propagated bound is the exact first-order marginal of the last
    pose relative to the first: gtsam.Marginals on the same graph agrees."""
    from slam.loops2d import relative_bound
    from slam.posegraph import edge_noise
    rng = np.random.default_rng(1)
    n = 25
    rel = np.c_[rng.uniform(0.2, 0.5, n - 1), rng.normal(0, 0.05, n - 1), rng.normal(0, 0.2, n - 1)]
    poses = [np.zeros(3)]
    for d in rel:
        poses.append(compose(poses[-1], d)[0])
    poses = np.array(poses)
    covs = []
    g = gtsam.NonlinearFactorGraph()
    v = gtsam.Values()
    X = gtsam.symbol_shorthand.X
    g.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(), gtsam.noiseModel.Isotropic.Sigma(3, 1e-9)))
    for k in range(n):
        v.insert(X(k), gtsam.Pose2(*poses[k]))
    for k in range(1, n):
        A = rng.normal(0, 1, (3, 3)) * [0.02, 0.02, 0.01]
        c = A @ A.T + np.diag([1e-4, 1e-4, 1e-5])
        covs.append(c)
        g.add(gtsam.BetweenFactorPose2(X(k - 1), X(k), gtsam.Pose2(*rel[k - 1]), edge_noise(c, np.zeros(3))))
    b = relative_bound(poses, np.c_[np.arange(n - 1), np.arange(1, n)], np.array(covs), n - 1)
    want = gtsam.Marginals(g, v).marginalCovariance(X(n - 1))      # body frame of X(n-1)
    np.testing.assert_allclose(b.body(0, poses[-1, 2]), want, rtol=1e-5, atol=1e-9)
    assert b.reached.all() and np.allclose(b.heading[-1], 0)


def test_relative_bound_takes_one_edge_per_pair():
    """A closure between consecutive keyframes, or two closures of one pair (either direction),
    duplicate an edge: the bound takes the first edge of each pair (the chain's), as if the
    duplicates were not there (it used to add their ids in the sparse matrix: IndexError on a
    simulated ring corridor)."""
    from slam.loops2d import relative_bound
    rng = np.random.default_rng(2)
    n = 12
    poses = np.c_[np.arange(n) * 0.3, rng.normal(0, 0.05, n), rng.normal(0, 0.1, n)]
    chain = np.c_[np.arange(n - 1), np.arange(1, n)]
    covs = np.array([np.diag([1e-3, 2e-3, 1e-4]) * (1 + k) for k in range(n - 1)])
    want = relative_bound(poses, chain, covs, n - 1)
    dup = np.r_[chain, [[4, 5], [6, 5], [10, 11], [11, 10]]]
    dcov = np.r_[covs, np.array([np.eye(3) * 9.0] * 4)]
    got = relative_bound(poses, dup, dcov, n - 1)
    for j in range(n):
        np.testing.assert_allclose(got.body(j, poses[-1, 2]), want.body(j, poses[-1, 2]), rtol=1e-12, atol=1e-15)


def test_loop_candidates_come_from_the_covariance_not_a_radius():
    """Keyframe 0 is 9 m from the current estimate: a candidate when the relative pose is
    uncertain (long loop, 2 m sigma), not when it is certain; the window follows the sigma."""
    from slam.loops2d import LoopConfig, RelativeBound, select_candidates
    cfg = LoopConfig()
    n = 80
    poses = np.zeros((n, 3))
    poses[:, 0] = np.linspace(0, 40, n)
    poses[1:, 1] = 50.0                    # the loop between: far from everything
    poses[-1] = [9.0, 0.0, 0.0]

    def bound(sigma):
        return RelativeBound(pos=np.tile(np.eye(2) * sigma ** 2, (n, 1, 1)), cross=np.zeros((n, 2)),
                             heading=np.full(n, (sigma / 10) ** 2), reached=np.ones(n, bool))
    far = select_candidates(poses, bound(2.0), n - 1, cfg)
    assert [c.j for c in far] == [0] and far[0].window_xy == min(cfg.k_sigma * 2.0, cfg.max_window_xy)
    assert select_candidates(poses, bound(0.1), n - 1, cfg) == []
    near = select_candidates(poses, bound(0.05), n - 1, LoopConfig(overlap_radius=10.0))
    assert [c.j for c in near] == [0] and near[0].window_xy == cfg.min_window_xy   # small sigma -> small window


def straight_line(drift: float, bound_xy: float, bound_th: float, n: int = 200):
    """Keyframes on a 40 m straight line whose estimate is ``drift`` m off along it after keyframe
    60, a flat relative bound (``bound_xy`` m, ``bound_th`` rad), a stiff graph segment, and
    ``closure(i, j, off)``: the true relative pose of i seen from j, ``off`` m off along the line
    (log posterior -off^2). Returns (estimate, bound, segment_bound, closure)."""
    from slam.loops2d import RelativeBound
    truth = np.c_[np.linspace(0, 40, n), np.zeros(n), np.zeros(n)]
    est = truth.copy()
    est[60:, 0] += drift
    bound = RelativeBound(pos=np.tile(np.eye(2) * bound_xy ** 2, (n, 1, 1)), cross=np.zeros((n, 2)),
                          heading=np.full(n, bound_th ** 2), reached=np.ones(n, bool))
    cov = np.diag([1e-4, 1e-4, 1e-5])

    def closure(i: int, j: int, off: float = 0.0) -> LoopClosure:
        z = relative_pose(truth[i], truth[j])[0] + [off, 0.0, 0.0]
        return LoopClosure(i, j, z, cov, outlier_density=1e-3, log_posterior=-off ** 2)
    return list(est), bound, (lambda a, c: np.diag([1e-4, 1e-4, 1e-6])), closure


def test_wrong_closure_is_rejected_by_pairwise_consistency():
    """Two closures that each move the map: both accepted when their cycle is consistent; a
    closure off by 0.8 m along a corridor (symmetric geometry) waits alone and is dropped."""
    from slam.loops2d import ClosureVerifier, LoopConfig
    cfg = LoopConfig()
    est, b, seg, closure = straight_line(drift=0.5, bound_xy=0.5, bound_th=0.05)   # 0.5 m after keyframe 60
    v = ClosureVerifier(cfg)
    assert v.verify([closure(10, 70)], list(est), b, seg) == []    # alone: pending
    got = v.verify([closure(12, 72)], list(est), b, seg)
    assert sorted((c.i, c.j) for c in got) == [(10, 70), (12, 72)]
    v = ClosureVerifier(cfg)
    assert v.verify([closure(10, 70)], list(est), b, seg) == []
    assert v.verify([closure(12, 72, off=0.8)], list(est), b, seg) == []   # inconsistent pair
    for k in range(74, 74 + cfg.confirm_within + 2, 2):
        v.verify([closure(k - 50, k, off=float(3 * (k % 4) - 3))], list(est), b, seg)
    assert not any(p.j in (70, 72) for p in v.pending)            # never confirmed: dropped


def test_two_contradicting_consistent_pairs_keep_the_better_one():
    """Two pairs found in one search, each consistent within itself, 2.4 m apart along a corridor (proxy
    seed 4: the start corner and an alias one submap further): only the pair of greater total match
    quality is accepted, whichever order they come in; the other is dropped, not left pending."""
    from slam.loops2d import ClosureVerifier, LoopConfig
    est, b, seg, closure = straight_line(drift=5.0, bound_xy=30.0, bound_th=0.1)
    for q_true, q_alias in ((0.9, 0.85), (0.8, 0.95)):
        def make(i, j, off, q):
            lc = closure(i, j, off)
            lc.quality = q
            return lc
        v = ClosureVerifier(LoopConfig())
        assert v.verify([make(10, 70, 0.0, q_true), make(14, 70, 2.4, q_alias)], list(est), b, seg) == []
        got = v.verify([make(10, 72, 0.0, q_true), make(14, 72, 2.4, q_alias)], list(est), b, seg)
        want = [(10, 70), (10, 72)] if q_true > q_alias else [(14, 70), (14, 72)]
        assert sorted((c.i, c.j) for c in got) == want
        assert v.stats["conflict_dropped"] == 2 and v.pending == []


def test_graduated_scales_start_from_the_largest_new_residual():
    """The fixed schedule below the residual (all of it at the end); with the gate, a residual
    beyond the first scale's gate prepends the convex stage (new closures as plain Gaussians)."""
    from slam.laser2d import graduated_scales
    fixed, gate = (30.0, 10.0, 3.0), 14.16
    assert graduated_scales(5.0, fixed, False, gate) == [3.0, 1.0]
    assert graduated_scales(5.0, fixed, True, gate) == [30.0, 10.0, 3.0, 1.0]
    assert graduated_scales(100.0, fixed, False, gate) == [30.0, 10.0, 3.0, 1.0]     # 100 / 30 < 3.76
    assert graduated_scales(750.0, fixed, False, None) == [30.0, 10.0, 3.0, 1.0]
    assert graduated_scales(750.0, fixed, False, gate) == [np.inf, 30.0, 10.0, 3.0, 1.0]   # the convex stage first


def _loop_graph(from_residual: bool, bias: float, step_sigma=(0.05, 0.02), wrong: float = 0.0):
    """A circle of 80 keyframes (radius 8 m) whose steps carry ``bias`` rad of heading drift each,
    closed by 16 closures of keyframes 72-79 onto 0-9 (true relative poses, 2 cm / 0.005 rad,
    20 m / 1 rad window), or by two closures ``wrong`` m off; smoothed once. Returns the closures'
    responsibilities and the last pose's distance to the truth."""
    from slam.laser2d import SmootherConfig, X, _pose2
    from slam.loops2d import _whitened_density
    n, R = 80, 8.0
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    truth = np.c_[R * np.cos(a), R * np.sin(a), a + np.pi / 2]
    s = LaserSLAM(LaserConfig(progress=False, smoother=SmootherConfig(from_residual=from_residual)))
    step = gtsam.noiseModel.Gaussian.Covariance(np.diag([step_sigma[0] ** 2, step_sigma[0] ** 2, step_sigma[1] ** 2]))
    pose = truth[0].copy()
    s.graph.add(gtsam.PriorFactorPose2(X(0), _pose2(pose), gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)))
    s.values.insert(X(0), _pose2(pose))
    s.kf_pose.append(pose.copy())
    for k in range(1, n):
        z = relative_pose(truth[k - 1], truth[k])[0] + [0.0, 0.0, bias]
        pose = compose(pose, z)[0]
        s.graph.add(gtsam.BetweenFactorPose2(X(k - 1), X(k), _pose2(z), step))
        s.values.insert(X(k), _pose2(pose))
        s.kf_pose.append(pose.copy())
    cov = np.diag([0.02 ** 2, 0.02 ** 2, 0.005 ** 2])
    dens = _whitened_density(cov, s.cfg.loops.floor, 40.0 ** 2 * 2.0)
    pairs = [(j - 72 + d, j) for j in range(72, 80) for d in (0, 2)] if not wrong else [(0, 79), (2, 79)]
    for i, j in pairs:
        z = relative_pose(truth[i], truth[j])[0] + [wrong, 0.0, 0.0]
        s.closures.append(LoopClosure(i, j, z, cov, outlier_density=dens))
    s.smooth()
    return [lc.gamma for lc in s.closures], float(np.hypot(*(s.kf_pose[-1][:2] - truth[-1][:2])))


def test_graduated_start_lets_a_consistent_long_loop_pull():
    """5.5 m of loop error against 2 cm closures: with the fixed schedule (30 first) every closure
    is an outlier from the first stage on and the loop stays open; started from the residual the
    16 consistent closures pull the loop shut (as at 3.5 m, where both schedules close it). Two
    closures 5 m off against a stiff chain are still rejected and leave the map as it was."""
    gamma, end = _loop_graph(False, 0.01)
    assert max(gamma) < 0.01 and end > 5.0
    gamma, end = _loop_graph(True, 0.01)
    assert min(gamma) > 0.9 and end < 0.05
    for fr in (False, True):
        gamma, end = _loop_graph(fr, 0.006)
        assert min(gamma) > 0.9 and end < 0.05
    gamma, end = _loop_graph(True, 0.0, step_sigma=(0.005, 0.001), wrong=5.0)
    assert max(gamma) < 0.01 and end < 0.05
    # 10.8 m of loop error (0.03 rad per step): the covariance scaled until the closures are inliers at
    # k sigma (the schedule before the convex stage) was too weak to move the chain, LM let them slide
    # out (gamma 0, end 10.8 m); the convex stage pulls them in first
    for bias in (0.03, 0.05):
        gamma, end = _loop_graph(True, bias)
        assert np.median(gamma) > 0.9 and end < 0.2


def test_closure_noise_is_the_gaussian_uniform_density():
    """The closure's noise model is factors.noise.GaussianUniform on the full covariance's
    whitened residual: error = -log p + const, IRLS weight = inlier responsibility."""
    from factors.noise import GaussianUniform
    slam = LaserSLAM(LaserConfig(progress=False))
    cov = np.array([[4e-4, 1e-4, 0.0], [1e-4, 1e-4, 0.0], [0.0, 0.0, 1e-5]])
    lc = LoopClosure(0, 1, np.array([1.0, 0.0, 0.0]), cov, outlier_density=1e-3)
    model = slam._closure_noise(lc, 1.0)
    S = cov + np.diag(np.asarray(slam.cfg.loops.floor) ** 2)
    gu = GaussianUniform(1.0, slam.cfg.loops.w_inlier, 1e-3, dim=3)
    L = np.linalg.cholesky(np.linalg.inv(S))
    for r in (np.zeros(3), np.array([0.01, -0.02, 0.003]), np.array([0.3, 0.1, 0.05])):
        s = float(np.linalg.norm(L.T @ r))
        f = gtsam.BetweenFactorPose2(0, 1, gtsam.Pose2(), model)
        vals = gtsam.Values()
        vals.insert(0, gtsam.Pose2())
        vals.insert(1, gtsam.Pose2.Expmap(r))
        lp = gu.logpdf(np.array([[s, 0.0, 0.0]]))[0]
        assert abs(f.error(vals) - (gu.logpdf(np.zeros((1, 3)))[0] - lp)) < 1e-6
        assert abs(model.robust().weight(s) - gu.responsibilities(np.array([[s, 0.0, 0.0]]))[0, 0]) < 1e-9


def test_scans_of_varying_beam_count_and_start_angle_flow_through():
    """ROBOTLASER1-like input: 180 / 181 beams and shifted start angles alternating (fr-clinic):
    the pipeline and the map take every scan as it is (nothing stacks scans)."""
    from slam.datasets.carmen import LaserScan
    from slam.demos import simulated_scans
    from slam.laser2d import build_map
    scans, truth = simulated_scans(seed=0, laps=0.3)
    mixed = []
    for i, s in enumerate(scans):
        if i % 2:
            s = LaserScan(stamp=s.stamp, time=s.time, ranges=s.ranges[1:], angles=s.angles[1:], max_range=s.max_range,
                          pose=s.pose, odom=s.odom, kind="ROBOTLASER1", line=s.line)
        mixed.append(s)
    assert {m.ranges.size for m in mixed} == {180, 181}
    res = run_laser_slam(mixed, LaserConfig(progress=False))
    assert res.poses.shape == (len(mixed), 3) and np.isfinite(res.poses).all()
    err = np.hypot(*(res.poses[:, :2] - truth[:, :2]).T)
    assert err.max() < 0.3
    grid = build_map(res, mixed, 0.05, progress=False)
    assert grid.occupied().any()


def test_odometry_noise_is_learned_by_em():
    """Residuals odometry vs match: Gaussian (2 cm, 1 cm, 0.01 rad) + 5 % slips; EM on the
    well-constrained half recovers the sigmas; the factor's noise is tempered by alpha."""
    from slam.frontend2d import FrontEndConfig, OdometryNoise
    rng = np.random.default_rng(3)
    fe = FrontEndConfig()
    on = OdometryNoise(fe)
    sig = np.array([0.02, 0.01, 0.01])
    for k in range(600):
        odo = np.array([0.25, 0.0, 0.05])
        r = rng.normal(0, sig) if rng.random() > 0.05 else rng.uniform(-0.3, 0.3, 3)
        match = compose(odo, r)[0]
        cov = np.eye(3) * (1e-4 if k % 2 else 1.0)                 # every other match is degenerate
        on.add(odo, match, cov)
    assert on.fit_if_due()
    np.testing.assert_allclose(on.fitted.sigma, sig, rtol=0.15)
    assert np.all(on.long_run == 1.0)                              # ``odometry_long_run`` off by default
    np.testing.assert_allclose(on.model.sigma, on.fitted.sigma * np.sqrt(on.long_run) / np.sqrt(fe.alpha))
    assert not on.fit_if_due()                                     # refits only when doubled


def test_long_run_variance_keeps_the_odometry_and_drops_the_telescoping_match_error():
    """Residual of step k = odometry error o_k (independent, 5 mm) - (m_k - m_{k-1}), the match errors
    (10 mm) against one map telescoping from step to step: the per-step fit sees sqrt(s^2 + 2 m^2) = 15 mm,
    the factor's (untempered) sigma is the long-run one, near the odometry's 5 mm (Newey-West's
    Bartlett weights leave m^2 / 4 of the match in it at 8 lags: 7 mm). ``long_run_ratio``: ~1 for
    white noise, above 1 for errors that last (AR(1), 0.8), near 0 for a purely telescoping series."""
    from slam.frontend2d import FrontEndConfig, OdometryNoise, long_run_ratio
    rng = np.random.default_rng(5)
    fe = FrontEndConfig(odometry_long_run=True)
    on = OdometryNoise(fe, fit_after=2000)
    s, m = np.array([0.005, 0.005, 0.002]), np.array([0.01, 0.01, 0.004])
    e = rng.normal(0, m, (2001, 3))
    r = rng.normal(0, s, (2000, 3)) - np.diff(e, axis=0)
    odo = np.array([0.25, 0.0, 0.0])
    for k in range(2000):
        on.add(odo, compose(odo, r[k])[0], np.eye(3) * 1e-4)
    assert on.fit_if_due()
    np.testing.assert_allclose(on.fitted.sigma, np.sqrt(s ** 2 + 2 * m ** 2), rtol=0.1)
    own = on.model.sigma * np.sqrt(fe.alpha)
    assert np.all(own > 0.9 * s) and np.all(own < 1.6 * s), own
    white = rng.normal(size=(4000, 1))
    ar = np.zeros((4000, 1))
    for k in range(1, 4000):
        ar[k] = 0.8 * ar[k - 1] + white[k]
    assert long_run_ratio(white)[0] == pytest.approx(1.0, abs=0.15)
    assert long_run_ratio(ar)[0] > 3.0
    assert long_run_ratio(np.diff(white, axis=0))[0] < 0.15        # pure telescoping: the kernel's 1 / (L + 1)


def test_odometry_calibration_learns_the_systematic_error():
    """Odometry 2 % short with 0.002 rad/m of drift and a 3 % heading-scale error (wheel radius,
    wheel base): the residuals' mean as a function of the increment is learned beside the noise
    (slips do not bias it) and ``calibrate`` removes it; a coefficient within 3 standard errors of 0
    (the sideways one here) stays 0; off, the increments stay as logged."""
    from slam.frontend2d import FrontEndConfig, OdometryNoise
    rng = np.random.default_rng(4)
    truth = np.array([[0.02, 0.0], [0.0, 0.0], [0.002, 0.03]])     # r = truth @ (metres, radians)
    out = {}
    for cal in (True, False):
        fe = FrontEndConfig(odometry_calibration=cal)
        on = OdometryNoise(fe)
        rng = np.random.default_rng(4)
        for k in range(400):
            odo = np.array([rng.uniform(0.1, 0.6), 0.0, rng.uniform(-0.4, 0.4)])
            a = np.array([np.hypot(*odo[:2]), odo[2]])
            r = truth @ a + rng.normal(0, [0.005, 0.005, 0.002]) if rng.random() > 0.05 else rng.uniform(-0.3, 0.3, 3)
            on.add(odo, compose(odo, expmap(r))[0], np.eye(3) * 1e-4)
        assert on.fit_if_due()
        out[cal] = on
    np.testing.assert_allclose(out[True].bias, truth, atol=3e-3)
    s_on, s_off = out[True].fitted.sigma, out[False].fitted.sigma
    assert s_on[0] < s_off[0] and s_on[2] < s_off[2]                # the bias is no longer noise
    assert np.all(out[True].bias[1] == 0.0) and s_on[1] == pytest.approx(s_off[1], rel=1e-4)   # none: not fitted to noise
    odo = np.array([[0.5, 0.0, 0.2]])
    want = compose(odo, expmap(truth @ np.array([0.5, 0.2])))
    np.testing.assert_allclose(out[True].calibrate(odo), want, atol=2e-3)
    np.testing.assert_array_equal(out[False].calibrate(odo), odo)


def _hall_scan(pose, x_far: float = 16.0, half_width: float = 10.0, x_back: float = -2.0, n: int = 181):
    """A laser at ``pose`` inside the rectangular hall [x_back, x_far] x [-half_width, half_width]
    (ray-cast; most returns 10-20 m away, as in a hospital hall)."""
    from slam.datasets.carmen import LaserScan
    a = -np.pi / 2 + np.pi * np.arange(n) / (n - 1)
    d = np.c_[np.cos(a + pose[2]), np.sin(a + pose[2])]
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(d[:, 0] > 0, (x_far - pose[0]) / d[:, 0], (x_back - pose[0]) / d[:, 0])
        ty = np.where(d[:, 1] > 0, (half_width - pose[1]) / d[:, 1], (-half_width - pose[1]) / d[:, 1])
    r = np.fmin(np.where(tx > 0, tx, np.inf), np.where(ty > 0, ty, np.inf))
    return LaserScan(stamp="0.000000", time=0.0, ranges=r, angles=a, max_range=81.9,
                     pose=np.asarray(pose, float), odom=np.asarray(pose, float))


def test_local_map_covers_the_usable_range_in_a_big_hall():
    """End points up to the usable range (20 m) find the local map's walls: a crop of the map
    smaller than the range made the far beams outliers (fr-clinic: 78 recoveries in 700 scans)."""
    from factors.scan import ScanToMap
    from slam.frontend2d import FrontEndConfig, LocalMap, scan_end_points
    fe = FrontEndConfig()
    assert fe.local_radius >= fe.usable_range + fe.kf_distance
    s = np.arange(-10.0, 16.0, 0.01)
    walls = np.r_[np.c_[np.full(2000, 16.0), np.linspace(-10, 10, 2000)],
                  np.c_[s, np.full_like(s, 10.0)], np.c_[s, np.full_like(s, -10.0)]]
    lm = LocalMap(fe)
    lm.rebuild([np.zeros(3)], [walls], np.zeros(3))
    truth = np.array([0.2, 0.05, 0.01])
    pts = scan_end_points(_hall_scan(truth), fe)
    assert np.mean(np.hypot(pts[:, 0], pts[:, 1]) > 12.0) > 0.5      # most beams are far
    assert ScanToMap(lm.field, pts, lm.residual).inlier_fraction(truth) > 0.9
    pose, _ = lm.match(pts, truth + np.array([0.03, -0.03, 0.005]))
    assert lm.stats["recoveries"] == 0
    assert np.hypot(*(pose[:2] - truth[:2])) < 0.02 and abs(pose[2] - truth[2]) < 0.002


def test_recovery_search_keeps_the_odometry_along_a_corridor():
    """The recovery search maximises the posterior (scan NLL + odometry noise), not the scan
    likelihood alone: a corridor whose map holds a partly seen door post at the odometry's pose
    and a fully seen one 0.25 m further (a doubled post): the scan likelihood prefers the far
    one, the posterior the near one."""
    from factors.noise import GaussianUniform
    from slam.frontend2d import FrontEndConfig, LocalMap, scan_end_points
    fe = FrontEndConfig(recover_below=1.01, degenerate_odometry=False)   # always run the recovery search
    xs = np.arange(-25.0, 25.0, 0.01)
    post = lambda x, y0: np.c_[np.full(40, x), np.linspace(y0, 1.0125, 40)]
    walls = np.r_[np.c_[xs, np.full_like(xs, 1.0125)], np.c_[xs, np.full_like(xs, -1.0125)],
                  post(2.0, 0.85), post(2.25, 0.6)]
    pts = np.r_[scan_end_points(_corridor_scan(), fe), post(2.0, 0.6)]
    prior = GaussianUniform(np.array([0.05, 0.05, 0.01]), 0.9, 1.0, dim=3)
    guess = np.array([0.02, 0.0, 0.0])
    out = {}
    for name, p in (("likelihood", None), ("posterior", prior)):
        lm = LocalMap(fe)
        lm.rebuild([np.zeros(3)], [walls], np.zeros(3))
        out[name], _ = lm.match(pts, guess, p)
        assert lm.stats["recoveries"] == 1
    assert abs(out["likelihood"][0] - 0.25) < 0.03                 # the ML optimum: the far post
    assert abs(out["posterior"][0]) < 0.03                         # with the odometry: the near one
    assert abs(out["posterior"][1]) < 0.01 and abs(out["posterior"][2]) < 0.005    # across: the walls


def test_readings_at_the_maximum_range_blurred_by_noise_are_no_returns():
    """A no-return seen through the range noise (14.98 m of a 15 m laser) is not a wall."""
    from slam.datasets.carmen import LaserScan
    from slam.frontend2d import FrontEndConfig, scan_end_points
    fe = FrontEndConfig()
    r = np.array([3.0, 14.98, 15.0, 14.5, 81.91])
    s = LaserScan(stamp="0.000000", time=0.0, ranges=r, angles=np.linspace(-0.5, 0.5, 5), max_range=15.0,
                  pose=np.zeros(3), odom=np.zeros(3))
    pts = scan_end_points(s, fe, dense=True)
    np.testing.assert_allclose(np.hypot(pts[:, 0], pts[:, 1]), [3.0, 14.5])


def test_loop_match_quality_counts_only_beams_the_submap_could_see():
    """A revisit from the other side: the submap keyframe (at the origin, facing +x) saw a wall
    at x = 5; the new scan sees that wall and, behind itself, a wall at x = -5 the submap never
    saw. At the true pose half its beams are outliers of the submap's field, but those beams end
    where the submap never looked: the overlap quality is ~1, the plain inlier fraction ~0.5.
    Beyond the wall (+ margin) and behind the keyframe is unseen; in front of the wall is seen."""
    from factors.fields import DistanceField
    from factors.scan import EndPointResidual, ScanToMap
    from slam.frontend2d import FrontEndConfig
    from slam.loops2d import SubmapView, overlap_quality
    ys = np.linspace(-4.0, 4.0, 161)
    seen_wall = np.c_[np.full_like(ys, 5.0), ys]
    a = np.linspace(-np.pi / 2, np.pi / 2, 181)
    r = 5.0 / np.cos(a)
    kf = np.c_[r * np.cos(a), r * np.sin(a)][r < 6.4]               # what the keyframe saw (its frame)
    view = SubmapView.of(np.zeros((1, 3)), [kf])
    m = view.seen(np.array([[3.0, 0.0], [4.9, 2.0], [5.8, 0.0], [-3.0, 0.0], [2.0, 9.0]]), margin=0.5)
    assert m.tolist() == [True, True, False, False, False]
    scan = np.r_[seen_wall[::4], -seen_wall[::4]]                   # the new scan at the origin
    fe = FrontEndConfig()
    field = DistanceField.from_points(seen_wall, fe.resolution, margin=fe.max_dist, max_dist=fe.max_dist)
    core = ScanToMap(field, scan, EndPointResidual.make(fe.sigma, fe.z_hit, fe.max_dist, 1e3, fe.alpha))
    q, share = overlap_quality(core, view, np.zeros(3), fe.max_dist)
    assert q > 0.95 and abs(share - 0.5) < 0.03
    assert abs(core.inlier_fraction(np.zeros(3)) - 0.5) < 0.05
    q_off, _ = overlap_quality(core, view, np.array([0.0, 0.0, 0.3]), fe.max_dist)   # wrong pose
    assert q_off < 0.5


def test_loop_closure_covariance_adds_the_lattice_posterior():
    """A loop match in a long room (8 x 2 m): the closure covariance is the inverse GN Hessian
    plus the correlative lattice's posterior covariance (Olson 2009), so it is symmetric PSD, at
    least the Hessian's, and longest along the room; with ``lattice_cov=False`` the Hessian's."""
    from slam.frontend2d import FrontEndConfig
    from slam.loops2d import Candidate, LoopConfig, LoopSearch
    s = np.linspace(0.0, 1.0, 400)
    room = np.r_[np.c_[-4 + 8 * s, np.full_like(s, 1.0)], np.c_[-4 + 8 * s, np.full_like(s, -1.0)],
                 np.c_[np.full_like(s[:100], -4.0), -1 + 2 * s[:100]], np.c_[np.full_like(s[:100], 4.0), -1 + 2 * s[:100]]]
    n = 40
    kf_pose = [np.zeros(3)] * n
    truth = np.array([0.3, 0.1, 0.05])
    scan = relative_pose(np.broadcast_to(truth, (room.shape[0], 3)), np.c_[room, np.zeros(len(room))])[:, :2]
    kf_points = [room] * (n - 1) + [scan]
    kf_pose = kf_pose[:-1] + [np.array([0.2, 0.05, 0.0])]         # the estimate, off by 0.1 m
    out = {}
    for flag in (True, False):
        search = LoopSearch(LoopConfig(lattice_cov=flag, sandwich_cov=False, max_sigma=1.0), FrontEndConfig())
        (lc,) = search.search(n - 1, scan, [Candidate(0, 1.2, 0.35)], kf_pose, kf_points, info_scale=1.0)
        assert np.allclose(lc.relative, truth, atol=0.03)
        out[flag] = lc.covariance
    with_lat, hess = out[True], out[False]
    assert np.allclose(with_lat, with_lat.T)
    assert np.linalg.eigvalsh(with_lat).min() > 0
    assert np.linalg.eigvalsh(with_lat - hess).min() > -1e-12       # adds a PSD term
    assert with_lat[0, 0] > with_lat[1, 1] and with_lat[0, 0] > 1.5 * hess[0, 0]
    fl = np.diag(np.asarray(LoopConfig().floor) ** 2)
    slam = LaserSLAM(LaserConfig(progress=False))                  # the smoother's factor: that covariance
    assert np.allclose(slam._closure_noise(lc, 1.0).noise().covariance(), hess + fl)


def test_loop_closure_sandwich_covariance():
    """``sandwich_cov=True``: the closure covariance is the match's cluster-robust sandwich over
    the matched beams grouped by surface (``sandwich_covariance``): symmetric PD, at least the
    model's own covariance alpha (J^T J)^-1 in the Loewner order, and longest along the room."""
    from slam.frontend2d import FrontEndConfig, sandwich_covariance, surface_runs
    from slam.loops2d import Candidate, LoopConfig, LoopSearch
    from factors.scan import ScanToMap
    s = np.linspace(0.0, 1.0, 400)
    room = np.r_[np.c_[-4 + 8 * s, np.full_like(s, 1.0)], np.c_[-4 + 8 * s, np.full_like(s, -1.0)],
                 np.c_[np.full_like(s[:100], -4.0), -1 + 2 * s[:100]], np.c_[np.full_like(s[:100], 4.0), -1 + 2 * s[:100]]]
    n = 40
    truth = np.array([0.3, 0.1, 0.05])
    scan = relative_pose(np.broadcast_to(truth, (room.shape[0], 3)), np.c_[room, np.zeros(len(room))])[:, :2]
    kf_points = [room] * (n - 1) + [scan]
    kf_pose = [np.zeros(3)] * (n - 1) + [np.array([0.2, 0.05, 0.0])]
    fe = FrontEndConfig()
    out = {}
    for flag in (True, False):
        search = LoopSearch(LoopConfig(sandwich_cov=flag, lattice_cov=False, max_sigma=1.0), fe)
        (lc,) = search.search(n - 1, scan, [Candidate(0, 1.2, 0.35)], kf_pose, kf_points, info_scale=1.0)
        assert np.allclose(lc.relative, truth, atol=0.03)
        out[flag] = (lc, search)
    (lc, search), hess = out[True], out[False][0].covariance
    S = lc.covariance
    fine = search.submap(0, kf_pose, kf_points, n - 1)[0]
    direct = sandwich_covariance(ScanToMap(fine, scan, search.fine), lc.relative, surface_runs(scan, fe))
    assert np.allclose(S, direct)
    assert np.allclose(S, S.T) and np.linalg.eigvalsh(S).min() > 0
    Li = np.linalg.inv(np.linalg.cholesky(fe.alpha * hess))
    assert np.linalg.eigvalsh(Li @ S @ Li.T).min() > 1.0 - 1e-3   # >= the model's covariance
    assert S[0, 0] > S[1, 1]


def test_relative_covariance_is_the_between_factor_covariance():
    """Pose b = a (+) z with z ~ N(., Sigma) and a uncertain: T_a^-1 T_b has covariance Sigma."""
    from slam.optimize import checked_marginals
    from slam.posegraph import relative_covariance
    g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
    sigma = np.array([[4e-3, 1e-3, 2e-4], [1e-3, 2e-3, -1e-4], [2e-4, -1e-4, 1e-3]])
    a, z = gtsam.Pose2(1.0, 2.0, 0.7), gtsam.Pose2(3.0, -1.0, 2.5)
    g.add(gtsam.PriorFactorPose2(0, a, gtsam.noiseModel.Diagonal.Sigmas(np.array([0.3, 0.2, 0.1]))))
    g.add(gtsam.BetweenFactorPose2(0, 1, z, gtsam.noiseModel.Gaussian.Covariance(sigma)))
    v.insert(0, a)
    v.insert(1, a.compose(z))
    np.testing.assert_allclose(relative_covariance(checked_marginals(g, v), v, 0, 1), sigma, rtol=1e-6, atol=1e-12)


def _niche_corridor(y0: float, niches, half_length: float = 15.0) -> np.ndarray:
    """A closed corridor along x at y0 (walls at y0 +- 1, ends at +-half_length) with 1 m wide,
    1 m deep niches in its upper wall at the given x; wall points every 2.5 cm."""
    def seg(a, b):
        n = int(np.ceil(np.hypot(b[0] - a[0], b[1] - a[1]) / 0.025)) + 1
        return np.linspace(a, b, n)
    L = half_length
    parts, x = [seg((-L, y0 - 1), (L, y0 - 1)), seg((-L, y0 - 1), (-L, y0 + 1)), seg((L, y0 - 1), (L, y0 + 1))], -L
    for c in sorted(niches):
        parts += [seg((x, y0 + 1), (c - 0.5, y0 + 1)), seg((c - 0.5, y0 + 1), (c - 0.5, y0 + 2)),
                  seg((c - 0.5, y0 + 2), (c + 0.5, y0 + 2)), seg((c + 0.5, y0 + 2), (c + 0.5, y0 + 1))]
        x = c + 0.5
    return np.concatenate(parts + [seg((x, y0 + 1), (L, y0 + 1))])


def _seen_from(pose: np.ndarray, walls: np.ndarray, reach: float = 20.0) -> np.ndarray:
    near = walls[np.hypot(*(walls - pose[:2]).T) < reach]
    return relative_pose(np.broadcast_to(pose, (len(near), 3)), np.c_[near, np.zeros(len(near))])[:, :2]


def _two_corridors(niches_b):
    """Keyframes 0-39 along corridor A (y = 0, niches at x = -11, -4, 2.5, 9), 40-79 along a
    parallel corridor B 20 m away (y = 20, ``niches_b``), 80-109 in a hall far away; keyframe 110 is truly
    in A at x = 2, but the estimate after a long loop puts it 3.5 m from B, 16.5 m from A, with a
    7 m / 0.1 rad bound on every relative pose."""
    from slam.loops2d import RelativeBound
    a, b = _niche_corridor(0.0, (-11.0, -4.0, 2.5, 9.0)), _niche_corridor(20.0, niches_b)
    xs = np.linspace(-12.0, 12.0, 40)
    kf_pose = [np.array([x, 0.0, 0.0]) for x in xs] + [np.array([x, 20.0, 0.0]) for x in xs]
    kf_points = [_seen_from(p, a) for p in kf_pose[:40]] + [_seen_from(p, b) for p in kf_pose[40:]]
    far = [np.array([x, 200.0, 0.0]) for x in np.linspace(-12, 12, 30)]
    room = np.concatenate([np.c_[t, np.full_like(t, 3.0)] for t in [np.linspace(-15, 15, 1200)]] +
                          [np.c_[np.linspace(-15, 15, 1200), np.full(1200, -3.0)]])
    kf_pose += far
    kf_points += [_seen_from(p, room + [0.0, 200.0]) for p in far]
    truth = np.array([2.0, 0.0, 0.0])
    scan = _seen_from(truth, a)[::8]
    kf_pose.append(np.array([2.0, 16.5, 0.05]))
    kf_points.append(scan)
    n = len(kf_pose)
    bound = RelativeBound(pos=np.tile(np.eye(2) * 7.0 ** 2, (n, 1, 1)), cross=np.zeros((n, 2)),
                          heading=np.full(n, 0.1 ** 2), reached=np.ones(n, bool))
    return kf_pose, kf_points, scan, bound, truth


def test_nearest_candidates_match_a_parallel_corridor_nearer_in_the_estimate():
    """Two identical parallel corridors; after a long loop the estimate puts the robot (truly in
    A) near B. The defaults try the nearest submaps only: B's, which match perfectly (a false
    closure, left to the verifier); with ``max_tries`` above ``candidates`` A is tried too."""
    from slam.frontend2d import FrontEndConfig
    from slam.loops2d import LoopConfig, LoopSearch, select_candidates
    kf_pose, kf_points, scan, bound, truth = _two_corridors((-11.0, -4.0, 2.5, 9.0))
    k = len(kf_pose) - 1
    for cfg in (LoopConfig(), LoopConfig(max_tries=6)):
        search = LoopSearch(cfg, FrontEndConfig())
        cands = select_candidates(np.array(kf_pose), bound, k, cfg,
                                  lambda p, q: search.covers(p, q, kf_pose, kf_points, k))
        found = search.search(k, scan, cands, kf_pose, kf_points, info_scale=max(1.0, len(scan) / 180))
        if cfg.max_tries <= cfg.candidates:
            assert cands and all(40 <= c.j <= 80 for c in cands) and found and all(lc.i >= 40 for lc in found)
        else:
            assert any(c.j < 40 for c in cands) and any(40 <= c.j < 80 for c in cands)   # both corridors tried
            assert {lc.i < 40 for lc in found} == {True, False}                        # both match


def test_a_stale_pending_closure_is_no_partner():
    """A pending closure waits ``confirm_within`` keyframes counted from the keyframe that finds the
    next closure, even when none was found in between: a consistent partner found later than that
    confirms nothing (proxy seed 7 before: a pending closure 92 keyframes old paired with a new one)."""
    from slam.loops2d import ClosureVerifier, LoopConfig
    cfg = LoopConfig()
    est, b, seg, closure = straight_line(drift=0.5, bound_xy=0.5, bound_th=0.05, n=400)
    v = ClosureVerifier(cfg)
    assert v.verify([closure(10, 70)], list(est), b, seg) == []
    late = 70 + cfg.confirm_within + 2
    assert v.verify([closure(40, late)], list(est), b, seg) == []   # the first expired: alone, pending
    assert [p.j for p in v.pending] == [late] and v.stats["pending_dropped"] == 1
    v = ClosureVerifier(cfg)
    v.verify([closure(10, 70)], list(est), b, seg)
    got = v.verify([closure(12, 70 + cfg.confirm_within)], list(est), b, seg)   # within: pairs
    assert len(got) == 2


def test_keyframe_when_the_odometry_moved_though_the_estimate_did_not():
    """A corridor match that stalls (the local map ends ahead and pulls it back) must not freeze the
    local map: a keyframe step of odometry makes a keyframe even when the estimate stayed."""
    s = LaserSLAM(LaserConfig(progress=False))
    fe = s.cfg.front_end
    s._odo = np.array([[0.0, 0.0, 0.0], [0.2 * fe.kf_distance, 0.0, 0.0], [1.5 * fe.kf_distance, 0.0, 0.0]])
    s.kf_scan = [0]
    last = np.array([3.0, 1.0, 0.5])
    pts = np.ones((20, 2))
    assert not s.is_keyframe(last.copy(), last, pts, 1)
    assert s.is_keyframe(last.copy(), last, pts, 2)                         # the odometry moved: keyframe
    assert s.is_keyframe(last + [2 * fe.kf_distance, 0, 0], last, pts, 1)   # the estimate moved: as before
