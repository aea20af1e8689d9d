"""``sensor-slam``: thin command line; each subcommand lives in ``slam/commands/<name>.py``.

A command module defines ``register(subparsers)`` that adds its parser and sets
``func=run`` via ``set_defaults``; ``run(args) -> int`` does the work.
"""
from __future__ import annotations

import argparse
import importlib
import sys

COMMANDS = ("demo", "fit", "landmarks", "laser", "lidar", "localize")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sensor-slam",
        description="Probabilistic sensor models (beam, likelihood field, landmarks) as GTSAM factors: "
                    "the demo, EM fitting and SLAM pipelines on real data.")
    sub = parser.add_subparsers(dest="command", required=True)
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"slam.commands.{name}")
        except ModuleNotFoundError as e:
            if e.name != f"slam.commands.{name}":
                raise
            continue
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as e:
        print(f"sensor-slam {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
