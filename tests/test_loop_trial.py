"""Corrections on trial (LoopConfig.trial, loops2d.Trial, issue 9): a pair of closures that confirm each
other without independent evidence is accepted, then retracted unless a later independent closure
agrees with the corrected estimate within ``confirm_within`` keyframes."""
import gtsam
import numpy as np

from slam.loops2d import ClosureVerifier, LoopConfig, Trial
from slam.posegraph import LoopClosure
from slam.se2 import compose, relative_pose
from tests.test_laser2d import straight_line

X = gtsam.symbol_shorthand.X


def test_pair_sharing_its_evidence_is_unproven_an_independent_pair_is_not():
    """Consecutive keyframes onto overlapping submaps (10 / 14: 4 apart, <= 2 ``submap``) confirm each
    other and are accepted, marked unproven with ``trial``; a pair onto submaps 30 apart is independent
    evidence (not unproven); without ``trial`` nothing is unproven."""
    est, b, seg, closure = straight_line(drift=5.0, bound_xy=30.0, bound_th=0.1)
    v = ClosureVerifier(LoopConfig(trial=True))
    assert v.verify([closure(10, 70, 3.0)], list(est), b, seg) == []
    got = v.verify([closure(14, 72, 3.0)], list(est), b, seg)
    assert sorted((c.i, c.j) for c in got) == [(10, 70), (14, 72)]
    assert sorted((c.i, c.j) for c in v.unproven) == [(10, 70), (14, 72)]
    v = ClosureVerifier(LoopConfig(trial=True))
    v.verify([closure(10, 70)], list(est), b, seg)
    got = v.verify([closure(40, 100)], list(est), b, seg)
    assert len(got) == 2 and v.unproven == []
    v = ClosureVerifier(LoopConfig(trial=False))
    v.verify([closure(10, 70, 3.0)], list(est), b, seg)
    assert len(v.verify([closure(14, 72, 3.0)], list(est), b, seg)) == 2 and v.unproven == []


def test_pair_consistent_with_a_recent_independent_closure_is_proven():
    """A true pair of consecutive keyframes (10 / 14 seen from 70 / 72) with an accepted true closure of
    keyframe 66 onto 40 (independent of both, 6 keyframes before): proven by it, not on trial. The same
    pair 3 m off along the line (an alias) is inconsistent with that closure: unproven; so is the true
    pair when the closure is older than ``confirm_within`` keyframes."""
    est, b, seg, closure = straight_line(drift=5.0, bound_xy=30.0, bound_th=0.1)
    for off, j_old, unproven in ((0.0, 66, 0), (3.0, 66, 2), (0.0, 5, 2)):
        old = closure(40 if j_old == 66 else 0, j_old)
        v = ClosureVerifier(LoopConfig(trial=True))
        v.verify([closure(10, 70, off)], list(est), b, seg, [old])
        got = v.verify([closure(14, 72, off)], list(est), b, seg, [old])
        assert len(got) == 2 and len(v.unproven) == unproven, (off, j_old)


def test_trial_confirmed_only_by_a_later_independent_closure_across_the_loop():
    """Members (10, 70), (14, 72): a closure of keyframe 90 onto submap 30 confirms (later, older end
    before 72 - ``min_gap``, 16+ keyframes from both members' submaps); onto submap 18 (shares keyframes
    with 14's), onto keyframe 60 (inside the corrected stretch: a local loop) or of keyframe 72 itself
    (not later) it does not."""
    cfg = LoopConfig(trial=True)
    cov = np.eye(3) * 1e-4
    lc = lambda i, j: LoopClosure(i, j, np.zeros(3), cov)
    t = Trial([lc(10, 70), lc(14, 72)], 72, 0, [])
    assert t.confirmed_by(lc(30, 90), cfg)
    assert not t.confirmed_by(lc(18, 90), cfg)
    assert not t.confirmed_by(lc(60, 95), cfg)
    assert not t.confirmed_by(lc(40, 72), cfg)


