"""Landmark SLAM: odometry + landmark measurements -> triangulated landmarks -> smoothing.

The pipeline (``LandmarkSLAM.run``), one line per step:
    1. anchor the first pose at the log's start pose; predict poses by composing odometry;
    2. walk the log in chunks of keyframes; a landmark's measurements wait in a queue until its
       geometry is good enough to triangulate it (factors/triangulate.py):
         range-only    trilateration from well-spread poses (GDOP * sigma_r below a bound),
         bearing-only  ray intersection once the baseline is large (GDOP * sigma_b below a bound),
         both from the SHORTEST recent stretch of readings with that geometry (dead reckoning
         drifts little over it, so the ranges are consistent along it),
         range-bearing inversion of the first sighting;
       then the landmark and all its queued measurements enter the graph;
    3. after each chunk, smooth: batch LM over the graph so far (warm start, ``frontend="lm"``) or
       one iSAM2 update (``frontend="isam2"``), both through slam/optimize.py;
    4. final batch LM over everything (skipped with ``incremental``: the iSAM2 estimate is the
       result); optional self-calibration: range offset/scale and odometry scale as graph
       variables, velocity-command delay by profile likelihood. "mixture-adaptive" instead: the
       walk does not smooth (its start is dead reckoning + the triangulated landmarks, the start a
       GTSAM user has), or with ``adaptive_walk`` (an option) smooths chunk by chunk with the fixed
       nominal mixture (the same GaussianUniform family, no other loss; later landmarks are then
       triangulated along the smoothed path), and ``slam.selftune.selftune`` solves from it: graduated start (each
       inlier component as wide as the residuals there), MAP-EM rounds each a warm LM, one
       GaussianUniform per component (bearing and range factors apart, so a reading's range and
       bearing are outliers independently). Then, along the self-tuned path (up to
       ``relocate_passes`` times): landmarks the walk left uninitialised are triangulated again,
       and every landmark is triangulated afresh from all its readings and moved when that
       raises its readings' likelihood (e.g. range-only's mirror images, which LM cannot leave);
       if any was added or moved, selftune again; likewise a stretch whose bearings are all
       outliers because the estimate winds its heading an extra turn there (a heading slip) is
       re-integrated from the odometry and kept when that raises the likelihood
       (``_unwind_headings``). The odometry scales (``calibrate``) are held
       at 1 until then and released for a last selftune (a graduated schedule: free scales
       open wrong basins from a drifted start). Every component's tuned
       sigma inflated by sqrt((1 + rho) / (1 - rho)) for the residuals' lag-1 autocorrelation rho
       along each landmark's readings (AR(1) errors: fewer independent readings than readings),
       re-solved. Then, with the tuned noise, the odometry heading rate by marginal likelihood
       over a grid (``heading_rates``) and the command-delay profile; last, the walk replayed
       along the solved path (every landmark re-initialised from its first readings) and LM from
       there, kept when that lowers the graph error (``_rewalk_landmarks``: a wrong joint basin
       of landmarks and path that no single-landmark relocation leaves); on velocity-command
       logs a last LM with the steps of zero commanded motion at rest (``_hold_standstills``);
    5. marginal covariances of the landmarks; a ``LandmarkResult`` with trajectory, landmarks,
       covariances, timings.

Range model (``range_model``): "distance" ||l - t|| (radio ranging: Plaza), or "depth" (a camera's
range read from an object's apparent size, MR.CLAM: pinhole projection gives the depth along the
optical axis, u . R^T (l - t); ``depth_range_factor``), with depth-line triangulation
(factors.triangulate.intersect_depths) in place of trilateration; mixture-adaptive only.

Range scale / offset (Plaza ranges read ~7 % long): EXTRA VARIABLES, s = (a, b) in one Point2,
with a CustomFactor on (pose, landmark, s) whose prediction is a + b ||l - t||
(``scaled_range_factor``), solved jointly with the map by the Python-driven LM of slam/optimize.py
(no Values copy per callback). Correcting the measurements between EM rounds (z' = (z - a)/b,
refitted each round) was tried first during development and converged much more slowly on Plaza 2
(coordinate descent between the scale and a map that bends to fit), the joint solve
gets b = 1.067 in its first round. Odometry from velocity commands (MR.CLAM) is calibrated the same
way (``calibrated_odometry_factor``: scales k_t, k_r and a curvature kappa per m driven as a
variable; bearing-only keeps k_t = 1, bearings carry no metric scale) and the command execution
delay is chosen by the lowest graph error over ``command_delays``.

Noise models (``noise``): gaussian, huber, cauchy (gtsam's, with factors.noise.robust_model's
documented constants: Huber 1.345, Cauchy 2.3849, Zhang 1997), mixture (Gaussian + uniform
outliers, factors.noise.GaussianUniform, fixed weight), mixture-adaptive (the same, EM-tuned).
All are gtsam.noiseModel.Robust wrappers of gtsam's built-in range / bearing / bearing-range
factors (mixture: loss = -log p + const, IRLS weight = inlier responsibility). The fixed
redescending mixture needs a start inside its basin: its walk runs ``frontend_noise`` (default
Cauchy); mixture-adaptive needs none (graduated start, step 4). Each landmark carries a weak prior
(``landmark_prior_sigma``, 100 m) at its triangulated start, keeping weakly observed directions
determinate for iSAM2.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field, replace

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

from factors.custom import SensorFactor, register
from factors.noise import GaussianUniform, robust_model
from factors.triangulate import (DegenerateGeometryError, intersect_depths, intersect_rays,
                                 invert_range_bearing, trilaterate, wrap_angle)
from slam.datasets.landmark_log import LandmarkLog
from slam.optimize import Incremental, optimize
from slam.se2 import compose_chain

SENSORS = ("range", "bearing", "range-bearing")
NOISES = ("gaussian", "huber", "cauchy", "mixture", "mixture-adaptive")


@dataclass
class MeasurementNoise:
    """Nominal measurement noise (the start of EM in mixture-adaptive)."""
    range_sigma: float = 0.5            # m
    bearing_sigma: float = 0.05         # rad
    inlier_weight: float = 0.95         # mixture: prior weight of the Gaussian component
    range_model: str = "distance"       # "depth": a camera's range is the depth along its optical axis
                                        # (``depth_range_factor``, depth-line triangulation; mixture-adaptive)


@dataclass
class OdometryModel:
    """Odometry noise and its self-calibration."""
    rate: tuple[float, float, float] = (0.05, 0.02, 0.003)  # sigma per sqrt(s) (x, y, theta)
    floor: tuple[float, float, float] = (1e-3, 1e-3, 1e-3)
    noise: str = "gaussian"             # gaussian | huber | cauchy (heavy-tailed odometry, e.g. commands)
    prior_sigmas: tuple[float, float, float] = (1e-3, 1e-3, 1e-3)  # on the first pose
    calibrate: bool = False             # batch: odometry scales and curvature (k_t, k_r, kappa) as a variable
    command_delays: tuple[float, ...] = ()  # velocity-command logs: profile the execution delay (s)
    heading_rates: tuple[float, ...] = ()   # mixture-adaptive: heading rates (rad/sqrt(s)) profiled by
                                            # marginal likelihood after EM (``_profile_heading_rate``)
    hold_standstills: bool = True       # velocity-command logs, mixture-adaptive: a last solve with the
                                        # steps of zero commanded motion at rest (``_hold_standstills``)


@dataclass
class Initialisation:
    """When a queued landmark is triangulated (factors/triangulate.py)."""
    min_obs: int = 8                    # measurements before a range-/bearing-only triangulation
    max_std: float = 1.0                # accept when GDOP * sigma <= this (m)
    min_spread: float = 0.15            # smallest/largest singular value of the pose cloud (range-only)
    window: int = 400                   # newest queued measurements used to triangulate
    shortest_stretch: bool = True       # range/bearing-only: the shortest recent stretch with good geometry
    retriangulate: bool = True          # mixture-adaptive: landmarks left uninitialised by the walk are
                                        # triangulated again along the self-tuned path, then selftune again
    relocate_passes: int = 3            # mixture-adaptive: rounds of (re-triangulate, relocate, selftune)
    landmark_prior_sigma: float = 100.0  # m, weak prior at each landmark's triangulated start


@dataclass
class Smoothing:
    """The walk's smoothing and the final batch."""
    frontend: str = "lm"                # initialisation pass: growing batch "lm" or "isam2"
    frontend_noise: str | None = None   # noise of that pass (None: the chosen one; mixture -> cauchy)
    chunk: int = 1000                   # keyframes per smoothing update
    chunk_iterations: int = 4           # LM iterations per batch stage
    final_iterations: int = 100
    adaptive_walk: bool = False         # mixture-adaptive: smooth the walk with the nominal mixture


@dataclass
class SelfTuning:
    """mixture-adaptive: slam.selftune rounds."""
    rounds: int = 8
    range_scale: bool = True            # fit z = a + b d (the scale / offset as a graph variable)
    correlation_passes: int = 3         # (rho at the estimate, inflate, re-solve) rounds of
                                        # ``_decorrelate``, every sensor; 0: readings taken as independent


