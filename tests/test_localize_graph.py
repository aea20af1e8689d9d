"""Factor-graph localization (slam/localize_graph.py) and the ``sensor-slam localize`` command."""
from __future__ import annotations

import json

import numpy as np
import pytest

from factors.detection import wrap_angle
from factors.fields import DistanceField, EndPointModel
from factors.particles import LikelihoodFieldBatch
from slam.cli import main
from slam.datasets.simulated import dead_reckoning, room_world, simulate_laser
from factors.beam import BeamMixture
from slam.localize import (MCL, FreeSpace, MCLConfig, MotionNoise, Scan, map_distance_field,
                           sample_motion_model_odometry)
from slam.localize_graph import GraphConfig, GraphLocalizer, RestartTest, odometry_covariance, run_graph
from slam.se2 import relative_pose


def test_odometry_covariance_is_the_motion_models():
    """The covariance of (dx, dy, dtheta) given to the odometry factor matches the spread of moves
    drawn by sample_motion_model_odometry (small noise: the linearisation holds), plus the
    rotation-caused translation variance alpha4 (rot1^2 + rot2^2) across the direction of travel."""
    rng = np.random.default_rng(0)
    noise = MotionNoise(0.002, 0.001, 0.003, 0.002, slip_fraction=0.0)
    a, b = np.array([0.3, -0.2, 0.4]), np.array([0.62, 0.05, 0.9])
    moves = sample_motion_model_odometry(np.tile(a, (200_000, 1)), a, b, noise, rng)
    d = relative_pose(np.tile(a, (len(moves), 1)), moves)
    d[:, 2] = wrap_angle(d[:, 2])
    inc = relative_pose(a, b)[0]
    cov = odometry_covariance(inc, noise, 0.0, 0.0)
    r1 = np.arctan2(inc[1], inc[0])
    r2 = wrap_angle(inc[2] - r1)
    side = np.array([-np.sin(r1), np.cos(r1)])
    lateral = np.zeros((3, 3))
    lateral[:2, :2] = noise.alpha4 * (r1 ** 2 + r2 ** 2) * np.outer(side, side)
    np.testing.assert_allclose(np.cov(d.T) + lateral, cov, rtol=0.03, atol=5e-6)   # 4 sampling sigmas


def test_odometry_covariance_of_a_turn_on_the_spot_spreads_sideways():
    """A pure rotation gets translation variance alpha4 rot^2 in x and y (not a 0-wide lateral
    direction that would pin the pose when the laser shifts during the turn)."""
    noise = MotionNoise(0.2, 0.2, 0.2, 0.2)
    cov = odometry_covariance(np.array([0.0, 0.0, 0.1]), noise, 0.0, 0.0)
    np.testing.assert_allclose(np.diag(cov)[:2], [0.2 * 0.01, 0.2 * 0.01], rtol=1e-12)


def test_graph_localization_tracks_a_simulated_run():
    """A SICK-like laser (2 % short readings) in the simulated world: the smoother stays within
    about a centimetre of the truth."""
    w = room_world(1)
    laser = BeamMixture(0.94, 0.02, 0.02, 0.02, sigma_hit=0.02, lambda_short=0.5, range_max=25.0)
    sim = simulate_laser(1, w, n_beams=91, range_max=25.0, step=0.1, laps=0.5,
                         odometry_sigma=(0.01, 0.003, 0.01), model=laser)
    odo = dead_reckoning(sim.poses[0], sim.odometry)
    scans = [Scan(f"{i:.6f}", sim.ranges[i], sim.angles) for i in range(len(sim.poses))]
    f = map_distance_field(w.to_grid(), 2.0)
    model = LikelihoodFieldBatch(f, EndPointModel(sigma_hit=0.1, z_hit=0.8, z_rand=0.2, max_dist=2.0,
                                                  range_max=25.0), subsample=3, alpha=0.3)
    mcl = MCL(model, FreeSpace(~w.occupied, w.resolution, w.origin),
              MCLConfig(seed=0, progress=False, motion=MotionNoise(0.1, 0.1, 0.1, 0.1)))
    loc = GraphLocalizer(f, 0.05, 0.9, 25.0, mcl.cfg.motion, GraphConfig(progress=False))
    res = run_graph(mcl, loc, scans, odo, start=sim.poses[0])
    assert res.stats["graph_from_scan"] is not None and res.stats["graph_from_scan"] < 5
    err = np.hypot(*(res.poses[:, :2] - sim.poses[:, :2]).T)
    assert np.sqrt(np.mean(err ** 2)) < 0.03 and err.max() < 0.08
    assert np.abs(wrap_angle(res.poses[:, 2] - sim.poses[:, 2])).max() < 0.03


