"""Ray casting on occupancy grids: vectorised traversal == brute force; expected-range table."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from factors.raycast import (ExpectedRangeTable, as_grid, cast_ray_reference, cast_rays,
                             expected_ranges, raycast)


def random_map(seed: int, shape=(37, 53), p=0.07):
    rng = np.random.default_rng(seed)
    occ = rng.random(shape) < p
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    return occ, 0.1, (-1.3, 0.7)


@pytest.mark.parametrize("seed", range(3))
def test_vectorised_equals_brute_force(seed):
    grid = random_map(seed)
    occ, res, (ox, oy) = grid
    rng = np.random.default_rng(100 + seed)
    n = 1500
    H, W = occ.shape
    # poses inside the map, outside it (rays that must enter first), inside occupied cells
    x = rng.uniform(ox - 1.0, ox + W * res + 1.0, n)
    y = rng.uniform(oy - 1.0, oy + H * res + 1.0, n)
    th = rng.uniform(-np.pi, np.pi, n)
    th[:40] = rng.choice([0.0, np.pi / 2, np.pi, -np.pi / 2], 40)  # axis-aligned rays
    R = 3.5
    z = cast_rays(grid, x, y, th, R)
    ref = np.array([cast_ray_reference(grid, a, b, t, R) for a, b, t in zip(x, y, th)])
    np.testing.assert_allclose(z, ref, rtol=0, atol=1e-9)
    if seed == 0:  # the optional open3d (Embree) backend gives the same exact ranges
        np.testing.assert_allclose(cast_rays(grid, x, y, th, R, backend="open3d"), ref, rtol=0, atol=1e-9)
    # the test exercises every case: hits, zero ranges (start in a wall), max-range rays
    assert (z == 0).any() and (z == R).any() and ((z > 0) & (z < R)).mean() > 0.3


def test_known_geometry():
    occ = np.zeros((10, 10), bool)
    occ[:, 7] = True  # a wall at x in [0.7, 0.8)
    grid = (occ, 0.1, (0.0, 0.0))
    z = cast_rays(grid, 0.25, 0.55, [0.0, np.pi, np.pi / 6, np.pi / 3], 5.0)
    assert z[0] == pytest.approx(0.45)
    assert z[1] == pytest.approx(5.0)  # leaves the map: no obstacle -> range_max
    assert z[2] == pytest.approx(0.45 / np.cos(np.pi / 6))
    assert z[3] == pytest.approx(5.0)  # leaves through the top (y = 1.0) before reaching the wall
    assert cast_rays(grid, 0.25, 0.55, 0.0, 0.3) == pytest.approx(0.3)  # clipped at range_max
    assert cast_rays(grid, 0.75, 0.55, 0.0, 5.0) == 0.0  # starts inside the wall
    empty = (np.zeros((5, 6), bool), 0.5, (0.0, 0.0))
    for backend in ("numpy", "open3d"):
        np.testing.assert_array_equal(cast_rays(empty, [1.0, -3.0], 1.0, [0.3, 0.0], 2.0, backend=backend), 2.0)


def test_incidence_angles():
    occ = np.zeros((10, 10), bool)
    occ[:, 7] = True   # vertical wall at x = 0.7
    occ[9, :] = True   # horizontal wall at y = 0.9
    grid = (occ, 0.1, (0.0, 0.0))
    th = np.array([0.0, np.pi / 6, np.pi / 2, 2.0, np.pi])
    z, inc = cast_rays(grid, 0.25, 0.55, th, 5.0, return_incidence=True)
    # hits the vertical wall head-on and at 30 deg; the horizontal one head-on and at 2 - pi/2
    np.testing.assert_allclose(inc[:4], [0.0, np.pi / 6, 0.0, 2.0 - np.pi / 2], atol=1e-12)
    assert np.isnan(inc[4]) and z[4] == 5.0  # leaves the map: no face, no incidence
    z0, inc0 = cast_rays(grid, 0.75, 0.55, 0.0, 5.0, return_incidence=True)
    assert z0 == 0.0 and np.isnan(inc0)       # starts inside the wall
    zo, inco = cast_rays(grid, -1.0, 0.55, 0.3, 5.0, return_incidence=True)  # from outside
    assert np.isfinite(inco) and zo > 0
    # the numpy and open3d backends agree on which face each ray hits
    g = random_map(6)
    rng = np.random.default_rng(9)
    x, y, t = rng.uniform(-1.0, 4.0, 3000), rng.uniform(0.8, 4.0, 3000), rng.uniform(-np.pi, np.pi, 3000)
    za, ia = cast_rays(g, x, y, t, 3.0, return_incidence=True)
    zb, ib = cast_rays(g, x, y, t, 3.0, return_incidence=True, backend="open3d")
    np.testing.assert_allclose(za, zb, atol=1e-9)
    np.testing.assert_array_equal(np.isnan(ia), np.isnan(ib))
    np.testing.assert_allclose(ia[~np.isnan(ia)], ib[~np.isnan(ib)], atol=1e-12)
    assert np.isfinite(ia).mean() > 0.5 and np.nanmax(ia) <= np.pi / 2


def test_raycast_poses_angles_and_offset():
    grid = random_map(7)
    rng = np.random.default_rng(3)
    poses = np.c_[rng.uniform(0, 3, 20), rng.uniform(1, 3, 20), rng.uniform(-3, 3, 20)]
    angles = np.linspace(-np.pi / 2, np.pi / 2, 31)
    z = raycast(*grid, poses, angles, 4.0)
    assert z.shape == (20, 31)
    direct = cast_rays(grid, poses[:, :1], poses[:, 1:2], poses[:, 2:3] + angles, 4.0)
    np.testing.assert_array_equal(z, direct)
    off = (0.2, -0.1, 0.3)
    zo = expected_ranges(grid, poses, angles, 4.0, sensor_offset=off)
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    moved = np.c_[poses[:, 0] + 0.2 * c + 0.1 * s, poses[:, 1] + 0.2 * s - 0.1 * c, poses[:, 2] + 0.3]
    np.testing.assert_allclose(zo, expected_ranges(grid, moved, angles, 4.0), atol=1e-12)


def test_grid_interfaces():
    occ, res, origin = random_map(2)
    obj = SimpleNamespace(occupied=lambda: occ, resolution=res, origin=np.array(origin))
    attr = SimpleNamespace(occupied=occ, resolution=res, origin=origin)
    for g in (obj, attr, (occ.astype(int), res, origin), as_grid(occ, res, origin)):
        v = as_grid(g)
        np.testing.assert_array_equal(v.occupied, occ)
        assert v.resolution == res and v.origin == origin
    from factors.grid import OccupancyGrid
    og = OccupancyGrid(res, origin, occ.shape)
    og.log_odds[occ] = 5.0
    og.log_odds[~occ] = -5.0
    np.testing.assert_array_equal(as_grid(og).occupied, occ)


def test_bad_inputs():
    occ, res, origin = random_map(1)
    with pytest.raises(ValueError, match="resolution"):
        as_grid(occ)
    with pytest.raises(ValueError, match="occupied"):
        as_grid((np.full((3, 3), 0.5), 0.1, (0, 0)))
    with pytest.raises(ValueError, match="occupied"):
        as_grid((np.zeros(5, bool), 0.1, (0, 0)))
    with pytest.raises(ValueError, match="resolution"):
        as_grid((occ, -1.0, (0, 0)))
    with pytest.raises(ValueError, match="origin"):
        as_grid((occ, 0.1, (0, 0, 0.5)))
    with pytest.raises(ValueError, match="x: non-finite"):
        cast_rays((occ, res, origin), np.nan, 0.0, 0.0, 3.0)
    with pytest.raises(ValueError, match="range_max"):
        cast_rays((occ, res, origin), 0.0, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="backend"):
        cast_rays((occ, res, origin), 0.0, 0.0, 0.0, 1.0, backend="gpu")
    with pytest.raises(ValueError, match="poses"):
        raycast(occ, res, origin, np.zeros((4, 2)), np.zeros(3), 3.0)
    with pytest.raises(ValueError, match="angles: is empty"):
        raycast(occ, res, origin, np.zeros((4, 3)), np.zeros(0), 3.0)


def test_table_lookup_equals_direct_cast_at_bin_centres():
    grid = random_map(4, shape=(25, 30))
    occ, res, (ox, oy) = grid
    table = ExpectedRangeTable(grid, 3.0, n_theta=90, dtype=np.float64, progress=False)
    ci, cj = np.nonzero(~occ)
    rng = np.random.default_rng(0)
    pick = rng.integers(0, ci.size, 400)
    k = rng.integers(0, 90, 400)
    x, y = ox + (cj[pick] + 0.5) * res, oy + (ci[pick] + 0.5) * res
    th = k * 2 * np.pi / 90 - 2 * np.pi * rng.integers(-1, 2, 400)  # any 2 pi branch
    direct = cast_rays(grid, x, y, th, 3.0)
    np.testing.assert_allclose(table.lookup(x, y, th), direct, atol=1e-9)
    np.testing.assert_allclose(table.lookup(x, y, th, interpolation="bilinear"), direct, atol=1e-9)
    # nearest: any point of the same cell, any angle within the bin, gives the centre's value
    jit = table.lookup(x + rng.uniform(-0.49, 0.49, 400) * res, y + rng.uniform(-0.49, 0.49, 400) * res,
                       th + rng.uniform(-0.49, 0.49, 400) * table.bin_width)
    np.testing.assert_allclose(jit, direct, atol=1e-9)
    # float32 and uint16 storage: quantisation only
    t32 = ExpectedRangeTable(grid, 3.0, n_theta=90, progress=False)
    t16 = ExpectedRangeTable(grid, 3.0, n_theta=90, dtype=np.uint16, progress=False)
    assert t16.nbytes * 2 == t32.nbytes
    np.testing.assert_allclose(t32.lookup(x, y, th), direct, atol=3e-6 * 3.0)
    np.testing.assert_allclose(t16.lookup(x, y, th), direct, atol=0.51 * 3.0 / 65535)


def test_table_falls_back_to_casting_and_guards_memory():
    grid = random_map(5, shape=(20, 20))
    occ, res, (ox, oy) = grid
    table = ExpectedRangeTable(grid, 2.0, n_theta=36, progress=False)
    i, j = np.argwhere(occ)[3]
    x = np.array([ox + (j + 0.5) * res, ox - 5.0, ox + 0.5])   # in a wall, off the map, in a wall
    y = np.array([oy + (i + 0.5) * res, oy + 0.5, oy - 0.02])
    th = np.array([0.3, 0.1, 1.0])
    np.testing.assert_allclose(table.lookup(x, y, th), cast_rays(grid, x, y, th, 2.0))
    poses = np.array([[ox + 1.0, oy + 1.0, 0.2]])
    assert table.expected_ranges(poses, np.array([0.0, 0.5])).shape == (1, 2)
    with pytest.raises(ValueError, match="max_bytes"):
        ExpectedRangeTable(grid, 2.0, n_theta=360, max_bytes=1000, progress=False)
    with pytest.raises(ValueError, match="interpolation"):
        table.lookup(x, y, th, interpolation="cubic")
