"""Benchmark: vectorised ray casting (factors.raycast.cast_rays, numpy and open3d backends) vs a
straightforward per-ray Python loop (the same Amanatides-Woo traversal, one ray at a time), on
the same rays.

    .venv/bin/python benchmarks/raycast.py [--poses 1,60,283] [--beams 361] [--table]

Prints a table (rays/s, ratio) per batch size and checks both give the same ranges.
Target: >= 20x.
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np

from factors.raycast import ExpectedRangeTable, as_grid, cast_rays


def cast_ray_loop(occ: list, res: float, origin, x: float, y: float, theta: float,
                  range_max: float) -> float:
    """The straightforward version: one ray, scalar Python DDA (start inside the map);
    ``occ`` is the grid as nested lists (faster scalar access than numpy indexing)."""
    H, W = len(occ), len(occ[0])
    gx, gy = (x - origin[0]) / res, (y - origin[1]) / res
    dx, dy = math.cos(theta), math.sin(theta)
    j, i = int(math.floor(gx)), int(math.floor(gy))
    if not (0 <= i < H and 0 <= j < W):
        return range_max
    sx = 1 if dx > 0 else -1
    sy = 1 if dy > 0 else -1
    tdx = abs(1.0 / dx) if dx != 0 else math.inf
    tdy = abs(1.0 / dy) if dy != 0 else math.inf
    tmx = ((j + (sx > 0)) - gx) / dx if dx != 0 else math.inf
    tmy = ((i + (sy > 0)) - gy) / dy if dy != 0 else math.inf
    t, rg = 0.0, range_max / res
    while t < rg:
        if occ[i][j]:
            return min(t * res, range_max)
        if tmx < tmy:
            t, j, tmx = tmx, j + sx, tmx + tdx
        else:
            t, i, tmy = tmy, i + sy, tmy + tdy
        if not (0 <= i < H and 0 <= j < W):
            return range_max
    return range_max


def best_of(f, repeat: int) -> tuple[float, float]:
    """(best wall time, best CPU time of this process) over ``repeat`` runs."""
    wall, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        f()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return min(wall), min(cpu)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", default="1,60,283",
                    help="comma-separated numbers of scans per call (283 = the whole loop)")
    ap.add_argument("--beams", type=int, default=361)
    ap.add_argument("--range-max", type=float, default=8.0)
    ap.add_argument("--table", action="store_true", help="also build/lookup an ExpectedRangeTable")
    args = ap.parse_args()

    from slam.datasets.simulated import loop_trajectory, room_world
    world = room_world(0)
    grid = as_grid((world.occupied, world.resolution, world.origin))
    all_poses = loop_trajectory(world.loop, step=0.2)
    angles = np.linspace(-np.pi, np.pi, args.beams, endpoint=False)
    R = args.range_max
    occ_list = grid.occupied.tolist()  # fastest scalar access for the loop
    res_, org = grid.resolution, grid.origin
    print(f"ray casting on room_world(0) ({grid.occupied.shape[1]}x{grid.occupied.shape[0]} cells, "
          f"{grid.resolution} m), scans of {args.beams} beams over 360 deg from poses along the "
          f"corridor loop, range_max {R} m")
    print(f"{'rays per call':>13s}  {'method':36s} {'wall [s]':>9s} {'CPU [s]':>9s} {'rays/s (CPU)':>13s} "
          f"{'speed-up wall':>14s} {'speed-up CPU':>13s}  max |diff| [m]")
    ratios = []
    for npose in (int(v) for v in args.poses.split(",")):
        poses = all_poses[np.linspace(0, len(all_poses) - 1, min(npose, len(all_poses))).astype(int)]
        x = np.repeat(poses[:, 0], args.beams)
        y = np.repeat(poses[:, 1], args.beams)
        th = (poses[:, 2:3] + angles[None, :]).ravel()
        n = x.size
        z_vec = cast_rays(grid, x, y, th, R)  # warm-up (builds the cached distance bound)
        t_vec, c_vec = best_of(lambda: cast_rays(grid, x, y, th, R), 5)
        xl, yl, tl = x.tolist(), y.tolist(), th.tolist()
        out = {}

        def loop():
            out["z"] = np.array([cast_ray_loop(occ_list, res_, org, a, b, c, R)
                                 for a, b, c in zip(xl, yl, tl)])

        t_loop, c_loop = best_of(loop, 2)
        diff = float(np.abs(z_vec - out["z"]).max())
        z_o3d = cast_rays(grid, x, y, th, R, backend="open3d")  # warm-up (import, scene)
        t_o3d, c_o3d = best_of(lambda: cast_rays(grid, x, y, th, R, backend="open3d"), 5)
        diff_o3d = float(np.abs(z_o3d - out["z"]).max())
        rows = [("per-ray Python loop (peer)", t_loop, c_loop, 0.0),
                ("cast_rays, vectorised numpy", t_vec, c_vec, diff),
                ("cast_rays(backend='open3d')", t_o3d, c_o3d, diff_o3d)]
        if args.table and npose == max(int(v) for v in args.poses.split(",")):
            t0 = time.perf_counter()
            table = ExpectedRangeTable(grid, R, n_theta=72, progress=False)
            t_build = time.perf_counter() - t0
            t_look, c_look = best_of(lambda: table.lookup(x, y, th), 5)
            rows.append(("ExpectedRangeTable.lookup (72 bins)", t_look, c_look, float("nan")))
            print(f"(table: {table.table.shape[0]} free cells x 72 bins, {table.nbytes / 2**20:.0f} MiB, "
                  f"built in {t_build:.1f} s; lookup is nearest-bin, not exact)")
        for name, t, c, d in rows:
            print(f"{n:13d}  {name:36s} {t:9.4f} {c:9.4f} {n / c:13.3g} {t_loop / t:13.1f}x "
                  f"{c_loop / c:12.1f}x  {d:.1e}")
        ratios.append((n, t_loop / t_vec, c_loop / c_vec, t_loop / t_o3d, c_loop / c_o3d))
    print("target >= 20x:")
    for n, rw, rc, ow, oc in ratios:
        print(f"  {n:7d} rays/call: numpy {'met' if min(rw, rc) >= 20 else 'MISSED'} (wall {rw:.1f}x, "
              f"CPU {rc:.1f}x); open3d {'met' if min(ow, oc) >= 20 else 'MISSED'} (wall {ow:.1f}x, CPU {oc:.1f}x)")
    print("(shared 2-core machine: CPU time is the steadier measure; Embree may use both cores)")


if __name__ == "__main__":
    main()
