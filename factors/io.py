"""Save and load factor graphs holding our factors and gtsam's own: a plain, versioned file.

``save_graph(path, graph, values=None)`` and ``load_graph(path) -> (graph, values)``;
``to_bytes`` / ``from_bytes`` the same in memory; ``describe(factor)`` prints a factor as its
type, keys and arguments.

Why not gtsam's ``serialize()`` / pickle: our mixture noise models are
``Robust(mEstimator.Custom(...))`` and our scan / landmark factors ``CustomFactor``s; both hold
Python callbacks, which gtsam's archives cannot store (the loaded graph raises
``bad_function_call`` at its first ``error()``).

The file is one ``.npz`` (a zip written by numpy): member ``graph`` holds UTF-8 JSON,
the other members hold the arrays it refers to (distance grids, scan points). ``load_graph``
reads it with ``np.load(allow_pickle=False)`` and builds objects only from an allowlist of
types (gtsam geometry, noise models and factors; the classes of factors/): it never runs code
from the file. The JSON::

    {"format": "gtsam-sensor-models graph", "version": 1,
     "factors": [{"type": "BetweenFactorPose2", "keys": [k1, k2], "noise": {...}, "args": {...}}, ...],
     "values": [{"key": k, "type": "Pose2", "value": ...}, ...] or null}

A factor built by factors/ (a ``factors.custom.SensorFactor``) is saved as its kind and
constructor arguments (``factors.custom.spec``) and rebuilt by the registered builder; a
gtsam factor is read through its accessors (``prior()``, ``measured()``, ``noiseModel()``);
our noise models through the name of their ``mEstimator.Custom`` (``factors.noise.model_name``).
Code outside factors/ extends this with ``factors.custom.register`` (a factor kind),
``register_object`` (the objects its arguments hold) and ``register_noise`` (a noise class).
Every loaded factor gives the same ``error()`` (tests/test_io.py checks each type).
"""
from __future__ import annotations

import io
import json
import math
import os
import zipfile
from dataclasses import fields as dc_fields
from pathlib import Path
from typing import Any, Callable

import gtsam
import numpy as np

from factors import beam as _beam
from factors import fields as _fields
from factors import fields3d as _fields3d
from factors import landmark as _landmark  # noqa: F401  (registers its builders)
from factors import noise as _noise
from factors import scan as _scan
from factors import scan3d as _scan3d
from factors.custom import BUILDERS, spec

FORMAT = "gtsam-sensor-models graph"
VERSION = 1
_NM = gtsam.noiseModel
_ME = gtsam.noiseModel.mEstimator


class _Arrays:
    """The arrays of one file (numbered members a0, a1, ... of the .npz) and, while loading, the
    noise models decoded so far."""

    def __init__(self, data: dict[str, np.ndarray] | None = None) -> None:
        self.data = {} if data is None else data
        self.noise: dict[str, Any] = {}  # decoded noise models by their JSON: shared (immutable)

    def put(self, a: np.ndarray) -> str:
        name = f"a{len(self.data)}"
        self.data[name] = np.ascontiguousarray(a)
        return name

    def get(self, name) -> np.ndarray:
        if not isinstance(name, str) or name not in self.data:
            raise ValueError(f"refers to a missing array {name!r}")
        return self.data[name]


# ------------------------------------------------------------------------------ geometry
def _rot2(r: gtsam.Rot2) -> list[float]:
    return [r.c(), r.s()]


def _make_rot2(cs) -> gtsam.Rot2:
    c, s = (float(x) for x in cs)
    if not abs(math.hypot(c, s) - 1.0) < 1e-9:
        raise ValueError(f"Rot2: (cos, sin) = ({c}, {s}) is not a unit vector")
    return gtsam.Rot2.fromCosSin(c, s)


def _matrix(m, shape) -> np.ndarray:
    a = np.asarray(m, dtype=float)
    if a.shape != shape or not np.isfinite(a).all():
        raise ValueError(f"expected a finite {shape} matrix, got shape {a.shape}")
    return a


def _rotation(m) -> np.ndarray:
    R = _matrix(m, (3, 3))
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-9) or np.linalg.det(R) < 0:
        raise ValueError("not a rotation matrix")
    return R


def _make_pose3(v) -> gtsam.Pose3:
    T = _matrix(v, (4, 4))
    return gtsam.Pose3(gtsam.Rot3(_rotation(T[:3, :3])), T[:3, 3].copy())


