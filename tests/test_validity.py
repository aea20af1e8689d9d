"""Issue 11.6: inputs that used to return a plausible-looking number now give a clear error or an
explicit flag in the result (one test per input)."""
import json
import math
import shutil

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import L, X

from factors import landmark, noise
from factors.beam import BeamMixture
from factors.fields import DistanceField, EndPointModel, LikelihoodFieldModel
from factors.scan3d import align
from factors.triangulate import DegenerateGeometryError, trilaterate
from slam.cli import main
from slam.optimize import IllConditionedError, check_covariance, marginal_covariances


def _one_error_line(capsys, *words):
    cap = capsys.readouterr()
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in cap.err and cap.out == "", cap.err
    for w in words:
        assert w in lines[0], lines[0]


# ---------------------------------------------------------------- fit
def test_fit_on_one_or_identical_readings_is_an_error(tmp_path, capsys):
    with pytest.raises(ValueError, match="not identifiable"):
        BeamMixture.fit([3.0], [3.0], 8.0)
    with pytest.raises(ValueError, match="not identifiable"):
        BeamMixture.fit(np.full(50, 3.2), np.full(50, 3.0), 8.0)
    with pytest.raises(ValueError, match="group 'b'"):  # one group of identical readings
        rng = np.random.default_rng(0)
        z = np.r_[rng.normal(3.0, 0.05, 100), np.full(5, 2.0)]
        BeamMixture.fit(z, np.full(105, 3.0), 8.0, groups=["a"] * 100 + ["b"] * 5)
    p = tmp_path / "one.csv"
    p.write_text("z,z_exp\n3.0,3.0\n")
    assert main(["fit", "--csv", str(p), "--z-max", "8"]) == 2
    _one_error_line(capsys, "not identifiable")


def test_fit_collapse_onto_few_readings_is_an_error(monkeypatch):
    """EM shrinking sigma_hit onto single readings (its numerical floor) raises, never 'converged'."""
    import factors.beam as beam

    real = beam._em

    def collapsing(*a, **k):
        res = real(*a, **k)
        m = res.model
        res.model = BeamMixture(**{**m.params(), "sigma_hit": 8e-9})
        return res
    monkeypatch.setattr(beam, "_em", collapsing)
    with pytest.raises(ValueError, match="collapsed sigma_hit"):
        BeamMixture.fit([3.0, 3.1, 5.0], [3.0, 3.0, 3.0], 8.0)


def test_fit_with_z_exp_beyond_z_max_is_an_error(tmp_path, capsys):
    with pytest.raises(ValueError, match="z_exp: value 9.0 at index 1 exceeds range_max"):
        BeamMixture.fit([3.0, 3.1], [3.0, 9.0], 8.0)
    p = tmp_path / "far.csv"
    p.write_text("z,z_exp\n3.0,3.0\n3.1,9.5\n")
    assert main(["fit", "--csv", str(p), "--z-max", "8"]) == 2
    _one_error_line(capsys, "far.csv:3:", "z_exp=9.5", "--z-max")


# ---------------------------------------------------------------- densities, noise, factors
def test_endpoint_logpdf_nan_is_an_error():
    m = EndPointModel(sigma_hit=0.1, z_hit=0.8, z_rand=0.2, max_dist=2.0, range_max=8.0)
    with pytest.raises(ValueError, match="d: non-finite value nan at index 1"):
        m.logpdf(np.array([0.1, np.nan]))
    with pytest.raises(ValueError, match="non-finite"):
        m.pdf(np.nan)
    with pytest.raises(ValueError, match="non-finite"):
        m.logpdf_and_grad(np.array([np.inf]))
    assert np.isfinite(m.logpdf(np.array([0.0, 0.5, 2.0]))).all()


def test_gaussian_uniform_loss_and_weight_of_nan_are_errors():
    g = noise.GaussianUniform(0.1, 0.9, 0.1)
    for f in (g.loss, g.weight):
        with pytest.raises(ValueError, match="NaN"):
            f(float("nan"))
    assert math.isfinite(g.loss(math.inf)) and g.weight(math.inf) == 0.0  # a far outlier is fine
    assert g.loss(0.0) == 0.0


