"""Monte Carlo localization (slam/localize.py): its building blocks, a simulated world, real scans."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from factors.detection import wrap_angle
from factors.fields import DistanceField, EndPointModel
from factors.grid import OccupancyGrid
from factors.particles import LikelihoodFieldBatch
from slam.datasets.simulated import dead_reckoning, room_world, simulate_laser
from slam.localize import (MCL, FreeSpace, MCLConfig, MotionNoise, ParticleCount, Recovery, Scan, kidnapped,
                           kld_bound, kld_sample, low_variance_resample, run_mcl,
                           sample_motion_model_odometry)
from slam.se2 import compose, relative_pose


def test_motion_model_noise_free_is_the_odometry_increment():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(50, 3))
    a, b = np.array([1.0, 2.0, 0.3]), np.array([1.4, 2.1, 0.5])
    out = sample_motion_model_odometry(p, a, b, MotionNoise(0, 0, 0, 0, slip_fraction=0.0), rng)
    from slam.se2 import relative_pose
    np.testing.assert_allclose(out, compose(p, np.repeat(relative_pose(a, b), 50, axis=0)), atol=1e-12)


def test_motion_model_variances_are_table_5_6():
    """rot1, trans, rot2 of the sampled moves have the variances of Thrun et al. table 5.6."""
    rng = np.random.default_rng(1)
    n = 200_000
    noise = MotionNoise(0.01, 0.02, 0.01, 0.01, slip_fraction=0.0)  # trans > 0 in all draws (7 sigma)
    a, b = np.array([0.0, 0.0, 0.0]), np.array([0.5, 0.2, 0.6])
    out = sample_motion_model_odometry(np.zeros((n, 3)), a, b, noise, rng)
    rot1, trans = np.arctan2(0.2, 0.5), np.hypot(0.5, 0.2)
    rot2 = 0.6 - rot1
    s_rot1 = noise.alpha1 * rot1 ** 2 + noise.alpha2 * trans ** 2
    s_trans = noise.alpha3 * trans ** 2 + noise.alpha4 * (rot1 ** 2 + rot2 ** 2)
    s_rot2 = noise.alpha1 * rot2 ** 2 + noise.alpha2 * trans ** 2
    h1 = np.arctan2(out[:, 1], out[:, 0])
    t = np.hypot(out[:, 0], out[:, 1])
    h2 = wrap_angle(out[:, 2] - h1)
    for x, mu, var in ((h1, rot1, s_rot1), (t, trans, s_trans), (h2, rot2, s_rot2)):
        assert x.mean() == pytest.approx(mu, abs=4 * np.sqrt(var / n))
        assert x.var() == pytest.approx(var, rel=0.02)


def test_low_variance_resampling_counts():
    rng = np.random.default_rng(2)
    w = rng.random(30)
    w /= w.sum()
    idx = low_variance_resample(w, 1000, rng)
    counts = np.bincount(idx, minlength=30)
    assert counts.sum() == 1000
    assert np.all(np.abs(counts - 1000 * w) <= 1.0 + 1e-9)   # systematic: within one of n w_i


def test_kld_bound_is_the_chi_square_quantile():
    k = np.array([2, 5, 10, 50, 200, 1000])
    exact = stats.chi2.ppf(0.99, k - 1) / (2 * 0.05)
    np.testing.assert_allclose(kld_bound(k, 0.05, 0.01), exact, rtol=0.02)


def test_kld_sample_size_follows_the_spread():
    rng = np.random.default_rng(3)
    c = ParticleCount(min_particles=100, max_particles=5000)
    tight = np.c_[rng.normal(0.25, 0.05, (5000, 2)), rng.normal(-np.pi + c.bin_theta / 2, 0.02, 5000)]  # one bin
    wide = np.c_[rng.uniform(-10, 10, (5000, 2)), rng.uniform(-np.pi, np.pi, 5000)]
    w = np.full(5000, 1 / 5000)
    n_tight = kld_sample(tight, w, c, rng)[0].shape[0]
    n_wide = kld_sample(wide, w, c, rng)[0].shape[0]
    assert n_tight == 100
    assert n_wide == 5000


@pytest.fixture(scope="module")
def sim_world():
    w = room_world(1)
    # the corridors are 20 m long: a 25 m range sees their ends (a 10 m one leaves long stretches
    # where only the odometry tells the position along the corridor)
    sim = simulate_laser(1, w, n_beams=91, range_max=25.0, step=0.1, laps=1.0,
                         odometry_sigma=(0.01, 0.003, 0.01))
    odo = dead_reckoning(sim.poses[0], sim.odometry)
    scans = [Scan(f"{i:.6f}", sim.ranges[i], sim.angles) for i in range(len(sim.poses))]
    f = DistanceField(w.occupied, w.resolution, w.origin, max_dist=2.0)
    m = EndPointModel(sigma_hit=0.1, z_hit=0.8, z_rand=0.2, max_dist=2.0, range_max=25.0)
    model = LikelihoodFieldBatch(f, m, subsample=3, alpha=0.3)
    free = FreeSpace(~w.occupied, w.resolution, w.origin)
    return sim, odo, scans, model, free


def test_tracking_in_a_simulated_world(sim_world):
    sim, odo, scans, model, free = sim_world
    mcl = MCL(model, free, MCLConfig(seed=0, progress=False, motion=MotionNoise(0.1, 0.1, 0.1, 0.1)))
    res = run_mcl(mcl, scans, odo, start=sim.poses[0])
    err = np.hypot(*(res.poses[:, :2] - sim.poses[:, :2]).T)
    dr = np.hypot(*(odo[:, :2] - sim.poses[:, :2]).T)
    assert np.sqrt(np.mean(err ** 2)) < 0.05 and err.max() < 0.15
    assert dr.max() > 5 * err.max()                       # dead reckoning alone drifts away
    assert np.abs(wrap_angle(res.poses[:, 2] - sim.poses[:, 2])).max() < 0.05
    assert res.particles.min() >= 500 and res.particles.max() <= 2000
    assert np.all(np.linalg.eigvalsh(res.covariances) > -1e-12)


def test_global_localization_in_a_simulated_world(sim_world):
    """Uniform start over free space (100k particles, KLD-sampling shrinks them) converges."""
    sim, odo, scans, model, free = sim_world
    cfg = MCLConfig(seed=1, progress=False, count=ParticleCount(min_particles=500, max_particles=100_000),
                    motion=MotionNoise(0.1, 0.1, 0.1, 0.1), recovery=Recovery(enabled=True))
    res = run_mcl(MCL(model, free, cfg), scans, odo, start=None)
    err = np.hypot(*(res.poses[:, :2] - sim.poses[:, :2]).T)
    assert res.particles[0] == 100_000 and res.particles[-1] < 2000
    assert err[60:].max() < 0.3


def test_kidnapped_robot_triggers_random_particles(sim_world):
    """The robot is carried 10 m away (the odometry does not notice): augmented MCL's averages
    w_fast / w_slow see the likelihood drop and inject random particles; never while tracking.
    (Recovery itself is tested on Intel scans, test_localize_graph: this world is nearly point
    symmetric, the filter may settle on the mirror pose.)"""
    sim, odo, scans, model, free = sim_world
    cfg = MCLConfig(seed=1, progress=False, motion=MotionNoise(0.1, 0.1, 0.1, 0.1),
                    recovery=Recovery(enabled=True))
    kid_scans, kid_odo, order = kidnapped(scans, odo, 150, 250)
    truth = sim.poses[order]
    assert np.hypot(*(truth[150, :2] - truth[149, :2])) > 3.0
    np.testing.assert_allclose(kid_odo[150], kid_odo[149])          # the odometry saw no jump
    np.testing.assert_allclose(relative_pose(kid_odo[150], kid_odo[151]), relative_pose(odo[250], odo[251]),
                               atol=1e-12)
    before = run_mcl(MCL(model, free, cfg), kid_scans[:150], kid_odo[:150], start=truth[0])
    assert np.hypot(*(before.poses[:, :2] - truth[:150, :2]).T).max() < 0.3
    assert before.stats["injected"] == 0
    after = run_mcl(MCL(model, free, cfg), kid_scans[:200], kid_odo[:200], start=truth[0])
    assert after.stats["injected"] > 1000


def test_bad_config_is_named():
    with pytest.raises(ValueError, match="particles"):
        MCLConfig(count=ParticleCount(min_particles=10, max_particles=5)).check()
    with pytest.raises(ValueError, match="recovery"):
        MCLConfig(recovery=Recovery(enabled=True, alpha_slow=0.5, alpha_fast=0.1)).check()
    with pytest.raises(ValueError, match="free"):
        FreeSpace(np.zeros((3, 3), bool), 0.1, (0, 0))


def test_global_calibration_starts_where_global_mcl_converged(sim_world):
    """The graph method's EM calibration under global localization: global MCL runs until its
    own convergence test holds (first_convergence), then the tracking pass of calibrate starts
    there, at MCL's estimate; the fitted end-point model is the one of the known-start pass
    (the poses of a cloud still spread over the map would widen it)."""
    from slam.localize import LocalizeConfig, SensorConfig, calibrate, first_convergence
    sim, odo, scans, model, free = sim_world
    mcl = MCLConfig(seed=1, progress=False, count=ParticleCount(min_particles=500, max_particles=100_000),
                    motion=MotionNoise(0.1, 0.1, 0.1, 0.1), recovery=Recovery(enabled=True))
    cfg = LocalizeConfig(sensor=SensorConfig(calibration_scans=100), mcl=mcl)
    i, est, cov = first_convergence(MCL(model, free, mcl), scans, odo)
    assert 0 < i < 60 and np.hypot(*(est[:2] - sim.poses[i, :2])) < 0.3
    known = calibrate(model, free, scans, odo, cfg, sim.poses[0])
    found = calibrate(model, free, scans, odo, cfg, None)
    assert known["from_scan"] == 0 and found["from_scan"] == i and found["scans"] > 50
    for k in ("sigma_hit", "z_hit"):
        assert found["params"][k] == pytest.approx(known["params"][k], rel=0.1)
