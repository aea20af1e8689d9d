"""Front end of the 2D laser pipeline: scan-to-local-map matching with an honest covariance.

A match maximises the tempered end-point likelihood (Thrun et al. table 6.3, ``factors.scan``)
of the scan against the likelihood field of the last keyframes. Its covariance is the inverse
Gauss-Newton Hessian of that tempered negative log-likelihood, Sigma = (J^T J)^-1: in a
corridor the beams constrain the pose across the corridor, not along it, J^T J is nearly
singular along it, and Sigma says so (tests/test_laser2d.py, simulated corridor). The edge
noise adds a floor (``slam.posegraph.edge_noise``). That tempered covariance weighs the graph's
factors against each other (matches, odometry, closures share alpha) and, for now, also drives
the propagated uncertainty of the loop search. What the error of a match is, is
``sandwich_covariance`` (recorded for every scan, ``FrontEndChain``): the cluster-robust
sandwich of the untempered NLL, never below the model's covariance. Measured against the
Kümmerle relations (``slam.relations_nees``, benchmarks/laser2d_nees.py): on FR079 its NEES is
chi-square(3)-like, on Intel 2-3x too wide (the floor), the tempered one 5-10x too wide on both;
on fr-clinic it is too narrow where moving objects drag the match along a corridor (a bias no
beam covariance sees), so the loop search keeps the tempered one (BENCHMARKS.md). Next to each match edge the graph holds the
odometry increment with a noise learned from the log (``OdometryNoise``, EM): where the match
is weak, the odometry carries the step. Every scan keeps its own beam angles,
count and maximum range (ROBOTLASER1 logs change them from line to line): nothing here
stacks scans into one array. A match that
even the recovery search leaves with fewer than ``recover_below`` of its beams agreeing with the map
is degenerate and the scan takes the odometry's prediction (``FrontEndConfig.degenerate_odometry``, on:
fr-clinic's near-object turn at scan 5101 goes, BENCHMARKS.md "A view filled by a near object"). At every keyframe candidate
(``FrontEndConfig.recover_keyframes``, on: BENCHMARKS.md "Eight draws per log") the recovery search runs whatever LM's inlier fraction, and
the lower negative log posterior of LM's optimum and the search's is kept: the scans that enter the
graph do not depend on which side of ``recover_below`` a wrong LM optimum ends.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from factors.detection import wrap_angle
from factors.fields import DistanceField
from factors.noise import GaussianUniform
from factors.scan import EndPointResidual, ScanToMap, ScoreGrid, correlative_search, refine, scan_points
from slam.datasets.carmen import LaserScan
from slam.se2 import compose, expmap, logmap, relative_pose



def k_sigma_gate(k_sigma: float, dof: int = 3) -> float:
    """chi-square(dof) quantile at the probability of +-k_sigma of a Gaussian (3: 14.16 for dof 3)."""
    return float(chi2.ppf(math.erf(k_sigma / math.sqrt(2.0)), dof))


_GATE_3SIGMA = k_sigma_gate(3.0)   # chi-square(3) at the 3-sigma probability


@dataclass
class FrontEndConfig:
    kf_distance: float = 0.25         # new keyframe after this translation (m) ...
    kf_angle: float = 0.25            # ... or this rotation (rad)
    resolution: float = 0.025         # likelihood-field cell (m)
    sigma: float = 0.05               # end-point hit sigma (m)
    z_hit: float = 0.9
    max_dist: float = 0.5             # distance field clamp (m)
    usable_range: float = 20.0        # beams beyond this are ignored (m)
    beams: int = 361                  # at most this many beams per scan are matched (every k-th)
    alpha: float = 0.1                # tempering of the beam product for the covariances
    info_beams: int = 180             # a match's information is capped at that of this many beams
    local_keyframes: int = 12         # local map = last N keyframes, cropped to local_radius
    recover_below: float = 0.5        # inlier fraction below which a correlative search re-matches
    degenerate_odometry: bool = True  # a match still below it after that search is degenerate: the
                                      # scan goes on from the odometry's prediction, no match edge
                                      # information (``LocalMap.match``; on since issue 9's 8 draws:
                                      # fr-clinic median 0.284 -> 0.153, no degenerate scan on Intel,
                                      # FR079, MIT CSAIL, FR101, BENCHMARKS.md "A view filled by a near object")
    recover_keyframes: bool = True    # the recovery search also at every keyframe candidate (the
                                      # prediction or LM's pose moved ``kf_distance`` / ``kf_angle``
                                      # from the last keyframe), whatever LM's inlier fraction: the
                                      # best posterior of LM and the search is kept (``LocalMap.match``;
                                      # BENCHMARKS.md "A recovery trigger without a cliff"; on since issue 9's
                                      # 8-draw measurement, "Eight draws per log": MIT CSAIL median 0.071 -> 0.041)
    recover_gate: bool = True         # a keyframe candidate's search replaces LM's optimum only if its
                                      # posterior is higher by the chi-square(3) 3-sigma gate (2 x gap >
                                      # 14.16, ``k_sigma_gate``; without it fr-clinic's as-logged run 0.30)
    recover_window_xy: float = 0.3    # (m, half width)
    recover_window_th: float = 0.4    # (rad, half width)
    surface_incidence: float = 0.1745 # end points of one surface up to this grazing angle (rad,
                                      # 10 deg, Borges & Aldon 2004): the sandwich's beam clusters
    footprint_map: bool = True        # the local map holds each keyframe end point as the strip of
                                      # surface its beam's footprint covers (``footprint_points``), not
                                      # as a point (off: the corridor proxy's front end 1.4-4.9 % short,
                                      # BENCHMARKS.md "Simulated ring corridors")
    floor: tuple[float, float, float] = (0.01, 0.01, 0.005)   # edge sigma floor (m, m, rad)
    odometry_factors: bool = True     # odometry increments in the graph, noise learned by EM
    odometry_long_run: bool = False   # the odometry factor's variance = the residuals' long-run variance
                                      # (``long_run_ratio``), not the per-step one, which holds the match's error too
                                      # (on: Intel 0.0249 -> 0.0195 m, score 0.048 -> 0.030, FR079 0.0347 -> 0.0343 m,
                                      # score 0.054 -> 0.046, MIT CSAIL / FR101 equal, but fr-clinic median of 3 draws 0.153 -> 0.191 and
                                      # 2 of the proxy's 8 seeds with false closures again (0 off); BENCHMARKS.md)
    odometry_calibration: bool = True # odometry's systematic error (scale, heading drift per metre and per
                                      # radian turned) learned with its noise and removed from the
                                      # increments (``OdometryNoise.calibrate``)

    @property
    def local_radius(self) -> float:
        """Crop radius of the local map around the keyframe it is built at (m): usable range +
        keyframe distance + field clamp. Every end point of a scan matched against the map lies
        within ``usable_range`` of a robot at most ``kf_distance`` from that keyframe, and map
        points farther than ``max_dist`` from an end point do not change its likelihood: the crop
        changes no match. A smaller crop (it was 12 m) turns the beams beyond it into outliers
        (big halls, long corridors, fr-clinic: most beams, so the match looks poor and the
        recovery search runs) and pulls the end points near its edge towards the robot."""
        return self.usable_range + self.kf_distance + self.max_dist


@dataclass
class FrontEndChain:
    """What the front end claims about its own errors (read by ``slam.relations_nees``)."""
    scan_kf: np.ndarray          # (N,) keyframe each scan is attached to
    scan_rel: np.ndarray         # (N, 3) scan pose in that keyframe's frame
    scan_cov: np.ndarray         # (N, 3, 3) graph (tempered) covariance of each scan's match, NaN: none
    scan_honest: np.ndarray      # (N, 3, 3) sandwich covariance of each scan's match, NaN: none
    step_cov: np.ndarray         # (K-1, 3, 3) keyframe step k-1 -> k, graph's (match + odometry factor)
    step_honest: np.ndarray      # (K-1, 3, 3) ... sandwich match covariance + untempered odometry noise
    odometry_steps: np.ndarray   # (K-1,) bool: the step carries an odometry factor (weak match)
    floor: np.ndarray            # (3,) edge sigma floor (m, m, rad), in every step covariance


def transform(pose: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Points (n, 2) of a frame at ``pose`` in the world: pose (+) p (slam.se2.compose)."""
    if pts.shape[0] == 0:
        return np.zeros((0, 2))
    return compose(np.broadcast_to(pose, (pts.shape[0], 3)), np.c_[pts, np.zeros(pts.shape[0])])[:, :2]


