"""Range-only SLAM in your own gtsam.ISAM2 loop: RangeFactor2D + a Gaussian-uniform mixture.

A robot with odometry measures ranges to 4 beacons at unknown positions (like gtsam's
RangeISAMExample_plaza2); 20 % of the ranges are garbage (multipath: uniform on [0, 30] m).
Each beacon enters the graph once trilateration (factors.triangulate.trilaterate) from the
buffered ranges is well conditioned (RANSAC over triples against the outliers).
The same loop runs with plain Gaussian noise and with factors.noise.GaussianUniform.

    python examples/isam2_range_only.py [--plot out.png]
"""
import argparse

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

from factors.noise import GaussianUniform
from factors.triangulate import DegenerateGeometryError, trilaterate

parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
parser.add_argument("--plot", help="save the trajectories to this PNG")
parser.add_argument("--seed", type=int, default=0)
args = parser.parse_args()
rng = np.random.default_rng(args.seed)

N, SIGMA_R, RANGE_MAX, P_OUT = 300, 0.05, 30.0, 0.2
t = np.linspace(0, 2 * np.pi, N)  # a figure-eight, 20 m wide
xy = np.column_stack([10 * np.sin(t), 5 * np.sin(2 * t)])
heading = np.arctan2(np.gradient(xy[:, 1]), np.gradient(xy[:, 0]))
truth = [gtsam.Pose2(x, y, th) for (x, y), th in zip(xy, heading)]
beacons = np.array([[-12.0, 8.0], [12.0, 8.0], [12.0, -8.0], [-4.0, -9.0]])
odo_sigma = np.array([0.02, 0.01, np.radians(0.5)])
odometry = [truth[i].between(truth[i + 1]).retract(rng.normal(0, odo_sigma)) for i in range(N - 1)]
ranges = np.linalg.norm(xy[:, None] - beacons[None], axis=2) + rng.normal(0, SIGMA_R, (N, 4))
outlier = rng.random((N, 4)) < P_OUT
ranges[outlier] = rng.uniform(0, RANGE_MAX, outlier.sum())


def initial_beacon(buffer, estimate, rng, tol=0.3):
    """RANSAC over triples of buffered (pose index, range), then trilateration on the inliers."""
    if len(buffer) < 20:
        return None
    pts = np.array([estimate.atPose2(X(i)).translation() for i, _ in buffer])
    d = np.array([r for _, r in buffer])
    best = np.zeros(len(d), bool)
    for _ in range(50):
        try:
            s = rng.choice(len(d), 3, replace=False)  # minimal sample: the linear solve is exact
            p = trilaterate(pts[s], d[s], refine=False).point
        except DegenerateGeometryError:
            continue
        inliers = np.abs(np.linalg.norm(pts - p, axis=1) - d) < tol
        best = inliers if inliers.sum() > best.sum() else best
    if best.sum() < 0.7 * len(d):
        return None
    tri = trilaterate(pts[best], d[best])
    return tri.point if tri.gdop < 2 else None


def run(noise):
    params = gtsam.ISAM2Params()
    params.setOptimizationParams(gtsam.ISAM2DoglegParams())  # Gauss-Newton steps can diverge
    isam = gtsam.ISAM2(params)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(gtsam.PriorFactorPose2(X(0), truth[0], gtsam.noiseModel.Isotropic.Sigma(3, 1e-3)))
    values.insert(X(0), truth[0])
    buffers, known = {j: [] for j in range(4)}, set()
    odo_noise = gtsam.noiseModel.Diagonal.Sigmas(odo_sigma)
    ransac = np.random.default_rng(args.seed)
    for i in range(N):
        if i > 0:
            graph.add(gtsam.BetweenFactorPose2(X(i - 1), X(i), odometry[i - 1], odo_noise))
            values.insert(X(i), isam.calculateEstimatePose2(X(i - 1)).compose(odometry[i - 1]))
        for j in range(4):
            if j in known:
                graph.add(gtsam.RangeFactor2D(X(i), L(j), ranges[i, j], noise))
            else:
                buffers[j].append((i, ranges[i, j]))
        isam.update(graph, values)
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        for j in set(range(4)) - known:  # try to initialise the still unknown beacons
            if len(buffers[j]) % 10 or (p := initial_beacon(buffers[j], isam.calculateEstimate(),
                                                             ransac)) is None:
                continue
            known.add(j)
            values.insert(L(j), p)
            for k, d in buffers[j]:
                graph.add(gtsam.RangeFactor2D(X(k), L(j), d, noise))
    isam.update(graph, values)
    result = isam.calculateEstimate()
    lm_err = [np.linalg.norm(result.atPoint2(L(j)) - beacons[j]) for j in sorted(known)]
    pos_err = [np.linalg.norm(result.atPose2(X(i)).translation() - xy[i]) for i in range(N)]
    return result, lm_err, pos_err, known


dead_reckoning = [truth[0]]
for o in odometry:
    dead_reckoning.append(dead_reckoning[-1].compose(o))
dr_err = np.linalg.norm([p.translation() for p in dead_reckoning] - xy, axis=1)
print(f"{N} poses, 4 beacons, {ranges.size} ranges, {outlier.sum()} outliers; "
      f"odometry-only RMSE {np.sqrt(np.mean(dr_err ** 2)):.3f} m")
results = {}
for name, noise in [("gaussian", gtsam.noiseModel.Isotropic.Sigma(1, SIGMA_R)),
                    ("mixture", GaussianUniform(SIGMA_R, 1 - P_OUT, 1 / RANGE_MAX, dim=1).model())]:
    results[name], lm_err, pos_err, known = run(noise)
    print(f"{name:8s} beacons initialised {len(known)}/4, beacon error mean {np.mean(lm_err):.3f} m, "
          f"trajectory RMSE {np.sqrt(np.mean(np.square(pos_err))):.3f} m")

if args.plot:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 5))
    ax.plot(*xy.T, "k-", label="truth"), ax.plot(*beacons.T, "k*", ms=12)
    for name, c in [("gaussian", "tab:red"), ("mixture", "tab:blue")]:
        ax.plot(*gtsam.utilities.extractPose2(results[name])[:, :2].T, color=c, label=name)
        ax.plot(*gtsam.utilities.extractPoint2(results[name]).T, "o", color=c, mfc="none")
    ax.set_aspect("equal"), ax.legend()
    fig.savefig(args.plot, dpi=100)
    print(f"plot: {args.plot}")