def _pipeline(n: int = 80):
    """A LaserSLAM with ``n`` keyframes on a line (1 m apart), their chain factors and one old closure."""
    from slam.laser2d import LaserConfig, LaserSLAM
    s = LaserSLAM(LaserConfig(loops=LoopConfig(trial=True), progress=False))
    noise = gtsam.noiseModel.Isotropic.Sigma(3, 0.01)
    for k in range(n):
        p = np.array([float(k), 0.0, 0.0])
        s.kf_pose.append(p)
        s.values.insert(X(k), gtsam.Pose2(*p))
        if k:
            s.graph.add(gtsam.BetweenFactorPose2(X(k - 1), X(k), gtsam.Pose2(1.0, 0.0, 0.0), noise))
    s.closures.append(LoopClosure(0, 40, relative_pose(s.kf_pose[0], s.kf_pose[40])[0], np.eye(3) * 1e-4))
    return s


def test_trial_without_confirmation_is_retracted_and_the_estimate_restored():
    """A pair at keyframe 79 moves the map (the smoother shifts keyframes 60-79 by 3 m); keyframes 80-84
    follow from the shifted estimate. Past ``confirm_within`` keyframes with no confirming closure, the
    pair and the closure accepted since are retracted: the old closure stays, keyframes 0-79 are the
    estimate before the pair again and the newer ones keep their chain from keyframe 79."""
    s = _pipeline()
    cov = np.eye(3) * 1e-4
    pair = [LoopClosure(10, 78, np.zeros(3), cov), LoopClosure(14, 79, np.zeros(3), cov)]
    s.closures += pair
    s.open_trial(pair)
    before = [p.copy() for p in s.kf_pose]
    assert s.trial is not None and s.trial.first == 1 and s.trial.start == 79
    for k in range(60, 80):                     # the correction the smoother applied
        s.kf_pose[k] = s.kf_pose[k] + [3.0, 0.0, 0.0]
    s.closures.append(LoopClosure(50, 79, np.zeros(3), cov))    # accepted during the trial
    for k in range(80, 80 + cfg_window(s) + 1):
        p = compose(s.kf_pose[k - 1], np.array([1.0, 0.0, 0.01]))[0]
        s.kf_pose.append(p)
        s.values.insert(X(k), gtsam.Pose2(*p))
        s.judge_trial([])
        if s.trial is None:
            break
    assert s.trial is None and s.stats["retracted"] == 3
    assert len(s.closures) == 1 and len(s.retracted) == 3
    np.testing.assert_allclose(np.array(s.kf_pose[:80]), np.array(before), atol=1e-12)
    k = len(s.kf_pose) - 1
    np.testing.assert_allclose(relative_pose(s.kf_pose[79], s.kf_pose[k])[0],
                               relative_pose(before[79] + [3.0, 0, 0], compose_chain_end(before[79] + [3.0, 0, 0], k - 79))[0],
                               atol=1e-9)
    np.testing.assert_allclose(np.array([s.values.atPose2(X(j)).x() for j in range(k + 1)]),
                               np.array(s.kf_pose)[:, 0], atol=1e-9)


def test_trial_confirmed_keeps_its_closures():
    """The same pair, then a closure of keyframe 84 onto keyframe 30 agreeing with the corrected estimate:
    confirmed, nothing retracted."""
    s = _pipeline()
    cov = np.eye(3) * 1e-4
    pair = [LoopClosure(10, 78, np.zeros(3), cov), LoopClosure(14, 79, np.zeros(3), cov)]
    s.closures += pair
    s.open_trial(pair)
    for k in range(80, 85):
        s.kf_pose.append(np.array([float(k), 0.0, 0.0]))
    s.judge_trial([LoopClosure(30, 84, np.zeros(3), cov)])
    assert s.trial is None and s.stats["trials_confirmed"] == 1 and len(s.closures) == 3


def cfg_window(s) -> int:
    return s.cfg.loops.confirm_within


def compose_chain_end(p: np.ndarray, steps: int) -> np.ndarray:
    for _ in range(steps):
        p = compose(p, np.array([1.0, 0.0, 0.01]))[0]
    return p
