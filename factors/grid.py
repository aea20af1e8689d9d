"""Occupancy grid mapping with log-odds (Thrun et al. 2005, tables 9.1 and 9.2).

Table 9.1 (``occupancy_grid_mapping``): for every cell in the perceptual field of a scan,

    l_{t,i} = l_{t-1,i} + inverse_sensor_model(m_i, x_t, z_t) - l_0,

table 9.2 (``inverse_range_sensor_model``): cells along a beam short of its end point by more
than alpha/2 are free (l_free), the cell holding the end point is occupied (l_occ); cells past
the end point are untouched. Max-range readings carry no end point: they only clear the cells
up to range_max (or nothing, with ``clear_max_range=False``).

Vectorised over beams: each beam is sampled every ``step`` metres (default half a cell) up to
its free length; each cell changes at most once per scan (occupied wins over free).

Grid convention (shared with ``factors.fields`` and ``factors.raycast``): rows = y, columns = x,
``resolution`` m/cell, ``origin`` = world (x, y) of the lower-left corner of cell (0, 0);
cell (i, j) covers x in [ox + j res, ox + (j+1) res), y in [oy + i res, oy + (i+1) res).

Map files: the ROS map_server pair — a binary PGM (P5; 0 = occupied, 254 = free,
205 = unknown; first image row = top = largest y) and a YAML file (image, resolution,
origin [x, y, yaw], negate, occupied_thresh, free_thresh) — plus a PNG for viewing.
"""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Sequence

import numpy as np

from factors.validate import as_finite, positive_scalar, same_length


def logit(p: float | np.ndarray) -> float | np.ndarray:
    """Log odds log(p / (1 - p)) of a probability (the occupancy-grid representation)."""
    return np.log(p) - np.log1p(-p)


