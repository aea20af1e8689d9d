"""LiDAR 3D benchmark, one run: (1) the real HDL-32 pair -- our Pose3 likelihood-field alignment
vs open3d point-to-plane ICP vs kiss-icp (error against relative.txt, mutual agreement, time);
(2) the simulated street-block loop -- kiss-icp alone vs our smoothed trajectory (ATE), and
frames/s end to end.

    .venv/bin/python benchmarks/lidar3d.py [--write] [--repeats 3] [--no-crop-variant]

``--write`` puts the tables into BENCHMARKS.md under ``## LiDAR 3D`` (replacing that section).
"""
from __future__ import annotations

import argparse
import os
import platform
import re
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from factors.scan3d import align, relative_error
from slam import lidar3d
from slam.datasets import dataset_path
from slam.datasets.pointclouds import read_cloud, read_matrix4
from slam.datasets.simulated3d import simulate_sequence

ROOT = Path(__file__).resolve().parents[1]


def timed(fn, repeats: int):
    out, ts = None, []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return out, statistics.median(ts)


def open3d_icp(source: np.ndarray, target: np.ndarray, voxel: float = 0.1) -> np.ndarray:
    """open3d legacy registration_icp, point-to-plane, both clouds voxelised at 0.1 m."""
    import open3d as o3d

    s = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source)).voxel_down_sample(voxel)
    t = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target)).voxel_down_sample(voxel)
    t.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=30))
    reg = o3d.pipelines.registration
    r = reg.registration_icp(s, t, 1.0, np.eye(4), reg.TransformationEstimationPointToPlane(),
                             reg.ICPConvergenceCriteria(max_iteration=100))
    return np.asarray(r.transformation)


