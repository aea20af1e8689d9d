"""Loop closing of the 2D laser pipeline, driven by the pose uncertainty.

1. ``relative_bound``: covariance of keyframe k's pose relative to every older keyframe j,
   propagated to first order along the fewest-edge path of the pose graph (odometry chain plus
   accepted closures). Perturbing edge a->b by delta (body frame of b) moves every pose beyond it
   rigidly about b, so keyframe k's world position moves by R_b v + omega J (p_k - p_b) and its
   heading by omega (J = 90 degree rotation). Summed over the path, these contributions are a
   quadratic polynomial in p_k, whose coefficients add up along the path: one breadth-first
   tree from k and pointer jumping give all of them at once (numpy, no loop over keyframes).
   One path instead of all of them: an upper bound on the marginal (information only adds).
2. ``select_candidates``: the older keyframes whose position can be within ``overlap_radius``
   of k at ``k_sigma`` standard deviations of that bound: the nearest submaps; with ``max_tries``
   above ``candidates`` (off by default) then the other places of that region (most probable
   first, each outside what the picks' submaps saw): after a long loop the true partner is tried
   even when a parallel corridor is nearer in the estimate. The search window of each is ``k_sigma`` standard deviations
   (position: largest eigenvalue; heading), at least the 1.2 m / 0.35 rad of the exhaustive
   search, at most 20 m / 1 rad. Beyond that cap (after a long loop the true place may lie in no
   nearest submap: ``region_search``, on) one more try per search: the older keyframes whose bound
   exceeds the cap as one map in the world frame, cropped to the window's reach; branch and bound
   of k's scan over the k-sigma window (up to 60 m) about the estimate; the submap of the keyframe
   nearest the optimum is then matched in the smallest window about it (``region_candidate``).
3. ``LoopSearch.search``: correlative search of k's scan in the submap of the candidate over
   that window (exhaustive ``factors.scan.correlative_search`` up to the lattice of a 1.2 m /
   0.35 rad window, beyond it the multi-resolution branch and bound of
   ``factors.correlative``, same optimum), refined by LM on the likelihood field;
   kept if its quality is high and its score surface is no ridge (lattice posterior std,
   Olson 2009). Quality = mean inlier responsibility over the beams that end where the
   submap's keyframes looked (``SubmapView``, ``overlap_quality``): a corridor revisited in the
   opposite direction, or a hall entered from another side, sees much the submap never saw;
   those beams are evidence neither for nor against the match (scored over all beams, such
   revisits fell below 0.75 and the loops after them stayed open: MIT CSAIL's doubled hall).
4. ``ClosureVerifier``: an innovation gate against the bound (chi-square, ``k_sigma`` probability),
   then closures that would move the map by more than their own uncertainty wait until a second
   closure confirms them: pairwise cycle consistency
   (z_a^-1 (+) T_ia^-1 T_ib (+) z_b against T_ka^-1 T_kb). One closure alone, e.g. in a
   symmetric corridor, never bends the map.
   Corrections on trial (``trial``, on by default): a pair that confirms itself from one stretch of
   map (consecutive keyframes onto overlapping submaps: not independent evidence) and that no recent
   independent closure vouches for is accepted, then retracted with everything accepted since unless
   a later independent closure across the loop follows within ``confirm_within`` keyframes
   (``Trial``, ``LaserSLAM.judge_trial``): a sequential test, the corrected estimate must keep matching.
In the smoother every closure carries the Gaussian-uniform mixture of ``factors.noise`` on the
covariance the verification used (``LoopClosure.covariance``).
"""
from __future__ import annotations

import math
import time
import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import breadth_first_order

from factors.correlative import MultiResolutionGrid, branch_and_bound_search
from factors.fields import DistanceField
from factors.scan import EndPointResidual, ScanToMap, ScoreGrid, correlative_search, lattice_covariance, refine
from slam.posegraph import LoopClosure
from slam.se2 import compose, logmap, relative_pose
from slam.frontend2d import FrontEndConfig, k_sigma_gate, sandwich_covariance, surface_runs, transform

_J = np.array([[0.0, -1.0], [1.0, 0.0]])
CACHED_SUBMAPS = 401              # submaps kept for later tries (fields, score grids, branch-and-bound
CACHE_BYTES = 8 << 30             # tables), the oldest dropped first, and at most this memory
REGION_REBUILD = 25               # the region map is rebuilt after this many more far keyframes (or a new estimate)
REGION_SLACK = 20.0               # ... or when the robot moved this far (m) from where it was cropped



