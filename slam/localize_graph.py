"""Factor-graph localization in a given map: a fixed-lag smoother over odometry and scan-to-map
factors, started from MCL's estimate once MCL has converged.

    MCL (slam.localize) until its cloud is compact (the filter's own convergence test); MCL
    keeps running beside the smoother and restarts it at its estimate when the two part by
    more than ``restart_m`` and a sequential test (Wald's SPRT over the scans since they
    parted, RestartTest) decides the scans are more likely at MCL's estimate than at the
    smoother's pose (odometry that slipped further than its factors allow; where MCL's
    estimate is the worse one, e.g. off along a corridor or on random particles, the smoother
    keeps its pose)
    prior         PriorFactorPose2 at MCL's estimate, MCL's covariance
    for each later scan:
        odometry      BetweenFactorPose2 of the odometry increment; its covariance is the motion
                      model of Thrun et al. table 5.6 (alpha1..4 on rot1, trans, rot2) mapped to
                      (dx, dy, dtheta) by the Jacobian of the increment, with MCL's heavy tail
                      (slip_fraction of the moves slip_scale times wider) as a scale mixture
        scan-to-map   factors.scan.scan_to_map_factor: the likelihood field of the map,
                      0.5 ||e||^2 = -alpha sum_k log p(z_k | x, m) + const
        update        gtsam.BatchFixedLagSmoother (LM over the window) over the last ``lag``
                      scans; a pose's estimate is the one it had when it left the window
                      (IncrementalFixedLagSmoother raises "Asking to remove variables from the
                      variable index that are not unused" on marginalising these CustomFactors
                      in gtsam 4.3, so the batch smoother is the default)

The scan-to-map factors are CustomFactors: gtsam copies the smoother's Values into Python at every
callback (the Values-copy trap of DESIGN.md), but the window holds only ``lag`` seconds of poses,
so each copy stays small.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass

import gtsam
import numpy as np

from factors.detection import wrap_angle
from factors.fields import DistanceField, EndPointModel
from factors.noise import ScaleMixture
from factors.scan import ScanToMap, ScoreGrid, correlative_search, make_scan_to_map_factor, refine
from slam.localize import MCL, LocalizationResult, MotionNoise
from slam.se2 import compose, relative_pose

X = gtsam.symbol_shorthand.X


@dataclass
class GraphConfig:
    lag: int = 5                     # poses (scans) the smoother keeps
    beams: int = 60                  # beams per scan-to-map factor (subsampled to at most this)
    alpha: float = 0.1               # tempering of the scan factor (LaserConfig.alpha of our laser SLAM)
    min_sigma_xy: float = 0.002      # floors of the odometry factor (m, rad): a still robot
    min_sigma_theta: float = 0.001
    relinearize_threshold: float = 0.01
    restart_m: float = 0.2           # restart at MCL's estimate when farther than this (m) and
                                     # the scans fit MCL's estimate better (RestartTest)
    restart_error: float = 0.01      # the restart test's error rates (Wald's SPRT, both kinds)
    min_inliers: float = 0.5         # below this inlier share at the start pose: correlative search
    search_xy: float = 1.0           # the search window's cap (m, rad): bounds its cost
    search_th: float = 0.5
    smoother: str = "batch"            # "batch" (LM over the window) or "incremental" (iSAM2)
    progress: bool = True


def odometry_covariance(increment: np.ndarray, noise: MotionNoise, floor_xy: float,
                        floor_theta: float) -> np.ndarray:
    """Covariance of a relative pose (dx, dy, dtheta) under the odometry motion model (table 5.6):
    rot1, trans, rot2 independent with the variances of sample_motion_model_odometry, propagated
    through dx = t cos rot1, dy = t sin rot1, dtheta = rot1 + rot2; plus the rotation-caused
    translation variance alpha4 (rot1^2 + rot2^2) across the direction of travel, and the floors."""
    dx, dy, dth = increment
    t = float(np.hypot(dx, dy))
    r1 = 0.0 if t < 0.01 else float(np.arctan2(dy, dx))
    r2 = float(wrap_angle(dth - r1))
    r1n = min(abs(r1), abs(wrap_angle(r1 - np.pi)))
    r2n = min(abs(r2), abs(wrap_angle(r2 - np.pi)))
    a = noise
    D = np.diag([a.alpha1 * r1n ** 2 + a.alpha2 * t ** 2,
                 a.alpha3 * t ** 2 + a.alpha4 * (r1n ** 2 + r2n ** 2),
                 a.alpha1 * r2n ** 2 + a.alpha2 * t ** 2])
    J = np.array([[-t * np.sin(r1), np.cos(r1), 0.0],
                  [t * np.cos(r1), np.sin(r1), 0.0],
                  [1.0, 0.0, 1.0]])
    # the translation noise of a rotation (alpha4) in every direction, not only along the
    # heading: a turn on the spot also shifts the laser sideways (a rotation centre off the
    # sensor), which the propagated table 5.6 gives no variance at t = 0
    side = np.array([-np.sin(r1), np.cos(r1)])
    lateral = a.alpha4 * (r1n ** 2 + r2n ** 2) * np.outer(side, side)
    cov = J @ D @ J.T
    cov[:2, :2] += lateral
    return cov + np.diag([floor_xy ** 2, floor_xy ** 2, floor_theta ** 2])


class GraphLocalizer:
    """The fixed-lag smoother of the module docstring, one scan at a time."""

    def __init__(self, field: DistanceField, sigma: float, z_hit: float, range_max: float,
                 motion: MotionNoise, config: GraphConfig | None = None, min_range: float = 0.05) -> None:
        self.cfg = config or GraphConfig()
        self.field = field
        self.sigma, self.z_hit, self.range_max = float(sigma), float(z_hit), float(range_max)
        self.motion = motion
        self.min_range = min_range
        self.smoother = None
        self.k = -1
        self.last_odo: np.ndarray | None = None
        self.last_pose: np.ndarray | None = None
        self.estimates: dict[int, np.ndarray] = {}
        self.searches = 0
        self._score = None
        f = motion.slip_fraction
        self._slip = ScaleMixture(1.0, [1.0, motion.slip_scale], [1.0 - f, f], dim=3) if f > 0 else None

    def _odometry_noise(self, inc: np.ndarray):
        """The odometry factor's noise: odometry_covariance, with the motion model's heavy tail
        (a share ``slip_fraction`` of the moves ``slip_scale`` times wider, as MCL samples them)
        as a Gaussian scale mixture on its whitened norm (factors.noise.ScaleMixture)."""
        cov = odometry_covariance(inc, self.motion, self.cfg.min_sigma_xy, self.cfg.min_sigma_theta)
        base = gtsam.noiseModel.Gaussian.Covariance(cov)
        m = self.motion
        if m.slip_fraction <= 0:
            return base
        return self._slip.model(base=base)

    def _new_smoother(self):
        if self.cfg.smoother == "incremental":
            params = gtsam.ISAM2Params()
            params.setRelinearizeThreshold(self.cfg.relinearize_threshold)
            params.relinearizeSkip = 1
            return gtsam.IncrementalFixedLagSmoother(self.cfg.lag - 0.5, params)
        return gtsam.BatchFixedLagSmoother(self.cfg.lag - 0.5)

    def _scan_core(self, ranges: np.ndarray, angles: np.ndarray) -> ScanToMap:
        sub = max(1, int(np.ceil(ranges.size / self.cfg.beams)))
        return ScanToMap.from_scan(self.field, ranges, angles, max_range=self.range_max,
                                   sigma=self.sigma, z_hit=self.z_hit, alpha=self.cfg.alpha,
                                   subsample=sub, min_range=self.min_range)

    def _scan_factor(self, key: int, ranges: np.ndarray, angles: np.ndarray):
        return make_scan_to_map_factor(key, self._scan_core(ranges, angles))

    def scan_nll(self, poses, ranges: np.ndarray, angles: np.ndarray) -> list[float]:
        """-alpha sum_k log p(z_k | x, m) of the scan factor's model at each of ``poses``."""
        core = self._scan_core(ranges, angles)
        return [core.nll(p) for p in poses]

    def start(self, i: int, pose: np.ndarray, cov: np.ndarray, odo: np.ndarray,
              ranges: np.ndarray, angles: np.ndarray) -> np.ndarray:
        """(Re)start at scan ``i``: a new smoother, a prior at MCL's estimate with MCL's
        covariance (floored)."""
        self.smoother = self._new_smoother()
        self.k = int(i)
        g = gtsam.NonlinearFactorGraph()
        cov = cov + np.diag([self.cfg.min_sigma_xy ** 2] * 2 + [self.cfg.min_sigma_theta ** 2])
        g.add(gtsam.PriorFactorPose2(X(self.k), gtsam.Pose2(*pose), gtsam.noiseModel.Gaussian.Covariance(cov)))
        self._add_scan(g, self.k, ranges, angles)
        v = gtsam.Values()
        v.insert(X(self.k), gtsam.Pose2(*pose))
        return self._update(g, v, odo)

    def _add_scan(self, g, k: int, ranges, angles) -> None:
        if _usable(self, ranges):
            g.add(self._scan_factor(X(k), ranges, angles))

    def step(self, odo: np.ndarray, ranges: np.ndarray, angles: np.ndarray,
             guess: np.ndarray | None = None) -> np.ndarray:
        """Add one scan: odometry factor from the previous pose, scan-to-map factor, update.

        The scan factor's basin is a few sigma_hit wide, so an odometry slip of a few
        centimetres (a turn on the spot that also translates, a robot backing up while its
        odometry reports forward motion) would leave LM at the prediction with every beam an
        outlier, a wrong optimum the odometry factors then keep. So the new pose starts at the
        odometry's prediction, or at ``guess`` (MCL's estimate) if the two are more than
        sigma_hit apart, the guess lies inside the slip window (``_within_slip``) and the scan
        is more likely there; and where fewer than half of the
        beams are inliers at that start (``min_inliers``), at the best pose of a correlative
        search over the odometry factor's heavy-tail 3-sigma region (``_search``)."""
        inc = relative_pose(self.last_odo, odo)[0]
        self.k += 1
        k = self.k
        g = gtsam.NonlinearFactorGraph()
        g.add(gtsam.BetweenFactorPose2(X(k - 1), X(k), gtsam.Pose2(*inc), self._odometry_noise(inc)))
        init = compose(self.last_pose, inc)[0]
        if _usable(self, ranges):
            core = self._scan_core(ranges, angles)
            g.add(make_scan_to_map_factor(X(k), core))
            if guess is not None and np.hypot(*(guess[:2] - init[:2])) > self.sigma \
                    and self._within_slip(guess, init, inc) and core.nll(guess) < core.nll(init):
                init = np.asarray(guess, dtype=float)
            if core.inlier_fraction(init) < self.cfg.min_inliers:
                init = self._search(core, init, inc)
        v = gtsam.Values()
        v.insert(X(k), gtsam.Pose2(*init))
        return self._update(g, v, odo)

    def _search(self, core: ScanToMap, init: np.ndarray, inc: np.ndarray) -> np.ndarray:
        """Correlative search (factors.scan.correlative_search) of the scan around ``init`` (the
        odometry's prediction) over 3 sigma of the odometry factor's wide component (slip_scale x
        its covariance; at most ``search_xy`` m / ``search_th`` rad), angular step = one map cell
        at the median end-point range, lattice scores with the hit sigma at least one cell
        (nearest-cell lookups); the best lattice pose refined by LM on the scan
        (factors.scan.refine). Returns it if the scan is more likely there than at ``init``,
        else ``init``. It only chooses LM's start: the smoother then weighs it against the
        odometry factors (the posterior)."""
        self.searches += 1
        if self._score is None:
            m = core.residual.model
            self._score = ScoreGrid(self.field, EndPointModel(
                sigma_hit=max(m.sigma_hit, self.field.resolution), z_hit=m.z_hit, z_rand=m.z_rand,
                max_dist=m.max_dist, range_max=m.range_max),
                pad=int(np.ceil(self.cfg.search_xy / self.field.resolution)) + 1)  # shifts stay inside
        w_xy, w_th = self._slip_window(inc)
        step_th = self.field.resolution / max(float(np.median(np.hypot(*core.points.T))), self.field.resolution)
        poses, _ = correlative_search(self._score, core.points, init, window_xy=w_xy, window_th=w_th,
                                      step_th=step_th)
        best = refine(core, poses[0]).pose
        return best if core.nll(best) < core.nll(init) else init

    def _slip_window(self, inc: np.ndarray) -> tuple[float, float]:
        """Half-widths (m, rad) of the odometry factor's heavy-tail 3-sigma region around the
        prediction (slip_scale x its covariance; at most ``search_xy`` / ``search_th``)."""
        cov = odometry_covariance(inc, self.motion, self.cfg.min_sigma_xy, self.cfg.min_sigma_theta)
        wide = self.motion.slip_scale if self.motion.slip_fraction > 0 else 1.0
        w_xy = min(3.0 * wide * float(np.sqrt(max(cov[0, 0], cov[1, 1]))) + self.field.resolution,
                   self.cfg.search_xy)
        return w_xy, min(3.0 * wide * float(np.sqrt(cov[2, 2])), self.cfg.search_th)

    def _within_slip(self, guess: np.ndarray, init: np.ndarray, inc: np.ndarray) -> bool:
        """MCL's estimate is a start for LM only inside the slip window: farther away it is another
        hypothesis (a cloud of random particles, Intel global seed 8 at scan 11446: 1.8 m off), which
        only the restart test (``RestartTest``) may adopt."""
        w_xy, w_th = self._slip_window(inc)
        return bool(np.hypot(*(guess[:2] - init[:2])) <= w_xy and abs(wrap_angle(guess[2] - init[2])) <= w_th)

    def _update(self, g, v, odo: np.ndarray) -> np.ndarray:
        stamps = gtsam.FixedLagSmootherKeyTimestampMap()
        stamps.insert((X(self.k), float(self.k)))    # the lag counts scans: logs have gaps
        self.smoother.update(g, v, stamps)
        est = self.smoother.calculateEstimate()
        for key in est.keys():
            p = est.atPose2(key)
            self.estimates[gtsam.Symbol(key).index()] = np.array([p.x(), p.y(), p.theta()])
        self.last_odo = np.asarray(odo, dtype=float)
        self.last_pose = self.estimates[self.k]
        return self.last_pose


