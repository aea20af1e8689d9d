"""Landmark factors with mixture noise vs gtsam's built-in losses, one simulated problem.

1000 poses, 100 landmarks, 5000 range-bearing readings (Thrun et al. table 6.4 noise), odometry.
Outliers at 0 / 10 / 30 / 50 %: half "short" (range uniform in [0, z], bearing as measured),
half random (range uniform in [0, z_max], bearing uniform). Same initial estimate for all
(dead reckoning; each landmark at the median of its readings projected from those poses):
    gaussian, huber, cauchy, dcs   gtsam mEstimators on BearingRangeFactor2D, LM
    gnc                            gtsam.GncLMOptimizer (TLS), odometry as known inliers
    ours-fixed / ours-selftuned    factors.noise.BearingRangeMixture (hit / short / rand on the
                                   joint reading, short only for z <= z*) by EM
                                   (slam.selftune.em_bearing_range; x-steps on gtsam's own
                                   BearingRangeFactor2D): fixed = nominal sigmas, weights
                                   0.8/0.1/0.1; selftuned = EM also of sigmas and weights from a
                                   broad start (10 x sigmas, 0.5/0.25/0.25); both graduated:
                                   x-step sigmas x max(1, 30 * 0.5^round)
    ours-robust-*                  factors.noise.GaussianUniform (2-D) as the Robust noise model
                                   of BearingRangeFactor2D (error == -log p), LM; fixed =
                                   nominal sigmas, w_inlier 0.9; selftuned = slam.selftune from
                                   10 x sigmas, w_inlier 0.5
    ours-split-*                   BearingFactor2D + RangeFactor2D, a 1-D GaussianUniform each
                                   (range outliers at 0.5 / median(z) + 0.5 / z_max)
Reports pose ATE (RMSE of positions after SE(2) alignment) and landmark RMSE (same alignment),
per-LM-iteration and per-linearize times vs gtsam's Gaussian, and the CustomFactor copy trap
(gtsam LM vs slam.optimize on 5000 CustomFactors). ``--seeds N`` instead prints mean ATE over
seeds 0..N-1 for gnc, cauchy and ours at 30 / 50 %.

    python benchmarks/landmark_factors.py [--json] [--seed 0] [--rates 0,0.1,0.3,0.5]
    python benchmarks/landmark_factors.py --seeds 5
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time

import gtsam
import numpy as np

from factors import landmark as lm
from factors import noise
from factors.detection import Detection2D
from slam.evaluate import align_se2, apply_se2
from slam.optimize import optimize
from slam.selftune import em_bearing_range, selftune

X = gtsam.symbol_shorthand.X
L = gtsam.symbol_shorthand.L

N_POSES, N_LM, N_MEAS = 1000, 100, 5000
SIGMA_R, SIGMA_B = 0.1, 0.02
Z_VIS, Z_MAX = 15.0, 20.0
ODO_SIGMA = np.array([0.03, 0.03, 0.005])
W_FIXED = 0.9
SELFTUNE_SCALE = 10.0
EM_ANNEAL = 30.0   # graduated sigmas x max(1, 30 * 0.5^round) in the EM x-steps
# the tables in BENCHMARKS.md were measured with the plain selftune (before the graduated start,
# the MAP prior and the posterior variance became its defaults); this start is already broad
PLAIN_SELFTUNE = dict(graduated=False, posterior_variance=False, prior_nu=0.0)
METHODS = ("gaussian", "huber", "cauchy", "dcs", "gnc",
           "ours-fixed", "ours-selftuned",                    # EM, joint hit/short/rand mixture
           "ours-robust-fixed", "ours-robust-selftuned",      # Robust, 2-D Gaussian-uniform
           "ours-split-fixed", "ours-split-selftuned")        # Robust, 1-D per dimension


def simulate(seed: int):
    """Ground truth, odometry and clean range-bearing readings (exactly 5 per pose)."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 2 * math.pi, N_POSES, endpoint=False)
    xy = np.stack([25 * np.sin(3 * t), 25 * np.sin(2 * t + 0.5)], axis=1)
    d = np.roll(xy, -1, axis=0) - xy
    th = np.arctan2(d[:, 1], d[:, 0])
    poses = [gtsam.Pose2(float(x), float(y), float(a)) for (x, y), a in zip(xy, th)]
    lms = rng.uniform(-32, 32, (N_LM, 2))
    det = Detection2D(SIGMA_R, SIGMA_B)
    pose_arr = np.column_stack([xy, th])
    readings = []  # (pose index, landmark index, clean z (range, bearing), true range)
    for i in range(N_POSES):
        z_exp = det.expected(np.broadcast_to(pose_arr[i], (N_LM, 3)), lms)
        vis = np.flatnonzero(z_exp[:, 0] < Z_VIS)
        if vis.size >= 5:
            pick = rng.choice(vis, 5, replace=False)
        else:
            pick = np.argsort(z_exp[:, 0])[:5]
        z = det.rvs(z_exp[pick], random_state=rng)
        for j, zz, ze in zip(pick, z, z_exp[pick]):
            readings.append((i, int(j), zz, float(ze[0])))
    odos = []
    for i in range(1, N_POSES):
        rel = poses[i - 1].between(poses[i])
        odos.append(rel.compose(gtsam.Pose2(*rng.normal(0, ODO_SIGMA))))
    return poses, lms, readings, odos


