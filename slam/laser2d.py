"""2D laser SLAM with likelihood-field scan matching and a robust pose graph.

The algorithm, one step per method of :class:`LaserSLAM`::

    for each scan:
        predict      pose = previous pose (+) odometry increment
        match        refine it against the local map (likelihood field of the last keyframes)
        if moved far enough since the last keyframe:
            add_keyframe        node + BetweenFactorPose2 from the matched relative pose,
                                covariance = inverse Gauss-Newton Hessian of the tempered NLL
            close_loops         correlative search (x, y, theta lattice, vectorised) of the
                                keyframe against submaps of older keyframes nearby, refined by
                                LM on the likelihood field, accepted by its inlier fraction and
                                rejected as ambiguous when the score surface around the match
                                is a ridge (lattice posterior std > loop_max_sigma: corridors);
                                added as a BetweenFactorPose2 whose noise is a Gaussian-uniform
                                *mixture* (factors.mixture via mEstimator.Custom), so a false
                                closure is down-weighted to zero inside the optimisation
            optimise            slam.optimize (gtsam LM on built-in factors), graduated: the
                                mixture's inlier sigma shrinks 30x -> 1x so that true closures
                                with large initial error still pull (graduated non-convexity)
            rebuild_local_map
    scan poses = optimised keyframe (+) matched offset of the scan from its keyframe
    occupancy grid (factors.grid) from the optimised keyframe poses

Scan matching = the scan-to-map factor of ``factors.scan`` (same maths, driven by a 3x3 numpy
LM instead of a gtsam graph, see ``factors.scan.refine``); the pose graph holds only built-in
gtsam factors, so gtsam's C++ LM runs it (no CustomFactor Values-copy trap).
"""
from __future__ import annotations

import functools
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import gtsam
import numpy as np

from factors.fields import DistanceField
from factors.detection import wrap_angle
from factors.mixture import gaussian_uniform
from factors.scan import (EndPointResidual, ScanToMap, ScoreGrid, correlative_search, lattice_covariance,
                          refine, scan_points)
from slam.datasets.carmen import LaserScan
from slam.optimize import optimize
from slam.se2 import compose, relative_pose

X = gtsam.symbol_shorthand.X


@dataclass
class LaserConfig:
    kf_distance: float = 0.25         # new keyframe after this translation (m) ...
    kf_angle: float = 0.25            # ... or this rotation (rad)
    resolution: float = 0.025         # likelihood-field cell (m)
    sigma: float = 0.05               # end-point hit sigma (m)
    z_hit: float = 0.9
    max_dist: float = 0.5             # distance field clamp (m)
    usable_range: float = 20.0        # beams beyond this are ignored (m)
    beams: int = 180                  # beams per scan used for matching (subsampled to this)
    alpha: float = 0.1                # tempering of the beam product for the covariances
    info_beams: int = 180             # a match's information is capped at that of this many beams
    local_keyframes: int = 12         # local map = last N keyframes
    local_radius: float = 12.0        # ... cropped to this radius around the robot (m)
    recover_below: float = 0.5        # inlier fraction below which a correlative search re-matches
    recover_window_xy: float = 0.3    # (m, half width)
    recover_window_th: float = 0.4    # (rad, half width)
    # loop closing
    loop_radius: float = 4.0          # candidates within this distance of the current estimate
    loop_min_gap: int = 30            # ... and at least this many keyframes older
    loop_every: int = 2               # try closing every k-th keyframe
    loop_candidates: int = 2          # at most this many candidate submaps per try
    loop_submap: int = 4              # submap = candidate keyframe +- this many keyframes
    loop_window_xy: float = 1.2       # correlative search window (m, half width)
    loop_window_th: float = 0.35      # (rad, half width)
    loop_step_th: float = 0.015
    loop_coarse_res: float = 0.08     # coarse score grid cell (m)
    loop_coarse_sigma: float = 0.12
    loop_min_inliers: float = 0.75    # accept a closure if mean inlier responsibility >= this
    loop_max_sigma: float = 0.08      # reject a closure whose lattice posterior std (m) exceeds this
    loop_cov_window_xy: float = 0.4   # lattice around the match for that covariance (m, rad)
    loop_cov_window_th: float = 0.1
    loop_cov: str = "hessian"         # closure covariance: "hessian" (inverse GN Hessian) or "lattice"
    loop_w_inlier: float = 0.8        # mixture weight of the closure's inlier component
    loop_outlier_density: float = 1e-3
    min_sigma_xy: float = 0.01        # floors of edge standard deviations (m, rad)
    min_sigma_th: float = 0.005
    loop_min_sigma_xy: float = 0.01
    loop_min_sigma_th: float = 0.005
    optimise_every: int = 20          # re-optimise at most every k keyframes (and at the end)
    final_iterations: int = 100
    map_resolution: float = 0.05
    odometry: str = "flaser"          # "flaser": pose fields of the laser lines; "odom": ODOM lines
    progress: bool = True


