"""Range, bearing and range-bearing landmark factors, 2D (Pose2/Point2) and 3D (Pose3/Point3).

API
---
``range_factor_2d(pose_key, point_key, measured, noise, body_T_sensor=None)``
``bearing_factor_2d(pose_key, point_key, measured, noise, body_T_sensor=None)``
``bearing_range_factor_2d(pose_key, point_key, bearing, range, noise, body_T_sensor=None)``
``range_factor_3d``, ``bearing_factor_3d`` (bearing: gtsam.Unit3 or a 3-vector direction),
``bearing_range_factor_3d`` — same arguments, Pose3 / Point3 / Unit3.
``azimuth_elevation_range_factor_3d(pose_key, point_key, azimuth, elevation, range, noise,
    body_T_sensor=None)``: the 3D reading of factors.detection.Detection3D (error
    [wrap(az - az_m), el - el_m, r - r_m]; with Diagonal(s_az, s_el, s_r) exp(-error) is that
    density up to a constant); a CustomFactor.
``beam_range_factor_2d(pose_key, point_key, beam_range, body_T_sensor=None)`` and ``..._3d``:
    the exact beam-mixture range factor (factors.noise.BeamRange), whose error is
    -log p(z | z*) + const for every z* (short readings' asymmetry included).
``noise`` is any gtsam noise model or one of factors.noise (GaussianUniform, ScaleMixture,
MaxMixture, BeamRange: anything with ``.model()``). Measured bearings are radians (or Rot2).

Which factor you get
--------------------
Without ``body_T_sensor`` these are gtsam's own C++ expression factors (RangeFactor2D/3D,
BearingFactor2D/3D, BearingRangeFactor2D/3D) carrying our noise model: C++ speed. A range
factor with ``body_T_sensor`` is gtsam's RangeFactorWithTransform2D/3D. Bearing and
bearing-range with ``body_T_sensor`` (no gtsam class exists) and the beam factors are
``gtsam.CustomFactor``s with analytic Jacobians (chain rule over Pose.compose, Pose.bearing,
Pose.range and Unit3.localCoordinates, all from gtsam): optimise graphs holding them with
slam.optimize (its Python-driven loop avoids the CustomFactor Values-copy trap).

Error conventions are gtsam's: bearing error = wrap(predicted - measured) (Rot2 Local), range
error = predicted - measured, bearing-range = [bearing, range]; with a Gaussian noise model the
error is 0.5 |whitened|^2 = -log of factors.detection.Detection2D's density + const (table 6.4).
"""
from __future__ import annotations

import math

import gtsam
import numpy as np

from factors.custom import SensorFactor, register


__all__ = ["as_noise_model", "range_factor_2d", "bearing_factor_2d", "bearing_range_factor_2d",
           "range_factor_3d", "bearing_factor_3d", "bearing_range_factor_3d",
           "azimuth_elevation_range_factor_3d",
           "beam_range_factor_2d", "beam_range_factor_3d"]


def as_noise_model(noise, dim: int, name: str = "noise") -> gtsam.noiseModel.Base:
    """A gtsam noise model of dimension ``dim`` from a gtsam model or one of factors.noise."""
    if isinstance(noise, gtsam.noiseModel.Base):
        m = noise
    elif hasattr(noise, "model") and callable(noise.model):
        m = noise.model()
    else:
        raise TypeError(f"{name}: expected a gtsam noise model or a factors.noise model, "
                        f"got {type(noise).__name__}")
    if m.dim() != dim:
        raise ValueError(f"{name}: noise model has dimension {m.dim()}, this factor needs {dim}")
    return m


def _check_key(name: str, k) -> int:
    if not isinstance(k, (int, np.integer)) or k < 0:
        raise TypeError(f"{name}: expected a gtsam key (int >= 0), got {k!r}")
    return int(k)


def _range_value(name: str, r) -> float:
    v = float(r)
    if not math.isfinite(v) or v < 0:
        raise ValueError(f"{name}: range must be a finite number >= 0, got {r!r}")
    return v


def _rot2(name: str, b) -> gtsam.Rot2:
    if isinstance(b, gtsam.Rot2):
        return b
    v = float(b)
    if not math.isfinite(v):
        raise ValueError(f"{name}: bearing must be finite, got {b!r}")
    return gtsam.Rot2(v)


def _unit3(name: str, b) -> gtsam.Unit3:
    if isinstance(b, gtsam.Unit3):
        return b
    v = np.asarray(b, dtype=float)
    if v.shape != (3,) or not np.all(np.isfinite(v)) or np.linalg.norm(v) == 0:
        raise ValueError(f"{name}: bearing must be a gtsam.Unit3 or a finite non-zero 3-vector, got {b!r}")
    return gtsam.Unit3(v)