_GEOMETRY: dict[type, tuple[str, Callable, Callable]] = {
    gtsam.Pose2: ("Pose2", lambda p: [p.x(), p.y()] + _rot2(p.rotation()),
                  lambda v: gtsam.Pose2(_make_rot2(v[2:4]), np.array(v[:2], dtype=float))),
    gtsam.Pose3: ("Pose3", lambda p: p.matrix().tolist(), _make_pose3),
    gtsam.Rot2: ("Rot2", _rot2, _make_rot2),
    gtsam.Rot3: ("Rot3", lambda r: r.matrix().tolist(), lambda v: gtsam.Rot3(_rotation(v))),
    gtsam.Unit3: ("Unit3", lambda u: u.point3().tolist(),
                  lambda v: gtsam.Unit3(np.asarray(v, dtype=float).reshape(3))),
}
_GEOMETRY_BY_TAG = {tag: dec for tag, _, dec in _GEOMETRY.values()}

# ------------------------------------------------------------------------------ our objects
# type -> (tag, fields(obj) -> dict of encodable values, build(**fields) -> obj)


_OBJECTS: dict[type, tuple[str, Callable, Callable]] = {
    _noise.GaussianUniform: ("GaussianUniform", lambda o: o.init_args(), _noise.GaussianUniform),
    _noise.ScaleMixture: ("ScaleMixture", lambda o: o.init_args(), _noise.ScaleMixture),
    _noise.MaxMixture: ("MaxMixture", lambda o: o.init_args(), _noise.MaxMixture),
    _noise.BeamRange: ("BeamRange", lambda o: dict(o.init_args(), beam=o.beam),
                       lambda beam, **kw: _noise.BeamRange(beam if isinstance(beam, _beam.BeamMixture)
                                                           else _beam.BeamMixture(**beam), **kw)),
    _beam.BeamMixture: ("BeamMixture", lambda o: o.params(), _beam.BeamMixture),
    _fields.EndPointModel: ("EndPointModel", lambda o: {f.name: getattr(o, f.name) for f in dc_fields(o)},
                            _fields.EndPointModel),
    _fields.DistanceField: ("DistanceField2D",
                            lambda o: {"distance": o.distance, "resolution": o.resolution,
                                       "origin": o.origin, "max_dist": o.max_dist},
                            _fields.DistanceField.from_distance),
    _scan.EndPointResidual: ("EndPointResidual", lambda o: {"model": o.model, "alpha": o.alpha},
                             _scan.EndPointResidual),
    _scan.ScanToMap: ("ScanToMap", lambda o: {"field": o.field, "points": o.points, "residual": o.residual},
                      _scan.ScanToMap),
    _scan.ScanToScan: ("ScanToScan", lambda o: {"field": o.field, "points_second": o.points,
                                                "residual": o.residual},
                       _scan.ScanToScan.from_field),
    _fields3d.VoxelDistanceField: ("VoxelDistanceField",
                                   lambda o: {"grid": o.grid, "origin": o.origin, "resolution": o.resolution,
                                              "max_dist": o.max_dist},
                                   _fields3d.VoxelDistanceField.from_grid),
    _fields3d.NearestPointField: ("NearestPointField", lambda o: {"points": o.points, "max_dist": o.max_dist},
                                  _fields3d.NearestPointField),
    _fields3d.NearestPlaneField: ("NearestPlaneField",
                                  lambda o: {"points": o.points, "max_dist": o.max_dist, "normals": o.normals},
                                  _fields3d.NearestPlaneField),
    _scan3d.ScanToMap3D: ("ScanToMap3D", lambda o: o.init_args(), _scan3d.ScanToMap3D),
    _scan3d.ScanToScan3D: ("ScanToScan3D", lambda o: o.init_args(), _scan3d.ScanToScan3D.from_field),
}
_OBJECTS_BY_TAG = {tag: build for tag, _, build in _OBJECTS.values()}


def register_object(cls: type, tag: str, fields: Callable[[Any], dict], build: Callable[..., Any]) -> None:
    """Let factors.io save objects of ``cls`` (e.g. the core a SensorFactor of your own holds):
    ``fields(obj)`` -> dict of saveable values (numbers, arrays, gtsam geometry, registered
    objects), ``build(**fields)`` -> the object. ``tag`` names the type in the file."""
    if tag in _OBJECTS_BY_TAG and _OBJECTS_BY_TAG[tag] is not build:
        raise ValueError(f"tag: {tag!r} is already registered")
    _OBJECTS[cls] = (tag, fields, build)
    _OBJECTS_BY_TAG[tag] = build


