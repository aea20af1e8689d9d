"""Corridor loop matches as partial closures (issue 9, ``LoopConfig.ridge_closures``): wide along
the corridor, tight across and in heading; the full-covariance pairwise cycle test; the smoother."""
import math

import gtsam
import numpy as np
import pytest

from factors.fields import DistanceField
from factors.scan import EndPointResidual, ScoreGrid, ridge_profile
from slam.frontend2d import FrontEndConfig
from slam.laser2d import LaserConfig, LaserSLAM
from slam.loops2d import Candidate, ClosureVerifier, LoopConfig, LoopSearch, cycle_covariance
from slam.posegraph import LoopClosure, edge_noise
from slam.se2 import compose, expmap, logmap, relative_pose


def _corridor(length: float = 40.0, half_width: float = 1.0, end: float | None = None) -> np.ndarray:
    """Points of two parallel walls y = +-half_width along x in [-length/2, length/2] (+ an end wall at x = end)."""
    x = np.arange(-length / 2, length / 2, 0.02)
    pts = [np.c_[x, np.full_like(x, half_width)], np.c_[x, np.full_like(x, -half_width)]]
    if end is not None:
        y = np.arange(-half_width, half_width, 0.02)
        pts.append(np.c_[np.full_like(y, end), y])
    return np.concatenate(pts)


def _scan_of(walls: np.ndarray, pose: np.ndarray, max_range: float = 6.0) -> np.ndarray:
    """The walls' points within ``max_range`` of ``pose``, in its frame (a scan along the corridor)."""
    local = relative_pose(np.broadcast_to(pose, (walls.shape[0], 3)), np.c_[walls, np.zeros(len(walls))])[:, :2]
    return local[np.hypot(local[:, 0], local[:, 1]) < max_range][::3]


def _grid(points: np.ndarray) -> ScoreGrid:
    field = DistanceField.from_points(points, 0.08, margin=0.5, max_dist=0.5)
    return ScoreGrid(field, EndPointResidual.make(sigma=0.12, max_dist=0.5).model, pad=30)


def test_ridge_profile_is_flat_along_an_open_corridor_and_peaked_at_its_end():
    """Along an open corridor the profile is the uniform of the line ((hi - lo)^2 / 12); with an end
    wall in view the posterior along the corridor is centred on the true position, a few cm wide."""
    scan = _scan_of(_corridor(), np.zeros(3))
    mean, var = ridge_profile(_grid(_corridor()), scan, np.zeros(3), (1.0, 0.0), lo=-4.0, hi=4.0)
    assert abs(mean) < 0.3 and abs(var - 8.0 ** 2 / 12) < 0.15 * 8.0 ** 2 / 12
    walls = _corridor(end=3.0)
    scan = _scan_of(walls, np.array([0.5, 0.0, 0.0]))
    mean, var = ridge_profile(_grid(walls), scan, np.zeros(3), (1.0, 0.0), lo=-4.0, hi=4.0)
    assert abs(mean - 0.5) < 0.1 and math.sqrt(var) < 0.1
    with pytest.raises(ValueError, match="hi > lo"):
        ridge_profile(_grid(walls), scan, np.zeros(3), (1.0, 0.0), lo=1.0, hi=1.0)


def _corridor_search(mode: str, truth: np.ndarray, estimate: np.ndarray, window: float = 3.0):
    walls = _corridor()
    n = 40
    kf_pose = [np.zeros(3)] * (n - 1) + [estimate]
    kf_points = [_scan_of(walls, np.zeros(3), 12.0)] * (n - 1)
    scan = _scan_of(walls, truth, 6.0)            # inside the submap over the whole window: no end in view
    search = LoopSearch(LoopConfig(ridge_closures=mode, ridge_confirm="any"), FrontEndConfig())
    prior = np.diag([(window / 3) ** 2, (window / 3) ** 2, 0.1 ** 2])
    found = search.search(n - 1, scan, [Candidate(0, window, 0.35, prior)], kf_pose, kf_points + [scan], info_scale=1.0)
    return found, search