def test_factor_constructors_reject_a_nan_body_T_sensor():
    n1, n2, n3 = (gtsam.noiseModel.Isotropic.Sigma(d, 0.1) for d in (1, 2, 3))
    bad2 = gtsam.Pose2(0.1, np.nan, 0.0)
    bad3 = gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.0, np.nan]))
    beam = BeamMixture(0.7, 0.1, 0.1, 0.1, sigma_hit=0.1, lambda_short=1.0, range_max=8.0)
    br = noise.BeamRange(beam, 3.0)
    makers = [
        lambda: landmark.range_factor_2d(X(0), L(0), 3.0, n1, bad2),
        lambda: landmark.bearing_factor_2d(X(0), L(0), 0.3, n1, bad2),
        lambda: landmark.bearing_range_factor_2d(X(0), L(0), 0.3, 3.0, n2, bad2),
        lambda: landmark.beam_range_factor_2d(X(0), L(0), br, bad2),
        lambda: landmark.range_factor_3d(X(0), L(0), 3.0, n1, bad3),
        lambda: landmark.bearing_factor_3d(X(0), L(0), np.array([1.0, 0.0, 0.0]), n2, bad3),
        lambda: landmark.bearing_range_factor_3d(X(0), L(0), np.array([1.0, 0.0, 0.0]), 3.0, n3, bad3),
        lambda: landmark.azimuth_elevation_range_factor_3d(X(0), L(0), 0.1, 0.1, 3.0, n3, bad3),
        lambda: landmark.beam_range_factor_3d(X(0), L(0), br, bad3),
    ]
    for make in makers:
        with pytest.raises(ValueError, match="body_T_sensor: not finite"):
            make()


# ---------------------------------------------------------------- geometry, fields
def test_trilaterate_with_inconsistent_ranges_is_an_error():
    b = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0]])
    with pytest.raises(DegenerateGeometryError, match="inconsistent ranges"):
        trilaterate(b, [1.0, 5000.0, 3.0, 2.0])
    p = np.array([4.0, 3.0])
    d = np.hypot(*(b - p).T)
    assert trilaterate(b, d).rms < 1e-9
    with pytest.raises(DegenerateGeometryError, match="max_rms"):  # the caller's own tolerance
        trilaterate(b, d + [0.5, -0.5, 0.5, -0.5], max_rms=0.05)  # rms 0.097 m


def test_scan_loglik_with_every_range_beyond_range_max_is_an_error():
    f = DistanceField.from_points(np.random.default_rng(0).uniform(0, 5, (50, 2)), 0.05)
    lf = LikelihoodFieldModel(f, EndPointModel(sigma_hit=0.1, z_hit=0.7, z_rand=0.2, z_max=0.1,
                                               max_dist=2.0, range_max=8.0))
    angles = np.linspace(-1, 1, 5)
    for r in (9.0, 8.0):
        with pytest.raises(ValueError, match="max-range readings"):
            lf.scan_loglik((1.0, 1.0, 0.0), np.full(5, r), angles)
    assert lf.scan_loglik((1.0, 1.0, 0.0), np.full(5, 9.0), angles, score_max_range=True) == \
        pytest.approx(5 * np.log(0.1))


def test_distance_field_too_large_is_a_value_error_naming_the_size():
    with pytest.raises(ValueError, match=r"needs ~[\d.]+ (TiB|PiB|EiB)"):
        DistanceField.from_points(np.array([[0.0, 0.0], [3e5, 4e5]]), 0.05)


# ---------------------------------------------------------------- marginals
def _landmark_outside_the_basin():
    """Two poses seeing one landmark with Gaussian + uniform noise; the landmark estimate 3 m
    (30-60 sigma) away from the readings: each factor sits in the outlier tail."""
    mix = noise.GaussianUniform([0.05, 0.1], 0.9, 1.0 / (2 * np.pi * 20.0)).model()
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(), gtsam.noiseModel.Isotropic.Sigma(3, 0.01)))
    g.add(gtsam.BetweenFactorPose2(X(0), X(1), gtsam.Pose2(1, 0, 0), gtsam.noiseModel.Isotropic.Sigma(3, 0.01)))
    for k in (0, 1):
        g.add(gtsam.BearingRangeFactor2D(X(k), L(0), gtsam.Rot2(0.5), 3.0, mix))
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose2())
    v.insert(X(1), gtsam.Pose2(1, 0, 0))
    v.insert(L(0), gtsam.Point2(3 * np.cos(0.5) + 3.0, 3 * np.sin(0.5)))  # 3 m off: 60 sigma
    return g, v


