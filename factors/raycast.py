"""Expected ranges z* by ray casting on an occupancy grid (the z_t^{k*} of Thrun et al. table 6.1).

Grid convention (shared with ``factors.grid`` / ``factors.fields``): ``occupied`` is a bool array
with rows = y and columns = x; cell (i, j) covers x in [ox + j res, ox + (j+1) res) and
y in [oy + i res, oy + (i+1) res), where (ox, oy) = ``origin`` is the lower-left corner of cell
(0, 0) and ``res`` = ``resolution`` (m / cell).

- :func:`cast_rays` — exact grid traversal (Amanatides & Woo 1987, "A fast voxel traversal
  algorithm"), vectorised in numpy over all rays at once, with safe jumps over empty space
  (a distance-transform bound) and blocks of grid-line crossings near obstacles (see
  ``_traverse``). The range is the distance to the boundary where the ray enters the first
  occupied cell; a ray starting inside an occupied cell has range 0; rays that leave the map or
  pass ``range_max`` return ``range_max``. Rays starting outside the map are clipped to it first.
  ``backend="open3d"``: the same ranges with the first face found by open3d's Embree ray
  caster, the distance recomputed exactly (optional; open3d is imported only then).
- :func:`raycast` / :func:`expected_ranges` — (poses, beam angles) -> (N, B) expected ranges.
- :class:`ExpectedRangeTable` — precomputed z* over (x, y, theta bins) for all free cells.
- :func:`cast_cones` / :func:`expected_cone_ranges` — the sonar's z*: the range of the nearest
  occupied point inside a cone (exact, see :func:`cast_cones`), with the incidence angle of the
  cone's axis on the surface there.
- :func:`cast_ray_reference` — brute-force reference for one ray: exact ray/box intersection
  with every occupied cell (for tests).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from factors.validate import as_finite, positive_scalar


@dataclass(frozen=True)
class GridView:
    """The minimal grid interface ray casting needs (see module docstring)."""

    occupied: np.ndarray
    resolution: float
    origin: tuple[float, float]

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, columns) of the grid."""
        return self.occupied.shape