@dataclass
class LoopClosure:
    kf_from: int
    kf_to: int
    relative: np.ndarray      # (3,)
    inliers: float
    weight: float = 1.0       # final mixture responsibility of the inlier component


@dataclass
class LaserResult:
    stamps: list[str]
    poses: np.ndarray                 # (N, 3) every scan
    odometry: np.ndarray              # (N, 3) raw odometry of every scan
    keyframes: list[int]              # scan index of every keyframe
    keyframe_poses: np.ndarray        # (K, 3)
    loop_closures: list[LoopClosure]
    seconds: float
    optimize_iterations: int = 0
    graph: gtsam.NonlinearFactorGraph | None = None
    values: gtsam.Values | None = None
    stats: dict = field(default_factory=dict)

    @property
    def accepted_closures(self) -> int:
        return sum(1 for c in self.loop_closures if c.weight > 0.5)

    def trajectory(self) -> dict[str, np.ndarray]:
        return {s: p for s, p in zip(self.stamps, self.poses)}


def compose1(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a (+) b for single poses (slam.se2.compose)."""
    return compose(a, b)[0]


def between1(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a^-1 (+) b for single poses (slam.se2.relative_pose)."""
    return relative_pose(a, b)[0]


def _transform(p: np.ndarray, pts: np.ndarray) -> np.ndarray:
    c, s = np.cos(p[2]), np.sin(p[2])
    return np.stack([c * pts[:, 0] - s * pts[:, 1] + p[0], s * pts[:, 0] + c * pts[:, 1] + p[1]], axis=1)


def _pose2(p: np.ndarray) -> gtsam.Pose2:
    return gtsam.Pose2(float(p[0]), float(p[1]), float(p[2]))


def _vec(p: gtsam.Pose2) -> np.ndarray:
    return np.array([p.x(), p.y(), p.theta()])


_MIXTURE_TABLE_STEP = 1e-3       # table step in units of the inlier scale
_MIXTURE_TABLE_END = 60.0        # beyond 60 scales the Gaussian part is < 1e-780: exactly flat


def mixture_noise(base: gtsam.noiseModel.Base, w_inlier: float, outlier_density: float,
                  scale: float = 1.0) -> gtsam.noiseModel.Base:
    """Gaussian-uniform mixture on the whitened residual norm r as a robust noise model.

    loss(r) = -log p(r) + log p(0) with p(r) = w N(r; 0, scale^2) + (1 - w) u
    (factors.mixture.gaussian_uniform, i.e. log_mixture); IRLS weight = gamma(r) / scale^2,
    gamma = the inlier responsibility. ``scale`` > 1 widens the inlier component (graduated
    optimisation). gtsam calls weight/loss once per factor and linearisation from C++, so both
    are tabulated once (vectorised through gaussian_uniform, step 1e-3 scale) and linearly
    interpolated in plain Python (~1 µs a call instead of ~20 µs of numpy overhead).
    """
    return gtsam.noiseModel.Robust.Create(_mixture_estimator(float(w_inlier), float(outlier_density), float(scale)),
                                          base)


@functools.lru_cache(maxsize=64)
def _mixture_estimator(w_inlier: float, outlier_density: float, scale: float):
    """The tabulated mEstimator of :func:`mixture_noise`, shared by every factor with these parameters."""
    n = int(_MIXTURE_TABLE_END / _MIXTURE_TABLE_STEP) + 1
    r_tab = np.arange(n) * (_MIXTURE_TABLE_STEP * scale)
    lp, gamma = gaussian_uniform(r_tab, scale, w_inlier, outlier_density)
    w_tab = (gamma / scale ** 2).tolist()
    l_tab = (lp[0] - lp).tolist()
    inv = 1.0 / (_MIXTURE_TABLE_STEP * scale)
    last = n - 1

    def _interp(tab: list, r: float) -> float:
        u = abs(r) * inv
        i = int(u)
        if i >= last:
            return tab[last]
        f = u - i
        return tab[i] + f * (tab[i + 1] - tab[i])

    def weight(r: float) -> float:
        return _interp(w_tab, r)

    def loss(r: float) -> float:
        return _interp(l_tab, r)

    return gtsam.noiseModel.mEstimator.Custom(weight, loss, gtsam.noiseModel.mEstimator.Base.ReweightScheme.Block,
                                              "gaussian_uniform")


def odometry_at_scans(scans: list[LaserScan], odom_times: np.ndarray | None = None,
                      odom_poses: np.ndarray | None = None, mode: str = "flaser") -> np.ndarray:
    """(N, 3) odometry pose of every scan: the laser line's own pose fields, or the ODOM lines
    linearly interpolated at the scan times (``mode="odom"``, for corrected logs)."""
    if mode == "flaser":
        return np.array([s.pose for s in scans]).reshape(-1, 3)
    if mode != "odom":
        raise ValueError(f"odometry: must be 'flaser' or 'odom', got {mode!r}")
    if odom_times is None or odom_poses is None or len(odom_times) < 2:
        raise ValueError("odometry='odom' needs at least two ODOM lines in the log")
    odom_times = np.asarray(odom_times, dtype=float)
    odom_poses = np.asarray(odom_poses, dtype=float).reshape(-1, 3)
    # keep the strictly increasing time series only: corrected logs also hold ODOM lines stamped 0
    # (GMapping's corrected poses written back), which are not odometry
    prev = np.maximum.accumulate(np.r_[-np.inf, odom_times[:-1]])
    keep = odom_times > prev
    odom_times, odom_poses = odom_times[keep], odom_poses[keep]
    if len(odom_times) < 2:
        raise ValueError("odometry='odom' needs at least two time-ordered ODOM lines in the log")
    t = np.array([s.time for s in scans])
    th = np.unwrap(odom_poses[:, 2])
    out = np.stack([np.interp(t, odom_times, odom_poses[:, 0]), np.interp(t, odom_times, odom_poses[:, 1]),
                    wrap_angle(np.interp(t, odom_times, th))], axis=1)
    return out


class LaserSLAM:
    """Incremental front end (scan-to-local-map) + loop closing + robust pose graph."""

    def __init__(self, config: LaserConfig | None = None) -> None:
        self.cfg = config or LaserConfig()
        c = self.cfg
        self.res_fine = EndPointResidual.make(c.sigma, c.z_hit, c.max_dist, 1e3, c.alpha)
        self.res_coarse = EndPointResidual.make(c.loop_coarse_sigma, c.z_hit, c.max_dist, 1e3, 1.0)
        self.graph = gtsam.NonlinearFactorGraph()
        self.values = gtsam.Values()
        self.kf_scan: list[int] = []          # scan index of each keyframe
        self.kf_pose: list[np.ndarray] = []   # current estimate of each keyframe
        self.kf_points: list[np.ndarray] = [] # robot-frame end points (full density)
        self.scan_kf: list[int] = []          # reference keyframe of each scan
        self.scan_rel: list[np.ndarray] = []  # pose of the scan in its keyframe's frame
        self.closures: list[LoopClosure] = []
        self._closure_cov: list[np.ndarray] = []
        self._n_optimised_closures = 0
        self.local: ScanToMap | None = None
        self._local_grid: ScoreGrid | None = None
        self._submaps: dict[int, tuple] = {}
        self.opt_iterations = 0
        self.stats = {"match_s": 0.0, "local_map_s": 0.0, "loop_s": 0.0, "optimise_s": 0.0,
                      "loop_tries": 0, "optimise_calls": 0, "recoveries": 0, "loop_ambiguous": 0}

    # ------------------------------------------------------------------ steps
    def points(self, scan: LaserScan, dense: bool = False) -> np.ndarray:
        n = scan.ranges.size
        sub = 1 if dense else max(1, n // self.cfg.beams)
        mr = min(scan.max_range, self.cfg.usable_range)
        return scan_points(scan.ranges, scan.angles, max_range=mr, min_range=0.05, subsample=sub)

    def match(self, pts: np.ndarray, guess: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t0 = time.perf_counter()
        core = ScanToMap(self.local.field, pts, self.res_fine)
        m = refine(core, guess, iterations=15)
        if m.inlier_fraction < self.cfg.recover_below:
            m = self._recover(core, pts, guess, m)
        self.stats["match_s"] += time.perf_counter() - t0
        return m.pose, m.covariance * self._info_scale(pts)

    def _info_scale(self, pts: np.ndarray) -> float:
        """Covariance inflation n / info_beams (>= 1): the information of one match is capped at
        that of ``info_beams`` beams, since neighbouring beams of a dense scan are correlated."""
        return max(1.0, pts.shape[0] / self.cfg.info_beams)

    def _recover(self, core: ScanToMap, pts: np.ndarray, guess: np.ndarray, m):
        """Poor match from the odometry guess (fast turn, slip): correlative search around it."""
        c = self.cfg
        self.stats["recoveries"] += 1
        if self._local_grid is None:
            pad = int(np.ceil(c.recover_window_xy / c.resolution)) + 2
            self._local_grid = ScoreGrid(self.local.field, self.res_coarse.model, pad=pad)
        cands, _ = correlative_search(self._local_grid, pts[:: max(1, pts.shape[0] // 60)], guess,
                                      window_xy=c.recover_window_xy, window_th=c.recover_window_th,
                                      step_th=0.01, step_cells=2, top=3)
        for cand in cands:
            m2 = refine(core, cand, iterations=20)
            if m2.nll < m.nll:
                m = m2
        return m

    def rebuild_local_map(self, around: np.ndarray) -> None:
        t0 = time.perf_counter()
        c = self.cfg
        k0 = max(0, len(self.kf_pose) - c.local_keyframes)
        pts = np.concatenate([_transform(self.kf_pose[k], self.kf_points[k]) for k in range(k0, len(self.kf_pose))])
        near = np.hypot(pts[:, 0] - around[0], pts[:, 1] - around[1]) < c.local_radius
        if near.sum() >= 10:
            pts = pts[near]
        f = DistanceField.from_points(pts, c.resolution, margin=c.max_dist, max_dist=c.max_dist)
        self.local = ScanToMap(f, np.zeros((1, 2)), self.res_fine)
        self._local_grid = None
        self.stats["local_map_s"] += time.perf_counter() - t0

    def _edge_noise(self, cov: np.ndarray, loop: bool = False) -> gtsam.noiseModel.Base:
        """Gaussian noise of an edge: the match covariance plus a floor (unmodelled errors:
        beam correlation, submap inconsistency) — larger for loop closures."""
        c = self.cfg
        sxy, sth = (c.loop_min_sigma_xy, c.loop_min_sigma_th) if loop else (c.min_sigma_xy, c.min_sigma_th)
        cov = 0.5 * (cov + cov.T) + np.diag([sxy ** 2, sxy ** 2, sth ** 2])
        return gtsam.noiseModel.Gaussian.Covariance(cov)

    def add_keyframe(self, scan_index: int, pose: np.ndarray, dense_pts: np.ndarray, cov: np.ndarray | None) -> int:
        k = len(self.kf_pose)
        self.kf_scan.append(scan_index)
        self.kf_pose.append(pose.copy())
        self.kf_points.append(dense_pts)
        self.values.insert(X(k), _pose2(pose))
        if k == 0:
            self.graph.add(gtsam.PriorFactorPose2(X(0), _pose2(pose), gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)))
        else:
            rel = between1(self.kf_pose[k - 1], pose)
            self.graph.add(gtsam.BetweenFactorPose2(X(k - 1), X(k), _pose2(rel), self._edge_noise(cov)))
        return k

    def _submap(self, k: int):
        """Likelihood field (fine) and score grid (coarse) of keyframes k +- loop_submap, in k's frame."""
        if k in self._submaps:
            return self._submaps[k]
        c = self.cfg
        lo, hi = max(0, k - c.loop_submap), min(len(self.kf_pose) - c.loop_min_gap // 2, k + c.loop_submap + 1)
        hi = max(hi, k + 1)
        pts = np.concatenate([_transform(between1(self.kf_pose[k], self.kf_pose[j]), self.kf_points[j])
                              for j in range(lo, hi)])
        fine = DistanceField.from_points(pts, c.resolution, margin=c.max_dist, max_dist=c.max_dist)
        pad = int(np.ceil(c.loop_window_xy / c.loop_coarse_res)) + 2
        coarse_field = DistanceField.from_points(pts, c.loop_coarse_res, margin=c.max_dist, max_dist=c.max_dist)
        grid = ScoreGrid(coarse_field, self.res_coarse.model, pad=pad)
        if len(self._submaps) > 400:
            self._submaps.pop(next(iter(self._submaps)))
        self._submaps[k] = (fine, grid)
        return fine, grid

    def close_loops(self, k: int) -> int:
        """Search older keyframes near keyframe k; add accepted closures. Returns how many."""
        c = self.cfg
        if k < c.loop_min_gap or k % c.loop_every:
            return 0
        t0 = time.perf_counter()
        P = np.array(self.kf_pose[: k - c.loop_min_gap + 1])
        d = np.hypot(P[:, 0] - self.kf_pose[k][0], P[:, 1] - self.kf_pose[k][1])
        order = np.argsort(d)
        chosen: list[int] = []
        for j in order:
            if d[j] > c.loop_radius or len(chosen) >= c.loop_candidates:
                break
            # submap centres on a lattice of keyframe indices: neighbouring keyframes reuse them
            jc = min(int(round(j / c.loop_submap)) * c.loop_submap, k - c.loop_min_gap)
            if jc not in chosen:
                chosen.append(jc)
        added = 0
        pts = self.points(self._scans[self.kf_scan[k]])
        for j in chosen:
            self.stats["loop_tries"] += 1
            fine, grid = self._submap(j)
            guess = between1(self.kf_pose[j], self.kf_pose[k])
            coarse_pts = pts[:: max(1, pts.shape[0] // 60)]
            cands, _ = correlative_search(grid, coarse_pts, guess, window_xy=c.loop_window_xy,
                                          window_th=c.loop_window_th, step_th=c.loop_step_th, top=3)
            core = ScanToMap(fine, pts, self.res_fine)
            best = None
            for cand in cands:
                m = refine(core, cand, iterations=20)
                if best is None or m.nll < best.nll:
                    best = m
            if best is None or best.inlier_fraction < c.loop_min_inliers:
                continue
            # ambiguity test + covariance from the score surface around the match (Olson 2009)
            cov = lattice_covariance(grid, coarse_pts, best.pose, window_xy=c.loop_cov_window_xy,
                                     window_th=c.loop_cov_window_th, step_th=0.5 * c.loop_step_th)
            sig = float(np.sqrt(np.linalg.eigvalsh(cov[:2, :2]).max()))
            if sig > c.loop_max_sigma:
                self.stats["loop_ambiguous"] += 1
                continue
            self.closures.append(LoopClosure(j, k, best.pose, best.inlier_fraction))
            self._closure_cov.append(cov if c.loop_cov == "lattice" else best.covariance * self._info_scale(pts))
            added += 1
        self.stats["loop_s"] += time.perf_counter() - t0
        return added

    def _graph_with_closures(self, scale: float) -> gtsam.NonlinearFactorGraph:
        c = self.cfg
        g = gtsam.NonlinearFactorGraph(self.graph)
        for lc, cov in zip(self.closures, self._closure_cov):
            base = self._edge_noise(cov, loop=True)
            g.add(gtsam.BetweenFactorPose2(X(lc.kf_from), X(lc.kf_to), _pose2(lc.relative),
                                           mixture_noise(base, c.loop_w_inlier, c.loop_outlier_density, scale)))
        return g

    def _closure_residuals(self, first: int = 0) -> np.ndarray:
        """Whitened residual norms of closures[first:] at the current estimate."""
        out = []
        for lc, cov in zip(self.closures[first:], self._closure_cov[first:]):
            f = gtsam.BetweenFactorPose2(X(lc.kf_from), X(lc.kf_to), _pose2(lc.relative), self._edge_noise(cov, loop=True))
            out.append(np.sqrt(2.0 * f.error(self.values)))
        return np.array(out)

    def optimise(self, final: bool = False) -> None:
        """Graduated robust optimisation: the mixture's inlier scale goes 30 -> 10 -> 3 -> 1 when the
        new closures are far from the current estimate (so that they still pull), else only 1."""
        t0 = time.perf_counter()
        vals = gtsam.Values(self.values)
        r = self._closure_residuals(self._n_optimised_closures)
        rmax = float(r.max()) if r.size else 0.0
        scales = [s for s in (30.0, 10.0, 3.0) if final or s < rmax] + [1.0]
        self._n_optimised_closures = len(self.closures)
        for s in scales:
            res = optimize(self._graph_with_closures(s), vals, "lm",
                           max_iterations=self.cfg.final_iterations if final else 10, rel_tol=1e-5, abs_tol=1e-6)
            vals = res.values
            self.opt_iterations += res.iterations
        self.values = vals
        self.kf_pose = [_vec(vals.atPose2(X(k))) for k in range(len(self.kf_pose))]
        self._update_closure_weights()
        self.stats["optimise_s"] += time.perf_counter() - t0
        self.stats["optimise_calls"] += 1

    def _update_closure_weights(self) -> None:
        c = self.cfg
        for lc, cov in zip(self.closures, self._closure_cov):
            base = self._edge_noise(cov, loop=True)
            f = gtsam.BetweenFactorPose2(X(lc.kf_from), X(lc.kf_to), _pose2(lc.relative), base)
            r = float(np.sqrt(2.0 * f.error(self.values)))
            lc.weight = float(gaussian_uniform(np.array([r]), 1.0, c.loop_w_inlier, c.loop_outlier_density)[1][0])

    # ------------------------------------------------------------------ the loop
    def run(self, scans: list[LaserScan], odometry: np.ndarray | None = None) -> LaserResult:
        t_start = time.perf_counter()
        c = self.cfg
        if not scans:
            raise ValueError("scans: the log holds no laser scan")
        self._scans = scans
        odo = odometry_at_scans(scans) if odometry is None else np.asarray(odometry, dtype=float)
        if odo.shape != (len(scans), 3):
            raise ValueError(f"odometry: expected shape {(len(scans), 3)}, got {odo.shape}")
        it = range(len(scans))
        if c.progress:
            from tqdm import tqdm
            it = tqdm(it, desc="laser slam", unit="scan", file=sys.stderr, mininterval=1.0)
        pose = odo[0].copy()
        last_kf_pose = None
        since_opt = pending = 0
        for i in it:
            scan = scans[i]
            if i > 0:
                pose = compose1(pose, between1(odo[i - 1], odo[i]))          # predict
            pts = self.points(scan)
            cov = None
            if self.local is not None and pts.shape[0] >= 10:
                pose, cov = self.match(pts, pose)                            # match
            moved = last_kf_pose is None or (
                np.hypot(*(pose[:2] - last_kf_pose[:2])) > c.kf_distance or abs(wrap_angle(pose[2] - last_kf_pose[2])) > c.kf_angle)
            if moved and (pts.shape[0] >= 10 or last_kf_pose is None):
                k = self.add_keyframe(i, pose, self.points(scan, dense=True), cov if cov is not None else np.eye(3) * 1e-2)
                last_kf_pose = pose.copy()
                since_opt += 1
                pending += self.close_loops(k)
                if pending and since_opt >= c.optimise_every:
                    self.optimise()
                    since_opt = pending = 0
                    pose = self.kf_pose[k].copy()
                    last_kf_pose = pose.copy()
                self.rebuild_local_map(pose)
            k_ref = len(self.kf_pose) - 1
            self.scan_kf.append(k_ref)
            self.scan_rel.append(between1(self.kf_pose[k_ref], pose))
        self.optimise(final=True)
        kp = np.array(self.kf_pose)
        poses = compose(kp[np.asarray(self.scan_kf)], np.asarray(self.scan_rel))
        return LaserResult(stamps=[s.stamp for s in scans], poses=poses, odometry=odo, keyframes=list(self.kf_scan),
                           keyframe_poses=kp, loop_closures=self.closures, seconds=time.perf_counter() - t_start,
                           optimize_iterations=self.opt_iterations, graph=self._graph_with_closures(1.0),
                           values=self.values, stats=dict(self.stats))


def run_laser_slam(scans: list[LaserScan], config: LaserConfig | None = None,
                   odometry: np.ndarray | None = None) -> LaserResult:
    """Run the whole pipeline on a list of scans (see the module docstring)."""
    return LaserSLAM(config).run(scans, odometry)


def build_map(result: LaserResult, scans: list[LaserScan], resolution: float = 0.05, progress: bool = True,
              usable_range: float = 20.0, margin: float = 1.0):
    """Occupancy grid (factors.grid: log-odds, Thrun tables 9.1/9.2) from the optimised keyframe poses.

    Beams at or beyond min(max range, ``usable_range``) carry no end point and clear nothing
    (no-returns of a SICK laser also come from black or specular surfaces).
    """
    from factors.grid import OccupancyGrid
    idx = result.keyframes
    poses = result.poses[idx]
    ranges, angles, ends = [], [], [poses[:, :2]]
    for k, i in enumerate(idx):
        rmax = min(scans[i].max_range, usable_range)
        r = np.where(scans[i].ranges >= rmax, rmax, scans[i].ranges)
        ranges.append(r)
        angles.append(scans[i].angles)
        hit = r < rmax
        ends.append(_transform(poses[k], np.stack([r[hit] * np.cos(scans[i].angles[hit]),
                                                   r[hit] * np.sin(scans[i].angles[hit])], axis=1)))
    pts = np.concatenate(ends)
    lo = np.floor((pts.min(axis=0) - margin) / resolution) * resolution
    shape_xy = np.ceil((pts.max(axis=0) + margin - lo) / resolution).astype(int) + 1
    grid = OccupancyGrid(resolution, lo, (int(shape_xy[1]), int(shape_xy[0])))
    rm = min(min(scans[i].max_range for i in idx), usable_range)
    ranges = [np.minimum(r, rm) for r in ranges]
    grid.integrate(poses, ranges, angles, rm, progress=progress, clear_max_range=False)
    return grid


# ---------------------------------------------------------------------- demo
def simulated_scans(seed: int = 0, laps: float = 1.5, step: float = 0.1, n_beams: int = 181,
                    range_max: float = 15.0):
    """A simulated run in ``slam.datasets.simulated.room_world`` as LaserScan objects.

    Readings are drawn from the beam mixture (Thrun table 6.1) with z_hit = 0.94, sigma = 2 cm
    and 2 % each of short / max / random readings (a SICK-like laser; the default 10 % short
    readings are robot-relative clutter that a two-scan likelihood field matches to itself).

    Returns (scans, true poses (N, 3)); each scan's ``pose`` field is the dead-reckoned noisy
    odometry, as in a raw CARMEN log; stamps are "%.6f" strings of t = 0.2 s per scan.
    """
    from factors.beam import BeamMixture
    from slam.datasets.simulated import dead_reckoning, simulate_laser
    model = BeamMixture(z_hit=0.94, z_short=0.02, z_max=0.02, z_rand=0.02, sigma_hit=0.02, lambda_short=0.5,
                        range_max=range_max)
    sim = simulate_laser(seed=seed, laps=laps, step=step, n_beams=n_beams, range_max=range_max, model=model,
                         odometry_sigma=(0.01, 0.005, 0.01))
    odo = dead_reckoning(sim.poses[0], sim.odometry)
    scans = []
    for i in range(len(sim.poses)):
        stamp = f"{1000.0 + 0.2 * i:.6f}"
        scans.append(LaserScan(stamp=stamp, time=float(stamp), ranges=sim.ranges[i], angles=sim.angles,
                               max_range=sim.range_max, pose=odo[i], odom=odo[i], kind="SIM", line=i + 1))
    return scans, sim.poses


def demo(out: Path) -> None:
    """Laser SLAM in a simulated room: likelihood-field matching + robust pose graph vs odometry."""
    from slam.evaluate import relations_error
    out = Path(out)
    scans, truth = simulated_scans(seed=0)
    # relations from the truth: every scan paired with the scans 1, 10 and 100 steps later
    n = len(scans)
    rows = []
    for lag in (1, 10, 100):
        for i in range(0, n - lag):
            a, b = truth[i], truth[i + lag]
            c, s = np.cos(a[2]), np.sin(a[2])
            d = b[:2] - a[:2]
            rows.append([scans[i].time, scans[i + lag].time, c * d[0] + s * d[1], -s * d[0] + c * d[1],
                         wrap_angle(b[2] - a[2])])
    rel = np.array(rows)
    cfg = LaserConfig(progress=False, loop_min_gap=20, resolution=0.03)
    res = run_laser_slam(scans, cfg)
    e = relations_error((res.stamps, res.poses), rel)
    o = relations_error((res.stamps, res.odometry), rel)
    print(f"{n} simulated scans (181 beams, beam-mixture readings), {len(res.keyframes)} keyframes, "
          f"{res.accepted_closures} loop closures, {res.seconds:.1f} s")
    print(f"{'relations error (n=%d)' % e['n']:<26}{'translation m':>16}{'rotation deg':>16}")
    print(f"{'raw odometry':<26}{o['trans_mean_m']:>9.3f} ± {o['trans_std_m']:<5.3f}{o['rot_mean_deg']:>9.2f} ± {o['rot_std_deg']:.2f}")
    print(f"{'laser SLAM':<26}{e['trans_mean_m']:>9.3f} ± {e['trans_std_m']:<5.3f}{e['rot_mean_deg']:>9.2f} ± {e['rot_std_deg']:.2f}")
    grid = build_map(res, scans, 0.05, progress=False)
    files = grid.save(out / "laser_sim_map")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 5))
    x0, x1, y0, y1 = grid.extent
    ax.imshow(1.0 - grid.probability(), cmap="gray", origin="lower", extent=(x0, x1, y0, y1), vmin=0, vmax=1)
    ax.plot(truth[:, 0], truth[:, 1], "g-", lw=1, label="truth")
    ax.plot(res.odometry[:, 0], res.odometry[:, 1], "r-", lw=0.8, label="odometry")
    ax.plot(res.poses[:, 0], res.poses[:, 1], "b-", lw=0.8, label="laser SLAM")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title("Laser SLAM in a simulated room")
    fig.savefig(out / "laser_sim.png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    print(f"map: {files['pgm']}, {files['yaml']}, {files['png']}; trajectories: {out / 'laser_sim.png'}")