def test_marginals_of_a_landmark_outside_the_inlier_basin_are_flagged():
    g, v = _landmark_outside_the_basin()
    raw = gtsam.Marginals(g, v).marginalCovariance(L(0))          # gtsam: a huge number, no complaint
    assert not np.all(np.isfinite(raw)) or np.abs(raw).max() > 1e12
    with pytest.raises(IllConditionedError, match="l0"):
        check_covariance(raw, "l0")
    good, bad = marginal_covariances(g, v, [X(0), X(1), L(0)])
    assert bad == [L(0)] and set(good) == {X(0), X(1)}
    assert np.all(np.sqrt(np.diag(good[X(0)])) < 0.02)


# ---------------------------------------------------------------- lidar --pair
@pytest.fixture(scope="module")
def hdl_pair():
    from slam.datasets import data_root
    from slam.datasets.pointclouds import read_cloud

    d = data_root() / "lidar3d_hdl32_pair"
    return read_cloud(d / "251371071.pcd"), read_cloud(d / "251370668.pcd")


def test_align_degenerate_inputs_are_flagged(hdl_pair):
    src, tgt = hdl_pair
    rng = np.random.default_rng(0)
    x = np.linspace(0, 20, 3000)
    line = np.column_stack([x, 0 * x, 0 * x])
    plane = np.column_stack([rng.uniform(-10, 10, (5000, 2)), np.zeros(5000)])
    cases = {"1 point": (src[:1], tgt), "5 points": (src[rng.choice(len(src), 5)], tgt),
             "offset 1e6 m": (src + [1e6, 0, 0], tgt),
             "collinear": (line + [0.3, 0.1, 0.05], line), "planar": (plane + [0.3, 0.1, 0.05], plane)}
    for name, (s, t) in cases.items():
        res = align(s, t)
        assert res.degenerate and not res.converged, name
    good = align(src, tgt)
    assert good.converged and not good.degenerate and good.conditioning > 0.1


def test_lidar_pair_cli_reports_degenerate(hdl_pair, tmp_path, capsys):
    from slam.datasets.pointclouds import write_bin

    src, tgt = hdl_pair
    a, b = write_bin(tmp_path / "a.bin", src + [1e6, 0, 0]), write_bin(tmp_path / "b.bin", tgt)
    assert main(["lidar", "--pair", str(a), str(b), "--json", "--out", str(tmp_path / "o")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["degenerate"] is True and out["converged"] is False and out["inlier_fraction"] < 0.01
    assert main(["lidar", "--pair", str(a), str(b), "--out", str(tmp_path / "o")]) == 0
    assert "DEGENERATE" in capsys.readouterr().out


# ---------------------------------------------------------------- landmark logs
def test_mrclam_odometry_cut_to_30_rows_is_an_error(shared_data, tmp_path, capsys):
    import gzip

    src = shared_data("utias_mrclam", "MRCLAM_Dataset7")
    dst = tmp_path / "MRCLAM_Dataset7"
    shutil.copytree(src, dst)
    odo = dst / "Robot1_Odometry.dat.gz"
    with gzip.open(odo, "rt") as f:
        head = [next(f) for _ in range(30 + 4)]  # the header comment lines + 30 rows
    rows = [ln for ln in head if not ln.lstrip().startswith("#")][:30]
    with gzip.open(odo, "wt") as f:
        f.writelines([ln for ln in head if ln.lstrip().startswith("#")] + rows)
    assert main(["landmarks", "--dataset", str(dst), "--no-progress"]) == 2
    _one_error_line(capsys, "landmark measurements lie outside", "cut short")


def test_victoria_range_only_fails_before_the_run(monkeypatch, capsys):
    import slam.datasets.registry
    import slam.landmarks

    def boom(*a, **k):
        raise AssertionError("ran")
    monkeypatch.setattr(slam.landmarks, "run_landmark_slam", boom)
    monkeypatch.setattr(slam.datasets.registry, "load_dataset", boom)
    for sensor in ("range", "bearing"):
        assert main(["landmarks", "--dataset", "victoria", "--sensor", sensor]) == 2
        _one_error_line(capsys, f"--sensor {sensor}", "range-bearing")
