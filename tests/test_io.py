"""Saving and copying what factors/ builds: pickle / deepcopy of the Python objects, factors.io
round trips (the same error() for every factor type), bad graph files, describe()."""
from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest

from factors import noise
from factors.beam import BeamMixture
from factors.fields import DistanceField
from factors.scan import EndPointResidual, ScanToMap, ScanToScan


def _noise_objects():
    beam = BeamMixture(z_hit=0.7, z_short=0.1, z_max=0.05, z_rand=0.15, sigma_hit=0.2,
                       lambda_short=0.5, range_max=10.0)
    return [noise.GaussianUniform([0.02, 0.1], 0.9, 0.05),
            noise.ScaleMixture(0.1, [1.0, 4.0], [0.7, 0.3], dim=3),
            noise.ScaleMixture(0.1, [1.0, 4.0], [0.6, 0.3], outlier_density=0.02),
            noise.MaxMixture([0.1, 0.2], [1.0, 5.0], [0.8, 0.2]),
            noise.BeamRange(beam, 3.0)]


@pytest.mark.parametrize("i", range(5))
@pytest.mark.parametrize("how", ["pickle", "deepcopy"])
def test_noise_objects_copy_after_model(i, how):
    """Copies made after .model() was called give a working model with the same loss/weight."""
    obj = _noise_objects()[i]
    m = obj.model()
    dup = pickle.loads(pickle.dumps(obj)) if how == "pickle" else copy.deepcopy(obj)
    m2 = dup.model()
    assert m2 is not m and type(dup) is type(obj)
    for s in (0.0, 0.3, 1.7, 6.0):
        assert m2.robust().loss(s) == m.robust().loss(s)
        assert m2.robust().weight(s) == m.robust().weight(s)
    r = np.full((4, obj.sigma.size if hasattr(obj.sigma, "size") else 1), 0.05)
    if hasattr(obj, "logpdf"):
        np.testing.assert_array_equal(dup.logpdf(r if obj.dim > 1 else r[:, 0]),
                                      obj.logpdf(r if obj.dim > 1 else r[:, 0]))
    assert str(m2) == str(m)  # the estimator's name carries the class and its parameters


def _field():
    t = np.linspace(0, 2 * np.pi, 800)
    return DistanceField.from_points(np.c_[4 * np.cos(t), 2 * np.sin(t)], 0.05, max_dist=0.5)


@pytest.mark.parametrize("how", ["pickle", "deepcopy"])
def test_scan_cores_copy(how):
    field = _field()
    rng = np.random.default_rng(0)
    pts = np.c_[4 * np.cos(np.linspace(0, 6, 50)), 2 * np.sin(np.linspace(0, 6, 50))] + rng.normal(0, 0.02, (50, 2))
    res = EndPointResidual.make(0.05, 0.9, 0.5, 20.0, alpha=0.5)
    cores = [ScanToMap(field, pts, res), ScanToScan(pts, pts + 0.01, res, resolution=0.05)]
    dup = pickle.loads(pickle.dumps(cores)) if how == "pickle" else copy.deepcopy(cores)
    e0, J0 = cores[0].error_vector((0.02, -0.01, 0.01))
    e1, J1 = dup[0].error_vector((0.02, -0.01, 0.01))
    np.testing.assert_array_equal(e0, e1)
    np.testing.assert_array_equal(J0, J1)
    a = cores[1].error_vector((0.0, 0.0, 0.0), (0.01, 0.0, 0.02))
    b = dup[1].error_vector((0.0, 0.0, 0.0), (0.01, 0.0, 0.02))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


# ------------------------------------------------------------------------------------------
# factors.io: save_graph / load_graph round trips (same error() for every factor type)
# ------------------------------------------------------------------------------------------
import gtsam  # noqa: E402
import json  # noqa: E402
import zipfile  # noqa: E402

from factors import io as fio  # noqa: E402
from factors import landmark  # noqa: E402
from factors.custom import SensorFactor, spec  # noqa: E402
from factors.fields3d import NearestPlaneField, NearestPointField, VoxelDistanceField  # noqa: E402
from factors.scan import scan_to_map_factor, scan_to_scan_factor  # noqa: E402
from factors.scan3d import ScanToMap3D, scan_to_map_factor_3d, scan_to_scan_factor_3d  # noqa: E402