class OccupancyGrid:
    """Log-odds occupancy grid (Thrun et al. table 9.1) with the inverse range sensor model 9.2."""

    def __init__(self, resolution: float, origin=(0.0, 0.0), shape: tuple[int, int] = (100, 100),
                 *, p_occ: float = 0.7, p_free: float = 0.4, p_prior: float = 0.5,
                 clamp: float = 10.0, step: float | None = None) -> None:
        self.resolution = positive_scalar("resolution", resolution)
        o = as_finite("origin", origin, ndim=1)
        if o.shape != (2,):
            raise ValueError(f"origin: expected (x, y), got shape {o.shape}")
        self.origin = o
        if len(shape) != 2 or min(int(s) for s in shape) < 1:
            raise ValueError(f"shape: expected (rows, cols) >= 1, got {shape!r}")
        self.shape = (int(shape[0]), int(shape[1]))
        for name, p in (("p_occ", p_occ), ("p_free", p_free), ("p_prior", p_prior)):
            if not 0.0 < float(p) < 1.0:
                raise ValueError(f"{name}: must be a probability in (0, 1), got {p!r}")
        if not p_free < p_prior < p_occ:
            raise ValueError(f"need p_free < p_prior < p_occ, got {p_free}, {p_prior}, {p_occ}")
        self.l0 = float(logit(p_prior))
        self.l_occ = float(logit(p_occ))
        self.l_free = float(logit(p_free))
        self.clamp = positive_scalar("clamp", clamp)
        self.step = 0.5 * self.resolution if step is None else positive_scalar("step", step)
        self.log_odds = np.full(self.shape, self.l0)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_scans(cls, poses, scans, angles, range_max: float, resolution: float,
                   margin: float = 1.0, sensor_offset=(0.0, 0.0, 0.0), progress: bool = True,
                   **kwargs) -> "OccupancyGrid":
        """A grid sized to the bounding box of the poses and end points (+ margin), then filled."""
        poses, scans, angles = _check_scans(poses, scans, angles)
        range_max = positive_scalar("range_max", range_max)
        res = positive_scalar("resolution", resolution)
        lo = poses[:, :2].min(axis=0)
        hi = poses[:, :2].max(axis=0)
        for p, r, a in zip(poses, scans, angles):
            s, d = _sensor_rays(p, a, sensor_offset)
            e = s + np.minimum(r, range_max)[:, None] * d
            lo = np.minimum(lo, e.min(axis=0))
            hi = np.maximum(hi, e.max(axis=0))
        lo = np.floor((lo - margin) / res) * res
        shape_xy = np.ceil((hi + margin - lo) / res).astype(int) + 1
        g = cls(res, lo, (int(shape_xy[1]), int(shape_xy[0])), **kwargs)
        g.integrate(poses, scans, angles, range_max, sensor_offset=sensor_offset, progress=progress)
        return g

    # ------------------------------------------------------------------ geometry
    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the grid in world metres (matplotlib imshow extent)."""
        h, w = self.shape
        ox, oy = self.origin
        return ox, ox + w * self.resolution, oy, oy + h * self.resolution

    def world_to_cell(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(i, j, inside) of world points (N, 2)."""
        ij = np.floor((np.asarray(xy, dtype=float) - self.origin) / self.resolution).astype(np.int64)
        j, i = ij[:, 0], ij[:, 1]
        inside = (i >= 0) & (i < self.shape[0]) & (j >= 0) & (j < self.shape[1])
        return i, j, inside

    # ------------------------------------------------------------------ mapping
    def update(self, pose_xytheta, ranges, angles, range_max: float, *,
               sensor_offset=(0.0, 0.0, 0.0), alpha: float | None = None,
               clear_max_range: bool = True) -> None:
        """One step of table 9.1 with the inverse range sensor model of table 9.2.

        ``alpha`` = obstacle thickness (default one cell): a beam's cells closer than
        z - alpha/2 are free, the end-point cell is occupied.
        """
        r = as_finite("ranges", ranges, nonnegative=True, nonempty=True, ndim=1)
        a = as_finite("angles", angles, nonempty=True, ndim=1)
        same_length(ranges=r, angles=a)
        range_max = positive_scalar("range_max", range_max)
        alpha = self.resolution if alpha is None else positive_scalar("alpha", alpha)
        pose = as_finite("pose_xytheta", pose_xytheta, ndim=1)
        if pose.shape != (3,):
            raise ValueError(f"pose_xytheta: expected (x, y, theta), got shape {pose.shape}")
        s, d = _sensor_rays(pose, a, sensor_offset)
        hit = r < range_max
        free_len = np.where(hit, np.maximum(r - 0.5 * alpha, 0.0),
                            range_max if clear_max_range else 0.0)
        n = np.ceil(free_len / self.step).astype(np.int64)      # samples t = 0, step, ... < len
        total = int(n.sum())
        size = self.shape[0] * self.shape[1]
        free = np.empty(0, dtype=np.int64)
        if total:
            beam = np.repeat(np.arange(len(r)), n)
            first = np.repeat(np.cumsum(n) - n, n)
            t = (np.arange(total) - first) * self.step
            pts = s + t[:, None] * d[beam]
            i, j, inside = self.world_to_cell(pts)
            free = np.unique(i[inside] * self.shape[1] + j[inside])
        occ = np.empty(0, dtype=np.int64)
        if hit.any():
            e = s + r[hit, None] * d[hit]
            i, j, inside = self.world_to_cell(e)
            occ = np.unique(i[inside] * self.shape[1] + j[inside])
            free = np.setdiff1d(free, occ, assume_unique=True)
        lo = self.log_odds.reshape(size)
        lo[free] += self.l_free - self.l0
        lo[occ] += self.l_occ - self.l0
        lo[free] = np.maximum(lo[free], -self.clamp)
        lo[occ] = np.minimum(lo[occ], self.clamp)

    def integrate(self, poses, scans, angles, range_max: float, *, sensor_offset=(0.0, 0.0, 0.0),
                  progress: bool = True, **kwargs) -> "OccupancyGrid":
        """Apply :meth:`update` for each (pose, scan). ``scans``: (S, N) array or list of arrays;
        ``angles``: one (N,) array for all scans or one per scan. tqdm progress on stderr."""
        poses, scans, angles = _check_scans(poses, scans, angles)
        it = zip(poses, scans, angles)
        if progress and len(poses) > 50:
            from tqdm import tqdm
            it = tqdm(it, total=len(poses), desc="occupancy grid", unit="scan", file=sys.stderr)
        for k, (p, r, a) in enumerate(it):
            try:
                self.update(p, r, a, range_max, sensor_offset=sensor_offset, **kwargs)
            except ValueError as e:
                raise ValueError(f"scan {k}: {e}") from None
        return self

    # ------------------------------------------------------------------ queries
    def probability(self) -> np.ndarray:
        """p(m_i | z, x) = 1 - 1 / (1 + exp(l_i))."""
        return 1.0 / (1.0 + np.exp(-self.log_odds))

    def occupied(self, threshold: float = 0.65) -> np.ndarray:
        """Boolean grid (rows = y, cols = x): probability > threshold."""
        return self.probability() > _probability("threshold", threshold)

    def free(self, threshold: float = 0.196) -> np.ndarray:
        """Boolean grid of cells with occupancy probability below ``threshold`` (ROS free_thresh)."""
        return self.probability() < _probability("threshold", threshold)

    def distance_field(self, max_dist: float = 2.0, threshold: float = 0.65):
        """The likelihood field of this map (factors.fields.DistanceField)."""
        from factors.fields import DistanceField
        return DistanceField(self.occupied(threshold), self.resolution, self.origin, max_dist)

    # ------------------------------------------------------------------ map files
    def to_pgm_array(self, occupied_thresh: float = 0.65, free_thresh: float = 0.196) -> np.ndarray:
        """uint8 image, first row = top (largest y): 0 occupied, 254 free, 205 unknown."""
        occupied_thresh = _probability("occupied_thresh", occupied_thresh)
        free_thresh = _probability("free_thresh", free_thresh)
        if free_thresh > occupied_thresh:
            raise ValueError(f"free_thresh: must be <= occupied_thresh={occupied_thresh}, got {free_thresh}")
        p = self.probability()
        img = np.full(self.shape, 205, dtype=np.uint8)
        img[p < free_thresh] = 254
        img[p > occupied_thresh] = 0
        return img[::-1]

    def save(self, prefix: str | Path, occupied_thresh: float = 0.65, free_thresh: float = 0.196,
             png: bool = True) -> dict[str, Path]:
        """Write ``prefix.pgm`` + ``prefix.yaml`` (ROS map_server) and ``prefix.png``."""
        prefix = Path(prefix)
        prefix.parent.mkdir(parents=True, exist_ok=True)
        pgm = prefix.with_suffix(".pgm")
        yml = prefix.with_suffix(".yaml")
        img = self.to_pgm_array(occupied_thresh, free_thresh)
        h, w = img.shape
        with open(pgm, "wb") as f:
            f.write(f"P5\n# gtsam-sensor-models occupancy grid\n{w} {h}\n255\n".encode("ascii"))
            f.write(img.tobytes())
        ox, oy = (float(v) for v in self.origin)
        yml.write_text(
            f"image: {pgm.name}\nresolution: {self.resolution!r}\norigin: [{ox!r}, {oy!r}, 0.0]\n"
            f"negate: 0\noccupied_thresh: {occupied_thresh!r}\nfree_thresh: {free_thresh!r}\n")
        out = {"pgm": pgm, "yaml": yml}
        if png:
            import matplotlib
            matplotlib.use("Agg")
            import matplotlib.pyplot as plt
            out["png"] = prefix.with_suffix(".png")
            plt.imsave(out["png"], 1.0 - self.probability()[::-1], cmap="gray", vmin=0, vmax=1)
        return out

    @classmethod
    def load(cls, yaml_path: str | Path, p_known: float = 0.95) -> "OccupancyGrid":
        """Read a ROS map_server YAML + PGM pair (trinary): occupied cells get log-odds
        logit(p_known), free cells -logit(p_known), unknown 0."""
        yaml_path = Path(yaml_path)
        meta = _read_simple_yaml(yaml_path)
        for key in ("image", "resolution", "origin"):
            if key not in meta:
                raise ValueError(f"{yaml_path}: missing key {key!r}")
        origin = meta["origin"]
        if not isinstance(origin, list) or len(origin) < 2:
            raise ValueError(f"{yaml_path}: origin must be [x, y, yaw], got {origin!r}")
        if len(origin) > 2 and abs(float(origin[2])) > 1e-12:
            raise ValueError(f"{yaml_path}: rotated map origins (yaw={origin[2]}) are not supported")
        img = read_pgm(yaml_path.parent / str(meta["image"]))
        maxval = 255.0
        occ_p = img / maxval if int(meta.get("negate", 0)) else (maxval - img) / maxval
        occ_t = float(meta.get("occupied_thresh", 0.65))
        free_t = float(meta.get("free_thresh", 0.196))
        g = cls(float(meta["resolution"]), (float(origin[0]), float(origin[1])), img.shape)
        L = float(logit(p_known))
        lo = np.zeros(img.shape)
        lo[occ_p > occ_t] = L
        lo[occ_p < free_t] = -L
        g.log_odds = lo[::-1].copy()
        return g