def corrupt(readings, rate: float, seed: int):
    """Replace a fraction ``rate`` of readings: half short, half random."""
    rng = np.random.default_rng(seed + 1000)
    out = []
    flags = []
    for i, j, z, z_true in readings:
        z = z.copy()
        bad = rng.random() < rate
        if bad:
            if rng.random() < 0.5:
                z[0] = rng.uniform(0, z_true)                    # short: an occluder in front
            else:
                z = np.array([rng.uniform(0, Z_MAX), rng.uniform(-math.pi, math.pi)])
        out.append((i, j, z))
        flags.append(bad)
    return out, np.array(flags)


def initial_values(poses, odos, meas):
    v = gtsam.Values()
    cur = poses[0]
    dr = [cur]
    v.insert(X(0), cur)
    for i, o in enumerate(odos, start=1):
        cur = cur.compose(o)
        dr.append(cur)
        v.insert(X(i), cur)
    proj: dict[int, list] = {}
    for i, j, z in meas:
        p = dr[i].transformFrom(z[0] * np.array([math.cos(z[1]), math.sin(z[1])]))
        proj.setdefault(j, []).append(p)
    for j in sorted(proj):
        v.insert(L(j), np.median(np.array(proj[j]), axis=0))
    return v


def build_graph(poses, odos, meas, nm):
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorPose2(X(0), poses[0], gtsam.noiseModel.Isotropic.Sigma(3, 1e-4)))
    odo = gtsam.noiseModel.Diagonal.Sigmas(ODO_SIGMA)
    for i, o in enumerate(odos, start=1):
        g.add(gtsam.BetweenFactorPose2(X(i - 1), X(i), o, odo))
    first = g.size()
    for i, j, z in meas:
        g.add(lm.bearing_range_factor_2d(X(i), L(j), z[1], z[0], nm))
    return g, list(range(first, g.size()))


def build_split_graph(poses, odos, meas, nm_bearing, nm_range):
    """Each reading as gtsam's BearingFactor2D + RangeFactor2D, each with its own 1-D mixture
    (a short reading keeps its good bearing; outlier levels per dimension)."""
    g, _ = build_graph(poses, odos, [], None)
    ib, ir = [], []
    for i, j, z in meas:
        ib.append(g.size())
        g.add(lm.bearing_factor_2d(X(i), L(j), z[1], nm_bearing))
        ir.append(g.size())
        g.add(lm.range_factor_2d(X(i), L(j), z[0], nm_range))
    return g, ib, ir


