"""Seeded simulator: reproducibility, readings on their support, trajectories collision free."""
from __future__ import annotations

import numpy as np
import pytest

from slam.datasets.simulated import (
    _raycast_fallback, compose, dead_reckoning, expected_ranges, landmark_world, loop_trajectory,
    odometry, random_walk, relative_pose, room_world, simulate_landmarks, simulate_laser)


def test_room_world_is_seeded():
    a, b, c = room_world(5), room_world(5), room_world(6)
    np.testing.assert_array_equal(a.occupied, b.occupied)
    assert (a.occupied != c.occupied).any()
    assert 0.02 < a.occupied.mean() < 0.2
    # boundary is closed
    assert a.occupied[0].all() and a.occupied[-1].all() and a.occupied[:, 0].all()


def test_laser_reproducible_and_on_support():
    s1 = simulate_laser(11, n_beams=91, range_max=8.0, step=0.5)
    s2 = simulate_laser(11, n_beams=91, range_max=8.0, step=0.5)
    s3 = simulate_laser(12, n_beams=91, range_max=8.0, step=0.5)
    np.testing.assert_array_equal(s1.ranges, s2.ranges)
    np.testing.assert_array_equal(s1.odometry, s2.odometry)
    assert not np.array_equal(s1.ranges, s3.ranges)
    assert s1.ranges.shape == (len(s1.poses), 91) and s1.odometry.shape == (len(s1.poses) - 1, 3)
    assert np.all(np.isfinite(s1.ranges))
    assert s1.ranges.min() >= 0.0 and s1.ranges.max() <= s1.range_max
    assert s1.expected.max() <= s1.range_max
    # most readings are hits near the expected range (z_hit = 0.8, sigma_hit = 0.05)
    assert np.mean(np.abs(s1.ranges - s1.expected) < 0.2) > 0.75


def test_trajectories_are_collision_free():
    w = room_world(0)
    f = w.distance_field(max_dist=2.0)
    loop = loop_trajectory(w.loop, step=0.2)
    assert f(loop[:, :2]).min() > 0.3
    # closed loop with headings along the motion
    d = np.diff(loop[:, :2], axis=0)
    heading = np.arctan2(d[:, 1], d[:, 0])
    err = np.angle(np.exp(1j * (heading - loop[:-1, 2])))
    assert np.abs(err).max() < 0.3
    walk = random_walk(3, 300, world=w, clearance=0.5)
    np.testing.assert_array_equal(walk, random_walk(3, 300, world=w, clearance=0.5))
    assert walk.shape == (301, 3) and f(walk[:, :2]).min() >= 0.5 - 1e-9
    steps = np.linalg.norm(np.diff(walk[:, :2], axis=0), axis=1)
    np.testing.assert_allclose(steps, 0.2)


def assert_poses_close(a, b, atol):
    np.testing.assert_allclose(a[:, :2], b[:, :2], atol=atol)
    np.testing.assert_allclose(np.angle(np.exp(1j * (a[:, 2] - b[:, 2]))), 0.0, atol=atol)


def test_odometry_chains_back_to_the_trajectory():
    w = room_world(0)
    poses = loop_trajectory(w.loop, step=0.3)
    true, noisy = odometry(poses, sigma=(0.05, 0.02, 0.01), seed=4)
    assert_poses_close(dead_reckoning(poses[0], true), poses, atol=1e-9)
    assert_poses_close(compose(poses[:-1], relative_pose(poses[:-1], poses[1:])), poses[1:],
                       atol=1e-12)
    r = noisy - true
    r[:, 2] = np.angle(np.exp(1j * r[:, 2]))
    np.testing.assert_allclose(r.std(axis=0), [0.05, 0.02, 0.01], rtol=0.25)
    _, again = odometry(poses, sigma=(0.05, 0.02, 0.01), seed=4)
    np.testing.assert_array_equal(noisy, again)


def test_fallback_caster_agrees_with_raycast():
    """The private fallback (only used without factors.raycast) agrees with factors.raycast."""
    w = room_world(1)
    poses = loop_trajectory(w.loop, step=3.0)[:8]
    angles = np.linspace(-np.pi, np.pi, 73)
    z = expected_ranges(w, poses, angles, 9.0)
    zf = _raycast_fallback(w, poses, angles, 9.0)
    np.testing.assert_allclose(zf, z, atol=w.resolution / 8 + 1e-9)


