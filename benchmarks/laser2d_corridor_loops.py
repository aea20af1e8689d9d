"""Laser SLAM 2D on simulated ring corridors: the held-out proxy for building logs with long
straight corridors around large loops (issue 9: the CARMEN FLASER log whose large loops were
never closed). Each seed is a new building (``slam.datasets.simulated.corridor_log``: 60-100 m
rings, a pillar every ~6 m, a door per room), two laps, odometry with its own scale error and
heading drift; relations from the truth (short: the next 0.5-5 m; long: revisits > 120 s).

Rows per seed: raw odometry, the front end alone (``loop_closing=False``) and the pipeline, each
with the defaults and with every ``--set`` variant; relations error (all / short / long, m) and
the path length against the truth (the front end's along-corridor bias).

    .venv/bin/python benchmarks/laser2d_corridor_loops.py --seeds 0-7
    .venv/bin/python benchmarks/laser2d_corridor_loops.py --seeds 0-7 --pipeline-only --set loops.k_sigma=4.0

Prints a markdown table (BENCHMARKS.md, "Laser SLAM 2D"). A closure counts as false when its relative pose is more
than 0.5 m or 5 deg from the truth's (closure sigmas are centimetres).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from laser2d_fragility import with_overrides  # noqa: E402

from factors.detection import wrap_angle  # noqa: E402
from slam.datasets.simulated import corridor_log  # noqa: E402
from slam.evaluate import relations_error  # noqa: E402
from slam.laser2d import LaserConfig, run_laser_slam  # noqa: E402
from slam.se2 import relative_pose  # noqa: E402

FALSE_M, FALSE_DEG = 0.5, 5.0     # an accepted closure this far from the true relative pose is false

SIZES = ((60.0, 40.0), (80.0, 24.0), (44.0, 44.0), (100.0, 30.0))   # seed k: SIZES[k % 4]


def parse_seeds(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        if not a.strip().isdigit() or (b and not b.strip().isdigit()):
            raise ValueError(f"--seeds: expected e.g. 0-7 or 0,3,5, got {text!r}")
        out += list(range(int(a), int(b) + 1)) if b else [int(a)]
    return out


def errors(log, poses: np.ndarray) -> dict[str, float]:
    gap = log.relations[:, 1] - log.relations[:, 0]
    out = {}
    for part, sel in (("all", gap >= 0), ("short", gap < 30.0), ("long", gap > 120.0)):
        out[part] = relations_error((log.times, poses), log.relations[sel])["trans_mean_m"]
    true_len = np.hypot(*np.diff(log.poses[:, :2], axis=0).T).sum()
    out["path"] = np.hypot(*np.diff(poses[:, :2], axis=0).T).sum() / true_len
    return out


def false_closures(log, res) -> int:
    """Accepted closures whose relative pose is more than FALSE_M / FALSE_DEG from the truth's
    (closure sigmas are centimetres: these are aliases, not noise)."""
    n = 0
    for c in res.loop_closures:
        if c.accepted:
            a, b = res.keyframes[c.i], res.keyframes[c.j]
            t = relative_pose(log.poses[a][None], log.poses[b][None])[0]
            m = np.asarray(c.relative, float)
            n += bool(np.hypot(*(m[:2] - t[:2])) > FALSE_M
                      or abs(np.degrees(wrap_angle(m[2] - t[2]))) > FALSE_DEG)
    return n


def run_one(job: tuple[int, str, tuple[str, ...], bool]) -> tuple:
    seed, name, sets, loops = job
    log = corridor_log(seed, size=SIZES[seed % len(SIZES)])
    if name == "odometry":
        return seed, name, errors(log, np.array([s.odom for s in log.scans])), "", 0.0, log
    cfg = replace(with_overrides(LaserConfig(progress=False), list(sets)), loop_closing=loops)
    t0 = time.perf_counter()
    res = run_laser_slam(log.scans, cfg, mount=np.zeros(3))
    closures = f"{res.accepted_closures} ({false_closures(log, res)})" if loops else ""
    return seed, name, errors(log, res.robot_poses), closures, time.perf_counter() - t0, log


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-7")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="a variant beside the defaults (repeatable: each is its own variant)")
    ap.add_argument("--no-defaults", action="store_true", help="only the --set variants (and the odometry)")
    ap.add_argument("--pipeline-only", action="store_true", help="no front-end-alone rows")
    ap.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1))
    args = ap.parse_args(argv)
    try:
        seeds = parse_seeds(args.seeds)
        for s in args.set:
            with_overrides(LaserConfig(), [s])
    except ValueError as e:
        print(e, file=sys.stderr)
        return 2
    variants = ([] if args.no_defaults else [("defaults", ())]) + [(s, (s,)) for s in args.set]
    jobs = [(s, "odometry", (), False) for s in seeds]
    for name, sets in variants:
        jobs += [] if args.pipeline_only else [(s, f"front end alone, {name}", sets, False) for s in seeds]
        jobs += [(s, f"pipeline, {name}", sets, True) for s in seeds]
    load0 = os.getloadavg()[0]
    rows = {}
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as ex:
        for seed, name, err, closures, sec, log in ex.map(run_one, jobs):
            rows[(seed, name)] = (err, closures, sec, log)
            print(f"seed {seed} {name}: closures {closures or '-'}, all {err['all']:.4f} long {err['long']:.4f} m, path {err['path']:.4f}, "
                  f"{sec:.0f} s", file=sys.stderr, flush=True)
    kinds = ("pipeline",) if args.pipeline_only else ("front end alone", "pipeline")
    names = ["odometry"] + [f"{k}, {n}" for n, _ in variants for k in kinds]
    print(f"load average {load0:.1f} -> {os.getloadavg()[0]:.1f}, {args.jobs} jobs\n")
    print("| seed | ring (m) | odometry scale, drift | run | closures (false) | all m | short m | long m | path / true | s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for s in seeds:
        for name in names:
            err, closures, sec, log = rows[(s, name)]
            W, H = SIZES[s % len(SIZES)]
            print(f"| {s} | {W:.0f} x {H:.0f} | {log.scale:.4f}, {np.degrees(log.drift):+.3f} deg/m | {name} | "
                  f"{closures} | {err['all']:.4f} | {err['short']:.4f} | {err['long']:.4f} | "
                  f"{err['path']:.4f} | {sec:.0f} |")
    print("\nmedian over the seeds:\n")
    print("| run | all m | short m | long m | path / true |")
    print("|---|---|---|---|---|")
    for name in names:
        e = [rows[(s, name)][0] for s in seeds]
        print(f"| {name} | " + " | ".join(f"{np.median([x[k] for x in e]):.4f}" for k in ("all", "short", "long", "path")) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
