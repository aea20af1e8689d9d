"""The landmark-log reader registry: dataset names and file formats -> a reader returning a LandmarkLog.

``READERS``: one ``Reader`` per format (plaza, mrclam, victoria): the names it answers to, a
``sniff(path)`` test for files and folders, and ``load(source, robot)``. ``load_dataset(name_or_path,
robot=1)`` looks a name up, or asks each reader whether it recognises the path. ``robot`` is for
multi-robot formats only (MR.CLAM); elsewhere a robot other than the default is an error.
A new format is one ``Reader`` entry here and a module beside this one.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from slam.datasets.landmark_log import LandmarkLog


@dataclass(frozen=True)
class Reader:
    """One landmark-log format."""
    kind: str                                     # plaza | mrclam | victoria
    names: tuple[str, ...]                        # dataset names it answers to
    sniff: Callable[[Path], bool]                 # True when a path holds this format
    load: Callable[[str | Path, int], LandmarkLog]
    has_robots: bool = False


def _load_plaza(src, robot: int) -> LandmarkLog:
    from slam.datasets.plaza import load_plaza
    return load_plaza(src)


def _load_mrclam(src, robot: int) -> LandmarkLog:
    from slam.datasets.mrclam import load_mrclam
    return load_mrclam(None if str(src).lower() == "mrclam7" else src, robot=robot)


def _load_victoria(src, robot: int) -> LandmarkLog:
    from slam.datasets.victoria import load_victoria
    return load_victoria(None if str(src).lower() == "victoria" else src)


READERS: tuple[Reader, ...] = (
    Reader("plaza", ("plaza1", "plaza2"),
           lambda p: p.suffix == ".mat" or (p.is_dir() and any(p.glob("Plaza*_DR.txt"))), _load_plaza),
    Reader("mrclam", ("mrclam7",), lambda p: p.is_dir() and any(p.glob("Robot*_Odometry.dat*")),
           _load_mrclam, has_robots=True),
    Reader("victoria", ("victoria",), lambda p: p.is_file() and p.suffix in (".txt", ".gz", ".bz2", ""),
           _load_victoria),
)
DATASETS = tuple(n for r in READERS for n in r.names)


def reader_for(name: str | Path) -> Reader:
    """The reader of a dataset name or of a file / folder (ValueError / FileNotFoundError naming it)."""
    s = str(name).lower()
    for r in READERS:
        if s in r.names or (r.kind == "plaza" and s.startswith("shared:plaza")):
            return r
    p = Path(name)
    if not p.exists():
        raise FileNotFoundError(f"dataset {name!r}: not one of {DATASETS} and no such file or folder")
    for r in READERS:
        if r.sniff(p):
            return r
    raise ValueError(f"dataset {name!r}: cannot tell its format (Plaza .mat/folder, MR.CLAM folder, victoria .txt)")


def load_dataset(name: str | Path, robot: int | None = None) -> LandmarkLog:
    """A LandmarkLog by name (plaza1, plaza2, mrclam7, victoria) or by path."""
    r = reader_for(name)
    if robot is not None and not r.has_robots and robot != 1:
        raise ValueError(f"robot: dataset {name!r} ({r.kind}) has no robots to choose from")
    return r.load(name, 1 if robot is None else int(robot))
