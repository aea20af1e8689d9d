"""Outlier stress on real data: MR.CLAM Dataset 7, robot 1, range-bearing, corrupted ranges.

The problem a GTSAM user has: a keyframe graph of odometry (BetweenFactorPose2) + one reading
per landmark sighting; poses started by dead reckoning, each landmark at its first sighting
(the inverted range-bearing reading). A fraction p of the ranges is replaced by outliers (half
uniform in (0, measured range), half uniform in (0, 10 m)); bearings are kept. Same graph, same
start for every method:

    gtsam gaussian / huber / cauchy / geman_mcclure / dcs
                   BearingRangeFactor2D with gtsam's mEstimators (factors.noise.robust_model,
                   their documented constants), LevenbergMarquardtOptimizer
    gtsam gnc-gm / gnc-tls
                   gtsam.GncLMOptimizer (Geman-McClure / TLS), odometry + prior known inliers
    ours           gtsam's own factors with our mixture noise as the drop-in: each reading as
                   BearingFactor2D + RangeFactor2D (bearing and range fail independently), a
                   factors.noise.GaussianUniform each, tuned by slam.selftune from the plain
                   start (graduated: the inlier sigma starts at the spread of the residuals at the
                   initial estimate and EM shrinks it; MAP-EM prior against collapse). No sigma
                   is given to it, no warm start.

gtsam's losses need a sigma: they get the ORACLE sigmas (the spread of the residuals of the
clean readings at the Vicon ground truth, computed here), an advantage ours does not have. The
odometry noise is the one of the landmark pipeline (slam.landmarks) for every method.
Reports SE(2)-aligned ATE, landmark RMSE (same alignment), time; ratios to gtsam Cauchy.

    python benchmarks/outlier_stress.py [--seeds 3] [--rates 0,0.1,0.3,0.5] [--json] [--plot PNG]

``--plot``: ATE against the outlier rate per method and the mean time per method (PNG, e.g.
benchmarks/figures/outlier_stress.png).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

from pathlib import Path

import gtsam
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from factors import landmark as lmf  # noqa: E402
from factors import noise as nz  # noqa: E402
from factors.triangulate import invert_range_bearing  # noqa: E402
from slam.evaluate import align_se2, apply_se2, interpolate_poses  # noqa: E402
from slam.selftune import selftune  # noqa: E402

X = gtsam.symbol_shorthand.X
L = gtsam.symbol_shorthand.L

RANGE_OUTLIER_MAX = 10.0   # m: the second half of the outliers, uniform in (0, 10 m)
GTSAM_LOSSES = ("gaussian", "huber", "cauchy", "geman_mcclure", "dcs")
METHODS = GTSAM_LOSSES + ("gnc-gm", "gnc-tls", "ours")


class Problem:
    """MR.CLAM 7 robot 1: keyframes, odometry sigmas, readings, ground truth at the keyframes."""

    def __init__(self, robot: int = 1):
        from slam.datasets.registry import load_dataset
        from slam.landmarks import LandmarkSLAM, suggested_config
        self.log = log = load_dataset("mrclam7", robot=robot)
        slam = LandmarkSLAM(log, suggested_config(log, sensor="range-bearing"))
        self.odo_sigmas = slam.odometry_sigmas()
        self.odometry = log.odometry
        self.i = log.meas_pose.astype(int)
        self.j = log.meas_landmark.astype(int)
        self.z = log.meas_range.copy()
        self.b = log.meas_bearing.copy()
        self.dr = log.dead_reckoning()
        gt, mask = interpolate_poses(log.gt_times, log.gt_poses, log.times)
        assert mask.all()
        self.gt = gt
        self.gt_lm = log.gt_landmarks
        self.oracle_sigmas = self._oracle_sigmas()

    def _oracle_sigmas(self) -> np.ndarray:
        """(bearing, range) spread (1.4826 MAD) of the clean readings' residuals at the truth."""
        P = self.gt[self.i]
        G = np.array([self.gt_lm[j] for j in self.j])
        d = G - P[:, :2]
        rb = np.angle(np.exp(1j * (np.arctan2(d[:, 1], d[:, 0]) - P[:, 2] - self.b)))
        rr = np.hypot(d[:, 0], d[:, 1]) - self.z
        mad = lambda r: 1.4826 * float(np.median(np.abs(r - np.median(r))))  # noqa: E731
        return np.array([mad(rb), mad(rr)])

    def corrupt(self, p: float, seed: int) -> np.ndarray:
        """Ranges with a fraction p replaced: half U(0, measured range), half U(0, 10 m)."""
        rng = np.random.default_rng(seed)
        z = self.z.copy()
        bad = rng.random(z.size) < p
        short = rng.random(z.size) < 0.5
        z[bad & short] = rng.uniform(0, self.z[bad & short])
        z[bad & ~short] = rng.uniform(0, RANGE_OUTLIER_MAX, int((bad & ~short).sum()))
        return z

    def initial(self, z: np.ndarray) -> gtsam.Values:
        """Dead reckoning; each landmark at its first sighting."""
        v = gtsam.Values()
        for k, p in enumerate(self.dr):
            v.insert(X(k), gtsam.Pose2(*p))
        seen = set()
        for k in range(z.size):
            j = int(self.j[k])
            if j in seen:
                continue
            seen.add(j)
            pt = invert_range_bearing(self.dr[self.i[k]][None], z[k:k + 1], self.b[k:k + 1])[0]
            v.insert(L(j), gtsam.Point2(*pt))
        return v

    def base_graph(self) -> gtsam.NonlinearFactorGraph:
        g = gtsam.NonlinearFactorGraph()
        g.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(*self.dr[0]), gtsam.noiseModel.Isotropic.Sigma(3, 1e-3)))
        for k, (o, s) in enumerate(zip(self.odometry, self.odo_sigmas)):
            g.add(gtsam.BetweenFactorPose2(X(k), X(k + 1), gtsam.Pose2(*o), gtsam.noiseModel.Diagonal.Sigmas(s)))
        return g

    def joint_graph(self, z, model) -> tuple[gtsam.NonlinearFactorGraph, int]:
        g = self.base_graph()
        first = g.size()
        for k in range(z.size):
            g.add(gtsam.BearingRangeFactor2D(X(int(self.i[k])), L(int(self.j[k])), gtsam.Rot2(float(self.b[k])),
                                             float(z[k]), model))
        return g, first

    def split_graph(self, z, nb, nr):
        g = self.base_graph()
        ib, ir = [], []
        for k in range(z.size):
            ib.append(g.size())
            g.add(lmf.bearing_factor_2d(X(int(self.i[k])), L(int(self.j[k])), float(self.b[k]), nb))
            ir.append(g.size())
            g.add(lmf.range_factor_2d(X(int(self.i[k])), L(int(self.j[k])), float(z[k]), nr))
        return g, ib, ir

    def errors(self, values: gtsam.Values) -> tuple[float, float]:
        est = np.array([[values.atPose2(X(k)).x(), values.atPose2(X(k)).y()] for k in range(len(self.dr))])
        R, t = align_se2(est, self.gt[:, :2])
        ate = float(np.sqrt(np.mean(np.sum((apply_se2(R, t, est) - self.gt[:, :2]) ** 2, axis=1))))
        ids = sorted(set(int(j) for j in self.j))
        le = apply_se2(R, t, np.array([values.atPoint2(L(j)) for j in ids]))
        g = np.array([self.gt_lm[j] for j in ids])
        return ate, float(np.sqrt(np.mean(np.sum((le - g) ** 2, axis=1))))


