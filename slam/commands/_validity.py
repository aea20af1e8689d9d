"""Checks of a command's arguments and loaded data made BEFORE the work starts, so a run that
cannot give a valid result fails in a second with one line instead of after minutes (or worse,
prints a number that only looks valid)."""
from __future__ import annotations

import argparse
from pathlib import Path

# a landmark log whose odometry / ground truth covers less than this share of its landmark
# measurements is cut short (the complete MR.CLAM 7 logs: 0 of 1822..4425 outside, every robot)
MAX_OUTSIDE_SHARE = 0.1


def _is_mrclam(dataset: str) -> bool:
    s = str(dataset).lower()
    if s == "mrclam7":
        return True
    p = Path(dataset)
    return p.is_dir() and any(p.glob("Robot*_Odometry.dat*"))


def check_landmark_args(args: argparse.Namespace) -> None:
    """``landmarks``: --robot only for a dataset with robots (MR.CLAM); victoria needs range-bearing."""
    if args.robot is not None:
        if not _is_mrclam(args.dataset):
            raise ValueError(f"--robot: dataset {args.dataset!r} has no robots to choose from "
                             f"(only MR.CLAM: mrclam7 or an MR.CLAM folder)")
        if not 1 <= args.robot <= 5:
            raise ValueError(f"--robot: MR.CLAM robots are 1-5, got {args.robot}")
    if str(args.dataset).lower() == "victoria":
        check_victoria_sensor(args.sensor)


def check_victoria_sensor(sensor: str | None) -> None:
    """Victoria Park has no ground truth; its one score is the error of our estimate on gtsam's
    own graph of the file, which needs every landmark: range-only / bearing-only initialisation
    leaves 72 / 90 of them without an estimate (measured), so only range-bearing gives a result."""
    if sensor not in (None, "range-bearing"):
        raise ValueError(f"--sensor {sensor}: Victoria Park is scored only on gtsam's own graph of the "
                         f"file, which needs an estimate of every landmark; {sensor}-only leaves many "
                         f"uninitialised: use --sensor range-bearing")


def check_landmark_log(log, sensor: str) -> dict:
    """After loading, before the run: victoria-style logs need range-bearing; a log whose
    odometry / ground truth stops before its measurements do (a cut file) is an error. Returns
    the flags to put in the result."""
    if log.name == "victoria":
        check_victoria_sensor(sensor)
    outside = int(log.extra.get("outside_time_rows", 0))
    total = int(log.extra.get("landmark_rows", len(log.meas_pose) + outside))
    if total and outside > MAX_OUTSIDE_SHARE * total:
        raise ValueError(f"{log.extra.get('source', log.name)}: {outside} of {total} landmark measurements "
                         f"lie outside the time span of the odometry / ground truth "
                         f"({log.times[0]:.3f}..{log.times[-1]:.3f} s, {len(log.times)} poses): "
                         f"is a file cut short?")
    return {"measurements_outside_time": outside}


# open3d / kiss-icp index voxels with 32-bit integers: a cloud wider than this many voxels fails
# deep inside open3d ("voxel_size is too small") after the work before it
MAX_VOXELS_PER_AXIS = 2 ** 31 - 1


def check_frames(frames, cfg, names=None) -> None:
    """``lidar --frames``: every cloud's extent must fit the 32-bit voxel index of the smallest
    voxel the pipeline uses (a stray point at 1e15 m otherwise fails in open3d mid-run)."""
    import numpy as np

    voxels = [v for v in (cfg.source_voxel, cfg.field_voxel, cfg.refine_voxel, cfg.map_voxel,
                          cfg.kiss_voxel_size) if v]
    limit = min(voxels) * MAX_VOXELS_PER_AXIS
    for i, f in enumerate(frames):
        f = np.asarray(f, dtype=float)
        ext = float((f.max(axis=0) - f.min(axis=0)).max()) if len(f) else 0.0
        if ext >= limit:
            j = int(np.abs(f).max(axis=1).argmax())
            name = names[i] if names is not None else f"frames[{i}]"
            raise ValueError(f"{name}: cloud spans {ext:.3g} m (point {j} at {np.round(f[j], 3).tolist()}), "
                             f"more than {MAX_VOXELS_PER_AXIS} voxels of {min(voxels)} m: a stray point?")
