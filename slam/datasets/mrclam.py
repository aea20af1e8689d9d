"""UTIAS MR.CLAM (Leung et al., IJRR 2011), dataset 7: 5 robots, 15 landmarks, Vicon ground truth.

Files (one folder): Barcodes.dat (subject, barcode), Landmark_Groundtruth.dat (subject, x, y, sx, sy),
RobotN_Odometry.dat[.gz] (t, v, omega: velocity COMMANDS), RobotN_Measurement.dat (t, BARCODE, range,
bearing), RobotN_Groundtruth.dat[.gz] (t, x, y, theta; Vicon).

- Barcodes are mapped to subjects with Barcodes.dat; subjects 6-20 are landmarks (landmark id =
  subject), subjects 1-5 are other robots: those robot-to-robot measurements are kept apart
  (``extra["robot_measurements"]``), as are rows whose barcode is not in the table
  (``extra["unknown_barcode_rows"]``, e.g. 9 rows of robot 3).
- Odometry from the velocity commands: each command (v, omega) holds until the next one and is
  integrated exactly along its arc (dx = v/omega sin(omega dt), dy = v/omega (1 - cos(omega dt))).
- Keyframes: every distinct landmark-measurement time, plus fill-in keyframes so that no gap exceeds
  ``max_gap`` seconds; odometry between keyframes is the relative pose of the integrated path.
- The start pose is the Vicon pose at the first keyframe (the dataset has no other common frame);
  the aligned error figures do not depend on it.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from slam.datasets import data_root
from slam.datasets.landmark_log import LandmarkLog, ParseError, read_numeric_table
from slam.se2 import compose_chain, relative_pose

__all__ = ["load_mrclam", "integrate_unicycle", "default_folder"]

ROBOT_SUBJECTS = range(1, 6)


def default_folder() -> Path:
    return data_root() / "utias_mrclam" / "MRCLAM_Dataset7"


def _find(folder: Path, stem: str) -> Path:
    for suffix in ("", ".gz"):
        p = folder / f"{stem}{suffix}"
        if p.exists():
            return p
    raise FileNotFoundError(f"{folder / stem} not found (nor .gz)")


def integrate_unicycle(cmd_t: np.ndarray, v: np.ndarray, w: np.ndarray, times: np.ndarray,
                       start=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Poses (len(times), 3) of a unicycle driven by piecewise-constant commands (v_k, w_k) from
    cmd_t[k] to cmd_t[k+1] (the last held to the end); before cmd_t[0] the robot stands still."""
    grid = np.union1d(cmd_t, times)
    k = np.clip(np.searchsorted(cmd_t, grid[:-1], side="right") - 1, -1, len(cmd_t) - 1)
    vv = np.where(k >= 0, v[np.maximum(k, 0)], 0.0)
    ww = np.where(k >= 0, w[np.maximum(k, 0)], 0.0)
    dt = np.diff(grid)
    a = ww * dt
    small = np.abs(a) < 1e-9
    safe_w = np.where(small, 1.0, ww)
    dxl = np.where(small, vv * dt, vv / safe_w * np.sin(a))
    dyl = np.where(small, 0.5 * vv * dt * a, vv / safe_w * (1 - np.cos(a)))
    path = compose_chain(start, np.column_stack([dxl, dyl, a]))
    idx = np.searchsorted(grid, times)
    return path[idx]


