"""``sensor-slam landmarks``: landmark SLAM on Plaza 1/2, MR.CLAM 7, Victoria Park or a file."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from slam.commands._common import add_progress_arg, add_trajectory_args, check_outputs, write_trajectory_arg
from slam.commands._validity import check_landmark_args, check_landmark_log


def register(sub) -> None:
    p = sub.add_parser("landmarks", help="landmark SLAM with triangulation initialisation (range / bearing / range-bearing)")
    p.add_argument("--dataset", default="plaza2",
                   help="plaza1 | plaza2 | mrclam7 | victoria | PATH (PlazaN_.mat or folder, MR.CLAM folder, victoria-style .txt)")
    p.add_argument("--robot", type=int, default=None, help="MR.CLAM robot number (1-5, default 1)")
    p.add_argument("--sensor", choices=("range", "bearing", "range-bearing"), default=None,
                   help="measurements to use (default: range for Plaza, range-bearing otherwise)")
    p.add_argument("--noise", choices=("gaussian", "huber", "cauchy", "mixture", "mixture-adaptive"),
                   default=None, help="measurement noise model (default: mixture-adaptive for Plaza, "
                                      "mixture-adaptive for MR.CLAM, gaussian for Victoria Park)")
    p.add_argument("--incremental", action="store_true", help="iSAM2 over the log instead of batch smoothing")
    p.add_argument("--json", action="store_true", help="print one JSON object with the results")
    p.add_argument("--plot", type=Path, default=None, help="PNG: estimate, ground truth, landmarks with covariance ellipses")
    add_trajectory_args(p)
    p.add_argument("--landmarks", type=Path, default=None, help="write 'id x y' per landmark")
    add_progress_arg(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from slam.datasets.registry import load_dataset
    from slam.landmark_report import evaluate, plot_result
    from slam.landmarks import run_landmark_slam, suggested_config
    check_landmark_args(args)
    check_outputs(args, plot="--plot", landmarks="--landmarks")
    log = load_dataset(args.dataset, robot=args.robot or 1)
    sensor = args.sensor or ("range" if log.name.startswith("plaza") else "range-bearing")
    flags = check_landmark_log(log, sensor)
    if args.noise is None:
        # MR.CLAM: the configuration with the lower mean error over its five robots (BENCHMARKS.md)
        args.noise = "mixture-adaptive" if log.name.startswith(("plaza", "mrclam")) else "gaussian"
    cfg = suggested_config(log, sensor=sensor, noise=args.noise, incremental=args.incremental,
                           progress=args.progress)
    res = run_landmark_slam(log, cfg)
    ev = evaluate(log, res)
    ev.pop("_alignment", None)
    extra = {}
    if log.name == "victoria":
        from slam.datasets.victoria import gtsam_graph_error
        extra["gtsam_graph_error"] = gtsam_graph_error(log, res.poses, res.landmarks)
    write_trajectory_arg(args, res.times, np.asarray(res.poses).reshape(-1, 3))
    if args.landmarks:
        args.landmarks.parent.mkdir(parents=True, exist_ok=True)
        ids = sorted(res.landmarks)
        with open(args.landmarks, "w") as f:
            f.write("# id x y\n")
            for j in ids:
                f.write(f"{j} {res.landmarks[j][0]:.9g} {res.landmarks[j][1]:.9g}\n")
    if args.plot:
        plot_result(log, res, args.plot, f"{log.name} {sensor} ({args.noise})")
    out = {
        "dataset": log.name, "sensor": sensor, "noise": args.noise, "incremental": args.incremental,
        "poses": int(len(res.poses)), "landmarks": int(len(res.landmarks)),
        "uninitialised_landmarks": res.uninitialised, "undetermined_landmarks": res.undetermined, **flags,
        **ev, **extra,
        "seconds": res.seconds, "iterations": res.iterations, "final_error": res.final_error,
        "factors": res.factors, "timings": res.timings,
        "noise_params": {"range_sigma": res.noise.range_sigma, "bearing_sigma": res.noise.bearing_sigma,
                         "inlier_weight": res.noise.inlier_weight, "range_offset": res.noise.range_offset,
                         "range_scale": res.noise.range_scale},
    }
    if args.json:
        print(json.dumps(out, default=float))
    else:
        f = lambda v: "n/a" if v is None else f"{v:.3f}"  # noqa: E731
        print(f"{log.name} {sensor} {args.noise}{' (iSAM2)' if args.incremental else ''}: "
              f"{out['poses']} poses, {out['landmarks']} landmarks, {res.iterations} iterations, {res.seconds:.1f} s")
        print(f"  path RMSE raw {f(ev['ate_rmse_m'])} m, aligned {f(ev['ate_rmse_aligned_m'])} m "
              f"(dead reckoning {f(ev['dead_reckoning_ate_rmse_m'])} / {f(ev['dead_reckoning_ate_rmse_aligned_m'])} m)")
        print(f"  landmark RMSE raw {f(ev['landmark_rmse_m'])} m, aligned {f(ev['landmark_rmse_aligned_m'])} m, "
              f"mean aligned {f(ev['landmark_mean_error_aligned_m'])} m")
        if "gtsam_graph_error" in extra:
            print(f"  error on gtsam's own graph of the file: {extra['gtsam_graph_error']:.1f}")
    sys.stdout.flush()
    return 0
