"""gtsam's own practice on the Plaza logs (RangeISAMExample_plaza2), the peer of slam.landmarks.

``gtsam_plaza_practice(log, seed=0, sigma_r=100.0, tukey=15.0, batch=False)
    -> (times, poses, landmarks, seconds)``.
"""
from __future__ import annotations

import time

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L

from slam.datasets.landmark_log import LandmarkLog


def gtsam_plaza_practice(log: LandmarkLog, seed: int = 0, sigma_r: float = 100.0, tukey: float = 15.0,
                         batch: bool = False) -> tuple[np.ndarray, np.ndarray, dict[int, np.ndarray], float]:
    """gtsam's RangeISAMExample_plaza2 practice on a Plaza log: one pose per DR row, each range on the
    first pose whose time >= the range time, RangeFactor sigma 100 m in Tukey(15), odometry sigmas
    (0.05, 0.01, 0.1), prior (1, 1, pi) on the start pose, landmarks started at N(0, 100^2) with a
    loose (1000 m) prior, LM on the first 150 ranges, then iSAM2 every 25 ranges.
    ``batch``: the same graph and start solved by one LM over everything (used where iSAM2 stops on
    an indeterminate system, as on Plaza 1 when a beacon is first heard after the initial batch).
    Returns (times, poses, landmarks, seconds)."""
    t0 = time.perf_counter()
    dr_t, dr = log.extra["dr_times"], log.extra["dr_steps"]
    r_t = log.times[log.meas_pose]
    order = np.argsort(r_t, kind="stable")
    r_t, r_id, r_z = r_t[order], log.meas_landmark[order], log.meas_range[order]
    rng = np.random.default_rng(seed)
    NM = gtsam.noiseModel
    prior = NM.Diagonal.Sigmas(np.array([1.0, 1.0, np.pi]))
    odo = NM.Diagonal.Sigmas(np.array([0.05, 0.01, 0.1]))
    rnoise = NM.Robust.Create(NM.mEstimator.Tukey.Create(tukey), NM.Isotropic.Sigma(1, sigma_r))
    loose = NM.Isotropic.Sigma(2, 1000.0)
    isam = gtsam.ISAM2()
    pose0 = gtsam.Pose2(*log.start)
    new_f = gtsam.NonlinearFactorGraph()
    new_f.add(gtsam.PriorFactorPose2(0, pose0, prior))
    init = gtsam.Values()
    init.insert(0, pose0)
    seen: set[int] = set()
    last = pose0
    k, count, started = 0, 0, False
    K = len(r_t)
    for i, (t, (d, dh)) in enumerate(zip(dr_t, dr), 1):
        od = gtsam.Pose2(d, 0.0, dh)
        new_f.add(gtsam.BetweenFactorPose2(i - 1, i, od, odo))
        last = last.compose(od)
        init.insert(i, last)
        while k < K and t >= r_t[k]:
            j = int(r_id[k])
            new_f.add(gtsam.RangeFactor2D(i, L(j), float(r_z[k]), rnoise))
            if j not in seen:
                init.insert(L(j), gtsam.Point2(*rng.normal(0.0, 100.0, 2)))
                new_f.add(gtsam.PriorFactorPoint2(L(j), gtsam.Point2(0, 0), loose))
                seen.add(j)
            k += 1
            count += 1
        if not batch and k > 150 and count > 25:
            if not started:
                init = gtsam.LevenbergMarquardtOptimizer(new_f, init).optimize()
                started = True
            isam.update(new_f, init)
            last = isam.calculateEstimate().atPose2(i)
            new_f = gtsam.NonlinearFactorGraph()
            init = gtsam.Values()
            count = 0
    if batch:
        est = gtsam.LevenbergMarquardtOptimizer(new_f, init).optimize()
    else:
        if new_f.size():
            isam.update(new_f, init)
        est = isam.calculateEstimate()
    n = len(dr) + 1
    poses = np.array([[est.atPose2(i).x(), est.atPose2(i).y(), est.atPose2(i).theta()] for i in range(n)])
    times = np.concatenate([[log.times[0]], dr_t])
    lms = {j: np.asarray(est.atPoint2(L(j))) for j in seen}
    return times, poses, lms, time.perf_counter() - t0
