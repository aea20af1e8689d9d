"""Sonar cones in the ray caster: exact nearest obstacle inside the opening angle, incidence."""
from __future__ import annotations

import numpy as np
import pytest

from factors.raycast import cast_cones, cast_rays, expected_cone_ranges


def wall_grid():
    occ = np.zeros((60, 60), bool)
    occ[:, 40] = True  # a vertical wall, face at x = 4.0
    return occ, 0.1, (0.0, 0.0)


def test_wall_perpendicular_distance_inside_the_cone():
    grid = wall_grid()
    half = np.radians(12.5)
    d = 4.0 - 1.05  # apex at x = 1.05: perpendicular distance 2.95
    th = np.radians([0.0, 5.0, -10.0, 12.5, 20.0, -30.0, 35.0])
    z, inc = cast_cones(grid, 1.05, 3.02, th, 2 * half, 8.0, return_incidence=True)
    # the wall's normal inside the cone: the perpendicular distance; outside: along the edge ray
    expect = d / np.cos(np.maximum(np.abs(th) - half, 0.0))
    np.testing.assert_allclose(z, expect, atol=1e-12)
    # incidence: the axis against the wall normal
    np.testing.assert_allclose(inc, np.abs(th), atol=1e-9)
    # a single ray would see more than the cone (the perpendicular foot is off-axis)
    assert (cast_rays(grid, 1.05, 3.02, th[1:3], 8.0) > z[1:3] + 1e-3).all()


def test_pillar_between_fan_rays_is_found():
    occ = np.zeros((80, 80), bool)
    occ[40, 70] = True  # one cell, box [7.0, 7.1] x [4.0, 4.1]
    grid = (occ, 0.1, (0.0, 0.0))
    ax, ay = 0.5, 2.0
    # a cone whose axis misses the pillar; the nearest point is its lower-left corner
    th = np.arctan2(4.0 - ay, 7.0 - ax) - np.radians(5.0)
    z, inc = cast_cones(grid, ax, ay, th, np.radians(15.0), 10.0, return_incidence=True)
    assert z == pytest.approx(np.hypot(7.0 - ax, 4.0 - ay), abs=1e-12)
    assert 0.0 <= inc <= np.pi / 2
    # a fan of 16 rays across the same cone sees it only farther off (its face, not the corner)
    fan = cast_rays(grid, ax, ay, th + np.linspace(-np.radians(7.5), np.radians(7.5), 16), 10.0)
    assert fan.min() > z + 0.01


@pytest.mark.parametrize("seed", range(2))
def test_cone_equals_dense_fan(seed):
    rng = np.random.default_rng(seed)
    occ = rng.random((37, 53)) < 0.05
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    grid = (occ, 0.1, (-1.3, 0.7))
    n = 300
    x = rng.uniform(-1.3, 4.0, n)
    y = rng.uniform(0.7, 4.4, n)
    th = rng.uniform(-np.pi, np.pi, n)
    opening = rng.choice(np.radians([10.0, 25.0, 60.0]), n)
    R = 3.0
    zc = np.empty(n)
    for o in np.unique(opening):  # vectorised over the cones of one opening angle
        m = opening == o
        zc[m] = cast_cones(grid, x[m], y[m], th[m], o, R)
    scalar = [float(cast_cones(grid, x[k], y[k], th[k], opening[k], R)) for k in range(0, n, 30)]
    np.testing.assert_array_equal(zc[::30], scalar)
    u = np.linspace(-0.5, 0.5, 2001)
    fan = cast_rays(grid, x[:, None], y[:, None], th[:, None] + u * opening[:, None], R).min(axis=1)
    # every ray of the cone sees at least the cone's range; a dense fan comes within 1 mm
    assert (zc <= fan + 1e-12).all()
    assert (fan - zc).max() < 1e-3
    assert (zc == 0).any() and ((zc > 0) & (zc < R)).mean() > 0.5


def test_inside_obstacle_and_empty_space():
    grid = wall_grid()
    z, inc = cast_cones(grid, 4.05, 3.0, 0.0, 0.4, 5.0, return_incidence=True)
    assert z == 0.0 and np.isnan(inc)
    z, inc = cast_cones(grid, 1.0, 3.0, np.pi, 0.4, 5.0, return_incidence=True)
    assert z == 5.0 and np.isnan(inc)
    empty = (np.zeros((5, 5), bool), 0.1, (0.0, 0.0))
    np.testing.assert_array_equal(cast_cones(empty, [0.1, 0.2], 0.2, 0.0, 0.4, 2.0), 2.0)


def test_diagonal_wall_incidence_from_the_grid_normal():
    # a staircase wall y = 6 - 0.577 x (normal at 60 deg from the x axis)
    res = 0.05
    n = 200
    xc = (np.arange(n) + 0.5) * res
    X, Y = np.meshgrid(xc, xc)
    occ = Y >= 6.0 - np.tan(np.radians(30)) * X
    grid = (occ, res, (0.0, 0.0))
    normal = np.radians(60.0)
    th = normal + np.radians([0.0, 10.0, -20.0, 35.0])
    z, inc = cast_cones(grid, 2.0, 1.5, th, np.radians(20.0), 9.0, return_incidence=True)
    assert np.isfinite(inc).all()
    np.testing.assert_allclose(inc, np.abs(th - normal), atol=np.radians(4.0))
    # inside the cone the nearest point is the foot of the perpendicular (to the staircase)
    perp = (6.0 - 1.5 - np.tan(np.radians(30)) * 2.0) * np.cos(np.radians(30))
    assert abs(z[0] - perp) < 1.5 * res


def test_expected_cone_ranges_with_offsets():
    grid = wall_grid()
    poses = np.array([[1.0, 3.0, 0.0], [2.0, 2.0, 0.3], [1.5, 4.0, -0.2]])
    ang = np.array([0.0, 0.5, -0.5, np.pi])
    off = np.c_[0.2 * np.cos(ang), 0.2 * np.sin(ang)]
    z, inc = expected_cone_ranges(grid, poses, ang, 0.4, 6.0, sensor_offsets=off,
                                  return_incidence=True)
    assert z.shape == inc.shape == (3, 4)
    for i, (px, py, pt) in enumerate(poses):
        for k in range(4):
            sx = px + np.cos(pt) * off[k, 0] - np.sin(pt) * off[k, 1]
            sy = py + np.sin(pt) * off[k, 0] + np.cos(pt) * off[k, 1]
            assert z[i, k] == cast_cones(grid, sx, sy, pt + ang[k], 0.4, 6.0)
    assert z[0, 0] == pytest.approx(4.0 - 1.2)


def test_bad_inputs():
    grid = wall_grid()
    with pytest.raises(ValueError, match="opening"):
        cast_cones(grid, 1.0, 1.0, 0.0, np.pi, 5.0)
    with pytest.raises(ValueError, match="opening"):
        cast_cones(grid, 1.0, 1.0, 0.0, -0.1, 5.0)
    with pytest.raises(ValueError, match="x: non-finite"):
        cast_cones(grid, np.nan, 1.0, 0.0, 0.3, 5.0)
    with pytest.raises(ValueError, match="range_max"):
        cast_cones(grid, 1.0, 1.0, 0.0, 0.3, 0.0)
    with pytest.raises(ValueError, match="sensor_offsets"):
        expected_cone_ranges(grid, np.zeros((2, 3)), np.zeros(3), 0.3, 5.0, sensor_offsets=np.zeros((2, 2)))
    with pytest.raises(ValueError, match="poses"):
        expected_cone_ranges(grid, np.zeros((2, 2)), np.zeros(3), 0.3, 5.0)
