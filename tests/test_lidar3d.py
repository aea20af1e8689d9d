"""LiDAR pipeline: simulation, a short simulated sequence end to end, loop gating, the CLI."""
from __future__ import annotations

import json

import gtsam
import numpy as np
import pytest

from slam import lidar3d
from slam.datasets.simulated3d import simulate_sequence

X = gtsam.symbol_shorthand.X


@pytest.fixture(scope="module")
def short_sequence():
    return simulate_sequence(n_frames=20, seed=3, n_azimuth=512, progress=False)


def test_simulation_is_seeded_and_sized(short_sequence):
    seq = short_sequence
    assert len(seq.frames) == len(seq.poses) == 20
    assert all(f.shape[1] == 3 and len(f) > 14000 for f in seq.frames)  # 32 x 512 rays, most hit
    again = simulate_sequence(n_frames=2, seed=3, n_azimuth=512, progress=False)
    np.testing.assert_array_equal(again.frames[0], seq.frames[0])
    steps = [seq.poses[i].between(seq.poses[i + 1]).translation() for i in range(19)]
    np.testing.assert_allclose(np.linalg.norm(steps, axis=1), 1.0, atol=0.05)


def test_crop_floor_removes_ground():
    seq = simulate_sequence(n_frames=2, seed=0, n_azimuth=256, crop_floor=-1.5, progress=False)
    assert seq.frames[0][:, 2].min() >= -1.5


def test_short_sequence_pipeline(short_sequence, tmp_path):
    seq = short_sequence
    res = lidar3d.run_pipeline(seq.frames, out_dir=tmp_path, progress=False)
    assert len(res.poses) == len(res.odometry) == 20
    assert len(res.keyframes) >= 5 and res.optimize_result.converged
    ate = lidar3d.ate_rmse(res.poses, seq.poses)
    assert ate < 0.05, ate
    assert res.map_path.exists() and len(res.map_points) > 1000


def test_ate_rmse_alignment_invariant():
    rng = np.random.default_rng(0)
    gt = [gtsam.Pose3(gtsam.Rot3(), rng.normal(size=3) * 5) for _ in range(30)]
    T = gtsam.Pose3.Expmap([0.1, -0.2, 0.3, 4, -2, 1])
    assert lidar3d.ate_rmse([T.compose(p) for p in gt], gt) < 1e-9
    shifted = [gtsam.Pose3(p.rotation(), p.translation() + rng.normal(scale=0.1, size=3)) for p in gt]
    assert 0.05 < lidar3d.ate_rmse(shifted, gt) < 0.2
    with pytest.raises(ValueError, match="mismatched"):
        lidar3d.ate_rmse(gt[:3], gt)


def test_loop_responsibility_rejects_a_wrong_loop():
    """The mixture guard: a loop consistent with the chain gets gamma ~ 1, a 2 m wrong one ~ 0."""
    cfg = lidar3d.LidarConfig()
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    step = gtsam.Pose3(gtsam.Rot3.Yaw(np.pi / 5), np.array([2.0, 0, 0]))
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, 1e-3), np.full(3, 1e-2)])
    graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    pose = gtsam.Pose3()
    values.insert(X(0), pose)
    for k in range(1, 10):
        graph.add(gtsam.BetweenFactorPose3(X(k - 1), X(k), step, noise))
        pose = pose.compose(step)
        values.insert(X(k), pose)
    marginals = gtsam.Marginals(graph, values)

    class Res:  # the two fields of AlignResult the guard reads
        def __init__(self, pose):
            self.pose, self.covariance = pose, np.eye(6) * 1e-6

    true_rel = values.atPose3(X(0)).between(values.atPose3(X(9)))
    good, d_good = lidar3d.loop_responsibility(Res(true_rel.compose(gtsam.Pose3.Expmap(np.r_[0, 0, 0.001, 0.02, 0, 0]))),
                                               0, 9, marginals, values, cfg)
    bad, d_bad = lidar3d.loop_responsibility(Res(true_rel.compose(gtsam.Pose3.Expmap(np.r_[0, 0, 0, 2.0, 0, 0]))),
                                             0, 9, marginals, values, cfg)
    assert good > 0.99 and bad < 0.01 and d_bad > cfg.loop_gate > d_good


def test_pipeline_bad_frames():
    with pytest.raises(ValueError, match="frames"):
        lidar3d.run_pipeline([np.zeros((10, 3))], progress=False)
    with pytest.raises(ValueError, match=r"frames\[1\]"):
        lidar3d.run_pipeline([np.random.default_rng(0).normal(size=(100, 3)), np.zeros((5, 2))], progress=False)


def test_cli_pair_json(shared_data, capsys):
    from slam.cli import main

    d = shared_data("lidar3d_hdl32_pair")
    rc = main(["lidar", "--pair", str(d / "251371071.pcd"), str(d / "251370668.pcd"),
               "--reference", str(d / "relative.txt"), "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["t_err_m"] < 0.02 and out["r_err_deg"] < 0.1 and out["seconds"] > 0


def test_cli_frames_folder(short_sequence, tmp_path, capsys):
    from slam.cli import main
    from slam.datasets.pointclouds import write_bin

    for i, f in enumerate(short_sequence.frames[:6]):
        write_bin(tmp_path / f"{i:06d}.bin", f)
    rc = main(["lidar", "--frames", str(tmp_path), "--json", "--out", str(tmp_path / "out")])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["frames"] == 6 and out["keyframes"] >= 2
    assert (tmp_path / "out" / "lidar3d_map.ply").exists()


def test_simulated_loop_smoothing_beats_kiss_icp():
    """A whole loop (16k-point frames to keep the test short): loop closures found and accepted,
    smoothed ATE <= 0.5 x kiss-icp's."""
    seq = simulate_sequence(seed=1, n_azimuth=512, progress=False)
    res = lidar3d.run_pipeline(seq.frames, progress=False)
    assert len(res.loops) >= 3
    assert all(lc.gamma >= 0.5 and lc.quality >= 0.6 for lc in res.loops)
    ours, kiss = lidar3d.ate_rmse(res.poses, seq.poses), lidar3d.ate_rmse(res.odometry, seq.poses)
    assert ours <= 0.5 * kiss, (ours, kiss)
