"""CARMEN reader and relations (slam/datasets/carmen.py) and the Kümmerle relations metric."""
from __future__ import annotations

import bz2
import gzip

import numpy as np
import pytest

from slam.datasets.carmen import (CarmenFormatError, LaserScan, flaser_angles, laser_mount, laser_poses, read_carmen,
                                  read_relations, robot_poses)
from slam.evaluate import relations_error

FLASER_LINE = "FLASER 3 1.0 2.0 81.83 0.5 0.25 0.1 0.5 0.25 0.1 976052857.337530 nohost 0.000246\n"
ODOM_LINE = "ODOM 0.5 0.25 0.1 0.0 0.0 0.0 976052857.337284 nohost 0.000000\n"
RL1_LINE = ("ROBOTLASER1 0 -1.5707963 3.1415926 1.5707963 81.9 0.01 0 3 1.0 2.0 3.0 0 "
            "0.1 0.2 0.3 0.0 0.1 0.3 0 0 0 0 0 1234.500001 host 0.5\n")


def test_real_logs_counts_match_readme(shared_data):
    intel = read_carmen(shared_data("intel_lab", "intel.clf.bz2"))
    assert len(intel.scans) == 13631 and len(intel.odometry) == 26915
    assert all(s.ranges.size == 180 for s in intel.scans[:50])
    np.testing.assert_allclose(np.degrees(intel.scans[0].angles[[0, 1, -1]]), [-90, -89, 89])
    assert intel.scans[0].stamp == "976052857.337530"
    rel = read_relations(shared_data("intel_lab", "intel.relations"))
    assert len(rel) == 2984
    stamps = set(intel.stamps())
    assert all(a in stamps and b in stamps for a, b in zip(rel.t1, rel.t2))  # exact strings
    # the raw-odometry baseline of the README, with the same metric
    e = relations_error((intel.stamps(), intel.scan_poses()), rel)
    assert e["n"] == 2984
    assert abs(e["trans_mean_m"] - 7.37) < 0.005 and abs(e["trans_std_m"] - 14.35) < 0.005
    assert abs(e["rot_mean_deg"] - 39.2) < 0.05 and abs(e["rot_std_deg"] - 53.8) < 0.05


def test_other_logs(shared_data):
    fr = read_carmen(shared_data("fr079", "fr079.clf.bz2"))
    assert (len(fr.scans), len(fr.odometry), fr.scans[0].ranges.size) == (4934, 8951, 360)
    assert fr.params["robot_frontlaser_offset"] == "-0.04"
    assert len(read_relations(shared_data("fr079", "fr079.relations"))) == 1685
    mit = read_carmen(shared_data("mit_csail", "mit-csail.clf.bz2"))
    assert (len(mit.scans), len(mit.odometry), mit.scans[0].ranges.size) == (1988, 0, 361)
    np.testing.assert_allclose(np.degrees(mit.scans[0].angles[[0, -1]]), [-90, 90])
    f101 = read_carmen(shared_data("fr101", "freiburg-101-corrected.log.gz"))
    assert (len(f101.scans), len(f101.odometry)) == (292, 4569)
    assert f101.scans[0].stamp == "158.415"


def test_compressed_and_plain_files_read_the_same(tmp_path):
    text = "# comment\n" + ODOM_LINE + FLASER_LINE + RL1_LINE
    (tmp_path / "a.clf").write_text(text)
    with bz2.open(tmp_path / "a.clf.bz2", "wt") as f:
        f.write(text)
    with gzip.open(tmp_path / "a.log.gz", "wt") as f:
        f.write(text)
    logs = [read_carmen(tmp_path / n) for n in ("a.clf", "a.clf.bz2", "a.log.gz")]
    for log in logs:
        assert len(log.scans) == 2 and len(log.odometry) == 1
        s = log.scans[0]
        assert s.kind == "FLASER" and s.stamp == "976052857.337530" and s.line == 3
        np.testing.assert_allclose(s.ranges, [1.0, 2.0, 81.83])
        np.testing.assert_allclose(s.pose, [0.5, 0.25, 0.1])
        r = log.scans[1]
        assert r.kind == "ROBOTLASER1" and r.stamp == "1234.500001" and r.max_range == 81.9
        np.testing.assert_allclose(r.angles, -np.pi / 2 + np.pi / 2 * np.arange(3), atol=1e-6)
        np.testing.assert_allclose(r.pose, [0.1, 0.2, 0.3])
        np.testing.assert_allclose(r.odom, [0.0, 0.1, 0.3])