# flat names (LandmarkConfig.of, suggested_config overrides) -> (group, field)
_FLAT = {"range_sigma": ("measurement", "range_sigma"), "bearing_sigma": ("measurement", "bearing_sigma"),
         "inlier_weight": ("measurement", "inlier_weight"), "range_model": ("measurement", "range_model"),
         "odometry_rate": ("odometry", "rate"), "odometry_floor": ("odometry", "floor"),
         "odometry_noise": ("odometry", "noise"), "prior_sigmas": ("odometry", "prior_sigmas"),
         "calibrate_odometry": ("odometry", "calibrate"), "command_delays": ("odometry", "command_delays"),
         "heading_rates": ("odometry", "heading_rates"), "hold_standstills": ("odometry", "hold_standstills"),
         "init_min_obs": ("init", "min_obs"), "init_max_std": ("init", "max_std"),
         "init_min_spread": ("init", "min_spread"), "init_window": ("init", "window"),
         "landmark_prior_sigma": ("init", "landmark_prior_sigma"),
         "init_shortest_stretch": ("init", "shortest_stretch"), "init_retriangulate": ("init", "retriangulate"),
         "init_relocate_passes": ("init", "relocate_passes"),
         "frontend": ("smoothing", "frontend"), "frontend_noise": ("smoothing", "frontend_noise"),
         "chunk": ("smoothing", "chunk"), "chunk_iterations": ("smoothing", "chunk_iterations"),
         "final_iterations": ("smoothing", "final_iterations"),
         "adaptive_walk": ("smoothing", "adaptive_walk"),
         "em_rounds": ("em", "rounds"), "estimate_range_scale": ("em", "range_scale"),
         "correlation_passes": ("em", "correlation_passes")}


@dataclass
class LandmarkConfig:
    """Settings of the pipeline: what to run, and one small group per step."""
    sensor: str = "range"
    noise: str = "mixture-adaptive"
    incremental: bool = False
    marginals: bool = True
    progress: bool = False
    measurement: MeasurementNoise = field(default_factory=MeasurementNoise)
    odometry: OdometryModel = field(default_factory=OdometryModel)
    init: Initialisation = field(default_factory=Initialisation)
    smoothing: Smoothing = field(default_factory=Smoothing)
    em: SelfTuning = field(default_factory=SelfTuning)

    @classmethod
    def of(cls, **flat) -> "LandmarkConfig":
        """A config from flat names (sensor, noise, ..., range_sigma, odometry_rate, chunk, em_rounds, ...)."""
        cfg = cls()
        for k, v in flat.items():
            if k in _FLAT:
                g, f = _FLAT[k]
                setattr(getattr(cfg, g), f, v)
            elif k in ("sensor", "noise", "incremental", "marginals", "progress"):
                setattr(cfg, k, v)
            else:
                raise TypeError(f"LandmarkConfig: unknown setting {k!r}")
        return cfg

    def check(self) -> "LandmarkConfig":
        if self.sensor not in SENSORS:
            raise ValueError(f"sensor: expected one of {SENSORS}, got {self.sensor!r}")
        if self.noise not in NOISES:
            raise ValueError(f"noise: expected one of {NOISES}, got {self.noise!r}")
        m = self.measurement
        for nm, v in (("range_sigma", m.range_sigma), ("bearing_sigma", m.bearing_sigma),
                      ("init_max_std", self.init.max_std)):
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"{nm}: must be > 0, got {v}")
        if m.range_model not in ("distance", "depth"):
            raise ValueError(f"range_model: expected 'distance' or 'depth', got {m.range_model!r}")
        if not 0 < m.inlier_weight <= 1:
            raise ValueError(f"inlier_weight: must be in (0, 1], got {m.inlier_weight}")
        if self.odometry.noise not in ("gaussian", "huber", "cauchy"):
            raise ValueError(f"odometry_noise: expected gaussian, huber or cauchy, got {self.odometry.noise!r}")
        sm = self.smoothing
        if sm.frontend_noise is not None and sm.frontend_noise not in NOISES[:4]:
            raise ValueError(f"frontend_noise: expected one of {NOISES[:4]}, got {sm.frontend_noise!r}")
        if sm.frontend not in ("lm", "isam2"):
            raise ValueError(f"frontend: expected 'lm' or 'isam2', got {sm.frontend!r}")
        if sm.chunk < 1:
            raise ValueError(f"chunk: must be >= 1, got {sm.chunk}")
        return self


@dataclass
class NoiseParams:
    """Measurement-noise state (tuned by EM in mixture-adaptive)."""
    range_sigma: float
    bearing_sigma: float
    inlier_weight: float
    range_offset: float = 0.0   # a in z = a + b d
    range_scale: float = 1.0    # b
    odometry_rate: np.ndarray = field(default_factory=lambda: np.array([0.05, 0.02, 0.003]))
    odometry_scale: tuple[float, float, float] = (1.0, 1.0, 0.0)  # (k_t, k_r, kappa) calibration
    command_delay: float | None = None  # profiled execution delay of velocity commands (s)


@dataclass
class LandmarkResult:
    """Output of the pipeline."""
    times: np.ndarray                   # (N,) keyframe times
    poses: np.ndarray                   # (N, 3) x, y, theta
    landmarks: dict[int, np.ndarray]    # id -> (2,)
    covariances: dict[int, np.ndarray]  # id -> (2, 2) marginal covariance
    noise: NoiseParams
    iterations: int
    final_error: float
    seconds: float
    timings: dict[str, float]
    factors: int
    uninitialised: list[int]
    history: list[dict] = field(default_factory=list)
    undetermined: list[int] = field(default_factory=list)  # no usable marginal covariance (the graph
                                                            # does not determine them; see slam.optimize)


# ----------------------------------------------------------------------------- noise models
def _measurement_noise(cfg: LandmarkConfig, p: NoiseParams, range_span: float, raw_units: bool = False,
                       noise: str | None = None):
    """The noise model of one measurement under ``cfg.noise`` and the current parameters
    (range sigma in corrected units sigma / b, or in the raw units of the scaled factor)."""
    b = 1.0 if raw_units else p.range_scale
    if cfg.sensor == "range":
        sig = np.array([p.range_sigma / b])
        dens = 1.0 / range_span
    elif cfg.sensor == "bearing":
        sig = np.array([p.bearing_sigma])
        dens = 1.0 / (2 * np.pi)
    else:
        sig = np.array([p.bearing_sigma, p.range_sigma / b])
        dens = 1.0 / (2 * np.pi * range_span)
    kind = cfg.noise if noise is None else noise
    if kind in ("gaussian", "huber", "cauchy"):
        return robust_model(kind, sig)  # gtsam's losses, one set of documented constants
    # Gaussian + uniform outliers (factors.noise): loss = -log p + const, weight = gamma_inlier
    return GaussianUniform(sig, p.inlier_weight, dens).model()


# ------------------------------------------------- range scale/offset factor (private to this module)
RELOCATE_GAIN = 0.5 * 13.8155  # nats: half the chi-square 99.9 % quantile of 2 dof (scipy.stats.chi2.ppf(0.999, 2))
SCALE_KEY = gtsam.symbol("s", 0)  # Point2 (a, b): measured range = a + b * true range


def scaled_range_factor(pose_key: int, point_key: int, z: float, model, bearing: float | None = None,
                        scale_key: int = SCALE_KEY) -> SensorFactor:
    """Range (or bearing + range) with an unknown offset a and scale b: h = a + b ||l - t||.

    Residual (range) r = a + b d - z, d = ||q||, q = R^T (l - t); Jacobians in gtsam's Pose2
    tangent (t' = t + R dt, theta' = theta + dtheta): dd/d(dt) = -q^T / d, dd/dl = q^T R^T / d,
    dr/d(a, b) = (1, d). With ``bearing``: residual (wrap(atan2 q - bearing), r) ordered like
    BearingRangeFactor2D; dbeta/d(dt) = (q_y, -q_x) / d^2, dbeta/dtheta = -1, dbeta/dl = (-q_y, q_x) R^T / d^2.
    """
    with_b = bearing is not None

    def err(this: gtsam.CustomFactor, v: gtsam.Values, H):
        p = v.atPose2(this.keys()[0])
        lm = v.atPoint2(this.keys()[1])
        ab = v.atPoint2(this.keys()[2])
        c, s_ = np.cos(p.theta()), np.sin(p.theta())
        gx, gy = lm[0] - p.x(), lm[1] - p.y()
        qx, qy = c * gx + s_ * gy, -s_ * gx + c * gy
        d = max(np.hypot(qx, qy), 1e-9)
        r = ab[0] + ab[1] * d - z
        if H is not None:
            Jp_r = ab[1] * np.array([-qx / d, -qy / d, 0.0])
            # q^T R^T / d = (g / d)^T in world coordinates
            Jl_r = ab[1] * np.array([gx / d, gy / d])
            Js_r = np.array([1.0, d])
            if with_b:
                d2 = d * d
                Jp_b = np.array([qy / d2, -qx / d2, -1.0])
                Jl_b = np.array([-gy / d2, gx / d2])
                H[0] = np.vstack([Jp_b, Jp_r])
                H[1] = np.vstack([Jl_b, Jl_r])
                H[2] = np.vstack([np.zeros(2), Js_r])
            else:
                H[0] = Jp_r.reshape(1, 3)
                H[1] = Jl_r.reshape(1, 2)
                H[2] = Js_r.reshape(1, 2)
        if with_b:
            return np.array([wrap_angle(np.arctan2(qy, qx) - bearing), r])
        return np.array([r])

    return SensorFactor(model, [pose_key, point_key, scale_key], "landmarks.scaled_range",
                        {"z": float(z), "bearing": None if bearing is None else float(bearing)}, err)