def test_landmarks_reproducible_within_range_and_fov():
    world = landmark_world(2, 40, 30.0, min_separation=1.0)
    assert world.landmarks.shape == (40, 2)
    d = np.linalg.norm(world.landmarks[:, None] - world.landmarks[None], axis=-1)
    assert d[~np.eye(40, dtype=bool)].min() >= 1.0
    a = simulate_landmarks(2, world=world, range_max=6.0, fov=np.pi, n_steps=100)
    b = simulate_landmarks(2, world=world, range_max=6.0, fov=np.pi, n_steps=100)
    np.testing.assert_array_equal(a.ranges, b.ranges)
    np.testing.assert_array_equal(a.bearings, b.bearings)
    assert len(a.ranges) > 100
    assert a.sampler == "Detection2D"
    p = a.poses[a.pose_index]
    L = a.landmarks[a.landmark_id]
    r_true = np.hypot(*(L - p[:, :2]).T)
    b_true = np.arctan2(L[:, 1] - p[:, 1], L[:, 0] - p[:, 0]) - p[:, 2]
    assert r_true.max() <= 6.0
    assert np.abs(np.angle(np.exp(1j * b_true))).max() <= np.pi / 2
    assert np.all(a.ranges >= 0) and np.all(np.abs(a.bearings) <= np.pi)
    np.testing.assert_allclose(np.std(a.ranges - r_true), 0.1, rtol=0.2)
    db = np.angle(np.exp(1j * (a.bearings - b_true)))
    np.testing.assert_allclose(np.std(db), 0.02, rtol=0.2)


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="size"):
        room_world(0, size=(3.0, 3.0))
    with pytest.raises(ValueError, match="n_landmarks"):
        landmark_world(0, 0)
    with pytest.raises(ValueError, match="range_max"):
        simulate_laser(0, range_max=-1.0)
    with pytest.raises(ValueError, match="waypoints"):
        loop_trajectory(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="min_separation"):
        landmark_world(0, 50, 2.0, min_separation=1.0)


def test_corridor_log_is_seeded_with_drifting_odometry_and_long_relations():
    """The held-out proxy (benchmarks/laser2d_corridor_loops.py): a seeded CARMEN-like log of two
    laps around a ring corridor; its odometry carries the drawn scale and heading drift, its
    relations come from the truth and include revisits a lap later."""
    from slam.datasets.simulated import corridor_log
    from slam.evaluate import relations_error
    a = corridor_log(3, size=(30.0, 20.0), laps=1.2, step=0.2)
    b = corridor_log(3, size=(30.0, 20.0), laps=1.2, step=0.2)
    c = corridor_log(4, size=(30.0, 20.0), laps=1.2, step=0.2)
    np.testing.assert_array_equal(np.array([s.ranges for s in a.scans]), np.array([s.ranges for s in b.scans]))
    assert not np.array_equal(np.array([s.ranges for s in a.scans]), np.array([s.ranges for s in c.scans]))
    n = len(a.scans)
    assert n == len(a.poses) == len(a.times) and all(s.ranges.shape == (180,) for s in a.scans)
    assert np.all(np.diff(a.times) > 0) and a.scans[5].stamp == f"{a.times[5]:.6f}"
    gap = a.relations[:, 1] - a.relations[:, 0]
    assert (gap < 30).sum() > 5 and (gap > 120).sum() >= 3
    # the truth has no relations error, the odometry its drawn scale and drift
    assert relations_error((a.times, a.poses), a.relations)["trans_mean_m"] < 1e-9
    odo = np.array([s.odom for s in a.scans])
    L_true = np.hypot(*np.diff(a.poses[:, :2], axis=0).T).sum()
    L_odo = np.hypot(*np.diff(odo[:, :2], axis=0).T).sum()
    assert abs(L_odo / L_true - a.scale) < 0.01
    dth = np.unwrap(odo[:, 2]) - np.unwrap(a.poses[:, 2])
    assert abs((dth[-1] - dth[0]) - a.drift * L_true) < np.radians(3.0)
    with pytest.raises(ValueError, match="size"):
        corridor_log(0, size=(-1.0, 20.0))
    with pytest.raises(ValueError, match="laps"):
        corridor_log(0, size=(30.0, 20.0), laps=0.0)
