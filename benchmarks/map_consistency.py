"""Benchmark: the ground-truth-free map consistency score (slam.consistency.map_inconsistency)
on the real CARMEN logs, next to the relations error where the log has relations.

    # 1. the SLAM trajectories (one run per log, the defaults; TUM files)
    .venv/bin/python -m slam laser --log data/intel_lab/intel.clf.bz2 --relations data/intel_lab/intel.relations --trajectory out/consistency/intel.txt
    .venv/bin/python -m slam laser --log data/fr079/fr079.clf.bz2 --relations data/fr079/fr079.relations --trajectory out/consistency/fr079.txt
    .venv/bin/python -m slam laser --log data/mit_csail/mit-csail.clf.bz2 --trajectory out/consistency/mit.txt
    .venv/bin/python -m slam laser --log data/fr_clinic/fr-clinic_robotlaser.clf.bz2 --trajectory out/consistency/clinic.txt
    .venv/bin/python -m slam laser --log data/fr101/freiburg-101-corrected.log.gz --odometry odom --trajectory out/consistency/fr101.txt
    # 2. the table (+ PNGs of the contradicting end points; --breakdown 250,20: where they are)
    .venv/bin/python benchmarks/map_consistency.py --trajectories out/consistency --plots out/consistency

Rows per log: the SLAM trajectory; the same with its second half turned by 2 and by 5 degrees
about its middle pose (a loop left open: doubled walls); raw odometry; the GMapping-corrected
log's own poses where the data has one (a reference map on its own, sparser scan set), and ours
on that same scan set (a floor of the log's own: what a reference SLAM leaves contradicted by
people, doors, see-through surfaces). The corrected scans are found in the raw log by their
ranges, so each keeps its raw time stamp (MIT CSAIL's corrected log prints 6 digits). The score must rank
them as the relations do. Three scores per row: the default (each end point's own beam
uncertainty, end points the scans of their own time contradict not tested), the same before that
own-time test (``ConsistencyConfig(own_time_test=False)``) and the former fixed 0.2 m surface
margin (``ConsistencyConfig(surface_margin=0.2, own_time_test=False)``). PNGs: the end points, the
contradicting ones coloured by the time of their scan, for the default and the previous score.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from slam.consistency import ConsistencyConfig, breakdown, inconsistency_report   # noqa: E402
from slam.datasets import data_root                 # noqa: E402
from slam.datasets.carmen import laser_mount, laser_poses, read_carmen, read_relations, robot_poses   # noqa: E402
from slam.evaluate import relations_error            # noqa: E402
from slam.laser2d import odometry_at_scans           # noqa: E402
from slam.se2 import compose, relative_pose          # noqa: E402
from slam.trajectory import read_trajectory          # noqa: E402

# name: (log, odometry source, relations, GMapping-corrected log)
LOGS = {
    "intel": ("intel_lab/intel.clf.bz2", "flaser", "intel_lab/intel.relations", "intel_lab/intel-corrected.log.gz"),
    "fr079": ("fr079/fr079.clf.bz2", "flaser", "fr079/fr079.relations", "fr079/freiburg-079-corrected.log.gz"),
    "mit": ("mit_csail/mit-csail.clf.bz2", "flaser", None, "mit_csail/csail-corrected.log.gz"),
    "clinic": ("fr_clinic/fr-clinic_robotlaser.clf.bz2", "flaser", None, None),
    "fr101": ("fr101/freiburg-101-corrected.log.gz", "odom", None, "fr101/freiburg-101-corrected.log.gz"),
}
TURNS_DEG = (2.0, 5.0)
BLOCK_S = ConsistencyConfig().gap   # the score's "far apart in time" block (s)
PREVIOUS = ConsistencyConfig(own_time_test=False)   # the score before the own-time test
FORMER = ConsistencyConfig(surface_margin=0.2, own_time_test=False)   # ... and before the beam uncertainty


def raw_indices(raw: list, corrected: list) -> tuple[np.ndarray, np.ndarray]:
    """(indices into ``raw``, indices into ``corrected``) of the corrected log's scans found in the
    raw log by their ranges (same beam count, equal to the log's 0.01 m print precision)."""
    where: dict = {}
    for i, s in enumerate(raw):
        where.setdefault((s.ranges.size, np.round(s.ranges, 2).tobytes()), i)
    pairs = [(where[k], j) for j, s in enumerate(corrected)
             if (k := (s.ranges.size, np.round(s.ranges, 2).tobytes())) in where]
    if not pairs:
        raise ValueError("no scan of the corrected log is found in the raw log")
    return np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])


