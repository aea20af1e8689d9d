"""Plaza 1 / Plaza 2 (Djugash et al. 2009): range-only UWB SLAM, robot + 4 beacons, with ground truth.

Sources: the gtsam wheel (``gtsam.findExampleDataFile("Plaza2_.mat")``: DR, TD, GT, DRp, TL) or the
shared folder's text files (``Plaza2_DR.txt``, ``_TD.txt``, ``_GT.txt``, ``_DRp.txt``, ``_TL.txt``).
DR rows: time, delta distance, delta heading -> relative Pose2 (d, 0, dheading) as in gtsam's
RangeISAMExample_plaza2. TD rows: time, sender (2), beacon id, range. GT: time, x, y, heading.
TL: beacon id, x, y. Keyframes are the DR step ends plus one keyframe at every range time (the DR
step is split there, the two pieces composing exactly to the original), so each range is attached
to a pose at its own time. The start pose is DRp row 0 (= GT start position; for Plaza 2 its
heading is GT's + pi, the odometry's heading convention).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from slam.datasets import data_root
from slam.datasets.landmark_log import LandmarkLog, ParseError, read_numeric_table

__all__ = ["load_plaza", "PLAZA_NAMES"]

PLAZA_NAMES = {"plaza1": 1, "plaza2": 2}


def _check_array(src: str, name: str, a, ncols: int, *, nonneg: tuple[int, ...] = (),
                 increasing: int | None = None) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.ndim != 2 or a.shape[1] != ncols or a.shape[0] == 0:
        raise ParseError(f"{src}: variable {name}: expected shape (n, {ncols}), got {a.shape}")
    bad = ~np.isfinite(a)
    if bad.any():
        r = int(np.flatnonzero(bad.any(axis=1))[0])
        raise ParseError(f"{src}: variable {name} row {r + 1}: non-finite value")
    for j in nonneg:
        if (a[:, j] < 0).any():
            r = int(np.flatnonzero(a[:, j] < 0)[0])
            raise ParseError(f"{src}: variable {name} row {r + 1}: negative value in column {j + 1}")
    if increasing is not None and (np.diff(a[:, increasing]) < 0).any():
        r = int(np.flatnonzero(np.diff(a[:, increasing]) < 0)[0]) + 1
        raise ParseError(f"{src}: variable {name} row {r + 1}: time goes backwards")
    return a


def _wheel_mat(n: int) -> Path:
    import gtsam
    return Path(gtsam.findExampleDataFile(f"Plaza{n}_.mat"))


def _read_mat(path: Path) -> dict[str, np.ndarray]:
    import scipy.io
    try:
        m = scipy.io.loadmat(str(path))
    except Exception as e:  # scipy raises several types for corrupt files
        raise ParseError(f"{path}: not a readable MATLAB file ({e})") from None
    need = {"DR": 3, "TD": 4, "GT": 4, "DRp": 4, "TL": 3}
    out = {}
    for k, nc in need.items():
        if k not in m:
            raise ParseError(f"{path}: variable {k} missing")
        out[k] = _check_array(str(path), k, m[k], nc,
                              nonneg={"TD": (3,)}.get(k, ()),
                              increasing=0 if k in ("DR", "GT", "DRp") else None)
    return out


def _read_txt(folder: Path, n: int) -> dict[str, np.ndarray]:
    f = lambda s: folder / f"Plaza{n}_{s}.txt"  # noqa: E731
    out = {
        "DR": read_numeric_table(f("DR"), 3, increasing=0)[0],
        "TD": read_numeric_table(f("TD"), 4, nonnegative=(3,), integer=(1, 2))[0],
        "GT": read_numeric_table(f("GT"), 4, increasing=0)[0],
        "TL": read_numeric_table(f("TL"), 3, integer=(0,))[0],
    }
    out["DRp"] = read_numeric_table(f("DRp"), 4, increasing=0)[0] if f("DRp").exists() else None
    return out


def _split_steps(t0: float, dr: np.ndarray, range_times: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Keyframes at every DR step end and every range time; returns (times, deltas, range keyframe index).

    A DR step (d, 0, dh) over (t_a, t_b] cut at fraction f gives the piece P(f) = (f d, 0, f dh); the
    deltas between cuts are P(f_a)^-1 P(f_b), so the pieces compose exactly to the step.
    """
    import gtsam
    times = [t0]
    deltas: list[np.ndarray] = []
    kf_of_range = np.empty(len(range_times), dtype=int)
    k = 0
    K = len(range_times)
    while k < K and range_times[k] <= t0:
        kf_of_range[k] = 0
        k += 1
    ta = t0
    for tb, d, dh in dr:
        cuts = []
        while k < K and range_times[k] <= tb:
            cuts.append((range_times[k], k))
            k += 1
        prev = gtsam.Pose2()
        for tr, idx in cuts:
            if tr >= tb:
                kf_of_range[idx] = -1  # lands on the step end
                continue
            if tr == times[-1]:
                kf_of_range[idx] = len(times) - 1
                continue
            f = (tr - ta) / (tb - ta) if tb > ta else 1.0
            cur = gtsam.Pose2(f * d, 0.0, f * dh)
            rel = prev.between(cur)
            deltas.append(np.array([rel.x(), rel.y(), rel.theta()]))
            times.append(tr)
            kf_of_range[idx] = len(times) - 1
            prev = cur
        rel = prev.between(gtsam.Pose2(d, 0.0, dh))
        deltas.append(np.array([rel.x(), rel.y(), rel.theta()]))
        times.append(tb)
        for tr, idx in cuts:
            if kf_of_range[idx] == -1:
                kf_of_range[idx] = len(times) - 1
        ta = tb
    kf_of_range[k:] = len(times) - 1  # ranges after the last DR row
    return np.asarray(times), np.asarray(deltas).reshape(-1, 3), kf_of_range


