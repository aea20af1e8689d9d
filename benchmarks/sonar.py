"""Benchmark: a simulated sonar ring (issue 12.4): EM per incidence group, and MCL with the
sonar ring alone, against one beam model for every incidence angle (the peer).

    .venv/bin/python benchmarks/sonar.py [--seed 0] [--laps 2] [--sweeps 40] [--mcl-laps 1]
                                         [--mcl-seeds 3] [--plot out/sonar]

World, ring and readings: ``slam.datasets.simulated_sonar`` (16 sonars, 25 deg cones, 6 m, a
12 x 9 m room world at 0.1 m; readings drawn from its per-incidence beam model).

0. The cone caster: ``cast_cones`` (exact) against fans of rays across the cone
   (``cast_rays``, the min over the fan; 1 deg and 0.1 deg spacing) on the same cones (the
   ring at 500 poses around the loop): cones per second and the fans' range error.
1. EM: ``--sweeps`` sweeps at every pose of ``--laps`` laps (training), fitted per incidence
   group (``IncidenceBeamModel.fit``) and, as the peer, one ``BeamMixture.fit`` for all
   readings. Table: truth, fit and relative error per group and parameter; held-out
   log-likelihood per reading of both models on one more set of sweeps.
2. MCL, tracking from the known start along ``--mcl-laps`` laps of ``--mcl-seeds`` new runs
   (other seeds, so other worlds, odometry and readings): the
   ring's likelihood ``SonarRingModel.loglik`` with the fitted per-incidence model (ours) and
   with the peer's single model, the same filter (``slam.localize.MCL``, its defaults), odometry
   and seed; and dead reckoning. Position RMSE, max error, share of sweeps more than 0.5 m off,
   mean particle count (KLD-sampling), time per update. Then global localization on the same
   runs (particles uniform over free space): sweeps until the error stays below 0.5 m.
``--plot P`` writes P_em.png (fitted densities per group over histograms) and
P_mcl.png (trajectories over the map, first MCL seed).
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

from factors.beam import BeamMixture
from factors.sonar import IncidenceBeamModel, SonarRingModel
from slam.datasets.simulated import dead_reckoning
from slam.datasets.simulated_sonar import SONAR_EDGES_DEG, draw_sweeps, simulate_sonar

PARAMS = ("z_hit", "z_short", "z_max", "z_rand", "sigma_hit", "lambda_short")
GROUP_NAMES = ("head-on", "oblique", "grazing")


class OneModel:
    """The peer: one beam mixture whatever the incidence (an IncidenceBeamModel with one bin)."""

    @staticmethod
    def make(model: BeamMixture) -> IncidenceBeamModel:
        return IncidenceBeamModel((0.0, np.pi / 2), (model,))


# ------------------------------------------------------------------------------ cones
def cone_part(sim, n_poses: int = 500, seed: int = 0):
    from factors.raycast import cast_cones, cast_rays
    rng = np.random.default_rng(seed)
    ring = sim.ring
    P = sim.poses[rng.integers(len(sim.poses), size=n_poses)] + rng.normal(0, [0.1, 0.1, 0.2], (n_poses, 3))
    c, s = np.cos(P[:, 2:3]), np.sin(P[:, 2:3])
    x = P[:, 0:1] + c * ring.offsets[:, 0] - s * ring.offsets[:, 1]
    y = P[:, 1:2] + s * ring.offsets[:, 0] + c * ring.offsets[:, 1]
    th = P[:, 2:3] + ring.angles
    n = x.size

    def timed(fn):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        return out, time.perf_counter() - t0, time.process_time() - c0

    exact, w0, c0 = timed(lambda: cast_cones(sim.grid, x, y, th, ring.opening, ring.range_max))
    print(f"\n## Cone caster: {n} cones ({n_poses} poses x {x.shape[1]} sonars, "
          f"{np.degrees(ring.opening):g} deg, {ring.range_max:g} m)\n")
    print("| method | wall | CPU | cones / s (CPU) | CPU vs exact | max range error | cones off by > 1 cm |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    print(f"| cast_cones (exact) | {w0:.3f} s | {c0:.3f} s | {n / c0:.0f} | 1.00x | 0 | 0 |")
    for step_deg in (1.0, 0.1):
        k = int(round(np.degrees(ring.opening) / step_deg)) + 1
        u = np.linspace(-0.5, 0.5, k) * ring.opening
        fan, w, cpu = timed(lambda: cast_rays(sim.grid, x[..., None], y[..., None], th[..., None] + u,
                                              ring.range_max).min(axis=-1))
        err = fan - exact
        print(f"| fan of {k} rays ({step_deg:g} deg) | {w:.3f} s | {cpu:.3f} s | {n / cpu:.0f} | "
              f"{cpu / c0:.2f}x | {err.max():.4f} m | {np.mean(err > 0.01) * 100:.2f} % |")
        if err.min() < -1e-9:
            print(f"   (a fan ray read {-err.min():.2e} m short of the exact cone range: a bug)")


# ------------------------------------------------------------------------------ EM
def em_part(sim, sweeps: int, seed: int):
    z = draw_sweeps(sim, sweeps, seed=seed)
    c = np.broadcast_to(sim.expected, z.shape)
    phi = np.broadcast_to(sim.incidence, z.shape)
    edges = np.radians(SONAR_EDGES_DEG)
    R = sim.ring.range_max
    t0 = time.perf_counter()
    ours = IncidenceBeamModel.fit(z, c, phi, edges, R)
    t_ours = time.perf_counter() - t0
    t0 = time.perf_counter()
    peer = BeamMixture.fit(z.ravel(), c.ravel(), R)
    t_peer = time.perf_counter() - t0
    held = draw_sweeps(sim, max(1, sweeps // 4), seed=seed + 1000)
    hc = np.broadcast_to(sim.expected, held.shape)
    hp = np.broadcast_to(sim.incidence, held.shape)
    ll_true = sim.model.logpdf(held, hc, hp).mean()
    ll_ours = ours.model.logpdf(held, hc, hp).mean()
    ll_peer = peer.model.logpdf(held, hc).mean()
    print(f"\n## EM per incidence group: {z.size} training readings ({sweeps} sweeps x "
          f"{len(sim.poses)} poses x {sim.ranges.shape[1]} sonars)\n")
    print("| group | incidence | readings | | " + " | ".join(PARAMS) + " |")
    print("|---|---|---:|---|" + "---:|" * len(PARAMS))
    worst = 0.0
    for k in range(ours.model.n_groups):
        lo, hi = SONAR_EDGES_DEG[k], SONAR_EDGES_DEG[k + 1]
        t, f = sim.model.models[k].params(), ours.model.models[k].params()
        rel = [f[p] / t[p] - 1 for p in PARAMS]
        worst = max(worst, max(abs(r) for r in rel))
        head = f"| {GROUP_NAMES[k]} | {lo:g}-{hi:g} deg | {ours.counts[k]} |"
        print(head + " truth | " + " | ".join(f"{t[p]:.4f}" for p in PARAMS) + " |")
        print("| | | | EM | " + " | ".join(f"{f[p]:.4f}" for p in PARAMS) + " |")
        print("| | | | error | " + " | ".join(f"{100 * r:+.2f} %" for r in rel) + " |")
    pp = peer.model.params()
    print("| peer: one model | all | " + f"{z.size} | EM | "
          + " | ".join(f"{pp[p]:.4f}" for p in PARAMS) + " |")
    print(f"\nlargest relative error of any group's parameter: {100 * worst:.2f} % (target 5 %)")
    print(f"EM time: per group {t_ours:.2f} s ({ours.fit.n_iter} E-steps), one model "
          f"{t_peer:.2f} s ({peer.n_iter} E-steps)")
    print(f"held-out log-likelihood per reading ({held.size} readings): truth {ll_true:.4f}, "
          f"per group {ll_ours:.4f}, one model {ll_peer:.4f} (per group - one model = "
          f"{ll_ours - ll_peer:+.4f} nats/reading)")
    return ours.model, OneModel.make(peer.model), (z, c, phi)


# ------------------------------------------------------------------------------ MCL
def track(model: SonarRingModel, run, seed: int, config=None, progress: bool = True,
          global_start: bool = False):
    """MCL of ``slam.localize`` (augmented, KLD-sampling; its defaults: Nav2 AMCL's motion noise
    alpha1..4 = 0.2, 500..2000 particles) with the ring's likelihood, from the known start
    (N(start, diag(0.1 m, 0.1 m, 0.05 rad)^2), run_mcl's default). The odometry poses are the
    simulated odometry increments chained from the start. ``global_start``: particles uniform
    over free space instead (global localization). Returns (LocalizationResult, (wall, CPU)
    seconds per update)."""
    from slam.localize import MCL, FreeSpace, MCLConfig, Scan, run_mcl
    cfg = config or MCLConfig(seed=seed, progress=progress)
    w = run.world
    mcl = MCL(model, FreeSpace(~w.occupied, w.resolution, w.origin), cfg)
    scans = [Scan(f"{i:d}", run.ranges[i], run.ring.angles) for i in range(len(run.poses))]
    odo = dead_reckoning(run.poses[0], run.odometry)
    c0 = time.process_time()
    res = run_mcl(mcl, scans, odo, start=None if global_start else run.poses[0], progress=progress)
    k = max(len(scans), 1)
    return res, (res.seconds / k, (time.process_time() - c0) / k)


def _errors(est, truth):
    d = np.hypot(est[:, 0] - truth[:, 0], est[:, 1] - truth[:, 1])
    return float(np.sqrt(np.mean(d ** 2))), float(d.max()), float(np.mean(d > 0.5))


def _converged_after(err: np.ndarray, tol: float = 0.5):
    """First sweep from which the error stays below ``tol`` to the end (None: never)."""
    bad = np.flatnonzero(err >= tol)
    if bad.size == 0:
        return 0
    return int(bad[-1]) + 1 if bad[-1] + 1 < err.size else None


def mcl_part(seeds, laps: float, ours: IncidenceBeamModel, peer: IncidenceBeamModel):
    """MCL along ``laps`` laps of a new simulated run per seed (a new world too: sonar_world(seed)):
    tracking from the known start, then global localization (uniform start)."""
    rows, grows, first = [], [], None
    for seed in seeds:
        run = simulate_sonar(seed, laps=laps)
        ring = run.ring
        results = {}
        for name, m in (("per-incidence model (ours)", ours), ("one beam model (peer)", peer)):
            lik = SonarRingModel(run.grid, ring.poses, ring.opening, m)
            res, per = track(lik, run, seed)
            rows.append((seed, name, *_errors(res.poses, run.poses), per, float(res.particles.mean())))
            results[name] = res.poses
            g, gper = track(lik, run, seed, global_start=True)
            err = np.hypot(*(g.poses[:, :2] - run.poses[:, :2]).T)
            k = _converged_after(err)
            after = float(np.sqrt(np.mean(err[k:] ** 2))) if k is not None else float("nan")
            grows.append((seed, name, k, after, float(g.particles.mean()), gper))
        dr = dead_reckoning(run.poses[0], run.odometry)
        rows.append((seed, "dead reckoning", *_errors(dr, run.poses), None, None))
        results["dead reckoning"] = dr
        if first is None:
            first = (run, results)
    print(f"\n## MCL with the sonar ring alone: {len(first[0].poses)} sweeps per run ({laps:g} "
          f"lap(s), 16 sonars), slam.localize.MCL (defaults), known start, seeds {list(seeds)}\n")
    print("| seed | likelihood | position RMSE | max error | sweeps > 0.5 m off | particles (mean) "
          "| wall / CPU per update | RMSE vs ours |")
    print("|---:|---|---:|---:|---:|---:|---:|---:|")
    for k, (seed, name, rmse, mx, lost, per, npart) in enumerate(rows):
        base = rows[k - k % 3][2]
        t = f"{1e3 * per[0]:.0f} / {1e3 * per[1]:.0f} ms" if per else ""
        npt = f"{npart:.0f}" if npart else ""
        print(f"| {seed} | {name} | {rmse:.3f} m | {mx:.3f} m | {100 * lost:.1f} % | {npt} | {t} "
              f"| {rmse / base:.2f}x |")
    for j, name in enumerate(("per-incidence model (ours)", "one beam model (peer)", "dead reckoning")):
        r = np.array([row[2:5] for row in rows[j::3]])
        print(f"| mean | {name} | {r[:, 0].mean():.3f} m | {r[:, 1].mean():.3f} m | "
              f"{100 * r[:, 2].mean():.1f} % | | | |")
    print("\nGlobal localization (particles uniform over free space, same runs):\n")
    print("| seed | likelihood | converged after (sweeps; error < 0.5 m from then on) | RMSE from then on "
          "| particles (mean) | wall / CPU per update |")
    print("|---:|---|---:|---:|---:|---:|")
    for seed, name, k, after, npart, per in grows:
        ks = "never" if k is None else str(k)
        rm = "-" if k is None else f"{after:.3f} m"
        print(f"| {seed} | {name} | {ks} | {rm} | {npart:.0f} | "
              f"{1e3 * per[0]:.0f} / {1e3 * per[1]:.0f} ms |")
    return first


def plot_em(path, sim, fitted, data):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    z, c, phi = (a.ravel() for a in data)
    g = sim.model.group(phi)
    R = sim.ring.range_max
    fig, axes = plt.subplots(1, fitted.n_groups, figsize=(5 * fitted.n_groups, 3.8))
    for k, ax in enumerate(axes):
        # readings whose z* lies in a 5 cm band at the group's median z*
        band = np.floor(np.median(c[g == k]) / 0.05) * 0.05
        sel = (g == k) & (c >= band) & (c < band + 0.05)
        mid = band + 0.025
        ax.hist(z[sel], bins=np.linspace(0, R, 241), density=True, color="0.75",
                label=f"{sel.sum()} readings, z* in [{band:.2f}, {band + 0.05:.2f}) m")
        zz = np.linspace(0, R, 3001)
        phi_k = np.radians(0.5 * (SONAR_EDGES_DEG[k] + SONAR_EDGES_DEG[k + 1]))
        ax.plot(zz, fitted.pdf(zz, mid, phi_k), "C0", lw=1.5, label="EM fit (this group)")
        ax.plot(zz, sim.model.pdf(zz, mid, phi_k), "C3--", lw=1, label="truth")
        ax.set_yscale("log")
        ax.set_ylim(1e-3, None)
        ax.set_title(f"{GROUP_NAMES[k]}: incidence {SONAR_EDGES_DEG[k]:g}-{SONAR_EDGES_DEG[k + 1]:g} deg")
        ax.set_xlabel("range z (m)")
        ax.legend(fontsize=7)
    axes[0].set_ylabel("density p(z | z*, incidence)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_mcl(path, run, results):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    w = run.world
    fig, ax = plt.subplots(figsize=(8, 6.2))
    ax.imshow(w.occupied, origin="lower", cmap="Greys", extent=w.extent)
    ax.plot(run.poses[:, 0], run.poses[:, 1], "k-", lw=1.2, label="truth")
    for (name, est), col in zip(results.items(), ("C0", "C1", "C3")):
        ax.plot(est[:, 0], est[:, 1], color=col, lw=1, label=name)
    ax.set_aspect("equal")
    ax.legend(fontsize=8, loc="center")
    ax.set_title("MCL with a 16-sonar ring (simulated world)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--laps", type=float, default=2.0, help="laps of the training run")
    ap.add_argument("--sweeps", type=int, default=40, help="sweeps per training pose")
    ap.add_argument("--mcl-laps", type=float, default=1.0)
    ap.add_argument("--mcl-seeds", type=int, default=3, help="MCL runs (seeds seed+1 ...)")
    ap.add_argument("--plot", default=None, help="prefix of the PNG plots (P_em.png, P_mcl.png)")
    a = ap.parse_args(argv)
    if a.plot:
        d = os.path.dirname(a.plot) or "."
        if not os.path.isdir(d):
            print(f"error: --plot: directory {d} does not exist", file=sys.stderr)
            return 2
    print(f"load average at start: {os.getloadavg()[0]:.1f} (2 shared cores)")
    sim = simulate_sonar(a.seed, laps=a.laps)
    cone_part(sim, seed=a.seed)
    fitted, peer, data = em_part(sim, a.sweeps, a.seed)
    seeds = range(a.seed + 1, a.seed + 1 + a.mcl_seeds)
    run, results = mcl_part(seeds, a.mcl_laps, fitted, peer)
    if a.plot:
        plot_em(a.plot + "_em.png", sim, fitted, data)
        plot_mcl(a.plot + "_mcl.png", run, results)
        print(f"\nplots: {a.plot}_em.png, {a.plot}_mcl.png")
    print(f"load average at end: {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