# ---------------------------------------------------------------------- helpers
def _probability(name: str, p) -> float:
    """A threshold on p(m_i | z, x): a finite number in [0, 1] (outside, the map came out silently empty)."""
    v = float(p)
    if not 0.0 <= v <= 1.0:
        raise ValueError(f"{name}: must be a probability in [0, 1], got {p!r}")
    return v


def _sensor_rays(pose, angles: np.ndarray, sensor_offset) -> tuple[np.ndarray, np.ndarray]:
    """Sensor position (2,) and unit beam directions (N, 2) in the world frame."""
    x, y, th = (float(v) for v in pose)
    xs, ys, ths = (float(v) for v in sensor_offset)
    c, s = np.cos(th), np.sin(th)
    origin = np.array([x + xs * c - ys * s, y + xs * s + ys * c])
    a = th + ths + angles
    return origin, np.stack([np.cos(a), np.sin(a)], axis=-1)


def _check_scans(poses, scans, angles):
    P = as_finite("poses", poses, ndim=2, nonempty=True)
    if P.shape[1] != 3:
        raise ValueError(f"poses: expected shape (S, 3), got {P.shape}")
    scans = [as_finite(f"scans[{k}]", s, nonnegative=True, nonempty=True, ndim=1)
             for k, s in enumerate(scans)]
    same_length(poses=P, scans=scans)
    if isinstance(angles, np.ndarray) and angles.ndim == 1 or (
            not isinstance(angles, np.ndarray) and len(angles) and np.ndim(angles[0]) == 0):
        a = as_finite("angles", angles, ndim=1, nonempty=True)
        angles = [a] * len(scans)
    else:
        angles = [as_finite(f"angles[{k}]", a, ndim=1, nonempty=True) for k, a in enumerate(angles)]
        same_length(poses=P, angles=angles)
    for k, (s, a) in enumerate(zip(scans, angles)):
        if len(s) != len(a):
            raise ValueError(f"mismatched lengths: scans[{k}]={len(s)}, angles[{k}]={len(a)}")
    return P, scans, angles