class RestartTest:
    """Wald's sequential probability ratio test between the smoother's pose and MCL's estimate,
    scan by scan while the two are more than ``restart_m`` apart:
        L_t = sum_{s <= t} [nll_s(smoother's pose) - nll_s(MCL's estimate)]   (scan_nll, tempered)
    restart at MCL's estimate when L_t >= ln((1 - b) / a), drop the challenge when
    L_t <= ln(b / (1 - a)) (a = b = ``restart_error``: +-ln 99). One challenge follows one
    hypothesis: MCL's estimate must move with the odometry (within ``restart_m`` of the last one
    composed with the increment), else the test starts again at 0: a cloud that jumps between
    places (random particles of augmented MCL) is not one hypothesis gathering evidence."""

    def __init__(self, restart_m: float, error: float) -> None:
        if not 0 < error < 0.5:
            raise ValueError(f"restart_error: must be in (0, 0.5), got {error!r}")
        self.restart_m = float(restart_m)
        self.upper = float(np.log((1 - error) / error))
        self.lower = float(np.log(error / (1 - error)))
        self.reset()

    def reset(self) -> None:
        self.llr, self.pose, self.odo = 0.0, None, None

    def step(self, localizer: "GraphLocalizer", mcl_pose: np.ndarray, graph_pose: np.ndarray,
             odo: np.ndarray, scan) -> bool:
        """Add one scan's evidence; True: restart the smoother at ``mcl_pose`` now."""
        if self.pose is not None:
            moved = compose(self.pose, relative_pose(self.odo, odo)[0])[0]
            if np.hypot(*(moved[:2] - mcl_pose[:2])) > self.restart_m:
                self.reset()
        self.pose, self.odo = np.asarray(mcl_pose, float), np.asarray(odo, float)
        if _usable(localizer, scan.ranges):
            at_mcl, at_graph = localizer.scan_nll([mcl_pose, graph_pose], scan.ranges, scan.angles)
            self.llr += at_graph - at_mcl
        if self.llr >= self.upper:
            self.reset()
            return True
        if self.llr <= self.lower:
            self.reset()
        return False