def register_noise(cls: type) -> None:
    """Let factors.io save the gtsam models of a mixture noise class: ``cls(**obj.init_args())``
    rebuilds the object and its ``model()`` names its mEstimator.Custom ``model_name(obj)``
    (as the classes of factors.noise do)."""
    if not (hasattr(cls, "init_args") and hasattr(cls, "model")):
        raise TypeError(f"cls: {cls.__name__} needs init_args() and model()")
    if _MIXTURES.get(cls.__name__, cls) is not cls:
        raise ValueError(f"cls: another noise class named {cls.__name__!r} is already registered")
    _MIXTURES[cls.__name__] = cls


def _encode(x, arrays: _Arrays, where: str):
    """A JSON tree for x: plain JSON, or {"__array__": name}, {"__float__": "nan"|"inf"|"-inf"},
    {"__dict__": {...}}, {"__geometry__": tag, "v": ...}, {"__object__": tag, "fields": {...}}."""
    if x is None or isinstance(x, (bool, str)):
        return x
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        v = float(x)
        return v if math.isfinite(v) else {"__float__": repr(v)}
    if isinstance(x, np.ndarray):
        if x.dtype.kind not in "biuf":
            raise ValueError(f"{where}: cannot save an array of dtype {x.dtype}")
        return {"__array__": arrays.put(x)}
    if isinstance(x, (list, tuple)):
        return [_encode(v, arrays, where) for v in x]
    if isinstance(x, dict):
        return {"__dict__": {str(k): _encode(v, arrays, where) for k, v in x.items()}}
    t = type(x)
    if t in _GEOMETRY:
        tag, enc, _ = _GEOMETRY[t]
        return {"__geometry__": tag, "v": enc(x)}
    if t in _OBJECTS:
        tag, fields, _ = _OBJECTS[t]
        return {"__object__": tag, "fields": {k: _encode(v, arrays, f"{where}.{k}") for k, v in fields(x).items()}}
    if isinstance(x, _NM.Base):
        return {"__noise__": _encode_noise(x, arrays, where)}
    raise ValueError(f"{where}: cannot save an object of type {t.__module__}.{t.__qualname__}")


def _decode(j, arrays: _Arrays):
    if j is None or isinstance(j, (bool, int, float, str)):
        return j
    if isinstance(j, list):
        return [_decode(v, arrays) for v in j]
    if not isinstance(j, dict) or len(j) == 0:
        raise ValueError(f"unexpected JSON value {j!r:.80}")
    if "__array__" in j:
        return arrays.get(j["__array__"])
    if "__float__" in j:
        if j["__float__"] not in ("nan", "inf", "-inf"):
            raise ValueError(f"bad float {j['__float__']!r}")
        return float(j["__float__"])
    if "__dict__" in j:
        return {str(k): _decode(v, arrays) for k, v in _as_dict(j["__dict__"], "__dict__").items()}
    if "__geometry__" in j:
        tag = j["__geometry__"]
        if tag not in _GEOMETRY_BY_TAG:
            raise ValueError(f"unknown geometry type {tag!r}")
        return _GEOMETRY_BY_TAG[tag](j["v"])
    if "__object__" in j:
        tag = j["__object__"]
        if tag not in _OBJECTS_BY_TAG:
            raise ValueError(f"unknown object type {tag!r}")
        fields = {str(k): _decode(v, arrays) for k, v in _as_dict(j["fields"], "fields").items()}
        return _OBJECTS_BY_TAG[tag](**fields)
    if "__noise__" in j:
        return _decode_noise(j["__noise__"], arrays)
    raise ValueError(f"unexpected JSON object with keys {sorted(j)[:5]}")


def _as_dict(j, name: str) -> dict:
    if not isinstance(j, dict):
        raise ValueError(f"{name}: expected a JSON object, got {type(j).__name__}")
    return j


