"""Map consistency without ground truth: ray-traced contradictions between scans far apart in time.

A map whose loop was not closed shows its error as doubled walls: where one pass through a
corridor saw a wall, another pass (minutes later) looked straight through the same place. The
score counts exactly that:

    for every used scan i and every beam end point e of it (world frame, optimised pose):
        F(c) = rays of scans j with |t_j - t_i| >= gap that passed through cell c (free),
        H(c) = end points of those scans in c (hits)
        e is *tested*       if F(c_e) + H(c_e) >= min_views and the scans of its own time do
                            not contradict it (the same test below with the scans of its own
                            and the two neighbouring blocks, the ones F and H leave out)
        e *contradicts*     if tested and F(c) > H(c) for c = c_e and the four cells of its
                            3-sigma cross (the far-in-time scans saw all of them free)
    map_inconsistency = contradicting / tested

A map fault is a wall the scans of one time agree on and another pass, minutes later, looked
through. An end point that the scans of its own time already looked through (its whole 3-sigma
cross) is no evidence about the map: a person walking, a see-through railing or glass pane
(returns at some incidences, rays through it at others), a stray short reading. MIT CSAIL's
atrium and lobby (BENCHMARKS.md, "Map consistency"); ``own_time_test=False``: the score before
that test. The price: a front-end jump inside one block, whose scans then contradict each other,
is not tested either (the score never compared scans of one time).

Each end point is only as exact as its beam (uncertainty of one return, 3 sigma as the
convention, nothing tuned on a map): along the ray the range noise sigma_hit (the scan model's)
and, at incidence angle a to the local surface normal, the depth spread inside the beam's
footprint w = r * dphi (dphi: the log's own angular resolution), uniform over w tan(a); across the
ray the footprint itself, uniform over w:

    sigma_along^2  = sigma_hit^2 + (w tan a)^2 / 12,      sigma_across^2 = w^2 / 12

A ray carves free space only up to 3 sigma_along before its own end point, and an end point
contradicts only if the far scans saw its whole 3-sigma cross as free (its cell and the four
cells 3 sigma_along / 3 sigma_across from it along and across its ray): two surfaces count as
contradicting only when they lie further apart than both their beams can explain. On long
beams at grazing incidence (1 deg beams are 0.26 m wide at 15 m) that tolerance grows as the
physics says, on short beams it shrinks to 3 sigma_hit. "Far apart in
time": scans are grouped into blocks of ``gap`` seconds; block b is compared with every block
except b - 1, b, b + 1 (so |t_j - t_i| >= gap, and the local front end's own consistency
does not count). Objects moved between passes (chairs, doors left open) contradict in any
map: the score of a consistent map is small but not zero; a loop left open raises it.

Vectorised: per block, the samples of all rays of its scans (numpy repeat/arange), unique cells
per scan, counts by bincount; end points tested by one gather per scan (5 cells each).
"""
from __future__ import annotations

import sys
from dataclasses import dataclass

import numpy as np

from factors.validate import as_finite, positive_scalar
from slam.datasets.carmen import LaserScan
from slam.frontend2d import FrontEndConfig, beam_width, end_point_sigmas  # noqa: F401 (re-exported)


@dataclass
class ConsistencyConfig:
    resolution: float = 0.1         # cell (m)
    sigma_hit: float = FrontEndConfig.sigma   # range noise of one return (m): the scan model's
    k_sigma: float = 3.0            # an end point is uncertain by this many sigmas (the convention)
    surface_margin: float | None = None   # None: the beam's uncertainty above. A number (m): the
                                          # former fixed rule (no free space this close to the
                                          # surface a ray hit, one cell tested per end point)
    gap: float = 30.0               # "far apart in time" (s): the block length
    usable_range: float = 20.0      # beams at or beyond min(max range, this) are ignored (m)
    min_views: int = 2              # an end point is tested if its cell was seen this often by far scans
    own_time_test: bool = True      # ... and the scans of its own time do not contradict it (False:
                                    # the score before issue 9's MIT CSAIL diagnosis)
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
    times: np.ndarray          # (end_points,) time of each end point's scan (s)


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
    """World end points (n, 2), sensor origin (2,), unit directions (n, 2), the free length (n,)
    and the k-sigma half axes (along, across the ray; n each) of the scan's hit beams."""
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
    cos_inc = np.abs(d[:, 0] * tang[:, 1] - d[:, 1] * tang[:, 0]) / np.where(norm > 0, norm, 1.0)
    cos_inc = np.where(norm > 0, cos_inc, 0.0)        # isolated hit: no tangent, carve nothing
    if cfg.surface_margin is not None:                # the former fixed margin along the normal
        free = np.maximum(r - cfg.surface_margin / np.maximum(cos_inc, 1e-6), 0.0)
        zero = np.zeros(int(hit.sum()))
        return e[hit], pose[:2], d[hit], free[hit], zero, zero
    along, across = end_point_sigmas(r, cos_inc, beam_width(scan), cfg.sigma_hit)
    k_along = np.minimum(cfg.k_sigma * along, r)
    free = r - k_along
    return e[hit], pose[:2], d[hit], free[hit], k_along[hit], cfg.k_sigma * across[hit]


