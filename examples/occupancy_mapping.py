"""Occupancy grid mapping (log-odds, Thrun et al. tables 9.1 / 9.2) of a simulated room.

A robot drives one lap of the corridor of slam.datasets.simulated.room_world with a 181-beam
laser (readings drawn from the beam mixture, incl. short and random readings).  The scans are
fused into a factors.grid.OccupancyGrid twice: at the true poses and at the dead-reckoned
(odometry-only) poses, to show what pose errors do to a map.  Each map is scored against the
world's own occupancy and saved as a ROS map_server PGM + YAML (+ PNG), then read back.
The grey streaks inside the rooms are random readings (z_rand) longer than the wall distance:
table 9.2 trusts every reading, so such beams clear a few cells behind the walls.

    python examples/occupancy_mapping.py [--out out/]
"""
import argparse
from pathlib import Path

import numpy as np
from scipy.ndimage import binary_dilation

from factors.grid import OccupancyGrid
from slam.datasets.simulated import dead_reckoning, room_world, simulate_laser

parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
parser.add_argument("--out", default="out", help="folder for the map files")
parser.add_argument("--seed", type=int, default=0)
args = parser.parse_args()

world = room_world(args.seed)
sim = simulate_laser(args.seed, world, n_beams=181, range_max=10.0)
odo_poses = dead_reckoning(sim.poses[0], sim.odometry)
print(f"{len(sim.poses)} scans of {sim.ranges.shape[1]} beams; world {world.occupied.shape} cells "
      f"of {world.resolution} m")
# an occupied map cell counts as right when the world has an obstacle within one cell of it
near_wall = binary_dilation(world.occupied, iterations=1)

out = Path(args.out)
for name, poses in [("true_poses", sim.poses), ("odometry_poses", odo_poses)]:
    grid = OccupancyGrid(world.resolution, world.origin, world.occupied.shape)  # the world's cells
    # max-range readings are sensor failures here (beam mixture's z_max): they clear nothing
    grid.integrate(poses, sim.ranges, sim.angles, sim.range_max, clear_max_range=False, progress=False)
    occ_precision = near_wall[grid.occupied()].mean()
    free_precision = 1.0 - world.occupied[grid.free()].mean()
    files = grid.save(out / name)
    back = OccupancyGrid.load(files["yaml"])
    same = np.array_equal(back.occupied(), grid.occupied()) and np.array_equal(back.free(), grid.free())
    print(f"{name:15s} occupied cells {grid.occupied().sum():6d} ({100 * occ_precision:5.1f} % on a wall), "
          f"free cells {grid.free().sum():6d} ({100 * free_precision:5.2f} % truly free)")
    print(f"{'':15s} saved {', '.join(f.name for f in files.values())}; read back identical: {same}")
print(f"map files in {out.resolve()}")
