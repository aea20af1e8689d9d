"""Likelihood-field scan factors for Pose2: scan-to-map and scan-to-scan, vectorised over beams.

The density is the end-point model of Thrun, Burgard & Fox (2005), table 6.3
(``likelihood_field_range_finder_model``), as implemented by ``factors.fields.EndPointModel``
(hit Gaussian on the end point's distance d to the nearest obstacle, mixed with the uniform
term through ``factors.mixture.log_mixture``; max-range beams skipped)::

    p(z_k | x, m) = z_hit N(d_k; 0, sigma^2) + z_rand u,      d_k = D(T(x) p_k)

with ``D`` the bilinear distance field (``factors.fields.DistanceField``) and p_k the end point
of beam k in the robot frame (sensor offset applied).

Whitened error (the design of this module)
------------------------------------------
GTSAM minimises 0.5 ||e||^2. We want that to be the tempered negative log-likelihood, so
each used beam gets the residual

    e_k = sqrt(2 alpha rho_k),     rho_k = log p(0) - log p(z_k | x, m)  >= 0

(p(0) = the density's maximum, at d = 0), hence  0.5 ||e||^2 = -alpha sum_k log p_k + const
exactly: LM's step acceptance sees the true mixture, not a quadratic approximation. Its
Jacobian is

    de_k/dx = alpha gamma_k d_k / (sigma^2 e_k) * dd_k/dx

(gamma_k = inlier responsibility, the IRLS weight). For d_k -> 0, rho_k ~ gamma_0 d_k^2/(2 sigma^2)
and the ratio tends to sqrt(alpha gamma_0)/sigma, which we use below a tiny threshold (no 0/0).
In Gauss-Newton, J^T J = sum_k (alpha gamma_k d_k / (sigma^2 e_k))^2 grad d grad d^T: an outlier
beam (gamma_k -> 0) drops out, an inlier beam weighs ~ alpha gamma_k / sigma^2 as in IRLS.

Tangent convention: gtsam's Pose2 retraction, body-frame (v_x, v_y, omega). For a robot-frame
point p and pose (R, t): d(R p + t)/dv = R, d(R p + t)/domega = R (-p_y, p_x)^T.

Tempering ``alpha`` in (0, 1] (beams are not independent) and beam ``subsample`` (every k-th
beam) are both available; the noise model is Unit of dimension = number of used beams.
"""
from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from factors.custom import ScanPairCore, SensorFactor, register
from factors.fields import DistanceField, EndPointModel
from factors.validate import as_finite, positive_scalar, same_length

_TINY_E = 1e-9


