"""Diagnosis: the tuned MR.CLAM bearing sigma (0.003-0.007 rad) against the ~0.018 rad residual
spread at Vicon. Not a pipeline: Vicon is read only to score (part 3).

    .venv/bin/python benchmarks/mrclam_bearing_noise.py [--robot 4] [--vicon-robots 1,4]

1. selftune's posterior term J Sigma J^T (slam.selftune.residual_variances, 32 and 2000 draws)
   against exact gtsam.Marginals (jointMarginalCovariance of the factor's keys) at 40 readings of
   each component, at the final mixture-adaptive range-bearing estimate of ``--robot``;
2. the EM fixed-point factors c^2 = mean(u^2 + J_w Sigma J_w^T) of every factor kind there, in
   whitened units (1 = the noise model agrees with the residuals plus the estimate's variance;
   odometry per dimension x, y, heading);
3. bearing residuals at the Vicon poses and landmarks: spread (1.4826 median |r|), per-landmark
   bias sd, lag-1 autocorrelation along each landmark's readings, and the white part (spread of
   successive differences / sqrt 2).
"""
from __future__ import annotations

import argparse
import os

import gtsam
import numpy as np
from scipy.sparse.linalg import splu

from slam import landmarks as lmmod
from slam.datasets.registry import load_dataset
from slam.landmark_report import evaluate
from slam.selftune import _whitened_jacobian, residual_variances


def final_estimate(robot: int) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, object]:
    """The final graph and estimate of mixture-adaptive range-bearing on MR.CLAM 7 robot N."""
    log = load_dataset("mrclam7", robot=robot)
    slam_ = lmmod.LandmarkSLAM(log, lmmod.suggested_config(log, sensor="range-bearing", noise="mixture-adaptive"))
    cap = {}
    orig = slam_._final_smoothing

    def keep(walk):
        out = orig(walk)
        cap["g"], cap["v"] = out[0], out[1]
        return out

    slam_._final_smoothing = keep
    res = slam_.run()
    print(f"robot {robot}: aligned path {evaluate(log, res)['ate_rmse_aligned_m']:.3f} m, tuned {slam_.tuned}, "
          f"odometry rate {slam_.params.odometry_rate.tolist()}")
    return cap["g"], cap["v"], slam_


def sampled_vs_exact(g: gtsam.NonlinearFactorGraph, v: gtsam.Values) -> None:
    gb = [i for i in range(g.size()) if isinstance(g.at(i), gtsam.BearingFactor2D)]
    gr = [i for i in range(g.size()) if isinstance(g.at(i), gtsam.RangeFactor2D)]
    few = residual_variances(g, [gb, gr], v, samples=32)
    many = residual_variances(g, [gb, gr], v, samples=2000, seed=1)
    marg = gtsam.Marginals(g, v)
    print("| component | readings | median exact J Sigma J^T | sampled / exact, 32 draws | sampled / exact, 2000 draws |")
    print("|---|---|---|---|---|")
    for name, idx, a, b in (("bearing", gb, few[0], many[0]), ("range", gr, few[1], many[1])):
        pick = np.linspace(0, len(idx) - 1, 40).astype(int)
        ex = []
        for k in pick:
            f = g.at(idx[k]).cloneWithNewNoiseModel(gtsam.noiseModel.Unit.Create(1)).linearize(v)
            J, _ = f.jacobian()
            S = marg.jointMarginalCovariance(gtsam.KeyVector(list(f.keys()))).fullMatrix()
            ex.append(float((J @ S @ J.T)[0, 0]))
        ex = np.array(ex)
        r1, r2 = a[pick, 0] / ex, b[pick, 0] / ex
        print(f"| {name} | {len(idx)} | {np.median(ex):.3g} | {r1.mean():.3f} +- {r1.std():.3f} | {r2.mean():.3f} +- {r2.std():.3f} |")


