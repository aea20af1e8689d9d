"""Are the front end's covariances honest? Normalised errors of its relative poses.

For a relation (t1, t2, delta*) of Kümmerle et al. 2009 and the front end's estimate delta of the
same relative pose, the normalised estimation error squared is NEES = e^T Sigma^-1 e, with
e = Logmap(delta*^-1 delta) and Sigma the covariance the front end claims for delta: the match
covariances of the two scans against their keyframes and of every keyframe step between them,
compounded to first order (``compound``). If the claim is honest, NEES ~ chi-square(3): mean 3,
median 2.37, 5 % above 7.81. Below that the front end is underconfident, above overconfident.
"""
from __future__ import annotations

import numpy as np

from slam.datasets.carmen import _stamp_key
from slam.frontend2d import FrontEndChain
from slam.se2 import compose, compose_chain, logmap, relative_pose

CHI2_3_MEAN, CHI2_3_MEDIAN, CHI2_3_95 = 3.0, 2.366, 7.815


def adjoint(pose: np.ndarray) -> np.ndarray:
    """(..., 3, 3) adjoint of Pose2s (x, y, theta) in the (v_x, v_y, omega) tangent:
    Ad(T) xi = Log(T Exp(xi) T^-1) (gtsam's Pose2.AdjointMap)."""
    p = np.asarray(pose, dtype=float)
    c, s = np.cos(p[..., 2]), np.sin(p[..., 2])
    A = np.zeros(p.shape[:-1] + (3, 3))
    A[..., 0, 0], A[..., 0, 1], A[..., 0, 2] = c, -s, p[..., 1]
    A[..., 1, 0], A[..., 1, 1], A[..., 1, 2] = s, c, -p[..., 0]
    A[..., 2, 2] = 1.0
    return A


def compound(steps: np.ndarray, covs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(pose, covariance) of T = T_1 ... T_n, each T_i = mean_i Exp(xi_i), xi_i ~ N(0, covs[i])
    independent (right perturbations): Sigma = sum_i Ad(P_i^-1) S_i Ad(P_i^-1)^T with
    P_i = T_i+1 ... T_n = C_i^-1 C_n (C_i: the product up to step i). Vectorised over steps."""
    steps = np.asarray(steps, dtype=float).reshape(-1, 3)
    covs = np.asarray(covs, dtype=float).reshape(-1, 3, 3)
    if steps.shape[0] != covs.shape[0]:
        raise ValueError(f"steps, covs: lengths differ ({steps.shape[0]} and {covs.shape[0]})")
    if steps.shape[0] == 0:
        return np.zeros(3), np.zeros((3, 3))
    C = compose_chain(np.zeros(3), steps, wrap=False)[1:]
    A = adjoint(relative_pose(np.broadcast_to(C[-1], C.shape), C))     # Ad(P_i^-1) = Ad(C_n^-1 C_i)
    S = np.einsum("nij,njk,nlk->il", A, covs, A)
    T = C[-1].copy()
    T[2] = float(np.arctan2(np.sin(T[2]), np.cos(T[2])))
    return T, 0.5 * (S + S.T)


def relations_nees(stamps, poses: np.ndarray, keyframe_poses: np.ndarray, keyframes, chain: FrontEndChain,
                   relations, honest: bool = True) -> dict[str, np.ndarray]:
    """Per relation: ``dt`` (s), ``nees``, ``trans_err`` (m), ``claimed_sd`` (sqrt of the claimed
    translational variance, m), ``odometry`` (some keyframe step between the two scans carries an
    odometry factor: the match was weaker than the odometry there, e.g. a corridor). ``poses``:
    the front end's scan poses (no loop closing), ``honest``: the sandwich covariances, else the
    graph's tempered ones."""
    idx = {_stamp_key(s): i for i, s in enumerate(stamps)}
    kf_scan = np.asarray(keyframes)
    steps_cov = chain.step_honest if honest else chain.step_cov
    if honest and steps_cov.size and not np.isfinite(steps_cov).any():
        raise ValueError("chain: no sandwich covariances recorded (run with LaserConfig(honest_covariances=True))")
    scan_cov = chain.scan_honest if honest else chain.scan_cov
    floor = np.diag(chain.floor ** 2)
    rel_steps = relative_pose(keyframe_poses[:-1], keyframe_poses[1:])
    out = {k: [] for k in ("dt", "nees", "trans_err", "claimed_sd", "odometry")}
    for a, b, r in zip(relations.t1, relations.t2, np.asarray(relations.rel, dtype=float)):
        for s in (a, b):
            if _stamp_key(s) not in idx:
                raise ValueError(f"relations: timestamp {s} has no estimated pose")
        i, j = idx[_stamp_key(a)], idx[_stamp_key(b)]
        if i > j:
            continue                                   # relations are listed forward in time
        ka, kb = int(chain.scan_kf[i]), int(chain.scan_kf[j])

        def offset_cov(s: int, k: int) -> np.ndarray:
            c = scan_cov[s]
            return np.zeros((3, 3)) if kf_scan[k] == s or not np.isfinite(c).all() else c + floor

        oa, ob = chain.scan_rel[i], chain.scan_rel[j]
        Aa = adjoint(oa)                               # (oa Exp(x))^-1 = oa^-1 Exp(-Ad(oa) x)
        pieces = [relative_pose(oa, np.zeros(3))[0], *rel_steps[ka:kb], ob]
        covs = [Aa @ offset_cov(i, ka) @ Aa.T, *steps_cov[ka:kb], offset_cov(j, kb)]
        _, S = compound(np.array(pieces), np.array(covs))
        est = relative_pose(poses[i], poses[j])[0]
        e = logmap(relative_pose(r, est))[0]
        out["dt"].append(abs(float(b) - float(a)))
        out["nees"].append(float(e @ np.linalg.solve(S, e)))
        out["trans_err"].append(float(np.hypot(e[0], e[1])))
        out["claimed_sd"].append(float(np.sqrt(np.trace(S[:2, :2]))))
        out["odometry"].append(bool(chain.odometry_steps[ka:kb].any()))
    return {k: np.asarray(v) for k, v in out.items()}


def summary(rows: dict[str, np.ndarray], select: np.ndarray | None = None) -> dict[str, float]:
    """n, mean and median NEES, share above the chi-square(3) 95 % point, mean translation error
    and mean claimed translational sd of the selected relations."""
    sel = np.ones(rows["nees"].size, bool) if select is None else np.asarray(select, bool)
    x = rows["nees"][sel]
    if x.size == 0:
        return {"n": 0}
    return {"n": int(x.size), "nees_mean": float(x.mean()), "nees_median": float(np.median(x)),
            "above_95": float(np.mean(x > CHI2_3_95)), "trans_err_m": float(rows["trans_err"][sel].mean()),
            "claimed_sd_m": float(rows["claimed_sd"][sel].mean())}
