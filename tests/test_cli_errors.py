"""Issue 11.5: every failing ``sensor-slam`` command prints ONE line on stderr and exits 2 (never a
traceback), and output paths are checked before the run starts."""
import bz2
import gzip
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from slam.cli import COMMANDS, build_parser, main

REPO = Path(__file__).resolve().parents[1]


def fails(capsys, argv, *words):
    """main(argv) returns 2 with one stderr line holding every word; stdout stays empty."""
    assert main([str(a) for a in argv]) == 2
    cap = capsys.readouterr()
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1, cap.err
    assert "Traceback" not in cap.err and cap.out == ""
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


@pytest.fixture
def never_run(monkeypatch):
    """The pipelines must not start: checks happen before the work."""
    import slam.landmarks
    import slam.laser2d
    import slam.lidar3d

    def boom(*a, **k):
        raise AssertionError("the pipeline ran although an argument was bad")
    monkeypatch.setattr(slam.laser2d, "run_laser_slam", boom)
    monkeypatch.setattr(slam.landmarks, "run_landmark_slam", boom)
    monkeypatch.setattr(slam.lidar3d, "run_pipeline", boom)


def _intel_head(shared_data, n_bytes: int) -> bytes:
    return shared_data("intel_lab", "intel.clf.bz2").read_bytes()[:n_bytes]


def test_truncated_bz2_log(shared_data, tmp_path, capsys):
    p = tmp_path / "cut.clf.bz2"
    p.write_bytes(_intel_head(shared_data, 30000))
    fails(capsys, ["laser", "--log", p, "--no-progress"], "--log", "cut.clf.bz2", "EOFError")


def test_truncated_gz_log(shared_data, tmp_path, capsys):
    text = bz2.decompress(shared_data("intel_lab", "intel.clf.bz2").read_bytes())[:200000]
    p = tmp_path / "cut.clf.gz"
    p.write_bytes(gzip.compress(text)[:20000])
    fails(capsys, ["laser", "--log", p, "--no-progress"], "--log", "cut.clf.gz")


def test_plain_text_named_bz2(tmp_path, capsys):
    p = tmp_path / "plain.clf.bz2"
    p.write_text("FLASER 180 " + " ".join(["1.0"] * 180) + " 0 0 0 0 0 0 1.0 h 1.0\n")
    fails(capsys, ["laser", "--log", p, "--no-progress"], "--log", "plain.clf.bz2", "not compressed")


def test_directory_as_log(tmp_path, capsys):
    fails(capsys, ["laser", "--log", tmp_path, "--no-progress"], "--log", "is a directory")


def _linked_mrclam7(shared_data, tmp_path):
    """A folder of links to MR.CLAM Dataset 7's files, for a test to damage one of them."""
    src = shared_data("utias_mrclam", "MRCLAM_Dataset7")
    dst = tmp_path / "MRCLAM_Dataset7"
    dst.mkdir()
    for f in src.iterdir():
        (dst / f.name).symlink_to(f)
    return dst


def test_directory_as_measurement_file(shared_data, tmp_path, capsys, never_run):
    dst = _linked_mrclam7(shared_data, tmp_path)
    (dst / "Robot1_Measurement.dat").unlink()
    (dst / "Robot1_Measurement.dat").mkdir()
    fails(capsys, ["landmarks", "--dataset", dst, "--no-progress"], "Robot1_Measurement.dat", "directory")


def test_directory_as_fit_csv(tmp_path, capsys):
    fails(capsys, ["fit", "--csv", tmp_path, "--z-max", "8"], "--csv", "is a directory")


def test_trajectory_directory_checked_before_the_run(shared_data, tmp_path, capsys, never_run):
    log = shared_data("intel_lab", "intel.clf.bz2")
    fails(capsys, ["laser", "--log", log, "--trajectory", tmp_path, "--no-progress"], "--trajectory", "directory")
    fails(capsys, ["landmarks", "--dataset", "plaza2", "--trajectory", tmp_path], "--trajectory", "directory")
    fails(capsys, ["lidar", "--simulate", "--trajectory", tmp_path, "--out", tmp_path / "o"],
          "--trajectory", "directory")


def test_output_paths_checked_before_the_run(shared_data, tmp_path, capsys, never_run):
    log = shared_data("intel_lab", "intel.clf.bz2")
    afile = tmp_path / "afile"
    afile.write_text("x")
    fails(capsys, ["laser", "--log", log, "--map", tmp_path], "--map", "directory")
    fails(capsys, ["laser", "--log", log, "--map", afile / "map"], "--map", "not a directory")
    fails(capsys, ["laser", "--log", log, "--relations", tmp_path / "missing.relations"], "--relations")
    fails(capsys, ["landmarks", "--plot", tmp_path], "--plot", "directory")
    fails(capsys, ["landmarks", "--landmarks", tmp_path], "--landmarks", "directory")
    fails(capsys, ["lidar", "--simulate", "--out", afile], "--out", "not a directory")
    fails(capsys, ["fit", "--csv", afile, "--z-max", "8", "--plot", tmp_path], "--plot", "directory")
    if os.geteuid() != 0:  # root writes anywhere
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o500)
        fails(capsys, ["laser", "--log", log, "--trajectory", ro / "t.txt"], "--trajectory", "not writable")


