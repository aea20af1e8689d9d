"""Wide-window loop hypotheses (``LoopConfig.hypotheses``): the k-th distinct optimum of a branch-and-
bound window (``LoopSearch.alternatives``) and the largest mutually consistent set over the pending
hypotheses and the map (``ClosureVerifier.hypotheses``, PCM)."""
import numpy as np

from slam.posegraph import LoopClosure
from slam.se2 import compose, relative_pose
from tests.test_laser2d import _niche_corridor, _seen_from, straight_line


def _look_alike_corridor():
    """A corridor with two copies of one niche pattern 12 m apart; the robot is truly at the first
    copy, whose middle niche's back wall the map never saw (a door open on the earlier pass): the
    map's exact copy is the second one, 12 m away (the alias)."""
    offsets = (-2.5, 0.0, 2.0)
    truth = np.array([0.5, 0.0, 0.0])
    walls = _niche_corridor(0.0, [truth[0] + o for o in offsets] + [truth[0] + 12.0 + o for o in offsets],
                            half_length=30.0)
    door = (np.abs(walls[:, 0] - truth[0]) < 0.45) & (np.abs(walls[:, 1] - 2.0) < 1e-6)
    kf_pose = [np.array([x, 0.0, 0.0]) for x in np.linspace(-4.0, 16.0, 40)] * 2
    kf_points = [_seen_from(p, walls[~door]) for p in kf_pose]
    scan = _seen_from(truth, walls, reach=4.0)[::2]
    kf_pose[-1], kf_points[-1] = np.array([3.5, 0.3, 0.02]), scan      # estimate 3 m off after a loop
    return kf_pose, kf_points, scan, truth


def _search(hypotheses: int):
    from slam.frontend2d import FrontEndConfig
    from slam.loops2d import Candidate, LoopConfig, LoopSearch
    kf_pose, kf_points, scan, truth = _look_alike_corridor()
    search = LoopSearch(LoopConfig(hypotheses=hypotheses), FrontEndConfig())
    prior = np.diag([4.0 ** 2, 4.0 ** 2, 0.1 ** 2])
    cand = Candidate(20, 12.5, 0.35, prior)
    assert search.wide(cand)
    found = search.search(79, scan, [cand], kf_pose, kf_points, info_scale=max(1.0, len(scan) / 180))
    return found, search.found_hypotheses, kf_pose, truth


def test_the_true_place_is_kept_as_a_hypothesis_when_an_alias_matches_best():
    """The window's best match is the look-alike 12 m away; the second distinct optimum (branch and
    bound with the best's box left out) is the true place, and it passes the quality and ridge
    tests: a hypothesis. Off (0), no hypotheses are made."""
    found, hyps, kf_pose, truth = _search(2)
    at = lambda lc: compose(kf_pose[lc.i], lc.relative)[0]
    assert len(found) == 1
    np.testing.assert_allclose(at(found[0]), truth + [12.0, 0.0, 0.0], atol=0.05)   # the alias wins the window
    assert hyps and any(np.allclose(at(h), truth, atol=0.05) for h in hyps)
    assert all(h.quality >= 0.75 for h in hyps)
    found0, hyps0, _, _ = _search(0)
    assert hyps0 == [] and len(found0) == 1 and np.allclose(at(found0[0]), at(found[0]))


def _line():
    """3 m estimate error after a long loop, a 4 m / 0.1 rad bound (``straight_line``)."""
    return straight_line(drift=3.0, bound_xy=4.0, bound_th=0.1)


def test_hypotheses_that_several_tries_agree_on_are_accepted_the_scattered_aliases_not():
    """Each try's best match is an alias (scattered: +5, -6, +7 m along the corridor), its hypothesis
    the true place. Alone a hypothesis waits; after the second try the true pair is the largest
    consistent set (the aliases are inconsistent with each other): accepted, the aliases not."""
    from slam.loops2d import ClosureVerifier, LoopConfig
    est, wide, seg, closure = _line()
    v = ClosureVerifier(LoopConfig(hypotheses=2))
    accepted: list = []
    for k, alias in ((70, 5.0), (72, -6.0)):
        accepted += v.verify([closure(k - 60, k, off=alias)], est, wide, seg)
        accepted += v.hypotheses([closure(k - 58, k)], est, wide, seg, accepted)
        if k == 70:
            assert accepted == [] and len(v.pool) == 1 and not v.moves_map
    assert sorted((c.i, c.j) for c in accepted) == [(12, 70), (14, 72)] and v.moves_map
    assert v.stats["hypothesis_sets"] == 1 and v.pool == []
    assert len(v.pending) == 2                           # the aliases wait, unconfirmed
    off = ClosureVerifier(LoopConfig())
    assert off.verify([closure(10, 70, off=5.0)], est, wide, seg) == []
    assert off.verify([closure(12, 72, off=-6.0)], est, wide, seg) == []   # main: nothing closes


