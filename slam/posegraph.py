"""Pose-graph pieces shared by the 2D laser and 3D LiDAR pipelines: one loop-closure record and
one Gaussian edge noise (a match covariance plus a floor)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import gtsam
import numpy as np


@dataclass
class LoopClosure:
    """A loop-closure constraint between keyframes i (older) and j (newer): T_i^-1 T_j = relative."""
    i: int
    j: int
    relative: Any                    # np.ndarray (3,) for Pose2 (x, y, theta), or gtsam.Pose3
    covariance: np.ndarray           # in the tangent of ``relative`` (Pose2: v_x, v_y, omega)
    gamma: float = 1.0               # mixture responsibility of the inlier component
    mahalanobis: float = math.nan    # innovation distance against the estimate it was tested on
    quality: float = math.nan        # match quality (mean inlier responsibility of the beams/points)
    outlier_density: float = math.nan  # density of a false match's residual (whitened units)
    log_posterior: float = math.nan  # match log-likelihood (tempered) + log prior density (slam.loops2d ``log_posterior``)

    @property
    def accepted(self) -> bool:
        return self.gamma > 0.5


def relative_covariance(marginals: gtsam.Marginals, values: gtsam.Values, a: int, b: int) -> np.ndarray:
    """(3, 3) covariance of the Pose2 relative pose T_a^-1 T_b in b's tangent, from the joint
    marginal P of keys a, b: H P H^T with H = [-Ad(T_ab^-1), I] (first order, right perturbation)."""
    jm = marginals.jointMarginalCovariance(gtsam.KeyVector([a, b]))
    P = np.block([[jm.at(a, a), jm.at(a, b)], [jm.at(b, a), jm.at(b, b)]])
    H = np.hstack([-values.atPose2(a).between(values.atPose2(b)).inverse().AdjointMap(), np.eye(3)])
    return H @ P @ H.T


def edge_noise(cov: np.ndarray, floor) -> gtsam.noiseModel.Gaussian:
    """Gaussian noise of an edge: Sigma = sym(cov) + diag(floor^2), ``floor`` = one standard
    deviation per tangent coordinate (unmodelled errors: correlated beams, map inconsistency)."""
    c = np.asarray(cov, dtype=float)
    f = np.asarray(floor, dtype=float).reshape(-1)
    if c.ndim != 2 or c.shape[0] != c.shape[1] or c.shape[0] != f.size:
        raise ValueError(f"cov: expected a ({f.size}, {f.size}) covariance, got shape {c.shape}")
    if not np.isfinite(c).all():
        raise ValueError("cov: non-finite covariance")
    return gtsam.noiseModel.Gaussian.Covariance(0.5 * (c + c.T) + np.diag(f ** 2))
