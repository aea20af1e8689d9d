"""FrontEndConfig.span_odometry: an odometry heading factor over a span of keyframes (SpanOdometry,
LaserSLAM.add_span_factor) against a front end whose heading drifts slowly (fr-clinic's corridor)."""
import math

import gtsam
import numpy as np
import pytest

from slam.frontend2d import FrontEndConfig, SpanOdometry
from slam.laser2d import X, LaserConfig, LaserSLAM, _pose2
from slam.se2 import compose

STEP = 0.5                       # m a keyframe
MATCH_SD = (0.03, 0.03, math.radians(0.35))   # the chain's claimed step sigma (the log's tempered heading sd)


def _chain(odo_sd_deg: float, seed: int = 0, n: int = 240, drift_from: int = 120, drift_deg: float = 0.07):
    """A LaserSLAM whose keyframe chain is matched with a heading bias of ``drift_deg`` a step from
    keyframe ``drift_from`` on (0.15 deg of noise a step: over 32 steps front end and odometry disagree by ~0.8 deg, as on fr-clinic), the robot going straight; the
    odometry's heading is a random walk of ``odo_sd_deg`` a step. Span factors added as the
    keyframes come, smoothed when due. Returns (slam, true final heading error of the chain alone)."""
    rng = np.random.default_rng(seed)
    sl = LaserSLAM(LaserConfig(progress=False, front_end=FrontEndConfig(span_odometry=True)))
    odo = np.zeros((n, 3))
    for i in range(1, n):
        odo[i] = compose(odo[i - 1], np.array([STEP, 0.0, math.radians(rng.normal(0, odo_sd_deg))]))[0]
    sl._odo = odo
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.array(MATCH_SD))
    pose = np.zeros(3)
    for k in range(n):
        if k:
            bias = drift_deg if k >= drift_from else 0.0
            rel = np.array([STEP, 0.0, math.radians(-bias + rng.normal(0, 0.15))])
            pose = compose(sl.kf_pose[-1], rel)[0]      # the front end goes on from the smoothed estimate
            sl.match_rel.append(rel)
            sl.graph.add(gtsam.BetweenFactorPose2(X(k - 1), X(k), _pose2(rel), noise))
        else:
            sl.graph.add(gtsam.PriorFactorPose2(X(0), _pose2(pose), gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)))
        sl.kf_scan.append(k)
        sl.kf_pose.append(pose.copy())
        sl.values.insert(X(k), _pose2(pose))
        sl.add_span_factor(k)
        sl.smooth_if_due(k)
    return sl, sum(r[2] for r in sl.match_rel) - odo[-1][2]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_span_factor_pulls_a_slow_heading_drift_back(seed):
    sl, err0 = _chain(odo_sd_deg=0.02, seed=seed)
    assert math.degrees(err0) < -7.0                      # 0.07 deg x 119 steps, the front end alone
    assert sl.stats["span_factors"] >= 10
    assert sl.stats["optimise_calls"] >= 10               # smoothed as the factors come, not only at the end
    err_mid = sl.kf_pose[-1][2] - sl._odo[-1][2]          # before any final smoothing
    assert abs(err_mid) < 0.6 * abs(err0)                 # seeds 0-2: 0.31, 0.31, 0.54
    sl.smooth(final=True)
    err = sl.kf_pose[-1][2] - sl._odo[-1][2]
    assert abs(err) < 0.6 * abs(err0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_span_factor_does_not_pull_where_the_odometry_is_noisier_than_the_drift(seed):
    sl, _ = _chain(odo_sd_deg=1.0, seed=seed)
    sl.smooth(final=True)
    # learned: the odometry's random walk over 12 steps (seeds 0-2: 3.4, 2.0, 1.6 deg; 0.5 with good odometry)
    assert sl.span_odometry.fitted.sigma[0] > math.radians(1.5)
    chain_err = sl.kf_pose[-1][2] - sum(r[2] for r in sl.match_rel)  # moved off the front end's chain:
    assert abs(chain_err) < 0.3 * math.radians(0.07 * 120)          # 0.5, 2.4, 0.5 deg (5.4-6.2 with good odometry)


def test_span_odometry_fit_and_schedule():
    so = SpanOdometry(12, fit_after=50)
    assert so.model is None and not so.due(12)
    rng = np.random.default_rng(1)
    sd = math.radians(0.8)
    for _ in range(200):
        so.add(np.array([5.0, 0.0, 0.0]), np.array([5.0 + rng.normal(0, 0.05), 0.0, rng.normal(0, sd)]))
        so.fit_if_due()
    assert so.fitted.sigma[0] == pytest.approx(sd, rel=0.25)
    m = so.model
    assert m.sigma[0] == m.sigma[1] == SpanOdometry.FREE and m.sigma[2] == so.fitted.sigma[0]
    assert so.due(24) and not so.due(25) and not SpanOdometry(12).due(24)
    with pytest.raises(ValueError):
        SpanOdometry(0)


def test_span_odometry_is_off_by_default():
    assert LaserSLAM(LaserConfig(progress=False)).span_odometry is None
    on = LaserSLAM(LaserConfig(progress=False, front_end=FrontEndConfig(span_odometry=True)))
    assert on.span_odometry.span == FrontEndConfig().local_keyframes
    assert LaserSLAM(LaserConfig(progress=False, front_end=FrontEndConfig(span_odometry=True,
                                                                          span_keyframes=5))).span_odometry.span == 5
