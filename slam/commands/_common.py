"""Pieces every ``sensor-slam`` command shares: the trajectory / progress flags, checks of input
and output paths made BEFORE the work starts, and keeping native libraries off stdout."""
from __future__ import annotations

import argparse
import contextlib
import os
import sys
from pathlib import Path
from typing import Iterator

from slam.trajectory import FORMATS, write_trajectory


def add_trajectory_args(parser: argparse.ArgumentParser) -> None:
    """``--trajectory FILE [--format tum|kitti|plain]`` (TUM by default)."""
    parser.add_argument("--trajectory", type=Path, default=None, metavar="FILE",
                        help="write the estimated trajectory (see --format)")
    parser.add_argument("--format", dest="trajectory_format", choices=FORMATS, default="tum",
                        help="trajectory file format: tum 'timestamp x y z qx qy qz qw' (default), "
                             "kitti (3x4 row-major, no timestamps), plain 'timestamp x y theta' "
                             "(Pose2) / 'timestamp x y z roll pitch yaw' (Pose3)")


def write_trajectory_arg(args: argparse.Namespace, times, poses) -> Path | None:
    """Write ``--trajectory`` (if given) in ``--format``; returns the path written or None."""
    path = getattr(args, "trajectory", None)
    if path is None:
        return None
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_trajectory(path, times, poses, getattr(args, "trajectory_format", "tum"))


def add_progress_arg(parser: argparse.ArgumentParser) -> None:
    """``--no-progress``: the one progress-bar flag of every command (bars go to stderr)."""
    parser.add_argument("--no-progress", dest="progress", action="store_false",
                        help="no progress bar on stderr")


def check_output_file(path: Path | None, flag: str) -> None:
    """``flag`` names a file we will write: it must not be a directory, and its nearest existing
    ancestor must be a writable directory (missing parents are created when writing)."""
    if path is None:
        return
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{flag} {path}: is a directory (expected a file name)")
    _check_parent(path, flag)


def check_output_dir(path: Path | None, flag: str) -> None:
    """``flag`` names a folder we will write into: not an existing file; writable."""
    if path is None:
        return
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{flag} {path}: exists and is not a directory")
    if path.is_dir():
        if not os.access(path, os.W_OK | os.X_OK):
            raise ValueError(f"{flag} {path}: directory is not writable")
        return
    _check_parent(path, flag)


def _check_parent(path: Path, flag: str) -> None:
    parent = path.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise ValueError(f"{flag} {path}: {parent} is not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"{flag} {path}: {parent} is not writable")


def check_input_file(path: Path | None, flag: str) -> None:
    """``flag`` names a file we will read: it must exist and be a regular file."""
    if path is None:
        return
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{flag} {path}: is a directory (expected a file)")
    if not path.exists():
        raise FileNotFoundError(f"{flag} {path}: no such file")


def check_outputs(args: argparse.Namespace, **flags: str) -> None:
    """Check the output files ``args.<attr>`` for every ``attr=flag`` (plus ``--trajectory``)."""
    check_output_file(getattr(args, "trajectory", None), "--trajectory")
    for attr, flag in flags.items():
        check_output_file(getattr(args, attr, None), flag)


@contextlib.contextmanager
def native_stdout_to_stderr() -> Iterator[None]:
    """Send everything written to file descriptor 1 (open3d's C++ warnings, Python prints) to
    stderr while the block runs, so stdout holds only the command's results."""
    sys.stdout.flush()
    try:
        fd, err = sys.stdout.fileno(), sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):  # captured streams (tests): nothing native to move
        yield
        return
    saved = os.dup(fd)
    try:
        sys.stderr.flush()
        os.dup2(err, fd)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, fd)
        os.close(saved)


def quiet_open3d() -> None:
    """open3d prints only errors (its warnings would otherwise go to stdout)."""
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)


@contextlib.contextmanager
def reading(path: Path | None, flag: str) -> Iterator[None]:
    """Check ``path`` is a readable file, then turn the errors of reading it (a truncated or fake
    .bz2 / .gz: OSError, EOFError, zlib / lzma errors) into one ValueError naming flag and file."""
    import lzma
    import zlib

    check_input_file(path, flag)
    try:
        yield
    except (EOFError, zlib.error, lzma.LZMAError, UnicodeDecodeError) as e:
        raise ValueError(f"{flag} {path}: {type(e).__name__}: {e} (truncated or corrupt file?)") from None
    except OSError as e:
        if isinstance(e, (FileNotFoundError, PermissionError, IsADirectoryError)) and e.filename:
            raise
        raise ValueError(f"{flag} {path}: {type(e).__name__}: {e} (truncated, corrupt or not "
                         f"compressed as its name says?)") from None


@contextlib.contextmanager
def native_output_in_errors() -> Iterator[None]:
    """Collect what native code (open3d's RPly / PCD readers) prints on fd 1 / fd 2 while the
    block runs; an exception of the block gets it appended (one line, ``native: ...``), and on
    success it is passed on to stderr. Python-level streams that are not real files: no-op."""
    import tempfile

    sys.stdout.flush()
    sys.stderr.flush()
    try:
        fds = (sys.stdout.fileno(), sys.stderr.fileno())
    except (AttributeError, OSError, ValueError):
        yield
        return
    saved = [os.dup(fd) for fd in fds]
    with tempfile.TemporaryFile() as tmp:
        for fd in fds:
            os.dup2(tmp.fileno(), fd)
        failure: BaseException | None = None
        try:
            yield
        except Exception as e:  # noqa: BLE001  (re-raised below with the native text)
            failure = e
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            for fd, s in zip(fds, saved):
                os.dup2(s, fd)
                os.close(s)
        tmp.seek(0)
        text = " ".join(tmp.read().decode("utf-8", "replace").split())
    if failure is not None:
        if text and isinstance(failure, ValueError):
            raise ValueError(f"{failure} (native: {text[:300]})") from None
        raise failure
    if text:
        print(text, file=sys.stderr)