def load_plaza(source: str | Path = "plaza2") -> LandmarkLog:
    """Read Plaza 1 or 2 into a LandmarkLog (range-only; bearings NaN).

    ``source``: "plaza1" / "plaza2" (the gtsam wheel's .mat), a ``PlazaN_.mat`` path, or a folder
    with the ``PlazaN_*.txt`` files (``"shared:plaza2"`` = the shared data folder's text extracts).
    """
    s = str(source)
    if s.lower() in PLAZA_NAMES:
        n = PLAZA_NAMES[s.lower()]
        p = _wheel_mat(n)
        raw, origin = _read_mat(p), f"gtsam wheel: {p}"
    elif s.lower().startswith("shared:") and s.lower()[7:] in PLAZA_NAMES:
        n = PLAZA_NAMES[s.lower()[7:]]
        raw, origin = _read_txt(data_root() / "plaza", n), str(data_root() / "plaza")
    else:
        p = Path(source)
        name = p.name.lower()
        n = 2 if "plaza2" in name else 1 if "plaza1" in name else None
        if p.is_dir():
            cands = sorted(p.glob("Plaza*_DR.txt"))
            if not cands:
                raise FileNotFoundError(f"{p}: no PlazaN_DR.txt in this folder")
            n = int(cands[-1].name[5]) if n is None else n
            raw, origin = _read_txt(p, n), str(p)
        elif p.suffix == ".mat":
            if not p.exists():
                raise FileNotFoundError(f"{p} not found")
            raw, origin = _read_mat(p), str(p)
            n = n or 0
        else:
            raise ValueError(f"dataset {source!r}: expected plaza1, plaza2, a PlazaN_.mat or a folder of PlazaN_*.txt")
    dr, td, gt, tl = raw["DR"], raw["TD"], raw["GT"], raw["TL"]
    # Plaza 1's TD has two blocks out of time order (rows 1989 and ...): ranges are keyed by time,
    # so sort them (stable); the row count is unchanged
    td = td[np.argsort(td[:, 0], kind="stable")]
    drp = raw["DRp"]
    t0 = float(gt[0, 0]) if drp is None else float(min(drp[0, 0], gt[0, 0], dr[0, 0]))
    if drp is not None:
        start = drp[0, 1:4].copy()
    else:  # the text folder without DRp: GT start position, heading offset as gtsam's example
        start = gt[0, 1:4] + np.array([0.0, 0.0, np.pi if n == 2 else 0.0])
    t0 = min(t0, float(gt[0, 0]))
    times, deltas, kf = _split_steps(t0, dr, td[:, 0])
    beacons = {int(r[0]): r[1:3].copy() for r in tl}
    unknown = set(np.unique(td[:, 2]).astype(int)) - set(beacons)
    if unknown:
        raise ParseError(f"{origin}: TD refers to beacon id(s) {sorted(unknown)} absent from TL")
    return LandmarkLog(
        name=f"plaza{n}", times=times, odometry=deltas, start=start,
        meas_pose=kf, meas_landmark=td[:, 2].astype(int), meas_range=td[:, 3].copy(),
        meas_bearing=np.full(len(td), np.nan),
        gt_times=gt[:, 0].copy(), gt_poses=gt[:, 1:4].copy(), gt_landmarks=beacons,
        extra={"source": origin, "dr_rows": len(dr), "td_rows": len(td), "gt_rows": len(gt),
               "dr_times": dr[:, 0].copy(), "dr_steps": dr[:, 1:].copy(),
               "drp": None if drp is None else drp.copy()})