@dataclass
class LoopConfig:
    min_gap: int = 30                 # candidates at least this many keyframes older
    every: int = 2                    # try closing every k-th keyframe
    candidates: int = 2               # the nearest candidate submaps per try ...
    max_tries: int = 2                # ... then the other places of the k-sigma region, most probable
                                      # first, up to this many submaps per try (<= candidates: the nearest only)
    submap: int = 4                   # submap = candidate keyframe +- this many keyframes
    k_sigma: float = 3.0              # candidate region and search window, in standard deviations
    overlap_radius: float = 4.0       # scans of keyframes this close overlap enough to match (m)
    min_window_xy: float = 1.2        # smallest search window (m, rad half widths)
    min_window_th: float = 0.35
    max_window_xy: float = 20.0       # largest search window (branch and bound beyond 1.2 m / 0.35 rad)
    max_window_th: float = 1.0
    step_th: float = 0.015
    coarse_res: float = 0.08          # coarse score grid cell (m)
    coarse_sigma: float = 0.12
    min_inliers: float = 0.75         # accept a match if its mean inlier responsibility >= this
    overlap_quality: bool = True      # ... over the beams ending where the submap looked (SubmapView;
                                      # False: over all beams, the rule before issue 9's MIT fix)
    max_sigma: float = 0.08           # reject a match whose lattice posterior std (m) exceeds this (a ridge)
    cov_window_xy: float = 0.4        # lattice around the match for that test (m, rad)
    cov_window_th: float = 0.1
    lattice_cov: bool = False         # True: closure covariance = inverse GN Hessian + that lattice
                                      # posterior covariance (Olson 2009); off: FR079 0.0466 m, above
                                      # its 0.045 target (BENCHMARKS.md, Laser SLAM 2D)
    sandwich_cov: bool = False        # True: closure covariance = the match's cluster-robust sandwich
                                      # (slam.frontend2d.sandwich_covariance, beams grouped by surface);
                                      # off: FR079 0.0486 m, above its 0.045 target (BENCHMARKS.md)
    w_inlier: float = 0.8             # prior probability of a verified closure (mixture weight)
    floor: tuple[float, float, float] = (0.01, 0.01, 0.005)   # closure sigma floor (m, m, rad)
    confirm_within: int = 60          # a pending closure waits this many keyframes for a partner
    trial: bool = True                # a correction confirmed only by a partner sharing its evidence (not
                                      # ``independent``: consecutive keyframes onto one stretch)
                                      # and by no independent closure of the last ``confirm_within`` keyframes
                                      # (``_proven``) is accepted on trial (``Trial``): a later independent closure
                                      # across the loop must follow within ``confirm_within`` keyframes, else it is
                                      # retracted with every closure accepted since and the estimate before it restored
                                      # (off: fr-clinic s=1500 0.2662 -> 0.4611, the other 7 draws equal; MIT CSAIL
                                      # median 0.0383 -> 0.0413, max 0.0439 -> 0.0590; FR079 0.0333 m / 0.0388 ->
                                      # 0.0343 m / 0.0554; Intel equal; FR101 0.0630 -> 0.0626; BENCHMARKS.md)
    region_search: bool = True        # when the nearest candidate's window is capped (its k-sigma bound beyond
                                      # ``max_window_xy``: after a long loop the true place may lie in no nearest
                                      # submap): one more try per search in the map of the region's far keyframes
                                      # (every older keyframe whose bound exceeds the cap, in the world frame, the
                                      # ``region_res`` grid), branch and bound over the k-sigma window up to
                                      # ``region_window_xy``; the submap of the keyframe nearest its optimum is
                                      # then matched in the smallest window about it (``LoopSearch.region_candidate``)
                                      # (off: fr-clinic s=1500 / 4000 0.148 / 0.147 -> 0.266 / 0.266, the return
                                      # not closed, 8 draws median 0.146 -> 0.153; MIT CSAIL, FR079, FR101: never
                                      # fires; Intel 0.0199 -> 0.0201 m, score 0.0280 -> 0.0247; BENCHMARKS.md)
    region_window_xy: float = 60.0    # 3 x the capped window (not tuned)
    region_res: float = 0.16          # the region map's cell: 2 x ``coarse_res`` (not tuned)


# ---------------------------------------------------------------------- 1. uncertainty bound
@dataclass
class RelativeBound:
    """World-frame covariance of keyframe k's pose relative to each keyframe j (j held fixed)."""
    pos: np.ndarray        # (N, 2, 2)
    cross: np.ndarray      # (N, 2) position-heading
    heading: np.ndarray    # (N,)
    reached: np.ndarray    # (N,) bool: j is connected to k

    def body(self, j: int, theta_k: float) -> np.ndarray:
        """(3, 3) covariance at j in k's body frame (v_x, v_y, omega)."""
        c, s = math.cos(theta_k), math.sin(theta_k)
        R = np.array([[c, s], [-s, c]])                     # R_k^T
        out = np.empty((3, 3))
        out[:2, :2] = R @ self.pos[j] @ R.T
        out[:2, 2] = out[2, :2] = R @ self.cross[j]
        out[2, 2] = self.heading[j]
        return out


def relative_bound(poses: np.ndarray, edges: np.ndarray, edge_cov: np.ndarray, root: int) -> RelativeBound:
    """First-order covariance of pose ``root`` relative to every pose, along the fewest-edge path.

    ``edges`` (E, 2) = (a, b) of BetweenFactorPose2(a, b) with covariance ``edge_cov`` (E, 3, 3)
    in b's body frame. Contribution of an edge, with u = J p_root, m = J p_b, W = R_b S_vv R_b^T,
    c = R_b S_vw, q = S_ww:  position  W + c (u-m)^T + (u-m) c^T + q (u-m)(u-m)^T,
    cross c + q (u-m), heading q; the u-free parts are summed along the path.
    """
    n = poses.shape[0]
    a, b = edges[:, 0], edges[:, 1]
    th = poses[b, 2]
    cs, sn = np.cos(th), np.sin(th)
    R = np.stack([np.stack([cs, -sn], -1), np.stack([sn, cs], -1)], -2)      # (E, 2, 2)
    W = R @ edge_cov[:, :2, :2] @ R.transpose(0, 2, 1)
    c = (R @ edge_cov[:, :2, 2:3])[:, :, 0]
    q = edge_cov[:, 2, 2]
    m = poses[b, :2] @ _J.T
    A = W - c[:, :, None] * m[:, None, :] - m[:, :, None] * c[:, None, :] + q[:, None, None] * m[:, :, None] * m[:, None, :]
    coef = np.concatenate([A.reshape(-1, 4), c, q[:, None] * m, q[:, None]], axis=1)   # (E, 9)
    # breadth-first tree from root over the undirected graph
    # one edge per pair of poses (the first: a closure between consecutive keyframes, or two
    # closures of one pair, would otherwise add their ids in the sparse matrix)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    _, first = np.unique(lo.astype(np.int64) * n + hi, return_index=True)
    G = sparse.coo_matrix((first + 1.0, (lo[first], hi[first])), shape=(n, n)).tocsr()
    G = G + G.T
    order, pred = breadth_first_order(G, root, directed=False, return_predecessors=True)
    reached = np.zeros(n, bool)
    reached[order] = True
    ptr = np.where(pred >= 0, pred, np.arange(n))
    S = np.zeros((n, coef.shape[1]))
    kids = np.flatnonzero(pred >= 0)
    # the edge id joining each node to its parent (either direction)
    eid = np.asarray(G[kids, pred[kids]]).ravel().astype(int) - 1
    S[kids] = coef[eid]
    ptr[root] = root
    while True:                                            # pointer jumping: S[j] = sum to root
        nxt = ptr[ptr]
        S = S + S[ptr] * (ptr != np.arange(n))[:, None]
        if np.array_equal(nxt, ptr):
            break
        ptr = nxt
    u = _J @ poses[root, :2]
    A = S[:, :4].reshape(-1, 2, 2)
    Bc, Bm, Q = S[:, 4:6], S[:, 6:8], S[:, 8]
    d = Bc - Bm
    pos = A + d[:, :, None] * u[None, None, :] + u[None, :, None] * d[:, None, :] + Q[:, None, None] * np.outer(u, u)
    return RelativeBound(pos=pos, cross=Bc + Q[:, None] * u - Bm, heading=Q, reached=reached)