register("landmarks.scaled_range",
         lambda keys, model, z, bearing: scaled_range_factor(keys[0], keys[1], z, model, bearing, keys[2]))


DEPTH_BASE = 1e6  # m: depth_range_factor's virtual sensor distance behind the camera


def depth_range_factor(pose_key: int, point_key: int, z: float, model, offset: float = 0.0,
                       yaw: float = 0.0) -> gtsam.RangeFactorWithTransform2D:
    """A camera's range read from an object's apparent size is its DEPTH along the optical axis
    (pinhole projection: image size = f H / depth, Hartley & Zisserman 2004, sec. 6.1), not its
    distance: h = a + u . R^T (l - t), u = (cos psi, sin psi) the axis in the robot frame, a the
    offset (the camera ahead of the rotation centre, the size calibration).

    gtsam's own RangeFactorWithTransform2D from a virtual sensor D = DEPTH_BASE behind the camera
    along its axis, measured z - a + D: ||l_b + D u|| - D = u . l_b + (u_perp . l_b)^2 / (2 (D + u . l_b))
    + ..., the depth to within 1.3e-5 m for lateral offsets up to 5 m; a gtsam factor, so
    slam.selftune's vectorised IRLS and posterior variance run on it."""
    D = DEPTH_BASE
    return gtsam.RangeFactorWithTransform2D(pose_key, point_key, float(z) - offset + D, model,
                                            gtsam.Pose2(-D * np.cos(yaw), -D * np.sin(yaw), yaw))


ODO_KEY = gtsam.symbol("k", 0)  # Point3 (k_t, k_r, kappa): true motion = (k_t dx, k_t dy, k_r dtheta + kappa dx)


def calibrated_odometry_factor(key1: int, key2: int, odo, model, cal_key: int = ODO_KEY) -> SensorFactor:
    """Odometry with the systematic errors of a differential drive (Borenstein & Feng 1996,
    UMBmark: the mean wheel diameter scales the distance, the wheelbase the turning, unequal
    wheel diameters curve a straight drive): K = (k_t, k_r, kappa),
    e = (R1^T (t2 - t1) - k_t (dx, dy), wrap(th2 - th1 - k_r dth - kappa dx)), kappa in rad per m
    driven (dx signed: reversing curves the other way).

    To first order this is BetweenFactorPose2's error; Jacobians in gtsam's Pose2 tangent:
    de/dX1 = [[-1, 0, q_y], [0, -1, -q_x], [0, 0, -1]], de/dX2 = [[R(th2 - th1), 0], [0, 1]],
    de/dK = [[-dx, 0, 0], [-dy, 0, 0], [0, -dth, -dx]], with q = R1^T (t2 - t1)."""
    dx, dy, dth = (float(v) for v in odo)
    HK = np.array([[-dx, 0.0, 0.0], [-dy, 0.0, 0.0], [0.0, -dth, -dx]])

    def err(this: gtsam.CustomFactor, v: gtsam.Values, H):
        p1 = v.atPose2(this.keys()[0])
        p2 = v.atPose2(this.keys()[1])
        k = v.atPoint3(this.keys()[2])
        c1, s1 = np.cos(p1.theta()), np.sin(p1.theta())
        gx, gy = p2.x() - p1.x(), p2.y() - p1.y()
        qx, qy = c1 * gx + s1 * gy, -s1 * gx + c1 * gy
        d = p2.theta() - p1.theta()
        if H is not None:
            c, s_ = np.cos(d), np.sin(d)
            H[0] = np.array([[-1.0, 0.0, qy], [0.0, -1.0, -qx], [0.0, 0.0, -1.0]])
            H[1] = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
            H[2] = HK
        return np.array([qx - k[0] * dx, qy - k[0] * dy, float(wrap_angle(d - k[1] * dth - k[2] * dx))])

    return SensorFactor(model, [key1, key2, cal_key], "landmarks.calibrated_odometry",
                        {"odo": np.array([dx, dy, dth])}, err)


register("landmarks.calibrated_odometry",
         lambda keys, model, odo: calibrated_odometry_factor(keys[0], keys[1], odo, model, keys[2]))


@dataclass
class _Walk:
    """State of the walk over the log (steps 1-3)."""
    poses: np.ndarray                                   # (N, 3) current pose estimates
    values: gtsam.Values                                # batch estimate (or iSAM2's latest)
    inc: Incremental | None = None                      # the iSAM2 front end, when used
    model: object = None                                # measurement noise of the front end
    queues: dict = field(default_factory=dict)          # landmark -> queued measurement indices
    landmarks: dict = field(default_factory=dict)       # landmark -> current position
    active: list = field(default_factory=list)          # measurement indices in the graph
    n_done: int = 1                                     # poses walked so far
    mk: int = 0                                         # next measurement index
    iterations: int = 0
    history: list = field(default_factory=list)
    bar: object = None

    def done(self, n_poses: int, n_meas: int) -> bool:
        return self.n_done >= n_poses and self.mk >= n_meas


