"""The front end's recovery trigger (``FrontEndConfig.recover_keyframes``, ``LocalMap.should_search``).

A rotunda: a round wall 3 m around the laser (the same at every heading) and two pillars that
fix the heading. LM from a prediction 0.4 rad off (MIT CSAIL scan 1156: a 0.70 rad odometry
glitch between 0.3 rad steps) stops at a wrong heading where the round wall's beams still agree
(0.59 of the beams): whether the inlier-fraction trigger (``recover_below``) re-matches depends on
which side of that fraction the threshold sits; searching at every keyframe candidate does not.
"""
from __future__ import annotations

import numpy as np

from factors.noise import GaussianUniform
from factors.scan import ScanToMap, ScoreGrid, refine
from slam.frontend2d import FrontEndConfig, LocalMap

GUESS = np.array([0.0, 0.0, 0.4])                  # the truth is the origin
PRIOR = GaussianUniform(np.array([0.05, 0.05, 0.01]), 0.9, 1.0, dim=3)


def _rotunda(n: int, R: float = 3.0, r: float = 2.0,
             pillars: tuple = ((-0.6, 0.3), (0.5, 0.3))) -> np.ndarray:
    """End points (n, 2) of a 180 deg laser at the origin: a round wall of radius ``R`` around
    it, and flat pillars at distance ``r`` facing it (bearing, angular width in rad)."""
    a = -np.pi / 2 + np.pi * np.arange(n) / (n - 1)
    rng = np.full(n, R)
    for phi, w in pillars:
        on = np.abs(a - phi) < w / 2
        rng[on] = r / np.cos(a[on] - phi)
    return np.c_[rng * np.cos(a), rng * np.sin(a)]


def _local_map(**kw) -> LocalMap:
    lm = LocalMap(FrontEndConfig(**kw))
    lm.rebuild([np.zeros(3)], [_rotunda(1441)], np.zeros(3))
    return lm


def test_lm_from_the_glitched_prediction_stops_at_a_wrong_heading_with_most_beams_agreeing():
    lm = _local_map()
    m = refine(ScanToMap(lm.field, _rotunda(181), lm.residual), GUESS, iterations=15)
    assert abs(m.pose[2]) > 0.3                                     # still 0.34 rad off
    assert 0.55 < m.inlier_fraction < 0.65                          # above recover_below (0.5)


def test_the_inlier_threshold_is_a_cliff_searching_at_keyframe_candidates_is_not():
    pts = _rotunda(181)
    lm = _local_map()
    f = refine(ScanToMap(lm.field, pts, lm.residual), GUESS, iterations=15).inlier_fraction
    out = {}
    for name, kw in (("below edge", dict(recover_below=f - 0.01, recover_keyframes=False)),
                     ("above edge", dict(recover_below=f + 0.01, recover_keyframes=False)),
                     ("keyframes", dict(recover_keyframes=True)),
                     ("keyframes, below edge", dict(recover_below=f - 0.01, recover_keyframes=True))):
        lm = _local_map(**kw)
        out[name], _ = lm.match(pts, GUESS, PRIOR, last_kf=np.array([-0.1, 0.0, 0.0]))
    assert abs(out["below edge"][2]) > 0.3                          # threshold just below: wrong kept
    for name in ("above edge", "keyframes", "keyframes, below edge"):
        assert abs(out[name][2]) < 0.01 and np.hypot(*out[name][:2]) < 0.02, name


def test_should_search_only_at_keyframe_candidates_or_poor_matches():
    lm = _local_map(recover_keyframes=True)
    core = ScanToMap(lm.field, _rotunda(181), lm.residual)
    good = refine(core, np.array([0.01, 0.0, 0.005]))
    assert good.inlier_fraction > 0.9
    near = np.array([-0.1, 0.0, 0.0])                               # 0.1 m behind: no keyframe yet
    assert not lm.should_search(good, good.pose, near, PRIOR)
    assert not lm.should_search(good, good.pose, None, PRIOR)       # no keyframe yet at all
    assert lm.should_search(good, good.pose, np.array([-0.3, 0.0, 0.0]), PRIOR)   # moved kf_distance
    assert lm.should_search(good, GUESS, near, PRIOR)               # the prediction turned kf_angle
    assert not lm.should_search(good, GUESS, near, None)            # no odometry noise fitted yet
    assert not _local_map(recover_keyframes=False).should_search(good, GUESS, near, PRIOR)   # inlier rule only
    lm.match(_rotunda(181), good.pose, PRIOR, last_kf=near)
    assert lm.stats["recoveries"] == 0