# ---------------------------------------------------------------------- 2. candidates
@dataclass
class Candidate:
    j: int               # submap centre keyframe
    window_xy: float
    window_th: float
    prior: np.ndarray | None = None   # (3, 3) bound of k relative to j, k's body frame (None: flat)
    guess: np.ndarray | None = None   # window centre, k in j's frame (None: the estimate's relative pose)
    region: bool = False              # the place of the region map's optimum (``region_search``)


def select_candidates(poses: np.ndarray, bound: RelativeBound, k: int, cfg: LoopConfig,
                      covers=None) -> list[Candidate]:
    """Older keyframes inside the k-sigma region (see the module docstring): the ``cfg.candidates``
    nearest submap centres in the estimate, then the other places of the region, up to ``cfg.max_tries``
    submaps: in the order of their prior Mahalanobis distance (gap beyond ``overlap_radius`` /
    sigma along the line of sight), each wider than the smallest window (k sigma >
    ``min_window_xy``: where the estimate is trusted the nearest are the places), farther than
    ``overlap_radius`` from every pick and not ``covers(pick, centre)`` (the pick's submap saw
    the centre's position: a wide-window search there already holds that place). Window = k
    sigma, clipped to [min_window, max_window]; prior = the bound at the centre (k's body frame)."""
    reg = _region(poses, bound, k, cfg)
    if reg is None:
        return []
    j, m2, dist = reg
    last = k - cfg.min_gap
    lam = np.linalg.eigvalsh(bound.pos[j])[:, -1]
    centres = _centres(j, cfg, last)
    picks: list[int] = []
    for idx in np.argsort(dist, kind="stable"):             # the nearest submaps (local consistency)
        if len(picks) >= cfg.candidates:
            break
        if centres[idx] not in picks:
            picks.append(int(centres[idx]))
    wide = cfg.k_sigma * np.sqrt(np.maximum(lam, 0.0)) > cfg.min_window_xy
    for idx in np.argsort(m2, kind="stable") if cfg.max_tries > cfg.candidates else []:   # the other places
        if len(picks) >= cfg.max_tries:
            break
        jc = int(centres[idx])
        if not wide[idx] or jc in picks or np.hypot(*(poses[picks, :2] - poses[jc, :2]).T).min() <= cfg.overlap_radius:
            continue
        if covers is None or not any(covers(p, jc) for p in picks):
            picks.append(jc)
    out = []
    for jc in picks:
        out.append(Candidate(jc, *_window(bound, jc, cfg), _with_floor(bound.body(jc, float(poses[k, 2])), cfg.floor)))
    return out


def _window(bound: RelativeBound, j: int, cfg: LoopConfig) -> tuple[float, float]:
    """(half_xy, half_th) of the search window from the bound at j: k sigma of the largest position
    std and of the heading std, clipped to [min_window, max_window]."""
    sxy = math.sqrt(max(float(np.linalg.eigvalsh(bound.pos[j])[-1]), 0.0))
    sth = math.sqrt(max(float(bound.heading[j]), 0.0))
    return (float(np.clip(cfg.k_sigma * sxy, cfg.min_window_xy, cfg.max_window_xy)),
            float(np.clip(cfg.k_sigma * sth, cfg.min_window_th, cfg.max_window_th)))


def _centres(j: np.ndarray, cfg: LoopConfig, last: int) -> np.ndarray:
    """Submap centre keyframe of each keyframe j (the nearest multiple of ``submap``, at most ``last``)."""
    return np.minimum(np.round(j / cfg.submap).astype(int) * cfg.submap, last)


