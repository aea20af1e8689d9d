"""``sensor-slam fit`` on generated CSV files."""
from __future__ import annotations

import json

import numpy as np
import pytest

from factors.beam import BeamMixture
from slam.cli import main

TRUE = BeamMixture(0.75, 0.15, 0.05, 0.05, sigma_hit=0.1, lambda_short=1.0, range_max=10.0)


def write_csv(path, n=30_000, seed=0, groups=False):
    rng = np.random.default_rng(seed)
    c = rng.uniform(0.5, 10.0, n)
    c[: n // 20] = 10.0
    z = TRUE.rvs(c, random_state=rng)
    with open(path, "w") as f:
        f.write("id,z_exp,z" + (",incidence" if groups else "") + "\n")
        for i, (zi, ci) in enumerate(zip(z, c)):
            f.write(f"{i},{float(ci)!r},{float(zi)!r}" + (f",{'steep' if i % 2 else 'flat'}" if groups else "") + "\n")
    return z, c


def test_fit_json(tmp_path, capsys):
    p = tmp_path / "readings.csv"
    z, c = write_csv(p)
    png = tmp_path / "fit.png"
    assert main(["fit", "--csv", str(p), "--z-max", "10", "--json", "--plot", str(png)]) == 0
    out = json.loads(capsys.readouterr().out)
    direct = BeamMixture.fit(z, c, 10.0)
    for k in ("z_hit", "z_short", "z_max", "z_rand", "sigma_hit", "lambda_short"):
        assert out[k] == pytest.approx(getattr(direct.model, k), rel=1e-9)
    assert out["loglik"] == pytest.approx(direct.loglik, rel=1e-9)
    assert out["n"] == z.size and out["converged"] is True
    assert abs(out["z_hit"] - 0.75) < 0.02 and out["sigma_hit"] == pytest.approx(0.1, rel=0.05)
    assert png.stat().st_size > 10_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_fit_table_and_groups(tmp_path, capsys):
    p = tmp_path / "g.csv"
    write_csv(p, n=20_000, groups=True)
    assert main(["fit", "--csv", str(p), "--z-max", "10"]) == 0
    text = capsys.readouterr().out
    assert "sigma_hit" in text and "log-likelihood" in text
    assert main(["fit", "--csv", str(p), "--z-max", "10", "--json", "--groups", "incidence"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out["groups"]) == {"steep", "flat"}
    assert all(abs(g["z_hit"] - 0.75) < 0.03 for g in out["groups"].values())


@pytest.mark.parametrize("body, where, what", [
    ("z,z_exp\n1.0,2.0\n3.0,abc\n", ":3:", "not a number"),
    ("z,z_exp\n1.0,2.0\n\n1.0,nan\n", ":4:", "not finite"),
    ("z,z_exp\n1.0,2.0\n-1.0,2.0\n", ":3:", "negative"),
    ("z,z_exp\n1.0,2.0\n1.0,2.0\n11.0,2.0\n", ":4:", "exceeds --z-max"),
    ("z,z_exp\n1.0,2.0,3.0\n", ":2:", "expected 2 fields"),
    ("range,z_exp\n1.0,2.0\n", ":1:", "lacks column"),
    ("", ":1:", "empty file"),
    ("z,z_exp\n", "", "no readings"),
])
def test_bad_csv_names_file_and_line(tmp_path, capsys, body, where, what):
    p = tmp_path / "bad.csv"
    p.write_text(body)
    assert main(["fit", "--csv", str(p), "--z-max", "10"]) == 2
    err = capsys.readouterr().err
    assert f"{p}{where}" in err and what in err, err


def test_missing_file_and_bad_zmax(tmp_path, capsys):
    assert main(["fit", "--csv", str(tmp_path / "nope.csv"), "--z-max", "10"]) == 2
    assert "nope.csv" in capsys.readouterr().err
    p = tmp_path / "ok.csv"
    p.write_text("z,z_exp\n1,2\n")
    assert main(["fit", "--csv", str(p), "--z-max", "-1"]) == 2
    assert "--z-max" in capsys.readouterr().err
