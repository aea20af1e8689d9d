"""Laser SLAM 2D with fewer beams than the log has (a sensor the defaults were not built on):
every ``--step``-th beam of every scan (FR079's 360 beams at step 2: the 180 of Intel's and of the
held-out FLASER log), the defaults otherwise; Kümmerle relations error beside the full scans'
in the same run.

    .venv/bin/python benchmarks/laser2d_sparse_beams.py --log fr079 --step 2

Prints a markdown table (BENCHMARKS.md, "Laser SLAM 2D").
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from laser2d import load  # noqa: E402

from slam.datasets.carmen import LaserScan, laser_mount  # noqa: E402
from slam.evaluate import relations_error  # noqa: E402
from slam.laser2d import LaserConfig, run_laser_slam  # noqa: E402


def every_kth_beam(scan: LaserScan, step: int) -> LaserScan:
    return dataclasses.replace(scan, ranges=scan.ranges[::step], angles=scan.angles[::step],
                               angular_resolution=scan.angular_resolution * step)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", choices=("intel", "fr079"), required=True)
    ap.add_argument("--step", type=int, required=True, help="keep every k-th beam")
    args = ap.parse_args(argv)
    if args.step < 1:
        print(f"--step: must be >= 1, got {args.step}", file=sys.stderr)
        return 2
    log, odo, odo_mode, rel = load(args.log, None)
    mount = laser_mount(log.scans, log.params)
    rows = []
    for step in sorted({1, args.step}):
        scans = [every_kth_beam(s, step) for s in log.scans]
        load0, t0 = os.getloadavg()[0], time.perf_counter()
        res = run_laser_slam(scans, LaserConfig(progress=True, odometry=odo_mode), odometry=odo, mount=mount)
        e = relations_error((res.stamps, res.robot_poses), rel)
        rows.append((step, scans[0].ranges.size, e, res, time.perf_counter() - t0, load0, os.getloadavg()[0]))
    print(f"\n{args.log}, {len(log.scans)} scans, defaults\n")
    print("| beams kept | beams per scan | closures (accepted/verified) | trans err m (n) | rot err deg | seconds (load) |")
    print("|---|---|---|---|---|---|")
    for step, n, e, res, sec, l0, l1 in rows:
        print(f"| every {step} | {n} | {res.accepted_closures}/{len(res.loop_closures)} | {e['trans_mean_m']:.4f} ± "
              f"{e['trans_std_m']:.4f} ({e['n']}) | {e['rot_mean_deg']:.3f} | {sec:.0f} ({l0:.1f}-{l1:.1f}) |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
