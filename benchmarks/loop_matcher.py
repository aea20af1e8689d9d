"""Benchmark: loop-closure matcher, branch and bound over a multi-resolution grid
(factors.correlative.branch_and_bound_search) vs the exhaustive correlative search
(factors.scan.correlative_search), same lattice, same score grid, same candidates, same run.

    .venv/bin/python benchmarks/loop_matcher.py [--pairs 4] [--windows 1,3,6] [--window-th-deg 30]

Candidates: real revisits of the Intel and FR079 logs (a scan and a submap of the scans +-4
around an older scan within 1 m / 30 deg of it, poses of the GMapping-corrected logs, used
only to pick revisits and build consistent submaps). The search starts from the true
relative pose displaced by a random offset of up to half the window (a loop after drift).
Grid and lattice as the laser pipeline's loop search (0.08 m cells, sigma 0.12 m, 0.015 rad,
~60 points per scan). Prints time per candidate, the ratio, the bounds evaluated as a share of
the lattice, and the largest score difference between the two (must be ~0).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from factors.correlative import MultiResolutionGrid, search_with_stats
from factors.fields import DistanceField
from factors.scan import EndPointResidual, ScoreGrid, correlative_search, scan_points
from slam.datasets import data_root
from slam.datasets.carmen import read_carmen
from slam.se2 import relative_pose

LOGS = {"Intel": ("intel_lab", "intel-corrected.log.gz"), "FR079": ("fr079", "freiburg-079-corrected.log.gz")}
RES, SIGMA, MAX_DIST, STEP_TH, POINTS, LEVELS, USABLE = 0.08, 0.12, 0.5, 0.015, 60, 7, 20.0


def _transform(p: np.ndarray, pts: np.ndarray) -> np.ndarray:
    c, s = np.cos(p[2]), np.sin(p[2])
    return np.stack([c * pts[:, 0] - s * pts[:, 1] + p[0], s * pts[:, 0] + c * pts[:, 1] + p[1]], axis=1)


def revisits(poses: np.ndarray, n: int, min_gap: int, rng) -> list[tuple[int, int]]:
    """n random (older, newer) scan pairs at least min_gap apart, within 1 m and 30 deg."""
    i, j = np.triu_indices(len(poses), k=min_gap)
    rel = relative_pose(poses[i], poses[j])
    ok = (np.hypot(rel[:, 0], rel[:, 1]) < 1.0) & (np.abs(rel[:, 2]) < np.radians(30))
    ok &= (i >= 4) & (i < len(poses) - 4)
    pick = rng.choice(np.flatnonzero(ok), size=min(n, int(ok.sum())), replace=False)
    return [(int(i[k]), int(j[k])) for k in pick]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=4, help="revisits per log")
    ap.add_argument("--windows", default="1,3,6", help="half widths of the x/y window (m)")
    ap.add_argument("--window-th-deg", type=float, default=30.0, help="half width of the rotation window")
    args = ap.parse_args()
    windows = [float(w) for w in args.windows.split(",")]
    wth = np.radians(args.window_th_deg)
    model = EndPointResidual.make(SIGMA, 0.9, MAX_DIST, 1e3, 1.0).model
    rng = np.random.default_rng(0)
    rows = []
    for name, (folder, fname) in LOGS.items():
        log = read_carmen(data_root() / folder / fname)
        P = np.array([s.pose for s in log.scans])
        pts_of = [scan_points(s.ranges, s.angles, max_range=min(s.max_range, USABLE), min_range=0.05)
                  for s in log.scans]
        pairs = revisits(P, args.pairs, 100 if len(P) < 2000 else 300, rng)
        for win in windows:
            t_ex = t_bb = t_pre = 0.0
            nodes = lattice = 0
            worst, near = 0.0, 0
            for ref, probe in pairs:
                sub = np.concatenate([_transform(relative_pose(P[ref], P[j])[0], pts_of[j])
                                      for j in range(ref - 4, ref + 5)])
                f = DistanceField.from_points(sub, RES, margin=MAX_DIST, max_dist=MAX_DIST)
                grid = ScoreGrid(f, model, pad=int(np.ceil(win / RES)) + 2)
                t0 = time.perf_counter()
                mr = MultiResolutionGrid(grid, LEVELS)
                t_pre += time.perf_counter() - t0
                pts = pts_of[probe][:: max(1, pts_of[probe].shape[0] // POINTS)]
                true = relative_pose(P[ref], P[probe])[0]
                center = true + np.r_[rng.uniform(-0.5 * win, 0.5 * win, 2), rng.uniform(-0.5 * wth, 0.5 * wth)]
                kw = dict(window_xy=win, window_th=wth, step_th=STEP_TH)
                t0 = time.perf_counter()
                pe, se = correlative_search(grid, pts, center, **kw)
                t1 = time.perf_counter()
                pb, sb, st = search_with_stats(mr, pts, center, **kw)
                t2 = time.perf_counter()
                t_ex += t1 - t0
                t_bb += t2 - t1
                nodes += st["nodes"]
                lattice += st["lattice"]
                worst = max(worst, abs(sb - se[0]))
                near += int(np.hypot(*(pb[:2] - true[:2])) < 0.2)
                print(f"{name} +-{win:g} m pair {ref}-{probe}: exhaustive {t1 - t0:.3f} s, "
                      f"bnb {t2 - t1:.4f} s", file=sys.stderr)
            k = len(pairs)
            rows.append((name, win, k, 1e3 * t_ex / k, 1e3 * t_bb / k, t_ex / t_bb, 100.0 * nodes / lattice,
                         worst, 1e3 * t_pre / k, near))
    print(f"\nload average {os.getloadavg()[0]:.2f} (2 cores); lattice {STEP_TH} rad x {RES} m cells, "
          f"+-{args.window_th_deg:g} deg, {LEVELS} levels, ~{POINTS} points per scan")
    print("| log | window | candidates | exhaustive ms/cand | BnB ms/cand | ratio | bounds / lattice | "
          "max abs score diff | grid precompute ms | BnB within 0.2 m of truth |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | +-{r[1]:g} m | {r[2]} | {r[3]:.1f} | {r[4]:.1f} | {r[5]:.1f}x | {r[6]:.3f} % | "
              f"{r[7]:.1e} | {r[8]:.1f} | {r[9]}/{r[2]} |")


if __name__ == "__main__":
    main()
