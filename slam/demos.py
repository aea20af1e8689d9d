"""Demo sections of ``sensor-slam demo`` owned by the beam model (see slam/commands/demo.py)."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from factors.beam import BeamMixture, scan_loglik
from factors.raycast import expected_ranges

#: the "unknown" sensor of the demo: the parameters EM has to recover
DEMO_TRUTH = BeamMixture(z_hit=0.7, z_short=0.12, z_max=0.06, z_rand=0.12, sigma_hit=0.08,
                         lambda_short=0.8, range_max=8.0, max_width=0.05)


def _simple_room(res: float = 0.05):
    """PRIVATE fallback (used only if slam.datasets.simulated is missing): a 12 x 9 m room with
    a few boxes, as (occupied, resolution, origin), and a loop of poses through it."""
    occ = np.zeros((int(9 / res), int(12 / res)), bool)
    occ[:2, :] = occ[-2:, :] = occ[:, :2] = occ[:, -2:] = True
    for x0, y0, s in ((3, 3, 0.6), (8, 2, 0.4), (6, 6, 0.8), (10, 7, 0.3)):
        occ[int(y0 / res):int((y0 + s) / res), int(x0 / res):int((x0 + s) / res)] = True
    t = np.linspace(0, 2 * np.pi, 300, endpoint=False)
    poses = np.c_[6 + 4 * np.cos(t), 4.5 + 2.8 * np.sin(t), t + np.pi / 2]
    return (occ, res, (0.0, 0.0)), poses


def beam_em(out: Path, seed: int = 0, n_beams: int = 361) -> dict:
    """Simulate a laser in a room with known mixture parameters (ray casting on the room's
    occupancy grid, readings drawn from the beam mixture), fit them back by EM (Thrun et al.
    table 6.2), print true vs fitted, and write ``out/beam_fit.png``; then learn one parameter
    set per incidence-angle group from readings whose hit noise depends on the incidence."""
    from slam.commands.fit import format_table, plot_beam_fit

    true = DEMO_TRUTH
    R = true.range_max
    t0 = time.perf_counter()
    try:
        from slam.datasets.simulated import room_world, simulate_laser
        world = room_world(seed)
        sim = simulate_laser(seed, world=world, n_beams=n_beams, fov=2 * np.pi * (1 - 1 / n_beams),
                             range_max=R, model=true)
        z_exp, z, poses, angles = sim.expected, sim.ranges, sim.poses, sim.angles
        grid = (world.occupied, world.resolution, world.origin)
        where = f"room_world(seed={seed}) {world.occupied.shape[1]}x{world.occupied.shape[0]} cells"
    except ImportError:
        grid, poses = _simple_room()
        angles = np.linspace(-np.pi, np.pi, n_beams, endpoint=False)
        z_exp = expected_ranges(grid, poses, angles, R)
        z = true.rvs(z_exp, random_state=seed)
        where = "a simple 12 x 9 m room"
    t_sim = time.perf_counter() - t0
    zf, cf = z.ravel(), z_exp.ravel()
    print(f"simulated {len(poses)} scans x {len(angles)} beams = {zf.size} readings in {where} "
          f"(range_max {R} m; {np.mean(cf >= R):.1%} of beams see nothing) in {t_sim:.1f} s")

    t0 = time.perf_counter()
    res = BeamMixture.fit(zf, cf, R, max_width=true.max_width)
    t_fit = time.perf_counter() - t0
    fit = res.model
    keys = ["z_hit", "z_short", "z_max", "z_rand", "sigma_hit", "lambda_short"]
    rows = []
    for k in keys:
        tv, fv = getattr(true, k), getattr(fit, k)
        err = f"{fv - tv:+.4f}" if k.startswith("z_") else f"{(fv / tv - 1):+.2%}"
        rows.append((k, [float(tv), float(fv), err]))
    print(format_table(rows, ["parameter", "true", "fitted (EM)", "error"]))
    ll_true = float(true.logpdf(zf, cf).sum())
    print(f"EM: {res.n_iter} E-steps, converged={res.converged}, {t_fit:.2f} s; "
          f"log-likelihood fitted {res.loglik:.1f} vs true parameters {ll_true:.1f}")

    # the tempered scan likelihood peaks at the true pose (beam model of a whole scan)
    k = len(poses) // 3
    shifts = np.array([-0.3, -0.1, -0.03, 0.0, 0.03, 0.1, 0.3])
    cand = np.repeat(poses[k:k + 1], len(shifts), axis=0)
    cand[:, 0] += shifts
    zc = expected_ranges(grid, cand, angles, R)
    ll = scan_loglik(fit, z[k], zc, subsample=4, alpha=0.5)
    print("scan log-likelihood (every 4th beam, alpha=0.5) of scan %d vs x-shift of the pose:" % k)
    print("  " + "  ".join(f"{s:+.2f} m: {v:8.1f}" for s, v in zip(shifts, ll)))

    png = plot_beam_fit(Path(out) / "beam_fit.png", zf, cf, fit, true=true,
                        title=f"Beam model: EM on {zf.size} simulated readings")
    print(f"wrote {png}")

    # one parameter set per incidence angle (the lectures' suggestion): a sensor whose hit noise
    # grows with the angle between beam and wall normal, learned with groups=
    _, inc = expected_ranges(grid, poses, angles, R, return_incidence=True)
    inc = inc.ravel()
    edges = np.deg2rad([0.0, 30.0, 60.0, 90.0])
    names = ["0-30 deg", "30-60 deg", "60-90 deg", "no wall"]
    gid = np.where(np.isnan(inc), 3, np.clip(np.digitize(np.nan_to_num(inc), edges) - 1, 0, 2))
    sigmas = [0.03, 0.06, 0.12, true.sigma_hit]
    truths = [BeamMixture(true.z_hit, true.z_short, true.z_max, true.z_rand, sigma_hit=sg,
                          lambda_short=true.lambda_short, range_max=R, max_width=true.max_width)
              for sg in sigmas]
    rng = np.random.default_rng(seed + 1)
    zg = np.empty_like(cf)
    for k, m in enumerate(truths):
        sel = gid == k
        zg[sel] = m.rvs(cf[sel], random_state=rng)
    labels = np.array(names)[gid]
    t0 = time.perf_counter()
    gres = BeamMixture.fit(zg, cf, R, groups=labels, max_width=true.max_width)
    t_g = time.perf_counter() - t0
    rows = []
    for k, name in enumerate(names):
        m = gres.model.get(name)
        if m is None:
            continue
        rows.append((name, [int((gid == k).sum()), sigmas[k], m.sigma_hit, m.z_hit, m.z_short,
                            m.z_max, m.z_rand, m.lambda_short]))
    print(f"incidence-dependent noise, one EM fit per incidence group ({t_g:.2f} s, "
          f"{gres.n_iter} E-steps):")
    print(format_table(rows, ["group", "readings", "true sigma", "fitted sigma", "z_hit",
                              "z_short", "z_max", "z_rand", "lambda_short"]))
    return {"true": true, "fit": fit, "result": res, "png": png, "groups": gres}


# ---------------------------------------------------------------------- laser SLAM 2D
def simulated_scans(seed: int = 0, laps: float = 1.5, step: float = 0.1, n_beams: int = 181,
                    range_max: float = 15.0):
    """A simulated run in ``slam.datasets.simulated.room_world`` as LaserScan objects.

    Readings are drawn from the beam mixture (Thrun table 6.1) with z_hit = 0.94, sigma = 2 cm
    and 2 % each of short / max / random readings (a SICK-like laser; the default 10 % short
    readings are robot-relative clutter that a two-scan likelihood field matches to itself).

    Returns (scans, true poses (N, 3)); each scan's ``pose`` field is the dead-reckoned noisy
    odometry, as in a raw CARMEN log; stamps are "%.6f" strings of t = 0.2 s per scan.
    """
    from slam.datasets.carmen import LaserScan
    from slam.datasets.simulated import dead_reckoning, simulate_laser
    model = BeamMixture(z_hit=0.94, z_short=0.02, z_max=0.02, z_rand=0.02, sigma_hit=0.02, lambda_short=0.5,
                        range_max=range_max)
    sim = simulate_laser(seed=seed, laps=laps, step=step, n_beams=n_beams, range_max=range_max, model=model,
                         odometry_sigma=(0.01, 0.005, 0.01))
    odo = dead_reckoning(sim.poses[0], sim.odometry)
    scans = []
    for i in range(len(sim.poses)):
        stamp = f"{1000.0 + 0.2 * i:.6f}"
        scans.append(LaserScan(stamp=stamp, time=float(stamp), ranges=sim.ranges[i], angles=sim.angles,
                               max_range=sim.range_max, pose=odo[i], odom=odo[i], kind="SIM", line=i + 1))
    return scans, sim.poses


def laser_slam(out: Path) -> None:
    """Laser SLAM in a simulated room: likelihood-field matching + robust pose graph vs odometry."""
    from factors.detection import wrap_angle
    from slam.evaluate import relations_error
    from slam.frontend2d import FrontEndConfig
    from slam.laser2d import LaserConfig, build_map, run_laser_slam
    from slam.loops2d import LoopConfig
    out = Path(out)
    scans, truth = simulated_scans(seed=0)
    # relations from the truth: every scan paired with the scans 1, 10 and 100 steps later
    n = len(scans)
    rows = []
    for lag in (1, 10, 100):
        for i in range(0, n - lag):
            a, b = truth[i], truth[i + lag]
            c, s = np.cos(a[2]), np.sin(a[2])
            d = b[:2] - a[:2]
            rows.append([scans[i].time, scans[i + lag].time, c * d[0] + s * d[1], -s * d[0] + c * d[1],
                         wrap_angle(b[2] - a[2])])
    rel = np.array(rows)
    cfg = LaserConfig(progress=False, front_end=FrontEndConfig(resolution=0.03), loops=LoopConfig(min_gap=20))
    res = run_laser_slam(scans, cfg)
    e = relations_error((res.stamps, res.robot_poses), rel)
    o = relations_error((res.stamps, res.robot_odometry), rel)
    print(f"{n} simulated scans (181 beams, beam-mixture readings), {len(res.keyframes)} keyframes, "
          f"{res.accepted_closures} loop closures, {res.seconds:.1f} s")
    print(f"{'relations error (n=%d)' % e['n']:<26}{'translation m':>16}{'rotation deg':>16}")
    print(f"{'raw odometry':<26}{o['trans_mean_m']:>9.3f} ± {o['trans_std_m']:<5.3f}{o['rot_mean_deg']:>9.2f} ± {o['rot_std_deg']:.2f}")
    print(f"{'laser SLAM':<26}{e['trans_mean_m']:>9.3f} ± {e['trans_std_m']:<5.3f}{e['rot_mean_deg']:>9.2f} ± {e['rot_std_deg']:.2f}")
    grid = build_map(res, scans, 0.05, progress=False)
    files = grid.save(out / "laser_sim_map")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 5))
    x0, x1, y0, y1 = grid.extent
    ax.imshow(1.0 - grid.probability(), cmap="gray", origin="lower", extent=(x0, x1, y0, y1), vmin=0, vmax=1)
    ax.plot(truth[:, 0], truth[:, 1], "g-", lw=1, label="truth")
    ax.plot(res.odometry[:, 0], res.odometry[:, 1], "r-", lw=0.8, label="odometry")
    ax.plot(res.poses[:, 0], res.poses[:, 1], "b-", lw=0.8, label="laser SLAM")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title("Laser SLAM in a simulated room")
    fig.savefig(out / "laser_sim.png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    print(f"map: {files['pgm']}, {files['yaml']}, {files['png']}; trajectories: {out / 'laser_sim.png'}")
