"""Landmark positions from ranges or bearings: closed forms and least squares.

Closed forms (the lectures' triangulation):
- two distances: with beacon 1 at the origin and beacon 2 at (a, 0),
  x = (a^2 + d1^2 - d2^2) / (2a), y = +-sqrt(d1^2 - x^2)  (both solutions returned, world frame);
- two bearings: the triangle (p1, p2, landmark) has the baseline a and the angles alpha, beta at
  its ends; the law of sines / cosines gives the distance from p1: d1 = a sin(beta) / sin(alpha + beta).
Least squares:
- trilateration from n >= 3 beacons: linearised system 2 b_i . p - |p|^2 = |b_i|^2 - d_i^2 solved for
  (x, y, |p|^2), then Gauss-Newton on ||p - b_i|| - d_i;
- intersection of n >= 2 rays: sum_i (I - u_i u_i^T)(p - o_i) = 0, then Gauss-Newton on the wrapped
  bearing errors;
- intersection of n >= 2 depth lines (a camera's depth along its optical axis u_i: u_i . (p - o_i)
  = z_i, linear in p, solved exactly by weighted least squares).
Degenerate geometry (collinear beacons, parallel rays, inconsistent distances, too few inputs) raises
``DegenerateGeometryError`` (a ValueError), never NaN. Each least-squares result carries a
conditioning figure (GDOP and the smallest singular value of the Jacobian) so a pipeline can wait
for good geometry before it uses the point.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from factors.detection import wrap_angle
from factors.validate import as_finite, positive_scalar, same_length

__all__ = ["DegenerateGeometryError", "Triangulation", "two_distances", "two_bearings",
           "trilaterate", "intersect_rays", "intersect_depths", "invert_range_bearing", "wrap_angle"]

REL_TOL = 1e-9   # relative tolerance for tangency / parallelism tests
COLLINEAR_TOL = 1e-6  # smallest/largest singular value of centred beacon positions below this: collinear


class DegenerateGeometryError(ValueError):
    """The geometry does not determine the point (collinear beacons, parallel rays, inconsistent ranges)."""


@dataclass(frozen=True)
class Triangulation:
    """A least-squares point with its conditioning.

    ``gdop``: sqrt(trace((J^T J)^-1)) of the unit-weight measurement Jacobian (metres per metre of
    range error, or metres per radian of bearing error); ``sigma_min``: smallest singular value of
    J; ``rms``: residual RMS at the solution (m or rad); ``iterations``: Gauss-Newton steps taken.
    """
    point: np.ndarray
    gdop: float
    sigma_min: float
    rms: float
    iterations: int


def _point(name: str, p) -> np.ndarray:
    a = as_finite(name, p, ndim=1)
    if a.shape != (2,):
        raise ValueError(f"{name}: expected a 2-vector, got shape {a.shape}")
    return a


def two_distances(b1, b2, d1: float, d2: float) -> tuple[np.ndarray, np.ndarray]:
    """Both points at distance d1 from beacon b1 and d2 from b2 (world frame).

    In the frame with b1 at the origin and b2 on the x axis at distance a:
    x = (a^2 + d1^2 - d2^2) / (2a), y = +-sqrt(d1^2 - x^2). Returns (left, right) of the b1->b2 line;
    at tangency both are the same point. Raises DegenerateGeometryError when b1 == b2 or the circles
    do not meet (d1 + d2 < a or |d1 - d2| > a).
    """
    b1, b2 = _point("b1", b1), _point("b2", b2)
    d = as_finite("d1, d2", [d1, d2], nonnegative=True)
    d1, d2 = float(d[0]), float(d[1])
    ab = b2 - b1
    a = float(np.hypot(*ab))
    scale = max(a, d1, d2, 1.0)
    if a <= REL_TOL * scale:
        raise DegenerateGeometryError("two_distances: the two beacons coincide (baseline a = 0)")
    x = (a * a + d1 * d1 - d2 * d2) / (2.0 * a)
    y2 = d1 * d1 - x * x
    if y2 < -1e-9 * scale * scale:
        kind = "d1 + d2 < a" if d1 + d2 < a else "|d1 - d2| > a"
        raise DegenerateGeometryError(
            f"two_distances: inconsistent distances ({kind}: d1={d1:g}, d2={d2:g}, a={a:g}); the circles do not meet")
    y = float(np.sqrt(max(y2, 0.0)))
    ex = ab / a
    ey = np.array([-ex[1], ex[0]])
    return b1 + x * ex + y * ey, b1 + x * ex - y * ey


def two_bearings(p1, theta1: float, p2, theta2: float) -> np.ndarray:
    """Intersection of the rays from p1 and p2 with world-frame directions theta1, theta2.

    Law of sines on the triangle (p1, p2, landmark): alpha, beta are the interior angles at p1 and p2,
    d1 = a sin(beta) / sin(alpha + beta) is the distance from p1. Raises DegenerateGeometryError for
    a zero baseline, parallel rays, or rays that meet behind an observer.
    """
    p1, p2 = _point("p1", p1), _point("p2", p2)
    t = as_finite("theta1, theta2", [theta1, theta2])
    ab = p2 - p1
    a = float(np.hypot(*ab))
    if a <= REL_TOL * max(1.0, float(np.abs(p1).max()), float(np.abs(p2).max())):
        raise DegenerateGeometryError("two_bearings: the two observers coincide (baseline a = 0)")
    base = np.arctan2(ab[1], ab[0])
    alpha = float(wrap_angle(t[0] - base))         # signed angle at p1 from the baseline to ray 1
    beta = float(wrap_angle(base + np.pi - t[1]))  # signed angle at p2 from the reversed baseline to ray 2
    if abs(np.sin(t[1] - t[0])) <= 1e-9:
        raise DegenerateGeometryError("two_bearings: parallel rays (no intersection)")
    if alpha * beta <= 0 or abs(alpha) + abs(beta) >= np.pi:
        raise DegenerateGeometryError("two_bearings: the rays meet behind an observer (no forward intersection)")
    d1 = a * np.sin(abs(beta)) / np.sin(abs(alpha) + abs(beta))
    return p1 + d1 * np.array([np.cos(t[0]), np.sin(t[0])])


def _weights(w, n: int) -> np.ndarray:
    if w is None:
        return np.ones(n)
    w = as_finite("weights", w, positive=True, ndim=1)
    same_length(weights=w, measurements=np.empty(n))
    return w


def _conditioning(J: np.ndarray) -> tuple[float, float]:
    s = np.linalg.svd(J, compute_uv=False)
    smin = float(s[-1])
    gdop = float(np.sqrt(np.sum(1.0 / s ** 2))) if smin > 0 else float("inf")
    return gdop, smin


def _gauss_newton(p: np.ndarray, residuals, max_iterations: int, tol: float) -> tuple[np.ndarray, int]:
    """Gauss-Newton with step halving: a step is taken only if it lowers sum r^2, so the result is
    never worse than the start. ``residuals(p) -> (r, J)`` or None where undefined (on a beacon)."""
    rj = residuals(p)
    if rj is None:
        return p, 0
    r, J = rj
    cost = float(r @ r)
    it = 0
    for it in range(1, max_iterations + 1):
        step, *_ = np.linalg.lstsq(J, -r, rcond=None)
        t = 1.0
        while t > 1e-6:
            q = p + t * step
            rq = residuals(q)
            if rq is not None and float(rq[0] @ rq[0]) < cost:
                break
            t *= 0.5
        else:
            break  # no step lowers the cost: p is the (local) optimum
        p, (r, J) = q, rq
        cost = float(r @ r)
        if t * np.hypot(*step) < tol * max(1.0, np.hypot(*p)):
            break
    return p, it


def trilaterate(beacons, ranges, weights=None, *, refine: bool = True, max_iterations: int = 20,
                tol: float = 1e-10, max_rms: float | None = None) -> Triangulation:
    """Least-squares point from n >= 3 beacon positions (n, 2) and distances (n,).

    Linearised start: 2 b_i . p - s = |b_i|^2 - d_i^2 with s = |p|^2 as a third unknown (exact on
    noise-free data), then Gauss-Newton (step halving: never worse than the start) on
    r_i = ||p - b_i|| - d_i weighted by ``weights``.
    Raises DegenerateGeometryError for fewer than 3 beacons or (near-)collinear beacons, whose
    mirror image across the line fits equally well, and for inconsistent ranges: a residual RMS
    above ``max_rms`` (default: the beacons' RMS distance from their centroid, beyond which no
    point explains the ranges better than the constellation's own size).
    """
    b = as_finite("beacons", beacons, ndim=2)
    if b.shape[1:] != (2,):
        raise ValueError(f"beacons: expected shape (n, 2), got {b.shape}")
    d = as_finite("ranges", ranges, nonnegative=True, ndim=1)
    n = same_length(beacons=b, ranges=d)
    w = _weights(weights, n)
    if n < 3:
        raise DegenerateGeometryError(f"trilaterate: needs >= 3 beacons, got {n} (two give two solutions: two_distances)")
    c = b - b.mean(axis=0)
    sv = np.linalg.svd(c, compute_uv=False)
    if sv[0] == 0 or sv[-1] / sv[0] < COLLINEAR_TOL:
        raise DegenerateGeometryError("trilaterate: collinear beacons (the mirror image fits equally well)")
    sw = np.sqrt(w)
    A = np.column_stack([2.0 * b, -np.ones(n)]) * sw[:, None]
    rhs = (np.sum(b * b, axis=1) - d * d) * sw
    sol, *_ = np.linalg.lstsq(A, rhs, rcond=None)
    p = sol[:2].copy()
    def residuals(q):
        diff = q - b
        dist = np.hypot(diff[:, 0], diff[:, 1])
        if np.any(dist <= 1e-12):
            return None  # on a beacon: the unit vector is undefined
        return (dist - d) * sw, diff / dist[:, None] * sw[:, None]

    it = 0
    if refine:
        p, it = _gauss_newton(p, residuals, max_iterations, tol)
    diff = p - b
    dist = np.hypot(diff[:, 0], diff[:, 1])
    J = np.where(dist[:, None] > 1e-12, diff / np.maximum(dist, 1e-12)[:, None], 0.0) * sw[:, None]
    gdop, smin = _conditioning(J)
    if not np.all(np.isfinite(p)):
        raise DegenerateGeometryError("trilaterate: no finite solution")
    rms = float(np.sqrt(np.mean((dist - d) ** 2)))
    limit = float(np.sqrt(np.sum(sv ** 2) / n)) if max_rms is None else positive_scalar("max_rms", max_rms)
    if rms > limit:
        raise DegenerateGeometryError(
            f"trilaterate: inconsistent ranges: residual RMS {rms:.4g} m at the best point "
            f"{np.round(p, 3).tolist()} exceeds {'max_rms' if max_rms is not None else 'the beacon spread'} "
            f"{limit:.4g} m")
    return Triangulation(p, gdop, smin, rms, it)


def intersect_rays(origins, angles, weights=None, *, refine: bool = True, max_iterations: int = 20,
                   tol: float = 1e-10, min_angle: float = 1e-6) -> Triangulation:
    """Least-squares intersection of n >= 2 rays (origins (n, 2), world-frame directions (n,)).

    Linear start: sum_i w_i (I - u_i u_i^T)(p - o_i) = 0 (perpendicular distances), then Gauss-Newton
    on the wrapped bearing errors atan2(p - o_i) - angle_i. ``gdop`` is in metres per radian.
    Raises DegenerateGeometryError for fewer than 2 rays, (near-)parallel rays (spread of directions
    below ``min_angle`` rad) or a solution behind the observers.
    """
    o = as_finite("origins", origins, ndim=2)
    if o.shape[1:] != (2,):
        raise ValueError(f"origins: expected shape (n, 2), got {o.shape}")
    th = as_finite("angles", angles, ndim=1)
    n = same_length(origins=o, angles=th)
    w = _weights(weights, n)
    if n < 2:
        raise DegenerateGeometryError(f"intersect_rays: needs >= 2 rays, got {n}")
    u = np.column_stack([np.cos(th), np.sin(th)])
    # spread of directions: largest |sin| of the angle between any ray and the first ones
    spread = float(np.max(np.abs(np.sin(th[:, None] - th[None, :]))))
    if spread < min_angle:
        raise DegenerateGeometryError("intersect_rays: parallel rays (no intersection)")
    P = np.eye(2)[None] - u[:, :, None] * u[:, None, :]
    A = np.einsum("i,ijk->jk", w, P)
    rhs = np.einsum("i,ijk,ik->j", w, P, o)
    ev = np.linalg.eigvalsh(A)
    if ev[0] <= 1e-12 * max(ev[1], 1e-300):
        raise DegenerateGeometryError("intersect_rays: parallel rays (singular normal equations)")
    p = np.linalg.solve(A, rhs)
    if np.median(np.sum((p - o) * u, axis=1)) <= 0:
        raise DegenerateGeometryError("intersect_rays: the rays meet behind the observers")
    sw = np.sqrt(w)
    def residuals(q):
        diff = q - o
        r2 = np.sum(diff * diff, axis=1)
        if np.any(r2 <= 1e-24):
            return None  # on an observer: the bearing is undefined
        J = np.column_stack([-diff[:, 1], diff[:, 0]]) / r2[:, None] * sw[:, None]
        return wrap_angle(np.arctan2(diff[:, 1], diff[:, 0]) - th) * sw, J

    it = 0
    if refine:
        p, it = _gauss_newton(p, residuals, max_iterations, tol)
    diff = p - o
    depth = np.sum(diff * u, axis=1)
    if np.median(depth) <= 0:
        raise DegenerateGeometryError("intersect_rays: the rays meet behind the observers")
    r2 = np.maximum(np.sum(diff * diff, axis=1), 1e-24)
    J = np.column_stack([-diff[:, 1], diff[:, 0]]) / r2[:, None] * sw[:, None]
    gdop, smin = _conditioning(J)
    if not np.all(np.isfinite(p)):
        raise DegenerateGeometryError("intersect_rays: no finite solution")
    rms = float(np.sqrt(np.mean(wrap_angle(np.arctan2(diff[:, 1], diff[:, 0]) - th) ** 2)))
    return Triangulation(p, gdop, smin, rms, it)


def intersect_depths(origins, axes, depths, weights=None, *, min_angle: float = 1e-6) -> Triangulation:
    """Least-squares point from n >= 2 depths along optical axes: u_i . (p - o_i) = z_i with
    u_i = (cos axis_i, sin axis_i), origins (n, 2), world-frame axis angles (n,), depths (n,)
    (a pinhole camera's depth of the point, e.g. a range read from an object's apparent size).

    Linear in p: the weighted normal equations (sum w_i u_i u_i^T) p = sum w_i u_i (z_i + u_i . o_i)
    give the exact least-squares point. ``gdop`` is in metres per metre of depth error. Raises
    DegenerateGeometryError for fewer than 2 depths, (near-)parallel axes (spread of directions
    below ``min_angle`` rad: only the point's coordinate along them is determined) or a point
    behind the cameras (the median depth at the solution <= 0).
    """
    o = as_finite("origins", origins, ndim=2)
    if o.shape[1:] != (2,):
        raise ValueError(f"origins: expected shape (n, 2), got {o.shape}")
    th = as_finite("axes", axes, ndim=1)
    z = as_finite("depths", depths, ndim=1)
    n = same_length(origins=o, axes=th, depths=z)
    w = _weights(weights, n)
    if n < 2:
        raise DegenerateGeometryError(f"intersect_depths: needs >= 2 depths, got {n}")
    if float(np.max(np.abs(np.sin(th[:, None] - th[None, :])))) < min_angle:
        raise DegenerateGeometryError("intersect_depths: parallel axes (only the depth direction is determined)")
    u = np.column_stack([np.cos(th), np.sin(th)])
    sw = np.sqrt(w)
    J = u * sw[:, None]
    gdop, smin = _conditioning(J)
    if not np.isfinite(gdop):
        raise DegenerateGeometryError("intersect_depths: parallel axes (singular normal equations)")
    p, *_ = np.linalg.lstsq(J, (z + np.sum(u * o, axis=1)) * sw, rcond=None)
    depth = np.sum((p - o) * u, axis=1)
    if np.median(depth) <= 0:
        raise DegenerateGeometryError("intersect_depths: the point lies behind the cameras")
    rms = float(np.sqrt(np.mean((depth - z) ** 2)))
    return Triangulation(p, gdop, smin, rms, 0)


def invert_range_bearing(poses, ranges, bearings) -> np.ndarray:
    """Landmark positions from poses (n, 3) = (x, y, theta) and robot-frame range/bearing:
    l = (x + r cos(theta + b), y + r sin(theta + b)) (inverse of Thrun et al. table 6.4's measurement)."""
    P = as_finite("poses", poses)
    P = P.reshape(-1, 3) if P.ndim == 1 else P
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"poses: expected shape (n, 3), got {np.shape(poses)}")
    r = as_finite("ranges", np.atleast_1d(ranges), nonnegative=True, ndim=1)
    b = as_finite("bearings", np.atleast_1d(bearings), ndim=1)
    same_length(poses=P, ranges=r, bearings=b)
    a = P[:, 2] + b
    return np.column_stack([P[:, 0] + r * np.cos(a), P[:, 1] + r * np.sin(a)])
