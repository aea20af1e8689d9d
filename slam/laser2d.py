"""2D laser SLAM: likelihood-field scan matching, uncertainty-driven loop closing, robust pose graph.

One step per line of :meth:`LaserSLAM.run` (the model: kiss-icp's ``register_frame``)::

    for each scan:
        predict       pose = previous pose (+) odometry increment, its systematic error (scale,
                      drift) learned with its noise and removed (OdometryNoise.calibrate)
        match         against the local map (each wall end point drawn as the strip its beam
                      covers); covariance = inverse Hessian of the tempered NLL
                      (slam.frontend2d: honest in corridors, weak along them)
        if keyframe:  node + BetweenFactorPose2 with that covariance (+ floor)
            loop search    older keyframes inside the k-sigma region of the relative pose's
                           propagated covariance; search window sized from it (slam.loops2d)
            verify         chi-square gate + pairwise cycle consistency of closures, the largest
                           consistent set of those that move the map (+ ``trial``: a correction no
                           later independent closure confirms is retracted)
            smooth         gtsam LM (slam.optimize), every closure with the Gaussian-uniform
                           mixture of factors.noise, graduated (inlier scale 30 -> 1; a long loop's new
                           closures as plain Gaussians first, graduated_scales)
    at the end:       smooth
    scan poses = optimised keyframe (+) matched offset of the scan from its keyframe

The pose graph holds only built-in gtsam factors, so gtsam's C++ LM runs it (no CustomFactor
Values-copy trap). Demos and plots: slam/demos.py.
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field

import gtsam
import numpy as np

from factors.detection import wrap_angle
from factors.noise import GaussianUniform
from slam.datasets.carmen import LaserScan, laser_mount, laser_poses, robot_poses
from slam.frontend2d import (FrontEndChain, FrontEndConfig, LocalMap, OdometryNoise, beam_width, footprint_points, moved_enough, scan_end_points,
                             transform)
from slam.loops2d import ClosureVerifier, LoopConfig, LoopSearch, Trial, relative_bound, select_candidates
from slam.optimize import optimize
from slam.posegraph import LoopClosure, edge_noise
from slam.se2 import compose, expmap, logmap, relative_pose

X = gtsam.symbol_shorthand.X


@dataclass
class SmootherConfig:
    every: int = 20                   # re-optimise at most every k keyframes (and at the end)
    iterations: int = 10
    final_iterations: int = 100
    graduated: tuple[float, ...] = (30.0, 10.0, 3.0)   # inlier scales before 1 (graduated non-convexity)
    from_residual: bool = True        # ... preceded, where the largest new closure residual is beyond the
                                      # first scale's gate, by scales from that residual down (``graduated_scales``;
                                      # off: fr-clinic under 1 cm nudges median 0.273 (max 0.446) instead of
                                      # 0.18 (max 0.269), MIT CSAIL max 0.157 instead of 0.097, BENCHMARKS.md)


@dataclass
class MapConfig:
    resolution: float = 0.05          # occupancy grid cell (m)
    usable_range: float = 20.0        # beams at / beyond this carry no end point (m)


@dataclass
class LaserConfig:
    front_end: FrontEndConfig = field(default_factory=FrontEndConfig)
    loops: LoopConfig = field(default_factory=LoopConfig)
    smoother: SmootherConfig = field(default_factory=SmootherConfig)
    map: MapConfig = field(default_factory=MapConfig)
    loop_closing: bool = True
    odometry: str = "flaser"          # "flaser": pose fields of the laser lines; "odom": ODOM lines
    honest_covariances: bool = False  # also record every match's sandwich covariance (LaserResult.chain,
                                      # for slam.relations_nees; ~0.3 ms a scan, the pipeline does not use it)
    retime_stalls: bool = True        # odometry that stalled and caught up re-timed (``retime_stale``; no
                                      # constant: a catch-up faster than every other step of the log); with
                                      # ``FrontEndConfig.recover_keyframes`` MIT CSAIL's map no longer hinges on
                                      # one recovery threshold (BENCHMARKS.md "Eight draws per log")
    progress: bool = True


@dataclass
class LaserResult:
    stamps: list[str]
    poses: np.ndarray                 # (N, 3) every scan
    odometry: np.ndarray              # (N, 3) raw odometry of every scan
    keyframes: list[int]              # scan index of every keyframe
    keyframe_poses: np.ndarray        # (K, 3)
    loop_closures: list[LoopClosure]  # every verified closure (gamma: final responsibility)
    seconds: float
    optimize_iterations: int = 0
    graph: gtsam.NonlinearFactorGraph | None = None
    values: gtsam.Values | None = None
    stats: dict = field(default_factory=dict)
    chain: FrontEndChain | None = None  # the front end's claims (covariances), for slam.relations_nees
    mount: np.ndarray = field(default_factory=lambda: np.zeros(3))  # the laser's pose on the robot

    @property
    def robot_poses(self) -> np.ndarray:
        """(N, 3) the robot's poses (``poses`` are the laser's): the frame of relations and ground truth."""
        return robot_poses(self.poses, self.mount)

    @property
    def robot_odometry(self) -> np.ndarray:
        return robot_poses(self.odometry, self.mount)

    @property
    def accepted_closures(self) -> int:
        return sum(1 for c in self.loop_closures if c.accepted)

    def trajectory(self) -> dict[str, np.ndarray]:
        return {s: p for s, p in zip(self.stamps, self.poses)}


def _pose2(p: np.ndarray) -> gtsam.Pose2:
    return gtsam.Pose2(float(p[0]), float(p[1]), float(p[2]))


def odometry_at_scans(scans: list[LaserScan], odom_times: np.ndarray | None = None,
                      odom_poses: np.ndarray | None = None, mode: str = "flaser",
                      mount: np.ndarray | None = None, stalls: bool = False) -> np.ndarray:
    """(N, 3) odometry pose of the laser at every scan: the laser line's own pose fields, or the
    ODOM lines (the robot's) linearly interpolated at the scan times, composed with the laser's
    ``mount`` on the robot (``mode="odom"``, for corrected logs; ``slam.datasets.carmen.laser_mount``).
    ``stalls``: the laser lines' or ODOM lines' samples that stalled and caught up
    (``stale_odometry``) are re-timed (``retime_stale``; ``LaserConfig.retime_stalls``)."""
    if mode == "flaser":
        poses = np.array([s.pose for s in scans]).reshape(-1, 3)
        return retime_stale(np.array([s.time for s in scans]), poses) if stalls else poses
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
    if stalls:
        odom_poses = retime_stale(odom_times, odom_poses)
    t = np.array([s.time for s in scans])
    _check_scan_times(t, odom_times, scans)
    th = np.unwrap(odom_poses[:, 2])      # linear in x, y and the unwrapped heading, held at the ends
    out = np.stack([np.interp(t, odom_times, odom_poses[:, 0]), np.interp(t, odom_times, odom_poses[:, 1]),
                    wrap_angle(np.interp(t, odom_times, th))], axis=1)
    return out if mount is None else laser_poses(out, mount)


def stale_odometry(times: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """(N,) bool: odometry samples whose value is older than their time stamp says.

    A stall: the translation (or the heading) repeats exactly from one sample to the next while
    time goes on. It is a fault, not a standstill, when the first step after it catches up: its
    implied speed |step| / dt (translational, or angular after a heading stall) is above every
    speed of the log's other steps, a motion the robot never shows (MIT CSAIL: 0.83 m in one
    0.21 s step after three stalled ones, 4 m/s, where the robot otherwise drives at most 2.6
    m/s). A robot starting from rest moves slowly in its first step: real standstills stay.
    Stale are the stalled samples and the last one before them (it already lags: MIT CSAIL's
    steps into a stall are 0.004-0.1 m where the robot drives 0.2 m); the samples before and the
    catch-up bracket them, and their total is right (``retime_stale``). Steps with dt <= 0 have
    no implied speed and are never a catch-up."""
    t = np.asarray(times, dtype=float)
    p = np.asarray(poses, dtype=float).reshape(-1, 3)
    stale = np.zeros(len(p), dtype=bool)
    if len(p) < 3:
        return stale
    rel = relative_pose(p[:-1], p[1:])
    dt = np.diff(t)
    timed = dt > 0
    for amount, stalled in ((np.hypot(rel[:, 0], rel[:, 1]), np.all(p[1:, :2] == p[:-1, :2], axis=1)),
                            (np.abs(rel[:, 2]), p[1:, 2] == p[:-1, 2])):
        speed = amount / np.where(timed, dt, 1.0)            # step j: sample j -> j + 1
        after = np.r_[False, stalled[:-1]] & ~stalled        # the first moving step after a stall
        normal = timed & ~after
        if not normal.any():
            continue
        for c in np.flatnonzero(after & timed & (speed > speed[normal].max())):
            a = c - 1                                        # the stall: steps a .. c-1
            while a > 0 and stalled[a - 1]:
                a -= 1
            stale[max(a, 1):c + 1] = True                    # samples a .. c hold one value
    return stale


def retime_stale(times: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """(N, 3) ``poses`` with the ``stale_odometry`` samples re-timed: each at its time stamp on the
    constant-velocity motion between the fresh samples around it, L (+) Exp(tau Log(L^-1 (+) R)),
    tau = (t - t_L) / (t_R - t_L) (by the index where the stamps do not increase): the total of the
    stall and its catch-up spread over their scans. Unchanged where nothing is stale."""
    p = np.asarray(poses, dtype=float).reshape(-1, 3)
    stale = stale_odometry(times, p)
    if not stale.any():
        return p
    t = np.asarray(times, dtype=float)
    clock = t if np.all(np.diff(t) > 0) else np.arange(len(t), dtype=float)
    idx = np.arange(len(p))
    left = np.maximum.accumulate(np.where(stale, 0, idx))[stale]
    right = np.minimum.accumulate(np.where(stale, len(p) - 1, idx)[::-1])[::-1][stale]
    tau = (clock[stale] - clock[left]) / (clock[right] - clock[left])
    out = p.copy()
    out[stale] = compose(p[left], expmap(tau[:, None] * logmap(relative_pose(p[left], p[right]))))
    return out


def _check_scan_times(t: np.ndarray, odom_times: np.ndarray, scans: list[LaserScan]) -> None:
    """Interpolating the ODOM lines at the scans' times needs times that order the scans and lie
    inside the odometry's span; a log whose stamps carry no time (e.g. all equal, or decreasing)
    would give every scan one pose, a map that only looks like a result."""
    back = np.flatnonzero(np.diff(t) < 0)
    if len(back) > 0.01 * len(t):    # a stray glitch is the log's; a time base that runs back is not one
        s = scans[back[0] + 1]
        raise ValueError(f"odometry='odom': laser time stamps decrease {len(back)} times, first at line {s.line} "
                         f"({s.stamp} after {scans[back[0]].stamp}); the ODOM lines cannot be interpolated at them")
    if len(t) > 2 and len(np.unique(t)) < len(t) / 2:
        raise ValueError(f"odometry='odom': only {len(np.unique(t))} distinct laser time stamps for {len(t)} "
                         f"scans; the ODOM lines cannot be interpolated at them")
    outside = (t < odom_times[0]) | (t > odom_times[-1])
    if outside.mean() > 0.01:
        raise ValueError(f"odometry='odom': {int(outside.sum())} of {len(t)} laser scans lie outside the ODOM "
                         f"lines' time span [{odom_times[0]:.6f}, {odom_times[-1]:.6f}]")


class LaserSLAM:
    """Front end (scan-to-local-map) + uncertainty-driven loop closing + robust pose graph."""

    def __init__(self, config: LaserConfig | None = None) -> None:
        self.cfg = config or LaserConfig()
        self.local_map = LocalMap(self.cfg.front_end)
        self.loop_search = LoopSearch(self.cfg.loops, self.cfg.front_end)
        self.verifier = ClosureVerifier(self.cfg.loops)
        self.odometry_noise = OdometryNoise(self.cfg.front_end)
        self.graph = gtsam.NonlinearFactorGraph()
        self.values = gtsam.Values()
        self.kf_scan: list[int] = []          # scan index of each keyframe
        self.kf_pose: list[np.ndarray] = []   # current estimate of each keyframe
        self.kf_points: list[np.ndarray] = [] # robot-frame end points (all beams)
        self.kf_surface: list[np.ndarray] = []  # ... as the local map holds them (``footprint_map``)
        self.kf_match_points: list[np.ndarray] = []   # ... subsampled as for matching
        self.chain_cov: list[np.ndarray] = [] # covariance (with floor) of the match edge k-1 -> k
        self.chain_honest: list[np.ndarray] = []  # its sandwich covariance (with floor): the bound's
        self.scan_cov: list[np.ndarray | None] = []     # match covariance of every scan (graph's)
        self.scan_honest: list[np.ndarray | None] = []  # ... and its sandwich covariance
        self.odo_rel: list[np.ndarray] = []   # odometry increment k-1 -> k
        self.odo_info: list[np.ndarray] = []  # information of the odometry factor k-1 -> k (if any)
        self.odo_honest: list[np.ndarray] = []  # ... of the EM fit itself (untempered)
        self.scan_kf: list[int] = []          # reference keyframe of each scan
        self.scan_rel: list[np.ndarray] = []  # pose of the scan in its keyframe's frame
        self.closures: list[LoopClosure] = []
        self.trial: Trial | None = None       # a correction on trial (LoopConfig.trial)
        self.retracted: list[LoopClosure] = []  # closures of failed trials (kept: ids key the noise cache)
        self._n_optimised_closures = 0
        self._since_smooth = 0
        self._noise_cache: dict = {}
        self._odo: np.ndarray | None = None
        self.opt_iterations = 0
        self.stats = {"optimise_s": 0.0, "optimise_calls": 0, "odometry_factors": 0, "graduated_from_residual": 0,
                      "trials": 0, "trials_confirmed": 0, "retracted": 0}

    # ------------------------------------------------------------------ the loop
    def run(self, scans: list[LaserScan], odometry: np.ndarray | None = None,
            mount: np.ndarray | None = None) -> LaserResult:
        """Poses of the laser; ``mount`` (the laser on the robot, default ``laser_mount(scans)``)
        gives the result's ``robot_poses``."""
        t_start = time.perf_counter()
        odo = self._odo = self._odometry(scans, odometry)
        pose, last_kf = odo[0].copy(), None
        for i in self._progress(len(scans)):
            pose = self.predict(pose, odo, i)
            pts = scan_end_points(scans[i], self.cfg.front_end)
            pose, cov = self.match(pts, pose, last_kf)
            if self.is_keyframe(pose, last_kf, pts, i):
                k = self.add_keyframe(i, pose, scans[i], pts, cov)
                found = self.search_loops(k)
                self.verify(found)
                pose = last_kf = self.smooth_if_due(k)
                self.local_map.rebuild(self.kf_pose, self.kf_points, pose,
                                       self.kf_surface if self.cfg.front_end.footprint_map else None)
            self.attach_scan(pose)
        self.smooth(final=True)
        return self.result(scans, odo, t_start, laser_mount(scans) if mount is None else mount)

    # ------------------------------------------------------------------ steps
    def predict(self, pose: np.ndarray, odo: np.ndarray, i: int) -> np.ndarray:
        return pose if i == 0 else compose(pose, self.odometry_noise.calibrate(relative_pose(odo[i - 1], odo[i])))[0]

    def match(self, pts: np.ndarray, guess: np.ndarray,
              last_kf: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """(pose, covariance of the graph edge); records both covariances of the scan's match.
        ``last_kf``: the last keyframe's pose (``FrontEndConfig.recover_keyframes``)."""
        if not self.local_map.ready or pts.shape[0] < 10:
            pose, cov, honest = guess, None, None
        else:
            pose, cov = self.local_map.match(pts, guess, self.odometry_noise.model, last_kf)
            honest = (self.local_map.honest_covariance(pts, pose)
                      if self.cfg.honest_covariances and cov is not None else None)
        self.scan_cov.append(cov)
        self.scan_honest.append(honest)
        return pose, cov

    def is_keyframe(self, pose: np.ndarray, last_kf: np.ndarray | None, pts: np.ndarray, i: int) -> bool:
        """The estimate moved a keyframe step since the last keyframe, or the odometry did: a local map
        that ends ahead of the robot pulls a corridor match back onto it, and while the estimate stalls
        no keyframe would extend the map (proxy seed 6: 6 m of corridor travelled, 0.07 m estimated)."""
        fe = self.cfg.front_end
        odo_moved = (self._odo is not None and bool(self.kf_scan)
                     and moved_enough(self._odo[i], self._odo[self.kf_scan[-1]], fe))
        return (moved_enough(pose, last_kf, fe) or odo_moved) and (pts.shape[0] >= 10 or last_kf is None)

    def add_keyframe(self, scan_index: int, pose: np.ndarray, scan: LaserScan, pts: np.ndarray,
                     cov: np.ndarray | None) -> int:
        fe = self.cfg.front_end
        k = len(self.kf_pose)
        self.kf_scan.append(scan_index)
        self.kf_pose.append(pose.copy())
        self.kf_points.append(scan_end_points(scan, fe, dense=True))
        self.kf_surface.append(footprint_points(self.kf_points[-1], beam_width(scan), fe) if fe.footprint_map
                               else self.kf_points[-1])
        self.kf_match_points.append(pts)
        self.values.insert(X(k), _pose2(pose))
        self._since_smooth += 1
        if k == 0:
            self.graph.add(gtsam.PriorFactorPose2(X(0), _pose2(pose), gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)))
            return k
        rel = relative_pose(self.kf_pose[k - 1], pose)[0]
        use_odometry = fe.odometry_factors and self._odo is not None
        if use_odometry:
            self.odo_rel.append(relative_pose(self._odo[self.kf_scan[k - 1]], self._odo[scan_index])[0])
            self.odometry_noise.add(self.odo_rel[-1], rel, cov)
            self.odometry_noise.fit_if_due()
        noise = edge_noise(np.eye(3) * 1e-2 if cov is None else cov, fe.floor)
        self.chain_cov.append(noise.covariance())
        honest = self.scan_honest[scan_index] if scan_index < len(self.scan_honest) else None
        self.chain_honest.append(edge_noise(self.chain_cov[-1] if honest is None else honest, fe.floor).covariance())
        self.graph.add(gtsam.BetweenFactorPose2(X(k - 1), X(k), _pose2(rel), noise))
        if use_odometry:
            self.add_odometry_factors()
        return k

    def add_odometry_factors(self) -> None:
        """BetweenFactorPose2 of the odometry increment with the learned mixture noise, on every
        keyframe step whose scan match is less certain than the odometry along some direction
        (largest eigenvalue of Sigma_odo^-1/2 Sigma_match Sigma_odo^-1/2 above 1: a corridor):
        there the odometry carries the step; where the match is better in every direction, the
        odometry would only add its correlated errors. From the first fit on, for every step."""
        m = self.odometry_noise.model
        if m is None:
            return
        info = np.diag(1.0 / m.sigma ** 2)
        honest = np.diag(1.0 / self.odometry_noise.fitted.sigma ** 2)
        w = 1.0 / m.sigma
        for k in range(len(self.odo_info) + 1, len(self.kf_pose)):
            weaker = np.linalg.eigvalsh(w[:, None] * self.chain_cov[k - 1] * w[None, :])[-1] > 1.0
            if weaker:
                z = self.odometry_noise.calibrate(self.odo_rel[k - 1])[0]
                self.graph.add(gtsam.BetweenFactorPose2(X(k - 1), X(k), _pose2(z), m.model()))
                self.stats["odometry_factors"] += 1
            self.odo_info.append(info if weaker else np.zeros((3, 3)))
            self.odo_honest.append(honest if weaker else np.zeros((3, 3)))

    def search_loops(self, k: int) -> list[LoopClosure]:
        c = self.cfg.loops
        if not self.cfg.loop_closing or k < c.min_gap or k % c.every:
            return []
        self._bound = self.uncertainty(k)
        poses = np.array(self.kf_pose)
        cands = select_candidates(poses, self._bound, k, c,
                                  lambda p, q: self.loop_search.covers(p, q, self.kf_pose, self.kf_points, k))
        pts = self.kf_match_points[k]
        if c.region_search and cands and cands[0].window_xy >= c.max_window_xy:   # the bound beyond the cap
            cands += self.loop_search.region_candidate(k, poses, self._bound, pts, self.kf_points,
                                                       self.stats["optimise_calls"] + self.stats["retracted"])
        return self.loop_search.search(k, pts, cands, self.kf_pose, self.kf_points,
                                       self.local_map.info_scale(pts.shape[0]))

    def verify(self, found: list[LoopClosure]) -> None:
        if not found:
            self.judge_trial([])
            return
        cache: dict[int, object] = {}

        def segment(a: int, b: int) -> np.ndarray:
            if b not in cache:
                cache[b] = self.uncertainty(b)
            return cache[b].body(a, self.kf_pose[b][2])

        n = len(self.closures)
        self.closures += self.verifier.verify(found, self.kf_pose, self._bound, segment, self.closures)
        self.judge_trial(self.closures[n:])
        self.open_trial(self.verifier.unproven)

    def open_trial(self, unproven: list[LoopClosure]) -> None:
        """Put the closures accepted without independent evidence on trial (loops2d ``Trial``), with the
        estimate before them (not smoothed yet). One trial at a time: closures accepted while one is
        open stand or fall with it."""
        if not unproven or self.trial is not None:
            return
        first = min(next(n for n, c in enumerate(self.closures) if c is lc) for lc in unproven)
        self.trial = Trial(list(unproven), max(lc.j for lc in unproven), first, [p.copy() for p in self.kf_pose])
        self.stats["trials"] += 1

    def judge_trial(self, new: list[LoopClosure]) -> None:
        """The trial's verdict at this keyframe: confirmed by a closure of ``new`` (this keyframe's
        accepted ones), retracted at its deadline (``confirm_within`` keyframes), else still open."""
        t, k = self.trial, len(self.kf_pose) - 1
        if t is None:
            return
        if any(t.confirmed_by(lc, self.cfg.loops) for lc in new):
            self.trial = None
            self.stats["trials_confirmed"] += 1
        elif k - t.start > self.cfg.loops.confirm_within:
            self.retract(t)
            self.trial = None

    def retract(self, t: Trial) -> None:
        """Drop the trial's closures and every closure accepted since; restore the estimate before them
        (the keyframes added since: their chain from the last keyframe then, T_K0 (+) T_K0'^-1 T_k')."""
        self.retracted += self.closures[t.first:]
        self.stats["retracted"] += len(self.closures) - t.first
        del self.closures[t.first:]
        self._n_optimised_closures = min(self._n_optimised_closures, len(self.closures))
        last = len(t.poses) - 1
        moved = np.array(self.kf_pose[last:])
        self.kf_pose = [p.copy() for p in t.poses[:last]] + list(compose(t.poses[last], relative_pose(moved[0], moved)))
        for k, p in enumerate(self.kf_pose):
            self.values.update(X(k), _pose2(p))

    def smooth_if_due(self, k: int) -> np.ndarray:
        """Smooth every ``smoother.every`` keyframes with new closures, and at once when a confirmed
        closure disagrees with the estimate (the uncertainty bound then assumes the corrected map)."""
        new = len(self.closures) > self._n_optimised_closures
        if new and (self._since_smooth >= self.cfg.smoother.every or self.verifier.moves_map):
            self.smooth()
            self.verifier.moves_map = False
        return self.kf_pose[k].copy()

    def attach_scan(self, pose: np.ndarray) -> None:
        k = len(self.kf_pose) - 1
        self.scan_kf.append(k)
        self.scan_rel.append(relative_pose(self.kf_pose[k], pose)[0])

    # ------------------------------------------------------------------ uncertainty
    def chain_covariances(self, honest: bool = True) -> np.ndarray:
        """(K-1, 3, 3) covariance of each keyframe step k-1 -> k: match edge and odometry factor in
        parallel (informations add). ``honest``: the sandwich covariances and the untempered EM
        odometry noise (what the step's error is: tests/test_frontend_nees.py, benchmarks/
        laser2d_nees.py), else the graph's tempered ones."""
        cov = np.array(self.chain_honest if honest else self.chain_cov).reshape(-1, 3, 3)
        info = self.odo_honest if honest else self.odo_info
        if info:
            m = len(info)
            cov[:m] = np.linalg.inv(np.linalg.inv(cov[:m]) + np.array(info))
        return cov

    def uncertainty(self, root: int):
        """Propagated covariance bound of keyframe ``root`` relative to every keyframe (slam.loops2d)."""
        n = len(self.kf_pose)
        acc = [lc for lc in self.closures if lc.accepted]
        chain = np.c_[np.arange(n - 1), np.arange(1, n)]
        edges = np.concatenate([chain, np.array([[lc.i, lc.j] for lc in acc], dtype=int).reshape(-1, 2)])
        fl = np.diag(np.asarray(self.cfg.loops.floor) ** 2)
        # the graph's (tempered) step covariances: the honest ones (benchmarks/laser2d_nees.py) are
        # 5-10x narrower in variance and right on Intel / FR079, but on fr-clinic they hid the
        # drift that moving objects in corridors cause (0 of 4 closures instead of 1 of 3)
        chain_cov = self.chain_covariances(honest=False)
        covs = np.concatenate([chain_cov,
                               np.array([0.5 * (lc.covariance + lc.covariance.T) + fl for lc in acc]).reshape(-1, 3, 3)])
        return relative_bound(np.array(self.kf_pose), edges, covs, root)

    # ------------------------------------------------------------------ smoothing
    def _closure_noise(self, lc: LoopClosure, scale: float) -> gtsam.noiseModel.Base:
        """Gaussian-uniform mixture (factors.noise.GaussianUniform) on the closure's whitened
        residual, inlier covariance scale^2 * (Sigma + floor); the outlier density is that of a
        false match spread over the search window, in the scaled whitened units."""
        key = (id(lc), scale)
        if key not in self._noise_cache:
            c = self.cfg.loops
            base = edge_noise(scale ** 2 * lc.covariance, scale * np.asarray(c.floor))
            self._noise_cache[key] = GaussianUniform(1.0, c.w_inlier, lc.outlier_density * scale ** 3, dim=3).model(base)
        return self._noise_cache[key]

    def _mixture(self, lc: LoopClosure) -> GaussianUniform:
        key = (id(lc), "mixture")
        if key not in self._noise_cache:
            self._noise_cache[key] = GaussianUniform(1.0, self.cfg.loops.w_inlier, lc.outlier_density, dim=3)
        return self._noise_cache[key]

    def _graph_with_closures(self, scale: float, new: int | None = None) -> gtsam.NonlinearFactorGraph:
        """The graph with every closure's mixture at inlier ``scale``; ``scale`` inf (the convex stage of
        ``graduated_scales``): the closures from index ``new`` on as plain Gaussians, the older at 1."""
        g = gtsam.NonlinearFactorGraph(self.graph)
        floor = self.cfg.loops.floor
        for n, lc in enumerate(self.closures):
            if math.isinf(scale):
                noise = edge_noise(lc.covariance, floor) if n >= (new or 0) else self._closure_noise(lc, 1.0)
            else:
                noise = self._closure_noise(lc, scale)
            g.add(gtsam.BetweenFactorPose2(X(lc.i), X(lc.j), _pose2(lc.relative), noise))
        return g

    def _whitened(self, lc: LoopClosure, values: gtsam.Values) -> float:
        f = gtsam.BetweenFactorPose2(X(lc.i), X(lc.j), _pose2(lc.relative),
                                     edge_noise(lc.covariance, self.cfg.loops.floor))
        return float(np.sqrt(2.0 * f.error(values)))

    def smooth(self, final: bool = False) -> None:
        """Graduated robust optimisation: the mixture's inlier scale goes 30 -> 10 -> 3 -> 1 when the
        new closures are far from the current estimate (so that they still pull), else only 1."""
        t0 = time.perf_counter()
        sc = self.cfg.smoother
        new = self.closures[self._n_optimised_closures:]
        rmax = max((self._whitened(lc, self.values) for lc in new), default=0.0)
        scales = graduated_scales(rmax, sc.graduated, final, self.verifier.gate if sc.from_residual else None)
        self.stats["graduated_from_residual"] += scales[0] > max(sc.graduated, default=1.0)
        first_new, self._n_optimised_closures = self._n_optimised_closures, len(self.closures)
        vals = self.values
        for s in scales:
            res = optimize(self._graph_with_closures(s, first_new), vals, "lm",
                           max_iterations=sc.final_iterations if final else sc.iterations, rel_tol=1e-5, abs_tol=1e-6)
            vals = res.values
            self.opt_iterations += res.iterations
        self.values = vals
        self.kf_pose = [np.array([p.x(), p.y(), p.theta()]) for p in (vals.atPose2(X(k)) for k in range(len(self.kf_pose)))]
        for lc in self.closures:
            lc.gamma = float(self._mixture(lc).weight(self._whitened(lc, vals)))
        self._since_smooth = 0
        self.stats["optimise_s"] += time.perf_counter() - t0
        self.stats["optimise_calls"] += 1

    # ------------------------------------------------------------------ in / out
    def _odometry(self, scans: list[LaserScan], odometry: np.ndarray | None) -> np.ndarray:
        if not scans:
            raise ValueError("scans: the log holds no laser scan")
        odo = odometry_at_scans(scans, stalls=self.cfg.retime_stalls) if odometry is None else np.asarray(odometry, dtype=float)
        if odo.shape != (len(scans), 3):
            raise ValueError(f"odometry: expected shape {(len(scans), 3)}, got {odo.shape}")
        return odo

    def _progress(self, n: int):
        if not self.cfg.progress:
            return range(n)
        from tqdm import tqdm
        return tqdm(range(n), desc="laser slam", unit="scan", file=sys.stderr, mininterval=1.0)

    def result(self, scans: list[LaserScan], odo: np.ndarray, t_start: float, mount: np.ndarray) -> LaserResult:
        kp = np.array(self.kf_pose)
        poses = compose(kp[np.asarray(self.scan_kf)], np.asarray(self.scan_rel))
        stats = {**self.stats, **self.local_map.stats, **self.loop_search.stats, **self.verifier.stats}
        return LaserResult(stamps=[s.stamp for s in scans], poses=poses, odometry=odo, keyframes=list(self.kf_scan),
                           keyframe_poses=kp, loop_closures=self.closures, seconds=time.perf_counter() - t_start,
                           optimize_iterations=self.opt_iterations, graph=self._graph_with_closures(1.0),
                           values=self.values, stats=stats, chain=self.chain_record(),
                           mount=np.asarray(mount, dtype=float).reshape(3))

    def chain_record(self) -> FrontEndChain:
        """The front end's claims: each scan's keyframe, offset and match covariances, each step's."""
        def stack(covs):
            return np.array([np.full((3, 3), np.nan) if c is None else c for c in covs]).reshape(-1, 3, 3)
        steps = len(self.chain_cov)
        odo = np.zeros(steps, bool)
        odo[:len(self.odo_info)] = [bool(np.any(i)) for i in self.odo_info]
        step_honest = self.chain_covariances(honest=True)
        if not self.cfg.honest_covariances:
            step_honest = np.full_like(step_honest, np.nan)
        return FrontEndChain(np.asarray(self.scan_kf), np.asarray(self.scan_rel).reshape(-1, 3),
                             stack(self.scan_cov), stack(self.scan_honest),
                             self.chain_covariances(honest=False), step_honest, odo,
                             np.asarray(self.cfg.front_end.floor, dtype=float))


