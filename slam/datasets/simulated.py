"""Seeded simulated worlds, trajectories and sensor readings drawn from the project's densities.

- ``room_world``: an occupancy grid (``factors.grid`` convention) of a ring corridor around a
  block of rooms with doors, pillars and boxes; its corridor centre line is a collision-free loop.
- ``landmark_world``: point landmarks in a rectangle.
- ``loop_trajectory`` / ``random_walk``: (N, 3) arrays of Pose2 (x, y, theta); ``odometry``
  gives the relative motions between(p_k, p_k+1) in the body frame, true and noisy.
- ``simulate_laser``: expected ranges by ray casting on the grid, corrupted by drawing from the
  beam mixture (``factors.beam.BeamMixture.rvs``, Thrun et al. table 6.1).
- ``corridor_log``: a CARMEN-like laser log (``LaserScan`` list, FLASER geometry) of laps around a
  large ring corridor with drifting odometry, and Kuemmerle-style relations from the truth: the
  held-out proxy for building logs with long corridors around large loops.
- ``simulate_landmarks``: range/bearing readings (known correspondence) within range and field
  of view, drawn from the landmark detection model of ``factors.detection`` when available.

Everything is reproducible from ``seed``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from factors.detection import wrap_angle  # noqa: F401  (re-exported for tests and pipelines)
from factors.validate import as_finite, positive_scalar
from slam.se2 import compose, compose_chain, relative_pose  # noqa: F401  (re-exported)


# ====================================================================== worlds
@dataclass
class GridWorld:
    """An occupancy grid world: ``occupied`` (rows = y, cols = x), ``resolution``, ``origin``.

    ``loop`` is a closed, collision-free polyline (K, 2) (the corridor centre line) that
    ``loop_trajectory`` follows.
    """

    occupied: np.ndarray
    resolution: float
    origin: np.ndarray
    loop: np.ndarray
    seed: int = 0

    @property
    def extent(self) -> tuple[float, float, float, float]:
        h, w = self.occupied.shape
        ox, oy = self.origin
        return ox, ox + w * self.resolution, oy, oy + h * self.resolution

    def distance_field(self, max_dist: float = 2.0):
        from factors.fields import DistanceField
        return DistanceField(self.occupied, self.resolution, self.origin, max_dist)

    def to_grid(self, p_known: float = 0.95):
        """The world as a factors.grid.OccupancyGrid (occupied / free at p_known)."""
        from factors.grid import OccupancyGrid, logit
        g = OccupancyGrid(self.resolution, self.origin, self.occupied.shape)
        L = float(logit(p_known))
        g.log_odds = np.where(self.occupied, L, -L)
        return g


def room_world(seed: int = 0, size: tuple[float, float] = (20.0, 14.0), resolution: float = 0.05,
               corridor: float = 2.4, wall: float = 0.1, n_rooms: int = 3,
               n_pillars: int = 8, n_boxes: int = 6) -> GridWorld:
    """Rooms and a ring corridor with obstacles, drawn from ``seed``.

    Layout: outer walls around ``size`` (metres); a block of ``n_rooms`` rooms in the middle,
    separated by walls, each with a door to the corridor; the corridor of width ``corridor``
    runs around the block. Pillars stand against the outer corridor wall (features for scan
    matching), boxes stand inside the rooms. The corridor centre line stays clear.
    """
    rng = np.random.default_rng(seed)
    res = positive_scalar("resolution", resolution)
    W, H = (positive_scalar("size", s) for s in size)
    corridor = positive_scalar("corridor", corridor)
    wall = max(positive_scalar("wall", wall), res)
    if W < 2 * corridor + 3 * wall + 2 or H < 2 * corridor + 3 * wall + 2:
        raise ValueError(f"size: {size} too small for corridor={corridor}")
    nx, ny = int(round(W / res)), int(round(H / res))
    occ = np.zeros((ny, nx), bool)
    xc = (np.arange(nx) + 0.5) * res
    yc = (np.arange(ny) + 0.5) * res

    def box(x0, x1, y0, y1):
        occ[np.ix_((yc >= y0) & (yc < y1), (xc >= x0) & (xc < x1))] = True

    def clear(x0, x1, y0, y1):
        occ[np.ix_((yc >= y0) & (yc < y1), (xc >= x0) & (xc < x1))] = False

    box(0, W, 0, wall); box(0, W, H - wall, H); box(0, wall, 0, H); box(W - wall, W, 0, H)
    bx0, bx1 = wall + corridor, W - wall - corridor          # the room block
    by0, by1 = wall + corridor, H - wall - corridor
    box(bx0, bx1, by0, by0 + wall); box(bx0, bx1, by1 - wall, by1)
    box(bx0, bx0 + wall, by0, by1); box(bx1 - wall, bx1, by0, by1)
    # room dividers at jittered positions, one door per room on the top or bottom side
    cuts = np.sort(rng.uniform(0.15, 0.85, n_rooms - 1)) if n_rooms > 1 else np.array([])
    cuts = bx0 + cuts * (bx1 - bx0)
    edges = np.concatenate([[bx0], cuts, [bx1]])
    door = 0.9
    for c in cuts:
        box(c - wall / 2, c + wall / 2, by0, by1)
    for k in range(len(edges) - 1):
        lo, hi = edges[k] + wall + 0.1, edges[k + 1] - wall - 0.1 - door
        if hi <= lo:
            continue
        dx = rng.uniform(lo, hi)
        if rng.random() < 0.5:
            clear(dx, dx + door, by0 - 0.01, by0 + wall + 0.01)
        else:
            clear(dx, dx + door, by1 - wall - 0.01, by1 + 0.01)
        # boxes inside the room
        for _ in range(max(n_boxes // max(len(edges) - 1, 1), 1)):
            sx, sy = rng.uniform(0.2, 0.6, 2)
            x0 = rng.uniform(edges[k] + wall + 0.2, max(edges[k + 1] - wall - 0.2 - sx, edges[k] + wall + 0.21))
            y0 = rng.uniform(by0 + wall + 1.0, max(by1 - wall - 1.0 - sy, by0 + wall + 1.01))
            box(x0, x0 + sx, y0, y0 + sy)
    # pillars against the outer wall: within 0.6 m of it, the centre line keeps >= 0.6 m
    per = 2 * (W + H)
    for s in rng.uniform(0, per, n_pillars):
        a = rng.uniform(0.2, 0.5)
        d = rng.uniform(0.0, 0.25)
        if s < W:
            x, y = s, wall + d
        elif s < W + H:
            x, y = W - wall - d - a, s - W
        elif s < 2 * W + H:
            x, y = s - W - H, H - wall - d - a
        else:
            x, y = wall + d, s - 2 * W - H
        box(x, x + a, y, y + a)
    h = wall + corridor / 2
    loop = np.array([[h, h], [W - h, h], [W - h, H - h], [h, H - h]])
    return GridWorld(occ, res, np.zeros(2), loop, seed)


@dataclass
class LandmarkWorld:
    """Point landmarks ``landmarks`` (n, 2) with ids 0..n-1 in ``extent`` (x0, x1, y0, y1)."""

    landmarks: np.ndarray
    extent: tuple[float, float, float, float]
    seed: int = 0

    @property
    def ids(self) -> np.ndarray:
        return np.arange(len(self.landmarks))


def landmark_world(seed: int = 0, n_landmarks: int = 30,
                   extent: float | tuple[float, float, float, float] = 20.0,
                   min_separation: float = 0.0) -> LandmarkWorld:
    """``n_landmarks`` uniform in ``extent`` (a side length centred at 0, or (x0, x1, y0, y1)),
    optionally at least ``min_separation`` apart (rejection sampling)."""
    rng = np.random.default_rng(seed)
    if int(n_landmarks) < 1:
        raise ValueError(f"n_landmarks: must be >= 1, got {n_landmarks!r}")
    if np.ndim(extent) == 0:
        e = positive_scalar("extent", extent) / 2
        ext = (-e, e, -e, e)
    else:
        ext = tuple(float(v) for v in as_finite("extent", extent, ndim=1))
        if len(ext) != 4 or ext[1] <= ext[0] or ext[3] <= ext[2]:
            raise ValueError(f"extent: expected (x0, x1, y0, y1) with x1 > x0, y1 > y0, got {extent!r}")
    pts: list[np.ndarray] = []
    tries = 0
    while len(pts) < n_landmarks:
        p = np.array([rng.uniform(ext[0], ext[1]), rng.uniform(ext[2], ext[3])])
        tries += 1
        if min_separation <= 0 or all(np.hypot(*(p - q)) >= min_separation for q in pts):
            pts.append(p)
        elif tries > 1000 * n_landmarks:
            raise ValueError(f"min_separation={min_separation} too large for {n_landmarks} "
                             f"landmarks in extent {ext}")
    return LandmarkWorld(np.array(pts), ext, seed)


# ====================================================================== trajectories
def loop_trajectory(waypoints: np.ndarray, step: float = 0.2, laps: float = 1.0,
                    corner_radius: float = 0.6) -> np.ndarray:
    """Poses (N, 3) going around the closed polygon ``waypoints`` (K, 2) with rounded corners,
    one pose every ``step`` metres, heading along the direction of travel."""
    wp = as_finite("waypoints", waypoints, ndim=2)
    if wp.shape[0] < 3 or wp.shape[1] != 2:
        raise ValueError(f"waypoints: expected (K >= 3, 2), got {wp.shape}")
    step = positive_scalar("step", step)
    # densify the polygon with circular arcs of corner_radius at every vertex
    K = len(wp)
    pts = []
    for k in range(K):
        p_prev, p, p_next = wp[k - 1], wp[k], wp[(k + 1) % K]
        d_in = (p - p_prev) / np.linalg.norm(p - p_prev)
        d_out = (p_next - p) / np.linalg.norm(p_next - p)
        r = min(corner_radius, 0.45 * np.linalg.norm(p - p_prev), 0.45 * np.linalg.norm(p_next - p))
        a = np.linspace(0.0, 1.0, 16)
        # quadratic Bezier through the corner (close to an arc, tangent-continuous)
        q0, q2 = p - r * d_in, p + r * d_out
        pts.append((1 - a)[:, None] ** 2 * q0 + 2 * ((1 - a) * a)[:, None] * p + (a ** 2)[:, None] * q2)
    path = np.vstack(pts + [pts[0][:1]])
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    L = s[-1]
    n = max(int(np.floor(laps * L / step)), 2)
    q = (np.arange(n) * step) % L
    x = np.interp(q, s, path[:, 0])
    y = np.interp(q, s, path[:, 1])
    qa = (q + 0.5 * step) % L
    qb = (q - 0.5 * step) % L
    hx = np.interp(qa, s, path[:, 0]) - np.interp(qb, s, path[:, 0])
    hy = np.interp(qa, s, path[:, 1]) - np.interp(qb, s, path[:, 1])
    return np.stack([x, y, np.arctan2(hy, hx)], axis=1)


def random_walk(seed: int, n_steps: int, world: GridWorld | None = None, step: float = 0.2,
                start=None, turn_sigma: float = 0.3, clearance: float = 0.5,
                extent: tuple[float, float, float, float] | None = None) -> np.ndarray:
    """A seeded random walk (n_steps + 1, 3): constant step length, Gaussian heading changes.

    With ``world`` (or ``extent``) the walk stays at least ``clearance`` from obstacles (or
    inside the extent): a blocked step turns the robot by a random angle and retries.
    """
    rng = np.random.default_rng(seed)
    step = positive_scalar("step", step)
    field = world.distance_field(max_dist=max(2 * clearance, 0.1)) if world is not None else None
    if extent is None and world is not None:
        extent = world.extent
    if start is None:
        start = np.r_[world.loop[0], 0.0] if world is not None else np.zeros(3)
    pose = as_finite("start", start, ndim=1).copy()
    if pose.shape != (3,):
        raise ValueError(f"start: expected (x, y, theta), got shape {pose.shape}")

    def ok(p):
        if extent is not None and not (extent[0] + clearance <= p[0] <= extent[1] - clearance
                                       and extent[2] + clearance <= p[1] <= extent[3] - clearance):
            return False
        return field is None or field(p[None, :2])[0] >= clearance

    out = [pose.copy()]
    for _ in range(int(n_steps)):
        th = pose[2] + rng.normal(0.0, turn_sigma)
        for attempt in range(100):
            nxt = pose[:2] + step * np.array([np.cos(th), np.sin(th)])
            if ok(nxt):
                break
            th += rng.uniform(0.5, np.pi) * rng.choice([-1.0, 1.0])
        else:
            raise ValueError("random_walk: the robot is boxed in (clearance too large?)")
        pose = np.array([nxt[0], nxt[1], float(wrap_angle(th))])
        out.append(pose)
    return np.array(out)


def odometry(poses: np.ndarray, sigma=(0.02, 0.01, 0.01), seed: int = 0
             ) -> tuple[np.ndarray, np.ndarray]:
    """(true, noisy) relative motions (N-1, 3); noise N(0, diag(sigma^2)) on (dx, dy, dtheta)."""
    P = as_finite("poses", poses, ndim=2)
    sig = as_finite("sigma", sigma, nonnegative=True, ndim=1)
    true = relative_pose(P[:-1], P[1:])
    rng = np.random.default_rng(seed)
    noisy = true + rng.normal(size=true.shape) * sig
    noisy[:, 2] = wrap_angle(noisy[:, 2])
    return true, noisy


def dead_reckoning(start: np.ndarray, odom: np.ndarray) -> np.ndarray:
    """Chain relative motions from ``start``: (N, 3) poses."""
    return compose_chain(start, odom)


def to_pose2(p):
    """(x, y, theta) -> gtsam.Pose2."""
    import gtsam
    return gtsam.Pose2(float(p[0]), float(p[1]), float(p[2]))


# ====================================================================== laser
def _raycast_fallback(world: GridWorld, poses: np.ndarray, angles: np.ndarray,
                      range_max: float) -> np.ndarray:
    """PRIVATE fallback caster (used only when factors.raycast is missing): sphere tracing on
    the distance field, then marching in steps of res/8 near surfaces. Range to the first
    sample inside an occupied cell (error <= res/8)."""
    res = world.resolution
    f = world.distance_field(max_dist=max(range_max, 1.0))
    th = poses[:, 2:3] + angles[None, :]
    dx, dy = np.cos(th).ravel(), np.sin(th).ravel()
    x0 = np.repeat(poses[:, 0], len(angles))
    y0 = np.repeat(poses[:, 1], len(angles))
    t = np.zeros_like(dx)
    active = np.ones(t.shape, bool)
    h, w = world.occupied.shape
    for _ in range(20000):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        px, py = x0[idx] + t[idx] * dx[idx], y0[idx] + t[idx] * dy[idx]
        j = np.floor((px - world.origin[0]) / res).astype(int)
        i = np.floor((py - world.origin[1]) / res).astype(int)
        out = (i < 0) | (i >= h) | (j < 0) | (j >= w)
        hit = np.zeros(idx.size, bool)
        hit[~out] = world.occupied[i[~out], j[~out]]
        done = hit | out | (t[idx] >= range_max)
        t[idx[out]] = range_max
        active[idx[done]] = False
        go = idx[~done]
        d = f(np.c_[px[~done], py[~done]])
        t[go] += np.maximum(d - 0.75 * res, res / 8)
    return np.minimum(t, range_max).reshape(poses.shape[0], len(angles))


def expected_ranges(world: GridWorld, poses: np.ndarray, angles: np.ndarray,
                    range_max: float) -> np.ndarray:
    """Expected ranges (N_poses, N_beams) by ray casting on the world grid (factors.raycast)."""
    try:
        from factors import raycast
    except ImportError:
        raycast = None
    if raycast is not None and hasattr(raycast, "raycast"):
        z = raycast.raycast(world.occupied, world.resolution, world.origin, poses, angles, range_max)
        return np.minimum(np.asarray(z, dtype=float).reshape(len(poses), len(angles)), range_max)
    return _raycast_fallback(world, poses, angles, range_max)


@dataclass
class SimulatedLaser:
    """A simulated 2D laser run: true ``poses`` (N, 3), noisy ``odometry`` (N-1, 3) (and the true
    one), ``ranges`` (N, B) drawn from ``model``, ``expected`` ranges by ray casting, beam
    ``angles`` (B,), ``range_max``, the ``world``."""

    poses: np.ndarray
    odometry: np.ndarray
    ranges: np.ndarray
    angles: np.ndarray
    range_max: float
    world: GridWorld
    expected: np.ndarray = field(repr=False, default=None)
    odometry_true: np.ndarray = field(repr=False, default=None)
    model: object = None
    seed: int = 0


def default_beam_model(range_max: float):
    from factors.beam import BeamMixture
    return BeamMixture(z_hit=0.8, z_short=0.1, z_max=0.05, z_rand=0.05, sigma_hit=0.05,
                       lambda_short=0.5, range_max=range_max)


def simulate_laser(seed: int = 0, world: GridWorld | None = None, poses: np.ndarray | None = None,
                   n_beams: int = 181, fov: float = np.pi, range_max: float = 10.0, model=None,
                   odometry_sigma=(0.02, 0.01, 0.01), step: float = 0.2, laps: float = 1.0
                   ) -> SimulatedLaser:
    """Laser scans along a trajectory in a grid world, readings drawn from the beam mixture.

    Defaults: ``room_world(seed)``, one lap of its corridor loop every ``step`` m, ``n_beams``
    over ``fov`` centred ahead, ``model`` = BeamMixture(0.8, 0.1, 0.05, 0.05, sigma_hit=0.05,
    lambda_short=0.5). ``model`` may be any object with ``rvs(z_exp, random_state=)``.
    """
    range_max = positive_scalar("range_max", range_max)
    world = room_world(seed) if world is None else world
    poses = loop_trajectory(world.loop, step=step, laps=laps) if poses is None else \
        as_finite("poses", poses, ndim=2)
    if poses.shape[1] != 3:
        raise ValueError(f"poses: expected (N, 3), got {poses.shape}")
    if int(n_beams) < 1:
        raise ValueError(f"n_beams: must be >= 1, got {n_beams!r}")
    angles = np.linspace(-fov / 2, fov / 2, int(n_beams)) if n_beams > 1 else np.zeros(1)
    model = default_beam_model(range_max) if model is None else model
    rng = np.random.default_rng(seed)
    z_exp = expected_ranges(world, poses, angles, range_max)
    ranges = np.asarray(model.rvs(z_exp, random_state=rng), dtype=float)
    true, noisy = odometry(poses, odometry_sigma, seed=int(rng.integers(2 ** 31)))
    return SimulatedLaser(poses, noisy, ranges, angles, range_max, world, z_exp, true, model, seed)


@dataclass
class CorridorLog:
    """A simulated laser log (``corridor_log``): ``scans`` (``slam.datasets.carmen.LaserScan``,
    their pose fields the drifting odometry), the true robot ``poses`` (N, 3), the scans'
    ``times`` (N,), ``relations`` (M, 5) [t1, t2, x, y, yaw] from the truth (short: the next
    0.5-5 m of path; long: revisits within 1.5 m at least 120 s later), the ``world`` and the
    odometry's systematic errors (``scale`` of its translation, heading ``drift`` in rad/m)."""

    scans: list
    poses: np.ndarray
    times: np.ndarray
    relations: np.ndarray
    world: GridWorld
    scale: float
    drift: float