def _pose(name: str, T, cls):
    if T is None:
        return None
    if not isinstance(T, cls):
        raise TypeError(f"{name}: expected gtsam.{cls.__name__}, got {type(T).__name__}")
    M = T.matrix()
    if not np.isfinite(M).all():
        raise ValueError(f"{name}: not finite ({np.round(M, 6).tolist()})")
    return T


# ------------------------------------------------------------------------------------------
# CustomFactor plumbing (analytic Jacobians; shapes checked: a wrong shape segfaults gtsam)
# ------------------------------------------------------------------------------------------
def _sensor_2d(values, pose_key, T):
    X = values.atPose2(pose_key)
    if T is None:
        return X, None
    Hc = np.zeros((3, 3), order="F")
    return X.compose(T, Hc, None), Hc


def _sensor_3d(values, pose_key, T):
    X = values.atPose3(pose_key)
    if T is None:
        return X, None
    Hc = np.zeros((6, 6), order="F")
    return X.compose(T, Hc, None), Hc


def _chain(Hs: np.ndarray, Hc) -> np.ndarray:
    return Hs if Hc is None else Hs @ Hc


def _set_jacobians(H, J_pose: np.ndarray, J_point: np.ndarray, rows: int, pdim: int, ldim: int) -> None:
    if J_pose.shape != (rows, pdim) or J_point.shape != (rows, ldim):
        raise RuntimeError(f"internal: Jacobian shapes {J_pose.shape}, {J_point.shape} != "
                           f"({rows}, {pdim}), ({rows}, {ldim})")
    H[0] = J_pose
    H[1] = J_point


def _bearing_2d_error(meas: gtsam.Rot2, T):
    def f(this, values, H):
        kx, kl = this.keys()
        S, Hc = _sensor_2d(values, kx, T)
        l = values.atPoint2(kl)
        Hs = np.zeros((1, 3), order="F")
        Hl = np.zeros((1, 2), order="F")
        b = S.bearing(l, Hs, Hl)
        e = np.array([meas.between(b).theta()])
        if H is not None:
            _set_jacobians(H, _chain(Hs, Hc), Hl, 1, 3, 2)
        return e
    return f


def _bearing_range_2d_error(meas_b: gtsam.Rot2, meas_r: float, T):
    def f(this, values, H):
        kx, kl = this.keys()
        S, Hc = _sensor_2d(values, kx, T)
        l = values.atPoint2(kl)
        Hbs = np.zeros((1, 3), order="F")
        Hbl = np.zeros((1, 2), order="F")
        Hrs = np.zeros((1, 3), order="F")
        Hrl = np.zeros((1, 2), order="F")
        b = S.bearing(l, Hbs, Hbl)
        r = S.range(l, Hrs, Hrl)
        e = np.array([meas_b.between(b).theta(), r - meas_r])
        if H is not None:
            _set_jacobians(H, _chain(np.vstack([Hbs, Hrs]), Hc), np.vstack([Hbl, Hrl]), 2, 3, 2)
        return e
    return f


def _bearing_3d_terms(S, l, meas: gtsam.Unit3):
    Hs = np.zeros((2, 6), order="F")
    Hl = np.zeros((2, 3), order="F")
    u = S.bearing(l, Hs, Hl)
    Hu = np.zeros((2, 2), order="F")
    e = meas.localCoordinates(u, None, Hu)
    return np.asarray(e).ravel(), Hu @ Hs, Hu @ Hl


def _bearing_3d_error(meas: gtsam.Unit3, T):
    def f(this, values, H):
        kx, kl = this.keys()
        S, Hc = _sensor_3d(values, kx, T)
        l = values.atPoint3(kl)
        e, Js, Jl = _bearing_3d_terms(S, l, meas)
        if H is not None:
            _set_jacobians(H, _chain(Js, Hc), Jl, 2, 6, 3)
        return e
    return f


def _bearing_range_3d_error(meas_b: gtsam.Unit3, meas_r: float, T):
    def f(this, values, H):
        kx, kl = this.keys()
        S, Hc = _sensor_3d(values, kx, T)
        l = values.atPoint3(kl)
        e, Js, Jl = _bearing_3d_terms(S, l, meas_b)
        Hrs = np.zeros((1, 6), order="F")
        Hrl = np.zeros((1, 3), order="F")
        r = S.range(l, Hrs, Hrl)
        if H is not None:
            _set_jacobians(H, _chain(np.vstack([Js, Hrs]), Hc), np.vstack([Jl, Hrl]), 3, 6, 3)
        return np.append(e, r - meas_r)
    return f


