"""``sensor-slam demo`` sections: Plaza 2 range-only SLAM, ours vs gtsam's example practice
(``demo``); self-tuned mixture noise in gtsam's own landmark factors vs gtsam's robust losses on a
simulated problem (``mixture_demo``)."""
from __future__ import annotations

import math
from pathlib import Path

import gtsam
import numpy as np

from slam.datasets.registry import load_dataset
from slam.landmark_peers import gtsam_plaza_practice
from slam.landmark_report import evaluate, plot_result, table_row as _row
from slam.landmarks import run_landmark_slam, suggested_config
from slam.optimize import optimize
from slam.selftune import em_bearing_range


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


def mixture_demo(out_dir, seed: int = 0, n_poses: int = 300, outlier_rate: float = 0.3) -> dict:
    """Simulated range-bearing SLAM with 30 % outliers (half short, half random): gtsam's
    Gaussian / Huber / Cauchy vs ours (em_bearing_range, self-tuned); table + PNG (trajectories,
    range residuals by most responsible component)."""
    import time
    from pathlib import Path

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from factors import landmark as lmf
    from factors import noise as nz
    from factors.detection import Detection2D
    from slam.evaluate import align_se2, apply_se2

    X, L = gtsam.symbol_shorthand.X, gtsam.symbol_shorthand.L
    rng = np.random.default_rng(seed)
    sr, sb, zvis, zmax = 0.1, 0.02, 12.0, 20.0
    odo_sig = np.array([0.03, 0.03, 0.005])
    t = np.linspace(0, 2 * math.pi, n_poses, endpoint=False)
    xy = np.stack([15 * np.sin(3 * t), 15 * np.sin(2 * t + 0.5)], axis=1)
    d = np.roll(xy, -1, axis=0) - xy
    th = np.arctan2(d[:, 1], d[:, 0])
    poses = [gtsam.Pose2(float(a), float(b), float(c)) for (a, b), c in zip(xy, th)]
    lms = rng.uniform(-18, 18, (60, 2))
    det = Detection2D(sr, sb)
    meas = []
    for i in range(n_poses):
        ze = det.expected(np.broadcast_to(np.array([*xy[i], th[i]]), (len(lms), 3)), lms)
        vis = np.flatnonzero(ze[:, 0] < zvis)
        pick = rng.choice(vis, 5, replace=False) if vis.size >= 5 else np.argsort(ze[:, 0])[:5]
        for j in pick:
            z = det.rvs(ze[j], random_state=rng)
            if rng.random() < outlier_rate:
                if rng.random() < 0.5:
                    z[0] = rng.uniform(0, ze[j, 0])
                else:
                    z = np.array([rng.uniform(0, zmax), rng.uniform(-math.pi, math.pi)])
            meas.append((i, int(j), z))
    odos = [poses[i - 1].between(poses[i]).compose(gtsam.Pose2(*rng.normal(0, odo_sig)))
            for i in range(1, n_poses)]
    init = gtsam.Values()
    cur = poses[0]
    dr = [cur]
    for o in odos:
        cur = cur.compose(o)
        dr.append(cur)
    for i, p in enumerate(dr):
        init.insert(X(i), p)
    proj: dict[int, list] = {}
    for i, j, z in meas:
        proj.setdefault(j, []).append(dr[i].transformFrom(z[0] * np.array([math.cos(z[1]), math.sin(z[1])])))
    for j, ps in proj.items():
        init.insert(L(j), np.median(np.array(ps), axis=0))

    def base():
        g = gtsam.NonlinearFactorGraph()
        g.add(gtsam.PriorFactorPose2(X(0), poses[0], gtsam.noiseModel.Isotropic.Sigma(3, 1e-4)))
        on = gtsam.noiseModel.Diagonal.Sigmas(odo_sig)
        for i, o in enumerate(odos, start=1):
            g.add(gtsam.BetweenFactorPose2(X(i - 1), X(i), o, on))
        return g

    def joint(nm):
        g = base()
        for i, j, z in meas:
            g.add(lmf.bearing_range_factor_2d(X(i), L(j), z[1], z[0], nm))
        return g

    def errors(v):
        est = np.array([v.atPose2(X(i)).translation() for i in range(n_poses)])
        R, tt = align_se2(est, xy)
        a = float(np.sqrt(np.mean(np.sum((apply_se2(R, tt, est) - xy) ** 2, axis=1))))
        keys = sorted(proj)
        le = apply_se2(R, tt, np.array([v.atPoint2(L(j)) for j in keys]))
        return a, float(np.sqrt(np.mean(np.sum((le - lms[keys]) ** 2, axis=1)))), est

    sig = np.array([sb, sr])
    rows = []
    ests = {}
    for name in ("gaussian", "huber", "cauchy"):
        t0 = time.perf_counter()
        r = optimize(joint(nz.robust_model(name, sig)), init, "lm")
        a, le, est = errors(r.values)
        rows.append((f"gtsam {name}", a, le, time.perf_counter() - t0))
        ests[name] = est
    # ours: the joint hit / short / rand mixture by EM, self-tuned from a broad start
    readings = [(X(i), L(j), z[1], z[0]) for i, j, z in meas]
    start = nz.BearingRangeMixture(10 * sb, 10 * sr, 0.5, 0.25, 0.25, zmax)
    t0 = time.perf_counter()
    st = em_bearing_range(base(), init, readings, start, max_rounds=60, anneal=30.0)
    a, le, est = errors(st.values)
    rows.append(("ours: EM hit/short/rand", a, le, time.perf_counter() - t0))
    ests["ours"] = est
    fm = st.noise
    print(f"{n_poses} poses, {len(lms)} landmarks, {len(meas)} range-bearing readings, "
          f"{outlier_rate:.0%} outliers (half short, half random)")
    print(f"{'method':26s} {'ATE m':>8s} {'landmarks m':>12s} {'time s':>7s}")
    for name, a, le, sec in rows:
        print(f"{name:26s} {a:8.3f} {le:12.3f} {sec:7.2f}")
    print(f"self-tuned in {st.rounds} EM rounds: sigma_bearing {fm.sigma_bearing:.4f} rad (true {sb}), "
          f"sigma_range {fm.sigma_range:.4f} m (true {sr}), weights hit/short/rand "
          f"{fm.weights[0]:.3f}/{fm.weights[1]:.3f}/{fm.weights[2]:.3f} "
          f"(simulated {1 - outlier_rate:.2f}/{outlier_rate / 2:.2f}/{outlier_rate / 2:.2f})")
    unit = gtsam.noiseModel.Unit.Create(2)
    resid = np.array([lmf.bearing_range_factor_2d(kx, kl, b, z, unit).unwhitenedError(st.values)
                      for kx, kl, b, z in readings])
    zr = np.array([r[3] for r in readings])
    cls = np.argmax(fm.responsibilities(resid[:, 0], resid[:, 1], zr), axis=0)

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.8))
    ax[0].plot(xy[:, 0], xy[:, 1], "k-", lw=2, label="truth")
    for name, style in (("gaussian", "r-"), ("huber", "m-"), ("ours", "g-")):
        ax[0].plot(ests[name][:, 0], ests[name][:, 1], style, lw=1, label=name)
    ax[0].plot(lms[:, 0], lms[:, 1], "k+", ms=6)
    ax[0].set_aspect("equal")
    ax[0].legend(fontsize=8)
    ax[0].set_title(f"trajectories (raw estimates), {outlier_rate:.0%} outliers")
    bins = np.linspace(-1.0, 12.0, 131)
    ax[1].hist([resid[cls == k, 1] for k in range(3)], bins=bins, stacked=True,
               color=["tab:green", "tab:orange", "tab:red"], label=["hit", "short", "rand"])
    ax[1].set_yscale("log")
    ax[1].set_xlabel("z* - z  (m): predicted minus measured range")
    ax[1].set_title("range residuals at the solution, by most responsible component")
    ax[1].legend(fontsize=8)
    fig.tight_layout()
    png = out / "landmark_mixture.png"
    fig.savefig(png, dpi=110)
    plt.close(fig)
    print(f"wrote {png}")
    return {"rows": rows, "selftune": st}
