"""Accuracy figures against ground truth: ATE (raw and SE(2)-aligned), landmark errors.

- ``interpolate_poses``: ground truth at the estimate's timestamps (linear in x, y; heading
  interpolated on the unwrapped angle); timestamps outside the ground truth's span are dropped.
- ``align_se2``: least-squares rotation + translation (no scale) taking estimate points onto
  ground-truth points: Umeyama (1991) / Horn (1987) in 2D, R = U diag(1, det(U V^T)) V^T from the
  SVD of the cross-covariance.
- ``ate``: absolute trajectory error (positions only) as RMSE, raw and after ``align_se2``.
- ``landmark_errors``: landmark position errors raw and after the TRAJECTORY's alignment (the map is
  judged in the frame that best fits the path; a map aligned on its own would hide a map/path
  inconsistency); ``own_aligned`` gives the landmarks' own alignment too, for reference.

Other metrics (e.g. the relations error of Kümmerle et al., appended by the laser pipeline) are
separate functions below; each takes plain numpy arrays.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from factors.validate import as_finite, same_length

__all__ = ["interpolate_poses", "align_se2", "apply_se2", "ate", "AteResult", "landmark_errors",
           "LandmarkErrors"]


def interpolate_poses(gt_times, gt_poses, times) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth poses (x, y, theta) at ``times``; returns (poses (m, 3), mask (n,) of the times
    inside the ground truth's span). Raises ValueError when no time overlaps."""
    gt_t = as_finite("gt_times", gt_times, ndim=1, nonempty=True)
    gp = as_finite("gt_poses", gt_poses, ndim=2)
    same_length(gt_times=gt_t, gt_poses=gp)
    t = as_finite("times", times, ndim=1)
    if np.any(np.diff(gt_t) < 0):
        raise ValueError("gt_times: must be non-decreasing")
    mask = (t >= gt_t[0]) & (t <= gt_t[-1])
    if not mask.any():
        raise ValueError(f"times: no timestamp inside the ground truth's span [{gt_t[0]:.6g}, {gt_t[-1]:.6g}]")
    tt = t[mask]
    cols = [np.interp(tt, gt_t, gp[:, j]) for j in range(2)]
    if gp.shape[1] > 2:
        th = np.interp(tt, gt_t, np.unwrap(gp[:, 2]))
        cols.append((th + np.pi) % (2 * np.pi) - np.pi)
    return np.column_stack(cols), mask