def _check_poses(x, y, theta) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Finite sensor poses x, y, theta, broadcast to one shape (ValueError naming the argument)."""
    x, y, theta = as_finite("x", x), as_finite("y", y), as_finite("theta", theta)
    try:
        return tuple(np.broadcast_arrays(x, y, theta))
    except ValueError:
        raise ValueError(f"x, y, theta: shapes {x.shape}, {y.shape}, {theta.shape} do not broadcast") from None


def as_grid(grid, resolution=None, origin=None) -> GridView:
    """Accept a GridView, an (occupied, resolution, origin) triple, a bool array with
    ``resolution`` / ``origin`` given, or any object with attributes ``occupied`` (bool array or
    method, e.g. ``factors.grid.OccupancyGrid``), ``resolution`` and ``origin``."""
    if isinstance(grid, GridView) and resolution is None:
        return grid
    if isinstance(grid, tuple) and len(grid) == 3 and resolution is None:
        occ, resolution, origin = grid
    elif hasattr(grid, "occupied") and resolution is None:
        occ = grid.occupied() if callable(grid.occupied) else grid.occupied
        resolution, origin = grid.resolution, grid.origin
    else:
        occ = grid
        if resolution is None or origin is None:
            raise ValueError("grid: a bare occupancy array needs resolution and origin")
    occ = np.asarray(occ)
    if occ.ndim != 2 or occ.size == 0:
        raise ValueError(f"occupied: expected a non-empty 2-D array, got shape {occ.shape}")
    if occ.dtype != bool:
        if not np.isin(occ, (0, 1)).all():
            raise ValueError("occupied: expected a bool array (or 0/1 values)")
        occ = occ.astype(bool)
    res = positive_scalar("resolution", resolution)
    o = as_finite("origin", origin, ndim=1)
    if o.size == 3 and abs(o[2]) > 1e-12:
        raise ValueError(f"origin: rotated map origins (yaw={o[2]}) are not supported")
    if o.size not in (2, 3):
        raise ValueError(f"origin: expected (x, y), got shape {o.shape}")
    return GridView(occ, res, (float(o[0]), float(o[1])))


# --------------------------------------------------------------------------------------------
def cast_rays(grid, x, y, theta, range_max: float, *, backend: str = "numpy",
              return_incidence: bool = False):
    """Expected range along each ray from (x, y) in direction theta (broadcast), clipped at
    ``range_max``: vectorised Amanatides-Woo traversal (see module docstring).

    ``return_incidence=True`` returns (ranges, incidence): the angle in [0, pi/2] between the ray
    and the normal of the (axis-aligned) cell face it hit; NaN for no hit within range_max or a
    start inside an occupied cell. (Learn one beam model per incidence bin: ``BeamMixture.fit(...,
    groups=np.digitize(incidence, bins))``.)

    ``backend="open3d"`` finds the first wall face with open3d's RaycastingScene (Embree, C++)
    on the occupied cells' boundary faces and recomputes the distance to that face exactly in
    float64; hits that float32 places off the face are re-cast with the numpy traversal."""
    if backend not in ("numpy", "open3d"):
        raise ValueError(f"backend: expected 'numpy' or 'open3d', got {backend!r}")
    g = as_grid(grid)
    R = positive_scalar("range_max", range_max)
    x, y, theta = _check_poses(x, y, theta)
    shape = x.shape
    res = g.resolution
    gx = ((x - g.origin[0]) / res).ravel()
    gy = ((y - g.origin[1]) / res).ravel()
    dx = np.cos(theta).ravel()
    dy = np.sin(theta).ravel()
    Rg = R / res
    if gx.size == 0:
        return (np.full(shape, R), np.full(shape, np.nan)) if return_incidence else np.full(shape, R)
    cast = _cast_open3d if backend == "open3d" else _cast_numpy
    dist, face = cast(g, gx, gy, dx, dy, Rg)
    z = np.minimum(dist * res, R).reshape(shape)
    if not return_incidence:
        return z
    # angle between the ray and the normal of the cell face it hit (x-normal for face 0)
    cos_inc = np.where(face == 0, np.abs(dx), np.abs(dy))
    inc = np.where((face >= 0) & (dist < Rg), np.arccos(np.clip(cos_inc, 0.0, 1.0)), np.nan)
    return z, inc.reshape(shape)


def _cast_numpy(g: GridView, gx, gy, dx, dy, Rg) -> tuple[np.ndarray, np.ndarray]:
    """First-hit distances in cells (Rg where none) for rays in grid units, and the face hit
    (see :func:`_traverse`)."""
    H, W = g.occupied.shape
    out = np.full(gx.size, Rg)
    # ---- clip each ray to the map box [0, W] x [0, H] (slab method); t in cells along the ray
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_dx = np.where(dx != 0, 1.0 / dx, np.inf)
        inv_dy = np.where(dy != 0, 1.0 / dy, np.inf)

        def slab(p, d, inv, hi):
            t1, t2 = (0.0 - p) * inv, (hi - p) * inv
            inside = (p >= 0) & (p < hi)
            lo_t = np.where(d != 0, np.minimum(t1, t2), np.where(inside, -np.inf, np.inf))
            hi_t = np.where(d != 0, np.maximum(t1, t2), np.where(inside, np.inf, -np.inf))
            return lo_t, hi_t

        txl, txh = slab(gx, dx, inv_dx, W)
        tyl, tyh = slab(gy, dy, inv_dy, H)
    t_enter = np.maximum(np.maximum(txl, tyl), 0.0)
    t_exit = np.minimum(txh, tyh)
    idx = np.flatnonzero(t_enter < np.minimum(t_exit, Rg))
    face = np.full(gx.size, -1, np.int8)
    if idx.size:
        te = t_enter[idx]
        entry = np.where(te > 0, np.where(txl[idx] >= tyl[idx], 0, 1), -1).astype(np.int8)
        out[idx], face[idx] = _traverse(g, gx[idx], gy[idx], dx[idx], dy[idx], inv_dx[idx],
                                        inv_dy[idx], te, np.minimum(t_exit[idx], Rg), Rg, entry)
    return out, face


def _cast_open3d(g: GridView, gx, gy, dx, dy, Rg) -> tuple[np.ndarray, np.ndarray]:
    """As :func:`_cast_numpy`, with the first face found by Embree (see :func:`cast_rays`)."""
    scene, axis, line, lo, nf, o3d = _o3d_scene(g.occupied)
    H, W = g.occupied.shape
    n = gx.size
    best = np.full(n, np.inf)
    face = np.full(n, -1, np.int8)
    j = np.floor(gx).astype(np.int64)
    i = np.floor(gy).astype(np.int64)
    inside = (i >= 0) & (i < H) & (j >= 0) & (j < W)
    start_occ = np.zeros(n, bool)
    start_occ[inside] = g.occupied[i[inside], j[inside]]
    best[start_occ] = 0.0
    rest = np.flatnonzero(~start_occ)
    if rest.size and nf:
        rays = np.zeros((rest.size, 6), np.float32)
        rays[:, 0], rays[:, 1] = gx[rest], gy[rest]
        rays[:, 3], rays[:, 4] = dx[rest], dy[rest]
        ans = scene.cast_rays(o3d.core.Tensor(rays))
        pid = ans["primitive_ids"].numpy().astype(np.int64)
        got = np.isfinite(ans["t_hit"].numpy()) & (pid >= 0) & (pid < nf)
        r, f = rest[got], pid[got]
        vert = axis[f] == 0
        with np.errstate(divide="ignore", invalid="ignore"):
            te = np.where(vert, (line[f] - gx[r]) / dx[r], (line[f] - gy[r]) / dy[r])
            other = np.where(vert, gy[r] + te * dy[r], gx[r] + te * dx[r])
            tol = 1e-9 * (1.0 + np.abs(other))
            ok = np.isfinite(te) & (te >= -1e-9) & (other >= lo[f] - tol) & (other <= lo[f] + 1 + tol)
        best[r[ok]] = np.maximum(te[ok], 0.0)
        face[r[ok]] = axis[f[ok]]
        bad = r[~ok]  # float32 put the hit just off the face (a near-corner graze): cast exactly
        if bad.size:
            best[bad], face[bad] = _cast_numpy(g, gx[bad], gy[bad], dx[bad], dy[bad], Rg)
    return np.minimum(best, Rg), face


_O3D_CACHE: dict = {}


def _o3d_scene(occ: np.ndarray):
    """RaycastingScene of the faces between occupied and free cells (outside the map is free),
    one vertical triangle per face in grid units; with each face's axis, line and start."""
    import hashlib
    key = (occ.shape, hashlib.blake2b(np.packbits(occ), digest_size=16).digest())
    hit = _O3D_CACHE.get(key)
    if hit is None:
        import open3d as o3d
        H, W = occ.shape
        pad = np.zeros((H + 2, W + 2), bool)
        pad[1:-1, 1:-1] = occ
        v = np.argwhere(pad[1:-1, 1:] != pad[1:-1, :-1])   # (i, jj): face x = jj, y in [i, i+1]
        h = np.argwhere(pad[1:, 1:-1] != pad[:-1, 1:-1])   # (ii, j): face y = ii, x in [j, j+1]
        # axis 0: x = line, spans y in [lo, lo+1]; axis 1: y = line, spans x in [lo, lo+1]
        axis = np.r_[np.zeros(len(v)), np.ones(len(h))].astype(np.int8)
        line = np.r_[v[:, 1], h[:, 0]].astype(float)
        lo = np.r_[v[:, 0], h[:, 1]].astype(float)
        # One triangle per face, base at z = -1 and apex at z = +1: its section at z = 0 (the
        # rays' plane) is the face lengthened by eps at both ends, with no triangle edge
        # inside it. Neighbouring faces overlap, so a ray through a corner cannot slip through
        # a float32 crack; a hit on an overhang fails the exact check below and is re-cast.
        eps = 1e-3
        mid = lo + 0.5
        half = 1.0 + 2.0 * eps
        zero = np.zeros_like(line)
        along = np.where(axis == 0, 1, 0)  # the face runs along y when axis == 0

        def pt(u, z):
            xy = np.where(along[:, None] == 1, np.c_[line, u], np.c_[u, line])
            return np.c_[xy, z + zero]

        nf = len(axis)
        V = np.empty((3 * nf, 3), np.float32)
        V[0::3] = pt(mid - half, -1.0)
        V[1::3] = pt(mid + half, -1.0)
        V[2::3] = pt(mid, 1.0)
        T = (np.arange(nf, dtype=np.uint32)[:, None] * 3 + np.arange(3, dtype=np.uint32)).astype(np.uint32)
        scene = o3d.t.geometry.RaycastingScene()
        if nf:
            scene.add_triangles(o3d.core.Tensor(V), o3d.core.Tensor(T))
        hit = (scene, axis, line, lo, nf, o3d)
        if len(_O3D_CACHE) >= 4:
            _O3D_CACHE.pop(next(iter(_O3D_CACHE)))
        _O3D_CACHE[key] = hit
    return hit


