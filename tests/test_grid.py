"""Occupancy grid mapping (Thrun et al. tables 9.1/9.2) and ROS map_server files."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from factors.grid import OccupancyGrid, read_pgm
from slam.datasets.simulated import expected_ranges, room_world, simulate_laser


@pytest.fixture(scope="module")
def mapped_room():
    world = room_world(3)
    sim = simulate_laser(3, world=world, n_beams=241, fov=1.5 * np.pi, range_max=10.0, step=0.25)
    grid = OccupancyGrid(world.resolution, world.origin, world.occupied.shape)
    grid.integrate(sim.poses, sim.ranges, sim.angles, sim.range_max, progress=False)
    return world, sim, grid


def test_mapping_from_true_poses_recovers_the_room(mapped_room):
    world, sim, grid = mapped_room
    occ = grid.occupied()
    truth = world.occupied
    # precision: mapped-occupied cells lie on (or next to) a true obstacle
    near_truth = ndimage.binary_dilation(truth, iterations=1)
    precision = (occ & near_truth).sum() / occ.sum()
    # recall: the cells the sensor actually sees (expected end points) are mapped occupied
    hit = sim.expected < sim.range_max
    th = sim.poses[:, 2:3] + sim.angles[None]
    ex = sim.poses[:, :1] + sim.expected * np.cos(th)
    ey = sim.poses[:, 1:2] + sim.expected * np.sin(th)
    # nudge into the obstacle: the end point is on the cell's boundary
    ex, ey = ex + 1e-6 * np.cos(th), ey + 1e-6 * np.sin(th)
    i, j, inside = grid.world_to_cell(np.c_[ex[hit], ey[hit]])
    n_seen = np.zeros(truth.shape, int)
    np.add.at(n_seen, (i[inside], j[inside]), 1)
    # with 20 % short/max/random readings a cell glimpsed by one or two beams cannot be
    # recovered reliably; the stated accuracy is for cells at which >= 3 beams are aimed
    seen = truth & (n_seen >= 3)
    recall = (seen & ndimage.binary_dilation(occ, iterations=1)).sum() / seen.sum()
    # free space along the corridor is mapped free, and free cells are truly free
    free = grid.free()
    free_ok = (free & ~truth).sum() / free.sum()
    assert seen.sum() > 1500
    assert precision > 0.95, precision
    assert recall > 0.95, recall
    # measured 0.986 for this seed: the misses are wall cells crossed by readings drawn longer
    # than expected (Gaussian noise at grazing incidence, z_rand through walls)
    assert free_ok > 0.98, free_ok


def test_single_beam_inverse_model():
    g = OccupancyGrid(0.1, (0.0, 0.0), (10, 20))
    g.update((0.05, 0.55, 0.0), [1.0], [0.0], range_max=5.0)
    row = g.log_odds[5]
    # free up to z - alpha/2 = 0.95 m from the sensor at x = 0.05: cells 0..9; the end point
    # x = 1.05 lies in cell 10 (x in [1.0, 1.1)), which is occupied
    np.testing.assert_allclose(row[:10], g.l_free)
    assert row[10] == pytest.approx(g.l_occ)
    assert np.all(row[11:] == 0.0) and np.all(np.delete(g.log_odds, 5, axis=0) == 0.0)
    # a max-range beam only clears, up to range_max
    g2 = OccupancyGrid(0.1, (0.0, 0.0), (10, 20))
    g2.update((0.05, 0.55, 0.0), [5.0], [0.0], range_max=1.0)
    assert (g2.log_odds > 0).sum() == 0
    assert np.all(g2.log_odds[5, :10] < 0) and np.all(g2.log_odds[5, 11:] == 0)


def test_log_odds_accumulate_and_clamp():
    g = OccupancyGrid(0.1, (0.0, 0.0), (10, 20), clamp=3.0)
    for _ in range(100):
        g.update((0.05, 0.55, 0.0), [1.0], [0.0], range_max=5.0)
    assert g.log_odds.max() == pytest.approx(3.0) and g.log_odds.min() == pytest.approx(-3.0)
    p = g.probability()
    assert p.max() == pytest.approx(1 / (1 + np.exp(-3.0)))


def test_map_server_round_trip(tmp_path, mapped_room):
    _, _, grid = mapped_room
    files = grid.save(tmp_path / "room")
    assert files["png"].exists() and files["png"].stat().st_size > 0
    img = read_pgm(files["pgm"])
    assert img.shape == grid.shape
    assert set(np.unique(img)) <= {0, 205, 254}
    text = files["yaml"].read_text()
    assert "image: room.pgm" in text and "negate: 0" in text
    back = OccupancyGrid.load(files["yaml"])
    assert back.shape == grid.shape and back.resolution == grid.resolution
    np.testing.assert_array_equal(back.origin, grid.origin)
    np.testing.assert_array_equal(back.occupied(), grid.occupied())
    np.testing.assert_array_equal(back.free(), grid.free())
    # the first PGM row is the top of the map (largest y)
    np.testing.assert_array_equal(img[0] == 0, grid.occupied()[-1])


def test_from_scans_autosizes():
    world = room_world(1)
    sim = simulate_laser(1, world=world, n_beams=61, range_max=6.0, step=1.0)
    g = OccupancyGrid.from_scans(sim.poses, sim.ranges, sim.angles, sim.range_max, 0.1,
                                 progress=False)
    x0, x1, y0, y1 = g.extent
    assert x0 <= sim.poses[:, 0].min() and x1 >= sim.poses[:, 0].max()
    assert g.occupied().sum() > 100


def test_scans_of_different_sizes_integrate_like_one_by_one():
    """A ROBOTLASER1 log mixes 180- and 181-beam scans: a list of ragged scans is valid input."""
    world = room_world(2)
    sim = simulate_laser(2, world=world, n_beams=181, range_max=6.0, step=1.0)
    n = len(sim.poses)
    ranges = [sim.ranges[k] if k % 2 else sim.ranges[k][:-1] for k in range(n)]
    angles = [sim.angles if k % 2 else sim.angles[:-1] for k in range(n)]
    g = OccupancyGrid(world.resolution, world.origin, world.occupied.shape)
    g.integrate(sim.poses, ranges, angles, sim.range_max, progress=False)
    ref = OccupancyGrid(world.resolution, world.origin, world.occupied.shape)
    for p, r, a in zip(sim.poses, ranges, angles):
        ref.update(p, r, a, sim.range_max)
    np.testing.assert_array_equal(g.log_odds, ref.log_odds)
    assert g.occupied().sum() > 100
    with pytest.raises(ValueError, match=r"mismatched lengths: scans\[1\]=180, angles\[1\]=181"):
        g.integrate(sim.poses[:2], [ranges[0], ranges[0]], angles[:2], sim.range_max, progress=False)


def test_bad_inputs_raise(tmp_path):
    g = OccupancyGrid(0.1, (0.0, 0.0), (10, 10))
    with pytest.raises(ValueError, match="ranges"):
        g.update((0, 0, 0), [np.nan], [0.0], 5.0)
    with pytest.raises(ValueError, match="ranges"):
        g.update((0, 0, 0), [-1.0], [0.0], 5.0)
    with pytest.raises(ValueError, match="empty"):
        g.update((0, 0, 0), [], [], 5.0)
    with pytest.raises(ValueError, match="mismatched"):
        g.update((0, 0, 0), [1.0, 2.0], [0.0], 5.0)
    with pytest.raises(ValueError, match=r"scans\[1\]"):
        g.integrate(np.zeros((2, 3)), [[1.0], [np.inf]], np.zeros(1), 5.0)
    with pytest.raises(ValueError, match="p_free"):
        OccupancyGrid(0.1, p_free=0.6)
    with pytest.raises(ValueError, match="resolution"):
        OccupancyGrid(-0.1)
    bad = tmp_path / "bad.yaml"
    bad.write_text("image: none.pgm\nresolution: 0.05\n")
    with pytest.raises(ValueError, match="origin"):
        OccupancyGrid.load(bad)
    (tmp_path / "x.pgm").write_bytes(b"P5\n4 4\n255\n\x00")
    bad.write_text("image: x.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n")
    with pytest.raises(ValueError, match="too short"):
        OccupancyGrid.load(bad)
    with pytest.raises(ValueError, match="threshold"):  # a threshold > 1 gave an empty map
        g.occupied(2.0)
    with pytest.raises(ValueError, match="free_thresh"):
        g.to_pgm_array(occupied_thresh=0.1, free_thresh=0.9)
    # PGM headers/pixels: errors name the file (int() gave a bare message; 300 wrapped to 44)
    for name, content, what in [("h.pgm", b"P5\nfour 4\n255\n", "not integers"),
                                ("z.pgm", b"P2\n0 4\n255\n", "size"),
                                ("v.pgm", b"P2\n2 1\n255\n300 0\n", r"\[0, 255\]"),
                                ("t.pgm", b"P2\n2 1\n255\n1 x\n", "non-integer")]:
        (tmp_path / name).write_bytes(content)
        with pytest.raises(ValueError, match=rf"{name}: .*{what}"):
            read_pgm(tmp_path / name)


def test_expected_ranges_match_brute_force():
    """The simulator's expected ranges equal a fine brute-force march (reference)."""
    world = room_world(2)
    rng = np.random.default_rng(0)
    poses = np.c_[world.loop[:, 0] + rng.uniform(-0.3, 0.3, 4), world.loop[:, 1], rng.uniform(-3, 3, 4)]
    angles = np.linspace(-np.pi, np.pi, 37)
    z = expected_ranges(world, poses, angles, 8.0)
    t = np.arange(0.0, 8.0, world.resolution / 50)
    for p, zp in zip(poses, z):
        th = p[2] + angles
        px = p[0] + t[None] * np.cos(th)[:, None]
        py = p[1] + t[None] * np.sin(th)[:, None]
        i = np.floor(py / world.resolution).astype(int).clip(0, world.occupied.shape[0] - 1)
        j = np.floor(px / world.resolution).astype(int).clip(0, world.occupied.shape[1] - 1)
        hit = world.occupied[i, j]
        ref = np.where(hit.any(axis=1), t[np.argmax(hit, axis=1)], 8.0)
        np.testing.assert_allclose(zp, ref, atol=world.resolution / 8 + world.resolution / 50)
