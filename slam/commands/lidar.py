"""``sensor-slam lidar``: 3D LiDAR with Pose3 likelihood-field factors.

  --pair A B [--reference FILE]   align cloud A (source) to B (target) with our Pose3 factor
  --simulate                      the simulated street-block loop: kiss-icp vs our smoothing
  --frames DIR                    the pipeline on a folder of clouds (sorted by name)
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from slam.plots import save_png
from slam.commands._common import (add_progress_arg, add_trajectory_args, check_input_file, check_output_dir,
                                   check_outputs, native_output_in_errors, native_stdout_to_stderr, quiet_open3d,
                                   write_trajectory_arg)
from slam.commands._validity import check_frames


def register(sub) -> None:
    p = sub.add_parser("lidar", help="3D LiDAR: pair alignment, simulated loop, or a folder of clouds",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--pair", nargs=2, type=Path, metavar=("SOURCE", "TARGET"),
                      help="align SOURCE to TARGET (.pcd, .ply, .bin); prints T_target_source")
    mode.add_argument("--simulate", action="store_true", help="run the simulated loop sequence")
    mode.add_argument("--frames", type=Path, metavar="DIR", help="run the pipeline on a folder of clouds")
    p.add_argument("--reference", type=Path, default=None,
                   help="4x4 T_target_source text file to score --pair against")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--out", type=Path, default=Path("out"), help="folder for the map PLY / plots")
    p.add_argument("--max-frames", type=int, default=None, help="use only the first N frames")
    p.add_argument("--seed", type=int, default=0, help="simulation seed")
    p.add_argument("--crop-floor", type=float, default=None, metavar="Z",
                   help="simulation: drop points below sensor-frame height Z (e.g. -1.5)")
    p.add_argument("--fast", action="store_true",
                   help="kiss-icp front end at voxel 1.5 m (its default: max_range / 100 = 1.0 m)")
    add_trajectory_args(p)  # timestamps: the frame number (the clouds carry no clock)
    add_progress_arg(p)
    p.set_defaults(func=run)


def _pair(args: argparse.Namespace) -> dict:
    import numpy as np

    from factors.scan3d import align, relative_error
    from slam.datasets.pointclouds import read_cloud, read_matrix4

    with native_output_in_errors():
        source, target = read_cloud(args.pair[0]), read_cloud(args.pair[1])
    ref = read_matrix4(args.reference) if args.reference else None
    res = align(source, target)
    t_err = r_err = None
    if ref is not None:
        t_err, r_err = relative_error(res.pose, ref)
    return {"t_err_m": t_err, "r_err_deg": r_err, "seconds": res.seconds,
            "iterations": res.iterations, "inlier_fraction": res.inlier_fraction,
            "converged": res.converged, "degenerate": res.degenerate, "conditioning": res.conditioning,
            "source_points": res.n_points, "T_target_source": np.round(res.matrix, 9).tolist()}


def _write_poses(path: Path, poses) -> Path:
    """Smoothed T_world_sensor per frame, KITTI odometry format (12 numbers: rows of [R | t])."""
    from slam.trajectory import write_trajectory

    path.parent.mkdir(parents=True, exist_ok=True)
    return write_trajectory(path, None, poses, "kitti")


def _config(args: argparse.Namespace):
    from slam.lidar3d import LidarConfig

    return LidarConfig(kiss_voxel_size=1.5, refine_voxel=None) if args.fast else LidarConfig()


def _plot_trajectories(path: Path, gt, result) -> Path:
    """Top view: ground truth, kiss-icp alone, our smoothed trajectory (SE(3)-aligned)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from slam.evaluate import align_rigid

    g = np.array([p.translation() for p in gt])
    fig, ax = plt.subplots(figsize=(7, 5.5))
    ax.plot(g[:, 0], g[:, 1], "k-", lw=2, label="ground truth")
    for poses, style, name in ((result.odometry, "r--", "kiss-icp"), (result.poses, "b-", "ours (smoothed)")):
        e = np.array([p.translation() for p in poses])
        R, t = align_rigid(e, g)
        e = e @ R.T + t
        ax.plot(e[:, 0], e[:, 1], style, lw=1, label=name)
    for lc in result.loops:
        a, b = result.keyframes[lc.i].index, result.keyframes[lc.j].index
        ax.plot(g[[a, b], 0], g[[a, b], 1], "g-", lw=0.8)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"simulated LiDAR loop: {len(result.loops)} loop closures (green)")
    ax.legend()
    return save_png(fig, path, dpi=120, tight=False)


