"""``sensor-slam``: thin command line; each subcommand lives in ``slam/commands/<name>.py``.

A command module defines ``register(subparsers)`` that adds its parser and sets
``func=run`` via ``set_defaults``; ``run(args) -> int`` does the work.
"""
from __future__ import annotations

import argparse
import bz2  # noqa: F401  (its errors are OSError / EOFError, caught below)
import importlib
import lzma
import os
import sys
import zlib

COMMANDS = ("demo", "fit", "landmarks", "laser", "lidar", "localize")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sensor-slam",
        description="Probabilistic sensor models (beam, likelihood field, landmarks) as GTSAM factors: "
                    "the demo, EM fitting and SLAM pipelines on real data.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {version()}")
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


def version() -> str:
    """The installed package version (or pyproject.toml's, run from a checkout)."""
    try:
        from importlib.metadata import version as v
        return v("gtsam-sensor-models")
    except Exception:  # noqa: BLE001  (not installed: read the checkout's pyproject.toml)
        import re
        from pathlib import Path
        text = (Path(__file__).resolve().parents[1] / "pyproject.toml").read_text()
        m = re.search(r'^version\s*=\s*"([^"]+)"', text, re.M)
        return m.group(1) if m else "unknown"


# bad input of any kind: a truncated / fake .bz2 / .gz (OSError, EOFError, zlib / lzma errors), a
# directory where a file belongs (IsADirectoryError is an OSError), bad numbers (ValueError)
USER_ERRORS = (ValueError, OSError, EOFError, zlib.error, lzma.LZMAError, MemoryError, KeyError)
DEBUG_ENV = "SENSOR_SLAM_DEBUG"


def _one_line(e: BaseException) -> str:
    msg = " ".join(str(e).split()) or type(e).__name__
    if isinstance(e, OSError) and e.filename is not None and str(e.filename) not in msg:
        msg = f"{e.filename}: {msg}"
    if isinstance(e, (EOFError, zlib.error, lzma.LZMAError)) or type(e) is OSError:
        msg = f"{type(e).__name__}: {msg} (truncated or not really compressed?)"
    return msg


def main(argv: list[str] | None = None) -> int:
    """Run one command; any failure prints ONE line on stderr and returns 2 (set
    $SENSOR_SLAM_DEBUG=1 to get the traceback instead)."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f"sensor-slam {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001  (never a traceback; USER_ERRORS are the expected ones)
        if os.environ.get(DEBUG_ENV):
            raise
        kind = "error" if isinstance(e, USER_ERRORS) else f"internal error ({type(e).__name__})"
        print(f"sensor-slam {args.command}: {kind}: {_one_line(e)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
