"""The corridor proxy benchmark's helpers (benchmarks/laser2d_corridor_loops.py): seeds, false
closures counted against the truth, bad arguments exit 2."""
from __future__ import annotations

import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from laser2d_corridor_loops import false_closures, main, parse_seeds  # noqa: E402

from slam.posegraph import LoopClosure  # noqa: E402
from slam.se2 import relative_pose  # noqa: E402


def test_parse_seeds():
    assert parse_seeds("0-3,5") == [0, 1, 2, 3, 5]
    with pytest.raises(ValueError, match="--seeds"):
        parse_seeds("a-b")


def test_false_closures_are_those_off_the_truth():
    poses = np.c_[np.arange(10.0), np.zeros(10), np.zeros(10)]
    log = SimpleNamespace(poses=poses)
    true = relative_pose(poses[2][None], poses[9][None])[0]
    cov = np.eye(3) * 1e-4
    closures = [LoopClosure(1, 4, true, cov),                                   # right
                LoopClosure(1, 4, true + [0.6, 0.0, 0.0], cov),                 # 0.6 m off
                LoopClosure(1, 4, true + [0.0, 0.0, np.radians(6.0)], cov),     # 6 deg off
                LoopClosure(1, 4, true + [0.6, 0.0, 0.0], cov, gamma=0.1)]      # off, not accepted
    res = SimpleNamespace(keyframes=[0, 2, 5, 7, 9], loop_closures=closures)
    assert false_closures(log, res) == 2


def test_bad_arguments_exit_2(capsys):
    assert main(["--seeds", "x"]) == 2
    assert main(["--set", "front_end.nope=1"]) == 2
    err = capsys.readouterr().err
    assert "--seeds" in err and "nope" in err