def _lm(graph, init) -> gtsam.Values:
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(100)
    return gtsam.LevenbergMarquardtOptimizer(graph, init, p).optimize()


def ours_noise(z: np.ndarray) -> tuple[nz.GaussianUniform, nz.GaussianUniform]:
    """The drop-in mixtures before any tuning: outlier densities from the measurement supports
    (bearing: uniform on 2 pi; range: uniform on [0, 1.2 max measured range]); the sigmas are a
    placeholder that the graduated selftune replaces by the residual spread at the start."""
    ub = 1.0 / (2 * math.pi)
    ur = 1.0 / (1.2 * float(np.max(z)))
    return nz.GaussianUniform(1.0, 0.5, ub), nz.GaussianUniform(1.0, 0.5, ur)


def run_method(pb: Problem, name: str, z: np.ndarray, init: gtsam.Values) -> tuple[gtsam.Values, dict]:
    t0 = time.perf_counter()
    info: dict = {}
    if name in GTSAM_LOSSES:
        g, _ = pb.joint_graph(z, nz.robust_model(name, pb.oracle_sigmas))
        values = _lm(g, init)
    elif name.startswith("gnc"):
        g, first = pb.joint_graph(z, gtsam.noiseModel.Diagonal.Sigmas(pb.oracle_sigmas))
        p = gtsam.GncLMParams()
        p.setLossType(gtsam.GncLossType.GM if name == "gnc-gm" else gtsam.GncLossType.TLS)
        p.setKnownInliers(list(range(first)))
        opt = gtsam.GncLMOptimizer(g, init, p)
        opt.setInlierCostThresholdsAtProbability(0.99)
        values = opt.optimize()
    else:
        nb, nr = ours_noise(z)
        g, ib, ir = pb.split_graph(z, nb, nr)
        st = selftune(g, init, [nb, nr], [ib, ir])
        values = st.values
        info = {"rounds": st.rounds, "sigma_bearing": float(st.noise[0].sigma[0]),
                "sigma_range": float(st.noise[1].sigma[0]), "w_bearing": st.noise[0].w_inlier,
                "w_range": st.noise[1].w_inlier}
    info["seconds"] = time.perf_counter() - t0
    info["ate"], info["landmarks"] = pb.errors(values)
    return values, info