def align_rigid(est, gt, weights=None) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) minimising sum_i w_i ||R est_i + t - gt_i||^2 for points (n, d), d = 2 or 3
    (Umeyama 1991 without scale)."""
    e = as_finite("est", est, ndim=2)
    g = as_finite("gt", gt, ndim=2)
    n = same_length(est=e, gt=g)
    if e.shape[1] != g.shape[1]:
        raise ValueError(f"align_rigid: est has {e.shape[1]} columns, gt {g.shape[1]}")
    if n < 2:
        raise ValueError(f"align_rigid: needs >= 2 point pairs, got {n}")
    w = np.ones(n) if weights is None else as_finite("weights", weights, nonnegative=True, ndim=1)
    same_length(est=e, weights=w)
    if np.count_nonzero(w) < 2:  # all-zero weights gave a silent NaN alignment
        raise ValueError(f"weights: needs >= 2 positive weights, got {np.count_nonzero(w)}")
    w = w / w.sum()
    me, mg = w @ e, w @ g
    C = ((g - mg) * w[:, None]).T @ (e - me)
    U, _, Vt = np.linalg.svd(C)
    D = np.eye(e.shape[1])
    D[-1, -1] = np.sign(np.linalg.det(U @ Vt)) or 1.0
    R = U @ D @ Vt
    return R, mg - R @ me


def align_se2(est, gt, weights=None) -> tuple[np.ndarray, np.ndarray]:
    """SE(2) alignment of the x, y columns of poses/points (n, >=2): align_rigid in 2D."""
    e = as_finite("est", est, ndim=2)[:, :2]
    g = as_finite("gt", gt, ndim=2)[:, :2]
    return align_rigid(e, g, weights)


def apply_se2(R: np.ndarray, t: np.ndarray, pts) -> np.ndarray:
    """R p + t for points (n, 2)."""
    p = np.asarray(pts, dtype=float).reshape(-1, 2)
    return p @ R.T + t


@dataclass
class AteResult:
    rmse_raw: float
    rmse_aligned: float
    R: np.ndarray
    t: np.ndarray
    n: int

    @property
    def rotation_deg(self) -> float:
        return float(np.degrees(np.arctan2(self.R[1, 0], self.R[0, 0])))


def ate(est_times, est_poses, gt_times, gt_poses) -> AteResult:
    """Absolute trajectory error of positions: RMSE raw and after the SE(2) least-squares alignment,
    ground truth interpolated to the estimate's timestamps."""
    et = as_finite("est_times", est_times, ndim=1)
    ep = as_finite("est_poses", est_poses, ndim=2)
    same_length(est_times=et, est_poses=ep)
    g, mask = interpolate_poses(gt_times, gt_poses, et)
    e = ep[mask, :2]
    raw = float(np.sqrt(np.mean(np.sum((e - g[:, :2]) ** 2, axis=1))))
    R, t = align_se2(e, g[:, :2])
    al = float(np.sqrt(np.mean(np.sum((apply_se2(R, t, e) - g[:, :2]) ** 2, axis=1))))
    return AteResult(raw, al, R, t, int(mask.sum()))


@dataclass
class LandmarkErrors:
    ids: list[int]
    raw: np.ndarray          # per-landmark error (m), raw
    aligned: np.ndarray      # per-landmark error after the trajectory's SE(2) alignment
    own_aligned: np.ndarray | None  # per-landmark error after the landmarks' own alignment (n >= 2)

    @staticmethod
    def _rmse(a) -> float:
        return float(np.sqrt(np.mean(np.asarray(a) ** 2))) if len(a) else float("nan")

    @property
    def rmse_raw(self) -> float:
        return self._rmse(self.raw)

    @property
    def rmse_aligned(self) -> float:
        return self._rmse(self.aligned)

    @property
    def mean_raw(self) -> float:
        return float(np.mean(self.raw)) if len(self.raw) else float("nan")

    @property
    def mean_aligned(self) -> float:
        return float(np.mean(self.aligned)) if len(self.aligned) else float("nan")


def landmark_errors(est: dict, gt: dict, R: np.ndarray | None = None,
                    t: np.ndarray | None = None) -> LandmarkErrors:
    """Errors of the landmarks present in both ``est`` and ``gt`` ({id: (x, y)}); aligned with the
    given (trajectory) transform (identity if None), plus the landmarks' own best SE(2) fit."""
    ids = sorted(set(est) & set(gt))
    if not ids:
        raise ValueError("landmark_errors: no landmark id in common between the estimate and the ground truth")
    E = np.array([np.asarray(est[i], dtype=float)[:2] for i in ids])
    G = np.array([np.asarray(gt[i], dtype=float)[:2] for i in ids])
    as_finite("est landmarks", E)
    raw = np.hypot(*(E - G).T)
    if R is None:
        R, t = np.eye(2), np.zeros(2)
    aligned = np.hypot(*(apply_se2(R, t, E) - G).T)
    own = None
    if len(ids) >= 2:
        R2, t2 = align_se2(E, G)
        own = np.hypot(*(apply_se2(R2, t2, E) - G).T)
    return LandmarkErrors(ids, raw, aligned, own)


# ====================================================================== relations metric (H5)
def _relations_stamp_key(s) -> int:
    """Exact key of a CARMEN timestamp: integer microseconds (the logs print 6 decimals)."""
    return int(round(float(s) * 1e6))