# ----------------------------------------------------------------------------- the problem
class LandmarkSLAM:
    """Builds and solves the landmark-SLAM graph of a LandmarkLog (see the module docstring)."""

    def __init__(self, log: LandmarkLog, config: LandmarkConfig | None = None):
        self.log = log
        self.cfg = (config or LandmarkConfig()).check()
        c = self.cfg
        need_r = c.sensor in ("range", "range-bearing")
        need_b = c.sensor in ("bearing", "range-bearing")
        ok = np.ones(len(log.meas_pose), bool)
        if need_r:
            ok &= np.isfinite(log.meas_range)
        if need_b:
            ok &= np.isfinite(log.meas_bearing)
        if not ok.any():
            raise ValueError(f"{log.name}: no measurement carries what sensor={c.sensor!r} needs")
        order = np.argsort(log.meas_pose[ok], kind="stable")
        self.m_pose = log.meas_pose[ok][order]
        self.m_lm = log.meas_landmark[ok][order]
        self.m_r = log.meas_range[ok][order]
        self.m_b = log.meas_bearing[ok][order]
        self.range_span = float(np.nanmax(self.m_r)) * 1.2 if need_r else 1.0
        self.params = NoiseParams(c.measurement.range_sigma, c.measurement.bearing_sigma, c.measurement.inlier_weight,
                                  odometry_rate=np.array(c.odometry.rate, dtype=float))
        self.raw_odometry = log.odometry.copy()  # replaced when a command delay is profiled
        self.lm_init: dict[int, np.ndarray] = {}  # triangulated start of each landmark
        self.isam2_failed = False
        self.tuned: list | None = None  # mixture-adaptive: the EM-tuned per-component mixtures
        # the depth model is mixture-adaptive's (its per-component graph); the fixed-noise paths
        # keep gtsam's distance factors (BearingRangeFactor2D has no depth form)
        self.depth = c.measurement.range_model == "depth" and need_r and c.noise == "mixture-adaptive"
        self.at_rest = False  # odometry sigmas by commanded moving time (``_hold_standstills``)
        dt = np.diff(log.times)
        self.dt = np.maximum(dt, 1e-3) if len(dt) else dt

    # -- graph pieces ---------------------------------------------------------------
    def odometry_sigmas(self) -> np.ndarray:
        """Per-step odometry sigmas: the file's when it gives them (scaled by the EM factor), else
        max(rate * sqrt(dt), floor); with ``at_rest`` dt is the step's commanded moving time
        (slam.datasets.mrclam.command_moving_time: a robot commanded to stand still does not move)."""
        if self.log.odometry_sigmas is not None:
            return self.log.odometry_sigmas * self.params.odometry_rate[None, :] / np.array(self.cfg.odometry.rate)
        dt = self.dt
        if self.at_rest:
            from slam.datasets.mrclam import command_moving_time
            delay = self.params.command_delay
            dt = command_moving_time(self.log, self.log.extra["command_delay"] if delay is None else delay)
        rate = self.params.odometry_rate
        return np.maximum(rate[None, :] * np.sqrt(dt)[:, None], np.array(self.cfg.odometry.floor))

    def odometry(self) -> np.ndarray:
        """The odometry with the current calibration applied: (k_t dx, k_t dy, k_r dtheta + kappa dx)."""
        k_t, k_r, kappa = self.params.odometry_scale
        od = self.raw_odometry * np.array([k_t, k_t, k_r])
        od[:, 2] += kappa * self.raw_odometry[:, 0]
        return od

    def _odometry_factors(self, lo: int, hi: int, sig: np.ndarray, calibrated: bool = False
                          ) -> gtsam.NonlinearFactorGraph:
        g = gtsam.NonlinearFactorGraph()
        od = self.raw_odometry if calibrated else self.odometry()
        for i in range(lo, hi):
            m = robust_model(self.cfg.odometry.noise, sig[i])
            if calibrated:
                g.add(calibrated_odometry_factor(X(i), X(i + 1), od[i], m))
            else:
                g.add(gtsam.BetweenFactorPose2(X(i), X(i + 1), gtsam.Pose2(*od[i]), m))
        return g

    def _measurement_factors(self, idx: np.ndarray, model, scaled: bool = False) -> gtsam.NonlinearFactorGraph:
        g = gtsam.NonlinearFactorGraph()
        p = self.params
        s = self.cfg.sensor
        for k in idx:
            i, j = int(self.m_pose[k]), int(self.m_lm[k])
            if scaled:
                g.add(scaled_range_factor(X(i), L(j), float(self.m_r[k]), model,
                                          None if s == "range" else float(self.m_b[k])))
            elif s == "range":
                g.add(gtsam.RangeFactor2D(X(i), L(j), (self.m_r[k] - p.range_offset) / p.range_scale, model))
            elif s == "bearing":
                g.add(gtsam.BearingFactor2D(X(i), L(j), gtsam.Rot2(self.m_b[k]), model))
            else:
                g.add(gtsam.BearingRangeFactor2D(X(i), L(j), gtsam.Rot2(self.m_b[k]),
                                                 (self.m_r[k] - p.range_offset) / p.range_scale, model))
        return g

    def _landmark_prior(self, j: int) -> gtsam.NonlinearFactorGraph:
        """A weak prior (landmark_prior_sigma) at the triangulated start: keeps a landmark with
        a weakly observed direction (bearing-only depth, range-only mirror) determinate for iSAM2
        and the undamped solves; its pull is negligible (as gtsam's examples' loose priors)."""
        g = gtsam.NonlinearFactorGraph()
        g.add(gtsam.PriorFactorPoint2(L(j), gtsam.Point2(*self.lm_init[j]),
                                      gtsam.noiseModel.Isotropic.Sigma(2, self.cfg.init.landmark_prior_sigma)))
        return g

    def _prior(self) -> gtsam.NonlinearFactorGraph:
        g = gtsam.NonlinearFactorGraph()
        g.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(*self.log.start),
                                     gtsam.noiseModel.Diagonal.Sigmas(np.array(self.cfg.odometry.prior_sigmas))))
        return g

    @property
    def frontend_noise(self) -> str:
        """Noise model of the initialisation pass: the redescending mixtures need a start inside
        their basin, so the pass runs them as Cauchy (the convex-ish model their weights resemble)."""
        if self.cfg.smoothing.frontend_noise is not None:
            return self.cfg.smoothing.frontend_noise
        return self.cfg.noise if self.cfg.noise in ("gaussian", "huber", "cauchy") else "cauchy"

    def _base_graph(self, n_poses: int, active: np.ndarray, scaled: bool = False,
                    calibrated: bool = False) -> gtsam.NonlinearFactorGraph:
        """Prior + odometry over the first ``n_poses`` keyframes, the weak landmark priors of the
        active measurements' landmarks, the priors on the calibration variables."""
        g = self._prior()
        g.push_back(self._odometry_factors(0, n_poses - 1, self.odometry_sigmas(), calibrated))
        if calibrated:
            # bearings carry no metric scale: there the translation scale stays at 1 (else the map
            # shrinks to a point), only the rotation scale is estimated
            s_t = 1e-6 if self.cfg.sensor == "bearing" else 0.5
            g.add(gtsam.PriorFactorPoint3(ODO_KEY, gtsam.Point3(1.0, 1.0, 0.0),
                                          gtsam.noiseModel.Diagonal.Sigmas(np.array([s_t, 0.5, 0.5]))))
        for j in np.unique(self.m_lm[active]) if len(active) else ():
            if int(j) in self.lm_init:
                g.push_back(self._landmark_prior(int(j)))
        if scaled:
            g.add(gtsam.PriorFactorPoint2(SCALE_KEY, gtsam.Point2(0.0, 1.0),
                                          gtsam.noiseModel.Diagonal.Sigmas(np.array([5.0, 0.5]))))
        return g

    def build_graph(self, n_poses: int, active: np.ndarray, scaled: bool = False,
                    noise: str | None = None, calibrated: bool = False) -> gtsam.NonlinearFactorGraph:
        """Prior + odometry over the first ``n_poses`` keyframes + the active measurements
        (``scaled``: range factors with the offset/scale variable SCALE_KEY and a weak prior on it).
        Once mixture-adaptive has tuned its per-component mixtures (``self.tuned``), the
        measurements are the per-component factors of ``component_graph``."""
        if self.tuned is not None and noise is None:
            return self.component_graph(self.tuned, n_poses, active, scaled, calibrated)[0]
        g = self._base_graph(n_poses, active, scaled, calibrated)
        model = _measurement_noise(self.cfg, self.params, self.range_span, raw_units=scaled, noise=noise)
        g.push_back(self._measurement_factors(active, model, scaled))
        return g

    def components(self) -> tuple[str, ...]:
        """The measured components of a reading: ("bearing",), ("range",) or ("bearing", "range")."""
        return {"range": ("range",), "bearing": ("bearing",), "range-bearing": ("bearing", "range")}[self.cfg.sensor]

    def component_noises(self) -> list[GaussianUniform]:
        """The nominal per-component mixtures (the start of mixture-adaptive's EM): one
        GaussianUniform per component, uniform over 2 pi (bearing) or the range span (range)."""
        p = self.params
        return [GaussianUniform([p.bearing_sigma], p.inlier_weight, 1.0 / (2 * np.pi)) if comp == "bearing"
                else GaussianUniform([p.range_sigma], p.inlier_weight, 1.0 / self.range_span)
                for comp in self.components()]

    def component_graph(self, noises, n_poses: int, active: np.ndarray, scaled: bool = False,
                        calibrated: bool = False) -> tuple[gtsam.NonlinearFactorGraph, list[list[int]]]:
        """``_base_graph`` + one factor per component of each active reading (gtsam's
        BearingFactor2D, RangeFactor2D, or ``scaled_range_factor``), component c carrying
        ``noises[c].model()``, so a reading's range and bearing are outliers independently;
        returns the graph and the factor indices of each component (slam.selftune's ``build``)."""
        g = self._base_graph(n_poses, active, scaled, calibrated)
        p = self.params
        groups = []
        for comp, nz in zip(self.components(), noises):
            model = nz.model()
            lo = g.size()
            for k in active:
                i, j = int(self.m_pose[k]), int(self.m_lm[k])
                if comp == "bearing":
                    g.add(gtsam.BearingFactor2D(X(i), L(j), gtsam.Rot2(self.m_b[k]), model))
                elif self.depth:
                    g.add(depth_range_factor(X(i), L(j), self.m_r[k], model, p.range_offset))
                elif scaled:
                    g.add(scaled_range_factor(X(i), L(j), float(self.m_r[k]), model))
                else:
                    g.add(gtsam.RangeFactor2D(X(i), L(j), (self.m_r[k] - p.range_offset) / p.range_scale, model))
            groups.append(list(range(lo, g.size())))
        return g, groups

    # -- landmark initialisation ------------------------------------------------------
    def _try_initialise(self, j: int, queue: list[int], poses: np.ndarray) -> np.ndarray | None:
        """Triangulate landmark j from its queued measurements at the current pose estimates, or
        None while its geometry is not good enough. Range- and bearing-only use the SHORTEST
        recent stretch of the queue whose geometry is good (suffixes of min_obs, 2 min_obs, ...
        up to ``window`` readings): dead reckoning drifts little over a short stretch, so the
        point is consistent with the poses it is seen from (``shortest_stretch``)."""
        c, p = self.cfg, self.params
        q = np.asarray(queue[-c.init.window:])
        if c.sensor == "range-bearing":
            P = poses[self.m_pose[q]]
            pts = invert_range_bearing(P, self._distances(q), self.m_b[q])
            return np.median(pts, axis=0)
        if len(q) < c.init.min_obs:
            return None
        lengths = [len(q)]
        if c.init.shortest_stretch:
            lengths = sorted({min(c.init.min_obs * 2 ** k, len(q)) for k in range(32)
                              if c.init.min_obs * 2 ** (k - 1) < len(q)})
        for n in lengths:
            pt = self._triangulate(q[-n:], poses)
            if pt is not None:
                return pt
        return None

    def _distances(self, q: np.ndarray) -> np.ndarray:
        """Distances of readings q with their bearings: (z - a) / b, or with ``range_model``
        "depth" (z - a) / cos(bearing) (z the depth along the optical axis)."""
        p = self.params
        if self.depth:
            return (self.m_r[q] - p.range_offset) / np.maximum(np.cos(self.m_b[q]), 0.1)
        return (self.m_r[q] - p.range_offset) / p.range_scale

    def _triangulate(self, q: np.ndarray, poses: np.ndarray) -> np.ndarray | None:
        """Trilateration (range-only) or ray intersection (bearing-only) of the readings q at
        the current poses; None when the geometry is poor (GDOP * sigma > max_std, poses almost
        on a line) or the ranges are inconsistent (drifted poses or outliers)."""
        c, p = self.cfg, self.params
        P = poses[self.m_pose[q]]
        try:
            if c.sensor == "range":
                if self.depth:
                    tri = intersect_depths(P[:, :2], P[:, 2], self.m_r[q] - p.range_offset)
                else:
                    xy = P[:, :2]
                    sv = np.linalg.svd(xy - xy.mean(axis=0), compute_uv=False)
                    if sv[0] <= 0 or sv[1] / sv[0] < c.init.min_spread:
                        return None  # poses almost on a line: the mirror image fits as well
                    tri = trilaterate(xy, np.maximum(self._distances(q), 0.0))
                sigma = p.range_sigma
                if tri.rms > 4 * sigma * max(1.0, np.sqrt(len(q)) / 10):
                    return None  # inconsistent (drifted poses or outliers): wait
            else:
                tri = intersect_rays(P[:, :2], P[:, 2] + self.m_b[q])
                sigma = p.bearing_sigma
        except DegenerateGeometryError:
            return None
        if tri.gdop * sigma > c.init.max_std:
            return None
        return tri.point

    # -- the algorithm ------------------------------------------------------------------
    def run(self) -> LandmarkResult:
        """Steps 1-5 of the module docstring, one line each."""
        t0 = time.perf_counter()
        walk = self._start()                                   # 1. anchor, dead-reckoning prediction
        while not walk.done(len(self.log.times), len(self.m_pose)):
            self._walk_chunk(walk)                             # 2-3. queue, triangulate, smooth a chunk
        t1 = time.perf_counter()
        graph, values, error = self._final_smoothing(walk)     # 4. final batch LM (+ EM, calibration)
        t2 = time.perf_counter()
        covs, undetermined = self._marginals(graph, values, walk.landmarks)  # 5. covariances
        timings = {"initialise+smooth": t1 - t0, "em" if self.cfg.noise == "mixture-adaptive" else "final": t2 - t1,
                   "marginals": time.perf_counter() - t2}
        return self._result(walk, graph, values, error, (covs, undetermined), timings, time.perf_counter() - t0)

    # -- 1. start ----------------------------------------------------------------------
    def _start(self) -> "_Walk":
        """The first pose at the log's start, every pose predicted by composing odometry."""
        c = self.cfg
        walk = _Walk(poses=self.log.dead_reckoning(), values=gtsam.Values())
        walk.values.insert(X(0), gtsam.Pose2(*walk.poses[0]))
        walk.inc = (Incremental() if (c.incremental or c.smoothing.frontend == "isam2")
                    and (c.noise != "mixture-adaptive" or c.smoothing.adaptive_walk) else None)
        if walk.inc is not None:
            walk.inc.update(self._prior(), walk.values)
        walk.model = _measurement_noise(c, self.params, self.range_span, noise=self.frontend_noise)
        if c.progress:
            from tqdm import tqdm
            walk.bar = tqdm(total=len(self.log.times), desc=f"{self.log.name} {c.sensor}", file=sys.stderr, leave=False)
        return walk

    # -- 2-3. one chunk of the walk ------------------------------------------------------
    def _walk_chunk(self, walk: "_Walk") -> None:
        """Predict the chunk's poses, queue or add its measurements, triangulate the landmarks
        whose geometry is good, then smooth (one iSAM2 update or a short batch LM)."""
        hi = min(len(self.log.times), walk.n_done + self.cfg.smoothing.chunk)
        new_values = self._predict(walk, hi)
        new_f = self._odometry_factors(walk.n_done - 1, hi - 1, self.odometry_sigmas())
        new_idx = self._queue_measurements(walk, hi)
        new_idx += self._initialise_landmarks(walk, new_values, new_f)
        new_f.push_back(self._measurement_factors(np.asarray(new_idx, int), walk.model))
        walk.active.extend(new_idx)
        est = self._smooth_chunk(walk, hi, new_f, new_values)
        self._refresh(walk, est, hi)
        walk.n_done = hi
        if walk.bar is not None:
            walk.bar.update(hi - walk.bar.n)
            if walk.done(len(self.log.times), len(self.m_pose)):
                walk.bar.close()

    def _predict(self, walk: "_Walk", hi: int) -> gtsam.Values:
        """New poses n_done..hi-1 composed from the latest estimate (batch or iSAM2)."""
        new_values = gtsam.Values()
        last = walk.values.atPose2(X(walk.n_done - 1))
        for i in range(walk.n_done, hi):
            last = last.compose(gtsam.Pose2(*self.log.odometry[i - 1]))
            new_values.insert(X(i), last)
            walk.poses[i] = (last.x(), last.y(), last.theta())
        return new_values

    def _queue_measurements(self, walk: "_Walk", hi: int) -> list[int]:
        """Measurements of poses < hi: those of known landmarks are returned, the others queued."""
        out = []
        while walk.mk < len(self.m_pose) and self.m_pose[walk.mk] < hi:
            j = int(self.m_lm[walk.mk])
            if j in walk.landmarks:
                out.append(walk.mk)
            else:
                walk.queues.setdefault(j, []).append(walk.mk)
            walk.mk += 1
        return out

    def _initialise_landmarks(self, walk: "_Walk", new_values: gtsam.Values,
                              new_f: gtsam.NonlinearFactorGraph) -> list[int]:
        """Triangulate each queued landmark whose geometry is good: its start value, its weak
        prior and all its queued measurements enter the graph."""
        out = []
        for j in list(walk.queues):
            pt = self._try_initialise(j, walk.queues[j], walk.poses)
            if pt is not None:
                walk.landmarks[j] = pt
                new_values.insert(L(j), gtsam.Point2(*pt))
                self.lm_init[j] = np.asarray(pt, float)
                new_f.push_back(self._landmark_prior(j))
                out.extend(walk.queues.pop(j))
        return out

    def _smooth_chunk(self, walk: "_Walk", hi: int, new_f: gtsam.NonlinearFactorGraph,
                      new_values: gtsam.Values) -> gtsam.Values:
        """One iSAM2 update; when iSAM2 meets an indeterminate system, damped batch LM from then on.
        mixture-adaptive: no smoothing, the walk only triangulates along dead reckoning (its
        start is dead reckoning + first sightings; slam.selftune does the rest), unless
        ``adaptive_walk`` (then the walk's noise is ``frontend_noise``, "mixture" for MR.CLAM)."""
        if self.cfg.noise == "mixture-adaptive" and not self.cfg.smoothing.adaptive_walk:
            walk.values.insert(new_values)
            return walk.values
        if walk.inc is not None:
            try:
                walk.inc.update(new_f, new_values)
                walk.values = walk.inc.estimate()
                walk.iterations += 1
                return walk.values
            except RuntimeError as e:
                print(f"warning: iSAM2 update failed ({str(e).strip().splitlines()[0]}); "
                      "continuing with batch LM", file=sys.stderr)
                self.isam2_failed = True
                walk.inc = None
                walk.values = gtsam.Values(walk.values)
        walk.values.insert(new_values)
        graph = self.build_graph(hi, np.asarray(walk.active, int), noise=self.frontend_noise)
        r = optimize(graph, walk.values, "lm", max_iterations=self.cfg.smoothing.chunk_iterations)
        walk.values = r.values
        walk.iterations += r.iterations
        return r.values

    def _refresh(self, walk: "_Walk", est: gtsam.Values, hi: int) -> None:
        """Pose and landmark arrays from the estimate (iSAM2 moves mostly the recent part: only
        the new chunk and the poses of queued measurements are read back)."""
        if walk.inc is None:
            walk.poses[:hi] = _poses_of(est, hi)
        else:
            need = np.unique(np.concatenate(
                [np.arange(max(walk.n_done - 1, 0), hi)] +
                [self.m_pose[np.asarray(q[-self.cfg.init.window:])] for q in walk.queues.values()]))
            for i in need:
                p_ = est.atPose2(X(int(i)))
                walk.poses[i] = (p_.x(), p_.y(), p_.theta())
        for j in walk.landmarks:
            walk.landmarks[j] = np.asarray(est.atPoint2(L(j)))

    # -- 4. final smoothing ----------------------------------------------------------------
    def _final_smoothing(self, walk: "_Walk") -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, float]:
        """The iSAM2 estimate (``incremental``) or batch LM over everything from the walk's
        estimate, with the command-delay profile, odometry / range calibration and EM rounds."""
        c = self.cfg
        if c.incremental and walk.inc is not None:
            return walk.inc.graph, walk.inc.estimate(), walk.inc.error()
        N = len(self.log.times)
        values = walk.values if walk.inc is None else walk.inc.estimate()
        active = np.sort(np.asarray(walk.active, int))
        adaptive = c.noise == "mixture-adaptive"
        scaled = adaptive and c.em.range_scale and c.sensor != "bearing" and not self.depth
        cal = c.odometry.calibrate
        if scaled:
            values.insert(SCALE_KEY, gtsam.Point2(self.params.range_offset, self.params.range_scale))
        if adaptive:
            values, active, error = self._self_tuned_solve(walk, values, active, scaled, cal)
            if c.odometry.heading_rates:
                values, error = self._profile_heading_rate(walk, values, active, scaled, cal)
            if c.odometry.command_delays and "commands" in self.log.extra:
                values, its = self._profile_command_delay(values, active, N, scaled, cal)
                walk.iterations += its
                values, error = self._batch(walk, values, active, scaled, cal)
            values, error = self._rewalk_landmarks(walk, values, active, scaled, cal)
            values, error = self._hold_standstills(walk, values, active, scaled, cal, error)
            return self.build_graph(N, active, scaled, calibrated=cal), values, error
        if cal:
            values.insert(ODO_KEY, gtsam.Point3(*self.params.odometry_scale))
        if c.odometry.command_delays and "commands" in self.log.extra:
            values, its = self._profile_command_delay(values, active, N, scaled, cal)
            walk.iterations += its
        values, error = self._batch(walk, values, active, scaled, cal)
        walk.history.append({"round": 0, "error": error, **self._param_dict()})
        return self.build_graph(N, active, scaled, calibrated=cal), values, error

    def _self_tuned_solve(self, walk: "_Walk", values: gtsam.Values, active: np.ndarray, scaled: bool,
                          cal: bool) -> tuple[gtsam.Values, np.ndarray, float]:
        """mixture-adaptive's solve, a graduated schedule: selftune with the odometry scales held
        at 1 (nuisance variables that open wrong basins from a drifted start: robot 4 range-only
        ends at k_t = 1.2 with them free); up to ``relocate_passes`` rounds of re-triangulation
        (``_retriangulate``, ``_relocate_landmarks``, ``_unwind_headings``) each followed by selftune
        when it changed the map or the path;
        then, with ``cal``, the scales released and selftune once more from there."""
        c = self.cfg
        values, error = self._selftune(walk, values, active, scaled, False)
        for _ in range(c.init.relocate_passes):
            added, moved = [], []
            if c.init.retriangulate and walk.queues:
                values, active, added = self._retriangulate(walk, values, active)
            values, moved = self._relocate_landmarks(walk, values, active)
            values, unwound = self._unwind_headings(walk, values, active, scaled)
            if not (added or moved or unwound):
                break
            values, error = self._selftune(walk, values, active, scaled, False)
        if cal:
            values = gtsam.Values(values)
            values.insert(ODO_KEY, gtsam.Point3(*self.params.odometry_scale))
            values, error = self._selftune(walk, values, active, scaled, True)
        if c.em.correlation_passes:
            values, error = self._decorrelate(walk, values, active, scaled, cal)
        return values, active, error

    def _decorrelate(self, walk: "_Walk", values: gtsam.Values, active: np.ndarray, scaled: bool,
                     cal: bool) -> tuple[gtsam.Values, float]:
        """EM treats the readings as independent, but their errors are correlated along each
        landmark's readings (MR.CLAM ranges and bearings: lag-1 autocorrelation 0.45-0.8 of the residuals at
        the self-tuned estimate), so the estimate bends to follow them. For AR(1) errors n readings
        carry the information of n (1 - rho) / (1 + rho) independent ones (the variance of their
        mean), so each tuned inlier sigma is inflated by sqrt((1 + rho) / (1 - rho)), rho =
        ``lag1_autocorrelation`` of the inlier residuals (responsibility > 1/2) at the estimate,
        and the graph is solved again; ``correlation_passes`` times, rho re-measured at each new
        estimate (the EM sigma stays the base; no re-solve when rho is 0 at the EM estimate). The
        inflated mixtures stay in ``tuned``."""
        fitted = list(self.tuned)
        act = np.asarray(active, int)
        error = float("nan")
        for _ in range(self.cfg.em.correlation_passes):
            rhos = []
            for nz, r in zip(fitted, self._residuals_at(values, act)[1]):
                inlier = nz.responsibilities(r)[-1] < 0.5
                rhos.append(lag1_autocorrelation(r[inlier], self.m_lm[act][inlier]))
            if not any(rhos) and all(a is b for a, b in zip(self.tuned, fitted)):
                break  # uncorrelated (e.g. Plaza: rho clips to 0): nothing to re-solve
            self.tuned = [GaussianUniform(nz.sigma * np.sqrt((1 + rho) / (1 - rho)), nz.w_inlier, nz.outlier_density)
                          for nz, rho in zip(fitted, rhos)]
            values, error = self._batch(walk, values, active, scaled, cal)
            walk.history.append({"residual_lag1": rhos, "em_sigma": [float(nz.sigma[0]) for nz in fitted],
                                 "noise": [repr(nz) for nz in self.tuned]})
        for comp, nz in zip(self.components(), self.tuned):
            setattr(self.params, f"{comp}_sigma", float(nz.sigma[0]))
        return values, error

    def _selftune(self, walk: "_Walk", values: gtsam.Values, active: np.ndarray, scaled: bool,
                  cal: bool) -> tuple[gtsam.Values, float]:
        """mixture-adaptive: slam.selftune.selftune (graduated start, MAP-EM, per component) on
        the per-component graph from the walk's start (dead reckoning + triangulated landmarks);
        the tuned mixtures and calibration variables read back into ``tuned`` / ``params``."""
        from slam.selftune import selftune
        N = len(self.log.times)
        st = selftune(lambda nzs: self.component_graph(nzs, N, active, scaled, cal), values,
                      self.component_noises(), method="lm", max_rounds=self.cfg.em.rounds,
                      max_iterations=self.cfg.smoothing.final_iterations)
        self.tuned = list(st.noise)
        p = self.params
        for comp, nz in zip(self.components(), self.tuned):
            setattr(p, f"{comp}_sigma", float(nz.sigma[0]))
            p.inlier_weight = nz.w_inlier  # the range component's when there is one
        if cal:
            p.odometry_scale = tuple(float(v) for v in st.values.atPoint3(ODO_KEY))
        if scaled:
            ab = st.values.atPoint2(SCALE_KEY)
            p.range_offset, p.range_scale = float(ab[0]), float(ab[1])
        walk.iterations += sum(r.iterations for r in st.results)
        for rnd, (ll, nzs) in enumerate(zip(st.loglik_history, st.noise_history)):
            walk.history.append({"round": rnd, "loglik": ll, "noise": [repr(nz) for nz in nzs]})
        return st.values, float(self.build_graph(N, active, scaled, calibrated=cal).error(st.values))

    def _retriangulate(self, walk: "_Walk", values: gtsam.Values, active: np.ndarray
                       ) -> tuple[gtsam.Values, np.ndarray, list[int]]:
        """Landmarks the walk left uninitialised (their geometry along dead reckoning was never
        consistent) triangulated again along the self-tuned path; those that succeed enter with
        all their readings (start value, weak prior), the rest stay in ``walk.queues``
        (reported as ``LandmarkResult.uninitialised``)."""
        poses = _poses_of(values, len(self.log.times))
        values = gtsam.Values(values)
        added = []
        for j in sorted(walk.queues):
            pt = self._try_initialise(j, walk.queues[j], poses)
            if pt is None:
                continue
            walk.landmarks[j] = pt
            self.lm_init[j] = np.asarray(pt, float)
            values.insert(L(j), gtsam.Point2(*pt))
            walk.active.extend(walk.queues.pop(j))
            added.append(j)
        walk.history.append({"retriangulated": added, "uninitialised": sorted(walk.queues)})
        return values, np.sort(np.asarray(walk.active, int)), added

    def _rewalk_landmarks(self, walk: "_Walk", values: gtsam.Values, active: np.ndarray, scaled: bool,
                          cal: bool) -> tuple[gtsam.Values, float]:
        """A wrong joint basin (MR.CLAM 7 robot 3 range-only: five landmarks 1.2-2.5 m off, the
        path bent to fit them) that no single-landmark relocation leaves: the walk is replayed
        along the solved path, every landmark re-initialised from its first readings as the walk
        does (``_first_triangulation``), then LM at the tuned noise from (path, new map); kept when
        that lowers the graph error (a higher likelihood at the same noise), else the estimate
        and its calibration stay."""
        N = len(self.log.times)
        poses = _poses_of(values, N)
        act = np.asarray(active, int)
        cand = gtsam.Values(values)
        for j in sorted(walk.landmarks):
            pt = self._first_triangulation(j, act[self.m_lm[act] == j], poses)
            if pt is not None:
                cand.update(L(j), gtsam.Point2(*pt))
        error = float(self.build_graph(N, act, scaled, calibrated=cal).error(values))
        before = replace(self.params)
        new_values, new_error = self._batch(walk, cand, act, scaled, cal)
        kept = new_error < error
        walk.history.append({"rewalk_error": new_error, "error": error, "rewalked": kept})
        if not kept:
            self.params = before
            return values, error
        return new_values, new_error

    def _hold_standstills(self, walk: "_Walk", values: gtsam.Values, active: np.ndarray, scaled: bool,
                          cal: bool, error: float) -> tuple[gtsam.Values, float]:
        """A robot commanded to stand still does not move, but the odometry noise rate * sqrt(dt)
        lets the estimate wander through a standstill (MR.CLAM 7 robot 4 range-only: 180 s at
        rest without a sighting, the estimate drifts 0.3 m and 1.4 rad there). The last step of
        the graduated schedule: the odometry sigmas by commanded moving time (``at_rest``; a step
        at rest keeps the floor), LM from the solved estimate at the tuned noise. Last, because
        from dead reckoning the tight steps hold a drifted path in a wrong basin (robot 4 with them
        from the start: 0.56 m). Velocity-command logs only (``hold_standstills``)."""
        if not (self.cfg.odometry.hold_standstills and "commands" in self.log.extra):
            return values, error
        self.at_rest = True
        values, new_error = self._batch(walk, values, active, scaled, cal)
        walk.history.append({"standstills_held": True, "error": new_error})
        return values, new_error

    def _first_triangulation(self, j: int, q: np.ndarray, poses: np.ndarray) -> np.ndarray | None:
        """The walk's initialisation of landmark j replayed at ``poses``: ``_try_initialise`` on
        growing prefixes (min_obs, 2 min_obs, ...) of its readings q (in time order); None when
        no prefix has good geometry."""
        step = self.cfg.init.min_obs
        for n in range(step, len(q) + 1, step):
            pt = self._try_initialise(j, list(q[:n]), poses)
            if pt is not None:
                return pt
        return None

    def _relocate_landmarks(self, walk: "_Walk", values: gtsam.Values, active: np.ndarray
                            ) -> tuple[gtsam.Values, list[int]]:
        """The landmark conditional p(z_j | poses, l_j) can have several minima (range-only: the
        mirror image across the poses' line, circles that meet twice; any sensor: a start pulled
        by outliers), and LM from the wrong one stays there. With the poses held at the
        self-tuned estimate each landmark is triangulated afresh from ALL its readings
        (``_robust_point``: closed form, no initial guess) and moved there when that raises
        sum_k log p(r_k) under the tuned per-component mixtures by more than ``RELOCATE_GAIN``
        (a likelihood-ratio test, 2 dof at 99.9 %: a landmark already at its optimum gains ~1
        nat from its own noise, not that)."""
        poses = _poses_of(values, len(self.log.times))
        values = gtsam.Values(values)
        moved = []
        act = np.asarray(active, int)
        for j in sorted(walk.landmarks):
            q = act[self.m_lm[act] == j]
            if len(q) < self.cfg.init.min_obs:
                continue
            pt = self._robust_point(q, poses)
            cur = np.asarray(values.atPoint2(L(j)))
            if pt is not None and self._conditional_loglik(q, poses, pt) > \
                    self._conditional_loglik(q, poses, cur) + RELOCATE_GAIN:
                values.update(L(j), gtsam.Point2(*pt))
                self.lm_init[j] = np.asarray(pt, float)
                walk.landmarks[j] = pt
                moved.append(j)
        walk.history.append({"relocated": moved})
        return values, moved

    def _unwind_headings(self, walk: "_Walk", values: gtsam.Values, active: np.ndarray, scaled: bool
                         ) -> tuple[gtsam.Values, list[tuple[int, int]]]:
        """A heading slip: through a stretch the estimate winds its heading 2 pi k away from the
        odometry's turning (both the odometry's and the bearings' errors are wrapped angles, so LM
        from dead reckoning's heading error near pi can leave either way; MR.CLAM 7 robot 4: one
        extra turn over 688-759 s) and every bearing of the stretch is an outlier: a basin no
        local step leaves. Each run of >= ``min_obs`` consecutive bearing outliers (tuned
        responsibility > 1/2) is a candidate: its poses, between the inlier readings around it,
        re-integrated from the odometry with the minimal-winding end mismatch (heading and
        position) spread linearly along it; kept when LM at the tuned noise from there lowers the
        graph error (a higher likelihood at the same noise). Returns the values and the pose
        windows kept."""
        if "bearing" not in self.components():
            return values, []
        act = np.asarray(active, int)
        poses, (rb, *_) = self._residuals_at(values, act)
        out = self.tuned[0].responsibilities(rb)[-1] > 0.5
        graph = self.build_graph(len(self.log.times), act, scaled)
        error = float(graph.error(values))
        kept = []
        for a, b in _runs(out, self.cfg.init.min_obs):
            pa, pb = int(self.m_pose[act[max(a - 1, 0)]]), int(self.m_pose[act[min(b + 1, len(act) - 1)]])
            if pb - pa < 2:
                continue
            cand = gtsam.Values(values)
            for i, p_ in zip(range(pa, pb + 1), _reintegrate(poses[pa], poses[pb], self.odometry()[pa:pb])):
                cand.update(X(i), gtsam.Pose2(*p_))
            r = optimize(graph, cand, "lm", max_iterations=self.cfg.smoothing.final_iterations)
            walk.iterations += r.iterations
            if r.final_error < error:
                values, error = r.values, r.final_error
                poses = _poses_of(values, len(self.log.times))
                kept.append((pa, pb))
        walk.history.append({"unwound": kept})
        return values, kept

    def _residuals_at(self, values: gtsam.Values, q: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        """The poses (N, 3) of ``values`` and the residuals of readings q at them and at their
        landmarks' estimates, one array per component (``_component_residuals``)."""
        poses = _poses_of(values, len(self.log.times))
        ids, inv = np.unique(self.m_lm[q], return_inverse=True)
        points = np.array([np.asarray(values.atPoint2(L(int(j)))) for j in ids]).reshape(-1, 2)[inv]
        return poses, self._component_residuals(q, poses, points)

    def _component_residuals(self, q: np.ndarray, poses: np.ndarray, pt: np.ndarray) -> list[np.ndarray]:
        """Residuals of readings q for a landmark at pt (or one landmark per reading, (n, 2)),
        one array per component (as the factors of ``component_graph``: wrapped bearing,
        range a + b d - z in raw units)."""
        P = poses[self.m_pose[q]]
        g = np.asarray(pt) - P[:, :2]
        out = []
        for comp in self.components():
            if comp == "bearing":
                out.append(wrap_angle(np.arctan2(g[:, 1], g[:, 0]) - P[:, 2] - self.m_b[q]))
            elif self.depth:
                out.append(self.params.range_offset + np.cos(P[:, 2]) * g[:, 0] + np.sin(P[:, 2]) * g[:, 1]
                           - self.m_r[q])
            else:
                out.append(self.params.range_offset + self.params.range_scale * np.hypot(g[:, 0], g[:, 1])
                           - self.m_r[q])
        return out

    def _conditional_loglik(self, q: np.ndarray, poses: np.ndarray, pt: np.ndarray) -> float:
        """sum_k log p(r_k) of readings q for a landmark at pt under the tuned mixtures."""
        return float(sum(np.sum(nz.logpdf(r)) for nz, r in zip(self.tuned, self._component_residuals(q, poses, pt))))

    def _robust_point(self, q: np.ndarray, poses: np.ndarray, iterations: int = 5) -> np.ndarray | None:
        """The landmark from all readings q at the poses, with no initial guess: trilateration
        (range), ray intersection (bearing) or the inversions' median (range-bearing), then
        IRLS with the tuned mixtures' inlier responsibilities (factors.mixture.log_mixture) as
        weights; None when the geometry is degenerate."""
        p = self.params
        P = poses[self.m_pose[q]]
        if self.cfg.sensor == "range-bearing":
            return np.median(invert_range_bearing(P, np.maximum(self._distances(q), 0.0), self.m_b[q]), axis=0)
        w = np.ones(len(q))
        pt = None
        try:
            for _ in range(iterations):
                if self.cfg.sensor == "range" and self.depth:
                    pt = intersect_depths(P[:, :2], P[:, 2], self.m_r[q] - p.range_offset,
                                          weights=w).point
                elif self.cfg.sensor == "range":
                    pt = trilaterate(P[:, :2], np.maximum(self._distances(q), 0.0), weights=w, max_rms=1e6).point
                else:
                    pt = intersect_rays(P[:, :2], P[:, 2] + self.m_b[q], weights=w).point
                g = self.tuned[0].responsibilities(self._component_residuals(q, poses, pt)[0])
                w = np.maximum(1.0 - g[-1], 1e-3)
        except DegenerateGeometryError:
            return None
        return pt

    def _profile_heading_rate(self, walk: "_Walk", values: gtsam.Values, active: np.ndarray, scaled: bool,
                              cal: bool) -> tuple[gtsam.Values, float]:
        """Maximum marginal likelihood (Laplace) of the odometry heading rate over the grid
        ``odometry.heading_rates``, the measurement mixtures held at their EM values: at each
        rate a warm LM to x*, scored log p(z | rate) ~ -error(x*) - 0.5 log det H(x*)
        - sum_i log sigma_i (the odometry factors' normalisers; slam.selftune.log_det_information).
        (EM of the rate, E[r^2] = r^2 + J Sigma J^T, stays where it starts on Plaza: each step
        changes it by < 1e-3, the plain-EM slowness of a weakly identified variance.)"""
        from slam.selftune import log_det_information
        N = len(self.log.times)
        rate = self.params.odometry_rate.copy()
        best = None
        for h in self.cfg.odometry.heading_rates:
            self.params.odometry_rate = np.array([rate[0], rate[1], float(h)])
            graph = self.build_graph(N, active, scaled, calibrated=cal)
            r = optimize(graph, values, "lm", max_iterations=self.cfg.smoothing.final_iterations)
            walk.iterations += r.iterations
            ld = log_det_information(graph, r.values)
            if ld is None:
                continue
            score = -r.final_error - 0.5 * ld - float(np.sum(np.log(self.odometry_sigmas()[:N - 1])))
            walk.history.append({"heading_rate": float(h), "log_evidence": score, "error": r.final_error})
            if best is None or score > best[0]:
                best = (score, float(h), r.values, r.final_error)
        if best is None:
            raise RuntimeError(f"{self.log.name}: the information matrix is singular at every heading rate")
        self.params.odometry_rate = np.array([rate[0], rate[1], best[1]])
        return best[2], best[3]

    def _batch(self, walk: "_Walk", values: gtsam.Values, active: np.ndarray, scaled: bool,
               cal: bool) -> tuple[gtsam.Values, float]:
        """One batch LM over the whole graph; the calibration variables read back into params."""
        graph = self.build_graph(len(self.log.times), active, scaled, calibrated=cal)
        r = optimize(graph, values, "lm", max_iterations=self.cfg.smoothing.final_iterations)
        walk.iterations += r.iterations
        if cal:
            self.params.odometry_scale = tuple(float(v) for v in r.values.atPoint3(ODO_KEY))
        if scaled:
            ab = r.values.atPoint2(SCALE_KEY)
            self.params.range_offset, self.params.range_scale = float(ab[0]), float(ab[1])
        return r.values, r.final_error

    # -- 5. covariances and the result -------------------------------------------------------
    def _marginals(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                   landmarks: dict) -> tuple[dict[int, np.ndarray], list[int]]:
        """Marginal covariance of each landmark, and the landmarks the graph does not determine
        (no usable covariance; slam.optimize.marginal_covariances)."""
        if not (self.cfg.marginals and landmarks):
            return {}, []
        from slam.optimize import marginal_covariances
        good, bad = marginal_covariances(graph, values, [L(j) for j in landmarks])
        if bad:  # reported as LandmarkResult.undetermined (no covariance), estimate kept
            print(f"warning: the graph does not determine {len(bad)} landmark(s) (no covariance)", file=sys.stderr)
        return ({j: good[L(j)] for j in landmarks if L(j) in good},
                sorted(j for j in landmarks if L(j) not in good))

    def _result(self, walk: "_Walk", graph, values, error, covariances, timings, seconds) -> LandmarkResult:
        N = len(self.log.times)
        covs, undetermined = covariances
        return LandmarkResult(
            times=self.log.times.copy(), poses=_poses_of(values, N),
            landmarks={j: np.asarray(values.atPoint2(L(j))) for j in walk.landmarks}, covariances=covs,
            noise=replace(self.params), iterations=walk.iterations, final_error=float(error),
            seconds=seconds, timings=timings, factors=graph.size(), uninitialised=sorted(walk.queues),
            history=walk.history, undetermined=undetermined)

    def _profile_command_delay(self, values, active, N, scaled, cal):
        """Maximum likelihood over the execution delay of velocity commands: re-integrate the
        commands with each delay, re-solve warm, keep the delay of the lowest graph error."""
        from slam.datasets.mrclam import command_odometry
        best = None
        its = 0
        for d in self.cfg.odometry.command_delays:
            self.raw_odometry = command_odometry(self.log, float(d))
            graph = self.build_graph(N, active, scaled, calibrated=cal)
            r = optimize(graph, values, "lm", max_iterations=self.cfg.smoothing.final_iterations)
            its += r.iterations
            if best is None or r.final_error < best[0]:
                best = (r.final_error, float(d), r.values)
        self.params.command_delay = best[1]
        self.raw_odometry = command_odometry(self.log, best[1])
        return best[2], its

    # -- EM on the noise parameters -------------------------------------------------------
    def _param_dict(self) -> dict:
        p = self.params
        return {"range_sigma": p.range_sigma, "bearing_sigma": p.bearing_sigma, "w": p.inlier_weight,
                "a": p.range_offset, "b": p.range_scale, "odometry_rate": p.odometry_rate.tolist(),
                "odometry_scale": list(p.odometry_scale), "command_delay": p.command_delay}


def _runs(flags: np.ndarray, min_len: int) -> list[tuple[int, int]]:
    """(first, last) index of each run of >= min_len consecutive True flags."""
    f = np.concatenate([[False], np.asarray(flags, bool), [False]])
    edges = np.flatnonzero(np.diff(f.astype(int)))
    return [(int(a), int(b) - 1) for a, b in zip(edges[::2], edges[1::2]) if b - a >= min_len]


def _reintegrate(start: np.ndarray, end: np.ndarray, odometry: np.ndarray) -> np.ndarray:
    """Poses (n+1, 3) from ``start`` to ``end`` along n odometry steps: the headings turn as the
    odometry, the positions move as it does along them, and the mismatch at ``end`` (heading
    wrapped to the minimal winding, position) is spread linearly over the steps."""
    d = np.array(odometry, dtype=float).reshape(-1, 3)
    if len(d):
        d[:, 2] += wrap_angle(end[2] - start[2] - d[:, 2].sum()) / len(d)
    p = compose_chain(start, d)
    p[:, :2] += (np.arange(len(p)) / max(len(d), 1))[:, None] * (end[:2] - p[-1, :2])
    return p


def lag1_autocorrelation(r: np.ndarray, groups: np.ndarray) -> float:
    """Pooled lag-1 autocorrelation of residuals r along each group's sequence (r in time order
    within each group, e.g. a landmark's readings): with x = r minus its group's mean,
    rho = sum x_k x_{k+1} / sum x_k^2 over consecutive pairs of the same group, clipped to
    [0, 0.99] (no deflation for negative correlation); 0 when no group has two readings."""
    r, groups = np.asarray(r, float).ravel(), np.asarray(groups).ravel()
    if r.shape != groups.shape:
        raise ValueError(f"r, groups: lengths differ ({r.size} vs {groups.size})")
    order = np.argsort(groups, kind="stable")
    r, groups = r[order], groups[order]
    _, inv = np.unique(groups, return_inverse=True)
    x = r - (np.bincount(inv, r) / np.bincount(inv))[inv]
    same = groups[1:] == groups[:-1]
    den = float(np.sum(x ** 2))
    if not same.any() or den <= 0:
        return 0.0
    return float(np.clip(np.sum(x[1:][same] * x[:-1][same]) / den, 0.0, 0.99))


def _poses_of(values: gtsam.Values, n: int) -> np.ndarray:
    out = np.empty((n, 3))
    for i in range(n):
        p = values.atPose2(X(i))
        out[i] = (p.x(), p.y(), p.theta())
    return out


def run_landmark_slam(log: LandmarkLog, config: LandmarkConfig | None = None) -> LandmarkResult:
    """The pipeline on a log: ``LandmarkSLAM(log, config).run()``."""
    return LandmarkSLAM(log, config).run()


# ----------------------------------------------------------------------------- defaults per kind of log
# heading rates (rad per sqrt(s)) profiled on Plaza logs: a log-spaced grid over 1.5 decades around
# 0.01 (the per-step floor of 1e-3 rad makes the lowest ones equal at 10 Hz)
PLAZA_HEADING_RATES = (0.002, 0.005, 0.01, 0.02, 0.05)


def suggested_config(log: LandmarkLog, **overrides) -> LandmarkConfig:
    """The defaults of the log's kind (slam.datasets.registry: plaza, mrclam, victoria), one set
    for every log of that kind and every sensor; ``overrides`` (LandmarkConfig fields) win.

    MR.CLAM: ranges from a monocular camera (the barcode tube's apparent size), i.e. depths along
    the optical axis (``range_model="depth"``, ``depth_range_factor``; pinhole physics, the same for
    every robot); velocity-command odometry (rate per sqrt(s) (0.01, 0.005, 0.03); EM on the data at the
    converged estimate agrees: benchmarks/outlier_stress.py), calibrated odometry scales and
    command delay (profile likelihood), iSAM2 front end over chunks of 20 keyframes (not run by
    mixture-adaptive: ``adaptive_walk`` with the nominal mixture helps robot 1 range-only, 0.82 ->
    0.35 m, but costs robots 2 and 3, 0.29 -> 0.80 and 0.33 -> 0.80 m; BENCHMARKS.md). Victoria:
    the file's own sigmas. Plaza: the range scale is a variable (ranges read ~7 % long), the
    fixed-noise front end uses the Gaussian-uniform mixture (Cauchy lets the long ranges bend the
    early map), and the odometry heading rate is chosen by marginal likelihood over
    ``PLAZA_HEADING_RATES`` after EM (from 0.01 rad/sqrt(s), the grid's middle; no ground truth)."""
    kind = _kind_of(log)
    kw: dict = {}
    if kind == "mrclam":
        kw.update(range_sigma=0.1, bearing_sigma=0.03, odometry_rate=(0.01, 0.005, 0.03), chunk=20, frontend="isam2",
                  range_model="depth",
                  estimate_range_scale=False, calibrate_odometry=True, command_delays=(0.0, 0.1, 0.2, 0.3),
                  init_min_obs=6, init_max_std=0.5, init_min_spread=0.2)
    elif kind == "plaza":
        kw.update(frontend_noise="mixture", odometry_rate=(0.05, 0.02, 0.01), heading_rates=PLAZA_HEADING_RATES)
    elif kind == "victoria":
        kw.update(range_sigma=log.range_sigma or 0.6, bearing_sigma=log.bearing_sigma or 0.2,
                  odometry_rate=(1.0, 1.0, 1.0), estimate_range_scale=False,
                  frontend="isam2", chunk=100)
    kw.update({k: v for k, v in overrides.items() if v is not None})
    return LandmarkConfig.of(**kw)


def _kind_of(log: LandmarkLog) -> str:
    """plaza | mrclam | victoria | other, from the log's name (set by its reader)."""
    for kind in ("plaza", "mrclam", "victoria"):
        if log.name.startswith(kind):
            return kind
    return "other"
