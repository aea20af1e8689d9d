"""Laser SLAM 2D, how much one run's figure is worth: the defaults on the same log with its
odometry nudged, every odometry pose from scan s on shifted by ``--shift`` m in x (a change no
sensor could tell from noise), for several s. A pipeline that generalises gives about the same
map for all of them; where one run's score doubles after a 1 cm nudge, that score is a draw from
a wide distribution and a change judged on one run is judged on noise.

    .venv/bin/python benchmarks/laser2d_fragility.py --log mit_csail --from-scans 200,700,1000
    .venv/bin/python benchmarks/laser2d_fragility.py --log fr_clinic --from-scans 1500 --no-as-logged \
        --set front_end.recover_keyframes=True --set retime_stalls=True

``--set`` changes one field of ``LaserConfig`` (``front_end.``, ``loops.``, ``smoother.``, ``map.``
for the nested ones) for every run of the table: how a flag that is off is measured under the
same nudges as the defaults.

Prints a markdown table (BENCHMARKS.md, "Laser SLAM 2D"): per run the closures, the relations
error where the log has relations, ``map_inconsistency``; then the median and the range.
"""
from __future__ import annotations

import argparse
import ast
import dataclasses
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from laser2d import RUNS, load  # noqa: E402

from slam.consistency import map_inconsistency  # noqa: E402
from slam.datasets.carmen import laser_mount  # noqa: E402
from slam.evaluate import relations_error  # noqa: E402
from slam.laser2d import LaserConfig, odometry_at_scans, run_laser_slam  # noqa: E402


def nudged(odometry: np.ndarray, start: int, shift: float) -> np.ndarray:
    """The odometry poses with every pose from index ``start`` on moved by ``shift`` m in x."""
    out = odometry.copy()
    out[start:, 0] += shift
    return out


def with_overrides(config: LaserConfig, overrides: list[str]) -> LaserConfig:
    """``config`` with each ``"a.b=value"`` set (value a Python literal, else the string);
    ValueError naming the override if the field does not exist."""
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set {item!r}: expected FIELD=VALUE")
        try:
            value = ast.literal_eval(raw)
        except (ValueError, SyntaxError):
            value = raw
        *path, name = key.split(".")
        parts = [config]
        for p in path:
            if not dataclasses.is_dataclass(parts[-1]) or p not in {f.name for f in dataclasses.fields(parts[-1])}:
                raise ValueError(f"--set {item!r}: no configuration group {p!r}")
            parts.append(getattr(parts[-1], p))
        if name not in {f.name for f in dataclasses.fields(parts[-1])}:
            raise ValueError(f"--set {item!r}: {type(parts[-1]).__name__} has no field {name!r}")
        new = dataclasses.replace(parts[-1], **{name: value})
        for owner, p in zip(reversed(parts[:-1]), reversed(path)):
            new = dataclasses.replace(owner, **{p: new})
        config = new
    return config


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", choices=tuple(RUNS), required=True)
    ap.add_argument("--from-scans", default="200,700,1000", help="comma-separated scan indices s")
    ap.add_argument("--shift", type=float, default=0.01, help="x shift of the odometry from scan s on (m)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="LaserConfig field for every run, e.g. front_end.recover_keyframes=True (repeatable)")
    ap.add_argument("--no-as-logged", action="store_true", help="only the nudged runs")
    args = ap.parse_args(argv)
    try:
        config = with_overrides(LaserConfig(progress=False), args.set)
    except ValueError as e:
        print(e, file=sys.stderr)
        return 2
    try:
        starts = [int(v) for v in args.from_scans.split(",") if v.strip()]
    except ValueError:
        print(f"--from-scans: comma-separated integers expected, got {args.from_scans!r}", file=sys.stderr)
        return 2
    log, odo, odo_mode, rel = load(args.log, None)
    config = dataclasses.replace(config, odometry=odo_mode)
    if any(not 0 < s < len(log.scans) for s in starts):
        print(f"--from-scans: every s must lie in 1..{len(log.scans) - 1}, got {starts}", file=sys.stderr)
        return 2
    mount = laser_mount(log.scans, log.params)
    base = odo if odo is not None else odometry_at_scans(log.scans, stalls=config.retime_stalls)   # as run_laser_slam
    rows = []
    for s in ([] if args.no_as_logged else [None]) + starts:
        o = base if s is None else nudged(base, s, args.shift)
        load0, t0 = os.getloadavg()[0], time.perf_counter()
        res = run_laser_slam(log.scans, config, odometry=o, mount=mount)
        sec = time.perf_counter() - t0
        err = relations_error((res.stamps, res.robot_poses), rel)["trans_mean_m"] if rel is not None else None
        inc = map_inconsistency(log.scans, np.asarray(res.poses))
        rows.append((s, res.accepted_closures, len(res.loop_closures), err, inc, sec, load0))
        print(f"s={s}: {inc:.4f}" + (f", {err:.4f} m" if err is not None else "") + f", {sec:.0f} s", file=sys.stderr)
    what = "defaults" + "".join(f", {v}" for v in args.set)
    print(f"\n{args.log}, {len(log.scans)} scans, {what}, odometry from scan s on shifted {args.shift:g} m in x\n")
    print("| odometry | closures (accepted/verified) | trans err m | `map_inconsistency` | seconds (load) |")
    print("|---|---|---|---|---|")
    for s, a, v, err, inc, sec, l0 in rows:
        e = f"{err:.4f}" if err is not None else ""
        print(f"| {'as logged' if s is None else f's = {s}'} | {a}/{v} | {e} | {inc:.4f} | {sec:.0f} ({l0:.1f}) |")
    inc = np.array([r[4] for r in rows])
    line = f"| median (min-max) | | "
    if rel is not None:
        e = np.array([r[3] for r in rows])
        line += f"{np.median(e):.4f} ({e.min():.4f}-{e.max():.4f})"
    print(line + f" | {np.median(inc):.4f} ({inc.min():.4f}-{inc.max():.4f}) | |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
