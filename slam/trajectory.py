"""Trajectory files the ecosystem reads (evo, TUM RGB-D tools, KITTI devkit).

- ``tum``:   ``timestamp x y z qx qy qz qw`` per pose (Sturm et al. 2012, TUM RGB-D benchmark);
- ``kitti``: the first 3 rows of T_world_sensor, row-major, 12 numbers per pose (Geiger et al.
  2012, KITTI odometry devkit); no timestamps (KITTI keeps them in a separate times.txt);
- ``plain``: ``timestamp x y theta`` (Pose2) or ``timestamp x y z roll pitch yaw`` (Pose3).

Timestamps are written with the shortest decimal that reads back to the same float64
(``numpy.format_float_positional(unique=True)``), so Unix times keep their sub-microsecond digits
(``%.9g`` would collapse 2570 MR.CLAM stamps onto 90). Positions: %.9f (nm), rotations: %.12f.
Poses may be an (N, 3) array of Pose2 ``(x, y, theta)``, a list of ``gtsam.Pose2`` / ``gtsam.Pose3``
or an (N, 4, 4) array of homogeneous matrices.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import gtsam
import numpy as np

FORMATS = ("tum", "kitti", "plain")


@dataclass
class Trajectory:
    """Poses read from a file: ``matrices`` (N, 4, 4) T_world_sensor, ``times`` (N,) or None (KITTI)."""
    times: np.ndarray | None
    matrices: np.ndarray

    def pose2(self) -> np.ndarray:
        """(N, 3) planar ``(x, y, theta)``: translation x, y and the yaw of each rotation."""
        m = self.matrices
        return np.column_stack([m[:, 0, 3], m[:, 1, 3], np.arctan2(m[:, 1, 0], m[:, 0, 0])])

    def pose3(self) -> list[gtsam.Pose3]:
        """The poses as ``gtsam.Pose3``."""
        return [gtsam.Pose3(T) for T in self.matrices]


def _as_poses(poses) -> tuple[np.ndarray, bool]:
    """(N, 4, 4) matrices and whether the input was planar (Pose2)."""
    if isinstance(poses, np.ndarray) and poses.ndim == 2 and poses.shape[1] == 3:
        p = np.asarray(poses, dtype=float)
        c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
        T = np.tile(np.eye(4), (len(p), 1, 1))
        T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
        T[:, 0, 3], T[:, 1, 3] = p[:, 0], p[:, 1]
        return T, True
    if isinstance(poses, np.ndarray) and poses.ndim == 3 and poses.shape[1:] == (4, 4):
        return np.asarray(poses, dtype=float), False
    seq = list(poses)
    if all(isinstance(p, gtsam.Pose2) for p in seq):
        return _as_poses(np.array([[p.x(), p.y(), p.theta()] for p in seq]).reshape(-1, 3))
    if all(isinstance(p, gtsam.Pose3) for p in seq):
        return np.array([p.matrix() for p in seq]).reshape(-1, 4, 4), False
    arr = np.asarray(seq, dtype=float)
    if arr.ndim == 3 and arr.shape[1:] == (4, 4):
        return arr, False
    if arr.ndim == 2 and arr.shape[1] == 3:
        return _as_poses(arr)
    raise TypeError("poses: expected an (N, 3) Pose2 array, (N, 4, 4) matrices or a list of gtsam.Pose2 / Pose3")


def format_time(t: float | str) -> str:
    """Shortest positional decimal that reads back to the same float64; a string (a stamp kept
    exactly as a log wrote it, e.g. CARMEN) is written as it is."""
    if isinstance(t, str):
        return t.strip()
    return np.format_float_positional(float(t), unique=True, trim="-")


def _times(times, n: int) -> list:
    """The timestamps as given (floats, or strings kept verbatim), checked: n of them, finite."""
    t = list(times.ravel()) if isinstance(times, np.ndarray) else list(times)
    if len(t) != n:
        raise ValueError(f"times: {len(t)} timestamps for {n} poses")
    for i, ti in enumerate(t):
        try:
            v = float(ti)
        except (TypeError, ValueError):
            raise ValueError(f"times[{i}]: not a number ({ti!r})") from None
        if not np.isfinite(v):
            raise ValueError(f"times[{i}]: not finite ({ti!r})")
    return t


def _quaternions(T: np.ndarray) -> np.ndarray:
    """(N, 4) unit quaternions (qx, qy, qz, qw), qw >= 0, of the rotations of T."""
    q = np.array([gtsam.Rot3(R).toQuaternion().coeffs() for R in T[:, :3, :3]]).reshape(-1, 4)  # x y z w
    q *= np.where(q[:, 3:] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def write_trajectory(path: str | Path, times: Sequence[float] | None, poses, fmt: str = "tum") -> Path:
    """Write ``poses`` (with ``times``; unused by ``kitti``) to ``path`` in ``fmt`` (tum|kitti|plain)."""
    if fmt not in FORMATS:
        raise ValueError(f"format: must be one of {FORMATS}, got {fmt!r}")
    T, planar = _as_poses(poses)
    if not np.all(np.isfinite(T)):
        bad = int(np.flatnonzero(~np.isfinite(T).reshape(len(T), -1).all(axis=1))[0])
        raise ValueError(f"poses[{bad}]: not finite")
    t = None
    if fmt != "kitti" or times is not None:
        if times is None:
            raise ValueError(f"times: needed for format {fmt!r}")
        t = _times(times, len(T))
    path = Path(path)
    lines: list[str] = []
    if fmt == "tum":
        q = _quaternions(T)
        lines.append("# timestamp x y z qx qy qz qw")
        lines += [f"{format_time(ti)} {Ti[0, 3]:.9f} {Ti[1, 3]:.9f} {Ti[2, 3]:.9f} "
                  f"{qi[0]:.12f} {qi[1]:.12f} {qi[2]:.12f} {qi[3]:.12f}" for ti, Ti, qi in zip(t, T, q)]
    elif fmt == "kitti":
        lines += [" ".join(f"{v:.9f}" if j % 4 == 3 else f"{v:.12f}" for j, v in enumerate(Ti[:3].ravel()))
                  for Ti in T]
    elif planar:
        th = np.arctan2(T[:, 1, 0], T[:, 0, 0])
        lines.append("# timestamp x y theta")
        lines += [f"{format_time(ti)} {Ti[0, 3]:.9f} {Ti[1, 3]:.9f} {thi:.12f}" for ti, Ti, thi in zip(t, T, th)]
    else:
        lines.append("# timestamp x y z roll pitch yaw")
        for ti, Ti in zip(t, T):
            r, p, y = gtsam.Rot3(Ti[:3, :3]).rpy()
            lines.append(f"{format_time(ti)} {Ti[0, 3]:.9f} {Ti[1, 3]:.9f} {Ti[2, 3]:.9f} {r:.12f} {p:.12f} {y:.12f}")
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")
    return path


def read_trajectory(path: str | Path, fmt: str = "tum") -> Trajectory:
    """Read a file written by ``write_trajectory`` (or any TUM / KITTI file); ValueError names file:line."""
    if fmt not in FORMATS:
        raise ValueError(f"format: must be one of {FORMATS}, got {fmt!r}")
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    rows: list[list[float]] = []
    width = {"tum": (8,), "kitti": (12,), "plain": (4, 7)}[fmt]
    with open(path) as f:
        for lineno, line in enumerate(f, 1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            try:
                v = [float(x) for x in s.replace(",", " ").split()]
            except ValueError:
                raise ValueError(f"{path}:{lineno}: not a number in {s!r}") from None
            if len(v) not in width or (rows and len(v) != len(rows[0])):
                raise ValueError(f"{path}:{lineno}: expected {' or '.join(map(str, width))} numbers "
                                 f"({fmt}), got {len(v)}")
            if not all(np.isfinite(v)):
                raise ValueError(f"{path}:{lineno}: not finite")
            rows.append(v)
    if not rows:
        raise ValueError(f"{path}: no poses")
    a = np.array(rows)
    T = np.tile(np.eye(4), (len(a), 1, 1))
    if fmt == "kitti":
        T[:, :3, :] = a.reshape(-1, 3, 4)
        return Trajectory(None, T)
    if fmt == "tum":
        T[:, :3, 3] = a[:, 1:4]
        T[:, :3, :3] = [gtsam.Rot3.Quaternion(q[3], q[0], q[1], q[2]).matrix() for q in a[:, 4:8]]
    elif a.shape[1] == 4:
        T, _ = _as_poses(a[:, 1:4])
    else:
        T[:, :3, 3] = a[:, 1:4]
        T[:, :3, :3] = [gtsam.Rot3.RzRyRx(r, p, y).matrix() for r, p, y in a[:, 4:7]]
    return Trajectory(a[:, 0].copy(), T)
