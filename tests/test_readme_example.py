"""The README's first code example runs as printed and converges from dead reckoning."""
from __future__ import annotations

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_first_example_converges_from_dead_reckoning(capsys):
    block = re.search(r"```python\n(.*?)```", README.read_text(), re.S).group(1)
    for needed in ("gtsam.BearingFactor2D", "GaussianUniform", "dead_reckoning", "selftune("):
        assert needed in block, needed
    scope: dict = {}
    exec(compile(block, str(README), "exec"), scope)
    assert scope["ate_m"] <= 0.15, scope["ate_m"]          # issue 10 target at 0 % outliers
    dr = scope["ate"](scope["log"].times, scope["dr"], scope["log"].gt_times, scope["log"].gt_poses)
    assert dr.rmse_aligned > 2.0                            # the start really is far off
    assert "ATE" in capsys.readouterr().out