def plot(res: dict, rates: list[float], path: str, load: float) -> None:
    """ATE (mean over seeds, log scale) against the outlier rate, and mean time per method."""
    import matplotlib
    import matplotlib.ticker
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2), gridspec_kw={"width_ratios": [3, 2]})
    for m, d in res.items():
        ates = [np.mean([x["ate"] for x in d[r]]) for r in rates]
        a.plot([100 * r for r in rates], ates, "o-", lw=2.5 if m == "ours" else 1.2, label=m,
               **({"color": "k", "zorder": 5} if m == "ours" else {}))
    a.set_yscale("log")
    a.set_xlabel("range outliers [%]")
    a.set_ylabel("SE(2)-aligned ATE [m]")
    a.set_title("MR.CLAM 7 robot 1, dead-reckoning start")
    a.grid(True, which="both", alpha=0.3)
    a.legend(fontsize=8)
    names = list(res)
    tt = [np.mean([x["seconds"] for r in rates for x in res[m][r]]) for m in names]
    b.barh(names, tt, color=["k" if m == "ours" else "C0" for m in names])
    b.set_xscale("log")
    b.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    b.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g}"))
    b.set_xlabel(f"time per solve [s] (mean; load {load:.1f})")
    b.invert_yaxis()
    b.grid(True, axis="x", which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--rates", default="0,0.1,0.3,0.5")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--plot", metavar="PNG", help="write ATE vs outlier rate and times to this PNG")
    a = ap.parse_args(argv)
    if a.plot and not Path(a.plot).resolve().parent.is_dir():
        print(f"error: --plot: directory of {a.plot} does not exist", file=sys.stderr)
        return 2
    rates = [float(r) for r in a.rates.split(",")]
    methods = a.methods.split(",")
    load0 = os.getloadavg()[0]
    pb = Problem()
    dr_ate, dr_le = pb.errors(pb.initial(pb.z))
    print(f"MR.CLAM 7 robot 1: {len(pb.dr)} keyframes, {pb.z.size} range-bearing readings, "
          f"{len(set(pb.j.tolist()))} landmarks; dead reckoning ATE {dr_ate:.3f} m; oracle sigmas for "
          f"gtsam (bearing, range) = ({pb.oracle_sigmas[0]:.4f} rad, {pb.oracle_sigmas[1]:.4f} m)", file=sys.stderr)
    from tqdm import tqdm
    res: dict = {m: {r: [] for r in rates} for m in methods}
    jobs = [(r, s) for r in rates for s in range(a.seeds)]
    for r, s in tqdm(jobs, desc="stress", file=sys.stderr):
        z = pb.corrupt(r, seed=s) if r > 0 else pb.z.copy()
        init = pb.initial(z)
        for m in methods:
            _, info = run_method(pb, m, z, init)
            res[m][r].append(info)
    load = os.getloadavg()[0]
    if a.plot:
        plot(res, rates, a.plot, load)
    if a.json:
        print(json.dumps({m: {f"{r:g}": v for r, v in d.items()} for m, d in res.items()}, default=float))
        return 0
    print(f"seeds 0..{a.seeds - 1}, mean over seeds; ratio = ours or loss / gtsam cauchy; "
          f"1-min load average {load0:.1f} at the start, {load:.1f} at the end")
    head = "| method | " + " | ".join(f"ATE {r:.0%}" for r in rates) + " | " + \
        " | ".join(f"landmarks {r:.0%}" for r in rates) + " | time s (mean) |"
    print(head)
    print("|" + "---|" * (2 * len(rates) + 2))
    for m in methods:
        ates = [np.mean([x["ate"] for x in res[m][r]]) for r in rates]
        les = [np.mean([x["landmarks"] for x in res[m][r]]) for r in rates]
        tt = np.mean([x["seconds"] for r in rates for x in res[m][r]])
        print(f"| {m} | " + " | ".join(f"{v:.3f}" for v in ates) + " | " +
              " | ".join(f"{v:.3f}" for v in les) + f" | {tt:.2f} |")
    if "cauchy" in methods:
        c_ate = [np.mean([x["ate"] for x in res["cauchy"][r]]) for r in rates]
        c_t = np.mean([x["seconds"] for r in rates for x in res["cauchy"][r]])
        for m in methods:
            ates = [np.mean([x["ate"] for x in res[m][r]]) for r in rates]
            tt = np.mean([x["seconds"] for r in rates for x in res[m][r]])
            print(f"| {m} / cauchy | " + " | ".join(f"{v / c:.2f}" for v, c in zip(ates, c_ate)) +
                  " | " + " | ".join("" for _ in rates) + f" | {tt / c_t:.2f} |")
    if "ours" in methods:
        for r in rates:
            x = res["ours"][r]
            print(f"ours at {r:.0%}: sigma_b {np.mean([v['sigma_bearing'] for v in x]):.4f} rad, sigma_r "
                  f"{np.mean([v['sigma_range'] for v in x]):.4f} m, w_b {np.mean([v['w_bearing'] for v in x]):.3f}, "
                  f"w_r {np.mean([v['w_range'] for v in x]):.3f}, rounds {np.mean([v['rounds'] for v in x]):.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
