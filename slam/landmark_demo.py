"""``sensor-slam demo`` section: Plaza 2 range-only SLAM, ours vs gtsam's example practice."""
from __future__ import annotations

from pathlib import Path

from slam.datasets.registry import load_dataset
from slam.landmark_peers import gtsam_plaza_practice
from slam.landmark_report import evaluate, plot_result, table_row as _row
from slam.landmarks import run_landmark_slam, suggested_config


def demo(out: Path) -> None:
    """Plaza 2 range-only SLAM from the gtsam wheel: ours vs gtsam's example practice (table + PNG)."""
    from slam.evaluate import ate, landmark_errors
    log = load_dataset("plaza2")
    print(f"Plaza 2 ({log.extra['source']}): {log.extra['dr_rows']} odometry rows, "
          f"{len(log.meas_pose)} ranges to {len(log.landmark_ids)} beacons; ground truth: GPS path + surveyed beacons")
    res = run_landmark_slam(log, suggested_config(log, sensor="range", noise="mixture-adaptive"))
    ev = evaluate(log, res)
    gt_t, gt_p, gt_l, gt_s = gtsam_plaza_practice(log)
    a = ate(gt_t, gt_p, log.gt_times, log.gt_poses)
    le = landmark_errors(gt_l, log.gt_landmarks, a.R, a.t)
    ev_g = dict(ev, ate_rmse_m=a.rmse_raw, ate_rmse_aligned_m=a.rmse_aligned, landmark_rmse_m=le.rmse_raw,
                landmark_rmse_aligned_m=le.rmse_aligned, landmark_mean_error_aligned_m=le.mean_aligned)
    ev_dr = {k: None for k in ev}
    ev_dr.update(ate_rmse_m=ev["dead_reckoning_ate_rmse_m"], ate_rmse_aligned_m=ev["dead_reckoning_ate_rmse_aligned_m"])
    print(f"{'method':<47} {'path RMSE m':>13}   {'beacon RMSE m':>13}   {'mean':>5}   {'s':>6}")
    print(f"{'':<47} {'raw / aligned':>13}   {'raw / aligned':>13}   {'align':>5}")
    print(_row("dead reckoning (odometry only)", ev_dr, 0.0))
    print(_row("gtsam example (sigma 100 m, Tukey 15, random)", ev_g, gt_s))
    print(_row("ours (trilateration init, EM mixture + scale)", ev, res.seconds))
    p = res.noise
    print(f"EM-fitted range model: z = {p.range_offset:+.3f} m + {p.range_scale:.4f} * d, sigma "
          f"{p.range_sigma:.3f} m, inlier weight {p.inlier_weight:.3f}  (README: a=0.01, b=1.070, std 0.56)")
    ok = lambda b: "met" if b else "MISSED"  # noqa: E731
    print(f"targets: aligned path <= 0.40 m {ok(ev['ate_rmse_aligned_m'] <= 0.4)}, mean beacon error <= 0.30 m "
          f"{ok(ev['landmark_mean_error_aligned_m'] <= 0.3)}, raw path below dead reckoning "
          f"{ok(ev['ate_rmse_m'] < ev['dead_reckoning_ate_rmse_m'])}")
    png = plot_result(log, res, Path(out) / "plaza2.png", "Plaza 2 range-only: ours vs gtsam example",
                      others={"gtsam example": (gt_t, gt_p)})
    print(f"wrote {png}")
