"""The region map's search when the bound is wider than the window cap (LoopConfig.region_search, issue 9)."""
import numpy as np

from slam.se2 import compose
from tests.test_laser2d import _two_corridors


def _far_scene(sigma: float = 30.0):
    """``_two_corridors`` (B's niches elsewhere), but the estimate after the loop puts keyframe 110 (truly in
    A at x = 2) 60 m from A and 40 m from B, a ``sigma`` m bound: k sigma far beyond ``max_window_xy``."""
    kf_pose, kf_points, scan, bound, truth = _two_corridors((-8.0, 0.0, 6.0, 12.0))
    kf_pose[-1] = np.array([2.0, 60.0, 0.05])
    bound.pos[:] = np.eye(2) * sigma ** 2
    return kf_pose, kf_points, scan, bound, truth


def test_region_map_reaches_the_partner_beyond_the_window_cap():
    """The nearest submaps (B's) are searched in capped windows that cannot hold A, 60 m off; the map of
    the far keyframes, searched over the 60 m window, puts the robot in A: the candidate is A's submap
    with the optimum as the smallest window's centre, and the match lands at the truth (5 cm)."""
    from slam.frontend2d import FrontEndConfig
    from slam.loops2d import LoopConfig, LoopSearch, select_candidates
    cfg = LoopConfig()
    kf_pose, kf_points, scan, bound, truth = _far_scene()
    k, poses = len(kf_pose) - 1, np.array(kf_pose)
    near = select_candidates(poses, bound, k, cfg)
    assert near and all(40 <= c.j <= 80 for c in near) and all(c.window_xy == cfg.max_window_xy for c in near)
    search = LoopSearch(cfg, FrontEndConfig())
    (cand,) = search.region_candidate(k, poses, bound, scan, kf_points, version=0)
    assert cand.region and cand.j < 40 and cand.window_xy == cfg.min_window_xy
    assert np.hypot(*(compose(kf_pose[cand.j], cand.guess)[0][:2] - truth[:2])) < 0.5
    found = search.search(k, scan, [cand], kf_pose, kf_points, info_scale=max(1.0, len(scan) / 180))
    assert found and search.stats["region_searched"] == 1
    np.testing.assert_allclose(compose(kf_pose[found[0].i], found[0].relative)[0], truth, atol=0.05)
    search.region_candidate(k, poses, bound, scan, kf_points, version=0)
    assert search.stats["region_builds"] == 1        # the map is kept while the estimate is


def test_region_map_stays_off_while_the_window_holds_the_bound():
    """A bound whose k sigma is inside the cap (5 m sigma, 15 m): no keyframe is far, no region try."""
    from slam.frontend2d import FrontEndConfig
    from slam.loops2d import LoopConfig, LoopSearch
    kf_pose, kf_points, scan, bound, _ = _far_scene(sigma=5.0)
    search = LoopSearch(LoopConfig(), FrontEndConfig())
    assert search.region_candidate(len(kf_pose) - 1, np.array(kf_pose), bound, scan, kf_points, version=0) == []


def test_region_map_is_cropped_to_the_reach_of_the_window():
    """A far keyframe whose end points lie 1 km away (a large map) does not enter the region map: its
    tables span at most the window, the usable range and the slack about the robot, and the candidate
    is the one of the map without it."""
    from slam.frontend2d import FrontEndConfig
    from slam.loops2d import REGION_SLACK, LoopConfig, LoopSearch
    cfg, fe = LoopConfig(), FrontEndConfig()
    kf_pose, kf_points, scan, bound, _ = _far_scene()
    k, poses = len(kf_pose) - 1, np.array(kf_pose)
    (ref,) = LoopSearch(cfg, fe).region_candidate(k, poses, bound, scan, kf_points, version=0)
    poses[5] = poses[5] + np.array([1000.0, 0.0, 0.0])
    search = LoopSearch(cfg, fe)
    (cand,) = search.region_candidate(k, poses, bound, scan, kf_points, version=0)
    grid = search._region[2].grid
    reach = cfg.region_window_xy + fe.usable_range + 2 * REGION_SLACK + fe.max_dist
    assert max(grid.table.shape) * grid.res <= 2 * reach + 2 * (grid.pad + 2) * grid.res
    assert cand.j == ref.j
    np.testing.assert_allclose(cand.guess, ref.guess, atol=1e-9)
