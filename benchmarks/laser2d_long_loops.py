"""Laser SLAM 2D, held-out proxy for logs whose loops are long (issue 9: the CARMEN FLASER log
with large corridor loops): loop closing only against keyframes at least ``--min-gap`` older,
so that every closure comes after a long excursion. Ours (loop matches judged on the beams the
submap could see, the default) against the previous rule (mean inlier responsibility over all
beams, ``LoopConfig(overlap_quality=False)``), same log, same run; Kümmerle relations error
(all / long > 120 s), ``map_inconsistency``, loop-search counts. The gap is the proxy's, not a
default: the defaults are unchanged.

    .venv/bin/python benchmarks/laser2d_long_loops.py --log intel --min-gap 600
    .venv/bin/python benchmarks/laser2d_long_loops.py --log fr079 --min-gap 300

Prints a markdown table (BENCHMARKS.md, "Laser SLAM 2D").
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from laser2d import load, split_relations  # noqa: E402

from slam.consistency import map_inconsistency  # noqa: E402
from slam.datasets.carmen import laser_mount  # noqa: E402
from slam.evaluate import relations_error  # noqa: E402
from slam.laser2d import LaserConfig, run_laser_slam  # noqa: E402
from slam.loops2d import LoopConfig  # noqa: E402

RULES = {"seen beams (ours)": True, "all beams (previous)": False}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", choices=("intel", "fr079"), required=True)
    ap.add_argument("--min-gap", type=int, required=True, help="closures only against keyframes this much older")
    ap.add_argument("--max-scans", type=int, default=None)
    args = ap.parse_args(argv)
    if args.min_gap < 1:
        print(f"--min-gap: must be >= 1, got {args.min_gap}", file=sys.stderr)
        return 2
    log, odo, odo_mode, rel = load(args.log, args.max_scans)
    rows = []
    for name, seen in RULES.items():
        cfg = LaserConfig(progress=True, odometry=odo_mode,
                          loops=replace(LoopConfig(), min_gap=args.min_gap, overlap_quality=seen))
        load0, t0 = os.getloadavg()[0], time.perf_counter()
        res = run_laser_slam(log.scans, cfg, odometry=odo, mount=laser_mount(log.scans, log.params))
        sec, load1 = time.perf_counter() - t0, os.getloadavg()[0]
        errs = {k: relations_error((res.stamps, res.robot_poses), r) for k, r in split_relations(rel).items() if len(r.t1)}
        inc = map_inconsistency(log.scans, np.asarray(res.poses), progress=False)
        s = res.stats
        rows.append((name, s, res, errs, inc, sec, load0, load1))
        print(f"{name}: {errs['all']['trans_mean_m']:.4f} m, {sec:.0f} s", file=sys.stderr)
    print(f"{args.log}, `LoopConfig(min_gap={args.min_gap})`, {len(log.scans)} scans\n")
    print("| loop-match quality | tries: weak / ridge / gated out | closures (accepted/verified) "
          "| trans err m, all (n) | long > 120 s | `map_inconsistency` | seconds (load) |")
    print("|---|---|---|---|---|---|---|")
    for name, s, res, errs, inc, sec, load0, load1 in rows:
        a, lg = errs["all"], errs.get("long")
        print(f"| {name} | {s['loop_weak']} / {s['loop_ambiguous']} / {s['gated_out']} of {s['loop_tries']} "
              f"| {res.accepted_closures}/{len(res.loop_closures)} "
              f"| {a['trans_mean_m']:.4f} ± {a['trans_std_m']:.4f} ({a['n']}) "
              f"| {'-' if lg is None else format(lg['trans_mean_m'], '.4f')} | {inc:.3f} | {sec:.0f} ({load0:.1f}-{load1:.1f}) |")
    ours, prev = rows[0][3]["all"]["trans_mean_m"], rows[1][3]["all"]["trans_mean_m"]
    print(f"\nratio previous / ours (trans, all): {prev / ours:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
