"""Pose3 likelihood-field factors (scan-to-map, scan-to-scan) and a fast one-pose ``align``.

Per point i of a scan (sensor frame p_i) with world point q_i = T p_i (T = R, t):
    r_i = r(q_i)       field distance (factors.fields3d),
    -log p(r_i)        with the end-point mixture p (EndPointModel3D, Thrun et al. table 6.3).
A CustomFactor's error is 0.5 |e|^2, so each point gets the whitened residual
    e_i = sign(r_i) sqrt(2 (log p(0) - log p(r_i)))
and error() = -sum_i log p(r_i) + N log p(0): the negative log-likelihood up to a constant.
de_i/dr_i = gamma_i r_i / (sigma^2 e_i) (gamma_i: inlier responsibility), -> sqrt(gamma_i)/sigma
at r = 0.

Jacobians follow gtsam's Pose3 tangent convention (rotation first, then translation; right
perturbation T Exp(xi)): d(T p)/d xi = [-R [p]x, R], so with the body-frame gradient
h = R^T dr/dq:  dr/d xi = [p x h, h].
For scan-to-scan, q = T_a^-1 T_b p:  dr/d xi_b = [p x h, h] (h = R_ab^T g),
dr/d xi_a = [g x q, -g] (g = dr/dq in frame a).

``align(source, target, initial)`` maximises the same likelihood for one pose by
Gauss-Newton with IRLS weights gamma_i / sigma^2 (the mixture responsibilities: E-step of EM),
coarse-to-fine over sigma.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field as dc_field
from typing import Sequence

import gtsam
import numpy as np

from factors.custom import ScanPairCore, SensorFactor, register
from factors.fields3d import (DistanceField, EndPointModel3D, LikelihoodField3D, NearestPlaneField,
                              _points, voxel_downsample)
from factors.validate import positive_scalar


def _as_pose3(name: str, T) -> gtsam.Pose3:
    if isinstance(T, gtsam.Pose3):
        return T
    if T is None:
        return gtsam.Pose3()
    m = np.asarray(T, dtype=float)
    if m.shape != (4, 4) or not np.isfinite(m).all():
        raise ValueError(f"{name}: expected a gtsam.Pose3 or a finite 4x4 matrix, got shape {m.shape}")
    R = m[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-5):
        raise ValueError(f"{name}: the 3x3 block is not a rotation")
    # re-orthonormalise (text matrices carry ~1e-6 rounding)
    u, _, vt = np.linalg.svd(R)
    R = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    return gtsam.Pose3(gtsam.Rot3(R), m[:3, 3])


def pose_jacobian(points: np.ndarray, R: np.ndarray, grad_world: np.ndarray) -> np.ndarray:
    """dr/d xi (N, 6) for q = T p, right perturbation: [p x (R^T g), R^T g]."""
    h = grad_world @ R  # rows: R^T g
    return np.hstack([np.cross(points, h), h])


def whiten(model: EndPointModel3D, r: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Whitened residual e (0.5 e^2 = log p(0) - log p(r)), de/dr, log p(r), gamma(r).

    Inside the support p(r)/p(0) = 1 - gamma_0 (1 - exp(-r^2 / 2 sigma^2)) (gamma_0: inlier
    responsibility at r = 0), so e^2 = -2 log1p(gamma_0 expm1(-r^2 / 2 sigma^2)) without the
    cancellation of log p(0) - log p(r) at small r.
    """
    r = np.asarray(r, dtype=float)
    log_p, gamma = model.logpdf_and_weight(r)
    log_p0 = float(model.logpdf(np.zeros(1))[0])
    gamma0 = float(model.responsibility(np.zeros(1))[0])
    inside = np.abs(r) <= model.max_dist
    e2 = np.where(inside, -2.0 * np.log1p(gamma0 * np.expm1(-0.5 * (r / model.sigma) ** 2)),
                  2.0 * (log_p0 - log_p))
    e = np.sign(r) * np.sqrt(np.maximum(e2, 0.0))
    small = np.abs(e) < 1e-150
    de = np.where(small, np.sqrt(gamma0) / model.sigma,
                  gamma * r / (model.sigma ** 2 * np.where(small, 1.0, e)))
    return e, de, log_p, gamma


