"""Point-cloud readers: PCD and PLY through open3d, KITTI-style ``.bin`` through numpy.

Every reader returns an (N, 3) float64 array of x, y, z in the sensor frame. Bad files raise
``ValueError`` / ``FileNotFoundError`` naming the file. open3d is imported inside the functions
that need it (never at import time of this module).
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterator

import numpy as np

SUFFIXES = (".pcd", ".ply", ".bin")


def _check_xyz(path: Path, xyz: np.ndarray) -> np.ndarray:
    """(N, 3) float64, non-empty, finite rows only (NaN rows of organised clouds are dropped)."""
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    xyz = xyz[np.isfinite(xyz).all(axis=1)]
    if len(xyz) == 0:
        raise ValueError(f"{path}: point cloud holds no finite points")
    return xyz


def read_bin(path: str | Path) -> np.ndarray:
    """KITTI velodyne ``.bin``: float32 records (x, y, z, intensity) -> (N, 3) float64."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size == 0 or raw.size % 4:
        raise ValueError(f"{path}: size {path.stat().st_size} bytes is not a whole number of "
                         "16-byte (x, y, z, intensity) float32 records")
    return _check_xyz(path, raw.reshape(-1, 4)[:, :3])


def write_bin(path: str | Path, xyz: np.ndarray, intensity: np.ndarray | None = None) -> Path:
    """Write a KITTI-style ``.bin`` (float32 x, y, z, intensity; intensity 0 when not given)."""
    path = Path(path)
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    rec = np.zeros((len(xyz), 4), dtype=np.float32)
    rec[:, :3] = xyz
    if intensity is not None:
        rec[:, 3] = np.asarray(intensity, dtype=np.float32).reshape(-1)
    rec.tofile(path)
    return path


def _read_open3d(path: Path) -> np.ndarray:
    import open3d as o3d  # 3D work runs here

    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    # open3d only logs a warning on a malformed file and returns an empty cloud
    pcd = o3d.io.read_point_cloud(str(path), format=path.suffix.lower().lstrip("."),
                                  remove_nan_points=False, remove_infinite_points=False)
    if not pcd.has_points():
        raise ValueError(f"{path}: open3d could not read any point (malformed or empty "
                         f"{path.suffix.lower()} file)")
    return _check_xyz(path, np.asarray(pcd.points))


def read_pcd(path: str | Path) -> np.ndarray:
    """PCD (ascii / binary / binary_compressed) through open3d -> (N, 3) float64."""
    return _read_open3d(Path(path))


def read_ply(path: str | Path) -> np.ndarray:
    """PLY point cloud through open3d -> (N, 3) float64."""
    return _read_open3d(Path(path))


def write_cloud(path: str | Path, xyz: np.ndarray) -> Path:
    """Write ``xyz`` as PCD / PLY (open3d) or ``.bin`` (numpy), chosen by the suffix."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".bin":
        return write_bin(path, xyz)
    if suffix not in (".pcd", ".ply"):
        raise ValueError(f"{path}: unknown point-cloud suffix {suffix!r} (use one of {SUFFIXES})")
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(xyz, dtype=np.float64).reshape(-1, 3)))
    if not o3d.io.write_point_cloud(str(path), pcd):
        raise ValueError(f"{path}: open3d failed to write the point cloud")
    return path


def read_cloud(path: str | Path) -> np.ndarray:
    """Read one cloud, the format chosen by the suffix (.pcd, .ply, .bin)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".bin":
        return read_bin(path)
    if suffix in (".pcd", ".ply"):
        return _read_open3d(path)
    raise ValueError(f"{path}: unknown point-cloud suffix {suffix!r} (use one of {SUFFIXES})")


def list_frames(folder: str | Path) -> list[Path]:
    """The point-cloud files of ``folder`` in sorted (lexicographic) order."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such folder")
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in SUFFIXES)
    if not files:
        raise ValueError(f"{folder}: holds no point-cloud file ({', '.join(SUFFIXES)})")
    return files


class FolderReader:
    """A folder of clouds as a sequence: ``len(reader)``, ``reader[i] -> (N, 3)``, iteration."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        self.files = list_frames(self.folder)

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, i: int) -> np.ndarray:
        return read_cloud(self.files[i])

    def __iter__(self) -> Iterator[np.ndarray]:
        for f in self.files:
            yield read_cloud(f)


def read_matrix4(path: str | Path) -> np.ndarray:
    """A 4x4 homogeneous transform from a whitespace text file (row-major, 16 numbers)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        m = np.loadtxt(path, dtype=float).reshape(-1)
    except ValueError as e:
        raise ValueError(f"{path}: not a numeric 4x4 matrix ({e})") from None
    if m.size != 16:
        raise ValueError(f"{path}: expected 16 numbers (4x4 matrix), got {m.size}")
    m = m.reshape(4, 4)
    if not np.isfinite(m).all() or not np.allclose(m[3], [0, 0, 0, 1], atol=1e-6):
        raise ValueError(f"{path}: last row must be 0 0 0 1 and all entries finite")
    R = m[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-4):
        raise ValueError(f"{path}: upper-left 3x3 block is not a rotation")
    return m
