"""Sonar: the beam model per incidence angle, and a ring of sonars scored at many poses at once.

Thrun, Burgard & Fox, *Probabilistic Robotics* (2005), sec. 6.3: a sonar measures the nearest
obstacle inside its cone (``factors.raycast.cast_cones``), and its error characteristics depend
on the angle at which the beam meets the surface (specular reflection: at grazing incidence the
echo is often lost, a max-range reading). The lectures: learn one set of intrinsic parameters
per incidence-angle group. So

    p(z | z*, phi) = p_beam(z | z*; Theta_g(phi)),   g(phi) = the bin of ``edges`` holding phi  (6.12)

one ``factors.beam.BeamMixture`` (z_hit, z_short, z_max, z_rand, sigma_hit, lambda_short) per
group, fitted by EM (table 6.2) per group. A cone that meets nothing within range has no
incidence angle (NaN): it belongs to the last (most grazing) group.

- :class:`IncidenceBeamModel` — pdf / logpdf / cdf / rvs / fit.
- :class:`SonarRingModel` — log p(z | x_i, m) for one sweep of the ring at N poses
  (tempering alpha and subsampling as in ``factors.beam.scan_loglik``), the interface a
  particle filter calls: ``loglik(poses (N, 3), ranges (K,), angles (K,)) -> (N,)``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from factors.beam import BeamFit, BeamMixture
from factors.raycast import as_grid, cast_cones
from factors.validate import as_finite, positive_scalar, same_length


def _check_edges(edges) -> np.ndarray:
    e = as_finite("edges", edges, ndim=1)
    if e.size < 2 or not (np.diff(e) > 0).all():
        raise ValueError(f"edges: expected >= 2 increasing bin edges (radians), got {e}")
    if e[0] != 0.0 or abs(e[-1] - np.pi / 2) > 1e-12:
        raise ValueError(f"edges: must run from 0 to pi/2 (incidence angles), got {e[0]}..{e[-1]}")
    return e


def incidence_groups(incidence, edges) -> np.ndarray:
    """Group index g(phi) in 0..G-1 of each incidence angle (bins [e_g, e_{g+1}), the last one
    closed); NaN (no surface within range) -> the last group G-1."""
    e = _check_edges(edges)
    phi = np.asarray(incidence, dtype=float)
    bad = np.isinf(phi) | (phi < 0) | (phi > np.pi / 2 + 1e-12)
    if bad.any():
        i = int(np.flatnonzero(bad.ravel())[0])
        raise ValueError(f"incidence: value {phi.ravel()[i]} at index {i} outside [0, pi/2] (or NaN)")
    g = np.digitize(phi, e[1:-1])
    return np.where(np.isnan(phi), e.size - 2, g)


@dataclass(frozen=True)
class IncidenceBeamModel:
    """p(z | z*, phi): one beam mixture per incidence group (see module docstring).

    ``edges`` (G + 1,) radians from 0 to pi/2; ``models`` G BeamMixtures sharing range_max."""

    edges: tuple
    models: tuple

    def __post_init__(self) -> None:
        e = _check_edges(self.edges)
        object.__setattr__(self, "edges", tuple(float(v) for v in e))
        models = tuple(self.models)
        object.__setattr__(self, "models", models)
        if len(models) != e.size - 1:
            raise ValueError(f"models: expected {e.size - 1} (one per incidence bin), got {len(models)}")
        if not all(isinstance(m, BeamMixture) for m in models):
            raise ValueError("models: expected factors.beam.BeamMixture instances")
        R = {m.range_max for m in models}
        if len(R) != 1:
            raise ValueError(f"models: all groups must share range_max, got {sorted(R)}")

    @property
    def range_max(self) -> float:
        """Maximum range z_max shared by every group's beam model."""
        return self.models[0].range_max

    @property
    def n_groups(self) -> int:
        """Number of incidence groups (one BeamMixture each)."""
        return len(self.models)

    def group(self, incidence) -> np.ndarray:
        """:func:`incidence_groups` with this model's edges."""
        return incidence_groups(incidence, self.edges)

    def _per_group(self, fn, z, z_exp, incidence) -> np.ndarray:
        z = as_finite("z", z, nonnegative=True)
        c = as_finite("z_exp", z_exp, nonnegative=True)
        try:
            z, c, phi = np.broadcast_arrays(z, c, np.asarray(incidence, dtype=float))
        except ValueError:
            raise ValueError(f"z, z_exp, incidence: shapes {np.shape(z)}, {np.shape(z_exp)}, "
                             f"{np.shape(incidence)} do not broadcast") from None
        g = self.group(phi)
        out = np.empty(z.shape)
        for k, m in enumerate(self.models):  # a handful of groups, each vectorised
            sel = g == k
            if sel.any():
                out[sel] = fn(m, z[sel], c[sel])
        return out

    def logpdf(self, z, z_exp, incidence) -> np.ndarray:
        """log p(z | z*, phi) = log p_beam(z | z*; Theta_g(phi)) (eq. 6.12 per group)."""
        return self._per_group(BeamMixture.logpdf, z, z_exp, incidence)

    def pdf(self, z, z_exp, incidence) -> np.ndarray:
        """p(z | z_exp, incidence) = exp(logpdf)."""
        return np.exp(self.logpdf(z, z_exp, incidence))

    def cdf(self, z, z_exp, incidence) -> np.ndarray:
        """P(Z <= z | z_exp, incidence), by the beam model of each reading's incidence group."""
        return self._per_group(BeamMixture.cdf, z, z_exp, incidence)

    def rvs(self, z_exp, incidence, random_state=None) -> np.ndarray:
        """Readings z ~ p(z | z*, phi), one per element of the broadcast (z_exp, incidence)."""
        c = as_finite("z_exp", z_exp, nonnegative=True)
        try:
            c, phi = np.broadcast_arrays(c, np.asarray(incidence, dtype=float))
        except ValueError:
            raise ValueError(f"z_exp, incidence: shapes {np.shape(z_exp)}, {np.shape(incidence)} "
                             "do not broadcast") from None
        rng = np.random.default_rng(random_state)
        g = self.group(phi)
        out = np.empty(c.shape)
        for k, m in enumerate(self.models):
            sel = g == k
            if sel.any():
                out[sel] = m.rvs(c[sel], random_state=rng)
        return out

    def params(self) -> dict:
        """JSON-ready: the edges (degrees) and each group's parameters."""
        return {"edges_deg": [float(np.degrees(e)) for e in self.edges],
                "groups": [m.params() for m in self.models]}

    @classmethod
    def fit(cls, z, z_exp, incidence, edges, range_max: float, **em) -> "IncidenceFit":
        """EM per incidence group (Thrun et al. table 6.2, ``BeamMixture.fit(groups=...)``):
        each group's six intrinsic parameters from its own readings. ``em``: tol, max_iter,
        max_width, init, accelerate. Every group needs readings."""
        z = as_finite("z", z, nonnegative=True, nonempty=True).ravel()
        c = as_finite("z_exp", z_exp, nonnegative=True, nonempty=True).ravel()
        phi = np.asarray(incidence, dtype=float).ravel()
        same_length(z=z, z_exp=c, incidence=phi)
        e = _check_edges(edges)
        g = incidence_groups(phi, e)
        counts = np.bincount(g, minlength=e.size - 1)
        if (counts == 0).any():
            k = int(np.flatnonzero(counts == 0)[0])
            raise ValueError(f"incidence: no reading in group {k} "
                             f"[{np.degrees(e[k]):.1f}, {np.degrees(e[k + 1]):.1f}) deg")
        res = BeamMixture.fit(z, c, positive_scalar("range_max", range_max), groups=g, **em)
        model = cls(tuple(e), tuple(res.model[k] for k in range(e.size - 1)))
        return IncidenceFit(model=model, fit=res, counts=counts)