def _check_jacobian(J: np.ndarray, n: int) -> None:
    """A CustomFactor Jacobian of the wrong shape segfaults or builds a wrong system (DEVELOPERS.md)."""
    if J.shape != (n, 6) or not np.isfinite(J).all():
        raise RuntimeError(f"internal: Jacobian of shape {J.shape} (expected ({n}, 6)) or non-finite")


class ScanToMap3D:
    """The numeric core of the Pose3 scan-to-map factor: a scan (sensor-frame points) scored in
    a world-frame distance field by the end-point mixture (EndPointModel3D, table 6.3).

    ``factor(key)`` is the gtsam factor (N rows, unit noise: the mixture is in the whitening);
    ``error_vector(pose)`` its whitened error and Jacobian; ``nll(pose)`` = -sum_i log p(r_i).
    """

    def __init__(self, field: DistanceField, points: np.ndarray, sigma: float = 0.1, w_hit: float = 0.9):
        self.points = _points("points", points)
        self.field = field
        self.sigma = positive_scalar("sigma", sigma)
        self.w_hit = float(w_hit)
        self.likelihood = LikelihoodField3D(field, sigma=sigma, w_hit=w_hit)
        self.model = self.likelihood.model

    def init_args(self) -> dict:
        """Constructor arguments rebuilding this core (factors.io)."""
        return {"field": self.field, "points": self.points, "sigma": self.sigma, "w_hit": self.w_hit}

    def __repr__(self) -> str:
        return (f"{type(self).__name__}({len(self.points)} points, {type(self.field).__name__}, "
                f"sigma={self.sigma:.6g}, w_hit={self.w_hit:.6g})")

    @property
    def dim(self) -> int:
        """Rows of the error: one per point."""
        return len(self.points)

    def factor(self, key: int) -> gtsam.CustomFactor:
        """The gtsam factor on one Pose3 key (a factors.custom.SensorFactor)."""
        return make_scan_to_map_factor_3d(key, self)

    def world_points(self, pose: gtsam.Pose3) -> np.ndarray:
        """The scan's points in the world frame at ``pose``."""
        return self.points @ pose.rotation().matrix().T + pose.translation()

    def error_vector(self, pose: gtsam.Pose3, jacobian: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """Whitened error e (N,) (0.5 |e|^2 = -sum log p + N log p(0)) and de/dxi (N, 6)."""
        R = pose.rotation().matrix()
        r, g = self.field.distance(self.points @ R.T + pose.translation())
        e, de, _, _ = whiten(self.model, r)
        if not jacobian:
            return e, None
        return e, de[:, None] * pose_jacobian(self.points, R, g)

    def nll(self, pose: gtsam.Pose3) -> float:
        """-sum_i log p(r(T p_i)): the negative log-likelihood of the scan (no constant dropped)."""
        return -self.likelihood.log_likelihood(self.world_points(pose))

    def constant(self) -> float:
        """error() - nll(pose): N log p(0)."""
        return len(self.points) * float(self.model.logpdf(np.zeros(1))[0])


class ScanToScan3D(ScanPairCore):
    """The numeric core of the Pose3 scan-to-scan factor: the second scan's points scored in the
    first scan's field (in frame 1): q = T_1^-1 T_2 p; error = -log-likelihood of scan 2 given
    scan 1, up to a constant. The field defaults to a NearestPlaneField of ``points_first``."""

    def __init__(self, points_first: np.ndarray | None, points_second: np.ndarray, sigma: float = 0.1,
                 w_hit: float = 0.9, max_dist: float = 1.0, field: DistanceField | None = None):
        if field is None:
            if points_first is None:
                raise ValueError("points_first: needed when no field is given")
            field = NearestPlaneField(_points("points_first", points_first), max_dist=max_dist)
        self.inner = ScanToMap3D(field, points_second, sigma, w_hit)

    @classmethod
    def from_field(cls, field: DistanceField, points_second: np.ndarray, sigma: float = 0.1,
                   w_hit: float = 0.9) -> "ScanToScan3D":
        """The core for a field already built in the first scan's frame."""
        return cls(None, points_second, sigma, w_hit, field=field)

    def init_args(self) -> dict:
        """Arguments of ``from_field`` rebuilding this core (factors.io)."""
        i = self.inner
        return {"field": i.field, "points_second": i.points, "sigma": i.sigma, "w_hit": i.w_hit}

    def factor(self, key1: int, key2: int) -> gtsam.CustomFactor:
        """The gtsam factor on two Pose3 keys (a factors.custom.SensorFactor)."""
        return make_scan_to_scan_factor_3d(key1, key2, self)

    def error_vector(self, pose1: gtsam.Pose3, pose2: gtsam.Pose3, jacobian: bool = True):
        """(e, de/dxi_1, de/dxi_2): dr/dxi_2 = [p x h, h] (h = R_12^T g), dr/dxi_1 = [g x q, -g]."""
        T12 = pose1.between(pose2)
        R12 = T12.rotation().matrix()
        q = self.points @ R12.T + T12.translation()
        r, g = self.field.distance(q)
        e, de, _, _ = whiten(self.inner.model, r)
        if not jacobian:
            return e, None, None
        J1 = np.hstack([np.cross(g, q), -g]) * de[:, None]
        J2 = de[:, None] * pose_jacobian(self.points, R12, g)
        return e, J1, J2

    def nll(self, pose1: gtsam.Pose3, pose2: gtsam.Pose3) -> float:
        """-sum_i log p of scan 2's points at the relative pose T_1^-1 T_2."""
        return self.inner.nll(pose1.between(pose2))


def make_scan_to_map_factor_3d(key: int, core: ScanToMap3D) -> gtsam.CustomFactor:
    """Wrap a ScanToMap3D core as a gtsam factor (unit noise of dimension core.dim)."""
    n = core.dim

    def error_func(this, values, H):
        e, J = core.error_vector(values.atPose3(this.keys()[0]), jacobian=H is not None)
        if H is not None:
            _check_jacobian(J, n)
            H[0] = J
        return e

    return SensorFactor(gtsam.noiseModel.Unit.Create(n), [key], "scan_to_map_3d", {"core": core}, error_func)


def make_scan_to_scan_factor_3d(key1: int, key2: int, core: ScanToScan3D) -> gtsam.CustomFactor:
    """Wrap a ScanToScan3D core as a gtsam factor on two Pose3 keys."""
    if key1 == key2:  # gtsam would build a Jacobian with two blocks for one variable
        raise ValueError(f"key2: must differ from key1, both are {key1}")
    n = core.dim

    def error_func(this, values, H):
        k1, k2 = this.keys()
        e, J1, J2 = core.error_vector(values.atPose3(k1), values.atPose3(k2), jacobian=H is not None)
        if H is not None:
            _check_jacobian(J1, n)
            _check_jacobian(J2, n)
            H[0] = J1
            H[1] = J2
        return e

    return SensorFactor(gtsam.noiseModel.Unit.Create(n), [key1, key2], "scan_to_scan_3d", {"core": core},
                        error_func)


def scan_to_map_factor_3d(key: int, field: DistanceField, points: np.ndarray, *, sigma: float = 0.1,
                          w_hit: float = 0.9) -> gtsam.CustomFactor:
    """Scan-to-map factor on one Pose3 (same argument order as factors.scan.scan_to_map_factor):
    0.5 |e|^2 = -sum_i log p(r(T p_i)) + const."""
    return make_scan_to_map_factor_3d(key, ScanToMap3D(field, points, sigma, w_hit))


def scan_to_scan_factor_3d(key1: int, key2: int, points_first: np.ndarray | None, points_second: np.ndarray, *,
                           sigma: float = 0.1, w_hit: float = 0.9, max_dist: float = 1.0,
                           field: DistanceField | None = None) -> gtsam.CustomFactor:
    """Scan-to-scan factor on two Pose3 keys (like factors.scan.scan_to_scan_factor: the first
    scan's field, a NearestPlaneField unless ``field`` is given, scores the second scan)."""
    return make_scan_to_scan_factor_3d(key1, key2, ScanToScan3D(points_first, points_second, sigma, w_hit,
                                                                max_dist, field))


register("scan_to_map_3d", lambda keys, noise_model, core: make_scan_to_map_factor_3d(keys[0], core))
register("scan_to_scan_3d", lambda keys, noise_model, core: make_scan_to_scan_factor_3d(keys[0], keys[1], core))


# ---------------------------------------------------------------- one-pose alignment
@dataclass
class AlignResult:
    """Result of ``align``: T_target_source as Pose3 and 4x4, inverse-Hessian covariance
    (6x6, gtsam tangent order), inlier fraction (mean gamma), mean log p per point."""

    pose: gtsam.Pose3
    covariance: np.ndarray
    iterations: int
    inlier_fraction: float
    mean_log_likelihood: float
    converged: bool
    seconds: float
    n_points: int
    history: list[float] = dc_field(default_factory=list)
    conditioning: float = 1.0   # smallest eigenvalue of the Jacobi-scaled information J^T W J
    degenerate: bool = False    # the inlier points do not fix all 6 DoF (conditioning < DEGENERATE_TOL)

    @property
    def matrix(self) -> np.ndarray:
        """T_target_source as a 4x4 homogeneous matrix."""
        return self.pose.matrix()


def align(source: np.ndarray, target: np.ndarray | DistanceField, initial=None, *,
          sigmas: Sequence[float] = (0.5, 0.2, 0.1, 0.05, 0.02, 0.01), w_hit: float = 0.9, max_dist: float = 1.0,
          voxel: float | None = 0.1, target_voxel: float | None = 0.1, max_iterations: int = 30,
          tol: float = 1e-5, coarse_tol: float = 1e-3, damping: float = 1e-6) -> AlignResult:
    """Maximise sum_i log p(r(T p_i)) over T (source -> target frame).

    Gauss-Newton with IRLS weights gamma_i / sigma^2 (mixture responsibilities), one stage per
    sigma in ``sigmas`` (coarse to fine, for a wide basin). ``target`` is a cloud (a
    NearestPlaneField is built, after ``target_voxel`` downsampling) or any distance field.
    The step is accepted only if the mixture log-likelihood does not decrease (else damping x10);
    a stage ends when the step norm drops below ``tol`` (``coarse_tol`` before the last stage).
    The returned covariance is the inverse of the final IRLS Hessian J^T W J.
    """
    t0 = time.perf_counter()
    src = _points("source", source)
    if voxel:
        src = voxel_downsample(src, voxel)
    if isinstance(target, np.ndarray) or isinstance(target, (list, tuple)):
        tgt = _points("target", target)
        if target_voxel:
            tgt = voxel_downsample(tgt, target_voxel)
        field = NearestPlaneField(tgt, max_dist=max_dist)
    else:
        field = target
    T = _as_pose3("initial", initial)
    for s in sigmas:
        positive_scalar("sigmas", s)
    total_it = 0
    history: list[float] = []
    converged = False
    H = np.eye(6)
    gamma = np.zeros(len(src))
    ll = -np.inf
    R = T.rotation().matrix()
    r, g = field.distance(src @ R.T + T.translation())
    for stage, sigma in enumerate(sigmas):
        model = EndPointModel3D(sigma=sigma, w_hit=w_hit, max_dist=field.max_dist)
        final = stage == len(sigmas) - 1
        stage_tol = tol if final else coarse_tol
        lam = damping
        log_p, gamma = model.logpdf_and_weight(r)  # same field distances, new sigma
        ll = float(log_p.sum())
        converged = False
        for _ in range(max_iterations):
            total_it += 1
            J = pose_jacobian(src, R, g)
            w = gamma / sigma ** 2
            Jw = J * w[:, None]
            H = Jw.T @ J
            b = -Jw.T @ r
            accepted = False
            for _ in range(3):
                xi = np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-9), b)
                step = float(np.linalg.norm(xi))
                if step < stage_tol:
                    break  # the IRLS step vanished: converged at this sigma
                T_new = T.retract(xi)
                R_new = T_new.rotation().matrix()
                r_new, g_new = field.distance(src @ R_new.T + T_new.translation())
                log_p_new, gamma_new = model.logpdf_and_weight(r_new)
                ll_new = float(log_p_new.sum())
                if ll_new >= ll - 1e-9 * abs(ll):
                    accepted = True
                    break
                lam *= 10.0
            if not accepted:
                converged = True  # vanishing step or no ascent left at this sigma
                break
            T, R, r, g, gamma = T_new, R_new, r_new, g_new, gamma_new
            lam = max(lam / 10.0, damping)
            gain = ll_new - ll
            ll = ll_new
            history.append(-ll)
            if gain < 1e-7 * abs(ll):
                converged = True
                break
    # final Hessian at the solution with the finest sigma
    J = pose_jacobian(src, T.rotation().matrix(), g)
    w = gamma / sigmas[-1] ** 2
    H = (J * w[:, None]).T @ J
    cond = information_conditioning(H)
    degenerate = not cond >= DEGENERATE_TOL
    try:
        cov = np.linalg.inv(H + 1e-12 * np.eye(6))
    except np.linalg.LinAlgError:
        cov = np.full((6, 6), np.inf)
    return AlignResult(pose=T, covariance=cov, iterations=total_it,
                       inlier_fraction=float(gamma.mean()), mean_log_likelihood=ll / len(src),
                       converged=converged and not degenerate, seconds=time.perf_counter() - t0,
                       n_points=len(src), history=history, conditioning=cond, degenerate=degenerate)


