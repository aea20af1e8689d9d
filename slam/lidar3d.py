"""3D LiDAR smoothing: kiss-icp odometry -> keyframes -> Pose3 likelihood-field factors ->
loop closures -> smoothing -> global map.

    for each frame:                                   (tqdm over the frames)
        pose = kiss_icp.register_frame(frame)         odometry front end
        points = downsample(frame, 1 m)               once per frame
        rel = track(points -> last keyframe field)    every frame (kiss-icp's frame-to-frame jitter,
                                                      5-15 cm on the simulated loop, would stay otherwise)
        if rel far enough from the last keyframe:
            align(0.3 m points -> previous keyframe)  our Pose3 factor, from the tracked pose
            add keyframe (its likelihood field)       0.2 m points, PCA normals
            graph += BetweenFactorPose3(inverse-Hessian covariance)
    loops = candidates by distance                    (odometry positions, index gap)
            accepted by the field score               (inlier fraction = mean responsibility)
            guarded by the mixture                    (Gaussian + uniform robust noise model)
    values = optimize(graph, initial)                 slam.optimize front door
    map = voxel-downsampled union of keyframes        PLY

Cost (simulated loop, 32k-point frames, one core): kiss-icp ~36 ms CPU per frame (two threads),
ours ~29 ms: tracking ~10 ms per frame (KD-tree queries of the nearest-plane field dominate),
per keyframe (every ~3 frames) alignment ~28 ms + normals ~13 ms. Tracking and keyframe
alignment stop at a 1 cm (coarse stages) / 0.1 mm (last stage) step (``track_tol``); the
keyframe alignment is one sigma stage from the tracked pose. ``track_frames=False`` (frames
between keyframes keep kiss-icp's motion) is cheaper but far less accurate (BENCHMARKS.md).
The style follows kiss-icp's ``kiss_icp.py``: each line one step, each step a small function.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import gtsam
import numpy as np

from factors.fields3d import NearestPlaneField
from factors.mixture import gaussian_uniform
from factors.scan3d import AlignResult, align
from slam.evaluate import align_rigid
from slam.optimize import checked_marginals
from slam.posegraph import LoopClosure, edge_noise

X = gtsam.symbol_shorthand.X


@dataclass
class LidarConfig:
    keyframe_distance: float = 3.0      # m of odometry travel between keyframes
    keyframe_angle_deg: float = 10.0    # or this much rotation
    source_voxel: float = 1.0           # frame points aligned to the keyframe field
    field_voxel: float = 0.2            # keyframe points that make its likelihood field
    max_dist: float = 1.0               # field clamp (uniform part of the mixture)
    track_frames: bool = True           # every frame aligned to the keyframe field (False: frames between
                                        # keyframes keep kiss-icp's motion; measured far worse, BENCHMARKS.md)
    sigmas: tuple[float, ...] = (0.15, 0.03)              # kiss-icp-initialised tracking
    track_tol: tuple[float, float] = (1e-2, 1e-4)         # step norm ending a coarse / the last stage
                                                          # (tracking and keyframe alignment)
    refine_voxel: float | None = 0.3    # each new keyframe re-aligned with these denser points (None: off)
    refine_sigmas: tuple[float, ...] = (0.01,)            # ... from the tracked pose
    keyframe_sigmas: tuple[float, ...] = (0.15, 0.03, 0.01)  # track_frames False: from kiss-icp's motion
    loop_sigmas: tuple[float, ...] = (0.5, 0.2, 0.1, 0.05, 0.03)  # loop closures: wider basin
    w_hit: float = 0.9
    loop_radius: float = 10.0           # candidate if odometry positions are this close
    loop_min_gap: float = 30.0          # ... and this much path apart
    loop_min_inlier: float = 0.6        # field score: accept if mean responsibility >= this
    loop_gate: float = 5.0              # innovation Mahalanobis distance where the loop mixture is 50/50
    loop_w_inlier: float = 0.9
    sigma_floor: tuple[float, float] = (np.radians(0.05), 0.01)  # rad, m added to each factor
    map_voxel: float = 0.2
    kiss_max_range: float | None = None  # kiss-icp config overrides (None: its default)
    kiss_voxel_size: float | None = None
    optimizer: str = "lm"


@dataclass
class Keyframe:
    index: int                 # frame index
    odometry: np.ndarray       # kiss-icp T_world_sensor (4x4)
    points: np.ndarray         # source_voxel-downsampled, sensor frame
    cloud: np.ndarray          # map_voxel-downsampled, for the global map
    field: NearestPlaneField   # likelihood field in the sensor frame
    path_length: float         # odometry path length at this keyframe


@dataclass
class LidarResult:
    poses: list[gtsam.Pose3]       # smoothed T_world_sensor for every frame
    odometry: list[gtsam.Pose3]    # kiss-icp alone, every frame
    keyframes: list[Keyframe]
    loops: list[LoopClosure]
    optimize_result: object
    map_points: np.ndarray
    map_path: Path | None
    seconds: dict = field(default_factory=dict)


# ---------------------------------------------------------------- front end
def make_kiss_icp(cfg: LidarConfig):
    """kiss-icp with its own default config (``load_config(None)``), deskew off (no timestamps)."""
    from kiss_icp.config import load_config
    from kiss_icp.kiss_icp import KissICP

    kc = load_config(None)
    kc.data.deskew = False
    if cfg.kiss_max_range is not None:
        kc.data.max_range = cfg.kiss_max_range
        kc.mapping.voxel_size = cfg.kiss_max_range / 100.0
    if cfg.kiss_voxel_size is not None:
        kc.mapping.voxel_size = cfg.kiss_voxel_size
    return KissICP(kc)


def is_keyframe(rel: gtsam.Pose3, cfg: LidarConfig) -> bool:
    """A new keyframe once the motion since the last one exceeds a distance or an angle."""
    angle = np.degrees(np.linalg.norm(gtsam.Rot3.Logmap(rel.rotation())))
    return bool(np.linalg.norm(rel.translation()) >= cfg.keyframe_distance or angle >= cfg.keyframe_angle_deg)


def downsample(frame: np.ndarray, voxel: float) -> np.ndarray:
    """One point per voxel (kiss-icp's C++ voxel filter: ~7x faster than a numpy centroid filter)."""
    from kiss_icp.voxelization import voxel_down_sample

    return np.asarray(voxel_down_sample(frame, voxel), dtype=np.float64)


def track(points: np.ndarray, kf: Keyframe, pose: np.ndarray, cfg: LidarConfig) -> AlignResult:
    """T_keyframe_frame: the frame's points (source_voxel) aligned to the keyframe's likelihood
    field, initialised by kiss-icp's motion since the keyframe. The coarse stage stops at a 1 cm
    step, the last at 0.1 mm (``track_tol``)."""
    return align(points, kf.field, np.linalg.inv(kf.odometry) @ pose, sigmas=cfg.sigmas, w_hit=cfg.w_hit, voxel=None,
                 coarse_tol=cfg.track_tol[0], tol=cfg.track_tol[1])


def align_keyframe(field_points: np.ndarray, points: np.ndarray, kf: Keyframe, initial: gtsam.Pose3,
                   cfg: LidarConfig, tracked: AlignResult | None = None) -> AlignResult:
    """T_kf_frame for a new keyframe (the scan-to-scan factor): its points aligned to the previous
    keyframe's field, from the tracked pose (``refine_sigmas``) or, without tracking, from
    kiss-icp's motion (``keyframe_sigmas``). Points: refine_voxel, downsampled from the frame's
    field_voxel points (no second pass over the full frame); None refine_voxel: the
    source_voxel points (with tracking: the tracked pose itself)."""
    if tracked is not None and not cfg.refine_voxel:
        return tracked
    sigmas = cfg.keyframe_sigmas if tracked is None else cfg.refine_sigmas
    src = downsample(field_points, cfg.refine_voxel) if cfg.refine_voxel else points
    return align(src, kf.field, initial, sigmas=sigmas, w_hit=cfg.w_hit, voxel=None,
                 coarse_tol=cfg.track_tol[0], tol=cfg.track_tol[1])


def estimate_normals_o3d(points: np.ndarray, k: int = 20) -> np.ndarray:
    """PCA normals of the k nearest neighbours by open3d (C++, the same estimate as
    factors.fields3d.estimate_normals, ~5x faster)."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(k))
    return np.asarray(pcd.normals)


def make_keyframe(index: int, field_points: np.ndarray, points: np.ndarray, pose: np.ndarray,
                  path_length: float, cfg: LidarConfig) -> Keyframe:
    """A keyframe from the frame's field_voxel points (its likelihood field and map cloud) and
    its source_voxel points (already computed for tracking)."""
    field = NearestPlaneField(field_points, max_dist=cfg.max_dist, normals=estimate_normals_o3d(field_points))
    return Keyframe(index=index, odometry=pose.copy(), points=points, cloud=field_points, field=field,
                    path_length=path_length)


def between_noise(res: AlignResult, cfg: LidarConfig) -> gtsam.noiseModel.Base:
    """Gaussian noise from the alignment's inverse Hessian plus a floor (rot rad, trans m)."""
    return edge_noise(res.covariance, _floor(cfg))


def _floor(cfg: LidarConfig) -> np.ndarray:
    return np.r_[np.full(3, cfg.sigma_floor[0]), np.full(3, cfg.sigma_floor[1])]


def register_keyframes(a: Keyframe, b: Keyframe, sigmas: Sequence[float], cfg: LidarConfig,
                       initial: np.ndarray | None = None) -> AlignResult:
    """T_a_b by aligning b's points to a's field, initialised by kiss-icp's relative pose."""
    init = np.linalg.inv(a.odometry) @ b.odometry if initial is None else initial
    return align(b.points, a.field, init, sigmas=sigmas, w_hit=cfg.w_hit, voxel=None)


# ---------------------------------------------------------------- loop closures
def loop_candidates(keyframes: list[Keyframe], cfg: LidarConfig) -> list[tuple[int, int]]:
    """(i, j) with odometry positions within loop_radius and >= loop_min_gap of path apart;
    the closest i for each j."""
    pos = np.array([k.odometry[:3, 3] for k in keyframes])
    path = np.array([k.path_length for k in keyframes])
    out = []
    for j in range(len(keyframes)):
        ok = np.flatnonzero(path[j] - path >= cfg.loop_min_gap)
        if len(ok) == 0:
            continue
        d = np.linalg.norm(pos[ok] - pos[j], axis=1)
        if d.min() <= cfg.loop_radius:
            out.append((int(ok[np.argmin(d)]), j))
    return out


def chain_graph(keyframes: list[Keyframe], odometry_factors: list[AlignResult], cfg: LidarConfig
                ) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """Prior on the first keyframe + BetweenFactorPose3 per scan-to-scan alignment; initial
    values by composing the alignments."""
    graph = gtsam.NonlinearFactorGraph()
    initial = gtsam.Values()
    pose = gtsam.Pose3(keyframes[0].odometry)
    graph.add(gtsam.PriorFactorPose3(X(0), pose, gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    initial.insert(X(0), pose)
    for k, res in enumerate(odometry_factors, start=1):
        graph.add(gtsam.BetweenFactorPose3(X(k - 1), X(k), res.pose, between_noise(res, cfg)))
        pose = pose.compose(res.pose)
        initial.insert(X(k), pose)
    return graph, initial


def loop_responsibility(lc: AlignResult, i: int, j: int, marginals: gtsam.Marginals, values: gtsam.Values,
                        cfg: LidarConfig) -> tuple[float, float]:
    """Inlier responsibility of a loop measurement under the Gaussian + uniform mixture.

    Innovation v = Log(T_ij_pred^-1 T_ij_meas), predicted covariance S = J Sigma_ij J^T +
    Sigma_loop (J = [-Ad(T_ij^-1), I], the chain's joint marginal Sigma_ij); inlier density
    N_6(v; 0, S), outlier density u set so that gamma = 1/2 at Mahalanobis distance loop_gate.
    gamma comes from factors.mixture.gaussian_uniform (the project's one E-step): a 1-D call on
    d = |v|_S with u1 = u (2 pi)^(5/2) has the same ratio N_6 / u.
    Returns (gamma, d).
    """
    Ti, Tj = values.atPose3(X(i)), values.atPose3(X(j))
    Tij = Ti.between(Tj)
    keys = gtsam.KeyVector([X(i), X(j)])
    joint = marginals.jointMarginalCovariance(keys).fullMatrix()
    J = np.hstack([-Tij.inverse().AdjointMap(), np.eye(6)])
    S = J @ joint @ J.T + between_noise(lc, cfg).covariance()
    v = gtsam.Pose3.Logmap(Tij.between(lc.pose))
    d = float(np.sqrt(v @ np.linalg.solve(S, v)))
    w = cfg.loop_w_inlier
    # gamma(gate) = 1/2  <=>  w N_6(gate) = (1 - w) u
    log_u = np.log(w / (1 - w)) - 3.0 * np.log(2 * np.pi) - 0.5 * cfg.loop_gate ** 2
    u1 = float(np.exp(log_u + 2.5 * np.log(2 * np.pi)))
    gamma = float(gaussian_uniform(np.array([d]), 1.0, w, u1)[1][0])
    return gamma, d


def detect_loops(keyframes: list[Keyframe], odometry_factors: list[AlignResult], cfg: LidarConfig
                 ) -> list[LoopClosure]:
    """Candidates by distance -> aligned -> accepted by field score -> guarded by the mixture."""
    candidates = loop_candidates(keyframes, cfg)
    if not candidates:
        return []
    graph, values = chain_graph(keyframes, odometry_factors, cfg)
    marginals = checked_marginals(graph, values)  # an indeterminate chain: IllConditionedError
    loops = []
    for i, j in candidates:
        init = values.atPose3(X(i)).between(values.atPose3(X(j))).matrix()
        res = register_keyframes(keyframes[i], keyframes[j], cfg.loop_sigmas, cfg, initial=init)
        if not (res.converged and res.inlier_fraction >= cfg.loop_min_inlier):
            continue
        gamma, d = loop_responsibility(res, i, j, marginals, values, cfg)
        if gamma >= 0.5:
            loops.append(LoopClosure(i, j, res.pose, res.covariance, gamma, d, res.inlier_fraction))
    return loops


# ---------------------------------------------------------------- smoothing
def smooth(keyframes: list[Keyframe], odometry_factors: list[AlignResult], loops: list[LoopClosure],
           cfg: LidarConfig):
    from slam.optimize import optimize

    graph, initial = chain_graph(keyframes, odometry_factors, cfg)
    for lc in loops:
        graph.add(gtsam.BetweenFactorPose3(X(lc.i), X(lc.j), lc.relative, edge_noise(lc.covariance, _floor(cfg))))
    return optimize(graph, initial, method=cfg.optimizer)


def build_map(keyframes: list[Keyframe], values: gtsam.Values, voxel: float,
              path: Path | None = None) -> np.ndarray:
    """Union of the keyframe clouds in the world frame, voxel-downsampled (open3d), PLY."""
    import open3d as o3d

    parts = []
    for k, kf in enumerate(keyframes):
        T = values.atPose3(X(k))
        parts.append(kf.cloud @ T.rotation().matrix().T + T.translation())
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.vstack(parts)))
    pcd = pcd.voxel_down_sample(voxel)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        o3d.io.write_point_cloud(str(path), pcd)
    return np.asarray(pcd.points)


# ---------------------------------------------------------------- the pipeline
class _Replay:
    """Front-end stand-in that replays given T_world_sensor poses (``run_pipeline(odometry=...)``)."""

    def __init__(self, poses: Sequence[np.ndarray]):
        self.poses, self.i, self.last_pose = poses, 0, None

    def register_frame(self, frame: np.ndarray, timestamps: np.ndarray) -> None:
        if self.i >= len(self.poses):
            raise ValueError(f"odometry: {len(self.poses)} poses for more frames")
        self.last_pose = np.asarray(self.poses[self.i], dtype=np.float64)
        self.i += 1


def run_pipeline(frames: Sequence[np.ndarray], cfg: LidarConfig | None = None, out_dir: Path | None = None,
                 progress: bool = True, odometry: Sequence[np.ndarray] | None = None) -> LidarResult:
    """kiss-icp -> keyframes -> Pose3 likelihood-field factors -> loops -> smoothing -> map.

    ``odometry``: precomputed front-end poses (4x4 T_world_sensor per frame) replayed instead of
    running kiss-icp, e.g. to time the back end alone (benchmarks/lidar3d.py)."""
    from tqdm import tqdm

    cfg = cfg or LidarConfig()
    if len(frames) < 2:
        raise ValueError(f"frames: need >= 2 frames, got {len(frames)}")
    t0 = time.perf_counter()
    kiss = make_kiss_icp(cfg) if odometry is None else _Replay(odometry)
    odometry = []
    keyframes: list[Keyframe] = []
    odometry_factors: list[AlignResult] = []
    path_length = 0.0
    t_kiss = t_align = 0.0
    tracked: list[tuple[int, gtsam.Pose3]] = []  # per frame: (keyframe, T_keyframe_frame)
    for index, frame in enumerate(tqdm(frames, desc="lidar3d", unit="frame", disable=not progress)):
        frame = np.asarray(frame, dtype=np.float64)
        if frame.ndim != 2 or frame.shape[1] != 3 or len(frame) == 0:
            raise ValueError(f"frames[{index}]: expected a non-empty (N, 3) array, got shape {frame.shape}")
        ta = time.perf_counter()
        kiss.register_frame(frame, np.empty(0))                   # odometry front end
        pose = kiss.last_pose.copy()
        if odometry:
            path_length += float(np.linalg.norm(pose[:3, 3] - odometry[-1][:3, 3]))
        odometry.append(pose)
        tb = time.perf_counter()
        t_kiss += tb - ta
        points = downsample(frame, cfg.source_voxel)              # once per frame
        if not keyframes:
            keyframes.append(make_keyframe(index, downsample(frame, cfg.field_voxel), points, pose,
                                           path_length, cfg))
            tracked.append((0, gtsam.Pose3()))
            t_align += time.perf_counter() - tb
            continue
        if cfg.track_frames:
            res = track(points, keyframes[-1], pose, cfg)         # refine against the keyframe field
            rel = res.pose
        else:                                                     # kiss-icp's motion since the keyframe
            res, rel = None, gtsam.Pose3(np.linalg.inv(keyframes[-1].odometry) @ pose)
        if is_keyframe(rel, cfg):
            field_points = downsample(frame, cfg.field_voxel)
            res = align_keyframe(field_points, points, keyframes[-1], rel, cfg, res)  # denser points
            odometry_factors.append(res)                          # Pose3 scan-to-scan factor
            keyframes.append(make_keyframe(index, field_points, points, pose, path_length, cfg))
            tracked.append((len(keyframes) - 1, gtsam.Pose3()))
        else:
            tracked.append((len(keyframes) - 1, rel))
        t_align += time.perf_counter() - tb
    tc = time.perf_counter()
    loops = detect_loops(keyframes, odometry_factors, cfg)
    td = time.perf_counter()
    opt = smooth(keyframes, odometry_factors, loops, cfg)
    poses = [opt.values.atPose3(X(k)).compose(rel) for k, rel in tracked]
    te = time.perf_counter()
    map_path = (Path(out_dir) / "lidar3d_map.ply") if out_dir is not None else None
    map_points = build_map(keyframes, opt.values, cfg.map_voxel, map_path)
    tf = time.perf_counter()
    return LidarResult(poses=poses, odometry=[gtsam.Pose3(T) for T in odometry], keyframes=keyframes,
                       loops=loops, optimize_result=opt, map_points=map_points, map_path=map_path,
                       seconds={"kiss_icp": t_kiss, "keyframes_align": t_align, "loops": td - tc,
                                "smoothing": te - td, "map": tf - te, "total": tf - t0})


# ---------------------------------------------------------------- evaluation (SE(3) ATE)
def ate_rmse(est: Sequence[gtsam.Pose3], gt: Sequence[gtsam.Pose3]) -> float:
    """Absolute trajectory error: RMSE of positions after the best SE(3) alignment."""
    if len(est) != len(gt):
        raise ValueError(f"mismatched lengths: est={len(est)}, gt={len(gt)}")
    e = np.array([p.translation() for p in est])
    g = np.array([p.translation() for p in gt])
    R, t = align_rigid(e, g)
    return float(np.sqrt(np.mean(np.sum((e @ R.T + t - g) ** 2, axis=1))))
