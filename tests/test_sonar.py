"""Sonar: beam model per incidence group (density, sampling, EM), ring likelihood, simulator."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import quad

from factors.beam import BeamMixture
from factors.sonar import IncidenceBeamModel, SonarRingModel, incidence_groups
from slam.datasets.simulated_sonar import (SONAR_EDGES_DEG, default_sonar_model, draw_sweeps,
                                           simulate_sonar, sonar_expected, sonar_ring)

R = 6.0
PARAMS = ("z_hit", "z_short", "z_max", "z_rand", "sigma_hit", "lambda_short")


@pytest.fixture(scope="module")
def sim():
    return simulate_sonar(0, laps=2)


def test_groups_and_per_group_density():
    m = default_sonar_model(R)
    phi = np.radians([0.0, 9.9, 10.0, 29.0, 30.0, 90.0])
    np.testing.assert_array_equal(m.group(phi), [0, 0, 1, 1, 2, 2])
    assert m.group(np.nan) == 2  # nothing within range: the last (grazing) group
    z, c = np.array([0.5, 2.0, 5.99]), np.array([2.0, 2.0, 2.0])
    for k, phi_k in enumerate(np.radians([5.0, 20.0, 60.0])):
        np.testing.assert_array_equal(m.logpdf(z, c, phi_k), m.models[k].logpdf(z, c))
        np.testing.assert_allclose(m.pdf(z, c, phi_k), m.models[k].pdf(z, c))
    with pytest.raises(ValueError, match="incidence"):
        m.logpdf(1.0, 1.0, 2.0)
    with pytest.raises(ValueError, match="edges"):
        IncidenceBeamModel((0.0, 1.0), m.models[:1])
    with pytest.raises(ValueError, match="models"):
        IncidenceBeamModel(m.edges, m.models[:2])
    with pytest.raises(ValueError, match="z: negative"):
        m.logpdf(-1.0, 1.0, 0.1)
    with pytest.raises(ValueError, match="no reading in group 1"):  # nothing oblique
        IncidenceBeamModel.fit([1.0, 2.0], [1.0, 2.0], np.radians([5.0, 50.0]), m.edges, R)


@pytest.mark.parametrize("z_exp", [0.0, 0.4, 2.5, 5.97, 6.0])
def test_density_integrates_to_one_in_every_group(z_exp):
    m = default_sonar_model(R)
    for k, phi in enumerate(np.radians([3.0, 20.0, 70.0])):
        w = m.models[k].max_width
        brk = [b for b in (z_exp, R - w) if 0.0 < b < R]  # the density's jumps
        total = quad(lambda v: float(m.pdf(v, z_exp, phi)), 0.0, R, points=brk, limit=400)[0]
        assert total == pytest.approx(1.0, abs=1e-6)
        assert m.cdf(R, z_exp, phi) == pytest.approx(1.0, abs=1e-12)


def test_rvs_follows_each_group():
    m = default_sonar_model(R)
    n = 40000
    phi = np.repeat(np.radians([5.0, 20.0, 60.0]), n)
    z = m.rvs(np.full(3 * n, 3.0), phi, random_state=1)
    assert z.shape == (3 * n,) and (z >= 0).all() and (z <= R).all()
    for k in range(3):
        zk = z[k * n:(k + 1) * n]
        mk = m.models[k]
        frac_max = np.mean(zk >= R - mk.max_width)  # p_max plus the sliver of p_rand there
        expect = mk.z_max + mk.z_rand * mk.max_width / R
        assert abs(frac_max - expect) < 4 * np.sqrt(expect * (1 - expect) / n)


def test_em_per_incidence_group_recovers_the_parameters_within_5_percent(sim):
    # 20 more sweeps at each pose of two laps (the robot stops and pings): ~200k readings
    z = draw_sweeps(sim, 20, seed=7)
    c = np.broadcast_to(sim.expected, z.shape)
    phi = np.broadcast_to(sim.incidence, z.shape)
    res = IncidenceBeamModel.fit(z, c, phi, np.radians(SONAR_EDGES_DEG), R)
    assert res.fit.converged and (res.counts > 30000).all()
    for k in range(3):
        true, got = sim.model.models[k].params(), res.model.models[k].params()
        rel = {p: got[p] / true[p] - 1 for p in PARAMS}
        assert max(abs(v) for v in rel.values()) < 0.05, (k, rel)
    # the fitted model explains the data better than one beam model for all groups
    one = BeamMixture.fit(z.ravel(), c.ravel(), R)
    assert res.fit.loglik > one.loglik + 1000


def test_simulated_ring(sim):
    N = len(sim.poses)
    K = len(sim.ring.angles)
    assert sim.ranges.shape == sim.expected.shape == sim.incidence.shape == (N, K)
    assert sim.odometry.shape == (N - 1, 3) and K == 16
    assert (sim.ranges >= 0).all() and (sim.ranges <= R).all()
    g = sim.model.group(sim.incidence)
    counts = np.bincount(g.ravel(), minlength=3)
    assert (counts > 0.1 * g.size).all()  # all three incidence groups occur along the loop
    # specular reflection: grazing cones read max range far more often than head-on ones
    at_max = sim.ranges >= R - 0.05
    assert at_max[g == 2].mean() > 5 * at_max[g == 0].mean()
    # every cone in the corridor meets a wall within range
    assert np.isnan(sim.incidence).mean() < 0.01
    with pytest.raises(ValueError, match="sweeps"):
        draw_sweeps(sim, 0)


def test_ring_loglik_equals_per_pose_sum(sim):
    ring = sim.ring
    model = SonarRingModel(sim.grid, ring.poses, ring.opening, sim.model, alpha=0.5, subsample=3)
    i = 25
    rng = np.random.default_rng(3)
    poses = sim.poses[i] + rng.normal(0.0, [0.2, 0.2, 0.1], (40, 3))
    ll = model.loglik(poses, sim.ranges[i], ring.angles)
    assert ll.shape == (40,) and np.isfinite(ll).all()
    ref = np.empty(40)
    for n in range(40):
        c, phi = sonar_expected(sim.world, poses[n:n + 1], ring)
        ref[n] = 0.5 * sim.model.logpdf(sim.ranges[i, ::3], c[0, ::3], phi[0, ::3]).sum()
    np.testing.assert_allclose(ll, ref, rtol=1e-12)
    # any subset of the ring, in any order: the angles name the sonars
    sub = [5, 0, 11]
    one = SonarRingModel(sim.grid, ring.poses, ring.opening, sim.model)
    c, phi = sonar_expected(sim.world, poses[:3], ring)
    np.testing.assert_allclose(one.loglik(poses[:3], sim.ranges[i, sub], ring.angles[sub]),
                               sim.model.logpdf(sim.ranges[i, sub], c[:, sub], phi[:, sub]).sum(1))


def test_ring_loglik_peaks_near_the_true_pose(sim):
    ring = sim.ring
    model = SonarRingModel(sim.grid, ring.poses, ring.opening, sim.model)
    rng = np.random.default_rng(0)
    wins = 0
    for i in range(0, len(sim.poses), 20):
        off = sim.poses[i] + rng.normal(0.0, [0.3, 0.3, 0.15], (20, 3))
        ll = model.loglik(np.vstack([sim.poses[i], off]), sim.ranges[i], ring.angles)
        wins += ll[0] > np.median(ll[1:])
    assert wins >= 0.9 * len(range(0, len(sim.poses), 20))


def test_ring_model_bad_inputs(sim):
    ring = sim.ring
    m = SonarRingModel(sim.grid, ring.poses, ring.opening, sim.model)
    p = sim.poses[:2]
    with pytest.raises(ValueError, match="angles"):
        m.loglik(p, sim.ranges[0, :2], np.array([0.0, 0.1]))
    with pytest.raises(ValueError, match="mismatched lengths"):
        m.loglik(p, sim.ranges[0], ring.angles[:3])
    with pytest.raises(ValueError, match="exceeds range_max"):
        m.loglik(p, np.full(16, 7.0), ring.angles)
    with pytest.raises(ValueError, match="poses"):
        m.loglik(p[:, :2], sim.ranges[0], ring.angles)
    with pytest.raises(ValueError, match="alpha"):
        SonarRingModel(sim.grid, ring.poses, ring.opening, sim.model, alpha=0.0)
    with pytest.raises(ValueError, match="subsample"):
        SonarRingModel(sim.grid, ring.poses, ring.opening, sim.model, subsample=0)
    with pytest.raises(ValueError, match="sonar_poses"):
        SonarRingModel(sim.grid, ring.poses[:, :2], ring.opening, sim.model)
    with pytest.raises(ValueError, match="opening"):
        sonar_ring(opening=np.pi)
    with pytest.raises(ValueError, match="n:"):
        sonar_ring(n=0)
    assert incidence_groups(np.radians(45.0), np.radians(SONAR_EDGES_DEG)) == 2


def test_mcl_with_the_sonar_ring_alone_stays_localized():
    from slam.datasets.simulated import dead_reckoning
    from slam.localize import MCL, FreeSpace, MCLConfig, ParticleCount, Scan, run_mcl
    run = simulate_sonar(5, laps=0.4)  # 122 sweeps, a corner; dead reckoning drifts ~0.8 m
    ring, w = run.ring, run.world
    lik = SonarRingModel(run.grid, ring.poses, ring.opening, run.model)
    cfg = MCLConfig(count=ParticleCount(min_particles=100, max_particles=300), seed=0, progress=False)
    mcl = MCL(lik, FreeSpace(~w.occupied, w.resolution, w.origin), cfg)
    odo = dead_reckoning(run.poses[0], run.odometry)
    scans = [Scan(str(i), run.ranges[i], ring.angles) for i in range(len(run.poses))]
    res = run_mcl(mcl, scans, odo, start=run.poses[0])
    err = np.hypot(*(res.poses[:, :2] - run.poses[:, :2]).T)
    dr = np.hypot(*(odo[:, :2] - run.poses[:, :2]).T)
    rmse = np.sqrt(np.mean(err ** 2))
    assert rmse < 0.1 and err.max() < 0.35 and err[-1] < 0.1
    assert np.sqrt(np.mean(dr ** 2)) > 3 * rmse  # the sonar ring, not the odometry, keeps it there
