"""CARMEN log reader (FLASER, ROBOTLASER1, ODOM) and Kümmerle et al. 2009 relations files.

Formats (one message per line, SI units; see data/intel_lab/README.md):
- ``ODOM x y theta tv rv accel ipc_timestamp ipc_hostname logger_timestamp``
- ``FLASER n r_1..r_n x y theta odom_x odom_y odom_theta ipc_timestamp ipc_hostname logger_timestamp``
  (no angles in the message: beam k is at -90 deg + k * 180/n deg, or 180/(n-1) for odd n)
- ``ROBOTLASER1 laser_type start_angle fov angular_res max_range accuracy remission_mode
  n r_1..r_n n_rem rem_1..rem_m laser_x laser_y laser_theta robot_x robot_y robot_theta
  tv rv forward_safety_dist side_safety_dist turn_axis ipc_timestamp ipc_hostname logger_timestamp``
  (every line carries its own beam count, start angle, field of view, resolution and maximum
  range: fr-clinic mixes 180- and 181-beam lines; each LaserScan keeps its own angles, and
  nothing downstream may stack scans into one array)
Files ending in ``.bz2`` / ``.gz`` are decompressed transparently. Timestamps keep the exact
string of the log (``stamp``) next to its float value, so that results can be written back
and matched against relations without rounding.
"""
from __future__ import annotations

import bz2
import gzip
import io
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from slam.se2 import compose, relative_pose

FLASER_FOV = np.pi  # FLASER messages carry no angles; every log here covers 180 degrees


@dataclass
class LaserScan:
    """One laser message: ranges with their beam angles (laser frame), the pose fields of the log."""
    stamp: str                 # ipc_timestamp exactly as written in the log
    time: float                # float(stamp)
    ranges: np.ndarray         # (n,) metres
    angles: np.ndarray         # (n,) radians in the laser frame
    max_range: float           # readings >= max_range are "no return"
    pose: np.ndarray           # (3,) x y theta of the laser as logged (odometry or corrected)
    odom: np.ndarray           # (3,) odometry pose of the robot as logged
    kind: str = "FLASER"
    line: int = 0              # 1-based line number in the file
    fov: float = FLASER_FOV    # field of view of the laser (rad), from the line (ROBOTLASER1)
    angular_resolution: float = np.nan   # angle between beams (rad); FLASER: fov / n or fov / (n - 1)


@dataclass
class Odometry:
    stamp: str
    time: float
    pose: np.ndarray           # (3,) x y theta
    velocity: np.ndarray       # (3,) tv rv accel
    line: int = 0


@dataclass
class CarmenLog:
    path: Path
    scans: list[LaserScan] = field(default_factory=list)
    odometry: list[Odometry] = field(default_factory=list)
    params: dict[str, str] = field(default_factory=dict)

    def scan_poses(self) -> np.ndarray:
        """(N, 3) logged pose (x y theta) of every scan."""
        return np.array([s.pose for s in self.scans]).reshape(-1, 3)

    def stamps(self) -> list[str]:
        return [s.stamp for s in self.scans]