def range_outlier_density(meas) -> float:
    """Outlier level of a range: the beam model's short (uniform on [0, z]) and rand (uniform on
    [0, z_max]) components with equal weights, at the median measured range."""
    zm = float(np.median([z[0] for _, _, z in meas]))
    return 0.5 / zm + 0.5 / Z_MAX


def errors(values, poses, lms, keys) -> tuple[float, float]:
    """(pose ATE, landmark RMSE) in metres after the SE(2) least-squares alignment of the
    trajectory to the truth (slam.evaluate.align_se2), the same transform applied to landmarks."""
    est = np.array([values.atPose2(X(i)).translation() for i in range(len(poses))])
    gt = np.array([p.translation() for p in poses])
    R, t = align_se2(est, gt)
    ate = float(np.sqrt(np.mean(np.sum((apply_se2(R, t, est) - gt) ** 2, axis=1))))
    le = np.array([values.atPoint2(L(j)) for j in keys])
    lrmse = float(np.sqrt(np.mean(np.sum((apply_se2(R, t, le) - lms[keys]) ** 2, axis=1))))
    return ate, lrmse


def time_linearize(g, v, repeats: int = 15) -> float:
    """Best-of-N seconds of one graph.linearize + graph.error (what every iteration pays)."""
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        g.linearize(v)
        g.error(v)
        best = min(best, time.perf_counter() - t0)
    return best


def time_lm_iteration(g, v, iterations: int = 5, repeats: int = 5) -> float:
    """Best-of-N seconds per gtsam LM iteration (linearize + solve + error(s)), fixed count."""
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(iterations)
    p.setRelativeErrorTol(0.0)
    p.setAbsoluteErrorTol(0.0)
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        opt = gtsam.LevenbergMarquardtOptimizer(g, v, p)
        opt.optimize()
        best = min(best, (time.perf_counter() - t0) / max(opt.iterations(), 1))
    return best


def time_custom_factor_optimisers(poses, odos, meas, init, iterations: int = 3) -> dict:
    """The CustomFactor Values-copy trap: the same graph with the 5000 readings as CustomFactors
    (bearing-range with an identity body_T_sensor), seconds per LM iteration in gtsam's own
    LevenbergMarquardtOptimizer vs slam.optimize's Python-driven loop."""
    g, _ = build_graph(poses, odos, [], None)
    nm = gtsam.noiseModel.Diagonal.Sigmas(np.array([SIGMA_B, SIGMA_R]))
    for i, j, z in meas:
        g.add(lm.bearing_range_factor_2d(X(i), L(j), z[1], z[0], nm, body_T_sensor=gtsam.Pose2()))
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(iterations)
    p.setRelativeErrorTol(0.0)
    p.setAbsoluteErrorTol(0.0)
    t0 = time.perf_counter()
    opt = gtsam.LevenbergMarquardtOptimizer(g, init, p)
    opt.optimize()
    t_gtsam = (time.perf_counter() - t0) / max(opt.iterations(), 1)
    err_gtsam = float(opt.error())
    r = optimize(g, init, "lm", max_iterations=iterations, rel_tol=0.0, abs_tol=0.0)
    t_py = r.seconds / max(r.iterations, 1)
    return {"gtsam_lm_s_per_iteration": t_gtsam, "python_loop_s_per_iteration": t_py,
            "speedup": t_gtsam / t_py, "gtsam_error": err_gtsam, "python_loop_error": r.final_error,
            "iterations": iterations}


