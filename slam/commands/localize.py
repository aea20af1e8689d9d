"""``sensor-slam localize``: localize a CARMEN log in a given map (ROS map_server YAML + PGM):
Monte Carlo localization or the fixed-lag smoother started from it (slam/localize.py)."""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from slam.commands._common import (add_progress_arg, add_trajectory_args, check_input_file, check_outputs,
                                   reading, write_trajectory_arg)


def register(sub) -> None:
    p = sub.add_parser("localize", help="localize a CARMEN log in a given map (MCL / fixed-lag smoother)")
    p.add_argument("--map", dest="map_yaml", type=Path, required=True, help="ROS map_server YAML (+ its PGM)")
    p.add_argument("--log", type=Path, required=True, help="CARMEN log (.clf/.log, optionally .bz2/.gz)")
    p.add_argument("--model", choices=("field", "beam"), default="field",
                   help="measurement model: likelihood field (default) or beam model (ray cast)")
    p.add_argument("--method", choices=("mcl", "graph"), default=None,
                   help="mcl: Monte Carlo localization; graph: fixed-lag smoother over odometry and "
                        "scan-to-map factors, started from MCL once it has converged (default: mcl, "
                        "graph with --global)")
    p.add_argument("--global", dest="global_start", action="store_true",
                   help="global localization: particles uniform over free space (augmented MCL), the "
                        "smoother beside it reports the pose once MCL has converged (--method graph)")
    p.add_argument("--start", type=float, nargs=3, default=None, metavar=("X", "Y", "THETA"),
                   help="known start pose in the map (default: the log's first odometry pose)")
    p.add_argument("--particles", type=int, default=None,
                   help="maximum particle count (KLD-sampling; default 2000, 50000 with --global)")
    p.add_argument("--min-particles", type=int, default=500, help="minimum particle count (default 500)")
    p.add_argument("--recovery", action="store_true",
                   help="augmented MCL's random particles also when tracking (always on with --global)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the filter")
    p.add_argument("--relations", type=Path, default=None,
                   help="Kümmerle et al. relations file: report the relations error")
    p.add_argument("--reference", type=Path, default=None,
                   help="reference trajectory of the robot (TUM, or 'timestamp x y theta', e.g. "
                        "`sensor-slam laser --trajectory`): RMSE and lost fraction")
    p.add_argument("--max-scans", type=int, default=None, help="use only the first N laser scans")
    p.add_argument("--json", action="store_true", help="print one JSON object with the results")
    add_trajectory_args(p)
    p.add_argument("--plot", type=Path, default=None, help="PNG of the particle cloud over the map at a few instants")
    add_progress_arg(p)
    p.set_defaults(func=run)


LOST_M = 0.5


def read_reference(path: Path):
    """(times, poses (N, 3)) of a TUM file or a plain 'timestamp x y theta' file."""
    from slam.trajectory import read_trajectory
    with open(path) as f:
        first = next((ln for ln in f if ln.strip() and not ln.lstrip().startswith("#")), "")
    fmt = "tum" if len(first.split()) == 8 else "plain"
    tr = read_trajectory(path, fmt)
    return tr.times, tr.pose2()