def open_text(path: str | Path) -> io.TextIOBase:
    """Open a text file, decompressing .bz2 / .gz transparently."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such file")
    if p.suffix == ".bz2":
        return bz2.open(p, "rt")
    if p.suffix == ".gz":
        return gzip.open(p, "rt")
    return open(p, "rt")


def flaser_angles(n: int) -> np.ndarray:
    """Beam angles of an n-beam FLASER: -90 deg + k * step, step = 180/n (even n) or 180/(n-1) (odd n)."""
    step = FLASER_FOV / (n - 1 if n % 2 == 1 else n)
    return -FLASER_FOV / 2 + step * np.arange(n)


class CarmenFormatError(ValueError):
    """A malformed line; the message names the file and the 1-based line number."""


def _floats(tokens: list[str], what: str) -> np.ndarray:
    try:
        a = np.array([float(t) for t in tokens], dtype=float)
    except ValueError as e:
        raise ValueError(f"{what}: not a number ({e})") from None
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what}: non-finite value")
    return a


def _parse_flaser(tok: list[str], max_range: float, lineno: int) -> LaserScan:
    if len(tok) < 2:
        raise ValueError("FLASER: missing beam count")
    try:
        n = int(tok[1])
    except ValueError:
        raise ValueError(f"FLASER: beam count {tok[1]!r} is not an integer") from None
    if n <= 0:
        raise ValueError(f"FLASER: beam count must be > 0, got {n}")
    need = 2 + n + 6 + 3
    if len(tok) < need:
        raise ValueError(f"FLASER: expected {need} fields for {n} beams, got {len(tok)}")
    ranges = _floats(tok[2:2 + n], "FLASER ranges")
    if (ranges < 0).any():
        raise ValueError(f"FLASER ranges: negative range {ranges[ranges < 0][0]}")
    poses = _floats(tok[2 + n:2 + n + 6], "FLASER pose")
    stamp = tok[2 + n + 6]
    t = _floats([stamp], "FLASER ipc_timestamp")[0]
    angles = flaser_angles(n)
    return LaserScan(stamp=stamp, time=float(t), ranges=ranges, angles=angles, max_range=max_range,
                     pose=poses[:3], odom=poses[3:6], kind="FLASER", line=lineno,
                     angular_resolution=float(angles[1] - angles[0]) if n > 1 else FLASER_FOV)


def _parse_robotlaser1(tok: list[str], lineno: int) -> LaserScan:
    """One ROBOTLASER1 line: the laser's own start angle, field of view, angular resolution,
    maximum range and beam count (all may change from line to line); beam k at start + k res."""
    if len(tok) < 9:
        raise ValueError(f"ROBOTLASER1: too few fields ({len(tok)}) for the header")
    start, fov, res, max_range, _acc = _floats(tok[2:7], "ROBOTLASER1 header")
    if abs(start) > 2 * np.pi:
        raise ValueError(f"ROBOTLASER1: start_angle {start} rad is outside [-2 pi, 2 pi]")
    if not 0 < fov <= 2 * np.pi + 1e-6:
        raise ValueError(f"ROBOTLASER1: field_of_view must be in (0, 2 pi] rad, got {fov}")
    if res <= 0:
        raise ValueError(f"ROBOTLASER1: angular_resolution must be > 0, got {res}")
    if max_range <= 0:
        raise ValueError(f"ROBOTLASER1: maximum_range must be > 0, got {max_range}")
    n = _count(tok[8], "beam count (num_readings)", positive=True)
    if (n - 1) * res > fov + 0.5 * res:
        raise ValueError(f"ROBOTLASER1: {n} beams at {res} rad span {(n - 1) * res:.6f} rad, more than "
                         f"the field of view {fov}")
    i = 9
    if len(tok) < i + n + 1:
        raise ValueError(f"ROBOTLASER1: expected {n} ranges and a remission count, line has {len(tok)} fields")
    ranges = _floats(tok[i:i + n], "ROBOTLASER1 ranges")
    if (ranges < 0).any():
        raise ValueError(f"ROBOTLASER1 ranges: negative range {ranges[ranges < 0][0]}")
    i += n
    n_rem = _count(tok[i], "remission count", positive=False)
    i += 1 + n_rem
    if len(tok) < i + 11 + 3:
        raise ValueError(f"ROBOTLASER1: line too short for {n_rem} remissions, poses and timestamps "
                         f"({len(tok)} fields, need {i + 14})")
    poses = _floats(tok[i:i + 6], "ROBOTLASER1 poses")
    i += 11
    stamp = tok[i]
    t = _floats([stamp], "ROBOTLASER1 ipc_timestamp")[0]
    angles = start + res * np.arange(n)
    return LaserScan(stamp=stamp, time=float(t), ranges=ranges, angles=angles, max_range=float(max_range),
                     pose=poses[:3], odom=poses[3:6], kind="ROBOTLASER1", line=lineno, fov=float(fov),
                     angular_resolution=float(res))


def _count(token: str, what: str, positive: bool) -> int:
    try:
        n = int(token)
    except ValueError:
        raise ValueError(f"ROBOTLASER1: {what} {token!r} is not an integer") from None
    if n < (1 if positive else 0):
        raise ValueError(f"ROBOTLASER1: {what} must be {'> 0' if positive else '>= 0'}, got {n}")
    return n


def _parse_odom(tok: list[str], lineno: int) -> Odometry:
    if len(tok) < 8:
        raise ValueError(f"ODOM: expected at least 8 fields, got {len(tok)}")
    v = _floats(tok[1:7], "ODOM values")
    stamp = tok[7]
    t = _floats([stamp], "ODOM ipc_timestamp")[0]
    return Odometry(stamp=stamp, time=float(t), pose=v[:3], velocity=v[3:6], line=lineno)


def iter_messages(path: str | Path, max_range: float | None = None) -> Iterator[LaserScan | Odometry | tuple]:
    """Yield LaserScan / Odometry / ("PARAM", name, value) in file order.

    ``max_range`` for FLASER (which does not carry it): default 80 m; the no-return code of
    these logs is 81.83 / 81.91, real returns are < 50 m.
    Raises CarmenFormatError naming the file and line on a malformed line.
    """
    path = Path(path)
    with open_text(path) as fh:
        for lineno, line in enumerate(fh, start=1):
            tok = line.split()
            if not tok or tok[0].startswith("#"):
                continue
            kind = tok[0]
            try:
                if kind == "FLASER":
                    yield _parse_flaser(tok, max_range if max_range is not None else NO_RETURN_MIN, lineno)
                elif kind == "ROBOTLASER1":
                    s = _parse_robotlaser1(tok, lineno)
                    if max_range is not None:
                        s.max_range = max_range
                    yield s
                elif kind == "ODOM":
                    yield _parse_odom(tok, lineno)
                elif kind == "PARAM" and len(tok) >= 3:
                    yield ("PARAM", tok[1], tok[2])
            except ValueError as e:
                raise CarmenFormatError(f"{path}:{lineno}: {e}") from None


NO_RETURN_MIN = 80.0   # readings at/above this are the logs' no-return code (81.83, 81.91)


def read_carmen(path: str | Path, max_scans: int | None = None, max_range: float | None = None) -> CarmenLog:
    """Read a CARMEN log (.clf / .log, optionally .bz2 / .gz): laser scans, odometry, params.

    ``max_scans`` stops after that many laser messages (for quick subsets).
    """
    log = CarmenLog(path=Path(path))
    for m in iter_messages(path, max_range=max_range):
        if isinstance(m, LaserScan):
            log.scans.append(m)
            if max_scans is not None and len(log.scans) >= max_scans:
                break
        elif isinstance(m, Odometry):
            log.odometry.append(m)
        else:
            log.params[m[1]] = m[2]
    return log


def laser_mount(scans: list[LaserScan], params: dict[str, str] | None = None) -> np.ndarray:
    """(3,) pose (x forward, y left, theta) of the laser in the robot's frame, read from the log.

    First the scans' own pose fields: FLASER ``x y theta`` / ROBOTLASER1 ``laser_*`` is the laser's
    pose, ``odom_*`` / ``robot_*`` the robot's; where their relative pose is one fixed transform, that
    is the mount (FR079: (-0.04, 0, 0), fr-clinic: (0.22, 0, 0)). Where the log writes one pose twice
    (corrected logs), CARMEN's ``PARAM robot_frontlaser_offset`` (the laser's distance ahead of the
    robot's reference point; ``params``: ``CarmenLog.params``); else the laser sits at the reference
    point. Relations (Kümmerle et al. 2009), ODOM lines and ground truth are the robot's poses, the
    scans' end points the laser's: ``robot_poses`` / ``laser_poses`` convert.
    """
    if scans:
        rel = relative_pose(np.array([s.odom for s in scans]), np.array([s.pose for s in scans]))
        mount = np.median(rel, axis=0)
        rigid = np.all(np.abs(rel - mount) < 1e-3)   # one fixed transform (logs print ~6 digits)
        if rigid and np.any(np.abs(mount) > 1e-6):
            return mount
    value = (params or {}).get("robot_frontlaser_offset")
    if value is None:
        return np.zeros(3)
    try:
        return np.array([float(value), 0.0, 0.0])
    except ValueError:
        raise CarmenFormatError(f"PARAM robot_frontlaser_offset {value!r} is not a number") from None


def robot_poses(laser_poses: np.ndarray, mount: np.ndarray) -> np.ndarray:
    """(N, 3) robot poses of (N, 3) laser poses: x_robot = x_laser (+) mount^-1."""
    return compose(np.asarray(laser_poses, dtype=float).reshape(-1, 3), relative_pose(mount, np.zeros(3)))


def laser_poses(robot: np.ndarray, mount: np.ndarray) -> np.ndarray:
    """(N, 3) laser poses of (N, 3) robot poses: x_laser = x_robot (+) mount."""
    return compose(np.asarray(robot, dtype=float).reshape(-1, 3), np.asarray(mount, dtype=float).reshape(1, 3))


@dataclass
class Relations:
    """Kümmerle et al. 2009 relations: pose at t2 in the frame of t1 (x, y, yaw)."""
    t1: list[str]
    t2: list[str]
    rel: np.ndarray   # (M, 3) x y yaw

    def __len__(self) -> int:
        return len(self.t1)

    def within(self, stamps) -> "Relations":
        """The relations whose both timestamps are in ``stamps`` (strings or floats)."""
        keys = {_stamp_key(s) for s in stamps}
        keep = [i for i in range(len(self.t1)) if _stamp_key(self.t1[i]) in keys and _stamp_key(self.t2[i]) in keys]
        return Relations([self.t1[i] for i in keep], [self.t2[i] for i in keep], self.rel[keep].reshape(-1, 3))


def _stamp_key(s) -> int:
    """Exact key of a timestamp: microseconds as an integer (the logs print 6 decimals)."""
    return int(round(float(s) * 1e6))


def read_relations(path: str | Path) -> Relations:
    """Read ``t1 t2 x y z roll pitch yaw`` lines; bad line -> ValueError naming file and line."""
    path = Path(path)
    t1, t2, rel = [], [], []
    with open_text(path) as fh:
        for lineno, line in enumerate(fh, start=1):
            tok = line.split()
            if not tok or tok[0].startswith("#"):
                continue
            if len(tok) < 8:
                raise CarmenFormatError(f"{path}:{lineno}: relation needs 8 fields (t1 t2 x y z roll pitch yaw), got {len(tok)}")
            try:
                v = _floats(tok[:8], "relation")
            except ValueError as e:
                raise CarmenFormatError(f"{path}:{lineno}: {e}") from None
            t1.append(tok[0])
            t2.append(tok[1])
            rel.append([v[2], v[3], v[7]])
    return Relations(t1, t2, np.array(rel, dtype=float).reshape(-1, 3))
