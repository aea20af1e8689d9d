"""Branch-and-bound correlative matcher (factors/correlative.py) against the exhaustive search."""
from __future__ import annotations

import numpy as np
import pytest

from factors.correlative import MultiResolutionGrid, branch_and_bound_search, search_with_stats
from factors.fields import DistanceField
from factors.scan import EndPointResidual, ScoreGrid, correlative_search, lattice_scores, scan_points
from slam.datasets.carmen import read_carmen
from slam.se2 import relative_pose


def _grid(map_pts: np.ndarray, res: float, window: float, sigma: float = 0.1) -> ScoreGrid:
    model = EndPointResidual.make(sigma, 0.9, 0.5, 1e3, 1.0).model
    f = DistanceField.from_points(map_pts, res, margin=0.5, max_dist=0.5)
    return ScoreGrid(f, model, pad=int(np.ceil(window / res)) + 2)


def _random_walls(rng, n_walls: int = 8) -> np.ndarray:
    t = np.linspace(0, 1, 150)[:, None]
    segs = []
    for _ in range(n_walls):
        a = rng.uniform(-6, 6, 2)
        segs.append(a + t * rng.uniform(-4, 4, 2))
    return np.concatenate(segs)


def _to_robot(pts, th):
    """R(th)^T p for each row p (world offsets into the robot frame)."""
    c, s = np.cos(th), np.sin(th)
    return pts @ np.array([[c, -s], [s, c]])


def _assert_same_optimum(grid, pts, center, levels, **win):
    pe, se = correlative_search(grid, pts, center, **win)
    pb, sb = branch_and_bound_search(MultiResolutionGrid(grid, levels), pts, center, **win)
    assert abs(sb - se[0]) <= 1e-9 * max(1.0, abs(se[0]))
    # the returned pose really scores what is returned (same lattice, same cells)
    ths, dx, dy, sc = lattice_scores(grid, pts, center, **win)
    ti = int(np.argmin(np.abs(ths - pb[2])))
    mi = int(np.argmin(np.hypot(center[0] + dx - pb[0], center[1] + dy - pb[1])))
    assert abs(sc[ti, mi] - sb) <= 1e-9 * max(1.0, abs(sb))
    return pb, sb


@pytest.mark.parametrize("seed", range(6))
def test_same_optimum_as_exhaustive_on_random_maps(seed):
    rng = np.random.default_rng(seed)
    walls = _random_walls(rng)
    window = [0.4, 1.0, 1.7][seed % 3]
    grid = _grid(walls, 0.1, window)
    scan = walls[rng.choice(len(walls), 80)] + rng.normal(0, 0.03, (80, 2))
    true = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2)])
    pts = _to_robot(scan - true[:2], true[2])     # the scan seen from pose `true`
    center = true + np.array([0.12, -0.08, 0.05])
    for levels in (1, 3, 7):
        pb, _ = _assert_same_optimum(grid, pts, center, levels, window_xy=window, window_th=0.25, step_th=0.01)
    np.testing.assert_allclose(pb[:2], true[:2], atol=0.15)


def test_same_optimum_on_real_intel_scans(shared_data):
    """Intel scans against a submap of the raw-odometry poses of nearby scans (no ground truth)."""
    log = read_carmen(shared_data("intel_lab", "intel.clf.bz2"), max_scans=420)
    P = np.array([s.pose for s in log.scans])
    for ref, probe in ((100, 112), (300, 318), (400, 415)):
        sub = np.concatenate([
            _transform(relative_pose(P[ref], P[j])[0], scan_points(log.scans[j].ranges, log.scans[j].angles, max_range=20.0))
            for j in range(ref - 4, ref + 5)])
        pts = scan_points(log.scans[probe].ranges, log.scans[probe].angles, max_range=20.0)[::3]
        guess = relative_pose(P[ref], P[probe])[0]
        grid = _grid(sub, 0.08, 1.5, sigma=0.12)
        _assert_same_optimum(grid, pts, guess, 6, window_xy=1.5, window_th=0.35, step_th=0.015)