def test_corridor_match_is_a_partial_closure_wide_along_tight_across():
    """A corridor 40 m long, 2 m wide: the match is a ridge along the corridor (the ridge test drops
    it with ``ridge_closures`` off); on, it is kept with its covariance wide along (at least the
    window's uniform variance) and tight across and in heading, the across-corridor offset and the
    heading of the truth, and (mode "window") the estimate's position along the corridor."""
    truth = np.array([0.6, 0.25, 0.04])
    estimate = np.array([1.5, 0.0, 0.0])
    found, search = _corridor_search("off", truth, estimate)
    assert found == [] and search.stats["loop_ambiguous"] == 1
    for mode in ("window", "profile"):
        (lc,), search = _corridor_search(mode, truth, estimate)
        assert lc.ridge and search.stats["loop_ridge"] == 1
        S = lc.covariance
        assert np.allclose(S, S.T) and np.linalg.eigvalsh(S).min() > 0
        th = -lc.relative[2]                                           # the corridor in the match's body frame
        along, across = np.array([math.cos(th), math.sin(th), 0.0]), np.array([-math.sin(th), math.cos(th), 0.0])
        assert math.sqrt(along @ S @ along) > 3.0 / math.sqrt(3) * 0.9  # along: the window's uniform (w / sqrt 3)
        assert math.sqrt(across @ S @ across) < 0.05 and math.sqrt(S[2, 2]) < 0.02   # across, heading: the match's
        assert abs(lc.relative[1] - truth[1]) < 0.05 and abs(lc.relative[2] - truth[2]) < 0.01
        if mode == "window":
            assert abs(lc.relative[0] - estimate[0]) < 0.1              # no pull along the corridor
    found, search = _corridor_search("window", truth, estimate, window=LoopConfig().min_window_xy)
    assert found == [] and search.stats["loop_ambiguous"] == 1       # the estimate trusted: dropped as before
    with pytest.raises(ValueError, match="ridge_closures"):
        LoopConfig(ridge_closures="on")
    with pytest.raises(ValueError, match="ridge_confirm"):
        LoopConfig(ridge_confirm="pair")


def test_a_corridor_closure_waits_for_a_full_closure_to_move_the_map():
    """``ridge_confirm``: two consistent corridor closures that disagree with the estimate across
    the corridor: "any" accepts them as a pair, "full" keeps them pending until a consistent
    full-rank closure arrives (then it and one of them: one partner), "none" drops them."""
    from slam.loops2d import RelativeBound
    n = 80
    kf_pose = [np.array([float(i), 0.0, 0.0]) for i in range(n)]
    wide = np.diag([4.0 ** 2, 0.02 ** 2, 0.005 ** 2])
    bound = RelativeBound(pos=np.tile(np.eye(2), (n, 1, 1)), cross=np.zeros((n, 2)), heading=np.full(n, 0.05 ** 2),
                          reached=np.ones(n, bool))
    seg = lambda a, b: np.diag([0.01 ** 2, 0.01 ** 2, 0.001 ** 2])
    def ridge_pair():                               # keyframes 60, 62 onto 0, 2: 0.3 m across off the estimate
        return [LoopClosure(0, 60, np.array([60.0, 0.3, 0.0]), wide, ridge=True),
                LoopClosure(2, 62, np.array([60.0, 0.3, 0.0]), wide, ridge=True)]
    full = LoopClosure(4, 64, np.array([60.0, 0.3, 0.0]), np.diag([0.02 ** 2, 0.02 ** 2, 0.005 ** 2]))
    for mode, first, then in (("any", 2, 0), ("full", 0, 2), ("none", 0, 0)):   # any: the full one then waits
        ver = ClosureVerifier(LoopConfig(ridge_confirm=mode))
        a, b = ridge_pair()
        assert len(ver.verify([a], kf_pose, bound, seg) + ver.verify([b], kf_pose, bound, seg)) == first, mode
        out = ver.verify([LoopClosure(4, 64, full.relative, full.covariance)], kf_pose, bound, seg)
        assert len(out) == then, mode