def kiss_icp_pair(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """kiss-icp (default config): register target, then source; last_pose = T_target_source."""
    from kiss_icp.config import load_config
    from kiss_icp.kiss_icp import KissICP

    cfg = load_config(None)
    cfg.data.deskew = False
    k = KissICP(cfg)
    k.register_frame(target, np.empty(0))
    k.register_frame(source, np.empty(0))
    return k.last_pose.copy()


def pair_benchmark(repeats: int) -> tuple[list[str], dict]:
    d = dataset_path("lidar3d_hdl32_pair")
    source, target = read_cloud(d / "251371071.pcd"), read_cloud(d / "251370668.pcd")
    ref = read_matrix4(d / "relative.txt")
    ours, t_ours = timed(lambda: align(source, target).matrix, repeats)
    o3d_T, t_o3d = timed(lambda: open3d_icp(source, target), repeats)
    kiss_T, t_kiss = timed(lambda: kiss_icp_pair(source, target), repeats)
    methods = [("ours: Pose3 likelihood field + mixture (align)", ours, t_ours),
               ("open3d point-to-plane ICP (voxel 0.1 m)", o3d_T, t_o3d),
               ("kiss-icp 1.3 (default config)", kiss_T, t_kiss)]
    lines = [f"Real HDL-32 pair (source 251371071.pcd, {len(source)} pts; target 251370668.pcd, "
             f"{len(target)} pts), median of {repeats} runs:", "",
             "| method | t_err vs relative.txt [cm] | r_err [deg] | time [s] | time / ours |",
             "|---|---|---|---|---|"]
    res = {}
    for name, T, t in methods:
        te, re_ = relative_error(T, ref)
        res[name] = (te, re_, t)
        lines.append(f"| {name} | {te * 100:.2f} | {re_:.3f} | {t:.3f} | {t / t_ours:.2f} |")
    lines += ["", "Mutual agreement (translation cm / rotation deg):", "",
              "| | open3d | kiss-icp |", "|---|---|---|"]
    te1, re1 = relative_error(ours, o3d_T)
    te2, re2 = relative_error(ours, kiss_T)
    te3, re3 = relative_error(o3d_T, kiss_T)
    lines.append(f"| ours | {te1 * 100:.2f} / {re1:.3f} | {te2 * 100:.2f} / {re2:.3f} |")
    lines.append(f"| open3d | - | {te3 * 100:.2f} / {re3:.3f} |")
    res["agreement"] = {"ours-open3d": (te1, re1), "ours-kiss": (te2, re2), "open3d-kiss": (te3, re3)}
    return lines, res


# pipeline settings compared on seed 0 besides the default and --fast (label, LidarConfig overrides)
EARLIER = ("earlier default: tracking / keyframe alignment to step 1e-3, 1e-5 m, refinement sigmas 0.03, 0.01 m",
           {"track_tol": (1e-3, 1e-5), "refine_sigmas": (0.03, 0.01)})
KEYFRAMES_ONLY = ("keyframes only: frames between keyframes keep kiss-icp's motion (no per-frame tracking)",
                  {"track_frames": False})


def loop_benchmark(seed: int, crop_floor: float | None, fast: bool, jitter: float = 0.6,
                   variant: tuple[str, dict] | None = None, seq=None) -> tuple[list[str], dict]:
    t0 = time.perf_counter()
    if seq is None:
        seq = simulate_sequence(seed=seed, crop_floor=crop_floor, ring_jitter_deg=jitter)
    t_sim = time.perf_counter() - t0
    cfg = lidar3d.LidarConfig(kiss_voxel_size=1.5, refine_voxel=None) if fast else \
        lidar3d.LidarConfig(**(variant[1] if variant else {}))
    t0, c0 = time.perf_counter(), time.process_time()
    result = lidar3d.run_pipeline(seq.frames, cfg)
    t_pipe, c_pipe = time.perf_counter() - t0, time.process_time() - c0
    ate_ours = lidar3d.ate_rmse(result.poses, seq.poses)
    ate_kiss = lidar3d.ate_rmse(result.odometry, seq.poses)
    n = len(seq.frames)
    pts = float(np.mean([len(f) for f in seq.frames]))
    s = result.seconds
    label = ("no crop" if crop_floor is None else f"floor cropped at z < {crop_floor} m") + \
        (", `--fast`: kiss-icp voxel 1.5 m, no keyframe refinement" if fast else ", kiss-icp default (voxel 1.0 m)") + \
        ("" if jitter == 0.6 else f", ring jitter {jitter} deg") + (f", {variant[0]}" if variant else "")
    lines = [f"| {seed} | {label} | {n} | {pts:.0f} | {len(result.keyframes)} | {len(result.loops)} | "
             f"{ate_kiss:.3f} | {ate_ours:.3f} | {ate_ours / ate_kiss:.2f} | "
             f"{n / s['kiss_icp']:.1f} | {n / t_pipe:.1f} | {1000 * c_pipe / n:.0f} | {t_sim:.1f} | "
             f"{os.getloadavg()[0]:.1f} |"]
    return lines, {"frames": n, "points": pts, "ate_ours": ate_ours, "ate_kiss": ate_kiss,
                   "cfg": cfg, "odometry": [T.matrix() for T in result.odometry],
                   "fps_kiss": n / s["kiss_icp"], "fps_pipeline": n / t_pipe, "seconds": s,
                   "cpu_ms": 1000 * c_pipe / n, "seq": seq}


def write_section(text: str) -> None:
    path = ROOT / "BENCHMARKS.md"
    old = path.read_text() if path.exists() else "# Benchmarks\n"
    section = "## LiDAR 3D\n\n" + text.rstrip() + "\n"
    pat = re.compile(r"^## LiDAR 3D\n.*?(?=^## |\Z)", re.S | re.M)
    new = pat.sub(lambda _: section + "\n", old) if pat.search(old) else old.rstrip() + "\n\n" + section
    path.write_text(new)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--write", action="store_true", help="write the section into BENCHMARKS.md")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seeds", default="0,1,2", help="simulation seeds of the default-config loop")
    ap.add_argument("--no-crop-variant", action="store_true",
                    help="skip the floor-cropped and the regular-ring (no jitter) loops")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    load0 = os.getloadavg()[0]
    pair_lines, pair = pair_benchmark(args.repeats)
    loop_rows, loops = [], []
    seeds = [int(x) for x in args.seeds.split(",")]
    variants = [(seeds[0], None, False, 0.6), (seeds[0], None, True, 0.6)] + \
        ([] if args.no_crop_variant else [(seeds[0], -1.5, False, 0.6), (seeds[0], None, False, 0.0)]) + \
        [(s, None, False, 0.6) for s in seeds[1:]]
    for seed, crop, fast, jitter in variants:
        rows, r = loop_benchmark(seed, crop, fast, jitter)
        loop_rows += rows
        if loops:
            r.pop("seq")  # keep only the first row's frames (reused below)
        loops.append(r)
    first, fast = loops[0], loops[1]
    settings = []  # same seed-0 frames, other pipeline settings (not in the "all rows" target counts)
    for v in (EARLIER, KEYFRAMES_ONLY):
        rows, r = loop_benchmark(seeds[0], None, False, 0.6, variant=v, seq=first["seq"])
        settings.append((rows, r))
    backend = []  # CPU of our part alone: the same kiss-icp poses replayed, best of 2, new vs earlier
    for r in (first, settings[0][1]):
        cpu = []
        for _ in range(2):
            c0 = time.process_time()
            lidar3d.run_pipeline(first["seq"].frames, r["cfg"], progress=False, odometry=r["odometry"])
            cpu.append(1000 * (time.process_time() - c0) / first["frames"])
        backend.append(min(cpu))
    for r in loops:
        r.pop("seq", None)
    ours_pair = pair["ours: Pose3 likelihood field + mixture (align)"]
    targets = [
        f"- pair within 2 cm and 0.1 deg of relative.txt: {ours_pair[0] * 100:.2f} cm, "
        f"{ours_pair[1]:.3f} deg -> {'met' if ours_pair[0] < 0.02 and ours_pair[1] < 0.1 else 'MISSED'}",
        f"- simulated loop ATE <= 0.5 x kiss-icp (seed {seeds[0]}): {first['ate_ours']:.3f} / {first['ate_kiss']:.3f} = "
        f"{first['ate_ours'] / first['ate_kiss']:.2f} -> {'met' if first['ate_ours'] <= 0.5 * first['ate_kiss'] else 'MISSED'}"
        f"; all rows: {'met' if all(r['ate_ours'] <= 0.5 * r['ate_kiss'] for r in loops) else 'MISSED in some'}",
        f"- >= 10 frames/s end to end (~{first['points']:.0f}-point frames): seed {seeds[0]}, kiss-icp's "
        f"default config: {first['fps_pipeline']:.1f} frames/s -> {'met' if first['fps_pipeline'] >= 10 else 'MISSED'} "
        f"(kiss-icp alone inside the pipeline: {first['fps_kiss']:.1f} frames/s); `--fast` front end: "
        f"{fast['fps_pipeline']:.1f} frames/s -> {'met' if fast['fps_pipeline'] >= 10 else 'MISSED'} (its ATE "
        f"{fast['ate_ours']:.3f} m = {fast['ate_ours'] / first['ate_kiss']:.2f} x default kiss-icp's); all rows: "
        f"{sum(r['fps_pipeline'] >= 10 for r in loops)} of {len(loops)} at >= 10 frames/s "
        f"(min {min(r['fps_pipeline'] for r in loops):.1f}, max {max(r['fps_pipeline'] for r in loops):.1f})",
    ]
    text = "\n".join([
        "Command: `.venv/bin/python benchmarks/lidar3d.py --write` "
        f"({platform.machine()}, {platform.python_version()}, 2 cores shared with the other engineers' "
        f"runs: 1-min load average {load0:.1f} at the start, {os.getloadavg()[0]:.1f} at the end; total "
        f"{time.perf_counter() - t_start:.0f} s). Wall-clock rates scale with that load (fps and "
        "time columns); CPU ms/frame counts all threads of this process.", "",
        *pair_lines, "",
        f"Simulated street-block loop (HDL-32-like 32 x 1024 rays, ring jitter "
        "0.6 deg, 1 cm range noise, 1 m per frame, one loop + 12 m overlap). ATE = position RMSE "
        "after SE(3) alignment, every frame; fps = frames / wall time of the pipeline "
        "(simulation excluded); load avg = 1-min load average after the row:", "",
        "| seed | variant | frames | pts/frame | keyframes | loops | ATE kiss-icp [m] | ATE ours [m] | ours / kiss | "
        "kiss-icp fps | pipeline fps | pipeline CPU ms/frame | sim [s] | load avg |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        *loop_rows, "",
        f"Other pipeline settings on the same seed-{seeds[0]} frames (sim column: 0, frames reused), same run:", "",
        "| seed | variant | frames | pts/frame | keyframes | loops | ATE kiss-icp [m] | ATE ours [m] | ours / kiss | "
        "kiss-icp fps | pipeline fps | pipeline CPU ms/frame | sim [s] | load avg |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        *[row for rows, _ in settings for row in rows], "",
        f"Default vs the earlier default on the same frames: CPU {first['cpu_ms']:.0f} vs "
        f"{settings[0][1]['cpu_ms']:.0f} ms/frame (all threads, kiss-icp's two included), our part alone "
        f"(kiss-icp's poses replayed, best of 2) {backend[0]:.1f} vs {backend[1]:.1f} ms/frame, "
        f"ATE {first['ate_ours']:.4f} vs {settings[0][1]['ate_ours']:.4f} m; "
        f"keyframes only: CPU {settings[1][1]['cpu_ms']:.0f} ms/frame but ATE {settings[1][1]['ate_ours']:.3f} m "
        f"(kiss-icp's frame-to-frame jitter stays in the frames between keyframes).", "",
        "Pipeline seconds by stage (first row): " + ", ".join(f"{k} {v:.1f}" for k, v in first["seconds"].items()),
        "", "Targets:", *targets,
    ])
    print(text)
    if args.write:
        write_section(text)
        print(f"\nwritten to {ROOT / 'BENCHMARKS.md'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