X, Y, L, M, S = (gtsam.symbol_shorthand.X, gtsam.symbol_shorthand.Y, gtsam.symbol_shorthand.L,
                 gtsam.symbol_shorthand.M, gtsam.symbol_shorthand.S)
NM, ME = gtsam.noiseModel, gtsam.noiseModel.mEstimator
_BEAM = BeamMixture(z_hit=0.7, z_short=0.1, z_max=0.05, z_rand=0.15, sigma_hit=0.2, lambda_short=0.5,
                    range_max=10.0)


def _values() -> gtsam.Values:
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose2(0.1, -0.2, 0.3))
    v.insert(X(1), gtsam.Pose2(1.2, 0.1, 0.5))
    v.insert(Y(0), gtsam.Pose3(gtsam.Rot3.RzRyRx(0.1, -0.2, 0.3), np.array([0.1, 0.2, -0.1])))
    v.insert(Y(1), gtsam.Pose3(gtsam.Rot3.RzRyRx(0.15, -0.1, 0.35), np.array([0.3, 0.1, 0.0])))
    v.insert(L(0), np.array([3.0, 1.0]))
    v.insert(L(1), np.array([2.0, 2.5]))
    v.insert(M(0), np.array([3.0, 1.0, 0.5]))
    v.insert(M(1), np.array([2.0, -1.5, 1.0]))
    v.insert(S(0), gtsam.Rot2(0.4))
    v.insert(S(1), gtsam.Rot3.RzRyRx(0.3, 0.2, 0.1))
    v.insert(S(2), 2.5)
    v.insert(S(3), np.array([1.0, 2.0, 3.0, 4.0]))
    v.insert(S(4), gtsam.Unit3(np.array([0.0, 0.6, 0.8])))
    v.insertPoint3(S(5), np.array([1.0, 2.0, 3.0]))
    return v


def _noises(dim: int) -> dict:
    out = {"unit": NM.Unit.Create(dim), "isotropic": NM.Isotropic.Sigma(dim, 0.3),
           "diagonal": NM.Diagonal.Sigmas(np.linspace(0.1, 0.4, dim)),
           "gaussian": NM.Gaussian.Covariance(np.eye(dim) * 0.2 + 0.05)}
    base = NM.Diagonal.Sigmas(np.linspace(0.1, 0.4, dim))
    for name in ("Huber", "Cauchy", "Tukey", "GemanMcClure", "Welsch", "DCS", "L2WithDeadZone", "Fair",
                 "AsymmetricTukey", "AsymmetricCauchy"):
        out[name] = NM.Robust.Create(getattr(ME, name).Create(0.7), base)
    out["Null"] = NM.Robust.Create(ME.Null.Create(), base)
    out["scalar_huber"] = NM.Robust.Create(ME.Huber.Create(1.1, ME.Base.ReweightScheme.Scalar), base)
    out["gaussian_uniform"] = noise.GaussianUniform(np.linspace(0.1, 0.4, dim), 0.8, 0.02).model()
    out["scale_mixture"] = noise.ScaleMixture(0.2, [1.0, 5.0], [0.7, 0.2], outlier_density=0.01, dim=dim).model()
    out["max_mixture"] = noise.MaxMixture(0.2, [1.0, 5.0], [0.7, 0.3], dim=dim).model()
    return out