@pytest.mark.parametrize("bad", [
    "FLASER 3 1.0 2.0\n",                                              # too short
    "FLASER x 1.0 2.0 3.0 0 0 0 0 0 0 1.0 h 1.0\n",                    # bad count
    "FLASER 3 1.0 nan 3.0 0 0 0 0 0 0 1.0 h 1.0\n",                    # NaN range
    "FLASER 3 1.0 -2.0 3.0 0 0 0 0 0 0 1.0 h 1.0\n",                   # negative range
    "FLASER 3 1.0 2.0 3.0 0 zero 0 0 0 0 1.0 h 1.0\n",                 # bad pose
    "ODOM 1 2 3 0 0 0\n",                                              # no timestamp
    "ODOM 1 2 inf 0 0 0 5.0 h 5.0\n",                                  # non-finite
    "ROBOTLASER1 0 -1.57 3.14 1.57 81.9 0.01 0 5 1 2\n",               # truncated
    RL1_LINE.replace(" 0 3 1.0 2.0 3.0 0 ", " 0 3 1.0 2.0 3.0 -2 "),  # negative remission count
    RL1_LINE.replace(" 0 3 1.0 2.0 3.0 0 ", " 0 3 1.0 2.0 3.0 x "),   # bad remission count
    RL1_LINE.replace(" 0 3 1.0 2.0 3.0 0 ", " 0 3 1.0 2.0 3.0 5 1 "), # remissions missing
    RL1_LINE.replace(" 0 3 1.0 2.0 3.0 0 ", " 0 0 0 "),                # no beams
    RL1_LINE.replace("3.1415926 1.5707963", "0.0 1.5707963"),          # field of view 0
    RL1_LINE.replace("3.1415926 1.5707963", "3.1415926 -0.01"),        # negative resolution
    RL1_LINE.replace("3.1415926 1.5707963", "3.1415926 2.5"),          # 3 beams span more than the fov
    RL1_LINE.replace("1.5707963 81.9", "1.5707963 0.0"),               # maximum range 0
    RL1_LINE.replace("-1.5707963", "nan"),                             # start angle NaN
])
def test_bad_line_names_file_and_line(tmp_path, bad):
    p = tmp_path / "bad.clf"
    p.write_text(ODOM_LINE + FLASER_LINE + bad)
    with pytest.raises(CarmenFormatError, match=r"bad\.clf:3:"):
        read_carmen(p)


def test_robotlaser1_fr_clinic_per_line_geometry(shared_data):
    """fr-clinic: ROBOTLASER1 only, beam count 180/181 and start angle changing from line to line."""
    path = shared_data("fr_clinic", "fr-clinic_robotlaser.clf.bz2")
    log = read_carmen(path)
    assert len(log.scans) == 6917 and len(log.odometry) == 0
    sizes = np.array([s.ranges.size for s in log.scans])
    assert set(sizes.tolist()) == {180, 181} and (sizes == 181).sum() == 1748
    starts = {round(float(s.angles[0]), 6) for s in log.scans}
    assert starts == {-1.570796, -1.566433, -1.56207, -1.557706}
    for s in log.scans[:300]:
        assert s.kind == "ROBOTLASER1" and s.max_range == 81.9 and s.angles.size == s.ranges.size
        np.testing.assert_allclose(np.diff(s.angles), np.radians(1.0), atol=1e-6)
        assert abs(s.fov - np.pi) < 1e-6 and abs(s.angular_resolution - np.radians(1.0)) < 1e-6
        assert s.angles[-1] <= s.angles[0] + s.fov + 1e-9
    # the first line (181 beams, -90..90 deg) exactly as written
    first = log.scans[0]
    assert first.line == 1 and first.stamp == "1232658478.161285" and first.ranges.size == 181
    np.testing.assert_allclose(first.angles[[0, -1]], [-1.570796, -1.570796 + 180 * 0.017453])
    np.testing.assert_allclose(first.pose, [0.22, 0.0, 0.0])


def test_scans_of_different_sizes_flow_through_laser_slam_and_map(shared_data):
    from slam.laser2d import LaserConfig, build_map, run_laser_slam
    log = read_carmen(shared_data("fr_clinic", "fr-clinic_robotlaser.clf.bz2"), max_scans=40)
    assert len({s.ranges.size for s in log.scans}) == 2
    res = run_laser_slam(log.scans, LaserConfig(progress=False))
    assert res.poses.shape == (40, 3) and np.isfinite(res.poses).all()
    grid = build_map(res, log.scans, 0.1, progress=False)
    assert grid.occupied().sum() > 100


def test_bad_relations_and_missing_file(tmp_path):
    p = tmp_path / "x.relations"
    p.write_text("1.0 2.0 0 0 0 0 0 0\n1.0 2.0 0 0\n")
    with pytest.raises(CarmenFormatError, match=r"x\.relations:2:"):
        read_relations(p)
    with pytest.raises(FileNotFoundError):
        read_carmen(tmp_path / "nope.clf")


def test_flaser_angles():
    np.testing.assert_allclose(np.degrees(flaser_angles(360))[[0, 1, -1]], [-90, -89.5, 89.5])
    np.testing.assert_allclose(np.degrees(flaser_angles(181))[[0, -1]], [-90, 90])