def em_factors(g: gtsam.NonlinearFactorGraph, v: gtsam.Values, samples: int = 64) -> None:
    A, off, dims = _whitened_jacobian(g, v)
    lu = splu((A.T @ A).tocsc())
    dx = lu.solve(np.asarray(A.T @ np.random.default_rng(0).standard_normal((A.shape[0], samples))))
    kinds: dict[str, list] = {}
    for i in range(g.size()):
        f = g.at(i)
        ks = list(f.keys())
        Jw, bw = f.linearize(v).jacobian()
        cols = np.concatenate([np.arange(off[k], off[k] + dims[k]) for k in ks])
        chars = [chr(gtsam.Symbol(k).chr()) for k in ks]
        kind = "odometry" if chars[:2] == ["x", "x"] else type(f).__name__   # calibrated: (x, x, scales)
        kinds.setdefault(kind, []).append((bw ** 2, np.mean((Jw @ dx[cols]) ** 2, axis=1)))
    print("| factors | n | mean u^2 | mean J_w Sigma J_w^T | c^2 (mean) | c^2 (median-based) |")
    print("|---|---|---|---|---|---|")
    for kind, rows in kinds.items():
        u2 = np.array([r[0] for r in rows])
        vw = np.array([r[1] for r in rows])
        if len(rows) < 10:
            continue
        med = (1.4826 * np.median(np.sqrt(u2), axis=0)) ** 2 + np.median(vw, axis=0)
        fmt = lambda a: "(" + ", ".join(f"{x:.2f}" for x in np.atleast_1d(a)) + ")"
        print(f"| {kind} | {len(rows)} | {fmt(u2.mean(0))} | {fmt(vw.mean(0))} | {fmt((u2 + vw).mean(0))} | {fmt(med)} |")


def vicon_bearing_residuals(robot: int) -> None:
    log = load_dataset("mrclam7", robot=robot)
    k = np.nonzero(np.isfinite(log.meas_bearing))[0]
    t = log.times[log.meas_pose[k]]
    gx = np.interp(t, log.gt_times, log.gt_poses[:, 0])
    gy = np.interp(t, log.gt_times, log.gt_poses[:, 1])
    gth = np.interp(t, log.gt_times, np.unwrap(log.gt_poses[:, 2]))
    lm = log.meas_landmark[k].astype(int)
    known = np.array([j in log.gt_landmarks for j in lm])
    L = np.array([log.gt_landmarks[j] if j in log.gt_landmarks else (np.nan, np.nan) for j in lm])
    pred = np.arctan2(L[:, 1] - gy, L[:, 0] - gx) - gth
    r = np.angle(np.exp(1j * (log.meas_bearing[k] - pred)))
    inl = known & (np.abs(r) < 0.1)
    r, lm = r[inl], lm[inl]
    bias = {j: np.median(r[lm == j]) for j in np.unique(lm)}
    ac = [np.corrcoef(x[:-1] - x.mean(), x[1:] - x.mean())[0, 1]
          for x in (r[lm == j] for j in np.unique(lm)) if len(x) > 10]
    white = 1.4826 * np.median(np.abs(np.diff(r))) / np.sqrt(2)
    print(f"| {robot} | {inl.sum()} | {1.4826 * np.median(np.abs(r)):.4f} | {np.std(list(bias.values())):.4f} | "
          f"{np.median(ac):.2f} | {white:.4f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", type=int, default=4)
    ap.add_argument("--vicon-robots", default="1,4")
    a = ap.parse_args()
    print(f"load average at start {os.getloadavg()}")
    g, v, _ = final_estimate(a.robot)
    sampled_vs_exact(g, v)
    print()
    em_factors(g, v)
    print()
    print("| robot | bearings (|r| < 0.1 rad) | spread at Vicon rad | per-landmark bias sd | lag-1 autocorrelation (median) | white part rad |")
    print("|---|---|---|---|---|---|")
    for rb in a.vicon_robots.split(","):
        vicon_bearing_residuals(int(rb))
    print(f"load average at end {os.getloadavg()}")


if __name__ == "__main__":
    main()
