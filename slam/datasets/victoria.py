"""Victoria Park (ACFR): gtsam's preprocessed ``victoria_park.txt`` (range-bearing to tree trunks).

Lines (parsed like ``gtsam::load2D``):
    ODOMETRY i j dx dy dtheta c_xx c_xy c_xt c_yy c_yt c_tt   relative pose of j in frame i + covariance
    LANDMARK i l x y c_xx c_xy c_yy                           tree position in the frame of pose i
gtsam turns a LANDMARK line into bearing = atan2(y, x), range = hypot(x, y) with bearing std
sqrt(c_xx / 10) and range std sqrt(c_xx) (0.2 rad, 0.632 m here); this reader does the same.
Pose and landmark ids share one integer sequence; poses become keyframes 0..N-1 in chain order
(``extra["pose_ids"]`` maps back). No timestamps: keyframe times are the keyframe indices.
No ground truth. ``gtsam_graph_error`` scores an estimate on gtsam's own (Gaussian) graph of the file.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from slam.datasets import data_root
from slam.datasets.landmark_log import LandmarkLog, ParseError, _open_text

__all__ = ["load_victoria", "gtsam_graph_error", "default_file"]


def default_file() -> Path:
    """The shared copy if present, else the gtsam wheel's."""
    p = data_root() / "victoria_park" / "victoria_park.txt"
    if p.exists():
        return p
    import gtsam
    return Path(gtsam.findExampleDataFile("victoria_park.txt"))


def _floats(path: Path, lineno: int, parts: list[str], n: int, what: str) -> list[float]:
    if len(parts) != n:
        raise ParseError(f"{path}:{lineno}: {what} line needs {n} fields after the tag, got {len(parts)}")
    try:
        v = [float(p) for p in parts]
    except ValueError:
        raise ParseError(f"{path}:{lineno}: non-numeric field in {what} line") from None
    if not all(np.isfinite(v)):
        raise ParseError(f"{path}:{lineno}: non-finite value in {what} line")
    return v


def load_victoria(path: str | Path | None = None) -> LandmarkLog:
    """Read a victoria_park-style file (ODOMETRY / LANDMARK lines) into a LandmarkLog."""
    path = Path(path) if path is not None else default_file()
    if not path.exists():
        raise FileNotFoundError(f"{path} not found")
    pose_index: dict[int, int] = {}
    pose_ids: list[int] = []
    odo: list[list[float]] = []
    sig: list[list[float]] = []
    mp, ml, mr, mb = [], [], [], []
    rs = bs = None
    with _open_text(path) as f:
        for lineno, raw in enumerate(f, 1):
            s = raw.strip()
            if not s or s.startswith("#"):
                continue
            tag, *parts = s.split()
            if tag == "ODOMETRY":
                v = _floats(path, lineno, parts, 11, "ODOMETRY")
                i, j = v[0], v[1]
                if i != int(i) or j != int(j):
                    raise ParseError(f"{path}:{lineno}: pose ids must be integers")
                i, j = int(i), int(j)
                if not pose_ids:
                    pose_index[i] = 0
                    pose_ids.append(i)
                if i != pose_ids[-1]:
                    raise ParseError(f"{path}:{lineno}: ODOMETRY {i} {j} does not continue the chain "
                                     f"(last pose {pose_ids[-1]}); only sequential odometry is supported")
                if j in pose_index:
                    raise ParseError(f"{path}:{lineno}: pose {j} appears twice")
                cxx, cxy, cxt, cyy, cyt, ctt = v[5:]
                if min(cxx, cyy, ctt) <= 0:
                    raise ParseError(f"{path}:{lineno}: covariance diagonal must be > 0")
                pose_index[j] = len(pose_ids)
                pose_ids.append(j)
                odo.append(v[2:5])
                sig.append([np.sqrt(cxx), np.sqrt(cyy), np.sqrt(ctt)])
            elif tag == "LANDMARK":
                v = _floats(path, lineno, parts, 7, "LANDMARK")
                i, l = v[0], v[1]
                if i != int(i) or l != int(l):
                    raise ParseError(f"{path}:{lineno}: ids must be integers")
                if int(i) not in pose_index:
                    raise ParseError(f"{path}:{lineno}: LANDMARK refers to pose {int(i)} not (yet) defined by ODOMETRY")
                x, y, cxx = v[2], v[3], v[4]
                if cxx <= 0:
                    raise ParseError(f"{path}:{lineno}: covariance c_xx must be > 0")
                r = float(np.hypot(x, y))
                if r <= 0:
                    raise ParseError(f"{path}:{lineno}: landmark at the robot's position (range 0)")
                mp.append(pose_index[int(i)])
                ml.append(int(l))
                mr.append(r)
                mb.append(float(np.arctan2(y, x)))
                rs, bs = float(np.sqrt(cxx)), float(np.sqrt(cxx / 10.0))
            else:
                raise ParseError(f"{path}:{lineno}: unknown line tag {tag!r} (expected ODOMETRY or LANDMARK)")
    if not pose_ids:
        raise ParseError(f"{path}:1: no ODOMETRY lines")
    clash = set(ml) & set(pose_index)
    if clash:
        raise ParseError(f"{path}: id {min(clash)} is used for both a pose and a landmark")
    n = len(pose_ids)
    return LandmarkLog(
        name="victoria", times=np.arange(n, dtype=float), odometry=np.asarray(odo).reshape(-1, 3),
        odometry_sigmas=np.asarray(sig).reshape(-1, 3), start=np.zeros(3),
        meas_pose=np.asarray(mp, int), meas_landmark=np.asarray(ml, int), meas_range=np.asarray(mr),
        meas_bearing=np.asarray(mb), range_sigma=rs, bearing_sigma=bs,
        extra={"source": str(path), "pose_ids": np.asarray(pose_ids), "odometry_lines": len(odo),
               "landmark_lines": len(mp)})


def gtsam_graph_error(log: LandmarkLog, poses: np.ndarray, landmarks: dict) -> float:
    """Error of an estimate on gtsam's own graph of the file (``gtsam.load2D``: Gaussian
    BetweenFactorPose2 + BearingRangeFactor2D, no prior)."""
    import gtsam
    from gtsam.symbol_shorthand import L
    graph, _ = gtsam.load2D(log.extra["source"])
    v = gtsam.Values()
    for k, pid in enumerate(log.extra["pose_ids"]):
        v.insert(int(pid), gtsam.Pose2(*poses[k]))
    for j, p in landmarks.items():
        v.insert(L(int(j)), gtsam.Point2(*p))
    missing = set(graph.keyVector()) - set(v.keys())
    if missing:
        raise ValueError(f"gtsam_graph_error: {len(missing)} variables of the file have no estimate")
    return float(graph.error(v))
