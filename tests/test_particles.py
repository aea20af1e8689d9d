"""Batch scan likelihoods over many poses (factors/particles.py) against the single-pose models."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import integrate

from factors.beam import BeamMixture, scan_loglik
from factors.fields import DistanceField, EndPointModel, LikelihoodFieldModel
from factors.particles import BeamModelBatch, LikelihoodFieldBatch
from factors.raycast import ExpectedRangeTable, expected_ranges
from slam.datasets.simulated import room_world, simulate_laser


@pytest.fixture(scope="module")
def world():
    w = room_world(0)
    sim = simulate_laser(0, w, n_beams=61, range_max=10.0, laps=0.1)
    return w, sim


def _poses(sim, n, seed=0, spread=0.3):
    rng = np.random.default_rng(seed)
    p = sim.poses[2] + rng.normal(0, spread, (n, 3))
    p[:5, :2] = [[-3.0, -3.0], [50.0, 1.0], [0.01, 0.01], [19.99, 13.99], [10.0, -0.5]]  # off / on the edge
    return p


@pytest.mark.parametrize("subsample,alpha,offset", [(1, 1.0, None), (3, 0.2, (0.1, -0.05, 0.02))])
def test_likelihood_field_batch_equals_single_pose(world, subsample, alpha, offset):
    w, sim = world
    f = DistanceField(w.occupied, w.resolution, w.origin, max_dist=1.5)
    m = EndPointModel(sigma_hit=0.07, z_hit=0.85, z_rand=0.15, max_dist=1.5, range_max=10.0)
    batch = LikelihoodFieldBatch(f, m, subsample=subsample, alpha=alpha, sensor_offset=offset, chunk=500)
    single = LikelihoodFieldModel(f, m)
    P = _poses(sim, 300)
    r, a = sim.ranges[2].copy(), sim.angles
    r[[3, 17, 40]] = 10.0             # max-range beams are skipped by both
    ref = [single.scan_loglik(p, r, a, subsample=subsample, alpha=alpha,
                              sensor_offset=offset or (0.0, 0.0, 0.0)) for p in P]
    np.testing.assert_allclose(batch.loglik(P, r, a), ref, rtol=1e-12, atol=1e-9)


def test_likelihood_field_batch_per_beam_is_the_end_point_density(world):
    """One beam: the batch score is log p(d) of EndPointModel at the field distance d, and that
    density of d integrates to z_hit + z_rand over [0, max_dist] (z_max is the max-range mass)."""
    w, sim = world
    f = DistanceField(w.occupied, w.resolution, w.origin, max_dist=1.0)
    m = EndPointModel(sigma_hit=0.1, z_hit=0.7, z_rand=0.25, z_max=0.05, max_dist=1.0, range_max=10.0)
    batch = LikelihoodFieldBatch(f, m)
    P = _poses(sim, 50, seed=1)
    z, a = np.array([1.7]), np.array([0.3])
    d = f.interpolate(np.c_[P[:, 0] + 1.7 * np.cos(P[:, 2] + 0.3), P[:, 1] + 1.7 * np.sin(P[:, 2] + 0.3)])[0]
    np.testing.assert_allclose(batch.loglik(P, z, a), m.logpdf(d), rtol=1e-12)
    mass, _ = integrate.quad(lambda x: float(np.exp(m.logpdf(np.array([x]))[0])), 0.0, 1.0, points=[0.1, 0.3])
    assert mass == pytest.approx(0.95, abs=1e-9)


def test_beam_batch_equals_single_pose_raycast_and_table(world):
    w, sim = world
    bm = BeamMixture(0.8, 0.1, 0.05, 0.05, sigma_hit=0.05, lambda_short=0.5, range_max=10.0)
    P = _poses(sim, 120, seed=2)
    r, a = sim.ranges[2], sim.angles
    batch = BeamModelBatch(bm, w, subsample=4, alpha=0.5, chunk=200)
    z_exp = expected_ranges(w, P, a, 10.0)
    ref = [scan_loglik(bm, r, z_exp[i], subsample=4, alpha=0.5) for i in range(len(P))]
    np.testing.assert_allclose(batch.loglik(P, r, a), ref, rtol=1e-12)
    # a precomputed expected-range table (nearest free cell / theta bin) on a small map
    occ = w.occupied[:80, :120]
    table = ExpectedRangeTable((occ, w.resolution, w.origin), 10.0, n_theta=72, progress=False)
    tb = BeamModelBatch(bm, table=table, subsample=2)
    Q = np.c_[np.random.default_rng(3).uniform(0.5, 5.5, (40, 2)), np.random.default_rng(4).uniform(-3, 3, 40)]
    zt = table.expected_ranges(Q, a[::2])
    np.testing.assert_allclose(tb.loglik(Q, r, a), [scan_loglik(bm, r[::2], zt[i]) for i in range(40)], rtol=1e-12)


def test_beam_batch_one_beam_integrates_to_one(world):
    w, sim = world
    bm = BeamMixture(0.7, 0.15, 0.05, 0.1, sigma_hit=0.1, lambda_short=0.8, range_max=10.0)
    batch = BeamModelBatch(bm, w)
    pose = sim.poses[2][None]
    a = np.array([0.4])
    z_star = float(expected_ranges(w, pose, a, 10.0)[0, 0])
    f = lambda z: float(np.exp(batch.loglik(pose, np.array([z]), a)[0]))
    mass = sum(integrate.quad(f, lo, hi, limit=200)[0] for lo, hi in
               [(0, z_star), (z_star, 10.0 - bm.max_width), (10.0 - bm.max_width, 10.0)])
    assert mass == pytest.approx(1.0, abs=1e-6)


def test_many_poses_in_chunks(world):
    w, sim = world
    f = DistanceField(w.occupied, w.resolution, w.origin, max_dist=2.0)
    m = EndPointModel(sigma_hit=0.1, z_hit=0.8, z_rand=0.2, max_dist=2.0, range_max=10.0)
    P = _poses(sim, 100_000, seed=5, spread=2.0)
    r, a = sim.ranges[2][::6], sim.angles[::6]
    full = LikelihoodFieldBatch(f, m).loglik(P, r, a)
    small = LikelihoodFieldBatch(f, m, chunk=1000).loglik(P, r, a)
    assert full.shape == (100_000,) and np.isfinite(full).all()
    np.testing.assert_allclose(full, small, rtol=1e-12)


def test_bad_input_is_named(world):
    w, sim = world
    f = DistanceField(w.occupied, w.resolution, w.origin, max_dist=2.0)
    m = EndPointModel(sigma_hit=0.1, z_hit=0.8, z_rand=0.2, max_dist=2.0, range_max=10.0)
    with pytest.raises(ValueError, match="alpha"):
        LikelihoodFieldBatch(f, m, alpha=1.5)
    with pytest.raises(ValueError, match="subsample"):
        LikelihoodFieldBatch(f, m, subsample=0)
    batch = LikelihoodFieldBatch(f, m)
    with pytest.raises(ValueError, match="poses"):
        batch.loglik(np.zeros((4, 2)), sim.ranges[0], sim.angles)
    with pytest.raises(ValueError, match="poses"):
        batch.loglik(np.full((4, 3), np.nan), sim.ranges[0], sim.angles)
    with pytest.raises(ValueError, match="angles"):
        batch.loglik(np.zeros((4, 3)), sim.ranges[0], sim.angles[:-1])
    bm = BeamMixture(0.8, 0.1, 0.05, 0.05, sigma_hit=0.05, lambda_short=0.5, range_max=10.0)
    with pytest.raises(ValueError, match="range_max"):
        BeamModelBatch(bm, w).loglik(np.zeros((2, 3)), np.full(3, 11.0), np.zeros(3))
    with pytest.raises(ValueError, match="grid / table"):
        BeamModelBatch(bm)
