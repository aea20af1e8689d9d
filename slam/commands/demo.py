"""``sensor-slam demo``: the main job on embedded defaults (no download, no arguments needed).

Each section is ``"module:function"``; the function takes the output folder and prints its part.
"""
from __future__ import annotations

import argparse
import importlib
import time
from pathlib import Path

SECTIONS: list[tuple[str, str]] = [
    ("Plaza 2 range-only SLAM from the gtsam wheel: ours vs gtsam's example practice", "slam.landmark_demo:demo"),
    ("Beam model: EM recovers the mixture parameters of a simulated laser", "slam.demos:beam_em"),
    ("Occupancy grid mapping + likelihood field of a simulated room (map_server PGM/YAML)", "slam.grid_demo:occupancy_demo"),
    ("Laser SLAM in a simulated room", "slam.demos:laser_slam"),
    ("LiDAR 3D: real HDL-32 pair alignment + simulated drive (kiss-icp vs our Pose3 smoothing)", "slam.commands.lidar:demo"),
    ("Landmark factors: self-tuned mixture noise in gtsam's own factors vs gtsam's robust losses", "slam.landmark_demo:mixture_demo"),
]


def register(sub) -> None:
    p = sub.add_parser("demo", help="run the main job on its embedded defaults")
    p.add_argument("--out", type=Path, default=Path("out"), help="folder for PNG plots and results")
    p.add_argument("--only", default=None, help="run only sections whose title contains this word")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from slam.commands._common import check_output_dir

    check_output_dir(args.out, "--out")
    chosen = [(t, f) for t, f in SECTIONS if not args.only or args.only.lower() in t.lower()]
    if not chosen:
        raise ValueError(f"--only {args.only!r}: no section title contains it (titles: "
                         + "; ".join(t for t, _ in SECTIONS) + ")")
    args.out.mkdir(parents=True, exist_ok=True)
    for title, target in chosen:
        module, func = target.split(":")
        print(f"\n=== {title}")
        t0 = time.perf_counter()
        getattr(importlib.import_module(module), func)(args.out)
        print(f"--- {time.perf_counter() - t0:.1f} s")
    return 0
