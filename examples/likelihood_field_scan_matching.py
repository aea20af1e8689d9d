"""Scan matching with a likelihood field: a 2-key graph, a prior and one scan-to-scan factor.

Two 360-beam scans are simulated in a room (slam.datasets.simulated, readings drawn from the
beam mixture).  The first scan's end points become a distance field (factors.fields), scored
by the end-point model of Thrun et al. table 6.3; factors.scan.ScanToScan turns it into a
CustomFactor on (X0, X1) whose error is the scan's negative log-likelihood.  LM starts from a
noisy odometry guess and recovers the relative pose.

    python examples/likelihood_field_scan_matching.py [--plot out.png]
"""
import argparse

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from factors.fields import DistanceField
from factors.scan import EndPointResidual, ScanToScan, scan_points
from slam.datasets.simulated import loop_trajectory, room_world, simulate_laser

parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
parser.add_argument("--plot", help="save the field and both scans to this PNG")
parser.add_argument("--seed", type=int, default=0)
args = parser.parse_args()
rng = np.random.default_rng(args.seed)

world = room_world(args.seed)
pose0 = loop_trajectory(world.loop)[10]
true_rel = gtsam.Pose2(0.40, 0.05, np.radians(8.0))  # the motion between the two scans
pose1 = gtsam.Pose2(*pose0).compose(true_rel)
sim = simulate_laser(args.seed, world, np.array([pose0, [pose1.x(), pose1.y(), pose1.theta()]]),
                     n_beams=360, fov=2 * np.pi, range_max=10.0)
print(f"2 scans of {sim.ranges.shape[1]} beams, range noise sigma_hit {sim.model.sigma_hit} m")

# likelihood field of scan 0's end points (robot frame 0), 3 cm cells, clamped at 0.5 m
points0 = scan_points(sim.ranges[0], sim.angles, max_range=sim.range_max)
points1 = scan_points(sim.ranges[1], sim.angles, max_range=sim.range_max)
field = DistanceField.from_points(points0, resolution=0.03, margin=0.5, max_dist=0.5)
residual = EndPointResidual.make(sigma=0.05, z_hit=0.9, max_dist=0.5, range_max=sim.range_max)
matcher = ScanToScan(points0, points1, residual, field=field)

graph = gtsam.NonlinearFactorGraph()
graph.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(), gtsam.noiseModel.Isotropic.Sigma(3, 1e-4)))
graph.add(matcher.factor(X(0), X(1)))
guess = true_rel.retract(np.array([0.15, -0.10, np.radians(5.0)]))  # a poor odometry guess
initial = gtsam.Values()
initial.insert(X(0), gtsam.Pose2())
initial.insert(X(1), guess)
result = gtsam.LevenbergMarquardtOptimizer(graph, initial, gtsam.LevenbergMarquardtParams()).optimize()
est = result.atPose2(X(0)).between(result.atPose2(X(1)))

for name, p in [("true", true_rel), ("initial", guess), ("recovered", est)]:
    print(f"{name:10s} dx {p.x():+.4f} m  dy {p.y():+.4f} m  dtheta {np.degrees(p.theta()):+.3f} deg")
err = true_rel.between(est)
print(f"error: translation {100 * np.hypot(err.x(), err.y()):.2f} cm, "
      f"rotation {abs(np.degrees(err.theta())):.3f} deg; "
      f"graph error {graph.error(initial):.1f} -> {graph.error(result):.1f}")

if args.plot:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    x0, x1, y0, y1 = field.extent
    fig, ax = plt.subplots(figsize=(7, 6))
    ax.imshow(field.distance, origin="lower", extent=(x0, x1, y0, y1), cmap="gray")
    for p, c, lbl in [(guess, "tab:red", "scan 1 at the guess"), (est, "tab:green", "scan 1 matched")]:
        ax.plot(*np.array([p.transformFrom(q) for q in points1]).T, ".", ms=2, color=c, label=lbl)
    ax.legend(loc="upper right")
    fig.savefig(args.plot, dpi=100)
    print(f"plot: {args.plot}")
