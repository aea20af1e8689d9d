"""Triangulation: exact on noise-free data, degenerate geometry raises DegenerateGeometryError."""
import numpy as np
import pytest

from factors.triangulate import (DegenerateGeometryError, intersect_depths, intersect_rays,
                                 invert_range_bearing, trilaterate, two_bearings, two_distances, wrap_angle)

rng = np.random.default_rng(7)


@pytest.mark.parametrize("seed", range(20))
def test_two_distances_exact_both_solutions(seed):
    r = np.random.default_rng(seed)
    b1, b2, p = r.uniform(-50, 50, (3, 2))
    d1, d2 = np.hypot(*(p - b1)), np.hypot(*(p - b2))
    s1, s2 = two_distances(b1, b2, d1, d2)
    err = min(np.hypot(*(s1 - p)), np.hypot(*(s2 - p)))
    assert err < 1e-8 * max(1, d1)
    # the other solution is the mirror image across the beacon line, at the same distances
    for s in (s1, s2):
        assert np.isclose(np.hypot(*(s - b1)), d1) and np.isclose(np.hypot(*(s - b2)), d2)


def test_two_distances_textbook_frame():
    # beacon 1 at origin, beacon 2 at (a, 0): x = (a^2 + d1^2 - d2^2) / 2a, y = +-sqrt(d1^2 - x^2)
    s1, s2 = two_distances([0, 0], [4, 0], 5.0, np.hypot(3, 4) * 1.0)
    x = (16 + 25 - 25) / 8
    assert np.allclose(s1, [x, np.sqrt(25 - x * x)]) and np.allclose(s2, [x, -np.sqrt(25 - x * x)])


def test_two_distances_tangent_gives_one_point():
    s1, s2 = two_distances([0, 0], [10, 0], 4.0, 6.0)
    assert np.allclose(s1, [4, 0]) and np.allclose(s2, [4, 0])


@pytest.mark.parametrize("d1,d2", [(3.0, 4.0), (20.0, 5.0), (1.0, 15.0)])
def test_two_distances_inconsistent_raises(d1, d2):
    with pytest.raises(DegenerateGeometryError, match="inconsistent"):
        two_distances([0, 0], [10, 0], d1, d2)


def test_two_distances_bad_input():
    with pytest.raises(DegenerateGeometryError, match="coincide"):
        two_distances([1, 1], [1, 1], 2.0, 2.0)
    with pytest.raises(ValueError, match="negative"):
        two_distances([0, 0], [1, 0], -1.0, 1.0)
    with pytest.raises(ValueError, match="non-finite"):
        two_distances([0, np.nan], [1, 0], 1.0, 1.0)


@pytest.mark.parametrize("seed", range(20))
def test_two_bearings_exact(seed):
    r = np.random.default_rng(100 + seed)
    p1, p2, l = r.uniform(-20, 20, (3, 2))
    t1 = np.arctan2(*(l - p1)[::-1])
    t2 = np.arctan2(*(l - p2)[::-1])
    if abs(np.sin(t2 - t1)) < 1e-3:
        pytest.skip("nearly collinear draw")
    assert np.allclose(two_bearings(p1, t1, p2, t2), l, atol=1e-8)


def test_two_bearings_degenerate():
    with pytest.raises(DegenerateGeometryError, match="parallel"):
        two_bearings([0, 0], 0.3, [0, 1], 0.3)
    with pytest.raises(DegenerateGeometryError, match="behind"):
        # rays diverge: they would meet behind the observers
        two_bearings([0, 0], np.pi * 0.75, [1, 0], np.pi * 0.25)
    with pytest.raises(DegenerateGeometryError, match="coincide"):
        two_bearings([2, 2], 0.1, [2, 2], 1.0)


@pytest.mark.parametrize("n", [3, 4, 10])
def test_trilaterate_exact(n):
    b = rng.uniform(-30, 30, (n, 2))
    p = rng.uniform(-30, 30, 2)
    d = np.hypot(*(b - p).T)
    res = trilaterate(b, d)
    assert np.allclose(res.point, p, atol=1e-8)
    assert res.rms < 1e-8 and np.isfinite(res.gdop) and res.sigma_min > 0
    # the linearised solve alone is already exact on noise-free data
    assert np.allclose(trilaterate(b, d, refine=False).point, p, atol=1e-6)