# ------------------------------------------------------------------------------ noise models
_ESTIMATORS = {c.__name__: c for c in (_ME.Huber, _ME.Cauchy, _ME.Tukey, _ME.GemanMcClure, _ME.Welsch,
                                       _ME.DCS, _ME.L2WithDeadZone, _ME.Fair, _ME.AsymmetricTukey,
                                       _ME.AsymmetricCauchy)}
_MIXTURES = {c.__name__: c for c in (_noise.GaussianUniform, _noise.ScaleMixture, _noise.MaxMixture,
                                     _noise.BeamRange)}
_PROBES = (0.0, 0.3, 1.0, 2.5, 7.0, -1.5)


def _same_estimator(a, b) -> bool:
    return all(a.loss(s) == b.loss(s) and a.weight(s) == b.weight(s) for s in _PROBES)


def _encode_estimator(est, where: str) -> dict:
    name = type(est).__name__
    if isinstance(est, _ME.Custom):
        text = str(est)
        i, k = text.find("Custom ("), text.rfind(")")
        label = text[i + 8:k] if i >= 0 and k > i else ""
        cls_name, _, args = label.partition(" ")
        if cls_name not in _MIXTURES or not args:
            raise ValueError(f"{where}: cannot save mEstimator.Custom {label!r}: only the models of "
                             f"factors.noise ({', '.join(_MIXTURES)}) and those given to "
                             f"factors.io.register_noise can be saved")
        return {"type": "mixture", "class": cls_name, "args": json.loads(args)}
    if name == "Null":
        return {"type": "Null"}
    if name not in _ESTIMATORS:
        raise ValueError(f"{where}: cannot save a robust estimator of type {name}")
    # gtsam exposes no accessor for the tuning constant; its own archive holds it at full
    # precision (tokens: class info, reweight scheme, k, ...). Checked by rebuilding below.
    tok = est.serialize().split("\n", 1)[1].split()
    out = {"type": name, "reweight": int(tok[3]), "k": float(tok[4])}
    if not _same_estimator(_decode_estimator(out), est):
        raise ValueError(f"{where}: cannot save this {name} estimator (its parameters could not be read back)")
    return out


def _decode_estimator(j):
    j = _as_dict(j, "estimator")
    t = j.get("type")
    if t == "mixture":
        cls = _MIXTURES.get(j.get("class"))
        if cls is None:
            raise ValueError(f"unknown mixture noise class {j.get('class')!r}")
        args = dict(_as_dict(j["args"], "args"))
        if cls is _noise.BeamRange:
            args["beam"] = _beam.BeamMixture(**_as_dict(args["beam"], "beam"))
        return cls(**args).model().robust()
    if t == "Null":
        return _ME.Null.Create()
    if t not in _ESTIMATORS:
        raise ValueError(f"unknown robust estimator type {t!r}")
    return _ESTIMATORS[t].Create(float(j["k"]), _ME.Base.ReweightScheme(int(j["reweight"])))


def _encode_noise(m, arrays: _Arrays, where: str) -> dict:
    if isinstance(m, _NM.Robust):
        return {"type": "Robust", "estimator": _encode_estimator(m.robust(), where),
                "base": _encode_noise(m.noise(), arrays, where)}
    if isinstance(m, _NM.Unit):
        return {"type": "Unit", "dim": int(m.dim())}
    if isinstance(m, _NM.Isotropic):
        return {"type": "Isotropic", "dim": int(m.dim()), "sigma": float(m.sigma())}
    if isinstance(m, _NM.Constrained):
        raise ValueError(f"{where}: cannot save a Constrained noise model")
    if isinstance(m, _NM.Diagonal):
        return {"type": "Diagonal", "sigmas": np.asarray(m.sigmas(), dtype=float).tolist()}
    if isinstance(m, _NM.Gaussian):
        return {"type": "Gaussian", "R": np.asarray(m.R(), dtype=float).tolist()}
    raise ValueError(f"{where}: cannot save a noise model of type {type(m).__name__}")


def _decode_noise(j, arrays: _Arrays):
    key = json.dumps(j, sort_keys=True)
    if key not in arrays.noise:
        arrays.noise[key] = _decode_noise_model(_as_dict(j, "noise"), arrays)
    return arrays.noise[key]