def _cells(xy: np.ndarray, origin: np.ndarray, res: float, shape: tuple[int, int]) -> np.ndarray:
    """Flat cell index of world points xy (rows = y); points off the grid go to its border
    cells (never seen, so never free)."""
    ij = np.floor((xy - origin) / res).astype(np.int64)
    return np.clip(ij[:, 1], 0, shape[0] - 1) * shape[1] + np.clip(ij[:, 0], 0, shape[1] - 1)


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
    positive_scalar("sigma_hit", cfg.sigma_hit)
    positive_scalar("k_sigma", cfg.k_sigma)
    times = np.array([s.time for s in scans], dtype=float)
    if not np.isfinite(times).all():
        raise ValueError(f"scans: non-finite timestamp at index {int(np.flatnonzero(~np.isfinite(times))[0])}")
    idx = select_scans(P, cfg.kf_distance, cfg.kf_angle)
    rays = [_rays(scans[i], P[i], cfg) for i in idx]
    block = np.floor((times[idx] - times[idx].min()) / cfg.gap).astype(np.int64)
    pts = np.concatenate([r[0] for r in rays])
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
            e, o, d, free = rays[m][:4]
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
    for m, (e, _, d, _, k_along, k_across) in enumerate(rays):
        # the end point and its 3-sigma cross: along the ray (both ways) and across it
        across = d[:, ::-1] * np.array([-1.0, 1.0])
        crosses = np.stack([e, e - k_along[:, None] * d, e + k_along[:, None] * d,
                            e - k_across[:, None] * across, e + k_across[:, None] * across])
        c = _cells(crosses.reshape(-1, 2), lo, res, shape)
        near = [k for k in (block[m] - 1, block[m], block[m] + 1) if k in free_b]
        F_near = sum(_lookup(free_b[k], c) for k in near).reshape(5, -1)
        H_near = sum(_lookup(hit_b[k], c) for k in near).reshape(5, -1)
        F = free_tot[c].reshape(5, -1) - F_near
        H = hit_tot[c].reshape(5, -1) - H_near
        t = F[0] + H[0] >= cfg.min_views
        if cfg.own_time_test:
            t &= ~(F_near > H_near).all(axis=0)
        tested.append(t)
        contradicts.append(t & (F > H).all(axis=0))
    contradicts = np.concatenate(contradicts)
    tested = np.concatenate(tested)
    nt, nc = int(tested.sum()), int(contradicts.sum())
    point_times = np.repeat(times[idx], [r[0].shape[0] for r in rays])
    return ConsistencyReport(nc / nt if nt else float("nan"), nc, nt, int(pts.shape[0]), int(idx.size),
                             pts, contradicts, tested, point_times)


def map_inconsistency(scans: list[LaserScan], poses, config: ConsistencyConfig | None = None,
                      progress: bool = False) -> float:
    """Share of tested beam end points that fall in cells which scans far apart in time saw as
    free (see the module docstring); ~0 for a consistent map, larger with doubled walls."""
    return inconsistency_report(scans, poses, config, progress).inconsistency


def breakdown(report: ConsistencyReport, scan_times, scans_per_bin: int = 250,
              cell: float = 20.0) -> tuple[list[dict], list[dict]]:
    """Where the contradictions are: (per bin of ``scans_per_bin`` consecutive scans, of the scan
    each end point belongs to; per square region of ``cell`` m of the map, most contradictions
    first), each a dict of tested / contradicting end points, rate = contradicting / tested and
    share = contradicting / all contradicting. ``scan_times``: the time of every scan (the
    report's ``times`` are those of the used scans)."""
    t = as_finite("scan_times", scan_times, ndim=1, nonempty=True)
    if scans_per_bin < 1:
        raise ValueError(f"scans_per_bin: must be >= 1, got {scans_per_bin}")
    positive_scalar("cell", cell)
    scan = np.clip(np.searchsorted(t, report.times - 1e-9), 0, t.size - 1)
    total = max(report.contradicting, 1)

    def row(mask: np.ndarray, **key) -> dict:
        nt, nc = int(report.tested_mask[mask].sum()), int(report.contradicts[mask].sum())
        return {**key, "tested": nt, "contradicting": nc, "rate": nc / nt if nt else float("nan"),
                "share": nc / total}

    by_scans = [row((scan >= a) & (scan < a + scans_per_bin), first=a, last=min(a + scans_per_bin, t.size) - 1)
                for a in range(0, t.size, scans_per_bin)]
    ij = np.floor(report.points / cell).astype(np.int64)
    keys, inv = np.unique(ij, axis=0, return_inverse=True)
    inv = inv.ravel()
    by_region = [row(inv == k, x=float(keys[k, 0] * cell), y=float(keys[k, 1] * cell)) for k in range(len(keys))]
    by_region.sort(key=lambda r: -r["contradicting"])
    return by_scans, by_region