def _scan_factors() -> dict:
    field = _field()
    ang = np.linspace(-1.5, 1.5, 61)
    r = np.full(ang.size, 3.0) + 0.05 * np.sin(7 * ang)
    r[::9] = 30.0  # max-range beams (skipped)
    rng = np.random.default_rng(3)
    cloud = rng.uniform(-3, 3, (600, 3))
    cloud[:300, 2] = 0.0
    scan = cloud[::7] + 0.02
    return {
        "scan_to_map_2d": scan_to_map_factor(X(0), field, r, ang, max_range=20.0, sigma=0.05, alpha=0.5,
                                             subsample=2, sensor_offset=(0.1, 0.0, 0.05)),
        "scan_to_scan_2d": scan_to_scan_factor(X(0), X(1), r, ang, r + 0.02, ang, max_range=20.0, sigma=0.05,
                                               resolution=0.05),
        "scan_to_map_3d_plane": scan_to_map_factor_3d(Y(0), NearestPlaneField(cloud, max_dist=1.0), scan,
                                                      sigma=0.1, w_hit=0.8),
        "scan_to_map_3d_point": ScanToMap3D(NearestPointField(cloud, max_dist=1.0), scan).factor(Y(0)),
        "scan_to_map_3d_voxel": scan_to_map_factor_3d(Y(0), VoxelDistanceField(cloud, 0.2, 1.0), scan),
        "scan_to_scan_3d": scan_to_scan_factor_3d(Y(0), Y(1), cloud, scan, sigma=0.1),
    }


def _factors() -> dict:
    """One factor of every kind factors/ builds and of gtsam's common ones."""
    n1, n2, n3 = _noises(1), _noises(2), _noises(3)
    Tb2, Tb3 = gtsam.Pose2(0.2, -0.1, 0.3), gtsam.Pose3(gtsam.Rot3.RzRyRx(0.0, 0.1, 0.2), np.array([0.2, 0, 0.1]))
    b3 = gtsam.Unit3(np.array([1.0, 0.2, 0.1]))
    f = {
        "PriorFactorPose2": gtsam.PriorFactorPose2(X(0), gtsam.Pose2(0, 0, 0.2), _noises(3)["diagonal"]),
        "PriorFactorPose3": gtsam.PriorFactorPose3(Y(0), gtsam.Pose3(), _noises(6)["Cauchy"]),
        "PriorFactorPoint2": gtsam.PriorFactorPoint2(L(0), np.array([2.9, 1.1]), n2["isotropic"]),
        "PriorFactorPoint3": gtsam.PriorFactorPoint3(M(0), np.array([2.9, 1.1, 0.4]), n3["gaussian"]),
        "PriorFactorRot2": gtsam.PriorFactorRot2(S(0), gtsam.Rot2(0.3), n1["Huber"]),
        "PriorFactorRot3": gtsam.PriorFactorRot3(S(1), gtsam.Rot3(), n3["Tukey"]),
        "PriorFactorDouble": gtsam.PriorFactorDouble(S(2), 2.0, n1["unit"]),
        "PriorFactorVector": gtsam.PriorFactorVector(S(3), np.zeros(4), _noises(4)["diagonal"]),
        "BetweenFactorPose2": gtsam.BetweenFactorPose2(X(0), X(1), gtsam.Pose2(1, 0.2, 0.1), n3["gaussian_uniform"]),
        "BetweenFactorPose3": gtsam.BetweenFactorPose3(Y(0), Y(1), gtsam.Pose3(), _noises(6)["scale_mixture"]),
        "BetweenFactorPoint2": gtsam.BetweenFactorPoint2(L(0), L(1), np.array([-1.0, 1.0]), n2["Welsch"]),
        "BetweenFactorPoint3": gtsam.BetweenFactorPoint3(M(0), M(1), np.array([-1.0, -2.0, 0.5]), n3["DCS"]),
        "RangeFactor2D": gtsam.RangeFactor2D(X(0), L(0), 3.1, n1["gaussian_uniform"]),
        "RangeFactor3D": gtsam.RangeFactor3D(Y(0), M(0), 3.1, n1["max_mixture"]),
        "BearingFactor2D": gtsam.BearingFactor2D(X(0), L(0), gtsam.Rot2(0.1), n1["GemanMcClure"]),
        "BearingFactor3D": gtsam.BearingFactor3D(Y(0), M(0), b3, n2["scale_mixture"]),
        "BearingRangeFactor2D": gtsam.BearingRangeFactor2D(X(0), L(0), gtsam.Rot2(0.1), 3.0, n2["gaussian_uniform"]),
        "BearingRangeFactor3D": gtsam.BearingRangeFactor3D(Y(0), M(0), b3, 3.0, n3["max_mixture"]),
        "RangeFactorPose2": gtsam.RangeFactorPose2(X(0), X(1), 1.0, n1["Fair"]),
        "RangeFactorPose3": gtsam.RangeFactorPose3(Y(0), Y(1), 1.5, n1["L2WithDeadZone"]),
        "BearingFactorPose2": gtsam.BearingFactorPose2(X(0), X(1), gtsam.Rot2(0.2), n1["Null"]),
        "BearingRangeFactorPose2": gtsam.BearingRangeFactorPose2(X(0), X(1), gtsam.Rot2(0.2), 1.0, n2["AsymmetricTukey"]),
        "BearingRangeFactorPose3": gtsam.BearingRangeFactorPose3(Y(0), Y(1), b3, 0.3, n3["AsymmetricCauchy"]),
        "RangeFactorWithTransform2D": landmark.range_factor_2d(X(0), L(0), 3.0, n1["scalar_huber"], Tb2),
        "RangeFactorWithTransform3D": landmark.range_factor_3d(Y(0), M(0), 3.0, noise.GaussianUniform(0.1, 0.9, 0.05), Tb3),
        "bearing_factor_2d": landmark.bearing_factor_2d(X(0), L(1), 0.5, n1["Cauchy"], Tb2),
        "bearing_range_factor_2d": landmark.bearing_range_factor_2d(X(0), L(1), 0.5, 3.0,
                                                                    noise.GaussianUniform([0.02, 0.1], 0.9, 0.05), Tb2),
        "bearing_factor_3d": landmark.bearing_factor_3d(Y(0), M(1), b3, n2["diagonal"], Tb3),
        "bearing_range_factor_3d": landmark.bearing_range_factor_3d(Y(0), M(1), b3, 2.5, n3["scale_mixture"], Tb3),
        "azimuth_elevation_range_factor_3d": landmark.azimuth_elevation_range_factor_3d(
            Y(0), M(1), -0.5, 0.2, 2.5, n3["diagonal"]),
        "azimuth_elevation_range_factor_3d_T": landmark.azimuth_elevation_range_factor_3d(
            Y(0), M(1), -0.5, 0.2, 2.5, n3["gaussian_uniform"], Tb3),
        "beam_range_factor_2d": landmark.beam_range_factor_2d(X(0), L(0), noise.BeamRange(_BEAM, 3.0)),
        "beam_range_factor_3d": landmark.beam_range_factor_3d(Y(0), M(0), noise.BeamRange(_BEAM, 2.0), Tb3),
        "beam_range_noise": gtsam.RangeFactor2D(X(1), L(0), 2.0, noise.BeamRange(_BEAM, 2.0).model()),
    }
    f.update(_scan_factors())
    return f


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """All factors in one graph with their Values, saved once and loaded back."""
    facs = _factors()
    g = gtsam.NonlinearFactorGraph()
    for fac in facs.values():
        g.add(fac)
    v = _values()
    path = fio.save_graph(tmp_path_factory.mktemp("io") / "all", g, v)
    g2, v2 = fio.load_graph(path)
    return list(facs), g, v, g2, v2, path


