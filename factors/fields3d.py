"""3D likelihood fields: distance to the nearest map surface, with analytic gradient.

The end-point model of Thrun et al. (2005), table 6.3, one dimension up: a scan point q (world
frame) is scored by its distance r(q) to the nearest obstacle through the Gaussian + uniform
mixture
    p(r) = w_hit N(r; 0, sigma^2) + (1 - w_hit) U(r; -max_dist, max_dist)
(``EndPointModel3D``; computed by ``factors.mixture`` -- the project's one mixture function).

Three distance fields share one protocol, ``field.distance(q) -> (r, grad)`` for q of shape
(N, 3), r of shape (N,) clamped to |r| <= max_dist and grad = dr/dq of shape (N, 3) (zero where
clamped):
- ``VoxelDistanceField``: Euclidean distance transform of a voxelised cloud
  (scipy.ndimage.distance_transform_edt), clamped at max_dist, trilinear interpolation with
  its exact gradient. Bounded maps (rooms, simulated worlds, loop-closure scoring).
- ``NearestPointField``: KD-tree nearest-neighbour distance |q - p_j| (point-to-point).
- ``NearestPlaneField``: KD-tree nearest neighbour j, signed distance n_j . (q - p_j) to its
  local tangent plane (normal by PCA of its neighbours): the distance to the surface the
  points sample, free of the ring-spacing bias of point distances on sparse LiDAR rings.
No open3d here: numpy + scipy only, so ``factors`` stays light.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from factors.mixture import LOG_TINY, log_mixture, log_normal
from factors.validate import as_finite, mixture_weights, positive_scalar

MAX_VOXELS = 60_000_000
PARALLEL_QUERY = 20_000  # KD-tree queries this large use all cores (thread start-up costs more below)


def _workers(n: int) -> int:
    return -1 if n >= PARALLEL_QUERY else 1


class DistanceField(Protocol):
    max_dist: float

    def distance(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(r (N,), dr/dq (N, 3)) at query points q (N, 3); r = max_dist, grad 0 where nothing is near."""


def _points(name: str, x) -> np.ndarray:
    a = as_finite(name, x, nonempty=True)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (N, 3), got {a.shape}")
    return a


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Centroid of the points in each occupied voxel of edge ``voxel`` (vectorised)."""
    points = _points("points", points)
    voxel = positive_scalar("voxel", voxel)
    keys = np.floor(points / voxel).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    lin = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]  # one int64 key per voxel
    _, inv, counts = np.unique(lin, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    out = np.zeros((len(counts), 3))
    np.add.at(out, inv, points)
    return out / counts[:, None]


# ---------------------------------------------------------------- voxel grid + trilinear
class VoxelDistanceField:
    """Distance transform of a voxelised cloud, trilinear interpolation with gradient.

    Grid node (i, j, k) sits at ``origin + resolution * (i, j, k)``; a node is occupied when a
    point falls in its cell; the node value is the Euclidean distance to the nearest occupied
    node (distance_transform_edt), clamped at ``max_dist``. Queries outside the grid get
    ``max_dist`` and zero gradient.
    """

    def __init__(self, points: np.ndarray, resolution: float = 0.1, max_dist: float = 1.0,
                 padding: float | None = None):
        points = _points("points", points)
        self.resolution = positive_scalar("resolution", resolution)
        self.max_dist = positive_scalar("max_dist", max_dist)
        pad = self.max_dist if padding is None else float(padding)
        if not np.isfinite(pad) or pad < 0:  # a negative pad would index voxels out of the grid
            raise ValueError(f"padding: must be a finite number >= 0, got {padding!r}")
        lo = points.min(axis=0) - pad
        hi = points.max(axis=0) + pad
        shape = np.ceil((hi - lo) / self.resolution).astype(int) + 2
        if int(np.prod(shape)) > MAX_VOXELS:
            raise ValueError(f"resolution: grid of {tuple(shape)} voxels over a "
                             f"{np.round(hi - lo, 1)} m box exceeds {MAX_VOXELS}; coarsen the "
                             "resolution or crop the cloud")
        idx = np.rint((points - lo) / self.resolution).astype(np.int64)
        free = np.ones(tuple(int(s) for s in shape), dtype=bool)
        free[idx[:, 0], idx[:, 1], idx[:, 2]] = False
        d = ndimage.distance_transform_edt(free, sampling=self.resolution)
        self._set_grid(np.minimum(d, self.max_dist).astype(np.float32), lo)

    @classmethod
    def from_grid(cls, grid: np.ndarray, origin, resolution: float, max_dist: float) -> "VoxelDistanceField":
        """Wrap an existing clamped distance grid (node (i, j, k) at origin + resolution (i, j, k))."""
        g = np.asarray(grid)
        if g.ndim != 3 or min(g.shape) < 2 or not np.isfinite(g).all() or (g < 0).any():
            raise ValueError(f"grid: expected a finite non-negative 3-D grid of >= 2 nodes per axis, "
                             f"got shape {g.shape}")
        o = np.asarray(origin, dtype=float)
        if o.shape != (3,) or not np.isfinite(o).all():
            raise ValueError(f"origin: expected a finite (x, y, z), got {origin!r}")
        self = cls.__new__(cls)
        self.resolution = positive_scalar("resolution", resolution)
        self.max_dist = positive_scalar("max_dist", max_dist)
        self._set_grid(np.minimum(g, self.max_dist).astype(np.float32), o)
        return self

    def _set_grid(self, grid: np.ndarray, origin: np.ndarray) -> None:
        self.origin = origin
        self.shape = tuple(int(s) for s in grid.shape)
        self.grid = np.ascontiguousarray(grid)
        self._flat = self.grid.ravel()
        self._strides = np.array([self.shape[1] * self.shape[2], self.shape[2], 1], dtype=np.int64)

    def distance(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Trilinear interpolation of the clamped distance grid and its exact gradient."""
        q = np.asarray(q, dtype=float)
        u = (q - self.origin) / self.resolution
        i0 = np.floor(u).astype(np.int64)
        f = u - i0
        inside = np.all((i0 >= 0) & (i0 < np.array(self.shape) - 1), axis=1)
        i0 = np.where(inside[:, None], i0, 0)
        base = i0 @ self._strides
        sx, sy, sz = self._strides
        g = self._flat
        c000 = g[base]; c100 = g[base + sx]; c010 = g[base + sy]; c110 = g[base + sx + sy]
        c001 = g[base + sz]; c101 = g[base + sx + sz]; c011 = g[base + sy + sz]
        c111 = g[base + sx + sy + sz]
        fx, fy, fz = f[:, 0], f[:, 1], f[:, 2]
        # interpolate along x, then y, then z
        c00 = c000 + (c100 - c000) * fx
        c10 = c010 + (c110 - c010) * fx
        c01 = c001 + (c101 - c001) * fx
        c11 = c011 + (c111 - c011) * fx
        c0 = c00 + (c10 - c00) * fy
        c1 = c01 + (c11 - c01) * fy
        r = c0 + (c1 - c0) * fz
        dz = c1 - c0
        dy = (c10 - c00) * (1 - fz) + (c11 - c01) * fz
        dx = ((c100 - c000) * (1 - fy) + (c110 - c010) * fy) * (1 - fz) + \
             ((c101 - c001) * (1 - fy) + (c111 - c011) * fy) * fz
        grad = np.stack([dx, dy, dz], axis=1) / self.resolution
        r = np.where(inside, r, self.max_dist).astype(float)
        grad = np.where(inside[:, None], grad, 0.0)
        return r, grad


