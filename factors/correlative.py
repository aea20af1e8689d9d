"""Multi-resolution branch-and-bound correlative scan matching over a ScoreGrid.

Olson (2009), "Real-time correlative scan matching", sec. IV (multi-resolution search), and
Hess et al. (2016), "Real-time loop closure in 2D LIDAR SLAM", sec. V.C (Cartographer's fast
correlative scan matcher): the same lattice as the exhaustive
:func:`factors.scan.correlative_search` (one-cell x/y steps, ``step_th`` rotations) and the same
score

    s(theta, o) = sum_k L[c_k(theta) + o]          (L = ScoreGrid table of log p(d), c_k the cell
                                                     of beam k's end point, o an integer cell shift)

but searched depth-first with upper bounds. Level h of :class:`MultiResolutionGrid` holds the
max-pooled table

    M_h[i, j] = max { L[i + a, j + b] : 0 <= a, b < 2^h }         (Hess et al. eq. 14)

so that a node (theta, o, h), which stands for the 2^h x 2^h shifts o + [0, 2^h)^2, has the bound

    s(theta, o') <= sum_k M_h[c_k(theta) + o]      for every o' of the node     (eq. 15)

A node whose bound does not beat the best score found so far (the incumbent) is pruned; the
others are split into their four children. Hess et al. run this depth first, one node at a time
(cheap in C++); here each level is branched for all surviving nodes at once (one numpy gather
over nodes x beams), and the incumbent comes from a greedy depth-first descent from the most
promising node of every level. Level 0 is L itself, so a leaf's bound is its exact score and
the result is the exhaustive search's optimum (the same sums, so the same score), at a small
fraction of its cost for large windows (benchmarks/loop_matcher.py).
"""
from __future__ import annotations

import numpy as np

from factors.scan import ScoreGrid, _pose_tuple, cells_inside, check_search_args, shifted_cells
from factors.validate import as_finite


class MultiResolutionGrid:
    """Max-pooled copies of a ScoreGrid's table, widths 1, 2, 4, ..., 2^(levels-1) cells.

    Built once per map / submap (``levels`` tables of the grid's size); cells past the table's
    upper edges pool as the table's minimum (they are never a candidate's cell).
    """

    def __init__(self, grid: ScoreGrid, levels: int) -> None:
        if not isinstance(grid, ScoreGrid):
            raise TypeError(f"grid: expected a factors.scan.ScoreGrid, got {type(grid).__name__}")
        if isinstance(levels, bool) or int(levels) != levels or levels < 1:
            raise ValueError(f"levels: must be an integer >= 1, got {levels!r}")
        self.grid = grid
        self.levels = int(levels)
        h, w = grid.table.shape
        fill = float(grid.table.min())
        tables = [grid.table]
        for lev in range(1, self.levels):
            half = 1 << (lev - 1)
            q = np.full((h + half, w + half), fill)
            q[:h, :w] = tables[-1]
            tables.append(np.maximum(np.maximum(q[:h, :w], q[half:, :w]),
                                     np.maximum(q[:h, half:], q[half:, half:])))
        self.flat = [np.ascontiguousarray(t).ravel() for t in tables]