def reference_at(ref_times, ref_poses, times):
    """Reference poses at ``times`` (linear interpolation, headings unwrapped); NaN outside."""
    import numpy as np

    from factors.detection import wrap_angle
    t = np.asarray(ref_times, dtype=float)
    order = np.argsort(t)
    t, p = t[order], ref_poses[order]
    out = np.stack([np.interp(times, t, p[:, 0]), np.interp(times, t, p[:, 1]),
                    wrap_angle(np.interp(times, t, np.unwrap(p[:, 2])))], axis=1)
    out[(times < t[0] - 1e-6) | (times > t[-1] + 1e-6)] = np.nan
    return out


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from factors.grid import OccupancyGrid
    from slam.datasets.carmen import laser_mount, laser_poses, read_carmen, read_relations, robot_poses
    from slam.evaluate import relations_error
    from slam.localize import (LocalizeConfig, MCLConfig, ParticleCount, Recovery, SensorConfig, localize)
    from slam.localize_plots import plot_particles, snapshot_indices

    if args.max_scans is not None and args.max_scans < 1:
        raise ValueError(f"--max-scans: must be >= 1, got {args.max_scans}")
    n_max = args.particles if args.particles is not None else (50000 if args.global_start else 2000)
    if n_max < 1 or args.min_particles < 1 or args.min_particles > n_max:
        raise ValueError(f"--particles / --min-particles: need 1 <= {args.min_particles} <= {n_max}")
    if args.global_start and args.start is not None:
        raise ValueError("--global and --start: give one of them")
    if args.method is None:
        args.method = "graph" if args.global_start else "mcl"
    check_outputs(args, plot="--plot")
    for path, flag in ((args.relations, "--relations"), (args.reference, "--reference"), (args.map_yaml, "--map")):
        check_input_file(path, flag)
    with reading(args.map_yaml, "--map"):
        grid = OccupancyGrid.load(args.map_yaml)
    with reading(args.log, "--log"):
        log = read_carmen(args.log, max_scans=args.max_scans)
    if not log.scans:
        raise ValueError(f"--log {args.log}: no FLASER / ROBOTLASER1 line")
    ref = None
    if args.reference is not None:
        with reading(args.reference, "--reference"):
            ref = read_reference(args.reference)
    rel = None
    if args.relations is not None:
        with reading(args.relations, "--relations"):
            rel = read_relations(args.relations)

    scans = log.scans
    odometry = np.array([s.pose for s in scans]).reshape(-1, 3)
    times = np.array([s.time for s in scans])
    start = None if args.global_start else (np.array(args.start) if args.start is not None else odometry[0])
    cfg = LocalizeConfig(
        sensor=SensorConfig(model=args.model),
        mcl=MCLConfig(count=ParticleCount(min_particles=args.min_particles, max_particles=n_max),
                      recovery=Recovery(enabled=args.global_start or args.recovery),
                      seed=args.seed, progress=args.progress),
        method=args.method)
    snaps = snapshot_indices(len(scans), args.global_start) if args.plot is not None else ()
    loc = localize(grid, scans, odometry, cfg, start=start, snapshots=snaps)
    res = loc.result
    mount = laser_mount(scans, log.params)   # the filter tracks the laser; relations, reference and
    robot = robot_poses(res.poses, mount)    # --trajectory are the robot's poses

    duration = float(times[-1] - times[0])
    out = {"log": str(args.log), "map": str(args.map_yaml), "model": args.model, "method": args.method,
           "global": bool(args.global_start), "scans": len(scans), "seconds": round(res.seconds, 3),
           "ms_per_scan": round(1e3 * res.seconds / len(scans), 3),
           "realtime_factor": round(duration / res.seconds, 2) if res.seconds > 0 else None,
           "load_average": round(os.getloadavg()[0], 2),
           "particles_mean": float(np.mean(res.particles[res.particles > 0])) if (res.particles > 0).any() else 0.0,
           "particles_max": int(res.particles.max()), "injected": int(res.stats.get("injected", 0)),
           "calibration": loc.calibration.get("params"), "graph_from_scan": res.stats.get("graph_from_scan"),
           "graph_restarts": res.stats.get("graph_restarts"), "graph_searches": res.stats.get("graph_searches")}
    conv = np.asarray(res.converged, bool)
    out["filter_converged_after_scans"] = _stays(conv)
    out.update(trans_err_mean_m=None, trans_err_std_m=None, rot_err_mean_deg=None, rot_err_std_deg=None,
               ref_rmse_m=None, lost_fraction=None, converged_after_scans=None)
    if rel is not None:
        r = rel.within(res.stamps) if args.max_scans is not None else rel
        e = relations_error((res.stamps, robot), r)
        out.update(trans_err_mean_m=e["trans_mean_m"], trans_err_std_m=e["trans_std_m"],
                   rot_err_mean_deg=e["rot_mean_deg"], rot_err_std_deg=e["rot_std_deg"], relations=e["n"])
    if ref is not None:
        rp = reference_at(ref[0], ref[1], times)
        ok = np.isfinite(rp[:, 0])
        if not ok.any():
            raise ValueError(f"--reference {args.reference}: no timestamp overlaps the log's")
        err = np.hypot(*(robot[ok, :2] - rp[ok, :2]).T)
        lost = err > LOST_M
        out.update(ref_rmse_m=float(np.sqrt(np.mean(err ** 2))), lost_fraction=float(lost.mean()),
                   lost_scans=int(lost.sum()), first_lost_scan=int(np.flatnonzero(ok)[np.argmax(lost)]) if lost.any() else None,
                   reference_scans=int(ok.sum()))
        if args.global_start:
            good = np.zeros(len(scans), bool)
            good[ok] = ~lost
            out["converged_after_scans"] = _stays(good)
    elif args.global_start:
        out["converged_after_scans"] = out["filter_converged_after_scans"]
    if write_trajectory_arg(args, res.stamps, robot):
        out["trajectory"] = str(args.trajectory)
    if args.plot is not None and res.snapshots:
        rp = reference_at(ref[0], ref[1], times) if ref is not None else None
        out["plot"] = str(plot_particles(args.plot, grid, res.snapshots, res.poses,
                                         None if rp is None else laser_poses(rp, mount),
                                         title=f"{Path(args.log).name}: {args.method}, {args.model}"))
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{out['scans']} scans in {out['seconds']:.1f} s ({out['ms_per_scan']:.2f} ms/scan, "
              f"{out['realtime_factor']}x real time), {out['particles_mean']:.0f} particles on average")
        if out["trans_err_mean_m"] is not None:
            print(f"relations ({out['relations']}): translation {out['trans_err_mean_m']:.4f} +- "
                  f"{out['trans_err_std_m']:.4f} m, rotation {out['rot_err_mean_deg']:.3f} deg")
        if out["ref_rmse_m"] is not None:
            print(f"reference: RMSE {out['ref_rmse_m']:.3f} m, lost (> {LOST_M} m) in "
                  f"{100 * out['lost_fraction']:.2f} % of the scans")
        if out["converged_after_scans"] is not None or args.global_start:
            print(f"converged after {out['converged_after_scans']} scans")
        for k in ("trajectory", "plot"):
            if k in out:
                print(f"{k}: {out[k]}")
    sys.stdout.flush()
    return 0


def _stays(flags) -> int | None:
    """First index from which every flag is True (None if the last one is False)."""
    import numpy as np
    flags = np.asarray(flags, bool)
    if flags.size == 0 or not flags[-1]:
        return None
    bad = np.flatnonzero(~flags)
    return int(bad[-1] + 1) if bad.size else 0