def relations_error(estimated, relations) -> dict:
    """Kümmerle et al. 2009 relations metric ("On measuring the accuracy of SLAM algorithms").

    For each relation (t1, t2, delta*) with delta* = x*_t1^-1 (+) x*_t2 (x, y, yaw), compare the
    estimated relative pose delta = x_t1^-1 (+) x_t2: error = delta*^-1 (+) delta; returns
    mean / std (population) of its translation norm (m) and of |rotation| (deg), and n.

    ``estimated``: {timestamp (str or float) -> (x, y, theta)} or a pair (stamps, poses (N, 3)).
    ``relations``: an object with ``t1``, ``t2`` (timestamps) and ``rel`` (M, 3) (e.g.
    ``slam.datasets.carmen.read_relations``) or an (M, 5) array [t1, t2, x, y, yaw].
    Timestamps are matched exactly (to the microsecond). A relation whose timestamp is not in
    ``estimated`` raises ValueError naming it; pass ``relations.within(stamps)`` for subsets.
    """
    if isinstance(estimated, dict):
        est = {_relations_stamp_key(k): np.asarray(v, dtype=float) for k, v in estimated.items()}
    else:
        stamps, poses = estimated
        poses = as_finite("estimated poses", poses, ndim=2)
        if poses.shape[1] != 3 or len(stamps) != poses.shape[0]:
            raise ValueError(f"estimated: expected stamps (N,) and poses (N, 3), got {len(stamps)} and {poses.shape}")
        est = {_relations_stamp_key(k): p for k, p in zip(stamps, poses)}
    if hasattr(relations, "rel"):
        t1, t2, rel = list(relations.t1), list(relations.t2), np.asarray(relations.rel, dtype=float)
    else:
        a = np.asarray(relations, dtype=float)
        if a.ndim != 2 or a.shape[1] != 5:
            raise ValueError(f"relations: expected an (M, 5) array [t1, t2, x, y, yaw], got shape {a.shape}")
        t1, t2, rel = list(a[:, 0]), list(a[:, 1]), a[:, 2:5]
    if len(t1) == 0:
        raise ValueError("relations: empty")
    P1, P2 = [], []
    for i, (a, b) in enumerate(zip(t1, t2)):
        ka, kb = _relations_stamp_key(a), _relations_stamp_key(b)
        for k, s in ((ka, a), (kb, b)):
            if k not in est:
                raise ValueError(f"relations[{i}]: timestamp {s} has no estimated pose")
        P1.append(est[ka])
        P2.append(est[kb])
    P1, P2 = np.array(P1), np.array(P2)
    as_finite("estimated poses", P1)
    as_finite("estimated poses", P2)
    # estimated delta = x1^-1 (+) x2
    c, s = np.cos(P1[:, 2]), np.sin(P1[:, 2])
    dx, dy = P2[:, 0] - P1[:, 0], P2[:, 1] - P1[:, 1]
    ex, ey = c * dx + s * dy, -s * dx + c * dy
    eth = P2[:, 2] - P1[:, 2]
    # error = delta*^-1 (+) delta
    cg, sg = np.cos(rel[:, 2]), np.sin(rel[:, 2])
    tx, ty = ex - rel[:, 0], ey - rel[:, 1]
    ux, uy = cg * tx + sg * ty, -sg * tx + cg * ty
    trans = np.hypot(ux, uy)
    rot = np.abs(np.degrees((eth - rel[:, 2] + np.pi) % (2 * np.pi) - np.pi))
    return {"trans_mean_m": float(trans.mean()), "trans_std_m": float(trans.std()),
            "rot_mean_deg": float(rot.mean()), "rot_std_deg": float(rot.std()), "n": int(trans.size),
            "trans_sq_mean_m2": float((trans ** 2).mean()), "rot_sq_mean_deg2": float((rot ** 2).mean())}