def _lattice_cells(grid: ScoreGrid, pts: np.ndarray, cx: float, cy: float,
                   ths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row and column (T, n) of every point's cell at each theta, as in
    :func:`factors.scan.lattice_scores` (same arithmetic, so the same cells)."""
    inv = 1.0 / grid.res
    c = np.array([np.cos(th) for th in ths])[:, None]
    s = np.array([np.sin(th) for th in ths])[:, None]
    wx = c * pts[:, 0] - s * pts[:, 1] + cx
    wy = s * pts[:, 0] + c * pts[:, 1] + cy
    return np.floor((wy - grid.origin[1]) * inv).astype(np.intp), np.floor((wx - grid.origin[0]) * inv).astype(np.intp)


class _Search:
    """Bounds of lattice nodes (theta index t, first cell shift oy, ox, level) over one scan."""

    CHUNK = 1 << 21   # gathered cells per numpy call (bounds memory)

    def __init__(self, mrgrid: MultiResolutionGrid, cells: tuple[np.ndarray, np.ndarray], lim: int, box=None) -> None:
        self.flat, self.lim, self.w, self.grid = mrgrid.flat, lim, mrgrid.grid.w, mrgrid.grid
        self.i, self.j = cells
        self.inside = cells_inside(self.grid, self.i, self.j, lim)
        self.box = box      # [(t_lo, t_hi, y_lo, y_hi, x_lo, x_hi), ...] lattice index boxes left out, or None
        self.nodes = 0

    def cells(self, t: np.ndarray, oy: np.ndarray, ox: np.ndarray) -> np.ndarray:
        """Flat index (nodes, n) of cell (i + oy, j + ox) of every point, clamped to the table
        (:func:`factors.scan.shifted_cells`; a max-pooled table's border cell bounds every cell
        beyond it, since the table's border is the floor score)."""
        return shifted_cells(self.grid, self.i[t], self.j[t], oy, ox, self.inside)

    def bounds(self, lev: int, t: np.ndarray, oy: np.ndarray, ox: np.ndarray) -> np.ndarray:
        """sum_k M_lev[c_k(theta_t) + (oy, ox)] for every node (eq. 15), vectorised; -inf for a
        node whose shifts all lie in the left-out box (a maximum over the rest is still bounded
        by the node's bound, so partly left-out nodes keep theirs)."""
        out = np.empty(t.size)
        step = max(1, self.CHUNK // self.i.shape[1])
        for a in range(0, t.size, step):
            b = a + step
            out[a:b] = self.flat[lev][self.cells(t[a:b], oy[a:b], ox[a:b])].sum(axis=1)
        self.nodes += t.size
        for t0, t1, y0, y1, x0, x1 in self.box or ():
            w = (1 << lev) - 1
            out[(t >= t0) & (t <= t1) & (oy >= y0) & (oy + w <= y1) & (ox >= x0) & (ox + w <= x1)] = -np.inf
        return out

    def children(self, lev: int, t, oy, ox):
        """The children (level lev - 1) of nodes at level lev that hold a shift within the window."""
        half = 1 << (lev - 1)
        cy = np.concatenate([oy, oy, oy + half, oy + half])
        cx = np.concatenate([ox, ox + half, ox, ox + half])
        ok = (cy <= self.lim) & (cx <= self.lim)
        return np.tile(t, 4)[ok], cy[ok], cx[ok]

    def descend(self, lev: int, t: int, oy: int, ox: int) -> tuple[float, tuple[int, int, int]]:
        """Follow the best child down to a leaf: (its exact score, (t, oy, ox))."""
        tt, yy, xx = np.array([t]), np.array([oy]), np.array([ox])
        while lev > 0:
            tt, yy, xx = self.children(lev, tt, yy, xx)
            lev -= 1
            v = self.bounds(lev, tt, yy, xx)
            k = int(np.argmax(v))
            tt, yy, xx = tt[k:k + 1], yy[k:k + 1], xx[k:k + 1]
        return float(v[k]), (int(tt[0]), int(yy[0]), int(xx[0]))


def _left_out(exclude, cx: float, cy: float, ths: np.ndarray, res: float):
    """Lattice index boxes [(t_lo, t_hi, y_lo, y_hi, x_lo, x_hi), ...] of the poses within ``exclude`` =
    (pose, half_xy, half_th): |x - pose_x|, |y - pose_y| <= half_xy and |theta - pose_theta| <= half_th;
    or a list of such triples (every box left out: the k-th best place after k - 1 others)."""
    if exclude is None:
        return None
    triples = exclude if isinstance(exclude, list) else [exclude]
    boxes = [b for b in (_left_out_box(e, cx, cy, ths, res) for e in triples) if b is not None]
    return boxes or None


def _left_out_box(exclude, cx: float, cy: float, ths: np.ndarray, res: float):
    """One box of :func:`_left_out` (None if no theta of the lattice lies within it)."""
    if len(exclude) != 3:
        raise ValueError(f"exclude: expected (pose, half_xy, half_th), got {exclude!r}")
    px, py, pth = _pose_tuple(as_finite("exclude pose", exclude[0], ndim=1))
    hxy = float(as_finite("exclude half_xy", exclude[1], nonnegative=True, ndim=0))
    hth = float(as_finite("exclude half_th", exclude[2], nonnegative=True, ndim=0))
    inside = np.flatnonzero(np.abs(np.angle(np.exp(1j * (ths - pth)))) <= hth)
    if not inside.size:
        return None
    return (int(inside[0]), int(inside[-1]),
            int(np.ceil((py - hxy - cy) / res - 1e-9)), int(np.floor((py + hxy - cy) / res + 1e-9)),
            int(np.ceil((px - hxy - cx) / res - 1e-9)), int(np.floor((px + hxy - cx) / res + 1e-9)))


def search_with_stats(mrgrid: MultiResolutionGrid, points, center, *, window_xy: float, window_th: float,
                      step_th: float, min_score: float = -np.inf, exclude=None) -> tuple[np.ndarray, float, dict]:
    """:func:`branch_and_bound_search` plus counters: ``nodes`` (bounds evaluated, leaves
    included) and ``lattice`` (poses of the exhaustive lattice)."""
    if not isinstance(mrgrid, MultiResolutionGrid):
        raise TypeError(f"mrgrid: expected a MultiResolutionGrid, got {type(mrgrid).__name__}")
    pts, window_xy, window_th, step_th = check_search_args(points, window_xy, window_th, step_th)
    min_score = float(min_score)
    if np.isnan(min_score) or min_score == np.inf:
        raise ValueError(f"min_score: must be a number or -inf, got {min_score}")
    g = mrgrid.grid
    cx, cy, cth = _pose_tuple(center)
    nth = int(np.floor(window_th / step_th))
    ths = cth + step_th * np.arange(-nth, nth + 1)
    lim = int(np.floor(window_xy / g.res))
    if 2 * lim > min(g.h, g.w) - 1:
        raise ValueError(f"window_xy: {window_xy} m = {lim} cells does not fit the score grid "
                         f"({g.h} x {g.w} cells); build the ScoreGrid with pad >= {lim}")
    cells = _lattice_cells(g, pts, cx, cy, ths)
    search = _Search(mrgrid, cells, lim, _left_out(exclude, cx, cy, ths, g.res))
    top = mrgrid.levels - 1
    while top > 0 and (1 << (top - 1)) > 2 * lim:   # a level wider than the window only loosens bounds
        top -= 1
    starts = np.arange(-lim, lim + 1, 1 << top)
    sy, sx = np.meshgrid(starts, starts, indexing="ij")
    t = np.repeat(np.arange(ths.size), sy.size)
    oy, ox = np.tile(sy.ravel(), ths.size), np.tile(sx.ravel(), ths.size)
    bound = search.bounds(top, t, oy, ox)
    best, best_node = min_score, None
    for lev in range(top, -1, -1):
        if lev == 0:    # level 0 = the score table: bounds are the exact scores
            if bound.size and bound.max() > best:
                k = int(np.argmax(bound))
                best, best_node = float(bound[k]), (int(t[k]), int(oy[k]), int(ox[k]))
            break
        keep = bound > best
        t, oy, ox, bound = t[keep], oy[keep], ox[keep], bound[keep]
        if not bound.size:
            break
        # incumbent: greedy descent from the most promising node (tightens the pruning below)
        k = int(np.argmax(bound))
        leaf = search.descend(lev, int(t[k]), int(oy[k]), int(ox[k]))
        if leaf[0] > best:
            best, best_node = leaf
        keep = bound > best
        t, oy, ox = t[keep], oy[keep], ox[keep]
        # branch: the (up to) four children of every surviving node, bounded one level down
        t, oy, ox = search.children(lev, t, oy, ox)
        bound = search.bounds(lev - 1, t, oy, ox)
    nodes = search.nodes
    stats = {"nodes": nodes, "lattice": ths.size * (2 * lim + 1) ** 2}
    if best_node is None:
        return np.array([cx, cy, cth]), -np.inf, stats
    t, oy, ox = best_node
    return np.array([cx + ox * g.res, cy + oy * g.res, ths[t]]), best, stats


def branch_and_bound_search(mrgrid: MultiResolutionGrid, points, center, *, window_xy: float,
                            window_th: float, step_th: float, min_score: float = -np.inf,
                            exclude=None) -> tuple[np.ndarray, float]:
    """Best pose (3,) and its score sum_k log p(d_k) on the lattice of
    :func:`factors.scan.correlative_search` (one-cell x/y steps within +-``window_xy`` m,
    ``step_th`` rotations within +-``window_th`` rad about ``center``), found by branch and bound.

    The score is the exhaustive search's maximum (same lattice, same cells). If no pose scores
    above ``min_score`` the result is (``center``, -inf); a higher ``min_score`` prunes more.
    ``exclude`` = (pose, half_xy, half_th): the lattice poses within that box about ``pose`` are
    left out, so the result is the best pose outside a neighbourhood of ``pose`` (the runner-up
    place of a match); a list of such triples leaves every box out (the k-th distinct place);
    (``center``, -inf) if the boxes cover the whole window.
    """
    pose, score, _ = search_with_stats(mrgrid, points, center, window_xy=window_xy, window_th=window_th,
                                       step_th=step_th, min_score=min_score, exclude=exclude)
    return pose, score