def test_smoother_follows_the_scans_through_an_odometry_slip():
    """Odometry that reports 0.2 m forward per scan while the robot stands still (FR079's robot
    backing up): the prediction leaves the scan factor's basin (every beam an outlier); the
    correlative search over the odometry's heavy-tail region puts the pose back on the scans
    (no MCL beside it); without the search the smoother follows the odometry."""
    w = room_world(1)
    laser = BeamMixture(0.94, 0.02, 0.02, 0.02, sigma_hit=0.02, lambda_short=0.5, range_max=25.0)
    sim = simulate_laser(1, w, n_beams=181, range_max=25.0, step=0.1, laps=0.1,
                         odometry_sigma=(0.0, 0.0, 0.0), model=laser)
    f = map_distance_field(w.to_grid(), 2.0)
    pose = sim.poses[5]
    fake = np.array([pose + [0.2 * k * np.cos(pose[2]), 0.2 * k * np.sin(pose[2]), 0.0] for k in range(6)])
    out = {}
    for label, min_inliers in (("search", 0.5), ("none", 0.0)):
        loc = GraphLocalizer(f, 0.02, 0.95, 25.0, MotionNoise(), GraphConfig(progress=False, min_inliers=min_inliers))
        loc.start(0, pose, np.diag([0.01, 0.01, 0.005]) ** 2, fake[0], sim.ranges[5], sim.angles)
        for k in range(1, 6):
            p = loc.step(fake[k], sim.ranges[5], sim.angles)
        out[label] = (np.hypot(*(p[:2] - pose[:2])), loc.searches)
    assert out["search"][0] < 0.05 and out["search"][1] >= 1        # the scan alone: 0.034 m off
    assert out["none"][0] > 0.3 and out["none"][1] == 0


def test_restart_test_is_a_sequential_test_on_one_hypothesis():
    """RestartTest (Wald's SPRT, +-ln 99 tempered nats): MCL's estimate at the true poses against
    a smoother 0.2 m off restarts once the summed scan evidence passes ln 99, after more than one
    scan when one scan gives less; the same evidence from an estimate that jumps between places
    (not moving with the odometry) never restarts; evidence against MCL never does."""
    w = room_world(1)
    laser = BeamMixture(0.94, 0.02, 0.02, 0.02, sigma_hit=0.02, lambda_short=0.5, range_max=25.0)
    sim = simulate_laser(1, w, n_beams=91, range_max=25.0, step=0.1, laps=0.1,
                         odometry_sigma=(0.0, 0.0, 0.0), model=laser)
    loc = GraphLocalizer(map_distance_field(w.to_grid(), 2.0), 0.05, 0.9, 25.0, MotionNoise(),
                         GraphConfig(progress=False, beams=10))   # 10 beams: 2-4.3 nats per scan
    scans = [Scan(f"{i}", sim.ranges[i], sim.angles) for i in range(len(sim.poses))]
    off = sim.poses + [0.0, 0.2, 0.0]
    one = np.array([np.subtract(*loc.scan_nll([o, p], s.ranges, s.angles)) for o, p, s in zip(off, sim.poses, scans)])
    assert 0 < one.min() and one.max() < np.log(99)                # one scan alone is not enough
    llr = np.cumsum(one)

    def run(mcl_poses, graph_poses):
        t = RestartTest(0.2, 0.01)
        return [i for i in range(len(scans)) if t.step(loc, mcl_poses[i], graph_poses[i], sim.poses[i], scans[i])]

    restarts = run(sim.poses, off)
    assert restarts and restarts[0] == int(np.argmax(llr >= np.log(99)))
    jumping = sim.poses.copy()
    jumping[1::2, 0] += 1.0                       # odd scans' estimate 1 m away: not one hypothesis
    assert run(jumping, off) == []
    assert run(off, sim.poses) == []