def _perturbed(v: gtsam.Values, seed: int) -> gtsam.Values:
    rng = np.random.default_rng(seed)
    out = gtsam.Values(v)
    for k in (X(0), X(1)):
        out.update(k, v.atPose2(k).retract(rng.normal(0, 0.05, 3)))
    for k in (Y(0), Y(1)):
        out.update(k, v.atPose3(k).retract(rng.normal(0, 0.05, 6)))
    for k in (L(0), L(1), M(0), M(1)):
        out.update(k, v.atVector(k) + rng.normal(0, 0.1, v.atVector(k).size))
    return out


@pytest.mark.parametrize("name", list(_factors()))
def test_round_trip_same_error(saved, name):
    names, g, v, g2, v2, _ = saved
    i = names.index(name)
    assert g2.size() == g.size()
    f, f2 = g.at(i), g2.at(i)
    assert type(f2) is type(f) or isinstance(f2, gtsam.CustomFactor) and isinstance(f, gtsam.CustomFactor)
    assert list(f2.keys()) == list(f.keys())
    for vals in (v, _perturbed(v, 1), _perturbed(v, 2)):
        e, e2 = f.error(vals), f2.error(vals)
        assert np.isfinite(e) and e > 0
        np.testing.assert_allclose(e2, e, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(f2.linearize(v).jacobian()[0], f.linearize(v).jacobian()[0], rtol=1e-9, atol=1e-12)


def test_round_trip_values(saved):
    _, _, v, _, v2, _ = saved
    assert v2.size() == v.size() and v2.equals(v, 1e-15)  # (gtsam: v.equals(v, 0.0) is False)
    for k in v.keys():
        if k == S(2):
            assert v2.atDouble(k) == v.atDouble(k)
        elif k in (L(0), L(1), M(0), M(1), S(3)):
            np.testing.assert_array_equal(v2.atVector(k), v.atVector(k))
    assert v2.atPose2(X(1)).equals(v.atPose2(X(1)), 1e-15)
    assert v2.atPose3(Y(0)).equals(v.atPose3(Y(0)), 1e-15)
    np.testing.assert_array_equal(v2.atPoint3(S(5)), v.atPoint3(S(5)))


def test_loaded_graph_optimises_like_the_original(saved):
    """The loaded graph of gtsam's own factors with our mixture noise runs in gtsam's LM."""
    names, g, v, g2, v2, _ = saved
    keep = [i for i, n in enumerate(names) if n in ("PriorFactorPose2", "BetweenFactorPose2", "RangeFactor2D",
                                                    "BearingRangeFactor2D", "PriorFactorPoint2")]
    sub, sub2 = gtsam.NonlinearFactorGraph(), gtsam.NonlinearFactorGraph()
    for i in keep:
        sub.add(g.at(i))
        sub2.add(g2.at(i))
    init = gtsam.Values()
    for k in (X(0), X(1)):
        init.insert(k, v.atPose2(k))
    init.insert(L(0), v.atVector(L(0)))
    a = gtsam.LevenbergMarquardtOptimizer(sub, init).optimize()
    b = gtsam.LevenbergMarquardtOptimizer(sub2, init).optimize()
    assert a.equals(b, 1e-9) and sub.error(a) < sub.error(init)


def test_file_is_plain_json_and_arrays(saved):
    *_, path = saved
    with np.load(path, allow_pickle=False) as z:
        header = json.loads(z["graph"].tobytes().decode("utf-8"))
        assert all(z[k].dtype != object for k in z.files)
    assert header["format"] == fio.FORMAT and header["version"] == fio.VERSION
    kinds = {r.get("kind") for r in header["factors"]}
    assert {"scan_to_map_2d", "scan_to_scan_3d", "beam_range_factor_2d", "bearing_factor_3d"} <= kinds


def test_describe_names_the_factor(saved):
    names, g, *_ = saved
    i = names.index("scan_to_map_2d")
    text = fio.describe(g.at(i))  # a plain gtsam.CustomFactor taken back from the graph
    assert text.startswith("scan_to_map_2d(x0; core=ScanToMap(")
    f = landmark.bearing_factor_2d(X(0), L(1), 0.5, noise.GaussianUniform(0.02, 0.9, 0.1), gtsam.Pose2(0.2, 0, 0))
    assert isinstance(f, SensorFactor)
    assert repr(f).startswith("bearing_factor_2d(x0, l1; measured=Rot2(0.5), body_T_sensor=Pose2(0.2, 0, 0), "
                              "noise=Robust(GaussianUniform(")
    assert fio.describe(gtsam.RangeFactor2D(X(0), L(0), 3.0, noise.GaussianUniform(0.1, 0.9, 0.05).model())) == \
        "RangeFactor2D(x0, l0; measured=3, noise=Robust(GaussianUniform(sigma=[0.1], w_inlier=0.9, " \
        "outlier_density=0.05), Isotropic(dim=1, sigma=0.1)))"
    assert spec(gtsam.PriorFactorDouble(1, 0.0, NM.Unit.Create(1))) is None
    lines = fio.describe(g).splitlines()
    assert len(lines) == g.size() and lines[i] == f"{i}: {text}"


def test_unknown_factor_is_named_with_its_index(tmp_path):
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorDouble(1, 0.0, NM.Unit.Create(1)))
    g.add(gtsam.CustomFactor(NM.Unit.Create(1), [1], lambda this, v, H: np.zeros(1)))
    with pytest.raises(ValueError, match="graph factor 1: cannot save a CustomFactor not built by factors/"):
        fio.save_graph(tmp_path / "g.npz", g)
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PoseRotationPrior2D(1, gtsam.Pose2(), NM.Unit.Create(1)))
    with pytest.raises(ValueError, match="graph factor 0: cannot save PoseRotationPrior2D"):
        fio.save_graph(tmp_path / "g.npz", g)
    g = gtsam.NonlinearFactorGraph()
    custom = ME.Custom.Create(lambda s: 1.0, lambda s: 0.5 * s * s, None, None, ME.Base.ReweightScheme.Block, "mine")
    g.add(gtsam.PriorFactorDouble(1, 0.0, NM.Robust.Create(custom, NM.Unit.Create(1))))
    with pytest.raises(ValueError, match="graph factor 0: cannot save mEstimator.Custom 'mine'"):
        fio.save_graph(tmp_path / "g.npz", g)
    v = gtsam.Values()
    v.insert(1, gtsam.Cal3_S2())
    with pytest.raises(ValueError, match="values: cannot save the value of key 1"):
        fio.save_graph(tmp_path / "g.npz", gtsam.NonlinearFactorGraph(), v)
    assert not (tmp_path / "g.npz").exists()
    with pytest.raises(ValueError, match="does not exist"):
        fio.save_graph(tmp_path / "nowhere" / "g.npz", gtsam.NonlinearFactorGraph())
    with pytest.raises(TypeError, match="graph"):
        fio.save_graph(tmp_path / "g.npz", [])