def test_trilaterate_noisy_refines_and_gdop_tracks_geometry():
    p = np.array([1.0, 2.0])
    ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    good = p + 20 * np.column_stack([np.cos(ang), np.sin(ang)])
    narrow = p + 20 * np.column_stack([np.cos(ang * 0.05), np.sin(ang * 0.05)])
    d_good = np.hypot(*(good - p).T) + rng.normal(0, 0.1, 12)
    r_good = trilaterate(good, d_good)
    assert np.hypot(*(r_good.point - p)) < 0.15
    r_narrow = trilaterate(narrow, np.hypot(*(narrow - p).T))
    assert r_narrow.gdop > 5 * r_good.gdop and r_narrow.sigma_min < r_good.sigma_min


def test_trilaterate_degenerate():
    with pytest.raises(DegenerateGeometryError, match=">= 3"):
        trilaterate([[0, 0], [1, 0]], [1, 1])
    line = np.column_stack([np.linspace(0, 10, 5), 2 * np.linspace(0, 10, 5) + 1])
    with pytest.raises(DegenerateGeometryError, match="collinear"):
        trilaterate(line, np.hypot(*(line - [3.0, -4.0]).T))
    with pytest.raises(ValueError, match="mismatched"):
        trilaterate(np.zeros((3, 2)) + [[0, 0], [1, 0], [0, 1]], [1, 1])
    with pytest.raises(ValueError, match="ranges: negative"):
        trilaterate([[0, 0], [1, 0], [0, 1]], [1, -1, 1])
    with pytest.raises(ValueError, match="weights"):
        trilaterate([[0, 0], [1, 0], [0, 1]], [1, 1, 1], weights=[1, 0, 1])


@pytest.mark.parametrize("n", [2, 3, 8])
def test_intersect_rays_exact(n):
    l = np.array([5.0, -3.0])
    o = rng.uniform(-20, 20, (n, 2))
    th = np.arctan2(l[1] - o[:, 1], l[0] - o[:, 0])
    res = intersect_rays(o, th)
    assert np.allclose(res.point, l, atol=1e-8)
    assert res.rms < 1e-9 and res.sigma_min > 0


def test_intersect_rays_noisy_and_conditioning():
    l = np.array([0.0, 10.0])
    o_wide = np.column_stack([np.linspace(-10, 10, 9), np.zeros(9)])
    o_short = np.column_stack([np.linspace(-0.5, 0.5, 9), np.zeros(9)])
    th_w = np.arctan2(l[1] - o_wide[:, 1], l[0] - o_wide[:, 0]) + rng.normal(0, 0.01, 9)
    r_w = intersect_rays(o_wide, th_w)
    assert np.hypot(*(r_w.point - l)) < 0.3
    th_s = np.arctan2(l[1] - o_short[:, 1], l[0] - o_short[:, 0])
    r_s = intersect_rays(o_short, th_s)
    assert r_s.gdop > 5 * r_w.gdop  # short baseline: poorly conditioned


def test_intersect_rays_degenerate():
    with pytest.raises(DegenerateGeometryError, match=">= 2"):
        intersect_rays([[0, 0]], [0.0])
    with pytest.raises(DegenerateGeometryError, match="parallel"):
        intersect_rays([[0, 0], [0, 1], [0, 2]], [0.5, 0.5, 0.5])
    with pytest.raises(DegenerateGeometryError, match="behind"):
        intersect_rays([[0, 0], [1, 0]], [np.pi * 0.75, np.pi * 0.25])


@pytest.mark.parametrize("n", [2, 3, 8])
def test_intersect_depths_exact(n):
    """Depths along optical axes that point near (not at) the landmark give it back exactly."""
    l = np.array([5.0, -3.0])
    o = rng.uniform(-20, 20, (n, 2))
    axes = np.arctan2(l[1] - o[:, 1], l[0] - o[:, 0]) + np.linspace(-0.5, 0.5, n)
    z = np.sum((l - o) * np.column_stack([np.cos(axes), np.sin(axes)]), axis=1)
    res = intersect_depths(o, axes, z)
    assert np.allclose(res.point, l, atol=1e-8)
    assert res.rms < 1e-9 and res.sigma_min > 0