def test_map_field_penalises_end_points_inside_obstacles():
    """Plain DistanceField is 0 all through a thick obstacle; the map field grows with the depth
    below the obstacle's surface layer, and equals the plain field outside."""
    occ = np.zeros((40, 40), bool)
    occ[10:30, 10:30] = True
    grid = type("G", (), {"occupied": lambda self: occ, "resolution": 0.1, "origin": np.zeros(2)})()
    plain = DistanceField(occ, 0.1, (0.0, 0.0), max_dist=2.0)
    f = map_distance_field(grid, 2.0)
    assert plain.distance[20, 20] == 0 and f.distance[20, 20] == pytest.approx(0.9)
    assert f.distance[10, 15] == 0.0                      # the surface layer
    np.testing.assert_allclose(f.distance[~occ], plain.distance[~occ])


@pytest.fixture(scope="module")
def intel_map(tmp_path_factory):
    """A map of the first 600 Intel scans by our laser SLAM, and its trajectory (the reference)."""
    from slam.datasets import data_root
    from slam.datasets.carmen import read_carmen
    from slam.laser2d import LaserConfig, build_map, run_laser_slam
    from slam.trajectory import write_trajectory
    d = tmp_path_factory.mktemp("intel_map")
    log = read_carmen(data_root() / "intel_lab" / "intel.clf.bz2", max_scans=600)
    res = run_laser_slam(log.scans, LaserConfig(progress=False))
    build_map(res, log.scans, 0.05, progress=False).save(d / "map")
    write_trajectory(d / "ref.tum", res.stamps, res.poses, "tum")
    return d