def run_graph(mcl: MCL, localizer: GraphLocalizer, scans: list, odometry: np.ndarray, *, start=None,
              start_cov=None, progress: bool | None = None, snapshots: tuple[int, ...] = ()
              ) -> LocalizationResult:
    """MCL until converged, then the fixed-lag smoother (see module doc). MCL keeps running
    beside it: while the smoother's newest pose is more than ``restart_m`` from MCL's (converged)
    estimate, the scans' likelihoods at the two feed a sequential test (RestartTest); the
    smoother restarts at MCL's estimate when the test decides for it (a slip the odometry
    factors could not follow).
    ``snapshots``: MCL's particles at those scans."""
    t0 = time.perf_counter()
    n = len(scans)
    odometry = np.asarray(odometry, dtype=float)
    if start is None:
        mcl.start_uniform()
    else:
        mcl.start_at(start, np.diag([0.1, 0.1, 0.05]) ** 2 if start_cov is None else start_cov)
    poses, covs = np.empty((n, 3)), np.zeros((n, 3, 3))
    count = np.zeros(n, int)
    conv = np.zeros(n, bool)
    show = localizer.cfg.progress if progress is None else progress
    it = range(n)
    if show:
        from tqdm import tqdm
        it = tqdm(it, desc="graph localization", unit="scan", file=sys.stderr, mininterval=1.0)
    first, restarts, snaps = None, 0, {}
    test = RestartTest(localizer.cfg.restart_m, localizer.cfg.restart_error)
    for i in it:
        s = scans[i]
        count[i] = mcl.particles.shape[0]
        est, covs[i] = mcl.step(odometry[i - 1] if i else None, odometry[i], s.ranges, s.angles)
        conv[i] = mcl.converged(covs[i])
        if first is None:
            poses[i] = est
            if conv[i] and mcl.updates > 0:
                first = i
                localizer.start(i, est, covs[i], odometry[i], s.ranges, s.angles)
        else:
            poses[i] = localizer.step(odometry[i], s.ranges, s.angles, guess=est if conv[i] else None)
            if not (conv[i] and np.hypot(*(poses[i, :2] - est[:2])) > localizer.cfg.restart_m):
                test.reset()
            elif test.step(localizer, est, poses[i], odometry[i], s):
                restarts += 1
                poses[i] = localizer.start(i, est, covs[i], odometry[i], s.ranges, s.angles)
        if i in snapshots:
            snaps[i] = mcl.particles.copy()
    for k, p in localizer.estimates.items():      # smoothed: the last estimate of each pose
        poses[k] = p
    return LocalizationResult([s.stamp for s in scans], poses, covs, count, conv,
                              time.perf_counter() - t0, snaps,
                              {"updates": mcl.updates, "injected": mcl.injected,
                               "graph_from_scan": first, "graph_restarts": restarts,
                               "graph_searches": localizer.searches})


def _usable(localizer: GraphLocalizer, ranges: np.ndarray) -> bool:
    """At least 10 beams of the scan carry an end point."""
    return int(((ranges < localizer.range_max) & (ranges > localizer.min_range)).sum()) >= 10


__all__ = ["GraphConfig", "GraphLocalizer", "RestartTest", "odometry_covariance", "run_graph"]
