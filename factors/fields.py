"""2D likelihood fields: distance grids, bilinear interpolation with gradient, the end-point model.

Thrun, Burgard & Fox, *Probabilistic Robotics* (2005), section 6.4 and table 6.3
(``likelihood_field_range_finder_model``): each beam end point

    x_z = x + x_s cos(theta) - y_s sin(theta) + z cos(theta + theta_s)
    y_z = y + y_s cos(theta) + x_s sin(theta) + z sin(theta + theta_s)

is scored by its distance ``d`` to the nearest obstacle,

    p(z | x, m) = z_hit * prob(d, sigma_hit) + z_rand / z_max,

and beams at maximum range are skipped.

Grid convention (shared with ``factors.grid`` and ``factors.raycast``): a boolean or float grid
has rows = y and columns = x; ``resolution`` is metres per cell; ``origin`` is the world (x, y)
of the lower-left corner of cell (0, 0); cell (i, j) covers
x in [ox + j*res, ox + (j+1)*res) and y in [oy + i*res, oy + (i+1)*res). Grid values live at
cell centres (ox + (j + 0.5) res, oy + (i + 0.5) res).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.special import ndtr, ndtri

from factors.mixture import log_mixture
from factors.validate import as_finite, mixture_weights, positive_scalar, same_length

_CHUNK = 1 << 16  # points per block in interpolate(): keeps temporaries in cache


# peak bytes per cell while a DistanceField is built (the boolean grid, the EDT's float64
# distances, the padded copy and 4 bilinear coefficients): 82, measured with tracemalloc on a
# 2000 x 2000 field from_points
FIELD_BYTES_PER_CELL = 82


def _memory_bytes() -> float:
    """Physical memory of this machine (inf where the OS does not say)."""
    import os
    try:
        return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return float("inf")


def _human_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB"):
        if n < 1024 or unit == "EiB":
            return f"{n:.3g} {unit}"
        n /= 1024.0
    return f"{n:.3g} B"


def clamped_edt(occupied: np.ndarray, resolution: float, max_dist: float, tile: int = 128) -> np.ndarray:
    """min(EDT, max_dist) of a boolean grid, exactly ``ndimage.distance_transform_edt`` clamped.

    A distance below max_dist only depends on the occupied cells within max_dist, so the EDT
    runs per tile of ``tile`` cells with a halo of ceil(max_dist / resolution) + 1 cells, and only
    on the tiles with an occupied cell in or next to them (the rest is max_dist): a local map of
    walls in a 40 m box is mostly empty space."""
    halo = int(np.ceil(max_dist / resolution)) + 1
    H, W = occupied.shape
    if 4 * halo > tile or H * W <= 4 * (tile + 2 * halo) ** 2:   # halos would cost more than they save
        dist = ndimage.distance_transform_edt(~occupied, sampling=resolution)
        return np.minimum(dist, max_dist, out=dist)
    nbi, nbj = -(-H // tile), -(-W // tile)
    padded = np.zeros((nbi * tile, nbj * tile), dtype=bool)
    padded[:H, :W] = occupied
    busy = padded.reshape(nbi, tile, nbj, tile).any(axis=(1, 3))
    need = ndimage.binary_dilation(busy, structure=np.ones((3, 3), bool))   # halo <= tile
    dist = np.full((H, W), float(max_dist))
    for bi, bj in np.argwhere(need):
        i0, j0 = bi * tile, bj * tile
        i1, j1 = min(i0 + tile, H), min(j0 + tile, W)
        wi0, wj0 = max(i0 - halo, 0), max(j0 - halo, 0)
        win = occupied[wi0:min(i1 + halo, H), wj0:min(j1 + halo, W)]
        if win.any():
            d = ndimage.distance_transform_edt(~win, sampling=resolution)
            np.minimum(d[i0 - wi0:i1 - wi0, j0 - wj0:j1 - wj0], max_dist, out=dist[i0:i1, j0:j1])
    return dist


class DistanceField:
    """Distance (metres) from each cell centre to the nearest occupied cell centre, clamped.

    Built with ``clamped_edt`` (``scipy.ndimage.distance_transform_edt``, exact, on the tiles near
    an occupied cell).
    Occupied cells have distance 0; values are clamped at ``max_dist``. If the grid has no
    occupied cell at all, every cell holds ``max_dist``.
    """

    def __init__(self, occupied: np.ndarray, resolution: float, origin=(0.0, 0.0),
                 max_dist: float = 2.0) -> None:
        occ = np.asarray(occupied)
        if occ.ndim != 2 or occ.shape[0] < 1 or occ.shape[1] < 1:
            raise ValueError(f"occupied: expected a non-empty 2-D grid, got shape {occ.shape}")
        self.resolution = positive_scalar("resolution", resolution)
        self.max_dist = positive_scalar("max_dist", max_dist)
        o = as_finite("origin", origin, ndim=1)
        if o.shape != (2,):
            raise ValueError(f"origin: expected (x, y), got shape {o.shape}")
        self.origin = o
        occ = occ.astype(bool)
        if occ.any():
            dist = clamped_edt(occ, self.resolution, self.max_dist)
        else:
            dist = np.full(occ.shape, self.max_dist)
        self._set_distance(dist)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_distance(cls, distance: np.ndarray, resolution: float, origin=(0.0, 0.0),
                      max_dist: float | None = None) -> "DistanceField":
        """Wrap an existing distance grid (metres, same grid convention); clamps at ``max_dist``."""
        d = as_finite("distance", distance, nonnegative=True, ndim=2)
        self = cls.__new__(cls)
        self.resolution = positive_scalar("resolution", resolution)
        self.max_dist = positive_scalar("max_dist", float(d.max()) if max_dist is None else max_dist)
        o = as_finite("origin", origin, ndim=1)
        if o.shape != (2,):
            raise ValueError(f"origin: expected (x, y), got shape {o.shape}")
        self.origin = o
        self._set_distance(np.minimum(d, self.max_dist))
        return self

    @classmethod
    def from_points(cls, points_xy: np.ndarray, resolution: float, margin: float | None = None,
                    max_dist: float = 2.0) -> "DistanceField":
        """Distance field of a point set (e.g. the end points of one scan).

        The points are rasterised into a grid covering their bounding box plus ``margin``
        (default ``max_dist``) on every side, then one EDT runs over that box. Distances are
        to the nearest occupied cell centre, so they are exact up to half a cell diagonal.
        """
        pts = as_finite("points_xy", points_xy, ndim=2, nonempty=True)
        if pts.shape[1] != 2:
            raise ValueError(f"points_xy: expected shape (N, 2), got {pts.shape}")
        res = positive_scalar("resolution", resolution)
        md = positive_scalar("max_dist", max_dist)
        m = md if margin is None else float(margin)
        if not np.isfinite(m) or m < 0:
            raise ValueError(f"margin: must be a finite number >= 0, got {margin!r}")
        lo = pts.min(axis=0) - m
        hi = pts.max(axis=0) + m
        cells_xy = np.maximum(np.ceil((hi - lo) / res), 1.0) + 1.0
        need = float(np.prod(cells_xy)) * FIELD_BYTES_PER_CELL
        if need > _memory_bytes():
            raise ValueError(f"points_xy: a {cells_xy[0]:.4g} x {cells_xy[1]:.4g}-cell field ({hi[0] - lo[0]:.4g} x "
                             f"{hi[1] - lo[1]:.4g} m at resolution {res} m) needs ~{_human_bytes(need)}, more "
                             f"than this machine's {_human_bytes(_memory_bytes())} of memory (stray points?)")
        shape_xy = cells_xy.astype(np.int64)
        # snap the origin to the resolution lattice so that fields of nearby scans align
        origin = np.floor(lo / res) * res
        ij = np.floor((pts - origin) / res).astype(np.int64)
        try:
            occ = np.zeros((int(shape_xy[1]), int(shape_xy[0])), dtype=bool)
            occ[ij[:, 1], ij[:, 0]] = True
            return cls(occ, res, origin, md)
        except MemoryError:
            raise ValueError(f"points_xy: out of memory building a {shape_xy[0]} x {shape_xy[1]}-cell field "
                             f"(~{_human_bytes(need)})") from None

    def _set_distance(self, dist: np.ndarray) -> None:
        """Store the grid and precompute the per-cell bilinear coefficients of interpolate()."""
        self.distance = np.ascontiguousarray(dist, dtype=float)
        h, w = self.distance.shape
        self.shape = (h, w)
        # Replicate the edge by one cell so that points in the outer half cell of the grid
        # (between the last cell centre and the grid boundary) interpolate the edge values.
        p = np.pad(self.distance, 1, mode="edge")           # (h+2, w+2)
        a = p[:-1, :-1]
        b = p[:-1, 1:]
        c = p[1:, :-1]
        d = p[1:, 1:]
        # Patch over the square between centres (i0, j0)..(i0+1, j0+1) of the padded grid:
        # f(fu, fv) = c0 + c1 fu + c2 fv + c3 fu fv,  fu, fv in [0, 1). Patches whose four
        # corners are all max_dist are (max_dist, 0, 0, 0), the "outside" sentinel's: they share
        # its row, so the table holds only the patches near a surface (``_row``: patch -> row).
        n = (h + 1) * (w + 1)
        md = self.max_dist
        near = np.flatnonzero(~((a == md) & (b == md) & (c == md) & (d == md)).ravel())
        self._row = np.full(n + 1, near.size, dtype=np.int32 if near.size < 2 ** 31 else np.intp)   # n: outside
        self._row[near] = np.arange(near.size)
        a, b, c, d = (x.ravel()[near] for x in (a, b, c, d))
        self._coef = np.empty((near.size + 1, 4))
        self._coef[:-1, 0] = a
        self._coef[:-1, 1] = b - a
        self._coef[:-1, 2] = c - a
        self._coef[:-1, 3] = a - b - c + d
        self._coef[-1] = (md, 0.0, 0.0, 0.0)
        self._wp = w + 1                                     # patch columns
        self._sentinel = n
        self._inv_res = 1.0 / self.resolution

    # ------------------------------------------------------------------ geometry
    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the grid in world coordinates."""
        h, w = self.shape
        ox, oy = self.origin
        return ox, ox + w * self.resolution, oy, oy + h * self.resolution

    def cell_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """World x of the column centres (W,) and y of the row centres (H,)."""
        h, w = self.shape
        ox, oy = self.origin
        return (ox + (np.arange(w) + 0.5) * self.resolution,
                oy + (np.arange(h) + 0.5) * self.resolution)

    # ------------------------------------------------------------------ the hot path
    def interpolate(self, points: np.ndarray, *, check: bool = True
                    ) -> tuple[np.ndarray, np.ndarray]:
        """Bilinear distance at world points (N, 2) and its analytic gradient d d / d(x, y) (N, 2).

        The gradient is that of the bilinear patch itself (exactly consistent with the value;
        it jumps across cell-centre lines, as a piecewise-bilinear function's gradient does).
        Points outside the grid extent get ``max_dist`` and a zero gradient. In the outer half
        cell inside the extent the edge values are replicated (zero normal gradient there).
        ``check=False`` skips the finiteness check (NaN points are then undefined behaviour).
        """
        pts = np.asarray(points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2:
            raise ValueError(f"points: expected shape (N, 2), got {pts.shape}")
        if check and not np.isfinite(pts).all():
            i = int(np.flatnonzero(~np.isfinite(pts).all(axis=1))[0])
            raise ValueError(f"points: non-finite point {pts[i]} at index {i}")
        n = pts.shape[0]
        dist = np.empty(n)
        grad = np.empty((n, 2))
        for s in range(0, n, _CHUNK):
            e = min(s + _CHUNK, n)
            self._interp_block(pts[s:e, 0], pts[s:e, 1], dist[s:e], grad[s:e, 0], grad[s:e, 1])
        return dist, grad

    def interpolate_xy(self, px: np.ndarray, py: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`interpolate` for separate coordinate arrays, without checks:
        returns contiguous (d, dd/dx, dd/dy). The hot path of the scan factors."""
        n = px.shape[0]
        dist = np.empty(n)
        gx = np.empty(n)
        gy = np.empty(n)
        for s in range(0, n, _CHUNK):
            e = min(s + _CHUNK, n)
            self._interp_block(px[s:e], py[s:e], dist[s:e], gx[s:e], gy[s:e])
        return dist, gx, gy

    def _interp_block(self, px: np.ndarray, py: np.ndarray, dist: np.ndarray,
                      gx: np.ndarray, gy: np.ndarray) -> None:
        inv = self._inv_res
        # continuous coordinates in the padded grid whose centres sit at integers:
        # padded centre k <-> real cell k-1, so u = (x - ox)/res - 0.5 + 1
        u = px - self.origin[0]
        u *= inv
        u += 0.5
        v = py - self.origin[1]
        v *= inv
        v += 0.5
        self._interp_uv(u, v, dist, gx, gy)

    def _interp_uv(self, u: np.ndarray, v: np.ndarray, dist: np.ndarray,
                   gx: np.ndarray, gy: np.ndarray) -> None:
        """Core of the interpolation on padded-grid coordinates u, v (overwritten)."""
        h, w = self.shape
        inv = self._inv_res
        inside = (u >= 0.5) & (u < w + 0.5) & (v >= 0.5) & (v < h + 0.5)
        j0 = np.floor(u)
        i0 = np.floor(v)
        u -= j0                                  # fu in [0, 1)
        v -= i0                                  # fv in [0, 1)
        idx = i0 * self._wp
        idx += j0
        idx = np.where(inside, idx, self._sentinel).astype(np.intp)
        c = np.take(self._coef, self._row[idx], axis=0)     # (n, 4) in one gather
        c0, c1, c2, c3 = c[:, 0], c[:, 1], c[:, 2], c[:, 3]
        np.multiply(c3, v, out=gx)
        gx += c1                                 # d f / d fu = c1 + c3 fv
        np.multiply(c3, u, out=gy)
        gy += c2                                 # d f / d fv = c2 + c3 fu
        # f = c0 + c1 fu + c2 fv + c3 fu fv = c0 + (c1 + c3 fv) fu + c2 fv
        np.multiply(gx, u, out=dist)
        dist += c0
        v *= c2
        dist += v
        gx *= inv
        gy *= inv

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """Interpolated distance only (see :meth:`interpolate`)."""
        return self.interpolate(points)[0]


LikelihoodField = DistanceField  # the name used by Thrun et al.


# ====================================================================== end-point model
@dataclass(frozen=True)
class EndPointModel:
    """End-point (likelihood-field) density of one beam (Thrun et al. 2005, table 6.3).

    ``normalized=True`` (default): a proper density of the end-point distance d on
    [0, max_dist]::

        p(d) = z_hit * 2 N(d; 0, sigma_hit^2) / (2 Phi(max_dist / sigma_hit) - 1)   # half-normal,
                                                                                      # truncated
             + z_rand / max_dist                                                      # uniform

    so that  ∫_0^max_dist p(d) dd = z_hit + z_rand  and, with the point mass z_max on
    max-range readings, the whole reading model has total mass z_hit + z_rand + z_max = 1.

    ``normalized=False``: the textbook expression  z_hit N(d; 0, sigma_hit^2) + z_rand / range_max
    (not a density of d; kept for comparison with AMCL / the book).

    Weights z_hit + z_rand + z_max must sum to 1. Max-range beams (z >= range_max) are skipped
    in :meth:`LikelihoodFieldModel.scan_loglik` unless ``score_max_range`` is set, in which case
    each contributes log z_max.
    """

    sigma_hit: float
    z_hit: float
    z_rand: float
    max_dist: float
    range_max: float
    z_max: float = 0.0
    normalized: bool = True

    def __post_init__(self) -> None:
        positive_scalar("sigma_hit", self.sigma_hit)
        positive_scalar("max_dist", self.max_dist)
        positive_scalar("range_max", self.range_max)
        mixture_weights(("z_hit", "z_rand", "z_max"), (self.z_hit, self.z_rand, self.z_max))
        s = self.sigma_hit
        with np.errstate(divide="ignore"):
            lw = np.log(np.array([self.z_hit, self.z_rand]))
        const = -np.log(np.sqrt(2.0 * np.pi) * s)
        if self.normalized:
            const += np.log(2.0) - np.log(2.0 * ndtr(self.max_dist / s) - 1.0)
        # cached constants of _log_parts (frozen dataclass: set once here)
        object.__setattr__(self, "_lw", lw)
        object.__setattr__(self, "_hit_const", float(const))
        object.__setattr__(self, "_rand_log",
                           float(-np.log(self.max_dist if self.normalized else self.range_max)))

    # component log-densities (K=2, ...) and log-weights
    def _log_parts(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = self.sigma_hit
        lc = np.empty((2,) + d.shape)
        # hit: log N(d; 0, s^2) [+ log 2 - log(2 Phi(max_dist/s) - 1) when normalised]
        hit = lc[0, ...]                      # a view, also for 0-d d
        np.multiply(d, d, out=hit)
        hit *= -0.5 / (s * s)
        hit += self._hit_const
        lc[1] = self._rand_log
        lw = self._lw
        return lw, lc

    def logpdf_and_grad(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(log p(d), d log p / d d, gamma_hit) — the hit responsibility via factors.mixture.

        d log p / d d = -gamma_hit(d) d / sigma_hit^2 (the uniform part has zero slope): the
        IRLS weight of the end-point residual is gamma_hit / sigma_hit^2.
        Values of d outside [0, max_dist] are evaluated by the same formula (the support is
        enforced by the field, which clamps at max_dist).
        """
        d = np.asarray(d, dtype=float)
        if not np.isfinite(d).all():
            as_finite("d", d)  # raises naming the first NaN / inf distance
        lw, lc = self._log_parts(d)
        log_p, gamma = log_mixture(lw, lc)
        g = gamma[0]
        return log_p, -g * d / self.sigma_hit ** 2, g

    def logpdf(self, d: np.ndarray) -> np.ndarray:
        """log p(d); for ``normalized`` it is -inf outside [0, max_dist]."""
        d = np.asarray(d, dtype=float)
        lp = self.logpdf_and_grad(d)[0]
        if self.normalized:
            lp = np.where((d < 0) | (d > self.max_dist), -np.inf, lp)
        return lp

    def pdf(self, d: np.ndarray) -> np.ndarray:
        """p(d) = exp(logpdf(d))."""
        return np.exp(self.logpdf(d))

    def rvs(self, size: int | tuple = 1, random_state=None) -> np.ndarray:
        """Draw end-point distances from the normalised density (needs z_hit + z_rand > 0;
        ``normalized=False`` models sample the same normalised density).

        A draw is conditional on the reading not being a max-range one (mass z_max excluded).
        """
        if self.z_hit + self.z_rand <= 0:
            raise ValueError("rvs: z_hit + z_rand = 0, the end-point density is empty")
        rng = np.random.default_rng(random_state)
        n = int(np.prod(size))
        w_hit = self.z_hit / (self.z_hit + self.z_rand)
        is_hit = rng.random(n) < w_hit
        out = rng.uniform(0.0, self.max_dist, n)
        # truncated half-normal by inverse CDF
        s = self.sigma_hit
        top = 2.0 * ndtr(self.max_dist / s) - 1.0
        q = rng.random(int(is_hit.sum())) * top
        out[is_hit] = s * ndtri(0.5 + 0.5 * q)
        return out.reshape(size)

    @classmethod
    def fit(cls, d, max_dist: float, range_max: float, *, n_max: int = 0, init=None,
            tol: float = 1e-8, max_iter: int = 500) -> tuple["EndPointModel", list[float]]:
        """EM for (z_hit, z_rand, sigma_hit) from end-point distances ``d`` in [0, max_dist]
        (and ``n_max`` max-range readings, which fix z_max = n_max / (n + n_max)).

        E-step: hit responsibilities from factors.mixture.log_mixture (the same computation as
        the IRLS weight); M-step: weights = mean responsibilities, sigma_hit = the weighted MLE of
        the truncated half-normal (1-D bounded search; the closed form sqrt(Σγd²/Σγ) when the
        truncation is negligible). Returns (model, log-likelihood history), stopping when the
        log-likelihood changes by less than ``tol`` per reading.
        """
        from scipy.optimize import minimize_scalar
        md = positive_scalar("max_dist", max_dist)
        d = as_finite("d", d, nonnegative=True, nonempty=True, ndim=1)
        if (d > md).any():
            i = int(np.flatnonzero(d > md)[0])
            raise ValueError(f"d: value {d[i]} at index {i} exceeds max_dist={md}")
        n_max = int(n_max)
        if n_max < 0:
            raise ValueError(f"n_max: must be >= 0, got {n_max}")
        n = d.size
        z_max = n_max / (n + n_max)
        rest = 1.0 - z_max
        if init is None:
            init = {"z_hit": 0.5 * rest, "sigma_hit": max(float(np.median(d)), 1e-3 * md)}
        z_hit = float(init.get("z_hit", 0.5 * rest))
        sigma = float(init.get("sigma_hit", 0.1 * md))
        hist: list[float] = []
        lo_sigma = 1e-6 * md
        for _ in range(int(max_iter)):
            m = cls(sigma_hit=sigma, z_hit=z_hit, z_rand=rest - z_hit, z_max=z_max,
                    max_dist=md, range_max=range_max)
            lp, _, g = m.logpdf_and_grad(d)
            ll = float(lp.sum()) + (n_max * np.log(z_max) if n_max else 0.0)
            hist.append(ll)
            if len(hist) > 1 and abs(hist[-1] - hist[-2]) < tol * n:
                break
            sg = float(g.sum())
            z_hit = rest * sg / n
            if sg <= 0:
                break
            s2 = float(g @ (d * d)) / sg

            def nll(sig: float) -> float:        # weighted truncated half-normal NLL (up to const)
                return (s2 * sg) / (2 * sig * sig) + sg * np.log(sig) \
                    + sg * np.log(2.0 * ndtr(md / sig) - 1.0)
            s0 = np.sqrt(max(s2, lo_sigma ** 2))
            if md / s0 > 8.0:                    # truncation below 1e-15: closed form
                sigma = s0
            else:
                sigma = float(minimize_scalar(nll, bounds=(lo_sigma, 10 * md),
                                              method="bounded", options={"xatol": 1e-10 * md}).x)
        model = cls(sigma_hit=sigma, z_hit=z_hit, z_rand=rest - z_hit, z_max=z_max, max_dist=md,
                    range_max=range_max)
        return model, hist


def endpoints(pose, ranges: np.ndarray, angles: np.ndarray,
              sensor_offset=(0.0, 0.0, 0.0)) -> np.ndarray:
    """World end points (N, 2) of beams (Thrun et al. table 6.3, lines 4-5).

    ``pose`` = (x, y, theta) of the robot; ``sensor_offset`` = (x_s, y_s, theta_s) of the
    sensor in the robot frame; beam k points at angle theta + theta_s + angles[k].
    """
    x, y, th = _pose3("pose", pose)
    xs, ys, ths = _pose3("sensor_offset", sensor_offset)
    c, s = np.cos(th), np.sin(th)
    sx = x + xs * c - ys * s
    sy = y + xs * s + ys * c
    r = as_finite("ranges", ranges, nonnegative=True)
    a = as_finite("angles", angles)
    if r.shape != a.shape:
        raise ValueError(f"mismatched shapes: ranges={r.shape}, angles={a.shape}")
    a = th + ths + a
    return np.stack([sx + r * np.cos(a), sy + r * np.sin(a)], axis=-1)


def _pose3(name: str, p) -> tuple[float, float, float]:
    if hasattr(p, "theta") and callable(getattr(p, "theta")):   # gtsam.Pose2
        return float(p.x()), float(p.y()), float(p.theta())
    a = as_finite(name, p, ndim=1)
    if a.shape != (3,):
        raise ValueError(f"{name}: expected (x, y, theta), got shape {a.shape}")
    return float(a[0]), float(a[1]), float(a[2])


def check_scan(ranges, angles, name: str = "ranges") -> tuple[np.ndarray, np.ndarray]:
    """Validate one scan: finite, non-negative ranges; finite angles; same length; non-empty."""
    r = as_finite(name, ranges, nonnegative=True, nonempty=True, ndim=1)
    a = as_finite("angles", angles, nonempty=True, ndim=1)
    same_length(**{name: r, "angles": a})
    return r, a


@dataclass(frozen=True)
class PreparedScan:
    """A validated scan: used end points in the robot frame as rows (x; y), shape (2, M),
    and the number of max-range beams."""

    local: np.ndarray
    n_max: int
    cells: np.ndarray | None = None      # local / resolution of the model's field


class LikelihoodFieldModel:
    """A distance field plus an end-point density: the scan likelihood of Thrun et al. table 6.3."""

    def __init__(self, field: DistanceField, model: EndPointModel) -> None:
        if model.max_dist > field.max_dist + 1e-12:
            raise ValueError(f"model.max_dist={model.max_dist} exceeds field.max_dist="
                             f"{field.max_dist}: the density's support must fit the field")
        self.field = field
        self.model = model

    def prepare(self, ranges, angles, *, subsample: int = 1,
                sensor_offset=(0.0, 0.0, 0.0)) -> "PreparedScan":
        """Validate a scan once and keep its used end points in the robot frame (M, 2).

        Every ``subsample``-th beam is kept; max-range beams (z >= range_max) are dropped and
        counted. Evaluating the same scan at many poses (an optimiser) then costs only a
        rotation, the interpolation and the mixture per beam.
        """
        r, a = check_scan(ranges, angles)
        k = int(subsample)
        if k < 1:
            raise ValueError(f"subsample: must be an integer >= 1, got {subsample!r}")
        r, a = r[::k], a[::k]
        used = r < self.model.range_max
        local = endpoints((0.0, 0.0, 0.0), r[used], a[used], sensor_offset)
        local = np.ascontiguousarray(local.T)
        return PreparedScan(local, int((~used).sum()), local * self.field._inv_res)

    def loglik_and_grad(self, pose, scan: "PreparedScan", *, alpha: float = 1.0,
                        score_max_range: bool = False, grad: bool = True,
                        frame: str = "world") -> tuple[float, np.ndarray | None]:
        """Fast path of :meth:`scan_loglik_and_grad` for a :meth:`prepare`-d scan."""
        alpha = positive_scalar("alpha", alpha)
        if alpha > 1.0:
            raise ValueError(f"alpha: tempering exponent must be in (0, 1], got {alpha}")
        if frame not in ("world", "body"):
            raise ValueError(f"frame: must be 'world' or 'body', got {frame!r}")
        x, y, th = _pose3("pose", pose)
        if scan.local.shape[1] == 0 and not score_max_range:
            raise ValueError(f"ranges: all {scan.n_max} used beams are max-range readings (>= range_max="
                             f"{self.model.range_max}): no end point to score (score_max_range=True "
                             f"scores each as log z_max)")
        total = 0.0
        if score_max_range:
            if self.model.z_max <= 0:
                raise ValueError("score_max_range: needs a model with z_max > 0 (a max-range "
                                 "reading has probability z_max)")
            total = scan.n_max * np.log(self.model.z_max)
        g = np.zeros(3)
        c, s = np.cos(th), np.sin(th)
        F = self.field
        cells = scan.cells if scan.cells is not None else scan.local * F._inv_res
        # the end point in padded-grid coordinates: u = (x - ox)/res + 0.5 + (R l)_x / res
        cu = (x - F.origin[0]) * F._inv_res + 0.5
        cv = (y - F.origin[1]) * F._inv_res + 0.5
        for k in range(0, cells.shape[1], _CHUNK):             # blocks stay in cache
            bx, by = cells[0, k:k + _CHUNK], cells[1, k:k + _CHUNK]
            n = bx.shape[0]
            ru = c * bx
            ru -= s * by                                        # (R(theta) l)_x / res
            rv = s * bx
            rv += c * by                                        # (R(theta) l)_y / res
            d, gx, gy = np.empty(n), np.empty(n), np.empty(n)
            F._interp_uv(ru + cu, rv + cv, d, gx, gy)
            lp, dlp, _ = self.model.logpdf_and_grad(d)
            total += float(lp.sum())
            if grad:
                gx *= dlp                                       # d log p / d end point
                gy *= dlp
                g[0] += gx.sum()
                g[1] += gy.sum()
                # d end point / d theta = perp(R l) = (-(R l)_y, (R l)_x); no BLAS threads
                g[2] += F.resolution * float(np.einsum("i,i->", gy, ru) - np.einsum("i,i->", gx, rv))
        if grad and frame == "body":
            g[:2] = [c * g[0] + s * g[1], -s * g[0] + c * g[1]]
        return alpha * total, (alpha * g if grad else None)

    def scan_loglik(self, pose, ranges, angles, *, subsample: int = 1, alpha: float = 1.0,
                    sensor_offset=(0.0, 0.0, 0.0), score_max_range: bool = False) -> float:
        """alpha * Σ_k log p(z_k | x, m) over used beams (every ``subsample``-th, max-range skipped).

        ``alpha`` in (0, 1] tempers the product of beams treated as independent (against
        overconfidence). With ``score_max_range`` max-range beams add log z_max each.
        """
        return self.scan_loglik_and_grad(pose, ranges, angles, subsample=subsample, alpha=alpha,
                                         sensor_offset=sensor_offset,
                                         score_max_range=score_max_range, grad=False)[0]

    def scan_loglik_and_grad(self, pose, ranges, angles, *, subsample: int = 1,
                             alpha: float = 1.0, sensor_offset=(0.0, 0.0, 0.0),
                             score_max_range: bool = False, grad: bool = True,
                             frame: str = "world") -> tuple[float, np.ndarray | None]:
        """Scan log-likelihood and its gradient w.r.t. the pose.

        ``frame="world"``: gradient w.r.t. (x, y, theta). ``frame="body"``: w.r.t. the Pose2
        retraction (v_x, v_y, omega) in the body frame, i.e. [R^T g_xy, g_theta] — the
        tangent space gtsam's Jacobians use.
        """
        alpha = positive_scalar("alpha", alpha)
        if alpha > 1.0:
            raise ValueError(f"alpha: tempering exponent must be in (0, 1], got {alpha}")
        if frame not in ("world", "body"):
            raise ValueError(f"frame: must be 'world' or 'body', got {frame!r}")
        scan = self.prepare(ranges, angles, subsample=subsample, sensor_offset=sensor_offset)
        return self.loglik_and_grad(pose, scan, alpha=alpha, score_max_range=score_max_range,
                                    grad=grad, frame=frame)
