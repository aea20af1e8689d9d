"""Honesty of the 2D front end's covariances on Intel and FR079 (issue 9, item 1).

The front end alone (no loop closing, defaults otherwise) on the whole log; for every Kümmerle
relation the normalised error NEES = e^T Sigma^-1 e of the front end's relative pose, Sigma the
covariance it claims (``slam.relations_nees``). Two claims of the same run, side by side: the
honest one (cluster-robust sandwich, ``slam.frontend2d.sandwich_covariance``, and the EM odometry
noise) and the graph's tempered one (which also drives the loop search)
((J^T J)^-1 of the alpha-tempered NLL, capped information, odometry noise / sqrt(alpha)).
chi-square(3): mean 3, median 2.37, 5 % above 7.81. Split: short (< 30 s) and long (> 120 s)
relations; "odometry steps" = relations spanning a keyframe step where the match was weaker
than the odometry in some direction (corridors), "other" = the rest.

    .venv/bin/python benchmarks/laser2d_nees.py [--only intel,fr079] [--max-scans N]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from slam.datasets import dataset_path  # noqa: E402
from slam.datasets.carmen import read_carmen, read_relations  # noqa: E402
from slam.laser2d import LaserConfig, run_laser_slam  # noqa: E402
from slam.relations_nees import CHI2_3_MEAN, CHI2_3_MEDIAN, relations_nees, summary  # noqa: E402

LOGS = {"intel": ("intel_lab", "intel.clf.bz2", "intel.relations"),
        "fr079": ("fr079", "fr079.clf.bz2", "fr079.relations")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default="intel,fr079")
    ap.add_argument("--max-scans", type=int, default=None)
    args = ap.parse_args()
    print(f"| log | covariance | relations | n | NEES mean | NEES median | above chi2(3) 95 % | "
          f"mean trans err m | mean claimed sd m | seconds (load) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name in args.only.split(","):
        folder, log_file, rel_file = LOGS[name]
        log = read_carmen(dataset_path(folder, log_file), max_scans=args.max_scans)
        rel = read_relations(dataset_path(folder, rel_file)).within(log.stamps())
        t0 = time.perf_counter()
        res = run_laser_slam(log.scans, LaserConfig(progress=False, loop_closing=False, honest_covariances=True))
        secs = time.perf_counter() - t0
        load = os.getloadavg()[0]
        for honest in (True, False):
            rows = relations_nees(res.stamps, res.poses, res.keyframe_poses, res.keyframes, res.chain, rel,
                                  honest=honest)
            short, long_ = rows["dt"] < 30, rows["dt"] > 120
            for label, sel in (("short < 30 s", short), ("short, odometry steps", short & rows["odometry"]),
                               ("short, other", short & ~rows["odometry"]), ("long > 120 s", long_),
                               ("all", np.ones_like(short))):
                s = summary(rows, sel)
                if not s["n"]:
                    continue
                kind = "honest (sandwich + EM odometry)" if honest else "graph (tempered, alpha)"
                print(f"| {name} | {kind} | {label} | {s['n']} | {s['nees_mean']:.2f} | {s['nees_median']:.2f} | "
                      f"{100 * s['above_95']:.0f} % | {s['trans_err_m']:.4f} | {s['claimed_sd_m']:.4f} | "
                      f"{secs:.0f} ({load:.1f}) |")
    print(f"\nchi-square(3): mean {CHI2_3_MEAN}, median {CHI2_3_MEDIAN}, 5 % above 7.81. "
          f"Ratio graph / honest claimed variance = honest NEES / graph NEES.")


if __name__ == "__main__":
    main()