def test_relations_error_exact_and_perturbed():
    rng = np.random.default_rng(0)
    n = 50
    poses = np.c_[rng.uniform(-5, 5, (n, 2)), rng.uniform(-np.pi, np.pi, n)]
    stamps = [f"{100 + 0.1 * i:.6f}" for i in range(n)]
    i1, i2 = rng.integers(0, n, 30), rng.integers(0, n, 30)

    def rel(a, b):
        c, s = np.cos(a[2]), np.sin(a[2])
        d = b[:2] - a[:2]
        return [c * d[0] + s * d[1], -s * d[0] + c * d[1], (b[2] - a[2] + np.pi) % (2 * np.pi) - np.pi]

    table = np.array([[float(stamps[a]), float(stamps[b]), *rel(poses[a], poses[b])] for a, b in zip(i1, i2)])
    e = relations_error(dict(zip(stamps, poses)), table)
    assert e["n"] == 30 and e["trans_mean_m"] < 1e-9 and e["rot_mean_deg"] < 1e-9
    # a global rigid motion does not change relative poses
    g = np.array([1.0, -2.0, 0.7])
    c, s = np.cos(g[2]), np.sin(g[2])
    moved = np.c_[poses[:, :2] @ np.array([[c, s], [-s, c]]) + g[:2], poses[:, 2] + g[2]]
    assert relations_error((stamps, moved), table)["trans_mean_m"] < 1e-9
    # shifting one pose by 0.1 m along its own x changes its relations by exactly 0.1 m
    moved = poses.copy()
    k = int(i2[0])
    moved[k, :2] += 0.1 * np.array([np.cos(poses[k, 2]), np.sin(poses[k, 2])])
    tab = table[(i2 == k) & (i1 != k)]
    np.testing.assert_allclose(relations_error((stamps, moved), tab)["trans_mean_m"], 0.1, atol=1e-9)
    with pytest.raises(ValueError, match="no estimated pose"):
        relations_error(dict(zip(stamps[1:], poses[1:])), np.array([[float(stamps[0]), float(stamps[1]), 0, 0, 0]]))


def test_laser_mount_read_from_each_log(shared_data):
    """The laser's pose on the robot: the scans' laser vs robot pose fields, else the PARAM."""
    fr = read_carmen(shared_data("fr079", "fr079.clf.bz2"), max_scans=300)
    np.testing.assert_allclose(laser_mount(fr.scans, fr.params), [-0.04, 0, 0], atol=1e-6)  # = its PARAM
    clinic = read_carmen(shared_data("fr_clinic", "fr-clinic_robotlaser.clf.bz2"), max_scans=300)
    np.testing.assert_allclose(laser_mount(clinic.scans, clinic.params), [0.22, 0, 0], atol=1e-6)
    intel = read_carmen(shared_data("intel_lab", "intel.clf.bz2"), max_scans=300)
    np.testing.assert_array_equal(laser_mount(intel.scans, intel.params), np.zeros(3))
    # corrected logs write one pose twice: the PARAM says where the laser sits
    fr101 = read_carmen(shared_data("fr101", "freiburg-101-corrected.log.gz"), max_scans=300)
    assert all(np.array_equal(s.pose, s.odom) for s in fr101.scans)
    np.testing.assert_array_equal(laser_mount(fr101.scans, fr101.params), [-0.04, 0, 0])
    np.testing.assert_array_equal(laser_mount(fr101.scans), np.zeros(3))
    with pytest.raises(CarmenFormatError, match="robot_frontlaser_offset 'x'"):
        laser_mount(fr101.scans, {"robot_frontlaser_offset": "x"})


def test_laser_mount_needs_one_fixed_transform():
    """Pose fields that are not one rigid transform (a simulator's, a test's) are not a mount."""
    rng = np.random.default_rng(0)
    scans = [LaserScan(stamp="0", time=0.0, ranges=np.ones(2), angles=np.zeros(2), max_range=80.0,
                       pose=rng.normal(size=3), odom=np.zeros(3)) for _ in range(20)]
    np.testing.assert_array_equal(laser_mount(scans), np.zeros(3))
    np.testing.assert_array_equal(laser_mount(scans, {"robot_frontlaser_offset": "0.1"}), [0.1, 0, 0])


def test_robot_and_laser_poses_are_inverse():
    """FR079's laser sits 4 cm behind the robot's reference point: the robot is 4 cm ahead of it."""
    P = np.array([[1.0, 2.0, 0.0], [1.0, 2.0, np.pi / 2], [-3.0, 0.5, -2.5]])
    mount = np.array([-0.04, 0.0, 0.0])
    R = robot_poses(P, mount)
    np.testing.assert_allclose(R[:2, :2], [[1.04, 2.0], [1.0, 2.04]], atol=1e-12)
    np.testing.assert_allclose(laser_poses(R, mount), P, atol=1e-12)
    m = np.array([0.2, -0.1, 0.3])
    np.testing.assert_allclose(robot_poses(laser_poses(P, m), m), P, atol=1e-12)