def _decode_noise_model(j: dict, arrays: _Arrays):
    t = j.get("type")
    if t == "Robust":
        return _NM.Robust.Create(_decode_estimator(j["estimator"]), _decode_noise(j["base"], arrays))
    if t == "Unit":
        return _NM.Unit.Create(int(j["dim"]))
    if t == "Isotropic":
        return _NM.Isotropic.Sigma(int(j["dim"]), float(j["sigma"]))
    if t == "Diagonal":
        return _NM.Diagonal.Sigmas(np.asarray(j["sigmas"], dtype=float))
    if t == "Gaussian":
        R = np.asarray(j["R"], dtype=float)
        if R.ndim != 2 or R.shape[0] != R.shape[1]:
            raise ValueError(f"Gaussian noise: R must be square, got shape {R.shape}")
        return _NM.Gaussian.SqrtInformation(R)
    raise ValueError(f"unknown noise model type {t!r}")


# ------------------------------------------------------------------------------ gtsam factors
def _sensor_translation(f, dim: int) -> np.ndarray:
    """The sensor translation t of a RangeFactorWithTransform (gtsam exposes no accessor; the
    range |l - x t| ignores the sensor's rotation): from ranges at x = identity to l = 0, e_i,
    |t|^2 = d_0^2 and t_i = (1 + d_0^2 - d_i^2) / 2."""
    kx, kl = f.keys()
    pose = gtsam.Pose2() if dim == 2 else gtsam.Pose3()
    z = f.measured()

    def d(l):
        v = gtsam.Values()
        v.insert(kx, pose)
        v.insert(kl, l)
        return float(f.unwhitenedError(v)[0]) + z

    d0 = d(np.zeros(dim))
    return np.array([(1.0 + d0 * d0 - d(np.eye(dim)[i]) ** 2) / 2.0 for i in range(dim)])


def _range_with_transform(f, dim):
    t = _sensor_translation(f, dim)
    T = gtsam.Pose2(float(t[0]), float(t[1]), 0.0) if dim == 2 else gtsam.Pose3(gtsam.Rot3(), t)
    return {"measured": float(f.measured()), "body_T_sensor": T}


# class -> (fields(factor) -> dict, build(keys, noise, **fields) -> factor)
_GTSAM_FACTORS: dict[type, tuple[Callable, Callable]] = {}
for _suffix in ("Pose2", "Pose3", "Point2", "Point3", "Rot2", "Rot3", "Double", "Vector"):
    for _kind, _field in (("PriorFactor", "prior"), ("BetweenFactor", "measured")):
        _cls = getattr(gtsam, _kind + _suffix)
        _GTSAM_FACTORS[_cls] = (
            (lambda fld: lambda f: {fld: getattr(f, fld)()})(_field),
            (lambda c: lambda keys, noise, **a: c(*keys, *a.values(), noise))(_cls))
for _cls in (gtsam.RangeFactor2D, gtsam.RangeFactor3D, gtsam.RangeFactorPose2, gtsam.RangeFactorPose3,
             gtsam.BearingFactor2D, gtsam.BearingFactor3D, gtsam.BearingFactorPose2):
    _GTSAM_FACTORS[_cls] = (lambda f: {"measured": f.measured()},
                            (lambda c: lambda keys, noise, measured: c(*keys, measured, noise))(_cls))
for _cls in (gtsam.BearingRangeFactor2D, gtsam.BearingRangeFactor3D, gtsam.BearingRangeFactorPose2,
             gtsam.BearingRangeFactorPose3):
    _GTSAM_FACTORS[_cls] = (lambda f: {"bearing": f.measured().bearing(), "range": f.measured().range()},
                            (lambda c: lambda keys, noise, bearing, range: c(*keys, bearing, range, noise))(_cls))
_GTSAM_FACTORS[gtsam.RangeFactorWithTransform2D] = (
    lambda f: _range_with_transform(f, 2),
    lambda keys, noise, measured, body_T_sensor: gtsam.RangeFactorWithTransform2D(*keys, measured, noise, body_T_sensor))
_GTSAM_FACTORS[gtsam.RangeFactorWithTransform3D] = (
    lambda f: _range_with_transform(f, 3),
    lambda keys, noise, measured, body_T_sensor: gtsam.RangeFactorWithTransform3D(*keys, measured, noise, body_T_sensor))
_GTSAM_BY_NAME = {c.__name__: (c, build) for c, (_, build) in _GTSAM_FACTORS.items()}


