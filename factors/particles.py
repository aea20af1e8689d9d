"""Scan likelihoods p(z | x_i, m) for many poses at once: the correction step of a particle filter.

Monte Carlo localization (Thrun, Burgard & Fox, *Probabilistic Robotics* 2005, table 8.2, line 5)
weighs every particle x_i by the measurement model, w_i = p(z_t | x_i, m). Both batch scorers here
evaluate ONE scan at N poses (N = 10^3 .. 10^5) vectorised over poses and beams, in chunks of
about ``chunk`` beam evaluations so that the temporaries stay bounded:

- :class:`BeamModelBatch`: the beam model (table 6.1, ``factors.beam.BeamMixture``) with the
  expected ranges z* ray cast on the grid (``factors.raycast.expected_ranges``) or looked up in a
  precomputed :class:`factors.raycast.ExpectedRangeTable` over (x, y, theta) cells.
- :class:`LikelihoodFieldBatch`: the likelihood field (table 6.3, ``factors.fields.DistanceField``
  + ``EndPointModel``); max-range beams are skipped as in table 6.3, line 3.

Both return the tempered log-likelihood

    loglik(x_i) = alpha * sum_{k = 0, s, 2s, ...} log p(z_k | x_i, m)

over every ``subsample``-th beam (s), alpha in (0, 1] against the overconfidence of treating
neighbouring beams as independent (Thrun et al. sec. 6.3.4). The common interface (also that of
the sonar model) is ``loglik(poses (N, 3), ranges (K,), angles (K,)) -> (N,)``.
"""
from __future__ import annotations

import numpy as np

from factors.beam import BeamMixture
from factors.fields import DistanceField, EndPointModel, check_scan
from factors.raycast import ExpectedRangeTable, as_grid, expected_ranges
from factors.validate import as_finite, positive_scalar

_CHUNK = 1 << 18  # beam evaluations per block (N_chunk * beams)


def _check_poses(poses) -> np.ndarray:
    p = as_finite("poses", poses, ndim=2)
    if p.shape[1] != 3:
        raise ValueError(f"poses: expected (N, 3) rows of (x, y, theta), got shape {p.shape}")
    return p


def _check_tempering(subsample, alpha) -> tuple[int, float]:
    if int(subsample) != subsample or subsample < 1:
        raise ValueError(f"subsample: must be an integer >= 1, got {subsample!r}")
    a = float(alpha)
    if not (np.isfinite(a) and 0.0 < a <= 1.0):
        raise ValueError(f"alpha: tempering exponent must be in (0, 1], got {alpha!r}")
    return int(subsample), a


def _sensor_frame(poses: np.ndarray, sensor_offset) -> np.ndarray:
    """Poses of the sensor in the world: x (+) sensor_offset."""
    if sensor_offset is None:
        return poses
    xs, ys, ts = sensor_offset
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    return np.stack([poses[:, 0] + c * xs - s * ys, poses[:, 1] + s * xs + c * ys,
                     poses[:, 2] + ts], axis=1)


def _offset(sensor_offset) -> tuple[float, float, float] | None:
    if sensor_offset is None:
        return None
    o = as_finite("sensor_offset", sensor_offset, ndim=1)
    if o.shape != (3,):
        raise ValueError(f"sensor_offset: expected (x_s, y_s, theta_s), got shape {o.shape}")
    return float(o[0]), float(o[1]), float(o[2])