def test_an_alias_pair_inconsistent_with_the_map_is_rejected():
    """Two hypotheses that agree with each other (the same 4 m look-alike shift) but not with a
    closure accepted just before: left out (the map is evidence, PCM); without that closure they
    would be accepted. A tie between two consistent sets (true pair against alias pair) accepts
    neither."""
    from slam.loops2d import ClosureVerifier, LoopConfig
    est, wide, seg, closure = _line()
    true = closure(8, 68)
    v = ClosureVerifier(LoopConfig(hypotheses=2))
    assert v.hypotheses([closure(10, 70, off=4.0)], est, wide, seg, [true]) == []
    assert v.hypotheses([closure(12, 72, off=4.0)], est, wide, seg, [true]) == []
    v = ClosureVerifier(LoopConfig(hypotheses=2))
    v.hypotheses([closure(10, 70, off=4.0)], est, wide, seg, [])
    assert len(v.hypotheses([closure(12, 72, off=4.0)], est, wide, seg, [])) == 2
    v = ClosureVerifier(LoopConfig(hypotheses=2))
    assert v.hypotheses([closure(10, 70, off=4.0), closure(11, 70)], est, wide, seg, []) == []
    assert v.hypotheses([closure(12, 72, off=4.0), closure(13, 72)], est, wide, seg, []) == []
    assert v.stats["hypothesis_sets"] == 0 and len(v.pool) == 4


def test_max_clique_counts_keyframes_and_breaks_ties_by_posterior():
    from slam.loops2d import _max_clique
    N = lambda j, lp: LoopClosure(0, j, np.zeros(3), np.eye(3), log_posterior=lp)
    a, b, c, d = N(1, 0.0), N(2, 0.0), N(2, -1.0), N(3, -5.0)
    edges = {frozenset(p) for p in ((0, 1), (0, 2), (1, 2), (2, 3))}
    nodes = [a, b, c, d]
    idx = {id(x): i for i, x in enumerate(nodes)}
    ok = lambda x, y: frozenset((idx[id(x)], idx[id(y)])) in edges
    same = lambda got, want: len(got) == len(want) and all(g is w for g, w in zip(got, want))
    assert same(_max_clique(nodes, ok), [a, b, c])       # 2 keyframes, summed -1 against {c, d}'s -6
    edges.clear()
    edges |= {frozenset(p) for p in ((0, 1), (0, 3), (1, 3), (0, 2))}
    assert same(_max_clique(nodes, ok), [a, b, d])       # 3 keyframes beat {a, c}'s 2, whatever the posterior
    assert _max_clique([], ok) == []


def test_within_is_the_chi_square_gate_of_a_mode():
    from slam.loops2d import _within
    cov = np.diag([0.1 ** 2, 0.1 ** 2, 0.01 ** 2])
    assert _within(np.zeros(3), cov, np.array([0.2, 0.0, 0.0]), 14.16)       # 2 sigma
    assert not _within(np.zeros(3), cov, np.array([0.4, 0.0, 0.0]), 14.16)   # 4 sigma


def test_the_pipeline_hands_the_tries_hypotheses_to_the_verifier():
    """``LaserSLAM.verify`` takes the search's hypotheses (also when the try's best matched nothing)
    and gives them to ``ClosureVerifier.hypotheses``: one alone waits in the pool."""
    from slam.laser2d import LaserConfig, LaserSLAM
    from slam.loops2d import LoopConfig
    est, wide, seg, closure = _line()
    s = LaserSLAM(LaserConfig(loops=LoopConfig(hypotheses=2), progress=False))
    s.kf_pose, s._bound = est, wide
    h = closure(10, 70)
    s.loop_search.found_hypotheses = [h]
    s.verify([])
    assert s.loop_search.found_hypotheses == [] and len(s.verifier.pool) == 1 and s.verifier.pool[0] is h
    assert s.closures == []
