"""Honesty of the 2D front end's covariances (slam.frontend2d.sandwich_covariance,
slam.relations_nees): simulated scans with known noise, first-order compounding against Monte
Carlo, and the normalised errors of front-end-only relative poses on real FR079 data."""
from __future__ import annotations

import numpy as np

from factors.scan import EndPointResidual, ScanToMap, refine
from slam.frontend2d import FrontEndConfig, LocalMap, loewner_max, sandwich_covariance, surface_runs
from slam.relations_nees import adjoint, compound, relations_nees, summary
from slam.se2 import compose, logmap, relative_pose


C = 0.0125   # walls on likelihood-field cell centres (2.5 cm cells): the rasterised field has no offset
SEGMENTS = np.array([[-5 + C, 3 + C, 5 + C, 3 + C], [-5 + C, -3 + C, 5 + C, -3 + C], [5 + C, -3 + C, 5 + C, 3 + C],
                     [-5 + C, -3 + C, -5 + C, 3 + C], [1 + C, 1 + C, 1.6 + C, 1 + C], [1 + C, 1 + C, 1 + C, 1.6 + C]])


def _room_points(step: float = 0.005) -> np.ndarray:
    """Dense points of the walls of a 10 x 6 m room with a corner post (the pose is constrained)."""
    out = []
    for x0, y0, x1, y1 in SEGMENTS:
        t = np.arange(0.0, 1.0, step / np.hypot(x1 - x0, y1 - y0))
        out.append(np.c_[x0 + t * (x1 - x0), y0 + t * (y1 - y0)])
    return np.concatenate(out)


def _cast(pose: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Exact ranges from ``pose`` along ``angles`` to the nearest wall segment (ray casting)."""
    a = pose[2] + angles[:, None]
    d = np.stack([np.cos(a), np.sin(a)], -1)                      # (B, 1, 2)
    p0, p1 = SEGMENTS[None, :, :2], SEGMENTS[None, :, 2:]
    u = p1 - p0
    w = p0 - pose[None, None, :2]
    den = d[..., 0] * u[..., 1] - d[..., 1] * u[..., 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[..., 0] * u[..., 1] - w[..., 1] * u[..., 0]) / den    # along the ray
        s = (w[..., 0] * d[..., 1] - w[..., 1] * d[..., 0]) / den    # along the segment
    t = np.where((np.abs(den) > 1e-12) & (t > 0) & (s >= 0) & (s <= 1), t, np.inf)
    return t.min(axis=1)


def test_sandwich_covariance_is_honest_on_independent_beam_noise():
    """Matches of scans with independent Gaussian range noise of the model's hit sigma against
    the room: the NEES of the honest covariance is chi-square(3) (mean ~3); the graph's tempered
    (J^T J)^-1 is 1/alpha too wide on such scans."""
    rng = np.random.default_rng(3)
    fe = FrontEndConfig()
    walls = _room_points()
    lm = LocalMap(fe)
    lm.rebuild([np.zeros(3)], [walls], np.zeros(3))
    angles = np.deg2rad(np.arange(-90.0, 90.5, 1.0))
    truth = np.array([0.3, -0.4, 0.1])
    clean = _cast(truth, angles)
    nees_s, nees_t = [], []
    for _ in range(60):
        r = clean + rng.normal(0.0, fe.sigma, clean.size)
        pts = np.c_[r * np.cos(angles), r * np.sin(angles)][clean < 20]
        guess = truth + rng.normal(0, [0.03, 0.03, 0.01])
        pose, cov = lm.match(pts, guess)
        S = lm.honest_covariance(pts, pose)
        e = logmap(relative_pose(truth, pose))[0]
        nees_s.append(e @ np.linalg.solve(S, e))
        nees_t.append(e @ np.linalg.solve(cov, e))
    assert 2.0 < np.mean(nees_s) < 4.5 and 1.5 < np.median(nees_s) < 3.5, (np.mean(nees_s), np.median(nees_s))
    assert np.mean(nees_t) < 0.2 * np.mean(nees_s)


def test_honest_covariance_grows_when_a_surface_disagrees_with_the_map():
    """The scan's far wall (x = 5 m) stands 6 cm nearer than in the map (a moved cupboard, a map
    error: one error shared by all its beams): the sandwich sees the disagreement and the honest
    covariance grows across that wall beyond the model's; with the scan and map in agreement
    it stays the model's."""
    fe = FrontEndConfig()
    lm = LocalMap(fe)
    lm.rebuild([np.zeros(3)], [_room_points()], np.zeros(3))
    angles = np.deg2rad(np.arange(-90.0, 90.5, 1.0))
    truth = np.array([0.3, -0.4, 0.1])
    r = _cast(truth, angles)
    pts = np.c_[r * np.cos(angles), r * np.sin(angles)]
    world = compose(np.broadcast_to(truth, (r.size, 3)), np.c_[pts, np.zeros(r.size)])[:, :2]
    far = world[:, 0] > 5.0
    moved = world.copy()
    moved[far, 0] -= 0.06
    out = {}
    for name, w in (("agree", world), ("disagree", moved)):
        p = relative_pose(np.broadcast_to(truth, (r.size, 3)), np.c_[w, np.zeros(r.size)])[:, :2]
        pose, cov = lm.match(p, truth)
        out[name] = (lm.honest_covariance(p, pose), cov * fe.alpha)
    S, model = out["agree"]
    np.testing.assert_allclose(S, model, rtol=0.05, atol=1e-10)
    S, model = out["disagree"]
    assert S[0, 0] > 1.3 * model[0, 0]                             # across the moved wall (measured 1.4x)


