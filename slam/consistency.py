"""Map consistency without ground truth: ray-traced contradictions between scans far apart in time.

A map whose loop was not closed shows its error as doubled walls: where one pass through a
corridor saw a wall, another pass (minutes later) looked straight through the same place. The
score counts exactly that:

    for every used scan i and every beam end point e of it (world frame, optimised pose):
        F(c) = rays of scans j with |t_j - t_i| >= gap that passed through cell c (free),
        H(c) = end points of those scans in c (hits)
        e is *tested*       if F(c_e) + H(c_e) >= min_views
        e *contradicts*     if tested and F(c_e) > H(c_e)   (the far-in-time scans saw c free)
    map_inconsistency = contradicting / tested

Free space is carved only where the ray is at least ``surface_margin`` away from the surface it
hit (the line through its end point along the scan's local surface tangent): a ray grazing a
wall at angle a stops carving d / sin(a) before its end, so a straight wall is never carved by
the rays that see it, and map errors below ``surface_margin`` are not counted. "Far apart in
time": scans are grouped into blocks of ``gap`` seconds; block b is compared with every block
except b - 1, b, b + 1 (so |t_j - t_i| >= gap, and the local front end's own consistency
does not count). Dynamic objects (people, doors) contradict in any map: the score of a
consistent map is small but not zero; a loop left open raises it.

Vectorised: per block, the samples of all rays of its scans (numpy repeat/arange), unique cells
per scan, counts by bincount; end points tested by one gather per block.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass

import numpy as np

from factors.validate import as_finite, positive_scalar
from slam.datasets.carmen import LaserScan


@dataclass
class ConsistencyConfig:
    resolution: float = 0.1         # cell (m)
    surface_margin: float = 0.2     # no free space this close to the surface a ray hit (m)
    gap: float = 30.0               # "far apart in time" (s): the block length
    usable_range: float = 20.0      # beams at or beyond min(max range, this) are ignored (m)
    min_views: int = 2              # an end point is tested if its cell was seen this often by far scans
    kf_distance: float = 0.2        # use a scan after this much motion since the last used one (m) ...
    kf_angle: float = 0.2           # ... or this much rotation (rad)


@dataclass
class ConsistencyReport:
    inconsistency: float       # contradicting / tested end points (nan if nothing was tested)
    contradicting: int
    tested: int
    end_points: int            # end points of the used scans
    scans_used: int
    points: np.ndarray         # (end_points, 2) world end points
    contradicts: np.ndarray    # (end_points,) bool
    tested_mask: np.ndarray    # (end_points,) bool


def select_scans(poses: np.ndarray, distance: float, angle: float) -> np.ndarray:
    """Indices of the scans that moved >= distance or turned >= angle since the last kept one."""
    keep = [0]
    last = poses[0]
    for i in range(1, len(poses)):
        d = poses[i] - last
        if np.hypot(d[0], d[1]) >= distance or abs((d[2] + np.pi) % (2 * np.pi) - np.pi) >= angle:
            keep.append(i)
            last = poses[i]
    return np.array(keep, dtype=np.intp)


def _rays(scan: LaserScan, pose: np.ndarray, cfg: ConsistencyConfig):
    """World end points (n, 2), sensor origin (2,), unit directions (n, 2) and the free length
    (n,) of the scan's hit beams: the ray stops surface_margin / sin(incidence) before its end."""
    rmax = min(scan.max_range, cfg.usable_range)
    r, a = scan.ranges, scan.angles
    hit = (r < rmax) & (r > 0.05)
    th = pose[2] + a
    d = np.stack([np.cos(th), np.sin(th)], axis=1)
    e = pose[:2] + r[:, None] * d
    # local surface tangent from the neighbouring end points (one-sided at gaps and scan ends)
    nxt = np.r_[np.arange(1, r.size), r.size - 1]
    prv = np.r_[0, np.arange(r.size - 1)]
    nxt = np.where(hit[nxt], nxt, np.arange(r.size))
    prv = np.where(hit[prv], prv, np.arange(r.size))
    tang = e[nxt] - e[prv]
    norm = np.hypot(tang[:, 0], tang[:, 1])
    sin_inc = np.abs(d[:, 0] * tang[:, 1] - d[:, 1] * tang[:, 0]) / np.where(norm > 0, norm, 1.0)
    sin_inc = np.where(norm > 0, sin_inc, 0.0)        # isolated hit: no tangent, carve nothing
    margin = cfg.surface_margin / np.maximum(sin_inc, 1e-6)
    free = np.maximum(r - margin, 0.0)
    return e[hit], pose[:2], d[hit], free[hit]


def _cells(xy: np.ndarray, origin: np.ndarray, res: float, shape: tuple[int, int]) -> np.ndarray:
    ij = np.floor((xy - origin) / res).astype(np.int64)
    return ij[:, 1] * shape[1] + ij[:, 0]