def load_mrclam(folder: str | Path | None = None, robot: int = 1, max_gap: float = 0.5,
                command_delay: float = 0.0, command_scale: tuple[float, float] = (1.0, 1.0)) -> LandmarkLog:
    """Read one robot of an MR.CLAM dataset folder into a LandmarkLog (range + bearing).

    ``command_delay`` (s): the robot executes a velocity command this long after its timestamp;
    ``command_scale`` (k_v, k_omega): executed = k * commanded. Both default to the raw file;
    ``calibrate_commands`` estimates them from a smoothed trajectory (no ground truth)."""
    folder = Path(folder) if folder is not None else default_folder()
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: MR.CLAM folder not found")
    if robot not in ROBOT_SUBJECTS:
        raise ValueError(f"robot: expected 1..5, got {robot}")
    bc, _ = read_numeric_table(folder / "Barcodes.dat", 2, integer=(0, 1))
    barcode_to_subject = {int(b): int(s) for s, b in bc}
    lg, _ = read_numeric_table(folder / "Landmark_Groundtruth.dat", 5, integer=(0,), nonnegative=(3, 4))
    gt_l = {int(r[0]): r[1:3].copy() for r in lg}
    odo, _ = read_numeric_table(_find(folder, f"Robot{robot}_Odometry.dat"), 3, increasing=0)
    gt, _ = read_numeric_table(_find(folder, f"Robot{robot}_Groundtruth.dat"), 4, increasing=0)
    mpath = _find(folder, f"Robot{robot}_Measurement.dat")
    meas, lines = read_numeric_table(mpath, 4, integer=(1,), nonnegative=(2,), increasing=0)
    subj = np.array([barcode_to_subject.get(int(b), -1) for b in meas[:, 1]])
    is_robot = np.isin(subj, list(ROBOT_SUBJECTS))
    unknown = subj < 0
    is_lm = ~is_robot & ~unknown
    bad = is_lm & ~np.isin(subj, list(gt_l))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ParseError(f"{mpath}:{lines[i]}: subject {subj[i]} is neither a robot nor in Landmark_Groundtruth.dat")
    t0 = max(odo[0, 0], gt[0, 0])
    t1 = min(odo[-1, 0], gt[-1, 0])
    inside = (meas[:, 0] >= t0) & (meas[:, 0] <= t1)
    keep = is_lm & inside
    m = meas[keep]
    # keyframes: the distinct measurement times, filled so that no gap exceeds max_gap
    kt = np.unique(np.concatenate([[t0], m[:, 0], [t1]]))
    gaps = np.diff(kt)
    fill = [np.linspace(a, b, int(np.ceil((b - a) / max_gap)) + 1)[1:-1]
            for a, b, g in zip(kt[:-1], kt[1:], gaps) if g > max_gap]
    times = np.unique(np.concatenate([kt, *fill])) if fill else kt
    # the Vicon pose at t0 anchors the frame
    th_u = np.unwrap(gt[:, 3])
    start = np.array([np.interp(t0, gt[:, 0], gt[:, 1]), np.interp(t0, gt[:, 0], gt[:, 2]),
                      (np.interp(t0, gt[:, 0], th_u) + np.pi) % (2 * np.pi) - np.pi])
    path = integrate_unicycle(odo[:, 0] + command_delay, command_scale[0] * odo[:, 1],
                              command_scale[1] * odo[:, 2], times, start)
    deltas = relative_pose(path[:-1], path[1:])
    kf = np.searchsorted(times, m[:, 0])
    return LandmarkLog(
        name=f"mrclam7-robot{robot}" if folder.name.endswith("7") else f"mrclam-robot{robot}",
        times=times, odometry=deltas, start=start, meas_pose=kf,
        meas_landmark=subj[keep].astype(int), meas_range=m[:, 2].copy(), meas_bearing=m[:, 3].copy(),
        gt_times=gt[:, 0].copy(), gt_poses=gt[:, 1:4].copy(), gt_landmarks=gt_l,
        extra={"source": str(folder), "robot": robot, "commands": odo, "command_delay": command_delay,
               "command_scale": tuple(command_scale), "max_gap": max_gap, "odometry_rows": len(odo), "gt_rows": len(gt),
               "measurement_rows": len(meas), "landmark_rows": int(is_lm.sum()),
               "robot_measurements": np.column_stack([meas[is_robot, 0], subj[is_robot], meas[is_robot, 2:4]]),
               "unknown_barcode_rows": int(unknown.sum()), "outside_time_rows": int((is_lm & ~inside).sum())})


def calibrate_commands(log: LandmarkLog, times: np.ndarray, poses: np.ndarray,
                       delays: np.ndarray = np.arange(-0.1, 0.61, 0.025), window: float = 2.0
                       ) -> tuple[float, float, float]:
    """(delay, k_v, k_omega) that make the integrated commands best match the relative motions of
    a smoothed trajectory (times, poses): a profile over the delay, least squares for the scales
    (x: k_v, theta: k_omega). Uses only the estimate, never the ground truth."""
    odo = log.extra["commands"]
    # motions over ~window seconds: short steps of a smoothed path mostly echo its own odometry
    j = np.minimum(np.searchsorted(times, times + window), len(times) - 1)
    keep = j > np.arange(len(times))
    i, j = np.flatnonzero(keep), j[keep]
    rel = relative_pose(poses[i], poses[j])
    best = None
    for d in delays:
        P = integrate_unicycle(odo[:, 0] + d, odo[:, 1], odo[:, 2], times)
        o = relative_pose(P[i], P[j])
        kv = float(np.sum(rel[:, 0] * o[:, 0]) / max(np.sum(o[:, 0] ** 2), 1e-300))
        kw = float(np.sum(rel[:, 2] * o[:, 2]) / max(np.sum(o[:, 2] ** 2), 1e-300))
        cost = float(np.sum((rel[:, 2] - kw * o[:, 2]) ** 2))
        if best is None or cost < best[0]:
            best = (cost, float(d), kv, kw)
    return best[1], best[2], best[3]


def command_odometry(log: LandmarkLog, delay: float) -> np.ndarray:
    """Odometry (N-1, 3) between the log's keyframes from its velocity commands executed ``delay``
    seconds after their timestamps (the log's command_scale applied)."""
    odo = log.extra["commands"]
    kv, kw = log.extra["command_scale"]
    path = integrate_unicycle(odo[:, 0] + delay, kv * odo[:, 1], kw * odo[:, 2], log.times, log.start)
    return relative_pose(path[:-1], path[1:])


def command_moving_time(log: LandmarkLog, delay: float) -> np.ndarray:
    """Seconds (N-1,) of each keyframe step during which the velocity command executed ``delay``
    seconds after its timestamp is not zero (v or omega); before the first command the robot
    stands still, the last command holds to the end (as ``integrate_unicycle``)."""
    odo = log.extra["commands"]
    t = odo[:, 0] + delay
    moving = (odo[:, 1] != 0) | (odo[:, 2] != 0)
    knots = np.append(t, max(t[-1], log.times[-1]) + 1.0)
    cum = np.concatenate([[0.0], np.cumsum(np.diff(knots) * moving)])
    return np.diff(np.interp(log.times, knots, cum))