def scan_end_points(scan: LaserScan, cfg: FrontEndConfig, dense: bool = False) -> np.ndarray:
    """Robot-frame end points of one scan (its own angles / beam count / max range), every
    k-th beam so that about ``cfg.beams`` remain (all of them if ``dense``). Readings within
    3 hit sigmas of the sensor's maximum range are no-returns blurred by the range noise (the
    beam model's max-range mass, Thrun et al. eq. 6.6, seen through its hit noise), not walls."""
    sub = 1 if dense else max(1, scan.ranges.size // cfg.beams)
    rmax = min(scan.max_range - 3.0 * cfg.sigma, cfg.usable_range)
    return scan_points(scan.ranges, scan.angles, max_range=rmax,
                       min_range=0.05, subsample=sub)


def surface_runs(pts: np.ndarray, cfg: FrontEndConfig) -> np.ndarray:
    """(n,) label of the surface each end point lies on (``pts`` in beam order, sensor frame):
    neighbours are on one surface when closer than the adaptive breakpoint distance of Borges &
    Aldon (2004), r dphi / sin(lambda - dphi) + 3 sigma, lambda = ``cfg.surface_incidence`` (the
    most grazing incidence still taken as one surface)."""
    if pts.shape[0] < 2:
        return np.zeros(pts.shape[0], int)
    r = np.hypot(pts[:, 0], pts[:, 1])
    dphi = np.abs(wrap_angle(np.diff(np.arctan2(pts[:, 1], pts[:, 0]))))
    lam = cfg.surface_incidence
    gap = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    limit = np.minimum(r[:-1], r[1:]) * np.sin(dphi) / np.sin(np.maximum(lam - dphi, 1e-6)) + 3.0 * cfg.sigma
    joined = (gap < limit) & (dphi < lam)
    return np.r_[0, np.cumsum(~joined)]


def beam_width(scan: LaserScan) -> float:
    """Angle between neighbouring beams (rad): the log's own resolution, else the median spacing."""
    if np.isfinite(scan.angular_resolution) and scan.angular_resolution > 0:
        return float(scan.angular_resolution)
    return float(np.median(np.abs(np.diff(scan.angles)))) if scan.angles.size > 1 else 0.0


def end_point_sigmas(r: np.ndarray, cos_inc: np.ndarray, dphi: float, sigma_hit: float):
    """Standard deviations (along the ray, across it) of end points at ranges r whose beams
    meet the surface at incidence cos_inc = cos(a): footprint w = r dphi, depth spread w tan(a)
    uniform, sigma_along^2 = sigma_hit^2 + (w tan a)^2 / 12, sigma_across = w / sqrt(12)."""
    w = r * dphi
    tan_inc = np.sqrt(np.maximum(1.0 - cos_inc ** 2, 0.0)) / np.maximum(cos_inc, 1e-9)
    along = np.sqrt(sigma_hit ** 2 + (w * np.minimum(tan_inc, 1e9)) ** 2 / 12.0)
    return along, w / np.sqrt(12.0)


def footprint_points(pts: np.ndarray, dphi: float, cfg: FrontEndConfig) -> np.ndarray:
    """End points (n, 2, beam order, sensor frame) each with the strip of surface its beam's
    footprint covers, sampled at ``cfg.resolution``: a beam dphi wide meets a surface at incidence
    a over r dphi / cos(a), so its end point stands for a strip of that length along the surface,
    centred on it (at grazing incidence neighbouring end points lie that far apart: the strips
    tile the wall). The surface's direction is the segment to a neighbour whose own next end
    point continues it in a line (within 3 ``cfg.sigma``, the hit sigma's convention): an end
    point with no such run on either side (clutter, a lone return) stays a point; a strip reaches
    at most the neighbour it was drawn towards. Without the strips the likelihood field of a
    point map dips at each sample of a far wall and rises between them; a scan ahead of the map's
    keyframes finds its end points' nearest samples behind it, and the last sample of each wall
    is the end of the wall for the field: matches are pulled back, a corridor comes out short
    (BENCHMARKS.md "Simulated ring corridors", Finding 1)."""
    n = pts.shape[0]
    if n < 3:
        return pts
    d = np.diff(pts, axis=0)
    gap = np.hypot(d[:, 0], d[:, 1])

    def off_line(a, b, c):          # distance of c from the line through a and b
        ab = b - a
        L = np.hypot(ab[:, 0], ab[:, 1])
        return np.abs(ab[:, 0] * (c[:, 1] - a[:, 1]) - ab[:, 1] * (c[:, 0] - a[:, 0])) / np.maximum(L, 1e-12)

    tol = 3.0 * cfg.sigma
    idx = np.arange(n)
    # run towards the previous point: i-3 .. i in a line (i-2, i-1, i and i-3, i-2, i-1); towards
    # the next: i .. i+3
    back3 = np.r_[False, False, off_line(pts[:-2], pts[1:-1], pts[2:]) < tol]
    fwd3 = np.r_[off_line(pts[2:], pts[1:-1], pts[:-2]) < tol, False, False]
    back_ok = back3 & np.r_[False, back3[:-1]]
    fwd_ok = fwd3 & np.r_[fwd3[1:], False]
    back_gap = np.r_[np.inf, gap]
    fwd_gap = np.r_[gap, np.inf]
    use_fwd = fwd_ok & (~back_ok | (fwd_gap <= back_gap))
    use_back = back_ok & ~use_fwd
    nb = np.where(use_fwd, np.minimum(idx + 1, n - 1), np.maximum(idx - 1, 0))
    reach = np.where(use_fwd, fwd_gap, np.where(use_back, back_gap, 0.0))
    t = pts[nb] - pts
    tn = np.maximum(np.hypot(t[:, 0], t[:, 1]), 1e-12)
    r = np.hypot(pts[:, 0], pts[:, 1])
    cos_a = np.clip(np.abs(pts[:, 0] * t[:, 1] - pts[:, 1] * t[:, 0]) / np.maximum(r * tn, 1e-12), 1e-6, 1.0)
    half = np.minimum(0.5 * r * dphi / cos_a, reach)
    m = np.floor(half / cfg.resolution).astype(np.int64)
    total = int(2 * m.sum())
    if total == 0:
        return pts
    i = np.repeat(idx, 2 * m)
    k = np.arange(total) - np.repeat(np.cumsum(2 * m) - 2 * m, 2 * m)
    step = (k - m[i] + (k >= m[i])) * cfg.resolution          # -m .. -1, 1 .. m cells
    u = t / tn[:, None]
    return np.concatenate([pts, pts[i] + step[:, None] * u[i]])


def moved_enough(pose: np.ndarray, last: np.ndarray | None, cfg: FrontEndConfig) -> bool:
    return last is None or bool(np.hypot(*(pose[:2] - last[:2])) > cfg.kf_distance
                                or abs(wrap_angle(pose[2] - last[2])) > cfg.kf_angle)


class LocalMap:
    """Likelihood field of the last keyframes around the robot; ``match`` registers a scan to it."""

    def __init__(self, cfg: FrontEndConfig) -> None:
        self.cfg = cfg
        self.residual = EndPointResidual.make(cfg.sigma, cfg.z_hit, cfg.max_dist, 1e3, cfg.alpha)
        self.coarse = EndPointResidual.make(0.12, cfg.z_hit, cfg.max_dist, 1e3, 1.0)
        self.field: DistanceField | None = None
        self._grid: ScoreGrid | None = None
        self.stats = {"match_s": 0.0, "local_map_s": 0.0, "recoveries": 0, "degenerate": 0}

    @property
    def ready(self) -> bool:
        return self.field is not None

    def rebuild(self, kf_poses: list[np.ndarray], kf_points: list[np.ndarray], around: np.ndarray,
                kf_surface: list[np.ndarray] | None = None) -> None:
        """Likelihood field of the last ``local_keyframes`` keyframes' end points, cropped to
        ``local_radius`` around ``around``; with ``kf_surface`` (their strips, ``footprint_points``)
        the match's field is that of the strips, and the end points' own field stays for the
        degenerate test (``point_field``)."""
        t0 = time.perf_counter()
        self.point_field = self._field(kf_poses, kf_points, around)
        self.field = self.point_field if kf_surface is None else self._field(kf_poses, kf_surface, around)
        self._grid = None
        self.stats["local_map_s"] += time.perf_counter() - t0

    def _field(self, kf_poses: list[np.ndarray], kf_points: list[np.ndarray], around: np.ndarray) -> DistanceField:
        c = self.cfg
        k0 = max(0, len(kf_poses) - c.local_keyframes)
        pts = np.concatenate([transform(pose, p) for pose, p in zip(kf_poses[k0:], kf_points[k0:])])
        near = np.hypot(pts[:, 0] - around[0], pts[:, 1] - around[1]) < c.local_radius
        if near.sum() >= 10:
            pts = pts[near]
        return DistanceField.from_points(pts, c.resolution, margin=c.max_dist, max_dist=c.max_dist)

    def agreement(self, pts: np.ndarray, pose: np.ndarray) -> float:
        """Mean inlier responsibility of end points ``pts`` at ``pose`` against the keyframes' end
        points themselves (``point_field``): what the map observed, not the strips drawn between."""
        d, _ = self.point_field.interpolate(transform(pose, pts), check=False)
        return float(self.residual.model.logpdf_and_grad(d)[2].mean())

    def info_scale(self, n_points: int) -> float:
        """Covariance inflation n / info_beams (>= 1): the information of one match is capped at
        that of ``info_beams`` beams, since neighbouring beams of a dense scan are correlated."""
        return max(1.0, n_points / self.cfg.info_beams)

    def core(self, pts: np.ndarray) -> ScanToMap:
        """The scan-to-map core of end points ``pts`` against the local map."""
        return ScanToMap(self.field, pts, self.residual)

    def honest_covariance(self, pts: np.ndarray, pose: np.ndarray) -> np.ndarray:
        """Sandwich covariance of the match at ``pose`` (see ``sandwich_covariance``): what the
        pose error of this match is, for the propagated uncertainty (loop search, gates)."""
        return sandwich_covariance(self.core(pts), pose, surface_runs(pts, self.cfg))

    def match(self, pts: np.ndarray, guess: np.ndarray, prior: GaussianUniform | None = None,
              last_kf: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """(pose, covariance): LM on the tempered NLL from ``guess``; a correlative search around
        it when the match is poor (fast turn, slip). Covariance = (J^T J)^-1 * info_scale.

        Degenerate match (``degenerate_odometry``): when even the best pose of that search has
        fewer than ``recover_below`` of the beams agreeing with the map (mean inlier
        responsibility), most beams hit something the map does not hold (a person or a door right
        in front of the laser, fr-clinic scan 5101: 17 % agree) and the few that agree fix no
        pose: the result is ``(guess, None)``, the odometry's step, with no match information.

        ``prior``: noise of the odometry step (``OdometryNoise.model``). The recovery search then
        keeps the candidate of highest posterior, NLL(x) - log p_odo(Logmap(guess^-1 (+) x)), not
        of highest likelihood alone: where the scan likelihood is flat or multi-modal (corridor,
        sparse beams) an ML search picks a wrong optimum; with the odometry's Gaussian-uniform
        noise a slip far outside its Gaussian costs only the uniform part.

        ``recover_keyframes``: the search runs at every keyframe candidate too (``last_kf``: the
        last keyframe's pose; ``should_search``), so the scans that enter the graph take the
        posterior optimum over the search window whatever LM's inlier fraction: no threshold on
        it decides whether a wrong LM optimum is kept there (MIT CSAIL scan 1156: 0.498 / 0.518)."""
        t0 = time.perf_counter()
        core = self.core(pts)
        m = refine(core, guess, iterations=15)
        if m.inlier_fraction < self.cfg.recover_below:
            m = self._recover(core, pts, guess, m, prior)
        elif self.should_search(m, guess, last_kf, prior):
            m = self._recover(core, pts, guess, m, prior, skip_basin=True)
        self.stats["match_s"] += time.perf_counter() - t0
        if self.cfg.degenerate_odometry and min(m.inlier_fraction, self.agreement(pts, m.pose)) < self.cfg.recover_below:
            # on the strips a near object's smooth curve finds a wall to lie along (tests/test_near_object.py)
            self.stats["degenerate"] += 1
            return guess.copy(), None
        return m.pose, m.covariance * self.info_scale(pts.shape[0])

    def should_search(self, m, guess: np.ndarray, last_kf: np.ndarray | None,
                      prior: GaussianUniform | None) -> bool:
        """The recovery search runs although LM's match ``m`` is not poor (``recover_keyframes``):
        the scan is a keyframe candidate, its prediction ``guess`` or LM's pose moved enough from
        ``last_kf`` (``moved_enough``), and the odometry noise ``prior`` is known. Without it the
        search maximises the scan likelihood alone, and along a corridor that slides by the window
        for a nat or two (tests/test_recovery_trigger.py; the simulated room 1.2 m off after 50 scans)."""
        c = self.cfg
        return c.recover_keyframes and last_kf is not None and prior is not None and (
            moved_enough(guess, last_kf, c) or moved_enough(m.pose, last_kf, c))

    def _recover(self, core: ScanToMap, pts: np.ndarray, guess: np.ndarray, m,
                 prior: GaussianUniform | None = None, skip_basin: bool = False):
        """Correlative search (coarse model, +-``recover_window_xy``, +-``recover_window_th``)
        around ``guess``; its top lattice poses refined by LM, the lowest negative log posterior
        of those and of LM's ``m`` kept. ``skip_basin`` (the keyframe candidates' searches): a
        lattice pose within one lattice step of ``m`` lies in LM's own basin and is not refined."""
        c = self.cfg

        def cost(r) -> float:   # negative log posterior (up to a constant)
            if prior is None:
                return r.nll
            return r.nll - float(prior.logpdf(logmap(relative_pose(guess, r.pose))[0][None])[0])

        self.stats["recoveries"] += 1
        step_xy, step_th = 2 * c.resolution, 0.01     # the lattice's steps (m, rad)
        if self._grid is None:
            pad = int(np.ceil(c.recover_window_xy / c.resolution)) + 2
            self._grid = ScoreGrid(self.field, self.coarse.model, pad=pad)
        cands, _ = correlative_search(self._grid, pts[:: max(1, pts.shape[0] // 60)], guess,
                                      window_xy=c.recover_window_xy, window_th=c.recover_window_th,
                                      step_th=step_th, step_cells=2, top=3)
        best = cost(m)
        margin = 0.5 * _GATE_3SIGMA if skip_basin and c.recover_gate else 0.0   # nats (recover_gate)
        for cand in cands:
            if (skip_basin and np.hypot(*(cand[:2] - m.pose[:2])) <= step_xy
                    and abs(wrap_angle(cand[2] - m.pose[2])) <= step_th):
                continue                       # LM's own optimum: same basin
            m2 = refine(core, cand, iterations=20)
            c2 = cost(m2)
            if c2 < best - margin:
                m, best = m2, c2
        return m


def sandwich_covariance(core: ScanToMap, pose: np.ndarray, clusters: np.ndarray) -> np.ndarray:
    """Covariance of the M-estimate of a scan match, robust to errors shared by the beams of one
    surface (the cluster-robust "sandwich", Liang & Zeger 1986): Sigma_s = H^-1 B H^-1 with
    H = J^T J (Gauss-Newton Hessian of the matched NLL), B = sum_c G_c G_c^T, G_c = sum over the
    beams i of surface c of g_i = J_i^T e_i (``clusters``: one label per beam, e.g.
    ``surface_runs``). Returned: max(Sigma_s, Sigma_m) in the Loewner order (along each
    generalised eigendirection the larger one), Sigma_m = (H / alpha)^-1 the model's covariance
    of the untempered beam product: the sandwich measures the actual scatter (larger than the
    model's where a wall or the map is off as a whole), the model's says what the geometry
    cannot fix (along a corridor every g_i is ~0 and Sigma_s alone would claim certainty).
    No tempering constant is left: H and B scale as alpha and alpha^2."""
    e, J = core.error_vector(pose)
    g = J * e[:, None]
    lab = np.asarray(clusters)
    if lab.shape != (e.size,):
        raise ValueError(f"clusters: expected one label per beam ({e.size}), got shape {lab.shape}")
    _, lab = np.unique(lab, return_inverse=True)
    G = np.zeros((lab.max() + 1 if lab.size else 0, 3))
    np.add.at(G, lab, g)
    H = J.T @ J
    Hi = np.linalg.inv(H + 1e-12 * (np.trace(H) + 1e-6) * np.eye(3))
    S = Hi @ (G.T @ G) @ Hi
    return loewner_max(core.residual.alpha * Hi, 0.5 * (S + S.T))


def loewner_max(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """The larger of two covariances along each generalised eigendirection: with A = L L^T and
    L^-1 B L^-T = V diag(w) V^T, returns L V diag(max(w, 1)) V^T L^T (>= A and >= B)."""
    A = 0.5 * (A + A.T)
    L = np.linalg.cholesky(A)
    Li = np.linalg.inv(L)
    w, V = np.linalg.eigh(Li @ B @ Li.T)
    M = L @ V
    out = (M * np.maximum(w, 1.0)) @ M.T
    return 0.5 * (out + out.T)


class OdometryNoise:
    """Noise of the odometry increment between consecutive keyframes, learned from the log.

    Residual of keyframe step k: r_k = Logmap(odo_k^-1 (+) match_k) (the matched increment seen
    from the odometry's), kept where the match is well constrained (largest standard deviation
    below the median of all matches so far: a corridor match says nothing about the odometry
    along the corridor). Model: ``factors.noise.GaussianUniform`` with one sigma per tangent
    axis, fitted by EM; the uniform part (slip, bumps) has the density of a residual spread over
    the recovery search window. The residual holds the match's error as well as the odometry's; the
    match's part telescopes over consecutive steps (each match is against the map), the odometry's adds
    up, so the factor's variance is the residual series' long-run variance (``long_run_ratio`` x the
    fit's, ``odometry_long_run``; front end alone, FR079: 0.59, 0.77, 0.60 (x, y, heading); Intel
    0.67, 1.42 (sideways slip lasting several steps), 0.75).
    Then tempered by the scan model's ``alpha``, as the match edges are: sigma / sqrt(alpha). Refitted
    whenever the number of residuals doubles.

    Systematic error (``FrontEndConfig.odometry_calibration``): the residual's mean is a linear
    function of the increment, r = B (metres, radians turned) (a wheel-radius and a wheel-base
    error; Thrun et al. 2005, sec. 5.4), B fitted with the noise (EM of a regression mean: the
    inlier responsibilities weigh the least squares). ``calibrate`` removes it from the
    increments the front end predicts from and the graph's odometry factors hold: along a
    featureless corridor the odometry carries the step, and a 1-3 % scale error there is metres
    of error along a loop, beyond the window the bound sizes (proxy seed 3: 0.56 -> 0.045 m).
    """

    def __init__(self, cfg: FrontEndConfig, fit_after: int = 50) -> None:
        self.cfg = cfg
        self.fit_after = fit_after
        self.residuals: list[np.ndarray] = []
        self.increments: list[np.ndarray] = []   # the raw odometry increments of ``residuals``
        self.spread: list[float] = []
        self.match_var: list[np.ndarray] = []   # the match's variance per tangent axis
        self.bias_se = np.zeros((3, 2))          # ... its standard errors (generalised least squares)
        self.bias = np.zeros((3, 2))             # systematic error: r = bias @ (metres, radians turned)
        self.model: GaussianUniform | None = None     # the factor's noise (tempered)
        self.fitted: GaussianUniform | None = None    # the EM fit itself
        self.long_run = np.ones(3)               # long-run / per-step variance of the residuals (``long_run_ratio``)
        self._fitted_at = 0

    def add(self, odo_rel: np.ndarray, match_rel: np.ndarray, match_cov: np.ndarray | None) -> None:
        if match_cov is None:
            return
        self.residuals.append(logmap(relative_pose(odo_rel, match_rel))[0])
        self.increments.append(np.asarray(odo_rel, dtype=float).reshape(3))
        self.spread.append(float(np.sqrt(np.linalg.eigvalsh(0.5 * (match_cov + match_cov.T))[-1])))
        self.match_var.append(np.diag(match_cov).copy())

    def fit_if_due(self) -> bool:
        """(Re)fit when the number of residuals doubled since the last fit; True if refitted."""
        n = len(self.residuals)
        if n < self.fit_after or n < 2 * self._fitted_at:
            return False
        sp = np.array(self.spread)
        keep = sp <= np.median(sp)
        r_all, a_all = np.array(self.residuals), _systematic_terms(np.array(self.increments))
        c = self.cfg
        u = 1.0 / ((2 * c.recover_window_xy) ** 2 * 2 * c.recover_window_th)
        fit = GaussianUniform(np.maximum(r_all[keep].std(axis=0), 1e-4), 0.9, u, dim=3).fit(r_all[keep])
        if c.odometry_calibration:
            var = np.array(self.match_var)
            for _ in range(3):        # EM of a regression mean: weighted least squares, then the noise refit
                d = r_all - a_all @ self.bias.T
                g = fit.responsibilities(d)[0]
                # per axis, generalised least squares: a step whose match is weak along an axis (a
                # corridor) says nothing there about the odometry (its match follows the prediction)
                w = g[:, None] / (fit.sigma ** 2 + var)
                for i in range(3):
                    A = (a_all * w[:, i:i + 1]).T @ a_all
                    A += 1e-3 * np.trace(A) / 2 * np.eye(2) + 1e-12 * np.eye(2)   # a regressor never excited: B ~ 0
                    self.bias[i] = np.linalg.solve(A, (a_all * w[:, i:i + 1]).T @ r_all[:, i])
                    self.bias_se[i] = np.sqrt(np.diag(np.linalg.inv(A)))
                fit = fit.fit(r_all[keep] - a_all[keep] @ self.bias.T)
            # only what the data show: a coefficient within 3 standard errors of 0 is none (a bias fitted
            # to 50 steps of MIT CSAIL was 1.6 deg/m of heading, 0.7 standard errors: noise)
            weak = np.abs(self.bias) < 3.0 * self.bias_se
            if weak.any():
                self.bias[weak] = 0.0
                fit = fit.fit(r_all[keep] - a_all[keep] @ self.bias.T)
        # the residual is odometry error minus match error; over consecutive steps the match's part
        # telescopes (each match is against the map), the odometry's adds up: the long-run variance of
        # the residual series is the odometry's own (Newey-West), ``long_run`` = its ratio to the
        # per-step variance. Then the same tempering alpha as the scan likelihood (information x alpha)
        a = c.alpha
        self.fitted = fit
        if c.odometry_long_run:
            d = r_all - a_all @ self.bias.T
            self.long_run = long_run_ratio(np.where(fit.responsibilities(d)[0][:, None] > 0.5, d, 0.0))
        sigma = fit.sigma * np.sqrt(self.long_run)
        self.model = GaussianUniform(sigma / np.sqrt(a), fit.w_inlier, u * a ** 1.5 * float(np.prod(fit.sigma / sigma)), dim=3)
        self._fitted_at = n
        return True

    def calibrate(self, odo_rel: np.ndarray) -> np.ndarray:
        """Odometry increments (N, 3) with the learned systematic error removed (Thrun et al. 2005,
        sec. 5.4: systematic vs random motion error): odo (+) Exp(bias @ (metres, radians turned)),
        the mean of the residual r = Log(odo^-1 (+) match) as a function of the increment."""
        odo_rel = np.atleast_2d(np.asarray(odo_rel, dtype=float))
        if not self.bias.any():
            return odo_rel
        return compose(odo_rel, expmap(_systematic_terms(odo_rel) @ self.bias.T))


def _systematic_terms(odo_rel: np.ndarray) -> np.ndarray:
    """(N, 2) regressors of the odometry's systematic error: distance travelled (m) and signed
    heading change (rad) of each increment (a wheel-radius error scales the first, a wheel-base
    error the second)."""
    return np.c_[np.hypot(odo_rel[:, 0], odo_rel[:, 1]), wrap_angle(odo_rel[:, 2])]


def long_run_ratio(x: np.ndarray) -> np.ndarray:
    """Per column, the long-run variance of the series ``x`` (n, d) over its variance: gamma_0 + 2 sum_l
    (1 - l / (L + 1)) gamma_l, Bartlett weights, L = floor(4 (n / 100)^(2/9)) (Newey & West 1994), / gamma_0.
    Below 1 when consecutive values are negatively correlated (a match error that telescopes from step
    to step), above 1 when positively (slip or drift lasting several steps). Clipped to [0.05, 20]."""
    x = np.asarray(x, dtype=float)
    x = x - x.mean(axis=0)
    n = x.shape[0]
    L = int(4 * (n / 100.0) ** (2.0 / 9.0))
    g0 = (x * x).mean(axis=0)
    lrv = g0.copy()
    for lag in range(1, min(L, n - 1) + 1):
        lrv += 2 * (1 - lag / (L + 1)) * (x[lag:] * x[:-lag]).sum(axis=0) / n
    return np.clip(lrv / np.maximum(g0, 1e-300), 0.05, 20.0)
