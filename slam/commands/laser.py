"""``sensor-slam laser``: 2D laser SLAM on a CARMEN log (likelihood-field scan matching + pose graph)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from slam.commands._common import (add_progress_arg, add_trajectory_args, check_input_file, check_outputs,
                                   reading, write_trajectory_arg)


def register(sub) -> None:
    p = sub.add_parser("laser", help="2D laser SLAM on a CARMEN log (FLASER / ROBOTLASER1 / ODOM)",
                       description="2D laser SLAM on a CARMEN log. --trajectory and --relations use the "
                                   "robot's poses: the laser's mount on the robot is read from the log "
                                   "(JSON key laser_mount); the map is built from the laser's.")
    p.add_argument("--log", type=Path, required=True, help="CARMEN log (.clf/.log, optionally .bz2/.gz)")
    p.add_argument("--relations", type=Path, default=None,
                   help="Kümmerle et al. relations file: report the relations error")
    p.add_argument("--json", action="store_true", help="print one JSON object with the results")
    p.add_argument("--map", dest="map_prefix", type=Path, default=None,
                   help="write the occupancy map as PREFIX.pgm/.yaml/.png")
    add_trajectory_args(p)
    p.add_argument("--max-scans", type=int, default=None, help="use only the first N laser scans")
    p.add_argument("--odometry", choices=("flaser", "odom"), default="flaser",
                   help="odometry source: the laser lines' pose fields (raw logs) or the ODOM lines "
                        "(corrected logs, whose laser poses are already corrected)")
    p.add_argument("--no-loops", action="store_true",
                   help="front end alone: no loop closing (its drift, e.g. against --relations)")
    add_progress_arg(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from slam.datasets.carmen import laser_mount, read_carmen, read_relations
    from slam.evaluate import relations_error
    from slam.laser2d import LaserConfig, build_map, odometry_at_scans, run_laser_slam

    if args.max_scans is not None and args.max_scans < 1:
        raise ValueError(f"--max-scans: must be >= 1, got {args.max_scans}")
    check_outputs(args, map_prefix="--map")
    check_input_file(args.relations, "--relations")
    with reading(args.log, "--log"):
        log = read_carmen(args.log, max_scans=args.max_scans)
    if not log.scans:
        raise ValueError(f"{args.log}: no FLASER / ROBOTLASER1 line")
    cfg = LaserConfig(progress=args.progress, odometry=args.odometry, loop_closing=not args.no_loops)
    mount = laser_mount(log.scans, log.params)
    odo = None
    if args.odometry == "odom":
        odo = odometry_at_scans(log.scans, np.array([o.time for o in log.odometry]),
                                np.array([o.pose for o in log.odometry]).reshape(-1, 3), "odom", mount,
                                stalls=cfg.retime_stalls)
    res = run_laser_slam(log.scans, cfg, odometry=odo, mount=mount)
    out = {"log": str(args.log), "scans": len(log.scans), "keyframes": len(res.keyframes),
           "loop_closures": res.accepted_closures, "loop_closure_candidates": len(res.loop_closures),
           "optimize_iterations": res.optimize_iterations, "seconds": round(res.seconds, 3),
           "laser_mount": [float(v) for v in res.mount]}
    from slam.consistency import map_inconsistency   # ray-traced contradictions (no ground truth needed)
    inc = map_inconsistency(log.scans, np.asarray(res.poses).reshape(-1, 3), progress=args.progress)
    out["map_inconsistency"] = inc if np.isfinite(inc) else None   # None: no place seen twice
    if args.relations is not None:
        with reading(args.relations, "--relations"):
            rel = read_relations(args.relations)
        if args.max_scans is not None:
            rel = rel.within(res.stamps)
        e = relations_error((res.stamps, res.robot_poses), rel)   # relations are the robot's
        o = relations_error((res.stamps, res.robot_odometry), rel)
        out.update(trans_err_mean_m=e["trans_mean_m"], trans_err_std_m=e["trans_std_m"],
                   rot_err_mean_deg=e["rot_mean_deg"], rot_err_std_deg=e["rot_std_deg"], relations=e["n"],
                   odometry_trans_err_mean_m=o["trans_mean_m"], odometry_rot_err_mean_deg=o["rot_mean_deg"])
    else:
        out.update(trans_err_mean_m=None, trans_err_std_m=None, rot_err_mean_deg=None, rot_err_std_deg=None)
    if write_trajectory_arg(args, res.stamps, res.robot_poses):
        out["trajectory"] = str(args.trajectory)
    if args.map_prefix is not None:
        grid = build_map(res, log.scans, cfg.map.resolution, progress=args.progress, usable_range=cfg.map.usable_range)
        files = grid.save(args.map_prefix)
        out["map"] = {k: str(v) for k, v in files.items()}
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{out['scans']} scans, {out['keyframes']} keyframes, {out['loop_closures']} loop closures "
              f"({out['loop_closure_candidates']} found), {out['seconds']:.1f} s")
        if args.relations is not None:
            print(f"relations ({out['relations']}): translation {out['trans_err_mean_m']:.4f} +- "
                  f"{out['trans_err_std_m']:.4f} m, rotation {out['rot_err_mean_deg']:.3f} +- "
                  f"{out['rot_err_std_deg']:.3f} deg (raw odometry: {out['odometry_trans_err_mean_m']:.3f} m, "
                  f"{out['odometry_rot_err_mean_deg']:.2f} deg)")
        if out["map_inconsistency"] is not None:
            print(f"map inconsistency (ray-traced contradictions): {out['map_inconsistency']:.4f}")
        for k in ("trajectory", "map"):
            if k in out:
                print(f"{k}: {out[k]}")
    sys.stdout.flush()
    return 0
