"""Laser SLAM 2D, issue 9 diagnosis: are the loop closures' covariances what limits FR079?

Runs the defaults once on a log, then, on the final pose graph (accepted closures as Gaussians,
covariance + floor):

1. the leave-one-out innovation of every accepted closure against the graph without it, from the
   joint marginals of the full graph (no re-solve): residual r = z^-1 (+) T_i^-1 T_j has
   covariance C_r = Sigma_z - H P H^T (P: joint marginal of x_i, x_j, H: Jacobian of the
   relative pose), the innovation is nu = Sigma_z C_r^-1 r with covariance S = Sigma_z C_r^-1 Sigma_z,
   NIS = r^T C_r^-1 r ~ chi-square(3) if the closure and the graph are honest and independent.
   Split into same- and opposite-direction revisits (|relative heading| > 90 deg);
2. the relations error after re-running the final smoothing with the opposite-direction
   closures' covariance scaled by each ``--scales`` factor (the online run is unchanged):
   how much the closure weights in the final smoothing alone can move the result.

    .venv/bin/python benchmarks/laser2d_closure_innovations.py --log fr079 [--scales 1,3,10]

Prints markdown tables (BENCHMARKS.md, "Laser SLAM 2D").
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import gtsam
import numpy as np
from scipy.stats import chi2

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from laser2d import load, split_relations  # noqa: E402

from slam.datasets.carmen import laser_mount, robot_poses  # noqa: E402
from slam.evaluate import relations_error  # noqa: E402
from slam.laser2d import X, LaserConfig, LaserSLAM, _pose2  # noqa: E402
from slam.optimize import checked_marginals  # noqa: E402
from slam.posegraph import edge_noise, relative_covariance  # noqa: E402
from slam.se2 import compose, logmap, relative_pose  # noqa: E402


def opposite(lc) -> bool:
    return abs(float(lc.relative[2])) > np.pi / 2


def innovations(slam: LaserSLAM) -> list[tuple[bool, float, np.ndarray]]:
    """(opposite?, NIS, per-axis nu^2 / S_aa) of every accepted closure (see the module docstring)."""
    floor = slam.cfg.loops.floor
    acc = [lc for lc in slam.closures if lc.accepted]
    g = gtsam.NonlinearFactorGraph(slam.graph)
    for lc in acc:
        g.add(gtsam.BetweenFactorPose2(X(lc.i), X(lc.j), _pose2(lc.relative), edge_noise(lc.covariance, floor)))
    marg = checked_marginals(g, slam.values)
    out = []
    for lc in acc:
        a, b = X(lc.i), X(lc.j)
        t_ij = slam.values.atPose2(a).between(slam.values.atPose2(b))
        sigma = edge_noise(lc.covariance, floor).covariance()
        c_r = sigma - relative_covariance(marg, slam.values, a, b)
        lam = np.linalg.eigvalsh(c_r)
        if lam.min() <= 1e-12 * lam.max():
            continue
        r = logmap(relative_pose(np.asarray(lc.relative), np.array([t_ij.x(), t_ij.y(), t_ij.theta()])))[0]
        ci = np.linalg.inv(c_r)
        nu, S = sigma @ ci @ r, sigma @ ci @ sigma
        out.append((opposite(lc), float(r @ ci @ r), nu ** 2 / np.diag(S)))
    return out


def relations(slam: LaserSLAM, stamps, rel, mount: np.ndarray) -> dict:
    kp = np.array(slam.kf_pose)
    poses = robot_poses(compose(kp[np.asarray(slam.scan_kf)], np.asarray(slam.scan_rel)), mount)
    return {k: relations_error((stamps, poses), v) for k, v in split_relations(rel).items() if len(v.t1)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", choices=("intel", "fr079"), required=True)
    ap.add_argument("--scales", default="1,3,10", help="comma-separated covariance scales of the opposite closures")
    ap.add_argument("--max-scans", type=int, default=None)
    args = ap.parse_args(argv)
    try:
        scales = [float(s) for s in args.scales.split(",")]
        if not scales or min(scales) <= 0:
            raise ValueError
    except ValueError:
        print(f"--scales: expected positive numbers separated by commas, got {args.scales!r}", file=sys.stderr)
        return 2
    log, odo, odo_mode, rel = load(args.log, args.max_scans)
    slam = LaserSLAM(LaserConfig(progress=True, odometry=odo_mode))
    load0, t0 = os.getloadavg()[0], time.perf_counter()
    res = slam.run(log.scans, odo)
    print(f"run {time.perf_counter() - t0:.0f} s, load {load0:.1f}-{os.getloadavg()[0]:.1f}", file=sys.stderr)
    rows = innovations(slam)
    print(f"{args.log}: leave-one-out innovations of the accepted closures (chi-square(3) median "
          f"{chi2.median(3):.2f}, chi-square(1) median {chi2.median(1):.3f})\n")
    print("| revisit | closures | NIS median | NIS mean | median nu_a^2 / S_aa (x, y, theta) |")
    print("|---|---|---|---|---|")
    for cls, name in ((False, "same direction"), (True, "opposite direction")):
        sel = [r for r in rows if r[0] == cls]
        if not sel:
            continue
        nis = np.array([r[1] for r in sel])
        z2 = np.median(np.array([r[2] for r in sel]), axis=0)
        print(f"| {name} | {len(sel)} | {np.median(nis):.2f} | {nis.mean():.2f} | "
              f"{z2[0]:.3f} / {z2[1]:.3f} / {z2[2]:.3f} |")
    print("\n| final smoothing: opposite closures' covariance x | trans err m, all | short < 30 s | long > 120 s |")
    print("|---|---|---|---|")
    cov0 = {id(lc): (lc.covariance.copy(), lc.outlier_density) for lc in slam.closures}
    values0 = slam.values
    for s in scales:
        for lc in slam.closures:
            c, d = cov0[id(lc)]
            f = s if opposite(lc) else 1.0
            fl = np.diag(np.asarray(slam.cfg.loops.floor) ** 2)
            lc.covariance = f * c            # outlier density in the new whitened units: x sqrt(det ratio)
            lc.outlier_density = d * float(np.sqrt(np.linalg.det(f * c + fl) / np.linalg.det(c + fl)))
        slam._noise_cache.clear()
        slam.values = values0
        slam.smooth(final=True)
        e = relations(slam, res.stamps, rel, res.mount)
        print(f"| {s:g} | {e['all']['trans_mean_m']:.4f} ± {e['all']['trans_std_m']:.4f} | "
              f"{e['short']['trans_mean_m']:.4f} | {e['long']['trans_mean_m']:.4f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
