"""Every examples/*.py runs as a user would run it (a subprocess, cwd = a temporary folder) and
prints the number it is about; each test checks that number."""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
TESTED = {"planar_slam_mixture", "isam2_range_only", "beam_model_em",
          "likelihood_field_scan_matching", "occupancy_mapping", "pointcloud_alignment"}


def run_example(name: str, cwd: Path, *args: str, timeout: float = 120) -> str:
    env = dict(os.environ, MPLBACKEND="Agg")
    proc = subprocess.run([sys.executable, str(EXAMPLES / f"{name}.py"), *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, f"{name} exited {proc.returncode}\n{proc.stdout}\n{proc.stderr}"
    return proc.stdout


def numbers(pattern: str, text: str) -> tuple[float, ...]:
    m = re.search(pattern, text, re.MULTILINE)
    assert m, f"pattern {pattern!r} not in output:\n{text}"
    return tuple(float(g) for g in m.groups())


def test_every_example_is_tested():
    assert {p.stem for p in EXAMPLES.glob("*.py")} == TESTED


def test_planar_slam_mixture(tmp_path):
    out = run_example("planar_slam_mixture", tmp_path, "--plot", "slam.png")
    n_out, = numbers(r"readings, (\d+) outliers", out)
    g_mean, g_max = numbers(r"^gaussian\s+landmark error: mean ([\d.]+) m, max ([\d.]+) m", out)
    m_mean, m_max = numbers(r"^mixture\s+landmark error: mean ([\d.]+) m, max ([\d.]+) m", out)
    o_mean, _ = numbers(r"^oracle\s+landmark error: mean ([\d.]+) m, max ([\d.]+) m", out)
    assert n_out > 0
    assert m_mean < g_mean / 3 and m_max < g_max
    assert m_mean < 1.2 * o_mean  # the mixture does as well as removing the outliers by hand
    assert (tmp_path / "slam.png").stat().st_size > 0


def test_isam2_range_only(tmp_path):
    out = run_example("isam2_range_only", tmp_path)
    odo, = numbers(r"odometry-only RMSE ([\d.]+) m", out)
    n, lm, rmse = numbers(r"^mixture\s+beacons initialised (\d)/4, beacon error mean ([\d.]+) m, "
                          r"trajectory RMSE ([\d.]+) m", out)
    g_rmse, = numbers(r"^gaussian\s+beacons .* trajectory RMSE ([\d.]+) m", out)
    assert n == 4 and lm < 0.2
    assert rmse < odo / 5 and rmse < g_rmse


def test_beam_model_em(tmp_path):
    out = run_example("beam_model_em", tmp_path, "--plot", "beam.png")
    assert "converged=True" in out
    for name in ["z_hit", "z_short", "z_max", "z_rand"]:
        true, fitted = numbers(rf"^{name}\s+([\d.]+)\s+([\d.]+)$", out)
        assert abs(true - fitted) < 0.02, name
    true, fitted = numbers(r"^sigma_hit\s+([\d.]+)\s+([\d.]+)$", out)
    assert abs(fitted / true - 1) < 0.05
    ll_true, ll_fit = numbers(r"true (-?[\d.]+), fitted (-?[\d.]+)", out)
    assert ll_fit >= ll_true - 1e-4  # the MLE is at least as likely as the truth on its own data
    assert (tmp_path / "beam.png").stat().st_size > 0


def test_likelihood_field_scan_matching(tmp_path):
    out = run_example("likelihood_field_scan_matching", tmp_path, "--plot", "match.png")
    cm, deg = numbers(r"error: translation ([\d.]+) cm, rotation ([\d.]+) deg", out)
    before, after = numbers(r"graph error ([\d.]+) -> ([\d.]+)", out)
    assert cm < 5.0 and deg < 0.5
    assert after < before
    assert (tmp_path / "match.png").stat().st_size > 0


def test_occupancy_mapping(tmp_path):
    out = run_example("occupancy_mapping", tmp_path, "--out", "maps")
    occ, free = numbers(r"^true_poses\s+occupied cells\s+\d+ \(\s*([\d.]+) % on a wall\), "
                        r"free cells\s+\d+ \(\s*([\d.]+) % truly free\)", out)
    occ_odo, = numbers(r"^odometry_poses\s+occupied cells\s+\d+ \(\s*([\d.]+) % on a wall\)", out)
    assert occ > 95 and free > 97
    assert occ_odo < occ
    assert out.count("read back identical: True") == 2
    for stem in ["true_poses", "odometry_poses"]:
        for ext in ["pgm", "yaml", "png"]:
            assert (tmp_path / "maps" / f"{stem}.{ext}").stat().st_size > 0


def test_pointcloud_alignment(tmp_path, shared_data):
    folder = shared_data("lidar3d_hdl32_pair", "relative.txt").parent
    out = run_example("pointcloud_alignment", tmp_path, "--data", str(folder))
    cm0, _ = numbers(r"identity \(start\)\s+vs reference:\s+([\d.]+) cm, ([\d.]+) deg", out)
    cm, deg = numbers(r"graph \+ LM\s+vs reference:\s+([\d.]+) cm, ([\d.]+) deg", out)
    assert cm0 > 40
    assert cm < 2.0 and deg < 0.1  # the target (measured 1.46 cm, 0.087 deg)
