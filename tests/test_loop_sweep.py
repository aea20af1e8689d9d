"""The k-sigma region's sweep when the bound is wider than the window cap (LoopConfig.sweep, issue 9)."""
import numpy as np

from slam.posegraph import LoopClosure
from slam.se2 import compose, relative_pose
from tests.test_laser2d import _two_corridors, straight_line


def _far_scene(sigma: float = 30.0):
    """``_two_corridors`` (B's niches elsewhere), but the estimate after the loop puts keyframe 110 (truly in
    A at x = 2) 60 m from A and 40 m from B, a ``sigma`` m bound: k sigma far beyond ``max_window_xy``."""
    kf_pose, kf_points, scan, bound, truth = _two_corridors((-8.0, 0.0, 6.0, 12.0))
    kf_pose[-1] = np.array([2.0, 60.0, 0.05])
    bound.pos[:] = np.eye(2) * sigma ** 2
    return kf_pose, kf_points, scan, bound, truth


def test_sweep_reaches_the_partner_beyond_the_window_cap():
    """The capped window about the estimate (the nearest submaps, B's) cannot hold A, 60 m off; the sweep
    offers the places of the region, the most probable (B's) first, each once per ``confirm_within``
    keyframes; over a few tries it reaches A, whose window about its own keyframe holds the truth:
    the match lands there (5 cm). With ``sweep`` = 0 nothing is swept."""
    from slam.frontend2d import FrontEndConfig
    from slam.loops2d import LoopConfig, LoopSearch, select_candidates, sweep_candidates
    cfg = LoopConfig(sweep=2)
    kf_pose, kf_points, scan, bound, truth = _far_scene()
    k, poses = len(kf_pose) - 1, np.array(kf_pose)
    near = select_candidates(poses, bound, k, cfg)
    assert near and all(40 <= c.j <= 80 for c in near) and all(c.window_xy == cfg.max_window_xy for c in near)
    assert sweep_candidates(poses, bound, k, LoopConfig(), [c.j for c in near], {}) == []
    tried: dict[int, int] = {}
    tries = [sweep_candidates(poses, bound, k, cfg, [c.j for c in near], tried) for _ in range(12)]
    flat = [c for t in tries for c in t]
    assert all(len(t) <= 2 for t in tries) and len({c.j for c in flat}) == len(flat)   # each place once
    assert flat[0].j >= 40 and any(c.j < 40 for c in flat)                           # B first, then A
    assert all(c.swept and c.window_xy == cfg.overlap_radius and np.allclose(c.guess[:2], 0.0) for c in flat)
    search = LoopSearch(cfg, FrontEndConfig())
    found = search.search(k, scan, [c for c in flat if c.j < 40], kf_pose, kf_points, info_scale=max(1.0, len(scan) / 180))
    at_a = [lc for lc in found if lc.i < 40]
    assert at_a and all(lc.swept for lc in at_a) and search.stats["loop_swept"] > 0
    best = max(at_a, key=lambda lc: lc.quality)
    np.testing.assert_allclose(compose(kf_pose[best.i], best.relative)[0], truth, atol=0.05)


def test_sweep_stays_off_while_the_window_holds_the_bound():
    """A bound whose k sigma is inside the cap (5 m sigma, 15 m): the capped window is enough, no sweep."""
    from slam.loops2d import LoopConfig, sweep_candidates
    kf_pose, _, _, bound, _ = _far_scene(sigma=5.0)
    kf_pose[-1] = np.array([2.0, 10.0, 0.05])
    assert sweep_candidates(np.array(kf_pose), bound, len(kf_pose) - 1, LoopConfig(sweep=2), [], {}) == []


def test_guided_search_goes_where_the_pending_match_puts_the_robot():
    """A pending swept match (keyframe 70 seen from 10, 0.5 m drift after 60) puts keyframe 76 where the
    truth is; the guided candidate's submap shares no keyframe with the match's (|centre - 10| > 8) and
    its window centre is that place. Non-swept pending matches guide nothing."""
    from slam.loops2d import LoopConfig, guided_candidates
    est, b, _, closure = straight_line(drift=0.5, bound_xy=30.0, bound_th=0.1)
    truth = np.c_[np.linspace(0, 40, 200), np.zeros(200), np.zeros(200)]
    a = closure(10, 70)
    cfg = LoopConfig(sweep=2)
    assert guided_candidates(np.array(est), b, 76, cfg, [a], []) == []
    a.swept = True
    (c,) = guided_candidates(np.array(est), b, 76, cfg, [a], [])
    assert abs(c.j - 10) > 2 * cfg.submap and c.swept and c.prior is None
    np.testing.assert_allclose(compose(est[c.j], c.guess)[0], truth[76], atol=1e-9)


def test_alias_confirmed_only_by_itself_is_rejected():
    """Two swept matches 3 m off along the line (a corridor alias) from consecutive keyframes onto
    overlapping submaps pass the cycle test together, but are one piece of evidence: pending, never
    accepted. A true match of another keyframe onto a disjoint submap confirms a true one. With
    ``independent`` the same holds for matches of the capped windows; without it they confirm."""
    from slam.loops2d import ClosureVerifier, LoopConfig
    est, b, seg, closure = straight_line(drift=5.0, bound_xy=30.0, bound_th=0.1)

    def swept(i, j, off=0.0):
        lc = closure(i, j, off)
        lc.swept = True
        return lc
    v = ClosureVerifier(LoopConfig(sweep=2))
    assert v.verify([swept(10, 70, 3.0)], list(est), b, seg) == []
    assert v.verify([swept(14, 72, 3.0)], list(est), b, seg) == []             # shares keyframes 10-18
    assert v.stats["not_independent"] >= 1 and v.stats["confirmed_pairs"] == 0
    got = v.verify([swept(30, 90)], list(est), b, seg)                          # disjoint, but inconsistent
    assert got == []
    got = v.verify([swept(40, 100)], list(est), b, seg)                         # confirms (30, 90)
    assert sorted((c.i, c.j) for c in got) == [(30, 90), (40, 100)]
    plain = ClosureVerifier(LoopConfig())
    plain.verify([closure(10, 70, 3.0)], list(est), b, seg)
    assert len(plain.verify([closure(14, 72, 3.0)], list(est), b, seg)) == 2    # the alias confirms itself
    strict = ClosureVerifier(LoopConfig(independent="all"))
    strict.verify([closure(10, 70, 3.0)], list(est), b, seg)
    assert strict.verify([closure(14, 72, 3.0)], list(est), b, seg) == []


def test_independent_capped_only_for_windows_at_the_cap():
    """``independent="capped"``: the alias pair of consecutive keyframes is refused when one of them was
    searched in a window at ``max_window_xy`` (``LoopClosure.capped``), and confirms as before when neither was."""
    import pytest
    from slam.loops2d import ClosureVerifier, LoopConfig
    est, b, seg, closure = straight_line(drift=5.0, bound_xy=30.0, bound_th=0.1)
    for capped, n in ((True, 0), (False, 2)):
        v = ClosureVerifier(LoopConfig(independent="capped"))
        a = closure(10, 70, 3.0)
        a.capped = capped
        v.verify([a], list(est), b, seg)
        assert len(v.verify([closure(14, 72, 3.0)], list(est), b, seg)) == n
    with pytest.raises(ValueError):
        LoopConfig(independent="yes")