def _azelr_error(az_m: float, el_m: float, r_m: float, T):
    def f(this, values, H):
        kx, kl = this.keys()
        S, Hc = _sensor_3d(values, kx, T)
        l = values.atPoint3(kl)
        Hs = np.zeros((3, 6), order="F")
        Hl = np.zeros((3, 3), order="F")
        q = S.transformTo(l, Hs, Hl)
        x, y, z = float(q[0]), float(q[1]), float(q[2])
        rho2 = x * x + y * y
        rho = math.sqrt(rho2)
        r2 = rho2 + z * z
        r = math.sqrt(r2)
        if rho < 1e-12:
            raise ValueError("azimuth_elevation_range_factor_3d: landmark on the sensor's z axis "
                             "(azimuth undefined)")
        e = np.array([math.pi - (math.pi - (math.atan2(y, x) - az_m)) % (2 * math.pi),
                      math.atan2(z, rho) - el_m, r - r_m])
        if H is not None:
            D = np.array([[-y / rho2, x / rho2, 0.0],
                          [-x * z / (r2 * rho), -y * z / (r2 * rho), rho / r2],
                          [x / r, y / r, z / r]])
            _set_jacobians(H, _chain(D @ Hs, Hc), D @ Hl, 3, 6, 3)
        return e
    return f


def _beam_error(beam_range, T, three_d: bool):
    pdim, ldim = (6, 3) if three_d else (3, 2)

    def f(this, values, H):
        kx, kl = this.keys()
        if three_d:
            S, Hc = _sensor_3d(values, kx, T)
            l = values.atPoint3(kl)
        else:
            S, Hc = _sensor_2d(values, kx, T)
            l = values.atPoint2(kl)
        Hs = np.zeros((1, pdim), order="F")
        Hl = np.zeros((1, ldim), order="F")
        r = S.range(l, Hs, Hl)
        e, de = beam_range.whiten(r)
        if H is not None:
            _set_jacobians(H, de * _chain(Hs, Hc), de * Hl, 1, pdim, ldim)
        return np.array([e])
    return f


def _landmark_factor(kind: str, pose_key, point_key, noise, dim: int, body_T_sensor, pose_cls,
                     measured: dict, native=None, native_with_transform=None, error=None):
    """The one construction of every factor of this module: keys and noise checked, then gtsam's
    own C++ factor (``native``; ``native_with_transform`` with a body_T_sensor) where one exists,
    otherwise a SensorFactor whose callback ``error(*measured, T)`` is built here."""
    kx, kl = _check_key("pose_key", pose_key), _check_key("point_key", point_key)
    m = as_noise_model(noise, dim)
    T = _pose("body_T_sensor", body_T_sensor, pose_cls)
    if T is None and native is not None:
        return native(kx, kl, *measured.values(), m)
    if T is not None and native_with_transform is not None:
        return native_with_transform(kx, kl, *measured.values(), m, T)
    return SensorFactor(m, [kx, kl], kind, {**measured, "body_T_sensor": T}, error(*measured.values(), T))


_UNIT1 = gtsam.noiseModel.Unit.Create(1)   # the beam factors whiten themselves


def _beam_range(beam_range):
    from factors.noise import BeamRange
    if not isinstance(beam_range, BeamRange):
        raise TypeError(f"beam_range: expected factors.noise.BeamRange, got {type(beam_range).__name__}")
    return beam_range


# ------------------------------------------------------------------------------------------
# 2D
# ------------------------------------------------------------------------------------------
def range_factor_2d(pose_key, point_key, measured, noise, body_T_sensor: gtsam.Pose2 | None = None):
    """Range from a Pose2 (or its sensor at body_T_sensor) to a Point2: error = |l - t| - z."""
    return _landmark_factor("range_factor_2d", pose_key, point_key, noise, 1, body_T_sensor, gtsam.Pose2,
                            {"measured": _range_value("measured", measured)},
                            gtsam.RangeFactor2D, gtsam.RangeFactorWithTransform2D)


def bearing_factor_2d(pose_key, point_key, measured, noise, body_T_sensor: gtsam.Pose2 | None = None):
    """Bearing (radians or Rot2) from a Pose2 to a Point2: error = wrap(predicted - measured)."""
    return _landmark_factor("bearing_factor_2d", pose_key, point_key, noise, 1, body_T_sensor, gtsam.Pose2,
                            {"measured": _rot2("measured", measured)},
                            gtsam.BearingFactor2D, error=_bearing_2d_error)


def bearing_range_factor_2d(pose_key, point_key, bearing, range, noise,
                            body_T_sensor: gtsam.Pose2 | None = None):
    """Bearing and range (Thrun et al. table 6.4 measurement) from a Pose2 to a Point2."""
    return _landmark_factor("bearing_range_factor_2d", pose_key, point_key, noise, 2, body_T_sensor,
                            gtsam.Pose2, {"bearing": _rot2("bearing", bearing),
                                          "range": _range_value("range", range)},
                            gtsam.BearingRangeFactor2D, error=_bearing_range_2d_error)