def test_smoother_with_a_corridor_closure_corrects_across_not_along():
    """Two poses, the second 1 m off along the corridor and 0.3 m / 0.05 rad across in the estimate;
    a corridor closure (the truth across and in heading, along: a wrong 2 m) in the smoother's
    Gaussian-uniform mixture: the optimum moves across and in heading to the closure, along it stays
    with the odometry."""
    odo = np.array([5.0, 0.3, 0.05])                 # x1 in x0's frame by odometry (truth: (5, 0, 0) across)
    rel = np.array([7.0, 0.0, 0.0])                  # the closure: across / heading right, along 2 m off
    cov = np.diag([4.0 ** 2, 0.02 ** 2, 0.005 ** 2])
    lc = LoopClosure(0, 1, rel, cov, outlier_density=math.sqrt(np.linalg.det(cov)) / (2 * 20.0) ** 2 / 2.0, ridge=True)
    slam = LaserSLAM(LaserConfig(progress=False))
    v = gtsam.Values()
    v.insert(0, gtsam.Pose2())
    v.insert(1, gtsam.Pose2(*odo))
    for scale in (30.0, 10.0, 3.0, 1.0):            # the smoother's graduated schedule
        g = gtsam.NonlinearFactorGraph()
        g.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(), gtsam.noiseModel.Isotropic.Sigma(3, 1e-4)))
        g.add(gtsam.BetweenFactorPose2(0, 1, gtsam.Pose2(*odo), edge_noise(np.diag([0.3 ** 2, 0.3 ** 2, 0.05 ** 2]), (0, 0, 0))))
        g.add(gtsam.BetweenFactorPose2(0, 1, gtsam.Pose2(*rel), slam._closure_noise(lc, scale)))
        v = gtsam.LevenbergMarquardtOptimizer(g, v).optimize()
    x1 = v.atPose2(1)
    assert abs(x1.y()) < 0.02 and abs(x1.theta()) < 0.005          # across and heading: the closure's
    assert abs(x1.x() - odo[0]) < 0.05 * 2.0 + 0.03                  # along: the odometry's (2 m closure, sigma 4 m)


def _numeric_cycle_cov(za, zb, ti, tk, Sa, Sb, Si, Sk, eps=1e-6):
    def r(xa, xb, xi, xk):
        zai = relative_pose(compose(za, expmap(xa)), np.zeros(3))
        pred = compose(compose(zai, compose(ti, expmap(xi))), compose(zb, expmap(xb)))
        return logmap(relative_pose(compose(tk, expmap(xk)), pred))[0]
    z = np.zeros(3)
    J = []
    for slot in range(4):
        cols = []
        for d in np.eye(3):
            args = [z, z, z, z]
            args[slot] = eps * d
            plus = r(*args)
            args[slot] = -eps * d
            cols.append((plus - r(*args)) / (2 * eps))
        J.append(np.array(cols).T)
    return sum(Jx @ Sx @ Jx.T for Jx, Sx in zip(J, (Sa, Sb, Si, Sk)))


def test_cycle_covariance_is_the_first_order_propagation():
    """cycle_covariance equals J Sigma J^T with the numeric Jacobians of the cycle residual (at a
    consistent cycle: t_k = z_a^-1 t_i z_b) for full (correlated) covariances of all four parts."""
    rng = np.random.default_rng(3)
    za, zb, ti = np.array([2.0, -1.0, 0.7]), np.array([-3.0, 0.5, -2.2]), np.array([6.0, 4.0, 1.1])
    tk = compose(compose(relative_pose(za, np.zeros(3)), ti), zb)[0]
    covs = []
    for _ in range(4):
        A = rng.normal(size=(3, 3)) * 0.1
        covs.append(A @ A.T + 1e-3 * np.eye(3))
    pred = compose(compose(relative_pose(za, np.zeros(3)), ti), zb)[0]
    ours = cycle_covariance(za, zb, pred, covs[0], covs[1], covs[2], covs[3])
    assert np.allclose(ours, _numeric_cycle_cov(za, zb, ti, tk, *covs), atol=1e-7)


def test_pairwise_test_with_corridor_closures_uses_their_full_covariance():
    """Two corridor closures along one corridor (x), keyframes a and b at the same place: they may
    disagree along the corridor (3 m, within their 4 m sigma) and stay consistent; 0.5 m across is
    inconsistent with the full test, while the isotropic bound (the largest eigenvalue, used when
    neither is a corridor closure) lets it through."""
    cov = np.diag([4.0 ** 2, 0.02 ** 2, 0.005 ** 2])
    kf_pose = [np.zeros(3), np.array([1.0, 0.0, 0.0]), np.array([10.0, 0.0, 0.0]), np.array([11.0, 0.0, 0.0])]
    seg = lambda a, b: np.diag([0.02 ** 2, 0.02 ** 2, 0.002 ** 2])
    ver = ClosureVerifier(LoopConfig())
    def pair(dx, dy, ridge):
        a = LoopClosure(0, 2, np.array([10.0, 0.0, 0.0]), cov, ridge=ridge)
        b = LoopClosure(1, 3, np.array([10.0 + dx, dy, 0.0]), cov, ridge=ridge)
        return a, b
    assert ver._consistent(*pair(3.0, 0.0, True), kf_pose, seg)       # along: they know nothing there
    assert not ver._consistent(*pair(0.0, 0.5, True), kf_pose, seg)   # across: they do
    assert ver._consistent(*pair(0.0, 0.5, False), kf_pose, seg)      # the isotropic bound cannot tell