def graduated_scales(rmax: float, fixed: tuple[float, ...], final: bool, gate: float | None = None) -> list[float]:
    """Inlier scales of one smoothing, largest first, ending at 1 (graduated non-convexity, Yang et
    al. 2020, "Graduated non-convexity for robust spatial perception"): the ``fixed`` ones below the
    largest new closure's whitened residual ``rmax`` (all of them when ``final``). With ``gate``
    (chi-square at k sigma, ``frontend2d.k_sigma_gate``): where rmax lies beyond the first scale's
    gate (rmax / fixed[0] > sqrt(gate)), the schedule starts with the convex stage, ``inf``: the new
    closures as plain Gaussians (GNC's surrogate at mu -> inf), then the whole fixed schedule. A
    consistent set of closures that asks for a 10 m correction (a long loop) is an outlier at 30 from
    the first stage on and could never pull the map; scaling its covariance up until it is an inlier
    does not help either, the scaled closure is too weak to move the chain and LM lets it slide out
    (proxy seed 5: the true closures of the first return rejected, BENCHMARKS.md)."""
    scales = [s for s in fixed if final or s < rmax]
    if gate is not None and fixed and rmax > fixed[0] * math.sqrt(gate):
        scales = [math.inf] + list(fixed)
    return scales + [1.0]