def test_demo_out_existing_file_and_unknown_section(tmp_path, capsys):
    f = tmp_path / "out.txt"
    f.write_text("x")
    fails(capsys, ["demo", "--out", f], "--out", "not a directory")
    fails(capsys, ["demo", "--out", tmp_path / "d", "--only", "nosuchsection"], "--only", "nosuchsection")
    assert not (tmp_path / "d").exists()


def test_lidar_frames_with_a_point_at_1e15(tmp_path, capsys, never_run):
    from slam.datasets.pointclouds import write_bin

    rng = np.random.default_rng(0)
    for i in range(3):
        xyz = rng.uniform(-20, 20, size=(2000, 3))
        if i == 1:
            xyz[7] = [1e15, 0, 0]
        write_bin(tmp_path / f"{i:06d}.bin", xyz)
    fails(capsys, ["lidar", "--frames", tmp_path, "--out", tmp_path / "o", "--no-progress"],
          "000001.bin", "stray point")


def test_robot_for_a_dataset_without_robots(capsys):
    fails(capsys, ["landmarks", "--dataset", "plaza2", "--robot", "2"], "--robot", "no robots")
    fails(capsys, ["landmarks", "--dataset", "mrclam7", "--robot", "9"], "--robot", "1-5")


def test_version():
    r = subprocess.run([sys.executable, "-m", "slam", "--version"], cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.startswith("sensor-slam ") and r.stdout.split()[1][0].isdigit()


def test_one_progress_flag_style():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    with_bars = {"landmarks", "laser", "lidar"} | ({"localize"} & set(sub.choices))
    for name in with_bars:
        opts = {o for a in sub.choices[name]._actions for o in a.option_strings}
        assert "--no-progress" in opts and "--progress" not in opts, name
    for name, p in sub.choices.items():
        opts = {o for a in p._actions for o in a.option_strings}
        assert "--progress" not in opts, name
    assert set(sub.choices) <= set(COMMANDS)


def test_open3d_warnings_never_on_stdout(tmp_path):
    bad = tmp_path / "bad.pcd"
    bad.write_text("this is not a point cloud\n")
    r = subprocess.run([sys.executable, "-m", "slam", "lidar", "--pair", str(bad), str(bad), "--json"],
                       cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 2 and r.stdout == ""
    assert len(r.stderr.strip().splitlines()) == 1 and "bad.pcd" in r.stderr and "Traceback" not in r.stderr


def test_unexpected_exception_is_one_line(monkeypatch, capsys):
    import slam.commands.fit as fit

    def broken(args):
        raise RuntimeError("something\nbroke")
    monkeypatch.setattr(fit, "run", broken)
    monkeypatch.setattr(fit, "register", lambda sub: sub.add_parser("fit").set_defaults(func=broken))
    fails(capsys, ["fit"], "internal error (RuntimeError)", "something broke")


def test_truncated_gz_measurement_file(shared_data, tmp_path, capsys, never_run):
    dst = _linked_mrclam7(shared_data, tmp_path)
    odo = dst / "Robot1_Odometry.dat.gz"
    data = odo.read_bytes()
    odo.unlink()
    odo.write_bytes(data[:5000])
    fails(capsys, ["landmarks", "--dataset", dst, "--no-progress"], "Robot1_Odometry.dat.gz", "EOFError")


def test_native_reader_messages_join_the_one_error_line(tmp_path):
    """open3d's RPly prints its own complaint from C; it ends up inside our one stderr line."""
    (tmp_path / "f").mkdir()
    (tmp_path / "f" / "000000.ply").write_text("1 2 3\n")
    r = subprocess.run([sys.executable, "-m", "slam", "lidar", "--frames", str(tmp_path / "f"), "--out",
                        str(tmp_path / "o"), "--no-progress"], cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 2 and r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "000000.ply" in lines[0] and "RPly" in lines[0], r.stderr


def test_binary_garbage_csv(tmp_path, capsys):
    p = tmp_path / "junk.csv"
    p.write_bytes(bytes(range(128, 256)) * 20)
    fails(capsys, ["fit", "--csv", p, "--z-max", "8"], "--csv", "junk.csv", "UnicodeDecodeError")