def per_block(report, t0: float, gap: float) -> dict[int, tuple[int, int]]:
    """{block: (tested, contradicting)} of the end points, by their scan's time in ``gap``-second blocks."""
    b = ((report.times - t0) // gap).astype(int)
    return {int(k): (int((report.tested_mask & (b == k)).sum()), int((report.contradicts & (b == k)).sum()))
            for k in np.unique(b)}


def turn_second_half(poses: np.ndarray, deg: float) -> np.ndarray:
    n = len(poses) // 2
    out = poses.copy()
    out[n:] = compose(poses[n] + np.array([0.0, 0.0, np.radians(deg)]), relative_pose(poses[n], poses[n:]))
    return out


def plot(report, path: Path, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(9, 9))
    ok = report.tested_mask & ~report.contradicts
    ax.scatter(*report.points[~report.tested_mask].T, s=0.02, c="0.7")
    ax.scatter(*report.points[ok].T, s=0.02, c="k")
    c = report.contradicts
    sc = ax.scatter(*report.points[c].T, s=0.2, c=(report.times[c] - report.times.min()) / 60.0, cmap="jet")
    fig.colorbar(sc, ax=ax, shrink=0.6, label="time of the contradicted end point's scan (min)")
    ax.set_aspect("equal")
    ax.set_title(f"{title}: {report.inconsistency:.3f} of tested end points contradicted (coloured; "
                 f"black: tested, grey: not)", fontsize=9)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def print_breakdown(name: str, report, scan_times: np.ndarray, spec: str, regions: int = 15) -> None:
    every, cell = spec.split(",")
    by_scans, by_region = breakdown(report, scan_times, int(every), float(cell))
    print(f"\n{name}: contradictions per {every} scans (of the contradicted end point)\n"
          "| scans | tested | contradicting | rate | share |\n|---|---|---|---|---|")
    for b in by_scans:
        print(f"| {b['first']}-{b['last']} | {b['tested']} | {b['contradicting']} | {b['rate']:.3f} | {b['share']:.3f} |")
    print(f"\n{name}: the {regions} regions of {cell} m with the most contradictions (lower-left corner)\n"
          "| x, y m | tested | contradicting | rate | share |\n|---|---|---|---|---|")
    for b in by_region[:regions]:
        print(f"| {b['x']:.0f}, {b['y']:.0f} | {b['tested']} | {b['contradicting']} | {b['rate']:.3f} | {b['share']:.3f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trajectories", type=Path, required=True, help="folder with <name>.txt TUM files")
    ap.add_argument("--plots", type=Path, default=None, help="write <name>_consistency.png here")
    ap.add_argument("--only", default=",".join(LOGS), help="comma-separated subset of " + ",".join(LOGS))
    ap.add_argument("--breakdown", default=None, metavar="SCANS,METRES",
                    help="also print where the SLAM row's contradictions are: per SCANS scans and per METRES m "
                         "square region (slam.consistency.breakdown), e.g. 250,20")
    args = ap.parse_args()
    rows = []
    for name in args.only.split(","):
        log_path, odo_src, rel_path, corrected = LOGS[name]
        log = read_carmen(data_root() / log_path)
        stamps = log.stamps()
        rel = read_relations(data_root() / rel_path) if rel_path else None
        traj = read_trajectory(args.trajectories / f"{name}.txt")
        mount = laser_mount(log.scans, log.params)
        slam = laser_poses(traj.pose2(), mount)   # the CLI writes the robot's poses; rays start at the laser
        if len(slam) != len(log.scans) or np.abs(traj.times - np.array([s.time for s in log.scans])).max() > 1e-5:
            raise ValueError(f"{args.trajectories / (name + '.txt')}: not one pose per scan of {log_path}")
        if odo_src == "odom":
            odo = odometry_at_scans(log.scans, np.array([o.time for o in log.odometry]),
                                    np.array([o.pose for o in log.odometry]).reshape(-1, 3), "odom", mount)
        else:
            odo = np.array([s.pose for s in log.scans])
        cases = [("SLAM", log.scans, slam, stamps)]
        cases += [(f"SLAM, 2nd half +{deg:g} deg", log.scans, turn_second_half(slam, deg), stamps) for deg in TURNS_DEG]
        cases.append(("raw odometry", log.scans, odo, stamps))
        if corrected:
            clog = read_carmen(data_root() / corrected)
            ri, ci = raw_indices(log.scans, clog.scans)
            sub = [log.scans[i] for i in ri]
            print(f"{name}: {len(ri)} of {len(clog.scans)} corrected scans found in the raw log", file=sys.stderr)
            cases.append(("GMapping log (its scans)", sub, np.array([clog.scans[j].pose for j in ci]), None))
            cases.append(("SLAM on GMapping's scans", sub, slam[ri], None))
        blocks: dict = {}
        for label, scans, poses, st in cases:
            t0 = time.perf_counter()
            r = inconsistency_report(scans, poses)
            dt = time.perf_counter() - t0
            before = inconsistency_report(scans, poses, PREVIOUS)
            former = inconsistency_report(scans, poses, FORMER).inconsistency
            err = None
            if rel is not None and st is not None:
                e = relations_error((st, robot_poses(poses, mount)), rel)
                err = (e["trans_mean_m"], e["rot_mean_deg"])
            if "GMapping" in label:
                blocks[label] = per_block(r, log.scans[0].time, BLOCK_S)
            rows.append((name, label, r.inconsistency, before.inconsistency, former, r.tested, before.tested,
                         r.end_points, r.scans_used, err, dt))
            print(f"{name} {label}: {r.inconsistency:.4f} (before the own-time test {before.inconsistency:.4f}, "
                  f"former {former:.4f}; {dt:.1f} s)", file=sys.stderr)
            if args.breakdown and label == "SLAM":
                print_breakdown(name, r, np.array([s.time for s in scans]), args.breakdown)
            if args.plots is not None and label == "SLAM":
                args.plots.mkdir(parents=True, exist_ok=True)
                plot(r, args.plots / f"{name}_consistency.png", f"{name} (sensor-slam laser)")
                plot(before, args.plots / f"{name}_consistency_before.png",
                     f"{name} (sensor-slam laser), before the own-time test")
            if args.plots is not None and label == f"SLAM, 2nd half +{TURNS_DEG[-1]:g} deg":
                plot(r, args.plots / f"{name}_turned_consistency.png", f"{name}, {label[6:]}")
        if len(blocks) == 2:
            g, o = blocks["GMapping log (its scans)"], blocks["SLAM on GMapping's scans"]
            print(f"\n{name}, GMapping's scans, per {BLOCK_S:g} s block: tested / contradicting / rate, "
                  "GMapping's poses | ours")
            for k in sorted(set(g) | set(o)):
                a, b = g.get(k, (0, 0)), o.get(k, (0, 0))
                print(f"  {k:3d} ({k * BLOCK_S:5.0f} s)  {a[0]:7d} {a[1]:6d} {a[1] / max(a[0], 1):.3f} | "
                      f"{b[0]:7d} {b[1]:6d} {b[1] / max(b[0], 1):.3f}")
    print(f"\nload average {os.getloadavg()[0]:.2f} (2 cores)")
    print("| log | poses | map_inconsistency | before the own-time test | former (0.2 m margin) | tested end points "
          "(before) | of end points | scans used | relations error m / deg | seconds |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for n, label, inc, prev, old, nt, nt_prev, ne, ns, err, dt in rows:
        e = f"{err[0]:.4f} / {err[1]:.3f}" if err else "-"
        print(f"| {n} | {label} | {inc:.4f} | {prev:.4f} | {old:.4f} | {nt} ({nt_prev}) | {ne} | {ns} | {e} | {dt:.1f} |")


if __name__ == "__main__":
    main()
