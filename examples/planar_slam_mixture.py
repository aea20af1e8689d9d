"""Planar SLAM with outliers: gtsam's BearingRangeFactor2D + a Gaussian-uniform mixture noise.

The graph is gtsam's PlanarSLAMExample made bigger: a robot drives a square loop, sees 12
landmarks with range/bearing, and 15 % of the readings are garbage (uniform over the sensor's
range and field of view).  The same graph is solved twice with Levenberg-Marquardt:
  - plain Gaussian noise  noiseModel.Diagonal.Sigmas([sigma_bearing, sigma_range]);
  - factors.noise.GaussianUniform: p(r) = w N(r; 0, S) + (1 - w) u  (Thrun et al. table 6.3
    applied to the landmark residual), as a gtsam Robust model on the SAME built-in factor.

    python examples/planar_slam_mixture.py [--plot out.png]
"""
import argparse

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

from factors.noise import GaussianUniform

parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
parser.add_argument("--plot", help="save the two solutions to this PNG")
parser.add_argument("--seed", type=int, default=1)
args = parser.parse_args()
rng = np.random.default_rng(args.seed)

# --- ground truth: 40 poses on a 10 m square, 12 landmarks around it
corners = np.array([[0, 0], [10, 0], [10, 10], [0, 10]], float)
poses = [gtsam.Pose2(*(corners[k] + t * (corners[(k + 1) % 4] - corners[k])), np.pi / 2 * k)
         for k in range(4) for t in np.arange(10) / 10]
landmarks = rng.uniform(-3, 13, (12, 2))
SIGMA_B, SIGMA_R, RANGE_MAX, P_OUTLIER = np.radians(2.0), 0.10, 8.0, 0.15

graph = gtsam.NonlinearFactorGraph()
graph.add(gtsam.PriorFactorPose2(X(0), poses[0], gtsam.noiseModel.Diagonal.Sigmas([0.01, 0.01, 0.005])))
odom_noise = gtsam.noiseModel.Diagonal.Sigmas([0.05, 0.05, np.radians(1.0)])
initial = gtsam.Values()
initial.insert(X(0), poses[0])
for i in range(1, len(poses)):  # noisy odometry; the initial estimate is dead reckoning
    d = poses[i - 1].between(poses[i]).retract(rng.normal(0, [0.05, 0.05, np.radians(1.0)]))
    graph.add(gtsam.BetweenFactorPose2(X(i - 1), X(i), d, odom_noise))
    initial.insert(X(i), initial.atPose2(X(i - 1)).compose(d))

# --- range/bearing readings; a fraction replaced by uniform garbage
readings, is_outlier = [], []  # (pose index, landmark index, bearing, range)
for i, p in enumerate(poses):
    for j, lm in enumerate(landmarks):
        b, r = p.bearing(lm).theta(), p.range(lm)
        if r > RANGE_MAX:
            continue
        is_outlier.append(rng.random() < P_OUTLIER)
        if is_outlier[-1]:
            b, r = rng.uniform(-np.pi, np.pi), rng.uniform(0, RANGE_MAX)
        else:
            b, r = b + rng.normal(0, SIGMA_B), r + rng.normal(0, SIGMA_R)
        readings.append((i, j, b, r))
print(f"{len(poses)} poses, {len(landmarks)} landmarks, {len(readings)} readings, {sum(is_outlier)} outliers")

gaussian = gtsam.noiseModel.Diagonal.Sigmas([SIGMA_B, SIGMA_R])
mixture = GaussianUniform([SIGMA_B, SIGMA_R], w_inlier=1 - P_OUTLIER,
                          outlier_density=1.0 / (2 * np.pi * RANGE_MAX)).model()


def solve(noise, readings):
    g, v = gtsam.NonlinearFactorGraph(graph), gtsam.Values(initial)
    for i, j, b, r in readings:
        g.add(gtsam.BearingRangeFactor2D(X(i), L(j), gtsam.Rot2(b), r, noise))
    for j in sorted({j for _, j, _, _ in readings}):  # median of all sightings from odometry poses
        seen = [initial.atPose2(X(i)).transformFrom(gtsam.Point2(r * np.cos(b), r * np.sin(b)))
                for i, jj, b, r in readings if jj == j]
        v.insert(L(j), np.median(seen, axis=0))
    result = gtsam.LevenbergMarquardtOptimizer(g, v, gtsam.LevenbergMarquardtParams()).optimize()
    err = [np.linalg.norm(result.atPoint2(L(j)) - landmarks[j]) for j in {m[1] for m in readings}]
    return result, err


results = {}
inliers = [m for m, out in zip(readings, is_outlier) if not out]
for name, noise, used in [("gaussian", gaussian, readings), ("mixture", mixture, readings),
                          ("oracle", gaussian, inliers)]:  # oracle: Gaussian, outliers removed
    results[name], err = solve(noise, used)
    print(f"{name:9s} landmark error: mean {np.mean(err):.3f} m, max {np.max(err):.3f} m")

if args.plot:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot(*landmarks.T, "k*", ms=12, label="true landmarks")
    for name, c in [("gaussian", "tab:red"), ("mixture", "tab:blue")]:
        ax.plot(*gtsam.utilities.extractPose2(results[name])[:, :2].T, "-", color=c, label=name)
        ax.plot(*gtsam.utilities.extractPoint2(results[name]).T, "o", color=c, mfc="none")
    ax.set_aspect("equal"), ax.legend(fontsize=8)
    fig.savefig(args.plot, dpi=100)
    print(f"plot: {args.plot}")