def _dense(sparse: dict, ncell: int) -> np.ndarray:
    """Sum over blocks of sparse (cells, counts) as one dense count per cell."""
    out = np.zeros(ncell, dtype=np.int32)     # a 500 m x 500 m building at 0.1 m: 100 MB
    for u, n in sparse.values():
        out[u] += n
    return out


def _lookup(sparse: tuple[np.ndarray, np.ndarray], c: np.ndarray) -> np.ndarray:
    """Counts of cells c in a block's sorted sparse (cells, counts); 0 where absent."""
    u, n = sparse
    if u.size == 0:
        return np.zeros(c.size, dtype=np.int64)
    k = np.minimum(np.searchsorted(u, c), u.size - 1)
    return np.where(u[k] == c, n[k], 0)


def inconsistency_report(scans: list[LaserScan], poses, config: ConsistencyConfig | None = None,
                         progress: bool = False) -> ConsistencyReport:
    """Ray-traced contradictions of the map made by ``scans`` at ``poses`` (N, 3, world frame of
    each scan's laser, as the poses of a CARMEN log / `sensor-slam laser --trajectory`)."""
    cfg = config or ConsistencyConfig()
    P = as_finite("poses", poses, ndim=2, nonempty=True)
    if P.shape[1] != 3:
        raise ValueError(f"poses: expected shape (N, 3), got {P.shape}")
    if len(scans) != len(P):
        raise ValueError(f"mismatched lengths: scans={len(scans)}, poses={len(P)}")
    res = positive_scalar("resolution", cfg.resolution)
    positive_scalar("gap", cfg.gap)
    times = np.array([s.time for s in scans], dtype=float)
    if not np.isfinite(times).all():
        raise ValueError(f"scans: non-finite timestamp at index {int(np.flatnonzero(~np.isfinite(times))[0])}")
    idx = select_scans(P, cfg.kf_distance, cfg.kf_angle)
    rays = [_rays(scans[i], P[i], cfg) for i in idx]
    block = np.floor((times[idx] - times[idx].min()) / cfg.gap).astype(np.int64)
    ends_all = [r[0] for r in rays]
    pts = np.concatenate(ends_all) if ends_all else np.zeros((0, 2))
    if pts.shape[0] == 0:
        raise ValueError("scans: no beam end point within the usable range")
    lo = np.minimum(pts.min(axis=0), P[idx, :2].min(axis=0)) - 2 * res
    hi = np.maximum(pts.max(axis=0), P[idx, :2].max(axis=0)) + 2 * res
    shape = (int(np.ceil((hi[1] - lo[1]) / res)) + 1, int(np.ceil((hi[0] - lo[0]) / res)) + 1)
    ncell = shape[0] * shape[1]
    blocks = np.unique(block)
    step = 0.5 * res
    free_b, hit_b = {}, {}
    it = blocks
    if progress and len(blocks) > 5:
        from tqdm import tqdm
        it = tqdm(blocks, desc="map consistency", unit="block", file=sys.stderr)
    for b in it:
        members = np.flatnonzero(block == b)
        f_cells, h_cells = [], []
        for m in members:   # per scan: all its rays at once (unique cells per scan)
            e, o, d, free = rays[m]
            h_cells.append(np.unique(_cells(e, lo, res, shape)))
            n = np.ceil(free / step).astype(np.int64)
            total = int(n.sum())
            if total:
                beam = np.repeat(np.arange(n.size), n)
                t = (np.arange(total) - np.repeat(np.cumsum(n) - n, n)) * step
                f_cells.append(np.unique(_cells(o + t[:, None] * d[beam], lo, res, shape)))
        free_b[b] = np.unique(np.concatenate(f_cells) if f_cells else np.zeros(0, np.int64), return_counts=True)
        hit_b[b] = np.unique(np.concatenate(h_cells), return_counts=True)
    free_tot = _dense(free_b, ncell)
    hit_tot = _dense(hit_b, ncell)
    contradicts, tested = [], []
    for m, e in enumerate(ends_all):
        c = _cells(e, lo, res, shape)
        near = [k for k in (block[m] - 1, block[m], block[m] + 1) if k in free_b]
        F = free_tot[c] - sum(_lookup(free_b[k], c) for k in near)
        H = hit_tot[c] - sum(_lookup(hit_b[k], c) for k in near)
        t = F + H >= cfg.min_views
        tested.append(t)
        contradicts.append(t & (F > H))
    contradicts = np.concatenate(contradicts)
    tested = np.concatenate(tested)
    nt, nc = int(tested.sum()), int(contradicts.sum())
    return ConsistencyReport(nc / nt if nt else float("nan"), nc, nt, int(pts.shape[0]), int(idx.size),
                             pts, contradicts, tested)


def map_inconsistency(scans: list[LaserScan], poses, config: ConsistencyConfig | None = None,
                      progress: bool = False) -> float:
    """Share of tested beam end points that fall in cells which scans far apart in time saw as
    free (see the module docstring); ~0 for a consistent map, larger with doubled walls."""
    return inconsistency_report(scans, poses, config, progress).inconsistency