@dataclass
class IncidenceFit:
    """Result of :meth:`IncidenceBeamModel.fit`: the ``model``, the grouped EM result ``fit``
    (log-likelihood history, iterations, convergence), readings per group ``counts``."""

    model: IncidenceBeamModel
    fit: BeamFit
    counts: np.ndarray = field(default_factory=lambda: np.zeros(0, int))


# --------------------------------------------------------------------------------------------
class SonarRingModel:
    """log p(z | x, m) of one sweep of a sonar ring at many poses (Thrun et al. table 6.1 with
    the cone's z* and the incidence group's parameters):

        log p(z | x_i, m) = alpha * sum_{k = 0, s, 2s, ...} log p(z_k | z*_k(x_i), phi_k(x_i))

    ``sonar_poses`` (K, 3): each sonar's (x, y, axis angle) in the body frame; ``opening``: the
    cone's full opening angle; ``model``: an :class:`IncidenceBeamModel`. ``alpha`` in (0, 1]
    tempers the product over sonars (against treating them as independent, sec. 6.3.4),
    ``subsample`` keeps every s-th reading.
    """

    def __init__(self, grid, sonar_poses, opening: float, model: IncidenceBeamModel, *,
                 alpha: float = 1.0, subsample: int = 1) -> None:
        self.grid = as_grid(grid)
        sp = as_finite("sonar_poses", sonar_poses, ndim=2)
        if sp.shape[1] != 3 or sp.shape[0] < 1:
            raise ValueError(f"sonar_poses: expected (K >= 1, 3) rows of (x, y, theta), got {sp.shape}")
        self.sonar_poses = sp
        self.opening = positive_scalar("opening", opening)
        if self.opening >= np.pi:
            raise ValueError(f"opening: must be below pi, got {opening}")
        if not isinstance(model, IncidenceBeamModel):
            raise ValueError("model: expected an IncidenceBeamModel")
        self.model = model
        self.alpha = float(alpha)
        if not (np.isfinite(self.alpha) and 0.0 < self.alpha <= 1.0):
            raise ValueError(f"alpha: must be in (0, 1], got {alpha}")
        if int(subsample) != subsample or subsample < 1:
            raise ValueError(f"subsample: must be an integer >= 1, got {subsample!r}")
        self.subsample = int(subsample)

    @property
    def range_max(self) -> float:
        """Maximum range z_max of the ring's beam model."""
        return self.model.range_max

    def sonar_index(self, angles) -> np.ndarray:
        """Which sonar of the ring each reading's axis angle belongs to (ValueError if none)."""
        a = as_finite("angles", angles, ndim=1, nonempty=True)
        d = np.angle(np.exp(1j * (a[:, None] - self.sonar_poses[None, :, 2])))
        k = np.abs(d).argmin(axis=1)
        off = np.abs(d[np.arange(a.size), k]) > 1e-6
        if off.any():
            i = int(np.flatnonzero(off)[0])
            raise ValueError(f"angles: {a[i]} at index {i} is no sonar's axis angle "
                             f"(sonar_poses[:, 2])")
        return k

    def expected(self, poses, angles) -> tuple[np.ndarray, np.ndarray]:
        """Cone ranges z* and incidence angles phi (N, K) of the sonars ``angles`` at ``poses``."""
        poses = as_finite("poses", poses, ndim=2)
        if poses.shape[1] != 3:
            raise ValueError(f"poses: expected (N, 3) rows of (x, y, theta), got {poses.shape}")
        sp = self.sonar_poses[self.sonar_index(angles)]
        c, s = np.cos(poses[:, 2:3]), np.sin(poses[:, 2:3])
        x = poses[:, 0:1] + c * sp[:, 0] - s * sp[:, 1]
        y = poses[:, 1:2] + s * sp[:, 0] + c * sp[:, 1]
        return cast_cones(self.grid, x, y, poses[:, 2:3] + sp[:, 2], self.opening,
                          self.range_max, return_incidence=True)

    def loglik(self, poses, ranges, angles) -> np.ndarray:
        """log p(z | x_i, m) for each pose (N,): tempered, subsampled (see class docstring)."""
        z = as_finite("ranges", ranges, nonnegative=True, ndim=1, nonempty=True)
        a = as_finite("angles", angles, ndim=1, nonempty=True)
        same_length(ranges=z, angles=a)
        if (z > self.range_max).any():
            i = int(np.flatnonzero(z > self.range_max)[0])
            raise ValueError(f"ranges: value {z[i]} at index {i} exceeds range_max={self.range_max}")
        z, a = z[::self.subsample], a[::self.subsample]
        c, phi = self.expected(poses, a)
        return self.alpha * self.model.logpdf(z[None, :], c, phi).sum(axis=1)


__all__ = ["IncidenceBeamModel", "IncidenceFit", "SonarRingModel", "incidence_groups"]