def _region(poses: np.ndarray, bound: RelativeBound, k: int, cfg: LoopConfig):
    """(j, m2, dist) of the older keyframes inside k's k-sigma region (the gap beyond
    ``overlap_radius`` within k sigma along the line of sight, at least ``min_gap`` keyframes older),
    their squared prior Mahalanobis distance (gap / sigma)^2 and their distance in the estimate;
    None if none. The region of ``select_candidates``."""
    last = k - cfg.min_gap
    if last < 0:
        return None
    j = np.arange(last + 1)
    d = poses[j, :2] - poses[k, :2]
    dist = np.hypot(d[:, 0], d[:, 1])
    u = d / np.maximum(dist, 1e-9)[:, None]
    var_u = np.maximum(np.einsum("ni,nij,nj->n", u, bound.pos[j], u), 1e-12)
    eff = np.maximum(dist - cfg.overlap_radius, 0.0)
    inside = (eff <= cfg.k_sigma * np.sqrt(var_u)) & bound.reached[j]
    return (j[inside], eff[inside] ** 2 / var_u[inside], dist[inside]) if inside.any() else None


# ---------------------------------------------------------------------- 3. search
@dataclass
class SubmapView:
    """What the keyframes of a submap saw: each one's pose in the submap frame and its end
    points in polar form (bearing-sorted), for the overlap test of a match (``seen``)."""
    poses: np.ndarray               # (m, 3) keyframe poses in the submap frame
    bearings: list[np.ndarray]      # per keyframe, sorted end-point bearings (rad)
    ranges: list[np.ndarray]        # ... and their ranges (m)

    @classmethod
    def of(cls, poses: np.ndarray, points: list[np.ndarray]) -> "SubmapView":
        bs, rs = [], []
        for p in points:
            b = np.arctan2(p[:, 1], p[:, 0])
            o = np.argsort(b)
            bs.append(b[o])
            rs.append(np.hypot(p[o, 0], p[o, 1]))
        return cls(np.asarray(poses, dtype=float).reshape(-1, 3), bs, rs)

    def seen(self, pts: np.ndarray, margin: float) -> np.ndarray:
        """(n,) bool: point (submap frame) lies inside the area some keyframe of the submap saw,
        i.e. along one of its beams (nearest end-point bearing within 2 beam spacings) no farther
        than that beam's end point + ``margin``. A scan beam ending elsewhere has no evidence in
        the submap for or against it: it cannot count as an outlier of the match."""
        out = np.zeros(pts.shape[0], bool)
        for pose, b, r in zip(self.poses, self.bearings, self.ranges):
            if b.size < 2:
                continue
            q = relative_pose(np.broadcast_to(pose, (pts.shape[0], 3)), np.c_[pts, np.zeros(pts.shape[0])])
            qb, qr = np.arctan2(q[:, 1], q[:, 0]), np.hypot(q[:, 0], q[:, 1])
            i = np.clip(np.searchsorted(b, qb), 1, b.size - 1)
            near = np.where(np.abs(b[i - 1] - qb) < np.abs(b[i] - qb), i - 1, i)
            tol = 2.0 * float(np.median(np.diff(b)))
            out |= (np.abs(b[near] - qb) <= tol) & (qr <= r[near] + margin)
        return out