def corridor_log(seed: int = 0, size: tuple[float, float] = (60.0, 40.0), laps: float = 2.0,
                 step: float = 0.1, speed: float = 0.5, range_max: float = 40.0,
                 scale: float | None = None, drift: float | None = None) -> CorridorLog:
    """Laps around the ring corridor of ``room_world(seed, size)`` (2.4 m wide, a pillar every
    ~6 m of wall, a door per ~8 m room) seen by a 180-beam, 1-degree laser (FLASER geometry) at
    ``speed`` m/s, one scan every ``step`` m. Readings: the beam mixture z_hit 0.97, z_short
    0.015, z_max / z_rand 0.0075, sigma_hit 0.02 m (a SICK LMS: ~1 cm range noise, Thrun et al.
    table 6.1's outliers). Odometry: the true steps with the translation scaled by ``scale``
    (default 1 + N(0, 0.02)), a heading drift of ``drift`` rad per metre (default N(0, 0.002):
    ~20 deg per 200 m lap) and white noise (1 cm / 0.3 deg per sqrt(m)), drawn from ``seed``."""
    from factors.beam import BeamMixture
    from slam.datasets.carmen import LaserScan
    W, H = (positive_scalar("size", v) for v in size)
    step = positive_scalar("step", step)
    speed = positive_scalar("speed", speed)
    laps = positive_scalar("laps", laps)
    range_max = positive_scalar("range_max", range_max)
    rng = np.random.default_rng(10_000 + int(seed))
    scale = 1.0 + 0.02 * rng.standard_normal() if scale is None else float(scale)
    drift = 0.002 * rng.standard_normal() if drift is None else float(drift)
    world = room_world(seed, size=(W, H), corridor=2.4, n_rooms=max(int(W // 8), 1),
                       n_pillars=int(2 * (W + H) // 6), n_boxes=max(int(W // 4), 1))
    poses = loop_trajectory(world.loop, step=step, laps=laps)
    n = len(poses)
    angles = np.linspace(-np.pi / 2, np.pi / 2, 180, endpoint=False) + np.pi / 360
    model = BeamMixture(z_hit=0.97, z_short=0.015, z_max=0.0075, z_rand=0.0075, sigma_hit=0.02,
                        lambda_short=0.5, range_max=range_max)
    ranges = np.minimum(np.asarray(model.rvs(expected_ranges(world, poses, angles, range_max),
                                             random_state=rng), float), range_max)
    true = relative_pose(poses[:-1], poses[1:])
    d = np.hypot(true[:, 0], true[:, 1])
    noisy = true.copy()
    noisy[:, :2] = scale * true[:, :2] + rng.normal(size=(n - 1, 2)) * 0.01 * np.sqrt(d)[:, None]
    noisy[:, 2] = true[:, 2] + drift * d + rng.normal(size=n - 1) * np.radians(0.3) * np.sqrt(d)
    odo = compose_chain(poses[0], noisy)
    times = np.round(np.arange(n) * step / speed, 6)
    scans = [LaserScan(f"{t:.6f}", float(t), ranges[i], angles, range_max, odo[i], odo[i], line=i + 1,
                       angular_resolution=np.pi / 180) for i, t in enumerate(times)]
    pairs = [(i, i + int(rng.integers(5, 51))) for i in range(0, n - 50, 25)]
    for i in range(0, n, 40):
        near = np.flatnonzero((np.hypot(*(poses[:, :2] - poses[i, :2]).T) < 1.5) & (times - times[i] > 120.0))
        if near.size:
            pairs.append((i, int(rng.choice(near))))
    pairs = np.array(pairs, dtype=int).reshape(-1, 2)
    rel = relative_pose(poses[pairs[:, 0]], poses[pairs[:, 1]])
    relations = np.column_stack([times[pairs[:, 0]], times[pairs[:, 1]], rel])
    return CorridorLog(scans, poses, times, relations, world, scale, drift)


# ====================================================================== landmarks
@dataclass
class SimulatedLandmarks:
    """Range/bearing readings with known correspondence: reading k saw landmark
    ``landmark_id[k]`` from pose ``pose_index[k]`` at ``ranges[k]``, ``bearings[k]`` (wrapped)."""

    poses: np.ndarray
    odometry: np.ndarray
    landmarks: np.ndarray
    pose_index: np.ndarray
    landmark_id: np.ndarray
    ranges: np.ndarray
    bearings: np.ndarray
    sigma_range: float
    sigma_bearing: float
    odometry_true: np.ndarray = field(repr=False, default=None)
    world: LandmarkWorld | None = None
    seed: int = 0
    sampler: str = "gaussian"


def simulate_landmarks(seed: int = 0, world: LandmarkWorld | None = None,
                       poses: np.ndarray | None = None, range_max: float = 8.0,
                       fov: float = 2 * np.pi, sigma_range: float = 0.1,
                       sigma_bearing: float = 0.02, odometry_sigma=(0.02, 0.01, 0.01),
                       n_steps: int = 200, model=None) -> SimulatedLandmarks:
    """Range/bearing detections of every landmark within ``range_max`` and ``fov``.

    Readings are drawn from ``model`` (an object with ``rvs(z_exp (K, 2), random_state=)``
    returning (K, 2) range/bearing), by default ``factors.detection.Detection2D(sigma_range,
    sigma_bearing)`` (Thrun et al. table 6.4: truncated-normal range, wrapped-normal bearing).
    ``sampler`` records which model drew them.
    """
    rng = np.random.default_rng(seed)
    world = landmark_world(seed, 30, 20.0) if world is None else world
    if poses is None:
        ext = world.extent
        poses = random_walk(int(rng.integers(2 ** 31)), n_steps, step=0.3, clearance=1.0,
                            start=(0.5 * (ext[0] + ext[1]), 0.5 * (ext[2] + ext[3]), 0.0),
                            extent=ext)
    poses = as_finite("poses", poses, ndim=2)
    L = world.landmarks
    dx = L[None, :, 0] - poses[:, None, 0]
    dy = L[None, :, 1] - poses[:, None, 1]
    r_true = np.hypot(dx, dy)
    b_true = wrap_angle(np.arctan2(dy, dx) - poses[:, None, 2])
    seen = (r_true <= range_max) & (np.abs(b_true) <= fov / 2)
    pi, li = np.nonzero(seen)
    r0, b0 = r_true[pi, li], b_true[pi, li]
    if model is None:
        model = _detection_model(sigma_range, sigma_bearing)
    if model is not None:
        z = np.asarray(model.rvs(np.stack([r0, b0], axis=-1), random_state=rng), dtype=float)
        r, b = z[:, 0], z[:, 1]
        sampler = type(model).__name__
    else:  # factors.detection missing: independent Gaussians, range folded to >= 0
        r = np.abs(r0 + rng.normal(0.0, sigma_range, r0.shape))
        b = b0 + rng.normal(0.0, sigma_bearing, b0.shape)
        sampler = "gaussian"
    true, noisy = odometry(poses, odometry_sigma, seed=int(rng.integers(2 ** 31)))
    return SimulatedLandmarks(poses, noisy, L, pi, li, np.asarray(r, float),
                              wrap_angle(np.asarray(b, float)), sigma_range, sigma_bearing,
                              true, world, seed, sampler)


def _detection_model(sigma_range: float, sigma_bearing: float):
    """H3's landmark detection density factors.detection.Detection2D (table 6.4) if present."""
    try:
        from factors.detection import Detection2D
    except ImportError:
        return None
    return Detection2D(sigma_range=sigma_range, sigma_bearing=sigma_bearing)
