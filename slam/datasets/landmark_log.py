"""The common form of a landmark-SLAM log, and a validating numeric-table reader.

Every landmark reader (plaza, mrclam, victoria) returns a ``LandmarkLog``: keyframe times,
odometry between successive keyframes (relative Pose2), the start pose, and measurements
(keyframe index, landmark id, range, bearing; NaN where the sensor does not give it), plus
ground truth where the dataset has it. The pipeline (slam/landmarks.py) consumes only this.
"""
from __future__ import annotations

import gzip
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from slam.se2 import compose_chain

__all__ = ["LandmarkLog", "read_numeric_table", "ParseError"]


class ParseError(ValueError):
    """A bad line in a data file; the message starts with ``file:line:``."""


def _open_text(path: Path):
    if path.suffix == ".gz":
        return gzip.open(path, "rt", encoding="utf-8", errors="replace")
    return open(path, encoding="utf-8", errors="replace")


def read_numeric_table(path, ncols: int, *, comment: str = "#", min_cols: int | None = None,
                       nonnegative: tuple[int, ...] = (), integer: tuple[int, ...] = (),
                       increasing: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Read a whitespace-separated numeric table; return (rows (n, ncols), line numbers (n,)).

    Every non-blank, non-comment line must hold ``ncols`` finite numbers (extra trailing fields are
    an error unless ``min_cols`` allows fewer/more: then the first ``ncols`` are kept and at least
    ``min_cols`` are required). Columns in ``nonnegative`` must be >= 0, in ``integer`` whole numbers,
    and column ``increasing`` non-decreasing. A violation raises ParseError "file:line: what".
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path} not found")
    rows: list[list[float]] = []
    lines: list[int] = []
    need = ncols if min_cols is None else min_cols
    if path.is_dir():
        raise ParseError(f"{path}: is a directory (expected a data file)")
    try:
        _read_rows(path, ncols, comment, min_cols, need, nonnegative, integer, increasing, rows, lines)
    except (EOFError, OSError, zlib.error) as e:  # a truncated / fake .gz
        raise ParseError(f"{path}: {type(e).__name__}: {e} (truncated or corrupt file?)") from None
    if not rows:
        raise ParseError(f"{path}:1: no data rows")
    return np.asarray(rows, dtype=float).reshape(-1, ncols), np.asarray(lines, dtype=int)


def _read_rows(path, ncols, comment, min_cols, need, nonnegative, integer, increasing, rows, lines) -> None:
    """The line loop of read_numeric_table: appends each checked row and its line number."""
    prev = -np.inf
    with _open_text(path) as f:
        for lineno, raw in enumerate(f, 1):
            s = raw.split(comment, 1)[0].strip() if comment else raw.strip()
            if not s:
                continue
            parts = s.split()
            if len(parts) < need or (min_cols is None and len(parts) != ncols):
                raise ParseError(f"{path}:{lineno}: expected {ncols} numeric fields, got {len(parts)}: {s[:60]!r}")
            try:
                vals = [float(p) for p in parts[:ncols]]
            except ValueError:
                raise ParseError(f"{path}:{lineno}: non-numeric field in {s[:60]!r}") from None
            for j, v in enumerate(vals):
                if not np.isfinite(v):
                    raise ParseError(f"{path}:{lineno}: non-finite value {parts[j]!r} in column {j + 1}")
                if j in nonnegative and v < 0:
                    raise ParseError(f"{path}:{lineno}: negative value {v:g} in column {j + 1}")
                if j in integer and v != int(v):
                    raise ParseError(f"{path}:{lineno}: column {j + 1} must be an integer id, got {v:g}")
            if increasing is not None:
                t = vals[increasing]
                if t < prev:
                    raise ParseError(f"{path}:{lineno}: time {t:.17g} goes backwards (previous {prev:.17g})")
                prev = t
            rows.append(vals)
            lines.append(lineno)


@dataclass
class LandmarkLog:
    """A landmark-SLAM log in keyframe form.

    times (N,): keyframe timestamps (s; pose index where the data has no clock);
    odometry (N-1, 3): relative pose (dx, dy, dtheta) of keyframe i+1 in the frame of keyframe i;
    odometry_sigmas (N-1, 3) or None: per-step standard deviations given by the file;
    start (3,): pose of keyframe 0 (the dataset's dead-reckoning start);
    meas_pose (K,), meas_landmark (K,), meas_range (K,), meas_bearing (K,): measurements, NaN where
    absent; range_sigma / bearing_sigma: the file's measurement noise if it gives one;
    gt_times, gt_poses (M, 3): ground-truth trajectory or None; gt_landmarks {id: (x, y)} or None.
    """
    name: str
    times: np.ndarray
    odometry: np.ndarray
    start: np.ndarray
    meas_pose: np.ndarray
    meas_landmark: np.ndarray
    meas_range: np.ndarray
    meas_bearing: np.ndarray
    odometry_sigmas: np.ndarray | None = None
    range_sigma: float | None = None
    bearing_sigma: float | None = None
    gt_times: np.ndarray | None = None
    gt_poses: np.ndarray | None = None
    gt_landmarks: dict[int, np.ndarray] | None = None
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.times)
        if self.odometry.shape != (max(n - 1, 0), 3):
            raise ValueError(f"{self.name}: odometry shape {self.odometry.shape} != ({n - 1}, 3)")
        k = len(self.meas_pose)
        for nm in ("meas_landmark", "meas_range", "meas_bearing"):
            if len(getattr(self, nm)) != k:
                raise ValueError(f"{self.name}: {nm} has {len(getattr(self, nm))} rows, meas_pose {k}")
        if k and (self.meas_pose.min() < 0 or self.meas_pose.max() >= n):
            raise ValueError(f"{self.name}: measurement keyframe index out of range [0, {n})")

    @property
    def landmark_ids(self) -> np.ndarray:
        return np.unique(self.meas_landmark)

    def dead_reckoning(self) -> np.ndarray:
        """Keyframe poses (N, 3) composed from ``start`` and the odometry."""
        return compose_chain(self.start, self.odometry)