def _factor_record(f, arrays: _Arrays, i: int) -> dict:
    where = f"graph factor {i}"
    keys = [int(k) for k in f.keys()]
    s = spec(f)
    if s is not None:
        kind, args = s
        return {"type": "SensorFactor", "kind": kind, "keys": keys,
                "noise": _encode_noise(f.noiseModel(), arrays, where),
                "args": {k: _encode(v, arrays, f"{where} ({kind}).{k}") for k, v in args.items()}}
    t = type(f)
    if t not in _GTSAM_FACTORS:
        what = "a CustomFactor not built by factors/" if isinstance(f, gtsam.CustomFactor) else t.__name__
        raise ValueError(f"{where}: cannot save {what} (factors.io saves the factors of factors/ and "
                         f"gtsam's {', '.join(sorted(_GTSAM_BY_NAME))})")
    fields, _ = _GTSAM_FACTORS[t]
    return {"type": t.__name__, "keys": keys, "noise": _encode_noise(f.noiseModel(), arrays, where),
            "args": {k: _encode(v, arrays, f"{where}.{k}") for k, v in fields(f).items()}}


def _build_factor(r, arrays: _Arrays):
    r = _as_dict(r, "factor")
    keys = r["keys"]
    if not isinstance(keys, list) or not all(isinstance(k, int) and 0 <= k < 2 ** 64 for k in keys):
        raise ValueError(f"keys: expected a list of gtsam keys, got {keys!r:.80}")
    noise = _decode_noise(r["noise"], arrays)
    args = {str(k): _decode(v, arrays) for k, v in _as_dict(r["args"], "args").items()}
    t = r["type"]
    if t == "SensorFactor":
        kind = r["kind"]
        if kind not in BUILDERS:
            raise ValueError(f"unknown factor kind {kind!r}")
        return BUILDERS[kind](keys, noise, **args)
    if t not in _GTSAM_BY_NAME:
        raise ValueError(f"unknown factor type {t!r}")
    return _GTSAM_BY_NAME[t][1](keys, noise, **args)


# ------------------------------------------------------------------------------ values
_VALUE_TYPES = [("Pose2", "atPose2"), ("Pose3", "atPose3"), ("Rot2", "atRot2"), ("Rot3", "atRot3"),
                ("Unit3", "atUnit3"), ("Double", "atDouble"), ("Vector", "atVector"),
                ("Point3", "atPoint3"), ("Matrix", "atMatrix")]


def _value_record(values: gtsam.Values, key: int, arrays: _Arrays) -> dict:
    for tag, getter in _VALUE_TYPES:
        try:
            v = getattr(values, getter)(key)
        except RuntimeError:
            continue
        if tag in ("Vector", "Point3", "Matrix"):
            return {"key": key, "type": tag, "value": np.asarray(v, dtype=float).tolist()}
        return {"key": key, "type": tag, "value": _encode(v, arrays, f"values[{key}]")}
    raise ValueError(f"values: cannot save the value of key {gtsam.DefaultKeyFormatter(key)} "
                     f"(supported: {', '.join(t for t, _ in _VALUE_TYPES)})")


def _insert_value(values: gtsam.Values, r, arrays: _Arrays) -> None:
    r = _as_dict(r, "value")
    key, tag = r["key"], r["type"]
    if not isinstance(key, int) or not 0 <= key < 2 ** 64:
        raise ValueError(f"bad key {key!r:.40}")
    if tag == "Double":
        values.insert(key, float(r["value"]))
    elif tag in ("Vector", "Point3", "Matrix"):
        a = np.asarray(r["value"], dtype=float)
        if tag == "Point3":
            values.insertPoint3(key, a.reshape(3))
        else:
            values.insert(key, a)
    elif tag in _GEOMETRY_BY_TAG:
        v = _decode(r["value"], arrays)
        if type(v).__name__ != tag:
            raise ValueError(f"key {key}: type {tag} but the value is a {type(v).__name__}")
        values.insert(key, v)
    else:
        raise ValueError(f"key {key}: unknown value type {tag!r}")


# ------------------------------------------------------------------------------ front door
def _check_inputs(graph, values) -> None:
    if not isinstance(graph, gtsam.NonlinearFactorGraph):
        raise TypeError(f"graph: expected gtsam.NonlinearFactorGraph, got {type(graph).__name__}")
    if values is not None and not isinstance(values, gtsam.Values):
        raise TypeError(f"values: expected gtsam.Values or None, got {type(values).__name__}")


