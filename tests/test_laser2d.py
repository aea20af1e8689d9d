"""Laser SLAM pipeline (slam/laser2d.py) and its CLI on a subset of the Intel log."""
from __future__ import annotations

import json

import gtsam
import numpy as np
import pytest

from slam.cli import main
from slam.datasets.carmen import read_carmen, read_relations
from slam.evaluate import relations_error
from slam.laser2d import (LaserConfig, LaserSLAM, LoopClosure, mixture_noise, odometry_at_scans,
                          run_laser_slam)


def test_intel_subset_accuracy(shared_data):
    """First 1500 Intel scans; the 166 relations inside that window. Measured: 0.019 +- 0.012 m,
    0.21 +- 0.17 deg (raw odometry there: 0.017 m, 1.33 deg: the robot hardly moves early on)."""
    log = read_carmen(shared_data("intel_lab", "intel.clf.bz2"), max_scans=1500)
    rel = read_relations(shared_data("intel_lab", "intel.relations")).within(log.stamps())
    assert len(rel) == 166
    res = run_laser_slam(log.scans, LaserConfig(progress=False))
    assert res.poses.shape == (1500, 3) and np.isfinite(res.poses).all()
    e = relations_error((res.stamps, res.poses), rel)
    o = relations_error((res.stamps, res.odometry), rel)
    assert e["trans_mean_m"] < 0.025 and e["rot_mean_deg"] < 0.3
    assert e["rot_mean_deg"] < 0.3 * o["rot_mean_deg"]
    assert len(res.keyframes) > 100


def test_false_loop_closure_is_switched_off():
    """A chain of poses, accurate odometry, one true and one false (2 m off) closure: the mixture
    noise gives the false closure ~zero responsibility and the map stays right."""
    rng = np.random.default_rng(0)
    n = 40
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    truth = np.c_[5 * np.cos(t), 5 * np.sin(t), t + np.pi / 2]
    slam = LaserSLAM(LaserConfig(progress=False))
    slam._closure_cov = []
    from slam.laser2d import between1 as _between, compose1 as _compose
    est = truth[0].copy()
    for k in range(n):
        if k:
            est = _compose(est, _between(truth[k - 1], truth[k]) + rng.normal(0, [0.01, 0.01, 0.005]))
        slam.add_keyframe(k, est, np.zeros((1, 2)), np.diag([1e-4, 1e-4, 2.5e-5]))
    cov = np.diag([1e-4, 1e-4, 1e-5])
    slam.closures.append(LoopClosure(0, n - 1, _between(truth[0], truth[n - 1]), 0.9))
    slam._closure_cov.append(cov)
    wrong = _between(truth[10], truth[30]) + np.array([2.0, -1.0, 0.3])
    slam.closures.append(LoopClosure(10, 30, wrong, 0.9))
    slam._closure_cov.append(cov)
    slam.optimise(final=True)
    good, bad = slam.closures
    assert good.weight > 0.9 and bad.weight < 0.01
    err = np.hypot(*(np.array(slam.kf_pose)[:, :2] - truth[:, :2]).T)
    assert err.max() < 0.1


def test_mixture_noise_weight_is_the_inlier_responsibility():
    from factors.mixture import gaussian_uniform
    base = gtsam.noiseModel.Isotropic.Sigma(3, 0.1)
    m = mixture_noise(base, 0.8, 1e-3)
    # tabulated at 1e-3 steps and linearly interpolated: within 1e-6 of the exact mixture
    for r in (0.0, 0.5, 1.0, 2.2345, 3.0, 4.1, 10.0, 100.0):
        gamma = gaussian_uniform(np.array([r]), 1.0, 0.8, 1e-3)[1][0]
        assert abs(m.robust().weight(r) - gamma) < 1e-6
        lp0, lp = (gaussian_uniform(np.array([x]), 1.0, 0.8, 1e-3)[0][0] for x in (0.0, r))
        assert abs(m.robust().loss(r) - (lp0 - lp)) < 1e-6
    m3 = mixture_noise(base, 0.8, 1e-3, scale=3.0)
    for r in (0.7, 6.0, 12.5):
        gamma = gaussian_uniform(np.array([r]), 3.0, 0.8, 1e-3)[1][0]
        assert abs(m3.robust().weight(r) - gamma / 9.0) < 1e-6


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


def test_cli_bad_log_is_a_clean_error(tmp_path, capsys):
    p = tmp_path / "bad.clf"
    p.write_text("FLASER 2 1.0 oops 0 0 0 0 0 0 1.0 h 1.0\n")
    assert main(["laser", "--log", str(p), "--no-progress"]) == 2
    assert "bad.clf:1:" in capsys.readouterr().err