# below this smallest eigenvalue of the Jacobi-scaled information matrix a direction of the pose is
# (numerically) unobserved: one point, collinear or planar clouds, no inlier at all. Scale-free
# (correlation form); the real HDL-32 pair gives 0.5, exact degeneracies 1e-16..1e-10.
DEGENERATE_TOL = 1e-6


def information_conditioning(H: np.ndarray) -> float:
    """Smallest eigenvalue of D^-1/2 H D^-1/2 (D = diag H): 1 for independent directions, 0 when
    some combination of rotation / translation is unconstrained; 0 if a diagonal entry is 0."""
    d = np.diag(H)
    if not np.all(np.isfinite(H)) or np.any(d <= 1e-300 * max(float(d.max()), 1e-300)) or d.max() <= 0:
        return 0.0
    C = H / np.sqrt(np.outer(d, d))
    try:
        return float(max(np.linalg.eigvalsh(0.5 * (C + C.T)).min(), 0.0))
    except np.linalg.LinAlgError:
        return 0.0


def relative_error(T_est, T_ref) -> tuple[float, float]:
    """(translation error m, rotation error deg) of T_est against T_ref (Pose3 or 4x4)."""
    a, b = _as_pose3("T_est", T_est), _as_pose3("T_ref", T_ref)
    d = b.between(a)
    t_err = float(np.linalg.norm(d.translation()))
    r_err = float(np.degrees(np.linalg.norm(gtsam.Rot3.Logmap(d.rotation()))))
    return t_err, r_err