# ---------------------------------------------------------------- KD-tree fields
class NearestPointField:
    """r(q) = min_j |q - p_j| clamped at max_dist (KD-tree); grad = (q - p_j) / r."""

    def __init__(self, points: np.ndarray, max_dist: float = 1.0):
        self.points = _points("points", points)
        self.max_dist = positive_scalar("max_dist", max_dist)
        self.tree = cKDTree(self.points)

    def distance(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance to the nearest map point (clamped at max_dist) and its gradient (q - p_j) / r."""
        q = np.asarray(q, dtype=float)
        d, j = self.tree.query(q, k=1, distance_upper_bound=self.max_dist, workers=_workers(len(q)))
        hit = np.isfinite(d) & (d > 1e-12)
        jj = np.where(hit, j, 0)
        grad = np.where(hit[:, None], (q - self.points[jj]) / np.where(hit, d, 1.0)[:, None], 0.0)
        r = np.where(np.isfinite(d), d, self.max_dist)
        return r, grad


def estimate_normals(points: np.ndarray, k: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals by PCA of the k nearest neighbours (smallest-eigenvalue eigenvector) and
    the planarity (lambda_2 - lambda_1) / lambda_3 of each neighbourhood (1 = a plane, 0 = a line)."""
    points = _points("points", points)
    k = int(min(k, len(points)))
    if k < 3:
        raise ValueError(f"points: need >= 3 points for normals, got {len(points)}")
    _, nb = cKDTree(points).query(points, k=k, workers=-1)
    nbp = points[nb]
    c = nbp - nbp.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", c, c) / k
    w, v = np.linalg.eigh(cov)
    normals = v[:, :, 0]
    planarity = (w[:, 1] - w[:, 0]) / np.maximum(w[:, 2], 1e-12)
    return normals, planarity


class NearestPlaneField:
    """r(q) = n_j . (q - p_j) for the nearest map point j (KD-tree), grad = n_j.

    The signed distance to the local tangent plane of the map (a first-order surface
    reconstruction). Points farther than ``max_dist`` from every map point, or whose plane
    distance exceeds it, get r = max_dist and zero gradient (the uniform part of the model).
    Map points whose neighbourhood is not planar (planarity < ``min_planarity``) are dropped.
    """

    def __init__(self, points: np.ndarray, max_dist: float = 1.0, normals: np.ndarray | None = None,
                 k: int = 20, min_planarity: float = 0.0):
        points = _points("points", points)
        self.max_dist = positive_scalar("max_dist", max_dist)
        if normals is None:
            normals, planarity = estimate_normals(points, k)
            keep = planarity >= min_planarity
            if not keep.any():
                raise ValueError("points: no planar neighbourhood (lower min_planarity)")
            points, normals = points[keep], normals[keep]
        else:
            normals = _points("normals", normals)
            if len(normals) != len(points):
                raise ValueError(f"normals: {len(normals)} rows for {len(points)} points")
            nn = np.linalg.norm(normals, axis=1, keepdims=True)
            if (nn < 1e-12).any():
                raise ValueError(f"normals: zero-length normal at row {int(np.flatnonzero(nn < 1e-12)[0])}")
            # rows already of unit length are kept bit for bit (a saved field reloads exactly)
            normals = np.where(np.abs(nn - 1.0) > 1e-15, normals / nn, normals)
        self.points, self.normals = points, normals
        self.tree = cKDTree(points)

    def distance(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed plane distance n_j . (q - p_j) of the nearest map point j and its gradient n_j."""
        q = np.asarray(q, dtype=float)
        d, j = self.tree.query(q, k=1, distance_upper_bound=self.max_dist, workers=_workers(len(q)))
        hit = np.isfinite(d)
        jj = np.where(hit, j, 0)
        n = self.normals[jj]
        r = np.einsum("ij,ij->i", n, q - self.points[jj])
        ok = hit & (np.abs(r) < self.max_dist)
        r = np.where(ok, r, self.max_dist)
        grad = np.where(ok[:, None], n, 0.0)
        return r, grad


# ---------------------------------------------------------------- the end-point density
@dataclass(frozen=True)
class EndPointModel3D:
    """p(r) = w_hit N(r; 0, sigma^2) + (1 - w_hit) U(r; -max_dist, max_dist).

    Thrun et al. table 6.3 (z_hit p_hit + z_rand p_rand) on the field distance r. A density
    over the signed residual r in R (integrates to 1); for unsigned fields (r >= 0) the folded
    density is 2 p(r), the same up to the constant log 2.
    """

    sigma: float = 0.1
    w_hit: float = 0.9
    max_dist: float = 1.0

    def __post_init__(self):
        positive_scalar("sigma", self.sigma)
        positive_scalar("max_dist", self.max_dist)
        mixture_weights(("w_hit", "w_rand"), (self.w_hit, 1.0 - self.w_hit))

    @property
    def outlier_density(self) -> float:
        """Density 1 / (2 max_dist) of the uniform (rand) component."""
        return 1.0 / (2.0 * self.max_dist)

    def _mix(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r = np.asarray(r, dtype=float)
        lw = np.log(np.array([self.w_hit, 1.0 - self.w_hit]) + 1e-300)
        lu = np.where(np.abs(r) <= self.max_dist, np.log(self.outlier_density), LOG_TINY * 2)
        log_p, gamma = log_mixture(lw, np.stack([log_normal(r, self.sigma), lu]))
        return log_p, gamma[0]

    def logpdf(self, r: np.ndarray) -> np.ndarray:
        """log p(r) of field distances r (via factors.mixture.log_mixture)."""
        return self._mix(r)[0]

    def pdf(self, r: np.ndarray) -> np.ndarray:
        """p(r) = exp(logpdf(r))."""
        return np.exp(self.logpdf(r))

    def responsibility(self, r: np.ndarray) -> np.ndarray:
        """Posterior probability that r is a hit (the E-step / IRLS weight times sigma^2)."""
        return self._mix(r)[1]

    def logpdf_and_weight(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(log p(r), gamma_hit(r)); -d log p / dr = gamma_hit r / sigma^2 inside the support."""
        return self._mix(r)

    def rvs(self, size: int, rng: np.random.Generator | int | None = None) -> np.ndarray:
        """``size`` samples of r: hits N(0, sigma^2) with probability w_hit, else U(-max_dist, max_dist)."""
        rng = np.random.default_rng(rng)
        hit = rng.random(size) < self.w_hit
        return np.where(hit, rng.normal(0.0, self.sigma, size),
                        rng.uniform(-self.max_dist, self.max_dist, size))


class LikelihoodField3D:
    """A distance field scored by the end-point mixture: the 3D likelihood-field model."""

    def __init__(self, field: DistanceField, sigma: float = 0.1, w_hit: float = 0.9):
        self.field = field
        self.model = EndPointModel3D(sigma=sigma, w_hit=w_hit, max_dist=field.max_dist)

    def evaluate(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(r, dr/dq, log p(r), gamma_hit) for world points q of shape (N, 3)."""
        r, grad = self.field.distance(q)
        log_p, gamma = self.model.logpdf_and_weight(r)
        return r, grad, log_p, gamma

    def log_likelihood(self, q: np.ndarray) -> float:
        """sum_i log p(r(q_i)): the log-likelihood of a whole scan (points independent)."""
        return float(self.model.logpdf(self.field.distance(q)[0]).sum())
