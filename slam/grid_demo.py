"""Demo section (H2): occupancy grid mapping and the likelihood field of a simulated room.

A laser (readings drawn from the beam mixture) drives one lap around a seeded room world; the
map is built with log-odds from the true poses (Thrun et al. tables 9.1/9.2), saved as a ROS
map_server PGM + YAML pair and a PNG, and compared with the true grid. Then the end-point model
(table 6.3) on the map's likelihood field scores a scan at the true pose and at perturbed poses.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy import ndimage

from factors.fields import EndPointModel, LikelihoodFieldModel
from factors.grid import OccupancyGrid
from slam.datasets.simulated import room_world, simulate_laser


def occupancy_demo(out_dir: Path, seed: int = 0) -> dict:
    out_dir = Path(out_dir)
    world = room_world(seed)
    sim = simulate_laser(seed, world=world, n_beams=241, fov=1.5 * np.pi, range_max=10.0,
                         step=0.25)
    grid = OccupancyGrid(world.resolution, world.origin, world.occupied.shape)
    grid.integrate(sim.poses, sim.ranges, sim.angles, sim.range_max)
    files = grid.save(out_dir / "room_map")
    occ, truth = grid.occupied(), world.occupied
    precision = (occ & ndimage.binary_dilation(truth)).sum() / max(occ.sum(), 1)
    free = grid.free()
    free_ok = (free & ~truth).sum() / max(free.sum(), 1)
    print(f"room {world.extent[1]:.0f} m x {world.extent[3]:.0f} m at {world.resolution} m, "
          f"{len(sim.poses)} scans x {len(sim.angles)} beams (beam mixture z_hit=0.8)")
    print(f"map: {occ.sum()} occupied cells, {precision:.1%} on a true obstacle (+-1 cell); "
          f"{free.sum()} free cells, {free_ok:.1%} truly free")
    print("wrote " + ", ".join(str(p) for p in files.values()))

    field = grid.distance_field(max_dist=1.0)
    lf = LikelihoodFieldModel(field, EndPointModel(sigma_hit=0.1, z_hit=0.8, z_rand=0.2,
                                                   max_dist=1.0, range_max=sim.range_max))
    k = len(sim.poses) // 3
    pose, r = sim.poses[k], sim.ranges[k]
    print("scan log-likelihood on the mapped field (alpha = 1):")
    for label, dp in (("true pose", (0, 0, 0)), ("x + 0.1 m", (0.1, 0, 0)),
                      ("y - 0.1 m", (0, -0.1, 0)), ("theta + 3 deg", (0, 0, np.radians(3)))):
        print(f"  {label:14s} {lf.scan_loglik(pose + np.array(dp), r, sim.angles):9.1f}")
    return {"precision": float(precision), "free_ok": float(free_ok)}