def _write(fh, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values | None) -> None:
    """Encode everything first (a factor that cannot be saved raises before a byte is written)."""
    arrays = _Arrays()
    factors = []
    for i in range(graph.size()):
        f = graph.at(i)
        factors.append(None if f is None else _factor_record(f, arrays, i))
    vals = None if values is None else [_value_record(values, int(k), arrays) for k in values.keys()]
    header = {"format": FORMAT, "version": VERSION, "factors": factors, "values": vals}
    text = json.dumps(header, allow_nan=False)
    np.savez_compressed(fh, graph=np.frombuffer(text.encode("utf-8"), dtype=np.uint8), **arrays.data)


def save_graph(path: str | os.PathLike, graph: gtsam.NonlinearFactorGraph,
               values: gtsam.Values | None = None) -> Path:
    """Write ``graph`` (and ``values``) to ``path`` (.npz; the suffix is added if missing).

    Raises ValueError naming the index and type of a factor (or the key of a value) that
    cannot be saved; nothing is written then. Returns the path written."""
    _check_inputs(graph, values)
    p = Path(path)
    if p.suffix != ".npz":
        p = p.with_name(p.name + ".npz")
    if p.is_dir():
        raise ValueError(f"path: {p} is a directory")
    if not p.parent.is_dir():
        raise ValueError(f"path: directory {p.parent} does not exist")
    buf = io.BytesIO()
    _write(buf, graph, values)
    tmp = p.with_name(p.name + ".part")
    tmp.write_bytes(buf.getvalue())
    os.replace(tmp, p)
    return p


def to_bytes(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values | None = None) -> bytes:
    """The bytes ``save_graph`` would write (to send a graph through a socket or a queue)."""
    _check_inputs(graph, values)
    buf = io.BytesIO()
    _write(buf, graph, values)
    return buf.getvalue()


def from_bytes(data: bytes, name: str = "<bytes>") -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values | None]:
    """Inverse of ``to_bytes``; errors name ``name`` as load_graph names its file."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise TypeError(f"data: expected bytes, got {type(data).__name__}")
    return _read(io.BytesIO(bytes(data)), name)


def load_graph(path: str | os.PathLike) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values | None]:
    """Read a file of ``save_graph``: (graph, values or None). A damaged, truncated, foreign or
    newer-version file raises ValueError naming the file and what is wrong. Never unpickles."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{p}: no such file" if not p.exists() else f"{p}: not a regular file")
    return _read(p, str(p))


