"""The fragility benchmark's ``--set`` overrides (benchmarks/laser2d_fragility.py): a flag that is
off is measured under the same nudges as the defaults, by a command, not a scratch script."""
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from laser2d_fragility import main, with_overrides  # noqa: E402

from slam.laser2d import LaserConfig  # noqa: E402


def test_overrides_set_nested_and_top_level_fields_and_leave_the_rest():
    base = LaserConfig(progress=False)
    cfg = with_overrides(base, ["front_end.recover_keyframes=False", "retime_stalls=False",
                                "loops.max_window_xy=12.5", "smoother.graduated=(10.0, 3.0)"])
    assert cfg.front_end.recover_keyframes is False and cfg.retime_stalls is False
    assert cfg.loops.max_window_xy == 12.5 and cfg.smoother.graduated == (10.0, 3.0)
    assert cfg.loops.k_sigma == base.loops.k_sigma and cfg.front_end.recover_gate == base.front_end.recover_gate
    assert base.front_end.recover_keyframes is True and base.retime_stalls is True   # not mutated


@pytest.mark.parametrize("item, words", [("front_end.no_such=1", "FrontEndConfig has no field 'no_such'"),
                                          ("nogroup.x=1", "no configuration group 'nogroup'"),
                                          ("retime_stalls", "expected FIELD=VALUE")])
def test_a_bad_override_names_itself(item, words):
    with pytest.raises(ValueError, match=words):
        with_overrides(LaserConfig(), [item])


def test_the_command_refuses_a_bad_override_with_one_line_and_exit_2(capsys):
    assert main(["--log", "fr101", "--from-scans", "10", "--set", "loops.nope=3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "LoopConfig has no field 'nope'" in err[0]