def test_intersect_depths_noisy_and_conditioning():
    """Noisy depths: the weighted least-squares point is near the truth, GDOP = sqrt(trace((J^T J)^-1))
    of the unit axes, and nearly parallel axes are poorly conditioned."""
    l = np.array([0.0, 4.0])
    o = np.column_stack([np.linspace(-3, 3, 40), np.zeros(40)])
    wide = np.arctan2(l[1] - o[:, 1], l[0] - o[:, 0])
    z = np.sum((l - o) * np.column_stack([np.cos(wide), np.sin(wide)]), axis=1) + rng.normal(0, 0.02, 40)
    r_w = intersect_depths(o, wide, z)
    assert np.hypot(*(r_w.point - l)) < 0.1
    u = np.column_stack([np.cos(wide), np.sin(wide)])
    assert r_w.gdop == pytest.approx(np.sqrt(np.trace(np.linalg.inv(u.T @ u))), rel=1e-9)
    narrow = np.full(40, np.pi / 2) + np.linspace(-0.01, 0.01, 40)
    r_n = intersect_depths(o, narrow, np.sum((l - o) * np.column_stack([np.cos(narrow), np.sin(narrow)]), axis=1))
    assert r_n.gdop > 20 * r_w.gdop


def test_intersect_depths_degenerate_and_bad_input():
    with pytest.raises(DegenerateGeometryError, match=">= 2"):
        intersect_depths([[0, 0]], [0.0], [1.0])
    with pytest.raises(DegenerateGeometryError, match="parallel"):
        intersect_depths([[0, 0], [0, 1], [0, 2]], [0.5, 0.5, 0.5], [1.0, 1.0, 1.0])
    with pytest.raises(DegenerateGeometryError, match="behind"):
        intersect_depths([[0, 0], [0, 1]], [0.1, -0.1], [-2.0, -2.0])
    with pytest.raises(ValueError, match="depths"):
        intersect_depths([[0, 0], [0, 1]], [0.1, -0.1], [np.nan, 1.0])
    with pytest.raises(ValueError, match="lengths|axes"):
        intersect_depths([[0, 0], [0, 1]], [0.1], [1.0, 1.0])


def test_invert_range_bearing_roundtrip():
    poses = np.column_stack([rng.uniform(-5, 5, (10, 2)), rng.uniform(-np.pi, np.pi, 10)])
    l = rng.uniform(-5, 5, (10, 2))
    d = l - poses[:, :2]
    r = np.hypot(d[:, 0], d[:, 1])
    b = wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - poses[:, 2])
    assert np.allclose(invert_range_bearing(poses, r, b), l)
    with pytest.raises(ValueError, match="mismatched"):
        invert_range_bearing(poses, r[:3], b)


def test_refinement_never_worse_than_linear_start():
    """Gauss-Newton with step acceptance: the refined cost never exceeds the linear start's."""
    r = np.random.default_rng(7)
    for _ in range(300):
        b = r.uniform(-20, 20, (4, 2))
        p = r.uniform(-20, 20, 2)
        d = np.hypot(*(b - p).T) + r.normal(0, 3.0, 4)  # badly inconsistent ranges
        d = np.abs(d)
        try:
            lin = trilaterate(b, d, refine=False)
            ref = trilaterate(b, d)
        except DegenerateGeometryError:
            continue
        cost = lambda q: float(np.sum((np.hypot(*(q - b).T) - d) ** 2))
        assert cost(ref.point) <= cost(lin.point) + 1e-9
        assert np.hypot(*ref.point) < 1e3
        o = r.uniform(-20, 20, (3, 2))
        th = np.arctan2(*(p - o).T[::-1]) + r.normal(0, 0.2, 3)
        try:
            lin_r = intersect_rays(o, th, refine=False)
            ref_r = intersect_rays(o, th)
        except DegenerateGeometryError:
            continue
        cost_r = lambda q: float(np.sum(wrap_angle(np.arctan2(*(q - o).T[::-1]) - th) ** 2))
        assert cost_r(ref_r.point) <= cost_r(lin_r.point) + 1e-12