def run(args: argparse.Namespace) -> int:
    check_output_dir(args.out, "--out")
    check_outputs(args)
    for path, flag in zip((*(args.pair or ()), args.reference), ("--pair", "--pair", "--reference")):
        check_input_file(path, flag)
    quiet_open3d()
    with native_stdout_to_stderr():  # open3d / kiss-icp native output never mixes into the results
        out = _run(args)
    if args.json:
        print(json.dumps(out))
    elif args.pair:
        print("T_target_source =")
        for row in out["T_target_source"]:
            print("  " + " ".join(f"{x: .6f}" for x in row))
        print(f"{out['iterations']} iterations, inlier fraction {out['inlier_fraction']:.3f}, "
              f"{out['seconds']:.3f} s, converged {out['converged']}")
        if out["degenerate"]:
            print(f"DEGENERATE: the {out['source_points']} source points (inliers) do not fix all 6 DoF "
                  f"(conditioning {out['conditioning']:.2g}): the pose above is not determined")
        if out["t_err_m"] is not None:
            print(f"vs reference: t_err {out['t_err_m'] * 100:.2f} cm, r_err {out['r_err_deg']:.4f} deg")
    else:
        for k, v in out.items():
            print(f"{k:>22}: {v:.4f}" if isinstance(v, float) else f"{k:>22}: {v}")
    return 0


def _run(args: argparse.Namespace) -> dict:
    if args.pair:
        out = _pair(args)
        if args.trajectory is not None:
            raise ValueError("--trajectory: --pair gives one relative pose, not a trajectory")
        return out

    from slam import lidar3d

    t0 = time.perf_counter()
    if args.simulate:
        from slam.datasets.simulated3d import simulate_sequence

        seq = simulate_sequence(seed=args.seed, n_frames=args.max_frames, crop_floor=args.crop_floor,
                                progress=args.progress)
        t_pipe = time.perf_counter()
        result = lidar3d.run_pipeline(seq.frames, _config(args), out_dir=args.out, progress=args.progress)
        t_pipe = time.perf_counter() - t_pipe
        plot = _plot_trajectories(args.out / "lidar3d_simulated.png", seq.poses, result)
        out = {"frames": len(seq.frames), "pipeline_seconds": t_pipe,
               "pipeline_frames_per_second": len(seq.frames) / t_pipe, "plot": str(plot),
               "ate_rmse_m": lidar3d.ate_rmse(result.poses, seq.poses),
               "kiss_icp_ate_rmse_m": lidar3d.ate_rmse(result.odometry, seq.poses),
               "keyframes": len(result.keyframes), "loop_closures": len(result.loops),
               "seconds": time.perf_counter() - t0, "map": str(result.map_path)}
    else:
        from slam.datasets.pointclouds import FolderReader

        reader = FolderReader(args.frames)
        with native_output_in_errors():
            frames = [reader[i] for i in range(min(len(reader), args.max_frames or len(reader)))]
        check_frames(frames, _config(args), reader.files)
        result = lidar3d.run_pipeline(frames, _config(args), out_dir=args.out, progress=args.progress)
        out = {"frames": len(frames), "keyframes": len(result.keyframes),
               "loop_closures": len(result.loops), "seconds": time.perf_counter() - t0,
               "map": str(result.map_path)}
    out["poses"] = str(_write_poses(args.out / "lidar3d_poses.txt", result.poses))
    out["frames_per_second"] = out["frames"] / out["seconds"]
    if write_trajectory_arg(args, np.arange(len(result.poses), dtype=float), result.poses):
        out["trajectory"] = str(args.trajectory)
    return out


def demo(out_dir: Path) -> None:
    """``sensor-slam demo`` part: the real HDL-32 pair, then a 60-frame simulated drive."""
    from factors.scan3d import align, relative_error
    from slam import lidar3d
    from slam.datasets import dataset_path
    from slam.datasets.pointclouds import read_cloud, read_matrix4
    from slam.datasets.simulated3d import simulate_sequence

    quiet_open3d()  # open3d's warnings would land in the demo's stdout
    try:
        d = dataset_path("lidar3d_hdl32_pair")
    except FileNotFoundError as e:
        print(f"HDL-32 pair skipped: {e}")
    else:
        res = align(read_cloud(d / "251371071.pcd"), read_cloud(d / "251370668.pcd"))
        t_err, r_err = relative_error(res.pose, read_matrix4(d / "relative.txt"))
        print(f"HDL-32 pair: Pose3 likelihood-field alignment vs relative.txt: {t_err * 100:.2f} cm, "
              f"{r_err:.3f} deg ({res.iterations} iterations, {res.seconds:.2f} s)")
    seq = simulate_sequence(n_frames=60, seed=0, progress=False)
    result = lidar3d.run_pipeline(seq.frames, out_dir=out_dir, progress=False)
    plot = _plot_trajectories(out_dir / "lidar3d_demo.png", seq.poses, result)
    print(f"simulated drive, {len(seq.frames)} frames of ~{np.mean([len(f) for f in seq.frames]):.0f} points: "
          f"ATE kiss-icp {lidar3d.ate_rmse(result.odometry, seq.poses):.3f} m, ours "
          f"{lidar3d.ate_rmse(result.poses, seq.poses):.3f} m ({len(result.keyframes)} keyframes); "
          f"map {result.map_path}, plot {plot}")
