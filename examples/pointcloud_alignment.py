"""Align two real Velodyne HDL-32 scans with a 3D likelihood field, in a 2-key Pose3 graph.

Data: data/lidar3d_hdl32_pair (koide3/fast_gicp's test pair; relative.txt is
fast_gicp's reference T_target_source, itself a registration result, not ground truth).
The target cloud becomes a point-to-plane distance field (factors.fields3d.NearestPlaneField);
factors.scan3d.scan_to_scan_factor_3d scores the source cloud in it through the end-point mixture
of Thrun et al. table 6.3.  LM runs on {prior on X0, one scan-to-scan factor}, coarse to fine
over the mixture's sigma (each stage starts where the last one ended).  factors.scan3d.align,
the one-call form of the same likelihood, is shown for comparison.

    python examples/pointcloud_alignment.py [--data DIR]
"""
import argparse
import time
from pathlib import Path

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from factors.fields3d import NearestPlaneField, voxel_downsample
from factors.scan3d import align, relative_error, scan_to_scan_factor_3d
from slam.datasets import data_root
from slam.datasets.pointclouds import read_matrix4, read_pcd

parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
parser.add_argument("--data", default=str(data_root() / "lidar3d_hdl32_pair"))
args = parser.parse_args()
if not Path(args.data, "relative.txt").is_file():
    parser.error(f"--data {args.data}: no relative.txt there (set $GTSAM_SENSOR_MODELS_DATA or pass --data)")

target = read_pcd(f"{args.data}/251370668.pcd")
source = read_pcd(f"{args.data}/251371071.pcd")
reference = read_matrix4(f"{args.data}/relative.txt")  # T_target_source
src, tgt = voxel_downsample(source, 0.1), voxel_downsample(target, 0.1)
print(f"source {len(source)} points, target {len(target)}; {len(src)} and {len(tgt)} after 0.1 m voxels")

t0 = time.perf_counter()
field = NearestPlaneField(tgt, max_dist=1.0)  # signed distance to the local tangent plane
estimate = gtsam.Pose3()  # identity start: the scans are 0.5 m apart
params = gtsam.LevenbergMarquardtParams()
params.setlambdaUpperBound(1e12)  # the nearest-plane field is piecewise: small steps may be needed
for sigma in [0.5, 0.2, 0.1, 0.05, 0.02, 0.01]:
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    graph.add(scan_to_scan_factor_3d(X(0), X(1), None, src, field=field, sigma=sigma, w_hit=0.9))
    initial = gtsam.Values()
    initial.insert(X(0), gtsam.Pose3())
    initial.insert(X(1), estimate)
    result = gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()
    estimate = result.atPose3(X(0)).between(result.atPose3(X(1)))
    dt, dr = relative_error(estimate, reference)
    print(f"  sigma {sigma:4.2f} m: graph error {graph.error(initial):8.0f} -> {graph.error(result):8.0f}, "
          f"vs reference {100 * dt:5.2f} cm, {dr:.3f} deg")
graph_seconds = time.perf_counter() - t0

t0 = time.perf_counter()
fast = align(source, target)
align_seconds = time.perf_counter() - t0

dt0, dr0 = relative_error(gtsam.Pose3(), reference)
print(f"{'identity (start)':22s} vs reference: {100 * dt0:6.2f} cm, {dr0:.3f} deg")
for name, T, sec in [("graph + LM", estimate, graph_seconds), ("factors.scan3d.align", fast.pose, align_seconds)]:
    dt, dr = relative_error(T, reference)
    print(f"{name:22s} vs reference: {100 * dt:6.2f} cm, {dr:.3f} deg  ({sec:.1f} s)")
t = estimate.translation()
print(f"graph + LM translation ({t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}) m, "
      f"reference ({reference[0, 3]:.3f}, {reference[1, 3]:.3f}, {reference[2, 3]:.3f}) m")