def _write_header(src, dst, edit):
    with np.load(src, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    h = json.loads(data["graph"].tobytes().decode("utf-8"))
    edit(h)
    data["graph"] = np.frombuffer(json.dumps(h).encode("utf-8"), dtype=np.uint8)
    np.savez(dst, **data)


def test_bad_files_give_a_clear_error(saved, tmp_path):
    *_, path = saved
    raw = path.read_bytes()
    cases = {}
    (tmp_path / "truncated.npz").write_bytes(raw[: len(raw) // 2])
    cases["truncated.npz"] = "not a readable graph file"
    damaged = bytearray(raw)
    mid = len(raw) // 3
    damaged[mid:mid + 64] = bytes(64)
    (tmp_path / "damaged.npz").write_bytes(bytes(damaged))
    cases["damaged.npz"] = "not a readable graph file|factor|value|header"
    (tmp_path / "foreign.npz").write_text("# TUM trajectory\n0.0 1 2 3 0 0 0 1\n")
    cases["foreign.npz"] = "not a readable graph file"
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    cases["other.npz"] = "not a gtsam-sensor-models graph file"
    np.savez(tmp_path / "pickled.npz", graph=np.array([{"a": 1}], dtype=object))
    cases["pickled.npz"] = "not a readable graph file"
    _write_header(path, tmp_path / "future.npz", lambda h: h.update(version=fio.VERSION + 1))
    cases["future.npz"] = f"format version {fio.VERSION + 1} is newer"
    _write_header(path, tmp_path / "format.npz", lambda h: h.update(format="something else"))
    cases["format.npz"] = "not a gtsam-sensor-models graph file"
    _write_header(path, tmp_path / "kind.npz", lambda h: h["factors"][-1].update(kind="os.system"))
    cases["kind.npz"] = r"factor \d+ \(os.system\): ValueError: unknown factor kind 'os.system'"
    _write_header(path, tmp_path / "object.npz",
                  lambda h: h["factors"][-1]["args"]["core"].update({"__object__": "subprocess.Popen"}))
    cases["object.npz"] = "unknown object type 'subprocess.Popen'"
    _write_header(path, tmp_path / "noise.npz", lambda h: h["factors"][0].pop("noise"))
    cases["noise.npz"] = r"factor 0 \(PriorFactorPose2\): KeyError"
    _write_header(path, tmp_path / "sigma.npz", lambda h: h["factors"][0]["noise"].update(sigmas=[-1.0, 0.1, 0.1]))
    cases["sigma.npz"] = r"factor 0 \(PriorFactorPose2\)"
    _write_header(path, tmp_path / "rot.npz", lambda h: h["factors"][1]["args"]["prior"].update(
        v=[[2.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]))
    cases["rot.npz"] = r"factor 1 \(PriorFactorPose3\): ValueError: not a rotation matrix"
    for name, msg in cases.items():
        with pytest.raises(ValueError, match=msg) as ei:
            fio.load_graph(tmp_path / name)
        assert str(tmp_path / name) in str(ei.value), (name, str(ei.value))
    with pytest.raises(ValueError, match="no such file"):
        fio.load_graph(tmp_path / "missing.npz")
    with pytest.raises(ValueError, match="not a regular file"):
        fio.load_graph(tmp_path)


def test_gtsam_clone_and_copy():
    """What gtsam itself offers (README): clone() copies graphs of gtsam's factors with our
    noise models; graphs with CustomFactors copy with NonlinearFactorGraph(graph) (shared factors)."""
    facs = _factors()
    v = _values()
    g = gtsam.NonlinearFactorGraph()
    g.add(facs["BearingRangeFactor2D"])
    g.add(facs["RangeFactor3D"])
    assert g.clone().error(v) == g.error(v)
    g.add(facs["scan_to_map_2d"])
    with pytest.raises(RuntimeError, match="clone"):
        g.clone()
    assert gtsam.NonlinearFactorGraph(g).error(v) == g.error(v)


@pytest.mark.parametrize("how", ["pickle", "deepcopy"])
def test_scan3d_cores_copy(how):
    from factors.scan3d import ScanToScan3D
    rng = np.random.default_rng(4)
    cloud = rng.uniform(-3, 3, (400, 3))
    cloud[:200, 2] = 0.0
    T = gtsam.Pose3(gtsam.Rot3.RzRyRx(0.05, 0.0, 0.1), np.array([0.1, 0.0, 0.05]))
    cores = [ScanToMap3D(VoxelDistanceField(cloud, 0.2, 1.0), cloud[::5]),
             ScanToMap3D(NearestPointField(cloud), cloud[::5]),
             ScanToScan3D(cloud, cloud[::5] + 0.01, sigma=0.1)]
    dup = pickle.loads(pickle.dumps(cores)) if how == "pickle" else copy.deepcopy(cores)
    for a, b in zip(cores[:2], dup[:2]):
        for x, y in zip(a.error_vector(T), b.error_vector(T)):
            np.testing.assert_array_equal(x, y)
    for x, y in zip(cores[2].error_vector(gtsam.Pose3(), T), dup[2].error_vector(gtsam.Pose3(), T)):
        np.testing.assert_array_equal(x, y)


def test_register_extends_the_format(tmp_path):
    """A factor kind of your own (slam/, a user): register its builder, its core and its noise class."""
    from factors.custom import register

    class Offset:  # a core: e = x - c, c a vector
        def __init__(self, c):
            self.c = np.asarray(c, dtype=float)

    class Halved(noise.GaussianUniform):  # a noise class of your own (same constructor)
        pass

    def offset_factor(key, core, model):
        def err(this, values, H):
            if H is not None:
                H[0] = np.eye(2)
            return values.atVector(this.keys()[0]) - core.c
        return SensorFactor(model, [key], "test_offset", {"core": core}, err)

    register("test_offset", lambda keys, noise_model, core: offset_factor(keys[0], core, noise_model))
    fio.register_object(Offset, "test.Offset", lambda o: {"c": o.c}, Offset)
    g = gtsam.NonlinearFactorGraph()
    g.add(offset_factor(L(0), Offset([1.0, 2.0]), Halved([0.1, 0.2], 0.9, 0.05).model()))
    v = gtsam.Values()
    v.insert(L(0), np.array([1.3, 1.5]))
    with pytest.raises(ValueError, match="cannot save mEstimator.Custom 'Halved"):
        fio.save_graph(tmp_path / "g", g, v)
    fio.register_noise(Halved)
    g2, v2 = fio.load_graph(fio.save_graph(tmp_path / "g", g, v))
    assert g2.error(v2) == g.error(v) > 0


def test_real_intel_scan_graph_round_trip(shared_data, tmp_path):
    """40 Intel scans: odometry chain (BetweenFactorPose2, mixture noise), scan-to-scan factors
    between neighbours and scan-to-map factors against the map of every scan at its odometry
    pose; the loaded graph has the same error and the same LM solution."""
    from slam.datasets.carmen import read_carmen
    from slam.optimize import optimize

    log = read_carmen(shared_data("intel_lab", "intel.clf.bz2"), max_scans=40)
    scans = log.scans[::4]
    odo = np.array([s.odom for s in scans])
    g = gtsam.NonlinearFactorGraph()
    v = gtsam.Values()
    g.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(*odo[0]), NM.Isotropic.Sigma(3, 1e-3)))
    world = np.vstack([_scan_world(s, p) for s, p in zip(scans, odo)])
    field = DistanceField.from_points(world, 0.05, max_dist=0.5)
    mix = noise.GaussianUniform([0.05, 0.05, 0.02], 0.95, 0.01)
    for k, (s, p) in enumerate(zip(scans, odo)):
        v.insert(X(k), gtsam.Pose2(*p))
        g.add(scan_to_map_factor(X(k), field, s.ranges, s.angles, max_range=s.max_range, alpha=0.2, subsample=4))
        if k:
            rel = gtsam.Pose2(*odo[k - 1]).between(gtsam.Pose2(*p))
            g.add(gtsam.BetweenFactorPose2(X(k - 1), X(k), rel, mix.model()))
            a = scans[k - 1]
            g.add(scan_to_scan_factor(X(k - 1), X(k), a.ranges, a.angles, s.ranges, s.angles,
                                      max_range=s.max_range, alpha=0.2, subsample=4, resolution=0.05))
    g2, v2 = fio.load_graph(fio.save_graph(tmp_path / "intel", g, v))
    assert g2.size() == g.size() == 1 + len(scans) + 2 * (len(scans) - 1)
    assert g2.error(v2) == g.error(v) > 0
    for i in range(g.size()):
        assert g2.at(i).error(v) == g.at(i).error(v)
    a = optimize(g, v, method="lm").values
    b = optimize(g2, v2, method="lm").values
    assert a.equals(b, 1e-12)


def _scan_world(scan, pose) -> np.ndarray:
    from factors.scan import scan_points
    p = scan_points(scan.ranges, scan.angles, max_range=scan.max_range)
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return p @ np.array([[c, s], [-s, c]]) + pose[:2]


def test_bytes_and_sensor_factor_pickle():
    """to_bytes / from_bytes round trip; a SensorFactor pickles and deep-copies (through
    factors.io), giving the same error; a plain gtsam.CustomFactor still refuses clearly."""
    facs = _factors()
    v = _values()
    g = gtsam.NonlinearFactorGraph()
    for name in ("scan_to_map_2d", "scan_to_scan_3d", "beam_range_factor_2d", "BearingRangeFactor2D"):
        g.add(facs[name])
    g2, v2 = fio.from_bytes(fio.to_bytes(g, v))
    assert g2.error(v2) == g.error(v) and v2.equals(v, 1e-15)
    with pytest.raises(ValueError, match="<bytes>: not a readable graph file"):
        fio.from_bytes(b"garbage")
    for name in ("scan_to_map_2d", "scan_to_scan_3d", "bearing_range_factor_3d", "beam_range_factor_3d"):
        f = facs[name]
        for dup in (pickle.loads(pickle.dumps(f)), copy.deepcopy(f)):
            assert isinstance(dup, SensorFactor) and dup is not f
            assert dup.error(v) == f.error(v) and repr(dup) == repr(f)
    with pytest.raises(TypeError, match="pickle"):
        pickle.dumps(gtsam.CustomFactor(NM.Unit.Create(1), [1], lambda this, vals, H: np.zeros(1)))