_SAFE_CACHE: dict = {}
_SQRT2 = float(np.sqrt(2.0))


def _safe_radius(occ: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per cell, a lower bound (in cells) on the distance from ANY point of the cell to any
    occupied cell: EDT between cell centres minus sqrt(2) (half a diagonal at each end).
    Returned flat with a one-cell border (value 0), together with the occupancy padded by a
    one-cell free border: index (i + 1) * (W + 2) + (j + 1). Cached per occupancy content."""
    import hashlib
    key = (occ.shape, hashlib.blake2b(np.packbits(occ), digest_size=16).digest())
    hit = _SAFE_CACHE.get(key)
    if hit is None:
        from scipy.ndimage import distance_transform_edt
        if occ.any():
            d = distance_transform_edt(~occ)
        else:
            d = np.full(occ.shape, float(sum(occ.shape)) + 2.0)
        safe = np.zeros((occ.shape[0] + 2, occ.shape[1] + 2))
        safe[1:-1, 1:-1] = np.maximum(d - _SQRT2 - 1e-6, 0.0)
        pad = np.zeros(safe.shape, bool)
        pad[1:-1, 1:-1] = occ
        hit = (safe.ravel(), pad.ravel())
        if len(_SAFE_CACHE) >= 8:
            _SAFE_CACHE.pop(next(iter(_SAFE_CACHE)))
        _SAFE_CACHE[key] = hit
    return hit


def _traverse(g: GridView, px, py, dx, dy, ix, iy, t, texit, Rg, entry_face=None, K: int = 2,
              jump: float = 1.5, jumps: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """Exact first-hit distance (in cells) for rays already clipped to the map (t = entry).

    Empty space is skipped by safe jumps (the distance bound of :func:`_safe_radius`: no
    occupied cell within it, so the traversal cannot miss one). Near obstacles, the exact
    Amanatides-Woo traversal runs for K grid-line crossings per axis: every cell a ray enters,
    it enters through a vertical line x = const (crossings t = tMaxX + k tDeltaX) or a
    horizontal one, and the cell entered at a crossing is known in closed form, so the K
    crossings of all such rays are tested at once. Repeat until every ray hit or left.
    (Indices use the padded grids of :func:`_safe_radius`: points on the map's edge, up to
    rounding, index the border instead of needing bound checks.)
    Returns (distance, face): face 0 = entered through a vertical cell face (x = const), 1 =
    horizontal, -1 = no hit or started inside an occupied cell (``entry_face`` gives the face of
    rays that enter the map from outside)."""
    H, W = g.occupied.shape
    safe, occ = _safe_radius(g.occupied)
    S = W + 2
    px1, py1 = px + 1.0, py + 1.0  # padded cell coordinates: floor(p + 1) = padded index
    n = px.size
    best = np.full(n, np.inf)
    face = np.full(n, -1, np.int8)
    # face of the grid line the current point t lies on (a DDA block stops on the next
    # untested crossing; the cell entered there is tested as the next round's start cell)
    pend = np.full(n, -1, np.int8) if entry_face is None else np.asarray(entry_face, np.int8).copy()
    live = np.arange(n)
    sx_all = np.sign(dx).astype(np.int64)
    sy_all = np.sign(dy).astype(np.int64)
    tdx_all = np.where(dx != 0, np.abs(ix), 0.0)  # (no crossings at all: tMax = inf)
    tdy_all = np.where(dy != 0, np.abs(iy), 0.0)
    n0 = max(n, 20000)
    while live.size:
        # few live rays (a small batch, or the tail of long grazing rays) get longer blocks:
        # about the same work per round, far fewer rounds
        Kr = int(min(128, K * max(1.0, np.sqrt(n0 / live.size))))
        kk = np.arange(Kr)
        tl = t[live]
        qx = px1[live] + tl * dx[live]
        qy = py1[live] + tl * dy[live]
        j = qx.astype(np.int64)  # floor, as q >= 0 up to rounding (then the border cell)
        i = qy.astype(np.int64)
        s = safe[i * S + j]
        far = s >= jump
        f = live[far]
        if f.size:
            pend[f] = -1  # every far ray jumps (into free space, off any grid line it was on)
            tf = np.minimum(tl[far] + s[far], texit[f])
            pxf, pyf, dxf, dyf, tef = px1[f], py1[f], dx[f], dy[f], texit[f]
            # skip empty space: keep jumping while the bound allows (rays that got near an
            # obstacle or out of range drop out, and are compacted away once they are many)
            for _ in range(jumps):
                sf = safe[(pyf + tf * dyf).astype(np.int64) * S + (pxf + tf * dxf).astype(np.int64)]
                go = (sf >= jump) & (tf < tef)
                ng = np.count_nonzero(go)
                if ng == 0:
                    break
                if ng < 0.75 * go.size:
                    stop = ~go
                    t[f[stop]] = tf[stop]
                    f, tf, sf, pxf, pyf, dxf, dyf, tef = (
                        a[go] for a in (f, tf, sf, pxf, pyf, dxf, dyf, tef))
                    tf = np.minimum(tf + sf, tef)
                else:
                    tf = np.where(go, np.minimum(tf + sf, tef), tf)
            t[f] = tf
        near = ~far
        if near.any():
            m = live[near]
            qx, qy, j, i, tm = qx[near], qy[near], j[near], i[near], tl[near]
            hit0 = occ[i * S + j]
            best[m[hit0]] = tm[hit0]
            if hit0.any():
                face[m[hit0]] = pend[m[hit0]]
            sx, sy, tdx, tdy = sx_all[m], sy_all[m], tdx_all[m], tdy_all[m]
            with np.errstate(invalid="ignore"):
                tmx = np.where(sx != 0, tm + (j + (sx > 0) - qx) * ix[m], np.inf)
                tmy = np.where(sy != 0, tm + (i + (sy > 0) - qy) * iy[m], np.inf)
            lim = np.minimum(texit[m], best[m])[:, None]
            # x crossings: enter column j + (k+1) sx, row floor(y at the crossing)
            tx = tmx[:, None] + kk[None, :] * tdx[:, None]
            okx = tx < lim
            with np.errstate(invalid="ignore"):
                flat = ((py1[m, None] + tx * dy[m, None]).astype(np.int64) * S
                        + j[:, None] + (kk[None, :] + 1) * sx[:, None])
            hx = okx & occ[np.where(okx, flat, 0)]
            # y crossings: enter row i + (k+1) sy, column floor(x at the crossing)
            ty = tmy[:, None] + kk[None, :] * tdy[:, None]
            oky = ty < lim
            with np.errstate(invalid="ignore"):
                flat = ((i[:, None] + (kk[None, :] + 1) * sy[:, None]) * S
                        + (px1[m, None] + ty * dx[m, None]).astype(np.int64))
            hy = oky & occ[np.where(oky, flat, 0)]
            bx = np.where(hx.any(axis=1), tx[np.arange(m.size), hx.argmax(axis=1)], np.inf)
            by = np.where(hy.any(axis=1), ty[np.arange(m.size), hy.argmax(axis=1)], np.inf)
            cand = np.minimum(bx, by)
            upd = cand < best[m]
            best[m[upd]] = cand[upd]
            face[m[upd]] = np.where(bx[upd] <= by[upd], 0, 1)
            # everything before the next untested crossing is now known
            nx, ny = tmx + Kr * tdx, tmy + Kr * tdy
            t[m] = np.minimum(nx, ny)
            pend[m] = np.where(nx <= ny, 0, 1)
        # a hit is final once every crossing before it has been tested (the two axes advance
        # at different rates, so a hit on one may lie beyond the other's tested crossings)
        done = (best[live] <= t[live]) | (t[live] >= texit[live])
        live = live[~done]
    return np.minimum(best, Rg), face


def _beam_origins(poses: np.ndarray, angles: np.ndarray, sensor_offset):
    poses = as_finite("poses", poses, ndim=2)
    if poses.shape[1] != 3:
        raise ValueError(f"poses: expected (N, 3) rows of (x, y, theta), got {poses.shape}")
    angles = as_finite("angles", angles, ndim=1, nonempty=True)
    x, y, th = poses[:, 0], poses[:, 1], poses[:, 2]
    if sensor_offset is not None:
        xs, ys, ts = as_finite("sensor_offset", sensor_offset, ndim=1)
        c, s = np.cos(th), np.sin(th)
        x, y, th = x + c * xs - s * ys, y + s * xs + c * ys, th + ts
    return x[:, None], y[:, None], th[:, None] + angles[None, :]


def expected_ranges(grid, poses, angles, range_max: float, *, sensor_offset=None,
                    backend: str = "numpy", return_incidence: bool = False):
    """Expected ranges (N, B) for poses (N, 3) of (x, y, theta) and beam angles (B,) relative to
    the sensor, optionally mounted at ``sensor_offset`` = (x, y, theta) in the body frame
    (and the incidence angles, see :func:`cast_rays`)."""
    x, y, th = _beam_origins(poses, angles, sensor_offset)
    return cast_rays(grid, x, y, th, range_max, backend=backend, return_incidence=return_incidence)


def raycast(occupied, resolution, origin, poses, angles, range_max: float, *,
            sensor_offset=None, backend: str = "numpy", return_incidence: bool = False):
    """``expected_ranges`` with the grid given as (occupied, resolution, origin)."""
    return expected_ranges(as_grid(occupied, resolution, origin), poses, angles, range_max,
                           sensor_offset=sensor_offset, backend=backend,
                           return_incidence=return_incidence)


# --------------------------------------------------------------------------------------------
def _slab(p: float, d: float, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Entry / exit ray parameters of the slabs lo <= p + t d < hi (one axis of the slab method)."""
    if d != 0:
        ta, tb = (lo - p) / d, (hi - p) / d
        return np.minimum(ta, tb), np.maximum(ta, tb)
    ok = (p >= lo) & (p < hi)
    return np.where(ok, -np.inf, np.inf), np.where(ok, np.inf, -np.inf)


def cast_ray_reference(grid, x: float, y: float, theta: float, range_max: float) -> float:
    """Brute-force reference for ONE ray: exact ray / axis-aligned box intersection with every
    occupied cell (slab method), nearest entry distance, clipped at ``range_max``."""
    g = as_grid(grid)
    ii, jj = np.nonzero(g.occupied)
    if ii.size == 0:
        return float(range_max)
    res, (ox, oy) = g.resolution, g.origin
    x0, x1 = ox + jj * res, ox + (jj + 1) * res
    y0, y1 = oy + ii * res, oy + (ii + 1) * res
    inside = (x >= x0) & (x < x1) & (y >= y0) & (y < y1)
    if inside.any():
        return 0.0
    txl, txh = _slab(x, np.cos(theta), x0, x1)
    tyl, tyh = _slab(y, np.sin(theta), y0, y1)
    tl = np.maximum(txl, tyl)
    th = np.minimum(txh, tyh)
    hit = (tl <= th) & (th > 0)
    if not hit.any():
        return float(range_max)
    return float(min(max(tl[hit].min(), 0.0), range_max))


# --------------------------------------------------------------------------------------------
# cones (sonar): the nearest occupied point inside the opening angle
# --------------------------------------------------------------------------------------------
_CONE_CACHE: dict = {}


def _boundary_cells(g: GridView):
    """Occupied cells with a free (or off-map) 4-neighbour: (lower-left corners (M, 2) in world
    units, a cKDTree of their centres), cached per occupancy content."""
    import hashlib
    occ = g.occupied
    key = (occ.shape, g.resolution, g.origin, hashlib.blake2b(np.packbits(occ), digest_size=16).digest())
    hit = _CONE_CACHE.get(key)
    if hit is None:
        from scipy.ndimage import gaussian_filter
        from scipy.spatial import cKDTree
        pad = np.zeros((occ.shape[0] + 2, occ.shape[1] + 2), bool)
        pad[1:-1, 1:-1] = occ
        inner = pad[:-2, 1:-1] & pad[2:, 1:-1] & pad[1:-1, :-2] & pad[1:-1, 2:]
        ii, jj = np.nonzero(occ & ~inner)
        res = g.resolution
        lo = np.c_[g.origin[0] + jj * res, g.origin[1] + ii * res]
        tree = cKDTree(lo + 0.5 * res) if lo.size else None
        # surface normals: minus the gradient of the occupancy blurred over 1.5 cells
        # (per cell; axis 0 = rows = y), pointing from occupied into free space
        f = occ.astype(float)
        nx = -gaussian_filter(f, 1.5, order=(0, 1), mode="nearest")
        ny = -gaussian_filter(f, 1.5, order=(1, 0), mode="nearest")
        hit = (lo, tree, nx, ny)
        if len(_CONE_CACHE) >= 4:
            _CONE_CACHE.pop(next(iter(_CONE_CACHE)))
        _CONE_CACHE[key] = hit
    return hit


def cast_cones(grid, x, y, theta, opening: float, range_max: float, *,
               return_incidence: bool = False, chunk: int = 4096):
    """Expected range of a sonar at (x, y) with axis theta (broadcast) and full opening angle
    ``opening`` (< pi): the distance to the nearest occupied point inside the cone
    |bearing - theta| <= opening / 2, clipped at ``range_max`` (Thrun et al. sec. 6.3: a sonar
    measures the nearest obstacle within its cone).

    Exact, not a fan of rays: the nearest point of the union of occupied cells inside the
    (convex) cone lies either on one of the cone's two edge rays (cast exactly with
    :func:`cast_rays`) or is a cell's own nearest point to the apex (the box point clamp(apex))
    lying inside the cone: the distance to a box is convex, so its minimum over box ∩ cone is
    the unconstrained one unless that falls outside the cone, and then it lies on an edge ray.
    Only cells on the boundary of the occupied region can hold it, and only those near the
    sector bounded by the edge/axis rays' ranges are tested (a k-d tree ball query per cone). An apex inside an
    occupied cell has range 0.

    ``return_incidence=True`` also returns the incidence angle in [0, pi/2] between the cone's
    axis and the surface normal at that nearest point (the normal = minus the gradient of the
    occupancy blurred over 1.5 cells, read in the free cell in front of the point); NaN where
    nothing lies within range_max or the apex is inside an obstacle.
    """
    g = as_grid(grid)
    R = positive_scalar("range_max", range_max)
    half = 0.5 * positive_scalar("opening", opening)
    if half >= 0.5 * np.pi:
        raise ValueError(f"opening: must be below pi (a convex cone), got {opening}")
    x, y, theta = _check_poses(x, y, theta)
    shape = x.shape
    x, y, theta = x.ravel(), y.ravel(), theta.ravel()
    z = np.empty(x.size)
    inc = np.empty(x.size)
    if int(chunk) < 1:
        raise ValueError(f"chunk: must be >= 1, got {chunk!r}")
    for lo in range(0, x.size, int(chunk)):
        sl = slice(lo, min(lo + int(chunk), x.size))
        z[sl], inc[sl] = _cones(g, x[sl], y[sl], theta[sl], half, R, return_incidence)
    z = z.reshape(shape)
    return (z, inc.reshape(shape)) if return_incidence else z


def _cones(g: GridView, x, y, th, half, R, want_incidence):
    """:func:`cast_cones` for one chunk of flat cones: (ranges, incidence or NaN)."""
    n = x.size
    lo, tree, nx, ny = _boundary_cells(g)
    res = g.resolution
    # edge rays and the axis: exact casts, their minimum bounds the cone's range
    rays = cast_rays(g, x[:, None], y[:, None], th[:, None] + np.array([-half, 0.0, half]), R)
    k = rays.argmin(axis=1)
    best = rays[np.arange(n), k]
    hx = x + best * np.cos(th + (k - 1) * half)   # nearest point found so far
    hy = y + best * np.sin(th + (k - 1) * half)
    if tree is not None:
        live = np.flatnonzero(best > 0)
        # the sector of radius b = best lies in the circle through the apex and the arc's two
        # ends (centre on the axis at m = b / (2 cos half), radius m): boundary cells whose box
        # can reach the sector have their centre within m + res / sqrt 2 of that centre
        m = best[live] / (2.0 * np.cos(half))
        cx, cy = x[live] + m * np.cos(th[live]), y[live] + m * np.sin(th[live])
        lists = tree.query_ball_point(np.c_[cx, cy], m + 0.7072 * res, return_sorted=False)
        lens = np.fromiter(map(len, lists), np.int64, live.size)
        if lens.sum():
            from itertools import chain
            cell = np.fromiter(chain.from_iterable(lists), np.int64, int(lens.sum()))
            cone = np.repeat(live, lens)
            ax, ay = x[cone], y[cone]
            qx = np.clip(ax, lo[cell, 0], lo[cell, 0] + res)   # the box's nearest point
            qy = np.clip(ay, lo[cell, 1], lo[cell, 1] + res)
            ux, uy = qx - ax, qy - ay
            d = np.hypot(ux, uy)
            c, s = np.cos(th[cone]), np.sin(th[cone])
            inside = (ux * c + uy * s >= d * np.cos(half)) & (d < best[cone])
            if inside.any():
                cone, d, qx, qy = cone[inside], d[inside], qx[inside], qy[inside]
                order = np.lexsort((d, cone))              # per cone, the nearest first
                cone, d, qx, qy = cone[order], d[order], qx[order], qy[order]
                first = np.r_[True, cone[1:] != cone[:-1]]
                w = cone[first]
                best[w], hx[w], hy[w] = d[first], qx[first], qy[first]
    z = np.minimum(best, R)
    inc = np.full(n, np.nan)
    if want_incidence:
        got = (best > 0) & (best < R)
        if got.any():
            inc[got] = _incidence(g, nx, ny, x[got], y[got], th[got], hx[got], hy[got], best[got])
    return z, inc


def _incidence(g: GridView, nx, ny, x, y, th, hx, hy, d):
    """Angle between the cone axis and the surface normal at the hit (hx, hy), the normal read
    half a cell in front of the hit along the line of sight (in free space); where that cell
    has no gradient the line of sight itself stands for the normal."""
    res = g.resolution
    H, W = g.occupied.shape
    ux, uy = (hx - x) / d, (hy - y) / d
    j = np.clip(np.floor((hx - 0.5 * res * ux - g.origin[0]) / res).astype(np.int64), 0, W - 1)
    i = np.clip(np.floor((hy - 0.5 * res * uy - g.origin[1]) / res).astype(np.int64), 0, H - 1)
    mx, my = nx[i, j], ny[i, j]
    norm = np.hypot(mx, my)
    ok = norm > 1e-9
    mx = np.where(ok, mx / np.where(ok, norm, 1.0), -ux)
    my = np.where(ok, my / np.where(ok, norm, 1.0), -uy)
    cos_inc = np.abs(mx * np.cos(th) + my * np.sin(th))
    return np.arccos(np.clip(cos_inc, 0.0, 1.0))


def expected_cone_ranges(grid, poses, angles, opening: float, range_max: float, *,
                         sensor_offsets=None, return_incidence: bool = False):
    """Cone ranges (N, K) for poses (N, 3) and K sonars with axes ``angles`` (K,) in the body
    frame, mounted at ``sensor_offsets`` (K, 2) = body-frame (x, y) of each sonar (default: the
    robot's origin); see :func:`cast_cones`."""
    poses = as_finite("poses", poses, ndim=2)
    if poses.shape[1] != 3:
        raise ValueError(f"poses: expected (N, 3) rows of (x, y, theta), got {poses.shape}")
    angles = as_finite("angles", angles, ndim=1, nonempty=True)
    if sensor_offsets is None:
        off = np.zeros((angles.size, 2))
    else:
        off = as_finite("sensor_offsets", sensor_offsets, ndim=2)
        if off.shape != (angles.size, 2):
            raise ValueError(f"sensor_offsets: expected ({angles.size}, 2), got {off.shape}")
    c, s = np.cos(poses[:, 2:3]), np.sin(poses[:, 2:3])
    x = poses[:, 0:1] + c * off[:, 0] - s * off[:, 1]
    y = poses[:, 1:2] + s * off[:, 0] + c * off[:, 1]
    return cast_cones(grid, x, y, poses[:, 2:3] + angles, opening, range_max,
                      return_incidence=return_incidence)


# --------------------------------------------------------------------------------------------
class ExpectedRangeTable:
    """Precomputed expected ranges over (free cell, theta bin) — the lookup table that makes the
    beam model affordable for many particles / poses (Thrun et al. sec. 6.3.4 / 6.3.5).

    Stored for every free cell centre (x = ox + (j + 1/2) res, ...) and ``n_theta`` bin centres
    theta_k = 2 pi k / n_theta, as ``dtype`` (float32 by default; uint16 quantises ranges to
    range_max / 65535). Building raises ValueError if the table would exceed ``max_bytes``.
    ``lookup`` is nearest-cell (or bilinear over the four surrounding free cell centres) and
    nearest theta bin; poses outside the free cells of the table are cast directly.
    """

    def __init__(self, grid, range_max: float, n_theta: int = 360, *, free=None,
                 dtype=np.float32, max_bytes: int = 512 * 2 ** 20, chunk: int = 1 << 18,
                 progress: bool = True, backend: str = "numpy") -> None:
        self.grid = as_grid(grid)
        self.range_max = positive_scalar("range_max", range_max)
        if int(n_theta) != n_theta or n_theta < 1:
            raise ValueError(f"n_theta: must be an integer >= 1, got {n_theta!r}")
        self.n_theta = int(n_theta)
        occ = self.grid.occupied
        if free is None:
            if hasattr(grid, "free") and callable(grid.free):
                free = grid.free()
            else:
                free = ~occ
        free = np.asarray(free, dtype=bool) & ~occ
        if free.shape != occ.shape:
            raise ValueError(f"free: shape {free.shape} differs from the grid's {occ.shape}")
        self.dtype = np.dtype(dtype)
        if self.dtype not in (np.dtype(np.float32), np.dtype(np.float64), np.dtype(np.uint16)):
            raise ValueError(f"dtype: expected float32, float64 or uint16, got {self.dtype}")
        ci, cj = np.nonzero(free)
        nbytes = ci.size * self.n_theta * self.dtype.itemsize
        if nbytes > max_bytes:
            raise ValueError(
                f"ExpectedRangeTable: {ci.size} free cells x {self.n_theta} theta bins x "
                f"{self.dtype.itemsize} B = {nbytes / 2**20:.0f} MiB exceeds max_bytes="
                f"{max_bytes / 2**20:.0f} MiB; use fewer theta bins, dtype=uint16 or a coarser grid")
        self.index = np.full(occ.shape, -1, dtype=np.int64)
        self.index[ci, cj] = np.arange(ci.size)
        self.nbytes = nbytes
        res, (ox, oy) = self.grid.resolution, self.grid.origin
        cx = ox + (cj + 0.5) * res
        cy = oy + (ci + 0.5) * res
        self.bin_width = 2.0 * np.pi / self.n_theta
        thetas = np.arange(self.n_theta) * self.bin_width
        self.table = np.empty((ci.size, self.n_theta), dtype=self.dtype)
        rows_per_chunk = max(1, int(chunk) // self.n_theta)
        it = range(0, ci.size, rows_per_chunk)
        if progress and ci.size > rows_per_chunk:
            from tqdm import tqdm
            it = tqdm(it, desc="expected-range table", unit="chunk", leave=False)
        for lo in it:
            sl = slice(lo, min(lo + rows_per_chunk, ci.size))
            z = cast_rays(self.grid, cx[sl, None], cy[sl, None], thetas[None, :], self.range_max,
                          backend=backend)
            self.table[sl] = self._encode(z)

    def _encode(self, z: np.ndarray) -> np.ndarray:
        if self.dtype == np.uint16:
            return np.round(z / self.range_max * 65535.0).astype(np.uint16)
        return z.astype(self.dtype)

    def _decode(self, v: np.ndarray) -> np.ndarray:
        if self.dtype == np.uint16:
            return v.astype(float) * (self.range_max / 65535.0)
        return v.astype(float)

    def lookup(self, x, y, theta, *, interpolation: str = "nearest") -> np.ndarray:
        """Expected ranges for rays (x, y, theta) (broadcast): table lookup, direct cast where
        the start is not a free cell of the table. ``interpolation``: "nearest" or "bilinear"."""
        if interpolation not in ("nearest", "bilinear"):
            raise ValueError(f"interpolation: expected 'nearest' or 'bilinear', got {interpolation!r}")
        x, y, theta = np.broadcast_arrays(as_finite("x", x), as_finite("y", y), as_finite("theta", theta))
        shape = x.shape
        x, y, theta = x.ravel(), y.ravel(), theta.ravel()
        res, (ox, oy) = self.grid.resolution, self.grid.origin
        H, W = self.index.shape
        k = np.rint(theta / self.bin_width).astype(np.int64) % self.n_theta
        fx, fy = (x - ox) / res, (y - oy) / res
        j, i = np.floor(fx).astype(np.int64), np.floor(fy).astype(np.int64)
        inmap = (i >= 0) & (i < H) & (j >= 0) & (j < W)
        row = np.full(x.size, -1, dtype=np.int64)
        row[inmap] = self.index[i[inmap], j[inmap]]
        out = np.empty(x.size)
        ok = row >= 0
        out[ok] = self._decode(self.table[row[ok], k[ok]])
        if interpolation == "bilinear" and ok.any():
            # four surrounding cell centres; only where all four are in the table
            u, v = fx - 0.5, fy - 0.5
            j0, i0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
            a, b = u - j0, v - i0
            inner = ok & (j0 >= 0) & (j0 + 1 < W) & (i0 >= 0) & (i0 + 1 < H)
            q = np.flatnonzero(inner)
            rows = np.stack([self.index[i0[q], j0[q]], self.index[i0[q], j0[q] + 1],
                             self.index[i0[q] + 1, j0[q]], self.index[i0[q] + 1, j0[q] + 1]])
            full = (rows >= 0).all(axis=0)
            q, rows = q[full], rows[:, full]
            kk = k[q]
            vals = self._decode(self.table[rows, kk[None, :]])
            aq, bq = a[q], b[q]
            out[q] = ((1 - aq) * (1 - bq) * vals[0] + aq * (1 - bq) * vals[1]
                      + (1 - aq) * bq * vals[2] + aq * bq * vals[3])
        if not ok.all():
            m = ~ok
            out[m] = cast_rays(self.grid, x[m], y[m], theta[m], self.range_max)
        return out.reshape(shape)

    def expected_ranges(self, poses, angles, *, sensor_offset=None,
                        interpolation: str = "nearest") -> np.ndarray:
        """Table version of :func:`expected_ranges`: (N, 3) poses x (B,) angles -> (N, B)."""
        x, y, th = _beam_origins(poses, angles, sensor_offset)
        return self.lookup(x, y, th, interpolation=interpolation)


__all__ = ["GridView", "as_grid", "cast_rays", "expected_ranges", "raycast",
           "cast_ray_reference", "ExpectedRangeTable", "cast_cones", "expected_cone_ranges"]