def test_sandwich_covariance_does_not_depend_on_the_tempering():
    """H and B scale as alpha and alpha^2: the sandwich H^-1 B H^-1 has no alpha left."""
    fe = FrontEndConfig()
    lm = LocalMap(fe)
    lm.rebuild([np.zeros(3)], [_room_points()], np.zeros(3))
    angles = np.deg2rad(np.arange(-90.0, 90.5, 1.0))
    r = _cast(np.array([0.3, -0.4, 0.1]), angles) + np.random.default_rng(0).normal(0, 0.02, angles.size)
    pts = np.c_[r * np.cos(angles), r * np.sin(angles)][r < 20]
    pose = refine(ScanToMap(lm.field, pts, lm.residual), np.array([0.3, -0.4, 0.1])).pose
    runs = surface_runs(pts, fe)
    covs = [sandwich_covariance(ScanToMap(lm.field, pts, EndPointResidual.make(fe.sigma, fe.z_hit, fe.max_dist, 1e3, a)),
                                pose, runs) for a in (0.1, 0.5, 1.0)]
    for c in covs[1:]:
        np.testing.assert_allclose(c, covs[0], rtol=1e-6, atol=1e-12)


def test_sandwich_covariance_is_long_along_a_corridor():
    """In a corridor the sandwich, like the Hessian, leaves x (along) free and fixes y, theta."""
    fe = FrontEndConfig()
    lm = LocalMap(fe)
    xs = np.arange(-25.0, 25.0, 0.01)
    lm.rebuild([np.zeros(3)], [np.r_[np.c_[xs, np.full_like(xs, 1.0125)], np.c_[xs, np.full_like(xs, -1.0125)]]],
               np.zeros(3))
    rng = np.random.default_rng(1)
    a = np.deg2rad(np.arange(-90.0, 90.5, 1.0))
    with np.errstate(divide="ignore"):
        r = np.abs(1.0125 / np.sin(a))
    near = r < 20
    r = r[near] + rng.normal(0, 0.01, int(near.sum()))
    a = a[near]
    pts = np.c_[r * np.cos(a), r * np.sin(a)]
    pose, _ = lm.match(pts, np.array([0.1, 0.02, 0.01]))
    sd = np.sqrt(np.diag(lm.honest_covariance(pts, pose)))
    assert sd[0] > 50 * sd[1]


def test_surface_runs_split_at_breakpoints():
    """Neighbouring end points on one wall share a label; a jump to a farther wall starts a new one."""
    fe = FrontEndConfig()
    a = np.deg2rad(np.arange(-20.0, 21.0, 1.0))
    r = np.where(a < 0, 3.0 / np.cos(a), 6.0 / np.cos(a))         # two walls 3 m apart in depth
    lab = surface_runs(np.c_[r * np.cos(a), r * np.sin(a)], fe)
    assert np.unique(lab[a < 0]).size == 1 and np.unique(lab[a >= 0]).size == 1 and lab[0] != lab[-1]