class BeamModelBatch:
    """Beam-model scan log-likelihood (Thrun et al. table 6.1) at N poses.

    ``grid``: anything :func:`factors.raycast.as_grid` accepts (ray casting per call), or pass
    ``table`` (an :class:`ExpectedRangeTable`, nearest cell and theta bin) instead. Readings must
    lie in [0, model.range_max] (clip them to it first: beyond it they are max-range readings).
    """

    def __init__(self, model: BeamMixture, grid=None, *, table: ExpectedRangeTable | None = None,
                 subsample: int = 1, alpha: float = 1.0, sensor_offset=None,
                 chunk: int = _CHUNK) -> None:
        if not isinstance(model, BeamMixture):
            raise ValueError(f"model: expected a factors.beam.BeamMixture, got {type(model).__name__}")
        if (grid is None) == (table is None):
            raise ValueError("grid / table: give exactly one of them")
        self.model = model
        self.grid = None if grid is None else as_grid(grid)
        self.table = table
        if table is not None and abs(table.range_max - model.range_max) > 1e-9:
            raise ValueError(f"table: range_max={table.range_max} differs from the model's "
                             f"range_max={model.range_max}")
        self.subsample, self.alpha = _check_tempering(subsample, alpha)
        self.sensor_offset = _offset(sensor_offset)
        self.chunk = int(positive_scalar("chunk", chunk))

    def expected_ranges(self, poses: np.ndarray, angles: np.ndarray) -> np.ndarray:
        """z* (N, K) of the beams at ``angles`` (sensor frame) from robot poses (N, 3)."""
        if self.table is not None:
            return self.table.expected_ranges(poses, angles, sensor_offset=self.sensor_offset)
        return expected_ranges(self.grid, poses, angles, self.model.range_max,
                               sensor_offset=self.sensor_offset)

    def loglik(self, poses, ranges, angles) -> np.ndarray:
        """alpha * sum_k log p(z_k | z*_k(x_i)) for every pose, shape (N,)."""
        P = _check_poses(poses)
        r, a = check_scan(ranges, angles)
        if (r > self.model.range_max).any():
            i = int(np.flatnonzero(r > self.model.range_max)[0])
            raise ValueError(f"ranges: value {r[i]} at index {i} exceeds range_max={self.model.range_max}")
        r, a = r[::self.subsample], a[::self.subsample]
        out = np.empty(P.shape[0])
        step = max(1, self.chunk // r.size)
        for lo in range(0, P.shape[0], step):
            z_exp = self.expected_ranges(P[lo:lo + step], a)
            out[lo:lo + step] = self.model.logpdf(r[None, :], z_exp).sum(axis=1)
        return self.alpha * out


class LikelihoodFieldBatch:
    """Likelihood-field scan log-likelihood (Thrun et al. table 6.3) at N poses.

    End point of beam k from pose x_i: T(x_i) (sensor_offset (+) (z_k cos a_k, z_k sin a_k)); its
    distance d to the nearest obstacle is the bilinear interpolation of ``field`` (as
    ``DistanceField.interpolate``), scored by ``model`` (``EndPointModel``). Beams with
    z >= model.range_max or z <= ``min_range`` are skipped.
    """

    def __init__(self, field: DistanceField, model: EndPointModel, *, subsample: int = 1,
                 alpha: float = 1.0, sensor_offset=None, min_range: float = 0.0,
                 chunk: int = _CHUNK) -> None:
        if not isinstance(field, DistanceField):
            raise ValueError(f"field: expected a factors.fields.DistanceField, got {type(field).__name__}")
        if not isinstance(model, EndPointModel):
            raise ValueError(f"model: expected a factors.fields.EndPointModel, got {type(model).__name__}")
        if model.max_dist > field.max_dist + 1e-12:
            raise ValueError(f"model.max_dist={model.max_dist} exceeds field.max_dist={field.max_dist}")
        self.field = field
        self.model = model
        self.subsample, self.alpha = _check_tempering(subsample, alpha)
        self.sensor_offset = _offset(sensor_offset)
        self.min_range = float(min_range)
        self.chunk = int(positive_scalar("chunk", chunk))
        m = model
        s = m.sigma_hit
        with np.errstate(divide="ignore"):
            self._lw_hit = np.log(m.z_hit) + m._hit_const
            self._lw_rand = np.log(m.z_rand) + m._rand_log
        self._half_inv_var = 0.5 / (s * s)
        self._padded = np.pad(field.distance, 1, mode="edge").ravel()
        # log(z_hit p_hit(d) + z_rand p_rand) = log(A exp(-d^2 / 2 sigma^2) + B)
        self._A = float(np.exp(self._lw_hit)) if np.isfinite(self._lw_hit) else 0.0
        self._B = float(np.exp(self._lw_rand)) if np.isfinite(self._lw_rand) else 0.0

    def endpoints_local(self, ranges, angles) -> np.ndarray:
        """Used end points in the robot frame, shape (2, M)."""
        r, a = check_scan(ranges, angles)
        r, a = r[::self.subsample], a[::self.subsample]
        used = (r < self.model.range_max) & (r > self.min_range)
        r, a = r[used], a[used]
        xs, ys, ts = self.sensor_offset or (0.0, 0.0, 0.0)
        return np.stack([xs + r * np.cos(a + ts), ys + r * np.sin(a + ts)])

    def distances(self, poses, local: np.ndarray) -> np.ndarray:
        """Field distance (N, M) of robot-frame points ``local`` (2, M) seen from every pose:
        the bilinear interpolation of ``DistanceField.interpolate`` (edge cells replicated,
        ``max_dist`` outside the grid), from the four surrounding cell centres."""
        P = _check_poses(poses)
        F = self.field
        inv = F._inv_res
        h, w = F.shape
        M = local.shape[1]
        out = np.empty((P.shape[0], M))
        if M == 0:
            return out
        pad = self._padded
        S = w + 2
        lx, ly = local[0] * inv, local[1] * inv
        step = max(1, self.chunk // M)
        for lo in range(0, P.shape[0], step):
            p = P[lo:lo + step]
            c, s = np.cos(p[:, 2:3]), np.sin(p[:, 2:3])
            # padded-grid coordinates (cell centres at integers), as DistanceField.interpolate
            u = (p[:, 0:1] - F.origin[0]) * inv + 0.5 + (c * lx - s * ly)
            v = (p[:, 1:2] - F.origin[1]) * inv + 0.5 + (s * lx + c * ly)
            inside = (u >= 0.5) & (u < w + 0.5) & (v >= 0.5) & (v < h + 0.5)
            j0 = np.floor(u)
            i0 = np.floor(v)
            u -= j0
            v -= i0
            base = np.where(inside, i0 * S + j0, 0).astype(np.intp)
            a = pad.take(base)
            b = pad.take(base + 1)
            cc = pad.take(base + S)
            d = pad.take(base + S + 1)
            val = a + (b - a) * u + (cc - a) * v + (a - b - cc + d) * (u * v)
            out[lo:lo + step] = np.where(inside, val, F.max_dist)
        return out

    def loglik(self, poses, ranges, angles) -> np.ndarray:
        """alpha * sum_k log p(z_k | x_i, m) over the used beams, shape (N,)."""
        P = _check_poses(poses)
        local = self.endpoints_local(ranges, angles)
        if local.shape[1] == 0:
            return np.zeros(P.shape[0])
        out = np.empty(P.shape[0])
        step = max(1, self.chunk // local.shape[1])
        for lo in range(0, P.shape[0], step):
            d = self.distances(P[lo:lo + step], local)
            d *= d
            d *= -self._half_inv_var
            np.exp(d, out=d)
            d *= self._A
            d += self._B
            np.log(d, out=d)
            out[lo:lo + step] = d.sum(axis=1)
        return self.alpha * out


__all__ = ["BeamModelBatch", "LikelihoodFieldBatch"]