def read_pgm(path: str | Path) -> np.ndarray:
    """Read a binary (P5) or ASCII (P2) 8-bit PGM into a uint8 array (first row = top)."""
    path = Path(path)
    data = path.read_bytes()
    tokens: list[bytes] = []
    pos = 0
    while len(tokens) < 4:
        while pos < len(data) and data[pos:pos + 1].isspace():
            pos += 1
        if data[pos:pos + 1] == b"#":
            while pos < len(data) and data[pos:pos + 1] not in (b"\n", b"\r"):
                pos += 1
            continue
        start = pos
        while pos < len(data) and not data[pos:pos + 1].isspace():
            pos += 1
        if start == pos:
            raise ValueError(f"{path}: truncated PGM header")
        tokens.append(data[start:pos])
    try:
        magic, w, h, maxval = tokens[0], int(tokens[1]), int(tokens[2]), int(tokens[3])
    except ValueError:
        raise ValueError(f"{path}: PGM header width/height/maxval are not integers: {tokens[1:]!r}") from None
    if w < 1 or h < 1:
        raise ValueError(f"{path}: PGM size must be >= 1 x 1, got {w} x {h}")
    if maxval != 255:
        raise ValueError(f"{path}: only 8-bit PGM (maxval 255) is supported, got {maxval}")
    if magic == b"P5":
        raw = np.frombuffer(data, dtype=np.uint8, count=w * h, offset=pos + 1) \
            if len(data) >= pos + 1 + w * h else None
        if raw is None:
            raise ValueError(f"{path}: expected {w * h} pixel bytes, file too short")
        return raw.reshape(h, w).copy()
    if magic == b"P2":
        try:
            vals = np.array(data[pos:].split(), dtype=np.int64)
        except ValueError:
            raise ValueError(f"{path}: non-integer pixel value in the P2 data") from None
        if vals.size != w * h:
            raise ValueError(f"{path}: expected {w * h} pixels, got {vals.size}")
        if vals.size and (vals.min() < 0 or vals.max() > 255):  # uint8 would wrap them silently
            raise ValueError(f"{path}: pixel values must be in [0, 255], got [{vals.min()}, {vals.max()}]")
        return vals.reshape(h, w).astype(np.uint8)
    raise ValueError(f"{path}: not a PGM file (magic {magic!r})")


def _read_simple_yaml(path: Path) -> dict:
    """Flat ``key: value`` YAML as written by map_server (scalars and one-line [lists])."""
    out: dict = {}
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        if ":" not in line:
            raise ValueError(f"{path}:{lineno}: expected 'key: value', got {line!r}")
        k, v = (t.strip() for t in line.split(":", 1))
        if v.startswith("["):
            if not v.endswith("]"):
                raise ValueError(f"{path}:{lineno}: unterminated list {v!r}")
            try:
                out[k] = [float(t) for t in v[1:-1].split(",") if t.strip()]
            except ValueError:
                raise ValueError(f"{path}:{lineno}: bad number in {v!r}") from None
        else:
            v = v.strip("'\"")
            try:
                out[k] = float(v) if k not in ("image", "mode") else v
            except ValueError:
                out[k] = v
    return out


__all__ = ["OccupancyGrid", "read_pgm", "logit"]