@pytest.mark.parametrize("method", ["mcl", "graph"])
def test_cli_localizes_intel_scans_in_our_map(shared_data, intel_map, tmp_path, capsys, method):
    log, rel = shared_data("intel_lab", "intel.clf.bz2"), shared_data("intel_lab", "intel.relations")
    png, traj = tmp_path / "cloud.png", tmp_path / "loc.tum"
    rc = main(["localize", "--map", str(intel_map / "map.yaml"), "--log", str(log), "--max-scans", "600",
               "--method", method, "--relations", str(rel), "--reference", str(intel_map / "ref.tum"),
               "--json", "--trajectory", str(traj), "--plot", str(png), "--no-progress"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("scans", "seconds", "particles_mean", "trans_err_mean_m", "trans_err_std_m",
                "rot_err_mean_deg", "ref_rmse_m", "lost_fraction", "converged_after_scans"):
        assert key in out
    assert out["scans"] == 600 and out["lost_fraction"] == 0.0
    assert out["ref_rmse_m"] < 0.15 and out["trans_err_mean_m"] < 0.04
    assert png.stat().st_size > 10_000
    rows = np.loadtxt(traj)
    assert rows.shape == (600, 8)


def test_cli_errors_are_one_line(shared_data, tmp_path, capsys):
    log = shared_data("intel_lab", "intel.clf.bz2")
    assert main(["localize", "--map", str(tmp_path / "none.yaml"), "--log", str(log), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--map" in err[0]
    assert main(["localize", "--map", str(tmp_path / "none.yaml"), "--log", str(log), "--global",
                 "--start", "0", "0", "0"]) == 2
    assert "--global" in capsys.readouterr().err
    assert main(["localize", "--map", str(tmp_path / "m.yaml"), "--log", str(log),
                 "--plot", str(tmp_path)]) == 2
    assert "--plot" in capsys.readouterr().err


def test_cli_beam_model(shared_data, intel_map, capsys):
    """The beam model (ray cast per particle) on the first 200 scans; no-return readings (81.83 m,
    beyond the 80 m range) are max-range readings."""
    log = shared_data("intel_lab", "intel.clf.bz2")
    assert main(["localize", "--map", str(intel_map / "map.yaml"), "--log", str(log), "--max-scans", "200",
                 "--model", "beam", "--reference", str(intel_map / "ref.tum"), "--json", "--no-progress"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["model"] == "beam" and out["lost_fraction"] == 0.0 and out["ref_rmse_m"] < 0.1


def test_kidnapped_robot_recovers_on_intel_scans(shared_data, intel_map):
    """Intel scans 0-199, then the robot carried 6.8 m to where it is at scan 400 without its
    odometry noticing: augmented MCL (random particles at max(0, 1 - w_fast / w_slow), 5000
    particles) injects only after the jump and is back within 0.5 m of our laser SLAM's pose
    within 100 scans, and stays there."""
    from factors.grid import OccupancyGrid
    from slam.commands.localize import read_reference, reference_at
    from slam.datasets.carmen import read_carmen
    from slam.localize import LocalizeConfig, ParticleCount, Recovery, kidnapped, localize
    log = read_carmen(shared_data("intel_lab", "intel.clf.bz2"), max_scans=600)
    odo = np.array([s.pose for s in log.scans])
    times, poses = read_reference(intel_map / "ref.tum")
    ref = reference_at(times, poses, np.array([s.time for s in log.scans]))
    scans, kid_odo, order = kidnapped(log.scans, odo, 200, 400)
    assert np.hypot(*(ref[400, :2] - ref[199, :2])) > 5.0
    cfg = LocalizeConfig(mcl=MCLConfig(count=ParticleCount(500, 5000), recovery=Recovery(enabled=True),
                                       progress=False))
    grid = OccupancyGrid.load(intel_map / "map.yaml")
    before = localize(grid, scans[:200], kid_odo[:200], cfg, start=kid_odo[0]).result
    assert before.stats["injected"] == 0
    res = localize(grid, scans, kid_odo, cfg, start=kid_odo[0]).result
    err = np.hypot(*(res.poses[:, :2] - ref[order, :2]).T)
    assert err[:200].max() < 0.5 and err[200] > 5.0
    off = np.flatnonzero(err[200:] > 0.5)
    assert res.stats["injected"] > 0 and off[-1] + 1 < 100, f"recovered after {off[-1] + 1} scans"


def test_mcl_estimate_starts_lm_only_inside_the_slip_window():
    """A new pose starts at MCL's estimate only inside the odometry factor's heavy-tail 3-sigma
    region (the correlative search's window): Intel global seed 8 at scan 11446 started it at a
    cloud of random particles 1.8 m off, which only the restart test may adopt."""
    w = room_world(1)
    loc = GraphLocalizer(map_distance_field(w.to_grid(), 2.0), 0.05, 0.9, 25.0, MotionNoise(),
                         GraphConfig(progress=False))
    inc = np.array([0.05, 0.0, 0.01])
    init = np.array([1.0, 2.0, 0.3])
    w_xy, w_th = loc._slip_window(inc)
    assert 0.0 < w_xy <= loc.cfg.search_xy and 0.0 < w_th <= loc.cfg.search_th
    assert loc._within_slip(init + [0.5 * w_xy, 0.0, 0.0], init, inc)
    assert not loc._within_slip(init + [1.8, 0.0, 0.0], init, inc)
    assert not loc._within_slip(init + [0.0, 0.0, 1.5 * w_th], init, inc)
