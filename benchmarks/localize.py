"""Localization in a given map: ours (MCL and the fixed-lag smoother, slam/localize.py) against
Nav2 AMCL (the ``amcl`` package: Nav2's C++ AMCL, its beam model) in the same run, on the same
map, scans, odometry and particle budget.

    .venv/bin/python benchmarks/localize.py --maps DIR [--only intel,fr079] [--particles 2000]
                     [--min-particles 500] [--max-scans N] [--global-seeds 10] [--global-particles 50000]
                     [--kidnap-seeds 5] [--kidnap 1000,5000,2000] [--no-amcl-global] [--json FILE]

``DIR`` holds our own maps and laser SLAM trajectories (the reference) and that run's JSON (its
relations error: the 1.2x target), made by
    python -m slam laser --log data/intel_lab/intel.clf.bz2 --map DIR/intel_map --trajectory DIR/intel_traj.txt \
        --relations data/intel_lab/intel.relations --json > DIR/intel_laser.json
    python -m slam laser --log data/fr079/fr079.clf.bz2 --map DIR/fr079_map --trajectory DIR/fr079_traj.txt \
        --relations data/fr079/fr079.relations --json > DIR/fr079_laser.json
Kidnapped robot (``--kidnap-seeds``): Intel scans [0, AT) then [TO, TO + AFTER), the robot carried
from its pose at scan AT - 1 to that at scan TO without its odometry noticing
(slam.localize.kidnapped); known start; the global-localization settings (augmented MCL,
``--global-particles``); "recovered after" = scans after the jump until the estimate is within
0.5 m of the reference for good.
Relations: the Kümmerle et al. files in data/. AMCL gets Nav2's default parameters (laser: z_hit
0.5, z_short 0.05, z_max 0.05, z_rand 0.5, sigma_hit 0.2, lambda_short 0.1, 60 beams; motion:
alpha1..5 = 0.2, differential), the same known start N(odometry[0], diag(0.1, 0.1, 0.05)^2) as
ours; its global start is a Gaussian over the map (the bindings expose no uniform start):
the mean and covariance of the free cells, heading variance (2 pi)^2 / 12. ``amcl`` is GPL-3.0:
a benchmark-only dependency (pip install amcl, extra "bench"), never imported by factors/ or slam/.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from factors.grid import OccupancyGrid  # noqa: E402
from slam.commands.localize import LOST_M, read_reference, reference_at  # noqa: E402
from slam.datasets import dataset_path  # noqa: E402
from slam.datasets.carmen import laser_mount, read_carmen, read_relations, robot_poses  # noqa: E402
from slam.evaluate import relations_error  # noqa: E402
from slam.localize import LocalizeConfig, MCLConfig, ParticleCount, Recovery, localize  # noqa: E402

RUNS = {"intel": ("intel_lab/intel.clf.bz2", "intel_lab/intel.relations"),
        "fr079": ("fr079/fr079.clf.bz2", "fr079/fr079.relations")}


def slam_relations(maps: Path, name: str) -> float | None:
    """Relations error of the laser SLAM run that made the map (DIR/{name}_laser.json)."""
    f = maps / f"{name}_laser.json"
    if not f.exists():
        return None
    return float(json.loads(f.read_text())["trans_err_mean_m"])


# ---------------------------------------------------------------------- AMCL
def run_amcl(grid, scans, odometry, n_min: int, n_max: int, start, recovery: bool) -> dict:
    import amcl
    occ, free = grid.occupied(), grid.free()
    rows = np.full(occ.shape, -1, dtype=int)
    rows[free] = 0
    rows[occ] = 100
    m = amcl.create_occupancy_grid_from_list(rows.tolist(), float(grid.resolution),
                                             float(grid.origin[0]), float(grid.origin[1]))
    laser = amcl.LaserParameters(0.5, 0.05, 0.05, 0.5, 0.2, 0.1, 0.0, 60)
    motion = amcl.MotionParameters(0.2, 0.2, 0.2, 0.2, 0.2)
    a_slow, a_fast = (0.001, 0.1) if recovery else (0.0, 0.0)
    f = amcl.AMCL(n_min, n_max, a_slow, a_fast, motion, laser, "differential")
    f.set_map(m)
    f.set_laser_pose(amcl.Vector3D(0.0, 0.0, 0.0))
    if start is None:      # a Gaussian over the free cells (no uniform start in the bindings)
        ii, jj = np.nonzero(free)
        x = grid.origin[0] + (jj + 0.5) * grid.resolution
        y = grid.origin[1] + (ii + 0.5) * grid.resolution
        mean, cov = (x.mean(), y.mean(), 0.0), (x.var(), y.var(), (2 * np.pi) ** 2 / 12)
    else:
        mean, cov = tuple(start), (0.1 ** 2, 0.1 ** 2, 0.05 ** 2)
    f.set_initial_pose(amcl.Vector3D(*map(float, mean)), amcl.create_diagonal_covariance(*map(float, cov)))
    poses = np.empty((len(scans), 3))
    t_update = 0.0
    t0 = time.perf_counter()
    for i, s in enumerate(scans):
        r = np.minimum(s.ranges, s.max_range)
        scan = amcl.create_laser_scan_from_list(np.c_[r, s.angles].tolist(), float(s.max_range))
        odo = amcl.Vector3D(*map(float, odometry[i]))
        t1 = time.perf_counter()
        f.update(scan, odo)
        t_update += time.perf_counter() - t1
        p = f.get_pose_mean()
        poses[i] = (p.x, p.y, p.theta)
    return {"poses": poses, "seconds": time.perf_counter() - t0, "update_seconds": t_update}


# ---------------------------------------------------------------------- ours
def run_ours(grid, scans, odometry, n_min: int, n_max: int, start, method: str, recovery: bool,
             seed: int = 0) -> dict:
    cfg = LocalizeConfig(mcl=MCLConfig(count=ParticleCount(min_particles=n_min, max_particles=n_max),
                                       recovery=Recovery(enabled=recovery), seed=seed, progress=False),
                         method=method)
    loc = localize(grid, scans, odometry, cfg, start=start)
    r = loc.result
    return {"poses": r.poses, "seconds": r.seconds, "update_seconds": r.seconds,
            "particles_mean": float(np.mean(r.particles[r.particles > 0])) if (r.particles > 0).any() else 0.0,
            "calibration_seconds": loc.calibration.get("seconds", 0.0), "params": loc.calibration.get("params")}


# ---------------------------------------------------------------------- metrics
def metrics(run: dict, stamps, times, rel, ref, mount: np.ndarray) -> dict:
    """Relations error and reference RMSE / lost scans of a run's laser poses, in the robot's frame
    (relations and the reference trajectory are the robot's; ``mount``: the laser on the robot)."""
    poses = robot_poses(run["poses"], mount)
    e = relations_error((stamps, poses), rel)
    rp = reference_at(ref[0], ref[1], times)
    ok = np.isfinite(rp[:, 0])
    err = np.hypot(*(poses[ok, :2] - rp[ok, :2]).T)
    lost = np.zeros(len(times), bool)
    lost[ok] = err > LOST_M
    stays = np.flatnonzero(lost)
    return {"trans_mean_m": e["trans_mean_m"], "trans_std_m": e["trans_std_m"], "rot_mean_deg": e["rot_mean_deg"],
            "ref_rmse_m": float(np.sqrt(np.mean(err ** 2))), "lost": int(lost.sum()),
            "lost_fraction": float(lost.mean()), "first_lost": int(stays[0]) if stays.size else None,
            "converged_after": int(stays[-1] + 1) if stays.size else 0,
            "ms_per_scan": 1e3 * run["update_seconds"] / len(times),
            "realtime": float(times[-1] - times[0]) / run["seconds"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--maps", type=Path, required=True, help="folder with {name}_map.yaml and {name}_traj.txt")
    ap.add_argument("--only", default="intel,fr079")
    ap.add_argument("--particles", type=int, default=2000)
    ap.add_argument("--min-particles", type=int, default=500)
    ap.add_argument("--max-scans", type=int, default=None)
    ap.add_argument("--global-seeds", type=int, default=0, help="global localization on Intel, this many seeds")
    ap.add_argument("--global-particles", type=int, default=50000)
    ap.add_argument("--global-method", choices=("mcl", "graph"), default="graph",
                    help="the estimate measured for global localization (the CLI's --global default: graph)")
    ap.add_argument("--kidnap-seeds", type=int, default=0, help="kidnapped robot on Intel, this many seeds")
    ap.add_argument("--kidnap", default="1000,5000,2000", help="AT,TO,AFTER scans of the kidnapping")
    ap.add_argument("--no-amcl-global", action="store_true")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    import amcl  # noqa: F401  (fail early: pip install amcl)
    out: dict = {"load_average_start": os.getloadavg()[0], "particles": [args.min_particles, args.particles]}
    for name in [n for n in args.only.split(",") if n]:
        log, rel, stamps, times, odo, grid, ref = load_run(name, args)
        rows = {}
        for label, fn in (("AMCL (Nav2, C++)", lambda: run_amcl(grid, log.scans, odo, args.min_particles,
                                                                args.particles, odo[0], False)),
                          ("ours MCL", lambda: run_ours(grid, log.scans, odo, args.min_particles,
                                                        args.particles, odo[0], "mcl", False)),
                          ("ours graph", lambda: run_ours(grid, log.scans, odo, args.min_particles,
                                                          args.particles, odo[0], "graph", False))):
            run = fn()
            rows[label] = {**metrics(run, stamps, times, rel, ref, laser_mount(log.scans, log.params)),
                           **{k: v for k, v in run.items() if k in ("particles_mean", "params", "calibration_seconds")}}
            print(f"{name} {label}: {json.dumps(rows[label])}", file=sys.stderr, flush=True)
        out[name] = {"scans": len(times), "duration_s": float(times[-1] - times[0]), "rows": rows,
                     "load_average": os.getloadavg()[0]}
        out[name]["slam_relations_m"] = slam_relations(args.maps, name)
        print_table(name, out[name])
    if args.kidnap_seeds:
        out["kidnapped"] = run_kidnapped(args)
    if args.global_seeds:
        out["global"] = run_global(args)
    out["load_average_end"] = os.getloadavg()[0]
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1, default=float))
    return 0


def load_run(name: str, args):
    """(log, relations, stamps, times, odometry, map grid, reference) of one log of ``RUNS``."""
    log_file, rel_file = RUNS[name]
    log = read_carmen(dataset_path(*log_file.split("/")), max_scans=args.max_scans)
    rel = read_relations(dataset_path(*rel_file.split("/")))
    stamps = [s.stamp for s in log.scans]
    rel = rel.within(stamps) if args.max_scans else rel
    times = np.array([s.time for s in log.scans])
    odo = np.array([s.pose for s in log.scans])
    grid = OccupancyGrid.load(args.maps / f"{name}_map.yaml")
    ref = read_reference(args.maps / f"{name}_traj.txt")
    return log, rel, stamps, times, odo, grid, ref


def run_global(args) -> dict:
    name = "intel"
    log, rel, stamps, times, odo, grid, ref = load_run(name, args)
    res = {"ours": [], "amcl": None}
    for seed in range(args.global_seeds):
        run = run_ours(grid, log.scans, odo, args.min_particles, args.global_particles, None,
                       args.global_method, True, seed)
        m = metrics(run, stamps, times, rel, ref, laser_mount(log.scans, log.params))
        res["ours"].append(m)
        print(f"global seed {seed}: converged after {m['converged_after']} scans, lost {m['lost']}, "
              f"{m['ms_per_scan']:.2f} ms/scan", file=sys.stderr, flush=True)
    if not args.no_amcl_global:
        run = run_amcl(grid, log.scans, odo, args.min_particles, args.global_particles, None, True)
        res["amcl"] = metrics(run, stamps, times, rel, ref, laser_mount(log.scans, log.params))
    ok = [m["converged_after"] <= 300 for m in res["ours"]]
    print(f"\n### Global localization, Intel ({args.global_particles} particles max, uniform start)\n")
    print("| run | converged after (scans) | scans > 0.5 m off (whole log) | relations error (m) | ms/scan |")
    print("|---|---|---|---|---|")
    for s, m in enumerate(res["ours"]):
        print(f"| ours {args.global_method} seed {s} | {m['converged_after']} | {m['lost']} | {m['trans_mean_m']:.4f} | {m['ms_per_scan']:.2f} |")
    if res["amcl"] is not None:
        m = res["amcl"]
        print(f"| AMCL | {m['converged_after']} | {m['lost']} | {m['trans_mean_m']:.4f} | {m['ms_per_scan']:.2f} |")
    print(f"\nours converged within 300 scans (and never more than {LOST_M} m off afterwards) in "
          f"{sum(ok)} of {len(ok)} seeds")
    return res


def run_kidnapped(args) -> dict:
    """The kidnapped robot on Intel (module doc): ours over ``--kidnap-seeds`` seeds, AMCL once."""
    from slam.localize import kidnapped
    at, to, after = (int(v) for v in args.kidnap.split(","))
    sub = argparse.Namespace(**{**vars(args), "max_scans": to + after})
    log, rel, stamps, times, odo, grid, ref = load_run("intel", sub)
    scans, kodo, order = kidnapped(log.scans, odo, at, to)
    ktimes = times[order]
    rp = reference_at(ref[0], ref[1], ktimes)
    jump = float(np.hypot(*(rp[at, :2] - rp[at - 1, :2])))

    def recovery(poses: np.ndarray) -> dict:
        err = np.hypot(*(poses[:, :2] - rp[:, :2]).T)
        off = np.flatnonzero(err[at:] > LOST_M)
        return {"lost_before": int((err[:at] > LOST_M).sum()),
                "recovered_after": int(off[-1] + 1) if off.size else 0,
                "recovered": bool(not off.size or off[-1] + 1 < len(err) - at)}

    res = {"at": at, "to": to, "after": after, "jump_m": jump, "ours": [], "amcl": None}
    for seed in range(args.kidnap_seeds):
        run = run_ours(grid, scans, kodo, args.min_particles, args.global_particles, kodo[0], "mcl", True, seed)
        r = {**recovery(run["poses"]), "ms_per_scan": 1e3 * run["seconds"] / len(scans)}
        res["ours"].append(r)
        print(f"kidnapped seed {seed}: {json.dumps(r)}", file=sys.stderr, flush=True)
    if not args.no_amcl_global:
        run = run_amcl(grid, scans, kodo, args.min_particles, args.global_particles, kodo[0], True)
        res["amcl"] = {**recovery(run["poses"]), "ms_per_scan": 1e3 * run["update_seconds"] / len(scans)}
        print(f"kidnapped AMCL: {json.dumps(res['amcl'])}", file=sys.stderr, flush=True)
    print(f"\n### Kidnapped robot, Intel: scans 0-{at - 1}, then from scan {to} (a {jump:.1f} m jump the "
          f"odometry does not see), {after} scans after; up to {args.global_particles} particles, augmented MCL\n")
    print("| run | lost before the jump | recovered after (scans) | ms/scan |")
    print("|---|---|---|---|")
    for s, m in enumerate(res["ours"]):
        rec = m["recovered_after"] if m["recovered"] else f"not within {after}"
        print(f"| ours MCL seed {s} | {m['lost_before']} | {rec} | {m['ms_per_scan']:.2f} |")
    if res["amcl"] is not None:
        m = res["amcl"]
        rec = m["recovered_after"] if m["recovered"] else f"not within {after}"
        print(f"| AMCL | {m['lost_before']} | {rec} | {m['ms_per_scan']:.2f} |")
    return res


def print_table(name: str, r: dict) -> None:
    rows = r["rows"]
    amcl_row = rows["AMCL (Nav2, C++)"]
    print(f"\n### {name}: {r['scans']} scans, {r['duration_s']:.0f} s of log, load average {r['load_average']:.1f}\n")
    print("| method | relations error (m) | rotation (deg) | RMSE vs reference (m) | lost (> 0.5 m) | "
          "ms per scan | x real time | error / AMCL | time / AMCL |")
    print("|---|---|---|---|---|---|---|---|---|")
    for label, m in rows.items():
        print(f"| {label} | {m['trans_mean_m']:.4f} ± {m['trans_std_m']:.4f} | {m['rot_mean_deg']:.3f} | "
              f"{m['ref_rmse_m']:.3f} | {m['lost']} ({100 * m['lost_fraction']:.2f} %) | {m['ms_per_scan']:.2f} | "
              f"{m['realtime']:.0f} | {m['trans_mean_m'] / amcl_row['trans_mean_m']:.2f} | "
              f"{m['ms_per_scan'] / amcl_row['ms_per_scan']:.2f} |")
    slam = r.get("slam_relations_m")
    if slam is None:
        print(f"\nour laser SLAM on this log: no {name}_laser.json in --maps")
        return
    best = min(rows["ours MCL"]["trans_mean_m"], rows["ours graph"]["trans_mean_m"])
    print(f"\nour laser SLAM on this whole log (the run that made the map): {slam:.4f} m (target: within 1.2x = "
          f"{1.2 * slam:.4f} m); ours graph / SLAM = {rows['ours graph']['trans_mean_m'] / slam:.2f}, "
          f"ours MCL / SLAM = {rows['ours MCL']['trans_mean_m'] / slam:.2f} (best {best / slam:.2f})")


if __name__ == "__main__":
    sys.exit(main())