def _read(source, p: str, built: list | None = None) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values | None]:
    """Parse and check one file; ``built`` (if given) receives the factor objects as built."""
    try:
        with np.load(source, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError) as e:
        raise ValueError(f"{p}: not a readable graph file (.npz): {e}") from None
    if "graph" not in data:
        raise ValueError(f"{p}: not a gtsam-sensor-models graph file (no 'graph' member)")
    try:
        header = json.loads(data.pop("graph").tobytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{p}: graph header is not valid JSON: {e}") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise ValueError(f"{p}: not a gtsam-sensor-models graph file (format "
                         f"{header.get('format') if isinstance(header, dict) else None!r})")
    version = header.get("version")
    if not isinstance(version, int) or version < 1:
        raise ValueError(f"{p}: bad format version {version!r}")
    if version > VERSION:
        raise ValueError(f"{p}: format version {version} is newer than this library reads "
                         f"(<= {VERSION}); update gtsam-sensor-models")
    arrays = _Arrays(data)
    graph = gtsam.NonlinearFactorGraph()
    recs = header.get("factors")
    if not isinstance(recs, list):
        raise ValueError(f"{p}: 'factors' must be a list")
    for i, r in enumerate(recs):
        if r is None:
            continue
        try:
            f = _build_factor(r, arrays)
            graph.add(f)
            if built is not None:
                built.append(f)
        except (ValueError, TypeError, KeyError, IndexError, AttributeError, RuntimeError) as e:
            what = r.get("kind", r.get("type")) if isinstance(r, dict) else None
            raise ValueError(f"{p}: factor {i} ({what}): {type(e).__name__}: {e}") from None
    values = None
    if header.get("values") is not None:
        if not isinstance(header["values"], list):
            raise ValueError(f"{p}: 'values' must be a list or null")
        values = gtsam.Values()
        for i, r in enumerate(header["values"]):
            try:
                _insert_value(values, r, arrays)
            except (ValueError, TypeError, KeyError, IndexError, AttributeError, RuntimeError) as e:
                raise ValueError(f"{p}: value {i}: {type(e).__name__}: {e}") from None
    return graph, values


# ------------------------------------------------------------------------------ printing
def _key(k: int) -> str:
    return gtsam.DefaultKeyFormatter(int(k))


def _short(x) -> str:
    if isinstance(x, float):
        return f"{x:.6g}"
    if isinstance(x, np.ndarray):
        return f"array{x.shape}" if x.size > 6 else np.array2string(x, precision=6, separator=", ")
    if isinstance(x, gtsam.Pose2):
        return f"Pose2({x.x():.6g}, {x.y():.6g}, {x.theta():.6g})"
    if isinstance(x, gtsam.Rot2):
        return f"Rot2({x.theta():.6g})"
    if isinstance(x, gtsam.Pose3):
        t = x.translation()
        return f"Pose3(t=[{t[0]:.4g}, {t[1]:.4g}, {t[2]:.4g}], rpy={np.round(x.rotation().rpy(), 4).tolist()})"
    if isinstance(x, gtsam.Rot3):
        return f"Rot3(rpy={np.round(x.rpy(), 6).tolist()})"
    if isinstance(x, _noise.BeamRange):
        return f"BeamRange(z={x.z:.6g}, z_star={x.z_star:.6g}, {x.beam!r})"
    if isinstance(x, gtsam.Unit3):
        return f"Unit3({np.round(x.point3(), 6).tolist()})"
    if isinstance(x, _NM.Base):
        return _noise_text(x)
    if hasattr(x, "describe"):
        return x.describe()
    return repr(x)


def _noise_text(m) -> str:
    try:
        j = _encode_noise(m, _Arrays(), "noise")
    except ValueError:
        return type(m).__name__
    def text(j):
        t = j["type"]
        if t == "Robust":
            e = j["estimator"]
            if e["type"] == "mixture":
                args = ", ".join(f"{k}={v}" for k, v in e["args"].items() if k != "beam")
                inner = f"{e['class']}({args})"
            else:
                inner = f"{e['type']}({e.get('k', '')})" if e["type"] != "Null" else "Null"
            return f"Robust({inner}, {text(j['base'])})"
        if t == "Unit":
            return f"Unit({j['dim']})"
        if t == "Isotropic":
            return f"Isotropic(dim={j['dim']}, sigma={j['sigma']:.6g})"
        if t == "Diagonal":
            return f"Diagonal(sigmas={[float(f'{s:.6g}') for s in j['sigmas']]})"
        return f"Gaussian(dim={len(j['R'])})"
    return text(j)


def describe(factor) -> str:
    """One line saying what a factor is: type (or factors/ kind), keys, arguments, noise model;
    for a NonlinearFactorGraph one such line per factor, numbered (gtsam's own print says only
    "CustomFactor on x0" for our factors).

    Works for every factor factors.io can save, also for a plain ``gtsam.CustomFactor`` taken
    back from a graph (``graph.at(i)``) whose Python wrapper is no longer the SensorFactor."""
    if isinstance(factor, gtsam.NonlinearFactorGraph):
        return "\n".join(f"{i}: {describe(factor.at(i))}" for i in range(factor.size())
                         if factor.at(i) is not None)
    keys = ", ".join(_key(k) for k in factor.keys())
    s = spec(factor)
    if s is not None:
        kind, args = s
        parts = [f"{k}={_short(v)}" for k, v in args.items() if v is not None]
        name = kind
    elif type(factor) in _GTSAM_FACTORS:
        parts = [f"{k}={_short(v)}" for k, v in _GTSAM_FACTORS[type(factor)][0](factor).items()]
        name = type(factor).__name__
    else:
        return f"{type(factor).__name__}({keys})"
    noise = factor.noiseModel()
    if not (s is not None and isinstance(noise, _NM.Unit)):
        parts.append(f"noise={_noise_text(noise)}")
    return f"{name}({keys}; {', '.join(parts)})"


def _factor_from_bytes(data: bytes):
    """Unpickling helper of factors.custom.SensorFactor (pickle / deepcopy go through to_bytes)."""
    built: list = []
    _read(io.BytesIO(bytes(data)), "<pickled SensorFactor>", built)
    return built[0]
