"""Point-cloud readers: round trips through PCD / PLY / .bin, folder order, bad files."""
from __future__ import annotations

import numpy as np
import pytest

from slam.datasets.pointclouds import (FolderReader, read_bin, read_cloud, read_matrix4, write_bin,
                                       write_cloud)


@pytest.fixture
def cloud():
    return np.random.default_rng(0).normal(size=(500, 3)) * 5


@pytest.mark.parametrize("suffix", [".pcd", ".ply", ".bin"])
def test_round_trip(tmp_path, cloud, suffix):
    p = write_cloud(tmp_path / f"a{suffix}", cloud)
    back = read_cloud(p)
    assert back.shape == cloud.shape and back.dtype == np.float64
    tol = 1e-5 if suffix == ".bin" else 1e-9  # .bin is float32
    np.testing.assert_allclose(back, cloud, atol=tol * 10)


def test_bin_intensity_dropped(tmp_path, cloud):
    p = write_bin(tmp_path / "k.bin", cloud, intensity=np.arange(len(cloud)))
    raw = np.fromfile(p, dtype=np.float32).reshape(-1, 4)
    assert raw[7, 3] == 7
    np.testing.assert_allclose(read_bin(p), cloud, atol=1e-4)


def test_folder_reader_sorted(tmp_path, cloud):
    for i in (10, 2, 1):
        write_bin(tmp_path / f"{i:06d}.bin", cloud + i)
    (tmp_path / "notes.txt").write_text("not a cloud")
    r = FolderReader(tmp_path)
    assert len(r) == 3 and [f.name for f in r.files] == ["000001.bin", "000002.bin", "000010.bin"]
    frames = list(r)
    np.testing.assert_allclose(frames[2], cloud + 10, atol=1e-4)


def test_bad_files_name_the_file(tmp_path):
    bad = tmp_path / "broken.bin"
    bad.write_bytes(b"\x00" * 10)
    with pytest.raises(ValueError, match="broken.bin"):
        read_bin(bad)
    junk = tmp_path / "junk.pcd"
    junk.write_text("this is not a pcd file\n")
    with pytest.raises(ValueError, match="junk.pcd"):
        read_cloud(junk)
    with pytest.raises(FileNotFoundError, match="missing.ply"):
        read_cloud(tmp_path / "missing.ply")
    with pytest.raises(ValueError, match="cloud.xyz"):
        read_cloud(tmp_path / "cloud.xyz")
    nan = tmp_path / "nan.bin"
    np.full((4, 4), np.nan, dtype=np.float32).tofile(nan)
    with pytest.raises(ValueError, match="nan.bin"):
        read_bin(nan)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="empty"):
        FolderReader(empty)


def test_matrix4(tmp_path):
    p = tmp_path / "T.txt"
    np.savetxt(p, np.eye(4))
    np.testing.assert_allclose(read_matrix4(p), np.eye(4))
    p.write_text("1 2 3\n")
    with pytest.raises(ValueError, match="T.txt"):
        read_matrix4(p)


def test_real_hdl32_pcd(shared_data):
    p = shared_data("lidar3d_hdl32_pair", "251370668.pcd")
    xyz = read_cloud(p)
    assert xyz.shape == (69088, 3)
    r = np.linalg.norm(xyz, axis=1)
    assert 70 < r.max() < 80
