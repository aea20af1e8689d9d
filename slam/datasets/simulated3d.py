"""Simulated 3D LiDAR sequence: an HDL-32-like sensor driven around a street block.

The world is a triangle mesh (ground, a central block of buildings, an outer ring of
buildings with side streets, poles, parked cars, trees) ray cast with open3d's
``o3d.t.geometry.RaycastingScene``. The sensor drives one loop around the central block (a
rounded rectangle), so the sequence ends where it starts: a loop closure.

Ring jitter: regular rings see the same floor circles in every scan, which makes straight
motion look like no motion to scan matchers (DESIGN.md). Each scan therefore gets random
per-ring elevation offsets (``ring_jitter_deg``, a fraction of the ring spacing) and a random
azimuth phase; ``crop_floor`` / ``crop_ceiling`` drop points below / above given heights in the
sensor frame, so that the floor/ceiling artefact cannot decide a result.
Ground-truth poses are T_world_sensor (gtsam.Pose3). Seeded: one seed, one sequence.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from factors.validate import positive_scalar

HDL32_ELEVATIONS_DEG = np.linspace(-30.67, 10.67, 32)


@dataclass
class LidarSequence:
    frames: list[np.ndarray]            # (N_i, 3) float64, sensor frame
    poses: list[gtsam.Pose3]            # ground truth T_world_sensor
    meshes: list = field(default_factory=list, repr=False)  # legacy open3d meshes of the world

    def __len__(self) -> int:
        return len(self.frames)


def _box(o3d, lo, hi):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    m = o3d.geometry.TriangleMesh.create_box(*(hi - lo))
    m.translate(lo)
    return m


def street_block_world(rng: np.random.Generator) -> list:
    """Legacy open3d meshes of the street-block world (randomised facades and clutter)."""
    import open3d as o3d

    meshes = [_box(o3d, [-120, -120, -0.2], [120, 120, 0.0])]
    # central block: a row of buildings around the 40 x 24 m core, varied setbacks / heights
    for x0 in np.arange(-20, 20, 8.0):
        for y_side in (-1, 1):
            setback = rng.uniform(0, 1.5)
            y_in, y_out = (0.0, 12.0 - setback) if y_side > 0 else (-12.0 + setback, 0.0)
            meshes.append(_box(o3d, [x0 + 0.3, y_in, 0], [x0 + 8 - 0.3, y_out, rng.uniform(8, 20)]))
    for y0 in np.arange(-12, 12, 8.0):
        for x_side in (-1, 1):
            setback = rng.uniform(0, 1.5)
            x_in, x_out = (0.0, 20.0 - setback) if x_side > 0 else (-20.0 + setback, 0.0)
            meshes.append(_box(o3d, [x_in, y0 + 0.3, 0], [x_out, y0 + 8 - 0.3, rng.uniform(8, 20)]))
    # outer ring of buildings beyond a 12 m wide street, with side streets (gaps)
    outer_x, outer_y = 32.0, 24.0
    for x0 in np.arange(-outer_x - 10, outer_x + 10, 10.0):
        for sgn in (-1, 1):
            if rng.random() < 0.2:
                continue  # side street
            y_near = sgn * (outer_y + rng.uniform(0, 2))
            lo, hi = sorted([y_near, sgn * (outer_y + 15)])
            meshes.append(_box(o3d, [x0 + 0.5, lo, 0], [x0 + 9.5, hi, rng.uniform(6, 25)]))
    for y0 in np.arange(-outer_y, outer_y, 8.0):
        for sgn in (-1, 1):
            if rng.random() < 0.2:
                continue
            x_near = sgn * (outer_x + rng.uniform(0, 2))
            lo, hi = sorted([x_near, sgn * (outer_x + 15)])
            meshes.append(_box(o3d, [lo, y0 + 0.5, 0], [hi, y0 + 7.5, rng.uniform(6, 25)]))
    # far walls: every upward ray hits something
    for a, b in (([-110, -110, 0], [110, -100, 40]), ([-110, 100, 0], [110, 110, 40]),
                 ([-110, -110, 0], [-100, 110, 40]), ([100, -110, 0], [110, 110, 40])):
        meshes.append(_box(o3d, a, b))
    # clutter along both kerbs: poles, parked cars, trees
    path_x, path_y = 26.0, 18.0
    for _ in range(70):
        side = rng.integers(0, 4)
        s = rng.uniform(-1, 1)
        off = rng.choice([-4.5, 4.5]) + rng.normal(0, 0.3)
        if side < 2:
            c = np.array([s * path_x, (1 if side == 0 else -1) * path_y + off])
        else:
            c = np.array([(1 if side == 2 else -1) * path_x + off, s * path_y])
        kind = rng.random()
        if kind < 0.4:  # pole
            m = o3d.geometry.TriangleMesh.create_cylinder(radius=0.12, height=rng.uniform(3, 7))
            m.translate([c[0], c[1], m.get_max_bound()[2]])
        elif kind < 0.75:  # parked car
            half = np.array([2.2, 0.9]) if side < 2 else np.array([0.9, 2.2])
            m = _box(o3d, [*(c - half), 0.2], [*(c + half), rng.uniform(1.3, 1.8)])
        else:  # tree: trunk + crown
            trunk = o3d.geometry.TriangleMesh.create_cylinder(radius=0.2, height=2.5)
            trunk.translate([c[0], c[1], 1.25])
            crown = o3d.geometry.TriangleMesh.create_sphere(radius=rng.uniform(1.2, 2.0), resolution=12)
            crown.translate([c[0], c[1], 3.8])
            meshes.append(trunk)
            m = crown
        meshes.append(m)
    return meshes


def loop_trajectory(n_frames: int | None, rng: np.random.Generator, frame_spacing: float = 1.0,
                    half_x: float = 26.0, half_y: float = 18.0, corner: float = 6.0, height: float = 1.8,
                    overlap: float = 12.0) -> list[gtsam.Pose3]:
    """Poses every ``frame_spacing`` metres along a rounded rectangle around the block
    (counter-clockwise); ``n_frames`` None: the whole loop, ending ``overlap`` metres past the
    start; else the first ``n_frames`` poses. A smooth roll / pitch / height wobble."""
    # arc-length parametrised rounded rectangle
    sx, sy = half_x - corner, half_y - corner
    pts = []
    for k in range(4):
        ang0 = k * np.pi / 2
        cx, cy = [(sx, sy), (-sx, sy), (-sx, -sy), (sx, -sy)][k]
        a = np.linspace(ang0, ang0 + np.pi / 2, 40, endpoint=False)
        pts.append(np.c_[cx + corner * np.cos(a), cy + corner * np.sin(a)])
        # straight to the next corner
        nx, ny = [(-sx, sy), (-sx, -sy), (sx, -sy), (sx, sy)][k]
        e = np.array([cx, cy]) + corner * np.array([np.cos(ang0 + np.pi / 2), np.sin(ang0 + np.pi / 2)])
        f = np.array([nx, ny]) + corner * np.array([np.cos(ang0 + np.pi / 2), np.sin(ang0 + np.pi / 2)])
        t = np.linspace(0, 1, 200, endpoint=False)[:, None]
        pts.append(e + t * (f - e))
    poly = np.vstack(pts)
    poly = np.vstack([poly, poly[:1]])
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s = np.r_[0, np.cumsum(seg)]
    perimeter = s[-1]
    # start in the middle of the first (top, y = +half_y) straight
    s0 = s[40 + 100]
    total = perimeter + overlap
    if n_frames is None:
        n_frames = int(round(total / frame_spacing)) + 1
    if n_frames < 2:
        raise ValueError(f"n_frames: need >= 2 frames, got {n_frames}")
    dist = np.arange(n_frames) * frame_spacing  # unwrapped path length
    want = (s0 + dist) % perimeter
    xy = np.c_[np.interp(want, s, poly[:, 0]), np.interp(want, s, poly[:, 1])]
    ahead = np.c_[np.interp((want + 0.5) % perimeter, s, poly[:, 0]),
                  np.interp((want + 0.5) % perimeter, s, poly[:, 1])]
    yaw = np.arctan2(ahead[:, 1] - xy[:, 1], ahead[:, 0] - xy[:, 0])
    # smooth attitude / height wobble (a car on an uneven road): random sinusoids along the path
    wob = np.zeros((3, n_frames))
    for k, amp in enumerate((np.radians(0.5), np.radians(0.5), 0.03)):
        for _ in range(3):
            wavelength, phase = rng.uniform(15.0, 60.0), rng.uniform(0, 2 * np.pi)
            wob[k] += amp / np.sqrt(3) * np.sin(2 * np.pi * dist / wavelength + phase)
    poses = []
    for i in range(n_frames):
        poses.append(gtsam.Pose3(gtsam.Rot3.Ypr(yaw[i], wob[1, i], wob[0, i]),
                                 np.array([xy[i, 0], xy[i, 1], height + wob[2, i]])))
    return poses


def ring_directions(rng: np.random.Generator, n_azimuth: int, elevations_deg: np.ndarray,
                    ring_jitter_deg: float) -> np.ndarray:
    """Unit ray directions (sensor frame), rings jittered in elevation and azimuth phase."""
    el = np.radians(elevations_deg + rng.uniform(-ring_jitter_deg, ring_jitter_deg, len(elevations_deg)))
    az = np.linspace(0, 2 * np.pi, n_azimuth, endpoint=False) + rng.uniform(0, 2 * np.pi / n_azimuth)
    E, A = np.meshgrid(el, az, indexing="ij")
    return np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], axis=-1).reshape(-1, 3)


def simulate_sequence(n_frames: int | None = None, seed: int = 0, n_azimuth: int = 1024,
                      elevations_deg: np.ndarray = HDL32_ELEVATIONS_DEG, ring_jitter_deg: float = 0.6,
                      range_noise: float = 0.01, max_range: float = 100.0,
                      crop_floor: float | None = None, crop_ceiling: float | None = None,
                      frame_spacing: float = 1.0, progress: bool = True) -> LidarSequence:
    """A seeded LiDAR loop around the street block: ~32k points per frame, ground-truth Pose3.

    ``n_frames`` None: one loop (+ 12 m overlap) at ``frame_spacing`` metres per frame; else the
    first ``n_frames`` frames of it. ``crop_floor`` / ``crop_ceiling``: drop points with
    sensor-frame z below / above these values (e.g. -1.5 drops the ground).
    """
    import open3d as o3d
    from tqdm import tqdm

    rng = np.random.default_rng(seed)
    meshes = street_block_world(rng)
    scene = o3d.t.geometry.RaycastingScene()
    for m in meshes:
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
    poses = loop_trajectory(n_frames, rng, positive_scalar("frame_spacing", frame_spacing))
    frames = []
    for pose in tqdm(poses, desc="simulate lidar", unit="frame", disable=not progress, leave=False):
        d = ring_directions(rng, n_azimuth, elevations_deg, ring_jitter_deg)
        R, t = pose.rotation().matrix(), pose.translation()
        rays = np.hstack([np.broadcast_to(t, d.shape), d @ R.T]).astype(np.float32)
        hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(float)
        ok = np.isfinite(hit) & (hit < max_range)
        rng_noisy = hit[ok] + rng.normal(0, range_noise, ok.sum())
        p = d[ok] * rng_noisy[:, None]
        if crop_floor is not None:
            p = p[p[:, 2] >= crop_floor]
        if crop_ceiling is not None:
            p = p[p[:, 2] <= crop_ceiling]
        frames.append(p)
    return LidarSequence(frames=frames, poses=poses, meshes=meshes)