def run_method(name, poses, odos, meas, init):
    sig = np.array([SIGMA_B, SIGMA_R])
    u = 1.0 / (2 * math.pi * Z_MAX)
    t0 = time.perf_counter()
    if name == "gnc":
        g, idx = build_graph(poses, odos, meas, gtsam.noiseModel.Diagonal.Sigmas(sig))
        p = gtsam.GncLMParams()
        p.setKnownInliers(list(range(idx[0])))  # prior + odometry
        opt = gtsam.GncLMOptimizer(g, init, p)
        opt.setInlierCostThresholdsAtProbability(0.99)
        values = opt.optimize()
        info = {"iterations": None}
    elif name in ("ours-fixed", "ours-selftuned"):
        base, _ = build_graph(poses, odos, [], None)
        readings = [(X(i), L(j), z[1], z[0]) for i, j, z in meas]
        if name == "ours-fixed":
            mix = noise.BearingRangeMixture(SIGMA_B, SIGMA_R, 0.8, 0.1, 0.1, Z_MAX)
        else:
            mix = noise.BearingRangeMixture(SIGMA_B * SELFTUNE_SCALE, SIGMA_R * SELFTUNE_SCALE,
                                            0.5, 0.25, 0.25, Z_MAX)
        st = em_bearing_range(base, init, readings, mix, fit=(name == "ours-selftuned"), max_rounds=60,
                              anneal=EM_ANNEAL)
        values = st.values
        info = {"iterations": sum(x.iterations for x in st.results), "rounds": st.rounds,
                "weights": st.noise.weights.tolist(),
                "sigma": [st.noise.sigma_bearing, st.noise.sigma_range]}
    elif name in ("ours-split-fixed", "ours-split-selftuned"):
        ub, ur = 1.0 / (2 * math.pi), range_outlier_density(meas)
        if name == "ours-split-fixed":
            g, ib, ir = build_split_graph(poses, odos, meas, noise.GaussianUniform(SIGMA_B, W_FIXED, ub),
                                          noise.GaussianUniform(SIGMA_R, W_FIXED, ur))
            r = optimize(g, init, "lm")
            values = r.values
            info = {"iterations": r.iterations}
        else:
            nb = noise.GaussianUniform(SIGMA_B * SELFTUNE_SCALE, 0.5, ub)
            nr = noise.GaussianUniform(SIGMA_R * SELFTUNE_SCALE, 0.5, ur)
            g, ib, ir = build_split_graph(poses, odos, meas, nb, nr)
            st = selftune(g, init, [nb, nr], [ib, ir], max_rounds=15, **PLAIN_SELFTUNE)
            values = st.values
            info = {"iterations": sum(x.iterations for x in st.results), "rounds": st.rounds,
                    "w_inlier": [m.w_inlier for m in st.noise],
                    "sigma": [float(m.sigma[0]) for m in st.noise]}
    elif name.startswith("ours-robust"):
        fixed = noise.GaussianUniform(sig, W_FIXED, u)
        g, idx = build_graph(poses, odos, meas, fixed)
        if name == "ours-robust-fixed":
            r = optimize(g, init, "lm")
            values = r.values
            info = {"iterations": r.iterations}
        else:
            # no knowledge of the noise: start EM from a broad mixture (10 x the nominal sigmas,
            # half inliers); the rounds narrow it to the data (and act as a continuation)
            broad = noise.GaussianUniform(sig * SELFTUNE_SCALE, 0.5, u)
            g, idx = build_graph(poses, odos, meas, broad)
            st = selftune(g, init, broad, idx, max_rounds=15, **PLAIN_SELFTUNE)
            values = st.values
            info = {"iterations": sum(x.iterations for x in st.results), "rounds": st.rounds,
                    "w_inlier": st.noise.w_inlier, "sigma": st.noise.sigma.tolist()}
    else:
        g, idx = build_graph(poses, odos, meas, noise.robust_model(name, sig))
        r = optimize(g, init, "lm")
        values = r.values
        info = {"iterations": r.iterations}
    info["seconds"] = time.perf_counter() - t0
    return values, info


SEED_METHODS = ("cauchy", "gnc", "ours-selftuned", "ours-robust-selftuned", "ours-split-selftuned")