# ---------------------------------------------------------------------- beams -> points
def scan_points(ranges, angles, *, max_range: float, min_range: float = 0.0, subsample: int = 1,
                sensor_offset=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Robot-frame end points (n, 2) of the used beams: every ``subsample``-th beam with
    min_range < z < max_range (max-range / no-return beams are skipped, Thrun table 6.3 line 3).

    ``sensor_offset`` = (x_s, y_s, theta_s) of the laser in the robot frame.
    """
    r = as_finite("ranges", ranges, nonnegative=True, nonempty=True, ndim=1)
    a = as_finite("angles", angles, nonempty=True, ndim=1)
    same_length(ranges=r, angles=a)
    max_range = positive_scalar("max_range", max_range)
    k = int(subsample)
    if k < 1 or k != subsample:
        raise ValueError(f"subsample: must be an integer >= 1, got {subsample!r}")
    off = as_finite("sensor_offset", sensor_offset, ndim=1)
    if off.shape != (3,):
        raise ValueError(f"sensor_offset: expected (x_s, y_s, theta_s), got shape {off.shape}")
    r, a = r[::k], a[::k]
    used = (r < max_range) & (r > min_range)
    r, a = r[used], a[used] + off[2]
    # laser origin in the robot frame + beam end point
    return np.stack([off[0] + r * np.cos(a), off[1] + r * np.sin(a)], axis=1) if r.size else np.zeros((0, 2))


def _transform(x: float, y: float, th: float, pts: np.ndarray) -> np.ndarray:
    c, s = np.cos(th), np.sin(th)
    out = np.empty_like(pts)
    px, py = pts[:, 0], pts[:, 1]
    out[:, 0] = c * px - s * py + x
    out[:, 1] = s * px + c * py + y
    return out


def _pose_tuple(p) -> tuple[float, float, float]:
    if isinstance(p, gtsam.Pose2):
        return p.x(), p.y(), p.theta()
    a = np.asarray(p, dtype=float).reshape(-1)
    if a.shape != (3,) or not np.isfinite(a).all():
        raise ValueError(f"pose: expected finite (x, y, theta), got {p!r}")
    return float(a[0]), float(a[1]), float(a[2])


# ---------------------------------------------------------------------- whitened residual
class EndPointResidual:
    """Per-beam whitened residual e = sqrt(2 alpha (log p(0) - log p(d))) of an end-point model."""

    def __init__(self, model: EndPointModel, alpha: float = 1.0) -> None:
        self.model = model
        self.alpha = positive_scalar("alpha", alpha)
        if self.alpha > 1.0:
            raise ValueError(f"alpha: tempering exponent must be in (0, 1], got {alpha}")
        lp0, _, g0 = model.logpdf_and_grad(np.zeros(1))
        self.log_p0 = float(lp0[0])
        self._lim_scale = np.sqrt(self.alpha) / model.sigma_hit

    @classmethod
    def make(cls, sigma: float = 0.05, z_hit: float = 0.9, max_dist: float = 0.5,
             range_max: float = 80.0, alpha: float = 1.0) -> "EndPointResidual":
        """End-point model with z_rand = 1 - z_hit (max-range beams are skipped, z_max = 0)."""
        return cls(EndPointModel(sigma_hit=sigma, z_hit=z_hit, z_rand=1.0 - z_hit, max_dist=max_dist,
                                 range_max=range_max, z_max=0.0, normalized=True), alpha)

    def __call__(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(e, de/dd, log p) for distances d."""
        lp, dlp, gamma = self.model.logpdf_and_grad(d)
        rho = self.log_p0 - lp
        np.maximum(rho, 0.0, out=rho)
        e = np.sqrt(2.0 * self.alpha * rho)
        small = e < _TINY_E
        de = -self.alpha * dlp / np.where(small, 1.0, e)
        if small.any():
            de = np.where(small, self._lim_scale * np.sqrt(gamma), de)
        return e, de, lp

    def nll(self, d: np.ndarray) -> float:
        """-alpha sum log p(d): the tempered negative log-likelihood."""
        return -self.alpha * float(self.model.logpdf_and_grad(d)[0].sum())


# ---------------------------------------------------------------------- scan-to-map
class ScanToMap:
    """The numeric core of the scan-to-map factor: error vector and body-frame Jacobian."""

    def __init__(self, field: DistanceField, points: np.ndarray, residual: EndPointResidual,
                 scale: np.ndarray | None = None) -> None:
        pts = as_finite("points", points, ndim=2)
        if pts.shape[1] != 2:
            raise ValueError(f"points: expected shape (n, 2), got {pts.shape}")
        if pts.shape[0] == 0:
            raise ValueError("points: scan has no usable beam (all max-range or subsampled away)")
        self.field = field
        self.points = np.ascontiguousarray(pts)
        self.residual = residual
        self.scale = None
        if scale is not None:   # per-beam s_k = sigma / sigma_k: beam k's distance in units of its own sigma
            sc = as_finite("scale", scale, ndim=1)
            if sc.shape != (pts.shape[0],) or (sc <= 0).any():
                raise ValueError(f"scale: expected {pts.shape[0]} positive values, got shape {sc.shape}")
            self.scale = sc

    def _distances(self, pw: np.ndarray, gradient: bool = False):
        """Field distances of world points pw (times ``scale``), and their gradients (also scaled)."""
        d, g = self.field.interpolate(pw, check=False)
        if self.scale is not None:
            d = d * self.scale
            g = g * self.scale[:, None] if gradient else g
        return d, g

    @classmethod
    def from_scan(cls, field: DistanceField, ranges, angles, *, max_range: float, sigma: float = 0.05,
                  z_hit: float = 0.9, alpha: float = 1.0, subsample: int = 1, min_range: float = 0.0,
                  sensor_offset=(0.0, 0.0, 0.0)) -> "ScanToMap":
        """The core of one raw scan (ranges, angles) against ``field`` (see scan_points)."""
        pts = scan_points(ranges, angles, max_range=max_range, min_range=min_range, subsample=subsample,
                          sensor_offset=sensor_offset)
        return cls(field, pts, EndPointResidual.make(sigma, z_hit, field.max_dist, max_range, alpha))

    def factor(self, key: int) -> gtsam.CustomFactor:
        """The gtsam factor on one Pose2 key (a factors.custom.SensorFactor)."""
        return make_scan_to_map_factor(key, self)

    def __repr__(self) -> str:
        m = self.residual.model
        return (f"{type(self).__name__}({self.dim} points, field {self.field.shape[1]}x{self.field.shape[0]} "
                f"@ {self.field.resolution:g} m, sigma={m.sigma_hit:.6g}, z_hit={m.z_hit:.6g}, "
                f"alpha={self.residual.alpha:.6g})")

    @property
    def dim(self) -> int:
        """Rows of the error: one per used beam."""
        return self.points.shape[0]

    def error_vector(self, pose, jacobian: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """Whitened error e (n,) and de/dxi (n, 3) for the Pose2 body tangent xi = (v_x, v_y, omega)."""
        x, y, th = _pose_tuple(pose)
        pw = _transform(x, y, th, self.points)
        d, g = self._distances(pw, gradient=jacobian)
        e, de, _ = self.residual(d)
        if not jacobian:
            return e, None
        c, s = np.cos(th), np.sin(th)
        gbx = c * g[:, 0] + s * g[:, 1]          # R^T grad d
        gby = -s * g[:, 0] + c * g[:, 1]
        J = np.empty((e.size, 3))
        J[:, 0] = de * gbx
        J[:, 1] = de * gby
        J[:, 2] = de * (gby * self.points[:, 0] - gbx * self.points[:, 1])
        return e, J

    def nll(self, pose) -> float:
        """-alpha sum_k log p(z_k | x, m) (no constant dropped)."""
        x, y, th = _pose_tuple(pose)
        d, _ = self._distances(_transform(x, y, th, self.points))
        return self.residual.nll(d)

    def inlier_fraction(self, pose) -> float:
        """Mean inlier responsibility gamma over the used beams (a match-quality score in [0, 1])."""
        x, y, th = _pose_tuple(pose)
        d, _ = self._distances(_transform(x, y, th, self.points))
        return float(self.residual.model.logpdf_and_grad(d)[2].mean())


def _check_jacobian(J: np.ndarray, rows: int, name: str) -> np.ndarray:
    if J.shape != (rows, 3):  # a wrong shape here would crash or silently corrupt gtsam
        raise RuntimeError(f"{name}: Jacobian shape {J.shape}, expected {(rows, 3)}")
    return J


def scan_to_map_factor(key: int, field: DistanceField, ranges, angles, *, max_range: float,
                       sigma: float = 0.05, z_hit: float = 0.9, alpha: float = 1.0,
                       subsample: int = 1, min_range: float = 0.0,
                       sensor_offset=(0.0, 0.0, 0.0)) -> gtsam.CustomFactor:
    """Scan-to-map factor on one Pose2: 0.5||e||^2 = -alpha sum_k log p(z_k | x, m) + const."""
    return make_scan_to_map_factor(key, ScanToMap.from_scan(
        field, ranges, angles, max_range=max_range, sigma=sigma, z_hit=z_hit, alpha=alpha,
        subsample=subsample, min_range=min_range, sensor_offset=sensor_offset))


def make_scan_to_map_factor(key: int, core: ScanToMap) -> gtsam.CustomFactor:
    """Wrap a ScanToMap core as a gtsam.CustomFactor (Unit noise of dimension core.dim)."""
    n = core.dim

    def error_func(this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
        pose = values.atPose2(this.keys()[0])
        e, J = core.error_vector(pose, jacobian=H is not None)
        if H is not None:
            H[0] = _check_jacobian(J, n, "scan_to_map_factor")
        return e

    return SensorFactor(gtsam.noiseModel.Unit.Create(n), [key], "scan_to_map_2d", {"core": core}, error_func)


# ---------------------------------------------------------------------- scan-to-scan
class ScanToScan(ScanPairCore):
    """Field of the first scan's end points (first robot frame) scoring the second scan.

    error(x1, x2) = ScanToMap(field_1, points_2).error(x1^-1 x2); Jacobians by the chain rule
    through gtsam's between: d(x1^-1 x2)/dx1 = -Ad((x1^-1 x2)^-1), d/dx2 = I.
    """

    def __init__(self, points_first: np.ndarray, points_second: np.ndarray, residual: EndPointResidual,
                 resolution: float = 0.03, field: DistanceField | None = None) -> None:
        p1 = as_finite("points_first", points_first, ndim=2)
        if p1.shape[0] == 0 or p1.shape[1] != 2:
            raise ValueError(f"points_first: expected a non-empty (n, 2) array, got shape {p1.shape}")
        if field is None:
            md = residual.model.max_dist
            field = DistanceField.from_points(p1, resolution, margin=md, max_dist=md)
        self.inner = ScanToMap(field, points_second, residual)

    @classmethod
    def from_field(cls, field: DistanceField, points_second: np.ndarray, residual: EndPointResidual) -> "ScanToScan":
        """The core for a field already built in the first scan's frame."""
        self = cls.__new__(cls)
        self.inner = ScanToMap(field, points_second, residual)
        return self

    @property
    def residual(self) -> EndPointResidual:
        """The per-beam whitened residual (end-point model and tempering)."""
        return self.inner.residual

    @classmethod
    def from_scans(cls, ranges1, angles1, ranges2, angles2, *, max_range: float, sigma: float = 0.05,
                   z_hit: float = 0.9, alpha: float = 1.0, subsample: int = 1, min_range: float = 0.0,
                   resolution: float = 0.03, max_dist: float = 0.5, sensor_offset=(0.0, 0.0, 0.0)) -> "ScanToScan":
        """The core of two raw scans: the field of scan 1's end points scores scan 2."""
        p1 = scan_points(ranges1, angles1, max_range=max_range, min_range=min_range, sensor_offset=sensor_offset)
        p2 = scan_points(ranges2, angles2, max_range=max_range, min_range=min_range, subsample=subsample,
                         sensor_offset=sensor_offset)
        return cls(p1, p2, EndPointResidual.make(sigma, z_hit, max_dist, max_range, alpha), resolution)

    def factor(self, key1: int, key2: int) -> gtsam.CustomFactor:
        """The gtsam factor on two Pose2 keys (a factors.custom.SensorFactor)."""
        return make_scan_to_scan_factor(key1, key2, self)

    def error_vector(self, pose1, pose2, jacobian: bool = True):
        """(e, de/dxi_1, de/dxi_2) at poses x1, x2 (Pose2 or (x, y, theta))."""
        p1 = pose1 if isinstance(pose1, gtsam.Pose2) else gtsam.Pose2(*_pose_tuple(pose1))
        p2 = pose2 if isinstance(pose2, gtsam.Pose2) else gtsam.Pose2(*_pose_tuple(pose2))
        rel = p1.between(p2)
        e, Jr = self.inner.error_vector(rel, jacobian)
        if not jacobian:
            return e, None, None
        J1 = -Jr @ rel.inverse().AdjointMap()
        return e, J1, Jr

    def nll(self, pose1, pose2) -> float:
        """-alpha sum_k log p of the second scan's beams at the relative pose x1^-1 x2."""
        p1 = pose1 if isinstance(pose1, gtsam.Pose2) else gtsam.Pose2(*_pose_tuple(pose1))
        p2 = pose2 if isinstance(pose2, gtsam.Pose2) else gtsam.Pose2(*_pose_tuple(pose2))
        return self.inner.nll(p1.between(p2))


def scan_to_scan_factor(key1: int, key2: int, ranges1, angles1, ranges2, angles2, *, max_range: float,
                        sigma: float = 0.05, z_hit: float = 0.9, alpha: float = 1.0, subsample: int = 1,
                        min_range: float = 0.0, resolution: float = 0.03, max_dist: float = 0.5,
                        sensor_offset=(0.0, 0.0, 0.0)) -> gtsam.CustomFactor:
    """Scan-to-scan factor on two Pose2 keys (likelihood field of scan 1 scores scan 2)."""
    return make_scan_to_scan_factor(key1, key2, ScanToScan.from_scans(
        ranges1, angles1, ranges2, angles2, max_range=max_range, sigma=sigma, z_hit=z_hit, alpha=alpha,
        subsample=subsample, min_range=min_range, resolution=resolution, max_dist=max_dist,
        sensor_offset=sensor_offset))


def make_scan_to_scan_factor(key1: int, key2: int, core: ScanToScan) -> gtsam.CustomFactor:
    """Wrap a ScanToScan core as a gtsam factor on two Pose2 keys (Unit noise of dimension core.dim)."""
    if key1 == key2:  # gtsam would build a Jacobian with two blocks for one variable
        raise ValueError(f"key2: must differ from key1, both are {key1}")
    n = core.dim

    def error_func(this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
        k = this.keys()
        e, J1, J2 = core.error_vector(values.atPose2(k[0]), values.atPose2(k[1]), jacobian=H is not None)
        if H is not None:
            H[0] = _check_jacobian(J1, n, "scan_to_scan_factor")
            H[1] = _check_jacobian(J2, n, "scan_to_scan_factor")
        return e

    return SensorFactor(gtsam.noiseModel.Unit.Create(n), [key1, key2], "scan_to_scan_2d", {"core": core},
                        error_func)


register("scan_to_map_2d", lambda keys, noise_model, core: make_scan_to_map_factor(keys[0], core))
register("scan_to_scan_2d", lambda keys, noise_model, core: make_scan_to_scan_factor(keys[0], keys[1], core))


# ---------------------------------------------------------------------- matching
@dataclass
class MatchResult:
    pose: np.ndarray        # (3,) x y theta
    covariance: np.ndarray  # (3, 3) inverse Gauss-Newton Hessian of the tempered NLL (body frame)
    nll: float
    iterations: int
    inlier_fraction: float


def refine(core: ScanToMap, pose0, iterations: int = 30, tol: float = 1e-5, step_tol: float = 2e-4) -> MatchResult:
    """Levenberg-Marquardt on one scan-to-map core (3 unknowns, numpy): the per-pair optimisation.

    Steps are applied with the Pose2 retraction (body frame) and accepted only if the true
    tempered NLL (0.5||e||^2) decreases; stops when an accepted step is below ``step_tol``
    (m / rad) or decreases the cost by less than ``tol`` relatively.
    Covariance = (J^T J)^-1 at the optimum.
    """
    pose = gtsam.Pose2(*_pose_tuple(pose0))
    e, J = core.error_vector(pose)
    cost = 0.5 * float(e @ e)
    lam = 1e-4
    it = 0
    for it in range(1, iterations + 1):
        A = J.T @ J
        b = -J.T @ e
        improved = False
        for _ in range(6):
            dx = np.linalg.solve(A + lam * (np.diag(np.diag(A)) + 1e-9 * np.eye(3)), b)
            cand = pose.retract(dx)
            e2, J2 = core.error_vector(cand)
            c2 = 0.5 * float(e2 @ e2)
            if c2 <= cost:
                pose, e, J = cand, e2, J2
                done = cost - c2 < tol * abs(cost) or np.abs(dx).max() < step_tol
                cost = c2
                lam = max(lam * 0.3, 1e-7)
                improved = True
                break
            lam *= 10.0
        if not improved or done:
            break
    A = J.T @ J
    try:
        cov = np.linalg.inv(A + 1e-9 * np.eye(3))
    except np.linalg.LinAlgError:
        cov = np.eye(3) * 1e6
    return MatchResult(np.array([pose.x(), pose.y(), pose.theta()]), cov,
                       core.residual.log_p0 * -core.residual.alpha * core.dim + cost, it,
                       core.inlier_fraction(pose))


class ScoreGrid:
    """Per-cell log-likelihood log p(d) of a distance field, for correlative (grid) search.

    Lookups are nearest-cell; the table is padded so that out-of-grid points score as d = max_dist.
    """

    def __init__(self, field: DistanceField, model: EndPointModel, pad: int = 0) -> None:
        self.floor = float(model.logpdf_and_grad(np.array([field.max_dist]))[0][0])
        self.pad = pad
        self.table = np.full((field.shape[0] + 2 * (pad + 1), field.shape[1] + 2 * (pad + 1)), self.floor)
        near = field.distance < field.max_dist      # the rest of the field is clamped: the floor
        inner = self.table[pad + 1:pad + 1 + field.shape[0], pad + 1:pad + 1 + field.shape[1]]
        inner[near] = model.logpdf_and_grad(field.distance[near])[0]
        self.res = field.resolution
        self.origin = field.origin - (pad + 1) * field.resolution
        self.h, self.w = self.table.shape
        self.flat = self.table.ravel()


def check_search_args(points, window_xy, window_th, step_th) -> tuple[np.ndarray, float, float, float]:
    """Checked (points (n, 2), window_xy, window_th, step_th) of a correlative lattice search."""
    pts = as_finite("points", points, ndim=2, nonempty=True)
    if pts.shape[1] != 2:
        raise ValueError(f"points: expected shape (n, 2), got {pts.shape}")
    window_xy = float(as_finite("window_xy", window_xy, nonnegative=True, ndim=0))
    window_th = float(as_finite("window_th", window_th, nonnegative=True, ndim=0))
    return pts, window_xy, window_th, positive_scalar("step_th", step_th)


def lattice_scores(grid: ScoreGrid, points: np.ndarray, center, *, window_xy: float, window_th: float,
                   step_th: float, step_cells: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """sum_k log p(d_k) of ``points`` at every pose of a (theta, y, x) lattice around ``center``.

    x, y offsets are ``step_cells`` grid cells in the grid frame (integer shifts: one gather per
    theta, vectorised over offsets and beams); theta rotates about the center's origin.
    Returns (thetas (T,), dx (M,), dy (M,), scores (T, M)).
    """
    pts, window_xy, window_th, step_th = check_search_args(points, window_xy, window_th, step_th)
    if int(step_cells) != step_cells or step_cells < 1:
        raise ValueError(f"step_cells: must be an integer >= 1, got {step_cells!r}")
    step_cells = int(step_cells)
    cx, cy, cth = _pose_tuple(center)
    nth = int(np.floor(window_th / step_th))
    ths = cth + step_th * np.arange(-nth, nth + 1)
    ncell = int(np.floor(window_xy / (grid.res * step_cells)))
    offs = step_cells * np.arange(-ncell, ncell + 1)
    oy, ox = np.meshgrid(offs, offs, indexing="ij")
    off_flat = (oy * grid.w + ox).ravel()                      # (M,)
    inv = 1.0 / grid.res
    lim = ncell * step_cells
    out = np.empty((ths.size, off_flat.size))
    c, s = np.cos(ths)[:, None], np.sin(ths)[:, None]
    jj = np.floor((c * pts[:, 0] - s * pts[:, 1] + cx - grid.origin[0]) * inv).astype(np.intp)   # (T, n)
    ii = np.floor((s * pts[:, 0] + c * pts[:, 1] + cy - grid.origin[1]) * inv).astype(np.intp)
    chunk = max(1, _LATTICE_CHUNK // max(1, off_flat.size * pts.shape[0]))   # thetas per gather
    for t0 in range(0, ths.size, chunk):
        i, j = ii[t0:t0 + chunk], jj[t0:t0 + chunk]
        out[t0:t0 + chunk] = grid.flat[shifted_cells(grid, i[:, None, :], j[:, None, :], oy.ravel(), ox.ravel(),
                                                     cells_inside(grid, i, j, lim))].sum(axis=-1)
    return ths, ox.ravel() * grid.res, oy.ravel() * grid.res, out


_LATTICE_CHUNK = 1 << 16        # entries (thetas x offsets x points) gathered at once by lattice_scores


def cells_inside(grid: ScoreGrid, i: np.ndarray, j: np.ndarray, lim: int) -> bool:
    """Every cell (i, j) shifted by up to ``lim`` cells stays inside the table."""
    return bool(i.min() >= lim and j.min() >= lim and i.max() <= grid.h - 1 - lim and j.max() <= grid.w - 1 - lim)


def shifted_cells(grid: ScoreGrid, i: np.ndarray, j: np.ndarray, oy: np.ndarray, ox: np.ndarray,
                  inside: bool) -> np.ndarray:
    """Flat table index (M, n) of cell (i + oy[m], j + ox[m]) of every point n (i, j: (n,) or
    (M, n); (T, 1, n) for T rotations at once: (T, M, n)), clamped to the table: its border rows and columns hold the floor score, which is the
    score of every cell beyond it, so the lookup is exact for points anywhere. ``inside``
    (``cells_inside``, the usual case): no clamp needed, one add per entry."""
    if inside:
        return (i * grid.w + j) + (oy * grid.w + ox)[:, None]
    return np.clip(i + oy[:, None], 0, grid.h - 1) * grid.w + np.clip(j + ox[:, None], 0, grid.w - 1)


def correlative_search(grid: ScoreGrid, points: np.ndarray, center, *, window_xy: float, window_th: float,
                       step_th: float, step_cells: int = 1, top: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Exhaustive search over a (theta, x, y) lattice around ``center`` scoring sum_k log p(d_k)
    (see :func:`lattice_scores`). Returns (poses (top, 3), scores (top,)), best first."""
    cx, cy, _ = _pose_tuple(center)
    ths, dx, dy, sc = lattice_scores(grid, points, center, window_xy=window_xy, window_th=window_th,
                                     step_th=step_th, step_cells=step_cells)
    flat = sc.ravel()
    top = min(top, flat.size)
    k = np.argpartition(-flat, top - 1)[:top]
    k = k[np.argsort(-flat[k])]
    ti, mi = np.unravel_index(k, sc.shape)
    poses = np.stack([cx + dx[mi], cy + dy[mi], ths[ti]], axis=1)
    return poses, flat[k]


def lattice_covariance(grid: ScoreGrid, points: np.ndarray, pose, *, window_xy: float, window_th: float,
                       step_th: float, step_cells: int = 1, alpha: float = 1.0) -> np.ndarray:
    """Covariance of the pose posterior over a lattice around ``pose`` (Olson 2009, correlative
    scan matching): weights w_i ∝ exp(alpha * (score_i - max)), Σ = Σ_i w_i (x_i - μ)(x_i - μ)^T.

    Returned in the Pose2 body tangent (v_x, v_y, omega) of ``pose``. A flat ridge of the score
    (a corridor) shows up as a large variance along it: the test for ambiguous matches.
    """
    alpha = positive_scalar("alpha", alpha)
    x, y, th0 = _pose_tuple(pose)
    ths, dx, dy, sc = lattice_scores(grid, points, pose, window_xy=window_xy, window_th=window_th,
                                     step_th=step_th, step_cells=step_cells)
    w = np.exp(alpha * (sc - sc.max()))
    w /= w.sum()
    wt = w.sum(axis=1)                                         # (T,)
    wm = w.sum(axis=0)                                         # (M,)
    mx, my, mt = wm @ dx, wm @ dy, wt @ (ths - th0)
    X = np.stack([np.broadcast_to(dx - mx, sc.shape), np.broadcast_to(dy - my, sc.shape),
                  np.broadcast_to((ths - th0 - mt)[:, None], sc.shape)], axis=-1).reshape(-1, 3)
    cov = (X * w.reshape(-1, 1)).T @ X
    c, s = np.cos(th0), np.sin(th0)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return R.T @ cov @ R