def _transform(p, pts):
    c, s = np.cos(p[2]), np.sin(p[2])
    return np.stack([c * pts[:, 0] - s * pts[:, 1] + p[0], s * pts[:, 0] + c * pts[:, 1] + p[1]], axis=1)


def test_prunes_most_of_a_large_window():
    rng = np.random.default_rng(3)
    walls = _random_walls(rng, 10)
    grid = _grid(walls, 0.1, 3.0)
    pts = walls[rng.choice(len(walls), 100)]
    _, _, st = search_with_stats(MultiResolutionGrid(grid, 7), pts, (0.2, -0.3, 0.0),
                                 window_xy=3.0, window_th=0.2, step_th=0.02)
    assert st["nodes"] < 0.2 * st["lattice"]


def test_min_score_nothing_better_returns_center_and_minus_inf():
    rng = np.random.default_rng(4)
    walls = _random_walls(rng)
    grid = _grid(walls, 0.1, 1.0)
    pts = walls[:60]
    center = np.array([0.1, 0.2, 0.3])
    win = dict(window_xy=1.0, window_th=0.1, step_th=0.02)
    mr = MultiResolutionGrid(grid, 5)
    _, best = branch_and_bound_search(mr, pts, center, **win)
    pose, score = branch_and_bound_search(mr, pts, center, min_score=best + 1e-6, **win)
    assert score == -np.inf
    np.testing.assert_array_equal(pose, center)
    # a threshold just below the optimum still finds it
    _, s2 = branch_and_bound_search(mr, pts, center, min_score=best - 1e-6, **win)
    assert s2 == best


def test_bad_input():
    rng = np.random.default_rng(5)
    grid = _grid(_random_walls(rng), 0.1, 0.5)
    mr = MultiResolutionGrid(grid, 4)
    pts = rng.uniform(-2, 2, (20, 2))
    win = dict(window_xy=0.5, window_th=0.1, step_th=0.02)
    with pytest.raises(TypeError, match="grid"):
        MultiResolutionGrid(np.zeros((4, 4)), 3)
    with pytest.raises(ValueError, match="levels"):
        MultiResolutionGrid(grid, 0)
    with pytest.raises(ValueError, match="levels"):
        MultiResolutionGrid(grid, 2.5)
    with pytest.raises(TypeError, match="mrgrid"):
        branch_and_bound_search(grid, pts, (0, 0, 0), **win)
    bad = pts.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="points: non-finite value nan at index 7"):
        branch_and_bound_search(mr, bad, (0, 0, 0), **win)
    with pytest.raises(ValueError, match="points"):
        branch_and_bound_search(mr, np.zeros((0, 2)), (0, 0, 0), **win)
    with pytest.raises(ValueError, match="points"):
        branch_and_bound_search(mr, np.zeros((5, 3)), (0, 0, 0), **win)
    with pytest.raises(ValueError, match="pose"):
        branch_and_bound_search(mr, pts, (0, np.inf, 0), **win)
    with pytest.raises(ValueError, match="step_th"):
        branch_and_bound_search(mr, pts, (0, 0, 0), window_xy=0.5, window_th=0.1, step_th=0.0)
    with pytest.raises(ValueError, match="window_xy"):
        branch_and_bound_search(mr, pts, (0, 0, 0), window_xy=-1.0, window_th=0.1, step_th=0.02)
    with pytest.raises(ValueError, match="min_score"):
        branch_and_bound_search(mr, pts, (0, 0, 0), min_score=np.nan, **win)
    with pytest.raises(ValueError, match="window_xy: .* does not fit"):
        branch_and_bound_search(mr, pts, (0, 0, 0), window_xy=100.0, window_th=0.1, step_th=0.02)