def test_no_keyframe_search_before_the_odometry_noise_is_known():
    """Simulated room (``slam.demos``), no loop closing: the likelihood-only search at keyframe
    candidates slid along the walls by up to the window (1.2 m off after 50 scans); the searches
    wait for the odometry noise fit and the path stays within 3 cm of the inlier rule's."""
    from slam.demos import simulated_scans
    from slam.laser2d import LaserConfig, run_laser_slam
    scans, truth = simulated_scans(seed=0, laps=0.34)
    P = {kf: np.asarray(run_laser_slam(scans, LaserConfig(progress=False, loop_closing=False, front_end=FrontEndConfig(
        recover_keyframes=kf))).poses) for kf in (False, True)}
    err = {kf: np.hypot(*(p[:, :2] - truth[:, :2]).T) for kf, p in P.items()}
    assert err[False].max() < 0.2 and err[True].max() < 0.2         # both 0.17 m (odometry: 1.2 m)
    assert np.abs(err[True] - err[False]).max() < 0.05               # the same path to 3 cm


def test_a_search_that_finds_lm_s_own_optimum_leaves_the_pose_unchanged():
    lm = _local_map(recover_keyframes=True)
    pts = _rotunda(181)
    m = refine(ScanToMap(lm.field, pts, lm.residual), np.array([0.01, 0.0, 0.005]), iterations=15)
    pose, _ = lm.match(pts, np.array([0.01, 0.0, 0.005]), PRIOR, last_kf=np.array([-0.3, 0.0, 0.0]))
    assert lm.stats["recoveries"] == 1
    np.testing.assert_array_equal(pose, m.pose)


def test_score_grid_is_the_model_log_density_of_every_cell():
    """Only the cells nearer than the field's clamp are evaluated; the rest hold the floor."""
    lm = _local_map()
    model = lm.coarse.model                                       # the recovery search's model
    g = ScoreGrid(lm.field, model, pad=3)
    full = model.logpdf_and_grad(lm.field.distance.ravel())[0].reshape(lm.field.shape)
    np.testing.assert_array_equal(g.table[4:-4, 4:-4], full)
    assert (g.table[:4] == g.floor).all() and (g.table[:, -4:] == g.floor).all()
    assert g.floor == model.logpdf_and_grad(np.array([lm.field.max_dist]))[0][0]


def test_recover_gate_replaces_lm_only_beyond_the_3_sigma_posterior_gap():
    """``recover_gate``: a keyframe search's optimum replaces LM's only if 2 x (its posterior gap)
    exceeds chi-square(3) at 3 sigma (14.16): an LM pose 6 cm off (gap 4.5 nats) is kept, 8 cm off
    (8.4 nats) replaced; without the gate both are; the rotunda's 0.34 rad error (gap > 30) is
    recovered either way."""
    from slam.frontend2d import k_sigma_gate
    from slam.se2 import logmap, relative_pose
    pts = _rotunda(181)
    for off, kept in ((0.06, True), (0.08, False)):
        g = np.array([off, 0.0, 0.0])
        out = {}
        for gate in (False, True):
            lm = _local_map(recover_keyframes=True, recover_gate=gate)
            core = ScanToMap(lm.field, pts, lm.residual)
            m = refine(core, g, iterations=0)                       # LM stopped at the guess
            out[gate] = lm._recover(core, pts, g, m, PRIOR, skip_basin=True)
        cost = lambda r: r.nll - float(PRIOR.logpdf(logmap(relative_pose(g, r.pose))[0][None])[0])
        gap = cost(m) - cost(out[False])
        assert np.hypot(*out[False].pose[:2]) < 0.01                 # no gate: the optimum
        assert (2 * gap <= k_sigma_gate(3.0)) == kept
        if kept:
            np.testing.assert_array_equal(out[True].pose, g)
        else:
            np.testing.assert_array_equal(out[True].pose, out[False].pose)
    lm = _local_map(recover_keyframes=True, recover_gate=True)
    pose, _ = lm.match(pts, GUESS, PRIOR, last_kf=np.array([-0.1, 0.0, 0.0]))
    assert abs(pose[2]) < 0.01
