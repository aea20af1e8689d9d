"""Landmark SLAM benchmark: each dataset x sensor x noise, ours beside plain gtsam in the same run.

    .venv/bin/python benchmarks/landmark_slam.py [--datasets plaza1,plaza2,mrclam7,victoria] [--markdown]
    .venv/bin/python benchmarks/landmark_slam.py --mrclam-robots 1,2,3,4,5 [--noises cauchy,mixture-adaptive]
        MR.CLAM 7, every robot x sensor with one configuration (slam.landmarks.suggested_config),
        ours beside the plain-gtsam peer of each robot, and the mean over robots per sensor.

Peers (plain gtsam, no ground truth used):
- Plaza: gtsam's RangeISAMExample_plaza2 practice (sigma 100 m + Tukey 15, beacons started at
  N(0, 100^2), LM on the first 150 ranges then iSAM2 every 25) — slam.landmark_peers.gtsam_plaza_practice.
- MR.CLAM: one gtsam LM batch over the same built-in factors with the same noise model, started
  from dead reckoning; each landmark started at its first sighting seen from the dead-reckoned
  pose (range-bearing inversion; range-only: the range along the heading; bearing-only: the
  bearing at the median range of the log).
- Victoria Park: gtsam's own graph of the file (gtsam.load2D), LM batch from load2D's initial
  values; and iSAM2 one pose at a time over the file followed by LM.
Ours: slam.landmarks (triangulation initialisation, chunked smoothing, EM for mixture-adaptive).
Path errors are ATE RMSE raw / after SE(2) alignment; landmark errors after the trajectory's alignment.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from slam.evaluate import ate, landmark_errors  # noqa: E402
from slam.datasets.registry import load_dataset  # noqa: E402
from slam.landmark_peers import gtsam_plaza_practice  # noqa: E402
from slam.landmark_report import evaluate  # noqa: E402
from slam.landmarks import LandmarkSLAM, run_landmark_slam, suggested_config  # noqa: E402

NOISES = ("gaussian", "huber", "cauchy", "mixture", "mixture-adaptive")


def _fmt(v, nd=2):
    return "n/a" if v is None else f"{v:.{nd}f}"


def _peer_eval(log, times, poses, lms):
    a = ate(times, poses, log.gt_times, log.gt_poses)
    le = landmark_errors(lms, log.gt_landmarks, a.R, a.t)
    return {"ate_rmse_m": a.rmse_raw, "ate_rmse_aligned_m": a.rmse_aligned,
            "landmark_rmse_aligned_m": le.rmse_aligned, "landmark_mean_error_aligned_m": le.mean_aligned}


def mrclam_peer(log, sensor: str, noise: str):
    """Plain gtsam LM over the same factors (noise as ours before EM), from dead reckoning."""
    cfg = suggested_config(log, sensor=sensor, noise=noise if noise in ("gaussian", "huber", "cauchy") else "mixture")
    slam = LandmarkSLAM(log, cfg)
    t0 = time.perf_counter()
    N = len(log.times)
    dr = log.dead_reckoning()
    graph = slam.build_graph(N, np.arange(len(slam.m_pose)))
    v = gtsam.Values()
    for i in range(N):
        v.insert(X(i), gtsam.Pose2(*dr[i]))
    med_r = float(np.nanmedian(log.meas_range))
    for j in np.unique(slam.m_lm):
        k = int(np.flatnonzero(slam.m_lm == j)[0])
        p = dr[slam.m_pose[k]]
        r = slam.m_r[k] if sensor != "bearing" else med_r
        b = slam.m_b[k] if sensor != "range" else 0.0
        v.insert(L(int(j)), gtsam.Point2(p[0] + r * np.cos(p[2] + b), p[1] + r * np.sin(p[2] + b)))
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(100)
    est = gtsam.LevenbergMarquardtOptimizer(graph, v, p).optimize()
    sec = time.perf_counter() - t0
    poses = np.array([[est.atPose2(X(i)).x(), est.atPose2(X(i)).y(), est.atPose2(X(i)).theta()] for i in range(N)])
    lms = {int(j): np.asarray(est.atPoint2(L(int(j)))) for j in np.unique(slam.m_lm)}
    return _peer_eval(log, log.times, poses, lms), sec


def victoria_peers(log):
    path = log.extra["source"]
    graph, init = gtsam.load2D(path)
    t0 = time.perf_counter()
    lm = gtsam.LevenbergMarquardtOptimizer(graph, init, gtsam.LevenbergMarquardtParams()).optimize()
    out = [("gtsam LM batch from load2D's start", graph.error(lm), time.perf_counter() - t0)]
    # iSAM2 one pose at a time (factors in file order; new variables started from the current
    # estimate composed with the measurement), then LM
    t0 = time.perf_counter()
    isam = gtsam.ISAM2()
    first = int(log.extra["pose_ids"][0])
    pending = gtsam.NonlinearFactorGraph()
    pending.add(gtsam.PriorFactorPose2(first, init.atPose2(first), gtsam.noiseModel.Diagonal.Sigmas(np.full(3, 1e-3))))
    new_v = gtsam.Values()
    new_v.insert(first, init.atPose2(first))
    est = gtsam.Values()
    known = {first}

    def pose(k):
        return new_v.atPose2(k) if new_v.exists(k) else est.atPose2(k)

    for i in range(graph.size()):
        f = graph.at(i)
        if isinstance(f, gtsam.BetweenFactorPose2):
            k1, k2 = f.keys()
            if k2 not in known:
                if pending.size():
                    isam.update(pending, new_v)
                    est = isam.calculateEstimate()
                    pending, new_v = gtsam.NonlinearFactorGraph(), gtsam.Values()
                new_v.insert(k2, pose(k1).compose(f.measured()))
                known.add(k2)
        else:
            k1, k2 = f.keys()
            if k2 not in known:
                m = f.measured()
                p = pose(k1)
                a_ = p.theta() + m.bearing().theta()
                new_v.insert(k2, gtsam.Point2(p.x() + m.range() * np.cos(a_), p.y() + m.range() * np.sin(a_)))
                known.add(k2)
        pending.add(f)
    isam.update(pending, new_v)
    est = isam.calculateEstimate()
    t_inc = time.perf_counter() - t0
    out.append(("gtsam iSAM2 one pose at a time", graph.error(est), t_inc))
    t1 = time.perf_counter()
    lm2 = gtsam.LevenbergMarquardtOptimizer(graph, est, gtsam.LevenbergMarquardtParams()).optimize()
    out.append(("gtsam iSAM2 then LM", graph.error(lm2), t_inc + time.perf_counter() - t1))
    return out


def mrclam_robots(robots: list[int], noises: list[str]) -> int:
    """Every robot x sensor x noise of MR.CLAM 7 with one configuration; Markdown tables."""
    from tqdm import tqdm
    sensors = ("range-bearing", "bearing", "range")
    res: dict = {}
    jobs = [(r, s_, n) for r in robots for s_ in sensors for n in noises]
    for robot, sensor, n in tqdm(jobs, desc="mrclam7 robots", file=sys.stderr):
        log = load_dataset("mrclam7", robot=robot)
        out = run_landmark_slam(log, suggested_config(log, sensor=sensor, noise=n, marginals=False))
        ev = evaluate(log, out)
        peer, sec_p = mrclam_peer(log, sensor, n)
        res[robot, sensor, n] = (ev["ate_rmse_aligned_m"], ev["landmark_mean_error_aligned_m"], out.seconds,
                                 peer["ate_rmse_aligned_m"], sec_p, ev["dead_reckoning_ate_rmse_aligned_m"])
        print((robot, sensor, n) + res[robot, sensor, n], file=sys.stderr)
    print("| sensor | noise | " + " | ".join(f"robot {r}" for r in robots) + " | mean ours | mean gtsam LM from DR (peer) | mean dead reckoning | ours s (mean) |")
    print("|" + "---|" * (len(robots) + 6))
    for sensor in sensors:
        for n in noises:
            v = [res[r, sensor, n] for r in robots]
            cells = [f"{x[0]:.3f} ({x[3]:.3f})" for x in v]
            print(f"| {sensor} | {n} | " + " | ".join(cells) + f" | **{np.mean([x[0] for x in v]):.3f}** | "
                  f"{np.mean([x[3] for x in v]):.3f} | {np.mean([x[5] for x in v]):.3f} | {np.mean([x[2] for x in v]):.1f} |")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--datasets", default="plaza1,plaza2,mrclam7,victoria")
    ap.add_argument("--noises", default=",".join(NOISES))
    ap.add_argument("--markdown", action="store_true", help="print the table as Markdown")
    ap.add_argument("--mrclam-robots", default=None, help="e.g. 1,2,3,4,5: the per-robot MR.CLAM 7 table")
    args = ap.parse_args(argv)
    if args.mrclam_robots:
        return mrclam_robots([int(r) for r in args.mrclam_robots.split(",")], args.noises.split(","))
    rows = []
    noises = args.noises.split(",")
    for ds in args.datasets.split(","):
        log = load_dataset(ds)
        if ds.startswith("plaza"):
            failures, batch = 0, False
            for seed in list(range(5)) + [0]:  # random beacon starts: iSAM2 can stop (indeterminate)
                try:
                    t, p, lm, sec = gtsam_plaza_practice(log, seed=seed, batch=batch)
                    break
                except RuntimeError:
                    failures += 1
                    batch = failures >= 5  # all five iSAM2 runs failed: the same graph by one LM
            ev_peer = _peer_eval(log, t, p, lm)
            d = evaluate(log, run_landmark_slam(log, suggested_config(log, sensor="range", noise="gaussian",
                                                                        marginals=False, em_rounds=0)))
            rows.append((ds, "range", "dead reckoning", d["dead_reckoning_ate_rmse_m"],
                         d["dead_reckoning_ate_rmse_aligned_m"], None, None, None, 0.0, None))
            rows.append((ds, "range", f"gtsam example practice (peer, seed {seed}"
                         f"{f', iSAM2 indeterminate for {failures} seeds' if failures else ''}"
                         f"{': batch LM instead' if batch else ''})", ev_peer["ate_rmse_m"],
                         ev_peer["ate_rmse_aligned_m"], ev_peer["landmark_rmse_aligned_m"],
                         ev_peer["landmark_mean_error_aligned_m"], None, sec, None))
            for n in noises:
                res = run_landmark_slam(log, suggested_config(log, sensor="range", noise=n, marginals=False))
                ev = evaluate(log, res)
                rows.append((ds, "range", f"ours {n}", ev["ate_rmse_m"], ev["ate_rmse_aligned_m"],
                             ev["landmark_rmse_aligned_m"], ev["landmark_mean_error_aligned_m"], None,
                             res.seconds, sec))
                print(rows[-1], file=sys.stderr)
        elif ds.startswith("mrclam"):
            for sensor in ("range-bearing", "range", "bearing"):
                for n in noises:
                    if n != "mixture-adaptive":  # the mixture peer serves both mixture rows
                        ev_p, sec_p = mrclam_peer(log, sensor, n)
                        rows.append((ds + " r1", sensor, f"gtsam LM from DR, {n} (peer)",
                                     ev_p["ate_rmse_m"], ev_p["ate_rmse_aligned_m"], ev_p["landmark_rmse_aligned_m"],
                                     ev_p["landmark_mean_error_aligned_m"], None, sec_p, None))
                    res = run_landmark_slam(log, suggested_config(log, sensor=sensor, noise=n, marginals=False))
                    ev = evaluate(log, res)
                    rows.append((ds + " r1", sensor, f"ours {n}", ev["ate_rmse_m"], ev["ate_rmse_aligned_m"],
                                 ev["landmark_rmse_aligned_m"], ev["landmark_mean_error_aligned_m"], None,
                                 res.seconds, sec_p))
                    print(rows[-2], rows[-1], file=sys.stderr)
        elif ds == "victoria":
            from slam.datasets.victoria import gtsam_graph_error
            peers = victoria_peers(log)
            for name, err, sec in peers:
                rows.append((ds, "range-bearing", name + " (peer)", None, None, None, None, err, sec, None))
            for inc in (False, True):
                for n in ("gaussian", "cauchy"):
                    res = run_landmark_slam(log, suggested_config(log, sensor="range-bearing", noise=n,
                                                                  incremental=inc, marginals=False))
                    err = gtsam_graph_error(log, res.poses, res.landmarks)
                    rows.append((ds, "range-bearing", f"ours {n} {'iSAM2 incremental' if inc else 'batch'}",
                                 None, None, None, None, err, res.seconds, peers[1 if inc else 0][2]))
                    print(rows[-1], file=sys.stderr)
    hdr = ("dataset", "sensor", "method", "path raw m", "path aligned m", "landmark RMSE aligned m",
           "landmark mean aligned m", "gtsam graph error", "seconds", "time / peer")
    if args.markdown:
        print("| " + " | ".join(hdr) + " |")
        print("|" + "---|" * len(hdr))
    else:
        print("  ".join(f"{h:>12}" for h in hdr))
    for r in rows:
        ratio = None if r[9] in (None, 0) else r[8] / r[9]
        cells = [r[0], r[1], r[2], _fmt(r[3]), _fmt(r[4]), _fmt(r[5]), _fmt(r[6]),
                 _fmt(r[7], 1), _fmt(r[8], 1), _fmt(ratio, 2)]
        if args.markdown:
            print("| " + " | ".join(cells) + " |")
        else:
            print("  ".join(f"{c:>12}" for c in cells))
    return 0


if __name__ == "__main__":
    sys.exit(main())