def _exclusion_scene(seed: int):
    """Random walls, a noisy scan of them 0.15 m / 0.04 rad off the window's centre: (score grid,
    its multi-resolution tables, scan points, centre, window) for the ``exclude`` tests."""
    rng = np.random.default_rng(seed)
    walls = _random_walls(rng)
    grid = _grid(walls, 0.1, 1.5)
    scan = walls[rng.choice(len(walls), 80)] + rng.normal(0, 0.03, (80, 2))
    true = np.array([0.2, -0.1, 0.1])
    pts = _to_robot(scan - true[:2], true[2])
    center = true + np.array([0.1, 0.1, -0.04])
    return grid, MultiResolutionGrid(grid, 6), pts, center, dict(window_xy=1.5, window_th=0.25, step_th=0.01)


@pytest.mark.parametrize("seed", range(3))
def test_excluded_neighbourhood_gives_the_runner_up_of_the_lattice(seed):
    """``exclude`` = (best pose, half_xy, half_th): the result is the exhaustive lattice's best
    pose outside that box (the runner-up place), with its exact score; a box covering the whole
    window gives (center, -inf)."""
    grid, mr, pts, center, win = _exclusion_scene(10 + seed)
    best, _ = branch_and_bound_search(mr, pts, center, **win)
    box = (best, 0.35, 0.06)
    pose, score = branch_and_bound_search(mr, pts, center, exclude=box, **win)
    ths, dx, dy, sc = lattice_scores(grid, pts, center, **win)
    x, y = center[0] + dx, center[1] + dy
    inside = ((np.abs(ths - best[2]) <= 0.06 + 1e-9)[:, None]
              & ((np.abs(x - best[0]) <= 0.35 + 1e-9) & (np.abs(y - best[1]) <= 0.35 + 1e-9))[None, :])
    want = sc[~inside].max()
    assert abs(score - want) <= 1e-9 * max(1.0, abs(want))
    assert abs(pose[0] - best[0]) > 0.35 - 1e-6 or abs(pose[1] - best[1]) > 0.35 - 1e-6 or abs(pose[2] - best[2]) > 0.06 - 1e-6
    assert score < sc.max()
    whole = branch_and_bound_search(mr, pts, center, exclude=(center, 2.0, 1.0), **win)
    assert whole[1] == -np.inf and np.allclose(whole[0], center)
    with pytest.raises(ValueError, match="exclude"):
        branch_and_bound_search(mr, pts, center, exclude=(center, -1.0, 0.1), **win)


@pytest.mark.parametrize("seed", range(3))
def test_a_list_of_excluded_boxes_gives_the_best_pose_outside_all_of_them(seed):
    """``exclude`` = [box, box, ...]: the exhaustive lattice's best pose outside every box (the
    third distinct place after the best and the runner-up), with its exact score."""
    grid, mr, pts, center, win = _exclusion_scene(20 + seed)
    best, _ = branch_and_bound_search(mr, pts, center, **win)
    second, _ = branch_and_bound_search(mr, pts, center, exclude=(best, 0.35, 0.06), **win)
    boxes = [(best, 0.35, 0.06), (second, 0.35, 0.06)]
    pose, score = branch_and_bound_search(mr, pts, center, exclude=boxes, **win)
    ths, dx, dy, sc = lattice_scores(grid, pts, center, **win)
    x, y = center[0] + dx, center[1] + dy
    inside = np.zeros(sc.shape, bool)
    for p, h, t in boxes:
        inside |= ((np.abs(ths - p[2]) <= t + 1e-9)[:, None]
                   & ((np.abs(x - p[0]) <= h + 1e-9) & (np.abs(y - p[1]) <= h + 1e-9))[None, :])
    want = sc[~inside].max()
    assert abs(score - want) <= 1e-9 * max(1.0, abs(want))
    for p, h, t in boxes:
        assert abs(pose[0] - p[0]) > h - 1e-6 or abs(pose[1] - p[1]) > h - 1e-6 or abs(pose[2] - p[2]) > t - 1e-6