def test_loewner_max_is_above_both():
    rng = np.random.default_rng(5)
    for _ in range(20):
        X, Y = rng.normal(size=(2, 3, 3))
        A, B = X @ X.T + 0.1 * np.eye(3), Y @ Y.T + 0.1 * np.eye(3)
        M = loewner_max(A, B)
        assert np.linalg.eigvalsh(M - A).min() > -1e-9 and np.linalg.eigvalsh(M - B).min() > -1e-9
    np.testing.assert_allclose(loewner_max(A, A), A, atol=1e-12)


def _expmap(xi: np.ndarray) -> np.ndarray:
    """Pose2 Expmap of (N, 3) tangents (v_x, v_y, omega), omega != 0."""
    w = xi[:, 2]
    a, b = np.sin(w) / w, (1 - np.cos(w)) / w
    return np.c_[a * xi[:, 0] - b * xi[:, 1], b * xi[:, 0] + a * xi[:, 1], w]


def test_compound_matches_monte_carlo():
    """First-order compounding of right-perturbed Pose2 steps against 20000 sampled chains."""
    rng = np.random.default_rng(2)
    steps = np.c_[rng.uniform(0.2, 0.4, 8), rng.normal(0, 0.05, 8), rng.normal(0, 0.1, 8)]
    covs = np.array([np.diag(rng.uniform(0.5, 2.0, 3) * [1e-4, 1e-4, 2e-5]) for _ in steps])
    mean, S = compound(steps, covs)
    N = 20000
    T = np.zeros((N, 3))
    for p, C in zip(steps, covs):
        xi = rng.multivariate_normal(np.zeros(3), C, N)
        T = compose(T, compose(np.broadcast_to(p, (N, 3)), _expmap(xi)))
    e = logmap(relative_pose(np.broadcast_to(mean, (N, 3)), T))
    sd = np.sqrt(np.diag(S))
    assert np.abs((np.cov(e.T) - S) / np.outer(sd, sd)).max() < 0.04     # sampling error ~ 1 / sqrt(N)
    # the adjoint is gtsam's: Ad(T) xi = Log(T Exp(xi) T^-1)
    import gtsam
    p = np.array([1.0, -2.0, 0.7])
    np.testing.assert_allclose(adjoint(p), gtsam.Pose2(*p).AdjointMap(), atol=1e-12)


def test_front_end_covariances_on_fr079_relations(shared_data):
    """FR079, first 600 scans, front end only: the relations say how wrong its relative poses are.
    Measured (2026-12-15, 130 relations): NEES of the honest covariance mean 2.33 / median 1.29,
    4.6 % above the chi-square(3) 95 % point (chi-square(3): 3 / 2.37 / 5 %); of the graph's
    tempered covariance 0.45 / 0.30 (5x too wide in variance)."""
    from slam.datasets.carmen import read_carmen, read_relations
    from slam.laser2d import LaserConfig, run_laser_slam
    log = read_carmen(shared_data("fr079", "fr079.clf.bz2"), max_scans=600)
    rel = read_relations(shared_data("fr079", "fr079.relations")).within(log.stamps())
    res = run_laser_slam(log.scans, LaserConfig(progress=False, loop_closing=False, honest_covariances=True))
    honest = summary(relations_nees(res.stamps, res.poses, res.keyframe_poses, res.keyframes, res.chain, rel))
    graph = summary(relations_nees(res.stamps, res.poses, res.keyframe_poses, res.keyframes, res.chain, rel,
                                   honest=False))
    assert honest["n"] == graph["n"] > 100
    assert 1.0 < honest["nees_median"] < 4.0 and honest["above_95"] < 0.2
    assert graph["nees_mean"] < 0.3 * honest["nees_mean"]


def test_cli_no_loops_runs_the_front_end_alone(shared_data, capsys):
    """``sensor-slam laser --no-loops``: no closure is searched; the relations error is reported."""
    import json

    from slam.cli import main
    rc = main(["laser", "--log", str(shared_data("intel_lab", "intel.clf.bz2")), "--relations",
               str(shared_data("intel_lab", "intel.relations")), "--max-scans", "300", "--json", "--no-progress",
               "--no-loops"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["loop_closure_candidates"] == 0 and out["relations"] > 0 and out["trans_err_mean_m"] < 0.05