class LoopSearch:
    """Submaps of older keyframes (cached) and the correlative + LM match of a scan in them."""

    def __init__(self, cfg: LoopConfig, fe: FrontEndConfig) -> None:
        self.cfg, self.fe = cfg, fe
        self.fine = EndPointResidual.make(fe.sigma, fe.z_hit, fe.max_dist, 1e3, fe.alpha)
        self.coarse = EndPointResidual.make(cfg.coarse_sigma, fe.z_hit, fe.max_dist, 1e3, 1.0)
        self._submaps: dict[int, tuple[DistanceField, ScoreGrid, SubmapView]] = {}
        self._bytes: dict[int, int] = {}              # memory of each cached submap (+ its tables)
        self._multires: dict[int, MultiResolutionGrid] = {}
        self._views: dict[int, SubmapView] = {}     # what submap j saw, for ``covers``
        # exhaustive search while the lattice is at most that of a 1.2 m / 0.35 rad window
        self._exhaustive_budget = (2 * 1.2 / cfg.coarse_res + 1) ** 2 * (2 * 0.35 / cfg.step_th + 1)
        self.stats = {"region_s": 0.0, "region_tries": 0, "region_builds": 0, "region_searched": 0,
                      "loop_s": 0.0, "loop_tries": 0, "loop_ambiguous": 0, "loop_weak": 0}
        self.gate = k_sigma_gate(cfg.k_sigma)
        self._region: tuple | None = None   # (key, crop centre, region map) of ``region_candidate``
        self.trace: list | None = None   # (k, j, inlier fraction, quality, seen share, region?) per try, if a list

    def _region_map(self, far: np.ndarray, poses: np.ndarray, kf_points: list[np.ndarray], centre: np.ndarray,
                    version: int) -> MultiResolutionGrid | None:
        """Max-pooled score tables of the end points of keyframes ``far`` in the world frame (the
        ``region_res`` grid, padded for ``region_window_xy``), cropped to what a window about ``centre``
        can reach (``region_window_xy`` + ``usable_range`` + 2 ``REGION_SLACK``: the robot may move one slack
        before a rebuild, the other covers the field's margin; bounded memory on any map);
        rebuilt when the estimate changed (``version``), ``REGION_REBUILD`` more keyframes joined or the
        robot left the crop's slack; None if no end point is in reach."""
        c = self.cfg
        key = (version, far.size // REGION_REBUILD)
        if (self._region is not None and self._region[0] == key
                and np.abs(centre - self._region[1]).max() <= REGION_SLACK):
            return self._region[2]
        reach = c.region_window_xy + self.fe.usable_range + 2 * REGION_SLACK
        pts = np.concatenate([transform(poses[j], kf_points[j]) for j in far])
        pts = pts[np.abs(pts - centre).max(axis=1) <= reach]
        if pts.shape[0] == 0:
            return None
        _, first = np.unique(np.floor(pts / c.region_res).astype(np.int64), axis=0, return_index=True)
        field = DistanceField.from_points(pts[first], c.region_res, margin=self.fe.max_dist, max_dist=self.fe.max_dist)
        grid = ScoreGrid(field, self.coarse.model, pad=int(np.ceil(c.region_window_xy / c.region_res)) + 2)
        levels = max(1, int(np.ceil(np.log2(2 * c.region_window_xy / c.region_res + 1))))
        self._region = (key, centre.copy(), MultiResolutionGrid(grid, levels))
        self.stats["region_builds"] += 1
        return self._region[2]

    def region_candidate(self, k: int, poses: np.ndarray, bound: "RelativeBound", pts: np.ndarray,
                         kf_points: list[np.ndarray], version: int) -> list[Candidate]:
        """[the place the region map puts keyframe k] or []: the far keyframes (at least ``min_gap``
        older, k-sigma bound beyond ``max_window_xy``) as one map, branch and bound of k's scan over
        the k-sigma window (position up to ``region_window_xy``, heading up to ``max_window_th``) about
        the estimate; the submap centre of the far keyframe nearest the optimum, if within
        ``overlap_radius``, with the optimum (in its frame) as the smallest window's centre."""
        c = self.cfg
        last = k - c.min_gap
        if last < 0:
            return []
        j = np.arange(last + 1)
        lam = np.linalg.eigvalsh(bound.pos[j])[:, -1]
        far = j[(c.k_sigma * np.sqrt(np.maximum(lam, 0.0)) > c.max_window_xy) & bound.reached[j]]
        if far.size == 0:
            return []
        mr = self._region_map(far, poses, kf_points, poses[k, :2], version)
        if mr is None:
            return []
        jn = int(far[np.argmin(np.hypot(*(poses[far, :2] - poses[k, :2]).T))])
        wxy, wth = _window(bound, jn, dataclasses.replace(c, max_window_xy=c.region_window_xy))
        t0 = time.perf_counter()
        pose, score = branch_and_bound_search(mr, _coarse_points(pts), poses[k], window_xy=wxy,
                                              window_th=wth, step_th=c.step_th)
        self.stats["region_s"] += time.perf_counter() - t0
        self.stats["region_tries"] += 1
        if score == -np.inf:
            return []
        d = np.hypot(*(poses[far, :2] - pose[:2]).T)
        if d.min() > c.overlap_radius:
            return []
        jc = int(_centres(np.array([far[int(np.argmin(d))]]), c, last)[0])
        prior = _with_floor(bound.body(jc, float(poses[k, 2])), c.floor)
        return [Candidate(jc, c.min_window_xy, c.min_window_th, prior, guess=relative_pose(poses[jc], pose)[0],
                          region=True)]

    def _members(self, j: int, kf_pose: list[np.ndarray], newest: int) -> tuple[int, int, np.ndarray]:
        """Keyframes lo..hi-1 of submap j and their poses in j's frame."""
        c = self.cfg
        lo, hi = max(0, j - c.submap), max(j + 1, min(newest - c.min_gap // 2, j + c.submap + 1))
        return lo, hi, relative_pose(np.broadcast_to(kf_pose[j], (hi - lo, 3)), np.array(kf_pose[lo:hi]))

    def view(self, j: int, kf_pose: list[np.ndarray], kf_points: list[np.ndarray], newest: int) -> SubmapView:
        """What the keyframes of submap j saw (cached, as the submaps)."""
        if j not in self._views:
            if len(self._views) > 400:
                self._views.pop(next(iter(self._views)))
            lo, hi, rel = self._members(j, kf_pose, newest)
            self._views[j] = SubmapView.of(rel, kf_points[lo:hi])
        return self._views[j]

    def covers(self, p: int, q: int, kf_pose: list[np.ndarray], kf_points: list[np.ndarray], newest: int) -> bool:
        """Keyframe q's position (estimate) lies where the keyframes of submap p looked."""
        pt = relative_pose(kf_pose[p], kf_pose[q])[0][:2]
        return bool(self.view(p, kf_pose, kf_points, newest).seen(pt[None], 0.0)[0])

    def submap(self, j: int, kf_pose: list[np.ndarray], kf_points: list[np.ndarray], newest: int):
        """Likelihood field (fine) and score grid (coarse) of keyframes j +- submap, in j's frame."""
        if j in self._submaps:
            return self._submaps[j]
        c, fe = self.cfg, self.fe
        lo, hi, rel = self._members(j, kf_pose, newest)
        pts = np.concatenate([transform(rel[i - lo], kf_points[i]) for i in range(lo, hi)])
        fine = DistanceField.from_points(pts, fe.resolution, margin=fe.max_dist, max_dist=fe.max_dist)
        pad = int(np.ceil(c.max_window_xy / c.coarse_res)) + 2
        coarse_field = DistanceField.from_points(pts, c.coarse_res, margin=fe.max_dist, max_dist=fe.max_dist)
        grid = ScoreGrid(coarse_field, self.coarse.model, pad=pad)
        view = self.view(j, kf_pose, kf_points, newest)
        self._submaps[j] = (fine, grid, view)
        self._bytes[j] = sum(a.nbytes for a in (*vars(fine).values(), grid.table) if isinstance(a, np.ndarray))
        self._evict()
        return fine, grid, view

    def _coarse(self, cand: Candidate, grid: ScoreGrid, pts: np.ndarray, guess: np.ndarray) -> np.ndarray:
        """Best lattice poses of the window: exhaustive (top 3) while the lattice is no larger than
        that of the smallest-window search budget, else branch and bound (same optimum)."""
        c = self.cfg
        if not self.wide(cand):
            return correlative_search(grid, pts, guess, window_xy=cand.window_xy, window_th=cand.window_th,
                                      step_th=c.step_th, top=3)[0]
        self.stats["loop_bnb"] = self.stats.get("loop_bnb", 0) + 1
        pose, _ = branch_and_bound_search(self._multires_of(cand.j, grid), pts, guess, window_xy=cand.window_xy,
                                          window_th=cand.window_th, step_th=c.step_th)
        return pose[None]

    def _multires_of(self, j: int, grid: ScoreGrid) -> MultiResolutionGrid:
        """Max-pooled tables of submap j's score grid (cached with the submap)."""
        if j not in self._multires:
            levels = max(1, int(np.ceil(np.log2(2 * self.cfg.max_window_xy / self.cfg.coarse_res + 1))))
            self._multires[j] = MultiResolutionGrid(grid, levels)
            self._bytes[j] += sum(t.nbytes for t in self._multires[j].flat[1:])
            self._evict()
        return self._multires[j]

    def _evict(self) -> None:
        """Drop the oldest submaps (and their tables) beyond ``CACHED_SUBMAPS`` or ``CACHE_BYTES``."""
        while len(self._submaps) > 1 and (len(self._submaps) > CACHED_SUBMAPS or sum(self._bytes.values()) > CACHE_BYTES):
            old = next(iter(self._submaps))
            self._submaps.pop(old)
            self._multires.pop(old, None)
            self._bytes.pop(old)

    def wide(self, cand: Candidate) -> bool:
        """The window of ``cand`` is searched by branch and bound (its lattice beyond the exhaustive budget)."""
        c = self.cfg
        return (2 * cand.window_xy / c.coarse_res + 1) ** 2 * (2 * cand.window_th / c.step_th + 1) > self._exhaustive_budget

    def closure_covariance(self, core: ScanToMap, best, info_scale: float, lat: np.ndarray) -> np.ndarray:
        """(3, 3) body-frame covariance of a loop match (floors are added where it is used):
        ``sandwich_cov``: the cluster-robust sandwich over the matched beams grouped by surface
        (``sandwich_covariance``); else the tempered inverse GN Hessian (+ the lattice posterior
        with ``lattice_cov``)."""
        if self.cfg.sandwich_cov:
            return sandwich_covariance(core, best.pose, surface_runs(core.points, self.fe))
        return best.covariance * info_scale + (0.5 * (lat + lat.T) if self.cfg.lattice_cov else 0.0)

    def _ridge_lattice(self, grid: ScoreGrid, coarse_pts: np.ndarray, pose: np.ndarray) -> np.ndarray:
        """(3, 3) lattice posterior covariance about ``pose`` (``cov_window``, half the heading step):
        the ridge test's surface (Olson 2009)."""
        c = self.cfg
        return lattice_covariance(grid, coarse_pts, pose, window_xy=c.cov_window_xy,
                                  window_th=c.cov_window_th, step_th=0.5 * c.step_th)

    def search(self, k: int, pts: np.ndarray, cands: list[Candidate], kf_pose: list[np.ndarray],
               kf_points: list[np.ndarray], info_scale: float) -> list[LoopClosure]:
        c = self.cfg
        t0 = time.perf_counter()
        found = []
        coarse_pts = _coarse_points(pts)
        for cand in cands:
            self.stats["loop_tries"] += 1
            fine, grid, view = self.submap(cand.j, kf_pose, kf_points, k)
            est = relative_pose(kf_pose[cand.j], kf_pose[k])[0]
            if cand.region:
                self.stats["region_searched"] += 1
            poses = self._coarse(cand, grid, coarse_pts, est if cand.guess is None else cand.guess)
            core = ScanToMap(fine, pts, self.fine)
            best = min((refine(core, p, iterations=20) for p in poses), key=lambda m: m.nll)
            quality, seen_share = overlap_quality(core, view, best.pose, self.fe.max_dist)
            if self.trace is not None:
                self.trace.append([k, cand.j, best.inlier_fraction, quality, seen_share, cand.region])
            if (quality if c.overlap_quality else best.inlier_fraction) < c.min_inliers:
                self.stats["loop_weak"] += 1
                continue
            # ambiguity: the score surface around the match is a ridge (corridor), Olson 2009
            lat = self._ridge_lattice(grid, coarse_pts, best.pose)
            if math.sqrt(float(np.linalg.eigvalsh(lat[:2, :2]).max())) > c.max_sigma:
                self.stats["loop_ambiguous"] += 1
                continue
            cov = self.closure_covariance(core, best, info_scale, lat)
            # a false match lands anywhere in the window: uniform density there, in whitened units
            found.append(LoopClosure(cand.j, k, best.pose, cov, quality=quality,
                                     outlier_density=_whitened_density(cov, c.floor, _window_volume(cand)),
                                     log_posterior=log_posterior(best, est, cand.prior, info_scale)))
        self.stats["loop_s"] += time.perf_counter() - t0
        return found


def overlap_quality(core: ScanToMap, view: SubmapView, pose: np.ndarray, margin: float) -> tuple[float, float]:
    """(quality, seen share) of a match: mean inlier responsibility over the beams whose end
    points fall where the submap's keyframes looked (``SubmapView.seen``), and the share of such
    beams. A revisit in the opposite direction or from a side corridor sees much that the submap
    never saw; those beams are neither inliers nor outliers."""
    w = transform(pose, core.points)
    seen = view.seen(w, margin)
    if not seen.any():
        return 0.0, 0.0
    d, _ = core.field.interpolate(w, check=False)
    gamma = core.residual.model.logpdf_and_grad(d)[2]
    return float(gamma[seen].mean()), float(seen.mean())


def log_posterior(match, guess: np.ndarray, prior: np.ndarray | None, info_scale: float) -> float:
    """Log posterior (up to a constant) of a loop match: its log-likelihood tempered as its
    covariance is (-nll / info_scale, nll already tempered by alpha) + the log density of the
    prior N(guess, prior) at the match, r = log(z^-1 guess): -0.5 r^T P^-1 r - 0.5 log det(2 pi P)."""
    out = -match.nll / info_scale
    if prior is not None:
        P = 0.5 * (prior + prior.T) + 1e-12 * np.eye(3)
        r = logmap(relative_pose(match.pose, guess))[0]
        out -= 0.5 * float(r @ np.linalg.solve(P, r)) + 0.5 * float(np.linalg.slogdet(2.0 * math.pi * P)[1])
    return out


def _coarse_points(pts: np.ndarray) -> np.ndarray:
    """About 60 of a scan's end points (every n-th): the coarse grids' query."""
    return pts[:: max(1, pts.shape[0] // 60)]


def _window_volume(cand: Candidate) -> float:
    """Volume (m^2 rad) of ``cand``'s search window, where a false match lands uniformly."""
    return (2 * cand.window_xy) ** 2 * 2 * cand.window_th


def _whitened_density(cov: np.ndarray, floor, volume: float) -> float:
    """Density of a false match (uniform over the search window's ``volume``) in the whitened units
    of the closure noise (``cov`` + floor)."""
    return math.sqrt(max(np.linalg.det(_with_floor(cov, floor)), 1e-300)) / volume


def _with_floor(cov: np.ndarray, floor) -> np.ndarray:
    return 0.5 * (cov + cov.T) + np.diag(np.asarray(floor) ** 2)


# ---------------------------------------------------------------------- 4. verification
def _iso(cov: np.ndarray) -> np.ndarray:
    """Rotation-invariant bound of a Pose2 covariance: translation -> largest eigenvalue * I."""
    lam = float(np.linalg.eigvalsh(cov[:2, :2])[-1])
    return np.diag([lam, lam, cov[2, 2]])


def independent(a: LoopClosure, b: LoopClosure, submap: int) -> bool:
    """a and b are independent evidence: scans of different keyframes matched onto submaps that share
    no keyframe (centres more than 2 ``submap`` apart). Two consecutive keyframes matched onto one
    stretch of a corridor shifted alike (fr-clinic s=1500: 6592/6595 onto 1545-1553, 130 m off) see
    the same walls in the same map; they pass the cycle test together whatever the shift."""
    return a.j != b.j and abs(a.i - b.i) > 2 * submap


@dataclass
class Trial:
    """A correction accepted on trial (``LoopConfig.trial``): two matches of consecutive keyframes onto
    one stretch of map confirm each other whatever the stretch, a shifted alias along a periodic
    corridor as readily as the true place (fr-clinic s=1500: keyframes of scans 6494/6498 onto submaps
    13 m along the first corridor, BENCHMARKS.md). What tells them apart is what follows: at the
    corrected estimate the true place keeps matching (as logged, the return's first pair 6595/6603 is
    followed by matches of every try onto both passes of the corridor), an alias does not (s=1500: no
    match in the next 60 tries). A sequential test, then: confirmed by a later accepted closure (found at
    the corrected estimate) that spans the corrected loop (its older keyframe older than the trial's
    newer ones by ``min_gap``) and is independent evidence of every member (``independent``);
    retracted if none comes within ``confirm_within`` keyframes. No new constant."""
    members: list[LoopClosure]     # the closures accepted without independent evidence
    start: int                     # newest keyframe of them (the deadline counts from it)
    first: int                     # index of the first of them in the pipeline's closure list
    poses: list[np.ndarray]        # the estimate before them (restored on retraction)

    def confirmed_by(self, lc: LoopClosure, cfg: LoopConfig) -> bool:
        return (lc.j > self.start and lc.i < min(m.j for m in self.members) - cfg.min_gap
                and all(independent(lc, m, cfg.submap) for m in self.members))


class ClosureVerifier:
    """Gate against the estimate, then pairwise (cycle) consistency for closures that would move it."""

    def __init__(self, cfg: LoopConfig) -> None:
        self.cfg = cfg
        self.gate = k_sigma_gate(cfg.k_sigma)
        self.pending: list[LoopClosure] = []
        self.moves_map = False      # a confirmed closure disagrees with the estimate: smooth now
        self.unproven: list[LoopClosure] = []    # this call's pairs without independent evidence (``trial``)
        self.stats = {"gated_out": 0, "pending_dropped": 0, "confirmed_pairs": 0, "conflict_dropped": 0}

    def verify(self, found: list[LoopClosure], kf_pose: list[np.ndarray], bound: RelativeBound,
               segment_bound, closures: list[LoopClosure] = ()) -> list[LoopClosure]:
        """Accepted closures among ``found`` and the pending ones; ``segment_bound(a, b)`` = (3, 3)
        covariance of b relative to a along the graph; ``closures``: those accepted before (``trial``:
        a pair consistent with an independent one of the last ``confirm_within`` keyframes is proven)."""
        c = self.cfg
        accepted: list[LoopClosure] = []
        fresh, moved = [], []
        self.unproven = []
        self._expire(max((lc.j for lc in found), default=None))
        for lc in found:
            r, S_z = self._innovation(lc, kf_pose, bound)
            if lc.mahalanobis ** 2 > self.gate:
                self.stats["gated_out"] += 1
                continue
            if r @ np.linalg.solve(S_z, r) <= self.gate:   # agrees with the map already
                accepted.append(lc)
            else:
                fresh.append(lc)
        for lc in fresh:
            partner = next((p for p in self.pending + accepted + [f for f in fresh if f is not lc]
                            if self._consistent(lc, p, kf_pose, segment_bound)), None)
            if partner is not None:
                self.stats["confirmed_pairs"] += 1
                self.moves_map = True
                accepted.append(lc)
                moved.append(lc)
                if c.trial and not self._independent(lc, partner) and not self._proven(lc, closures, kf_pose, segment_bound):
                    self.unproven += [lc, partner]
                if partner in self.pending:
                    self.pending.remove(partner)
                    accepted.append(partner)
                    moved.append(partner)
            else:
                self.pending.append(lc)
        seen, out = set(), []
        for lc in accepted:
            if id(lc) not in seen:
                seen.add(id(lc))
                out.append(lc)
        moved_ids = {id(m) for m in moved}
        moving = [lc for lc in out if id(lc) in moved_ids]
        keep = {id(lc) for lc in self._largest_consistent(moving, kf_pose, segment_bound)}
        dropped = {id(lc) for lc in moving} - keep
        if dropped:
            self.stats["conflict_dropped"] += len(dropped)
            out = [lc for lc in out if id(lc) not in dropped]
            self.unproven = [lc for lc in self.unproven if id(lc) not in dropped]
        return out

    def _largest_consistent(self, moving: list[LoopClosure], kf_pose, segment_bound) -> list[LoopClosure]:
        """The closures of ``moving`` (those that would move the map) kept: the subset of greatest total
        quality whose every pair passes the cycle test (maximum-weight clique of the consistency graph,
        pairwise consistency maximisation, Mangelson et al. 2018). Two groups that each pair up but
        contradict each other (proxy seed 4: 0-626/0-628 true, 4-626/4-628 an alias 2.4 m along the
        corridor, found in one search) are not both accepted: the smoother then trusted the alias."""
        n = len(moving)
        if n < 3:
            return moving
        ok = np.eye(n, dtype=bool)
        for a in range(n):
            for b in range(a + 1, n):
                ok[a, b] = ok[b, a] = self._consistent(moving[a], moving[b], kf_pose, segment_bound)
        if ok.all():
            return moving
        w = np.array([lc.quality if np.isfinite(lc.quality) else 1.0 for lc in moving])
        best: list[int] = []
        best_w = -1.0

        def grow(clique: list[int], rest: list[int]) -> None:     # Bron-Kerbosch without pivoting (n small)
            nonlocal best, best_w
            if not rest:
                if w[clique].sum() > best_w:
                    best, best_w = clique, float(w[clique].sum())
                return
            if w[clique].sum() + w[rest].sum() <= best_w:
                return
            v, rest = rest[0], rest[1:]
            grow(clique + [v], [u for u in rest if ok[v, u]])
            grow(clique, rest)
        grow([], list(range(n)))
        return [moving[a] for a in best]

    def _expire(self, newest: int | None) -> None:
        """Drop the pending closures older than ``confirm_within`` keyframes at keyframe ``newest``,
        before they can pair: a closure found 90 keyframes after a pending one is no partner for it
        (proxy seed 7: a pending closure 17.6 m off, 92 keyframes old, confirmed one 10.1 m off)."""
        if newest is None:
            return
        keep = [p for p in self.pending if newest - p.j <= self.cfg.confirm_within]
        self.stats["pending_dropped"] += len(self.pending) - len(keep)
        self.pending = keep

    def _innovation(self, lc: LoopClosure, kf_pose, bound: RelativeBound) -> tuple[np.ndarray, np.ndarray]:
        """(r, S_z): the closure's residual against the estimate and its floored covariance; sets
        ``lc.mahalanobis`` against S_z + the bound (the innovation gate's statistic)."""
        est = relative_pose(kf_pose[lc.i], kf_pose[lc.j])[0]
        r = logmap(relative_pose(lc.relative, est))[0]
        S_z = _with_floor(lc.covariance, self.cfg.floor)
        S = S_z + bound.body(lc.i, kf_pose[lc.j][2])
        lc.mahalanobis = float(math.sqrt(r @ np.linalg.solve(S, r)))
        return r, S_z

    def _proven(self, lc: LoopClosure, closures, kf_pose, segment_bound) -> bool:
        """Is ``lc`` consistent (cycle test) with an accepted closure of the last ``confirm_within``
        keyframes that is independent evidence (``_independent``)? The recent map then vouches for it."""
        return any(lc.j - a.j <= self.cfg.confirm_within and self._independent(lc, a)
                   and self._consistent(lc, a, kf_pose, segment_bound) for a in closures if a.accepted)

    def _independent(self, a: LoopClosure, b: LoopClosure) -> bool:
        return independent(a, b, self.cfg.submap)

    def _consistent(self, a: LoopClosure, b: LoopClosure, kf_pose, segment_bound) -> bool:
        """Cycle i_a -> k_a -> k_b -> i_b -> i_a: z_a^-1 (+) T_ia^-1 T_ib (+) z_b vs T_ka^-1 T_kb."""
        if a.i == b.i and a.j == b.j:
            return False
        t_i = relative_pose(kf_pose[a.i], kf_pose[b.i])[0]
        t_k = relative_pose(kf_pose[a.j], kf_pose[b.j])[0]
        zi = relative_pose(a.relative, np.zeros(3))[0]                 # z_a^-1
        pred = compose(compose(zi, t_i), b.relative)[0]
        r = logmap(relative_pose(t_k, pred))[0]
        S = (_iso(_with_floor(a.covariance, self.cfg.floor)) + _iso(_with_floor(b.covariance, self.cfg.floor))
             + _iso(segment_bound(a.i, b.i)) + _iso(segment_bound(a.j, b.j)))
        return float(r @ np.linalg.solve(S, r)) <= self.gate
