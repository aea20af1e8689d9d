"""Trajectory files (slam/trajectory.py) read back by evo's own file interface: same poses, exact
timestamps; and the commands' --trajectory / --format flags."""
import gtsam
import numpy as np
import pytest
from evo.tools import file_interface

from slam.cli import main
from slam.trajectory import read_trajectory, write_trajectory


def _pose2(n=50, seed=0):
    rng = np.random.default_rng(seed)
    p = np.cumsum(rng.normal(size=(n, 3)) * [1.0, 1.0, 0.3], axis=0)
    p[:, 2] = (p[:, 2] + np.pi) % (2 * np.pi) - np.pi
    return p


def _pose3(n=40, seed=1):
    rng = np.random.default_rng(seed)
    return [gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), rng.normal(size=3) * 50) for _ in range(n)]


def _unix_times(n):
    # MR.CLAM-like Unix seconds with ms-level and finer spacing (%.9g would collapse them)
    return 1248272272.841 + np.cumsum(np.full(n, 0.017)) + np.arange(n) * 1e-6


def test_tum_pose2_read_by_evo_same_poses_exact_stamps(tmp_path):
    p, t = _pose2(), _unix_times(50)
    path = write_trajectory(tmp_path / "a.tum", t, p)
    traj = file_interface.read_tum_trajectory_file(str(path))
    assert np.array_equal(traj.timestamps, t)                      # bit-exact float64 stamps
    assert len(np.unique(traj.timestamps)) == 50
    np.testing.assert_allclose(traj.positions_xyz[:, :2], p[:, :2], atol=1e-9)
    np.testing.assert_allclose(traj.positions_xyz[:, 2], 0.0, atol=0)
    yaw = np.array([np.arctan2(T[1, 0], T[0, 0]) for T in traj.poses_se3])
    np.testing.assert_allclose(np.angle(np.exp(1j * (yaw - p[:, 2]))), 0.0, atol=1e-11)
    back = read_trajectory(path, "tum")
    assert np.array_equal(back.times, t)
    np.testing.assert_allclose(back.pose2(), p, atol=1e-9)


def test_tum_and_kitti_pose3_read_by_evo(tmp_path):
    poses, t = _pose3(), _unix_times(40)
    M = np.array([q.matrix() for q in poses])
    tum = file_interface.read_tum_trajectory_file(str(write_trajectory(tmp_path / "b.tum", t, poses)))
    assert np.array_equal(tum.timestamps, t)
    np.testing.assert_allclose(np.array(tum.poses_se3), M, atol=1e-9)
    kitti = file_interface.read_kitti_poses_file(str(write_trajectory(tmp_path / "b.kitti", None, poses, "kitti")))
    np.testing.assert_allclose(np.array(kitti.poses_se3), M, atol=1e-9)
    for fmt in ("kitti", "plain"):
        back = read_trajectory(write_trajectory(tmp_path / f"c.{fmt}", t, poses, fmt), fmt)
        np.testing.assert_allclose(back.matrices, M, atol=1e-9)
        assert fmt == "kitti" or np.array_equal(back.times, t)


def test_plain_pose2_and_string_stamps_kept_verbatim(tmp_path):
    p = _pose2(5)
    stamps = ["1000.123456789", "1000.2", "1000.3", "1000.40", "1000.5"]
    path = write_trajectory(tmp_path / "p.txt", stamps, p, "plain")
    rows = [ln.split() for ln in path.read_text().splitlines() if not ln.startswith("#")]
    assert [r[0] for r in rows] == stamps and all(len(r) == 4 for r in rows)
    np.testing.assert_allclose(read_trajectory(path, "plain").pose2(), p, atol=1e-9)


def test_bad_trajectory_input_is_an_error(tmp_path):
    with pytest.raises(ValueError, match="times: 3 timestamps for 5 poses"):
        write_trajectory(tmp_path / "x", [1, 2, 3], _pose2(5))
    bad = _pose2(5)
    bad[2, 0] = np.nan
    with pytest.raises(ValueError, match=r"poses\[2\]"):
        write_trajectory(tmp_path / "x", np.arange(5.0), bad)
    with pytest.raises(ValueError, match="format"):
        write_trajectory(tmp_path / "x", np.arange(5.0), _pose2(5), "g2o")
    (tmp_path / "y").write_text("1 2 3\n")
    with pytest.raises(ValueError, match="y:1:"):
        read_trajectory(tmp_path / "y", "tum")


def test_landmarks_cli_tum_trajectory_keeps_mrclam_stamps(tmp_path, capsys):
    """MR.CLAM stamps are Unix seconds: every pose keeps its own stamp (was 90 for 2570)."""
    from slam.datasets.registry import load_dataset

    traj = tmp_path / "mrclam.tum"
    assert main(["landmarks", "--dataset", "mrclam7", "--no-progress", "--json", "--trajectory", str(traj)]) == 0
    capsys.readouterr()
    evo_traj = file_interface.read_tum_trajectory_file(str(traj))
    times = load_dataset("mrclam7").times
    assert len(np.unique(evo_traj.timestamps)) == len(times) == 2570
    assert np.array_equal(evo_traj.timestamps, times)


def test_lidar_cli_tum_trajectory_matches_its_kitti_poses(tmp_path, capsys):
    """lidar --trajectory (TUM, frame-number stamps) and the KITTI lidar3d_poses.txt of the same
    run hold the same Pose3s as evo reads them."""
    traj = tmp_path / "t.tum"
    assert main(["lidar", "--simulate", "--max-frames", "6", "--no-progress", "--json", "--out", str(tmp_path),
                 "--trajectory", str(traj)]) == 0
    capsys.readouterr()
    tum = file_interface.read_tum_trajectory_file(str(traj))
    kitti = file_interface.read_kitti_poses_file(str(tmp_path / "lidar3d_poses.txt"))
    assert np.array_equal(tum.timestamps, np.arange(6.0))
    np.testing.assert_allclose(np.array(tum.poses_se3), np.array(kitti.poses_se3), atol=1e-8)
    assert np.abs(np.array(tum.poses_se3)[:, :3, 3]).max() > 1.0   # the sensor moved