def run_laser_slam(scans: list[LaserScan], config: LaserConfig | None = None,
                   odometry: np.ndarray | None = None, mount: np.ndarray | None = None) -> LaserResult:
    """Run the whole pipeline on a list of scans (see the module docstring)."""
    return LaserSLAM(config).run(scans, odometry, mount)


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
        ends.append(transform(poses[k], np.stack([r[hit] * np.cos(scans[i].angles[hit]),
                                                   r[hit] * np.sin(scans[i].angles[hit])], axis=1)))
    pts = np.concatenate(ends)
    lo = np.floor((pts.min(axis=0) - margin) / resolution) * resolution
    shape_xy = np.ceil((pts.max(axis=0) + margin - lo) / resolution).astype(int) + 1
    grid = OccupancyGrid(resolution, lo, (int(shape_xy[1]), int(shape_xy[0])))
    rm = min(min(scans[i].max_range for i in idx), usable_range)
    ranges = [np.minimum(r, rm) for r in ranges]
    # one update per scan: scans keep their own beam count and angles (ROBOTLASER1 logs vary)
    it = range(len(idx))
    if progress and len(idx) > 50:
        from tqdm import tqdm
        it = tqdm(it, desc="occupancy grid", unit="scan", file=sys.stderr)
    for k in it:
        grid.update(poses[k], ranges[k], angles[k], rm, clear_max_range=False)
    return grid
