"""Evaluation and plots of a landmark-SLAM result against a log's ground truth.

``evaluate(log, result) -> dict``: path RMSE raw / SE(2)-aligned (slam.evaluate.ate), landmark RMSE
and mean error with the trajectory's alignment, dead reckoning's figures for reference.
``plot_result(log, result, path, title="", others=None) -> Path``: PNG of the estimate, ground truth,
dead reckoning, landmarks with 3-sigma ellipses. ``table_row(name, ev, seconds) -> str``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from slam.datasets.landmark_log import LandmarkLog
from slam.landmarks import LandmarkResult


def evaluate(log: LandmarkLog, res: LandmarkResult) -> dict:
    """ATE raw / aligned, landmark RMSE raw / aligned (trajectory's transform) and mean errors;
    None where the log has no ground truth. Also dead reckoning's ATE for reference."""
    from slam.evaluate import ate, landmark_errors
    out = {"ate_rmse_m": None, "ate_rmse_aligned_m": None, "landmark_rmse_m": None,
           "landmark_rmse_aligned_m": None, "landmark_mean_error_m": None,
           "landmark_mean_error_aligned_m": None, "dead_reckoning_ate_rmse_m": None,
           "dead_reckoning_ate_rmse_aligned_m": None, "alignment_rotation_deg": None}
    if log.gt_poses is None:
        return out
    a = ate(res.times, res.poses, log.gt_times, log.gt_poses)
    d = ate(log.times, log.dead_reckoning(), log.gt_times, log.gt_poses)
    out.update(ate_rmse_m=a.rmse_raw, ate_rmse_aligned_m=a.rmse_aligned,
               dead_reckoning_ate_rmse_m=d.rmse_raw, dead_reckoning_ate_rmse_aligned_m=d.rmse_aligned,
               alignment_rotation_deg=a.rotation_deg)
    if log.gt_landmarks and res.landmarks and set(res.landmarks) & set(log.gt_landmarks):
        le = landmark_errors(res.landmarks, log.gt_landmarks, a.R, a.t)
        out.update(landmark_rmse_m=le.rmse_raw, landmark_rmse_aligned_m=le.rmse_aligned,
                   landmark_mean_error_m=le.mean_raw, landmark_mean_error_aligned_m=le.mean_aligned)
    out["_alignment"] = (a.R, a.t)
    return out


def plot_result(log: LandmarkLog, res: LandmarkResult, path: Path, title: str = "",
                others: dict[str, tuple[np.ndarray, np.ndarray]] | None = None) -> Path:
    """PNG: estimate (aligned to ground truth when there is one), ground truth, dead reckoning and
    ``others`` {name: (times, poses)} (each with its own alignment), landmarks with 3-sigma
    covariance ellipses, surveyed landmarks."""
    from slam.evaluate import apply_se2, ate
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse
    ev = evaluate(log, res)
    R, t = ev.get("_alignment", (np.eye(2), np.zeros(2)))
    tr = lambda p: np.asarray(p).reshape(-1, 2) @ R.T + t  # noqa: E731
    fig, ax = plt.subplots(figsize=(8, 8))
    if log.gt_poses is not None:
        ax.plot(log.gt_poses[:, 0], log.gt_poses[:, 1], "k-", lw=0.8, label="ground truth")
    def own(times, poses):
        if log.gt_poses is None:
            return poses[:, :2]
        a = ate(times, poses, log.gt_times, log.gt_poses)
        return apply_se2(a.R, a.t, poses[:, :2])
    ax.plot(*own(log.times, log.dead_reckoning()).T, "-", color="0.7", lw=0.6, label="dead reckoning")
    for name, (tt, pp) in (others or {}).items():
        ax.plot(*own(tt, pp).T, "-", lw=0.7, label=name)
    ax.plot(*tr(res.poses[:, :2]).T, "b-", lw=0.8, label="estimate (ours)")
    if log.gt_landmarks:
        g = np.array(list(log.gt_landmarks.values()))
        ax.plot(g[:, 0], g[:, 1], "k^", ms=8, mfc="none", label="landmarks (truth)")
    for j, p in res.landmarks.items():
        q = tr(p)[0]
        ax.plot(*q, "r+", ms=8)
        C = res.covariances.get(j)
        if C is not None and np.all(np.isfinite(C)):
            C = R @ C @ R.T
            w, V = np.linalg.eigh(C)
            ang = np.degrees(np.arctan2(V[1, 1], V[0, 1]))
            ax.add_patch(Ellipse(q, 6 * np.sqrt(max(w[1], 0)), 6 * np.sqrt(max(w[0], 0)), angle=ang,
                                 fill=False, color="r", lw=0.8))
    ax.plot([], [], "r+", label="landmarks (ours, 3-sigma ellipses)")
    ax.set_aspect("equal")
    ax.legend(loc="best", fontsize=8)
    sub = ""
    if ev["ate_rmse_aligned_m"] is not None:
        sub = f"ATE {ev['ate_rmse_m']:.2f} / {ev['ate_rmse_aligned_m']:.2f} m (raw / aligned)"
    ax.set_title(f"{title or log.name}\n{sub}", fontsize=10)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def table_row(name: str, ev: dict, seconds: float) -> str:
    f = lambda v: "  n/a" if v is None else f"{v:5.2f}"  # noqa: E731
    return (f"{name:<47} {f(ev['ate_rmse_m'])} / {f(ev['ate_rmse_aligned_m'])}   "
            f"{f(ev['landmark_rmse_m'])} / {f(ev['landmark_rmse_aligned_m'])}   "
            f"{f(ev['landmark_mean_error_aligned_m'])}   {seconds:6.1f}")