def seeds_summary(n: int, rates, as_json: bool) -> int:
    """Mean (and worst) ATE and landmark RMSE over seeds 0..n-1: one seed is one noise draw."""
    from tqdm import tqdm
    res = {m: {f"{r:g}": [] for r in rates} for m in SEED_METHODS}
    ref = []
    jobs = [(s, r) for s in range(n) for r in rates]
    for seed in tqdm(range(n), desc="seeds", file=sys.stderr):
        poses, lms, readings, odos = simulate(seed)
        meas0, _ = corrupt(readings, 0.0, seed)
        v0, _ = run_method("gaussian", poses, odos, meas0, initial_values(poses, odos, meas0))
        ref.append(errors(v0, poses, lms, sorted({j for _, j, _ in meas0}))[0])
        for rate in rates:
            meas, _ = corrupt(readings, rate, seed)
            init = initial_values(poses, odos, meas)
            keys = sorted({j for _, j, _ in meas})
            for m in SEED_METHODS:
                v, _ = run_method(m, poses, odos, meas, init)
                res[m][f"{rate:g}"].append(errors(v, poses, lms, keys))
    del jobs
    summary = {m: {k: {"ate_mean": float(np.mean([e[0] for e in v])), "ate_max": float(np.max([e[0] for e in v])),
                       "lm_rmse_mean": float(np.mean([e[1] for e in v]))} for k, v in d.items()}
               for m, d in res.items()}
    wins = {m: {k: int(sum(a[0] < b[0] for a, b in zip(res[m][k], res["gnc"][k]))) for k in res[m]}
            for m in SEED_METHODS if m != "gnc"}
    out = {"seeds": n, "gaussian_0_outliers_ate_mean": float(np.mean(ref)), "summary": summary,
           "ate_wins_vs_gnc": wins}
    if as_json:
        print(json.dumps(out))
        return 0
    print(f"{n} seeds; gtsam Gaussian without outliers: mean ATE {np.mean(ref):.4f} m")
    print("| method | " + " | ".join(f"ATE mean {float(k) * 100:g}% | ATE max {float(k) * 100:g}% | LM RMSE mean {float(k) * 100:g}%"
                                      for k in summary[SEED_METHODS[0]]) + " | ATE wins vs gnc |")
    print("|" + "---|" * (2 + 3 * len(rates)))
    for m in SEED_METHODS:
        cells = []
        for k, d in summary[m].items():
            cells += [f"{d['ate_mean']:.4f}", f"{d['ate_max']:.4f}", f"{d['lm_rmse_mean']:.4f}"]
        w = "" if m == "gnc" else ", ".join(f"{int(wins[m][k])}/{n}" for k in wins[m])
        print(f"| {m} | " + " | ".join(cells) + f" | {w} |")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rates", default="0,0.1,0.3,0.5")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--seeds", type=int, default=0,
                    help="mean ATE / landmark RMSE over seeds 0..N-1 (gnc, cauchy, ours) instead")
    ap.add_argument("--no-custom-factor-timing", dest="custom_factor_timing", action="store_false",
                    help="skip the CustomFactor Values-copy-trap timing (gtsam LM vs slam.optimize)")
    a = ap.parse_args(argv)
    rates = [float(x) for x in a.rates.split(",")]
    methods = [m for m in a.methods.split(",") if m]
    for m in methods:
        if m not in METHODS:
            raise SystemExit(f"--methods: unknown method {m!r} (choose from {', '.join(METHODS)})")
    from tqdm import tqdm

    if a.seeds:
        return seeds_summary(int(a.seeds), rates=[r for r in rates if r > 0] or [0.3, 0.5], as_json=a.json)
    poses, lms, readings, odos = simulate(a.seed)
    assert len(readings) == N_MEAS

    # ---- factor cost: one linearize + error, our mixture vs gtsam's Gaussian (same readings)
    meas0, _ = corrupt(readings, 0.0, a.seed)
    init0 = initial_values(poses, odos, meas0)
    sig = np.array([SIGMA_B, SIGMA_R])
    g_gauss, _ = build_graph(poses, odos, meas0, gtsam.noiseModel.Diagonal.Sigmas(sig))
    g_mix, _ = build_graph(poses, odos, meas0, noise.GaussianUniform(sig, W_FIXED, 1 / (2 * math.pi * Z_MAX)))
    t_gauss = time_linearize(g_gauss, init0)
    t_mix = time_linearize(g_mix, init0)
    # the same, only the 5000 landmark factors (the odometry factors are identical in both)
    lm_g = gtsam.NonlinearFactorGraph()
    lm_m = gtsam.NonlinearFactorGraph()
    for i in range(N_POSES, g_gauss.size()):
        lm_g.add(g_gauss.at(i))
        lm_m.add(g_mix.at(i))
    t_lm_gauss = time_linearize(lm_g, init0)
    t_lm_mix = time_linearize(lm_m, init0)
    g_split, _, _ = build_split_graph(poses, odos, meas0, noise.GaussianUniform(SIGMA_B, W_FIXED, 1 / (2 * math.pi)),
                                      noise.GaussianUniform(SIGMA_R, W_FIXED, range_outlier_density(meas0)))
    g_split_gauss, _, _ = build_split_graph(poses, odos, meas0, gtsam.noiseModel.Isotropic.Sigma(1, SIGMA_B),
                                            gtsam.noiseModel.Isotropic.Sigma(1, SIGMA_R))
    t_split = time_linearize(g_split, init0)
    it_gauss = time_lm_iteration(g_gauss, init0)
    it_mix = time_lm_iteration(g_mix, init0)
    it_split = time_lm_iteration(g_split, init0)
    it_split_gauss = time_lm_iteration(g_split_gauss, init0)
    # ours (EM): an x-step graph = the same BearingRangeFactor2D with per-reading Diagonal sigmas
    em_mix = noise.BearingRangeMixture(SIGMA_B, SIGMA_R, 0.8, 0.1, 0.1, Z_MAX)
    unit = gtsam.noiseModel.Unit.Create(2)
    rr = np.array([lm.bearing_range_factor_2d(X(i), L(j), z[1], z[0], unit).unwhitenedError(init0)
                   for i, j, z in meas0])
    em_sig = em_mix.irls_sigmas(rr[:, 0], rr[:, 1], np.array([z[0] for _, _, z in meas0]))
    g_em, _ = build_graph(poses, odos, [], None)
    for (i, j, z), sg in zip(meas0, em_sig):
        g_em.add(lm.bearing_range_factor_2d(X(i), L(j), z[1], z[0], gtsam.noiseModel.Diagonal.Sigmas(sg)))
    it_em = time_lm_iteration(g_em, init0)

    trap = time_custom_factor_optimisers(poses, odos, meas0, init0) if a.custom_factor_timing else None

    ate_tab = {m: {} for m in methods}
    lm_tab = {m: {} for m in methods}
    info_tab = {m: {} for m in methods}
    jobs = [(r, m) for r in rates for m in methods]
    cache = {}
    for rate, m in tqdm(jobs, desc="landmark_factors", file=sys.stderr):
        if rate not in cache:
            meas, flags = corrupt(readings, rate, a.seed)
            cache[rate] = (meas, flags, initial_values(poses, odos, meas))
        meas, flags, init = cache[rate]
        values, info = run_method(m, poses, odos, meas, init)
        key = f"{rate:g}"
        ate_tab[m][key], lm_tab[m][key] = errors(values, poses, lms, sorted({j for _, j, _ in meas}))
        info["outlier_fraction"] = float(flags.mean())
        info_tab[m][key] = info

    solve_ratio = {m: {k: info_tab[m][k]["seconds"] / info_tab["gaussian"][k]["seconds"] for k in info_tab[m]}
                   for m in methods} if "gaussian" in methods else None
    out = {
        "solve_time_ratio_vs_gaussian_lm": solve_ratio,
        "problem": {"poses": N_POSES, "landmarks": N_LM, "measurements": N_MEAS, "seed": a.seed,
                    "sigma_range": SIGMA_R, "sigma_bearing": SIGMA_B, "z_max": Z_MAX},
        # wall time per LM iteration on the whole problem / gtsam Gaussian (what a user pays);
        # ours (EM): its x-step graph (the same factors, per-reading Diagonal sigmas)
        "time_ratio_vs_builtin": {"ours": it_em / it_gauss, "ours-split": it_split / it_gauss,
                                  "ours-robust": it_mix / it_gauss,
                                  # the split structure itself with Gaussian noise (10000 factors)
                                  "gtsam-gaussian-split": it_split_gauss / it_gauss},
        # one graph.linearize + graph.error, whole graph and the 5000 landmark factors alone
        "time_ratio_linearize_error": {"ours-split": t_split / t_gauss, "ours-robust": t_mix / t_gauss},
        "time_ratio_landmark_factors_only": t_lm_mix / t_lm_gauss,
        "seconds": {"lm_iteration gtsam-gaussian": it_gauss, "lm_iteration ours-robust": it_mix,
                    "lm_iteration ours-split": it_split, "linearize+error ours-split": t_split,
                    "lm_iteration ours (EM x-step)": it_em,
                    "lm_iteration gtsam-gaussian-split": it_split_gauss,
                    "linearize+error gtsam-gaussian": t_gauss, "linearize+error ours-robust": t_mix,
                    "landmark-only gtsam-gaussian": t_lm_gauss, "landmark-only ours-robust": t_lm_mix},
        "custom_factor_lm": trap,
        "ate_m": ate_tab,
        "landmark_rmse_m": lm_tab,
        "details": info_tab,
    }
    if a.json:
        print(json.dumps(out))
        return 0
    print(f"problem: {N_POSES} poses, {N_LM} landmarks, {N_MEAS} range-bearing readings, seed {a.seed}")
    print(f"one LM iteration: gtsam Gaussian {it_gauss * 1e3:.1f} ms; ours-robust {it_mix * 1e3:.1f} ms "
          f"({it_mix / it_gauss:.2f}x); ours-split {it_split * 1e3:.1f} ms ({it_split / it_gauss:.2f}x), "
          f"the split structure with Gaussian noise {it_split_gauss * 1e3:.1f} ms ({it_split_gauss / it_gauss:.2f}x); "
          f"ours (EM) x-step {it_em * 1e3:.1f} ms ({it_em / it_gauss:.2f}x) + an E-step per round")
    print(f"one linearize+error: gtsam Gaussian {t_gauss * 1e3:.2f} ms, ours-robust {t_mix * 1e3:.2f} ms "
          f"({t_mix / t_gauss:.2f}x), ours-split {t_split * 1e3:.2f} ms ({t_split / t_gauss:.2f}x); "
          f"the 5000 landmark factors alone, robust vs Gaussian: {t_lm_mix / t_lm_gauss:.2f}x")
    if trap is not None:
        print(f"5000 CustomFactors, one LM iteration: gtsam LevenbergMarquardtOptimizer "
              f"{trap['gtsam_lm_s_per_iteration']:.2f} s, slam.optimize Python loop "
              f"{trap['python_loop_s_per_iteration']:.3f} s -> {trap['speedup']:.1f}x faster "
              f"(errors after {trap['iterations']} iterations {trap['gtsam_error']:.6g} vs "
              f"{trap['python_loop_error']:.6g})")
    head = "| method | " + " | ".join(f"ATE {float(r) * 100:g}%" for r in ate_tab[methods[0]]) + " | " + \
        " | ".join(f"LM RMSE {float(r) * 100:g}%" for r in ate_tab[methods[0]]) + " | solve s (max) |"
    print(head)
    print("|" + "---|" * (2 + 2 * len(rates)))
    for m in methods:
        row = [f"{ate_tab[m][k]:.4f}" for k in ate_tab[m]] + [f"{lm_tab[m][k]:.4f}" for k in lm_tab[m]]
        print(f"| {m} | " + " | ".join(row) + f" | {max(i['seconds'] for i in info_tab[m].values()):.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