def beam_range_factor_2d(pose_key, point_key, beam_range, body_T_sensor: gtsam.Pose2 | None = None):
    """Exact beam-mixture range factor (factors.noise.BeamRange): 0.5 e^2 = -log p(z | z*) + c."""
    return _landmark_factor("beam_range_factor_2d", pose_key, point_key, _UNIT1, 1, body_T_sensor, gtsam.Pose2,
                            {"beam_range": _beam_range(beam_range)},
                            error=lambda b, T: _beam_error(b, T, False))


# ------------------------------------------------------------------------------------------
# 3D
# ------------------------------------------------------------------------------------------
def range_factor_3d(pose_key, point_key, measured, noise, body_T_sensor: gtsam.Pose3 | None = None):
    """Range from a Pose3 (or its sensor at body_T_sensor) to a Point3."""
    return _landmark_factor("range_factor_3d", pose_key, point_key, noise, 1, body_T_sensor, gtsam.Pose3,
                            {"measured": _range_value("measured", measured)},
                            gtsam.RangeFactor3D, gtsam.RangeFactorWithTransform3D)


def bearing_factor_3d(pose_key, point_key, measured, noise, body_T_sensor: gtsam.Pose3 | None = None):
    """Bearing (Unit3 or a direction 3-vector, sensor frame) from a Pose3 to a Point3;
    error = Unit3 localCoordinates(measured, predicted) (2-D)."""
    return _landmark_factor("bearing_factor_3d", pose_key, point_key, noise, 2, body_T_sensor, gtsam.Pose3,
                            {"measured": _unit3("measured", measured)},
                            gtsam.BearingFactor3D, error=_bearing_3d_error)


def bearing_range_factor_3d(pose_key, point_key, bearing, range, noise,
                            body_T_sensor: gtsam.Pose3 | None = None):
    """Bearing (Unit3) and range from a Pose3 to a Point3; error = [Unit3 local (2), range]."""
    return _landmark_factor("bearing_range_factor_3d", pose_key, point_key, noise, 3, body_T_sensor,
                            gtsam.Pose3, {"bearing": _unit3("bearing", bearing),
                                          "range": _range_value("range", range)},
                            gtsam.BearingRangeFactor3D, error=_bearing_range_3d_error)


def azimuth_elevation_range_factor_3d(pose_key, point_key, azimuth, elevation, range, noise,
                                      body_T_sensor: gtsam.Pose3 | None = None):
    """(azimuth, elevation, range) of a Point3 in the (sensor) frame of a Pose3, the measurement of
    factors.detection.Detection3D; error [wrap(az - az_m), el - el_m, r - r_m] (CustomFactor)."""
    az = float(azimuth)
    el = float(elevation)
    if not math.isfinite(az):
        raise ValueError(f"azimuth: must be finite, got {azimuth!r}")
    if not math.isfinite(el) or abs(el) > math.pi / 2:
        raise ValueError(f"elevation: must be in [-pi/2, pi/2], got {elevation!r}")
    return _landmark_factor("azimuth_elevation_range_factor_3d", pose_key, point_key, noise, 3,
                            body_T_sensor, gtsam.Pose3,
                            {"azimuth": az, "elevation": el, "range": _range_value("range", range)},
                            error=_azelr_error)


def beam_range_factor_3d(pose_key, point_key, beam_range, body_T_sensor: gtsam.Pose3 | None = None):
    """Exact beam-mixture range factor, Pose3 / Point3."""
    return _landmark_factor("beam_range_factor_3d", pose_key, point_key, _UNIT1, 1, body_T_sensor, gtsam.Pose3,
                            {"beam_range": _beam_range(beam_range)},
                            error=lambda b, T: _beam_error(b, T, True))


# ------------------------------------------------------------------------------------------
# builders: rebuild a SensorFactor of this module from (keys, noise model, args) (factors.io)
# ------------------------------------------------------------------------------------------
def _builder(ctor, with_noise: bool = True):
    def build(keys, noise_model, **args):
        return ctor(*keys, noise=noise_model, **args) if with_noise else ctor(*keys, **args)
    return build


for _ctor in (bearing_factor_2d, bearing_range_factor_2d, bearing_factor_3d, bearing_range_factor_3d,
              azimuth_elevation_range_factor_3d):
    register(_ctor.__name__, _builder(_ctor))
for _ctor in (beam_range_factor_2d, beam_range_factor_3d):
    register(_ctor.__name__, _builder(_ctor, with_noise=False))
