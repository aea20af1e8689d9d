"""Map consistency score without ground truth (slam/consistency.py)."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from slam.cli import main
from slam.consistency import (ConsistencyConfig, beam_width, breakdown, end_point_sigmas, inconsistency_report,
                              map_inconsistency, select_scans)
from slam.datasets.carmen import read_carmen
from slam.demos import simulated_scans
from slam.se2 import compose, relative_pose


def _rotate_second_half(poses: np.ndarray, deg: float) -> np.ndarray:
    """The trajectory with everything after its middle pose turned by ``deg`` about that pose
    (a loop left open: the second half's walls double the first half's)."""
    n = len(poses) // 2
    out = poses.copy()
    out[n:] = compose(poses[n] + np.array([0.0, 0.0, np.radians(deg)]), relative_pose(poses[n], poses[n:]))
    return out


@pytest.fixture(scope="module")
def sim():
    return simulated_scans(seed=0, laps=2.0)


def test_consistent_map_scores_low_rotated_half_high(sim):
    scans, true = sim
    good = inconsistency_report(scans, true)
    # 2 % short + 2 % random readings of the simulated laser fall in free space: a small floor
    assert good.tested > 0.8 * good.end_points and good.inconsistency < 0.15
    for deg in (2.0, 10.0):
        bad = map_inconsistency(scans, _rotate_second_half(true, deg))
        assert bad > 0.5 and bad > 4 * good.inconsistency
    odo = map_inconsistency(scans, np.array([s.pose for s in scans]))   # dead reckoning
    assert odo > 4 * good.inconsistency


def test_real_intel_gmapping_map_vs_rotated_half(shared_data):
    """Intel with the GMapping-corrected poses (a consistent map) and with its second half
    turned by 5 degrees (doubled walls): the score must separate them clearly."""
    log = read_carmen(shared_data("intel_lab", "intel-corrected.log.gz"))
    P = np.array([s.pose for s in log.scans])
    good = map_inconsistency(log.scans, P)
    bad = map_inconsistency(log.scans, _rotate_second_half(P, 5.0))
    assert good < 0.12 and bad > 3 * good


def test_nothing_seen_twice_is_nan_and_errors(sim):
    scans, true = sim
    few = scans[:50]                     # 10 s of data: no scan is 30 s from another
    r = inconsistency_report(few, true[:50])
    assert r.tested == 0 and np.isnan(r.inconsistency) and r.end_points > 0
    with pytest.raises(ValueError, match="mismatched lengths: scans=50, poses=49"):
        map_inconsistency(few, true[:49])
    bad = true[:50].copy()
    bad[7, 2] = np.nan
    with pytest.raises(ValueError, match="poses: non-finite value nan at index 23"):
        map_inconsistency(few, bad)
    with pytest.raises(ValueError, match="poses: expected shape"):
        map_inconsistency(few, true[:50, :2])
    with pytest.raises(ValueError, match="resolution"):
        map_inconsistency(few, true[:50], ConsistencyConfig(resolution=0.0))
    np.testing.assert_array_equal(select_scans(np.array([[0, 0, 0], [0.1, 0, 0], [0.25, 0, 0], [0.25, 0, 0.3]]),
                                               0.2, 0.2), [0, 2, 3])


def test_cli_json_has_map_inconsistency(shared_data, capsys):
    log = shared_data("fr_clinic", "fr-clinic_robotlaser.clf.bz2")
    assert main(["laser", "--log", str(log), "--max-scans", "60", "--json", "--no-progress"]) == 0
    out = json.loads(capsys.readouterr().out)
    v = out["map_inconsistency"]
    assert v is None or 0.0 <= v <= 1.0


def test_end_point_sigmas_match_a_beam_footprint_on_a_tilted_wall():
    """Monte Carlo of one beam: directions uniform over its width dphi meet a wall at range r
    and incidence a; the returned range spreads by ~ w tan(a) (w = r dphi) along the ray and the
    hit point by ~ w across it: end_point_sigmas gives their standard deviations."""
    rng = np.random.default_rng(0)
    r, dphi, sigma_hit = 15.0, np.radians(1.0), 0.05
    for a in np.radians([0.0, 30.0, 60.0, 75.0]):
        phi = rng.uniform(-dphi / 2, dphi / 2, 200_000)
        rng_wall = r * np.cos(a) / np.cos(a + phi)          # wall: distance r cos(a) along its normal
        z = rng_wall + rng.normal(0.0, sigma_hit, phi.size)
        along, across = end_point_sigmas(np.array([r]), np.array([np.cos(a)]), dphi, sigma_hit)
        assert along[0] == pytest.approx(np.std(z), rel=0.03)
        assert across[0] == pytest.approx(np.std(rng_wall * np.sin(phi)), rel=0.03)
    along, across = end_point_sigmas(np.array([2.0]), np.array([0.0]), dphi, sigma_hit)   # grazing
    assert np.isfinite(along[0]) and along[0] > 1e3 * sigma_hit


def test_beam_width_from_the_log_or_the_angles(shared_data):
    clinic = read_carmen(shared_data("fr_clinic", "fr-clinic_robotlaser.clf.bz2"), max_scans=5)
    assert beam_width(clinic.scans[0]) == pytest.approx(clinic.scans[0].angular_resolution)
    s = clinic.scans[0]
    s.angular_resolution = np.nan
    assert beam_width(s) == pytest.approx(np.median(np.diff(s.angles)))


def test_see_through_surface_is_no_map_fault(sim):
    """A surface the laser sees through at some moments (glass, a railing: every other scan's
    beams that end beyond 70 % of the room's width go 1 m further) is contradicted by the scans of
    its own time, so it is not tested: the score stays near the clean map's, while without the
    own-time test it triples; the rotated half still shows."""
    scans, true = sim
    ends = np.concatenate([p[0] + s.ranges * np.cos(p[2] + s.angles) for s, p in zip(scans, true)])
    x_min = np.percentile(ends, 70)
    glass = []
    for i, (s, p) in enumerate(zip(scans, true)):
        r = s.ranges.copy()
        if i % 2:
            r[(p[0] + r * np.cos(p[2] + s.angles) > x_min) & (r < s.max_range - 1.5)] += 1.0
        glass.append(dataclasses.replace(s, ranges=r))
    before = ConsistencyConfig(own_time_test=False)
    clean, seen_through = map_inconsistency(scans, true), map_inconsistency(glass, true)
    assert seen_through < 0.1 and seen_through < 2 * clean
    assert map_inconsistency(glass, true, before) > 2 * map_inconsistency(scans, true, before)
    assert map_inconsistency(glass, _rotate_second_half(true, 2.0)) > 5 * seen_through
    r = inconsistency_report(glass, true)
    assert r.times.shape == (r.end_points,) and r.times.min() >= scans[0].time


def test_breakdown_finds_the_scans_and_the_place_of_a_displaced_pass(sim):
    """``breakdown``: bins and regions add up to the report's counts; with one eighth of the scans
    displaced by 0.5 m their bin has the highest rate, several times the median bin's (the pass
    they overlap shows too: contradictions are mutual), and the regions come most first."""
    scans, true = sim
    s = len(scans) // 8
    poses = true.copy()
    poses[4 * s:5 * s, :2] += np.array([0.4, 0.3])
    r = inconsistency_report(scans, poses)
    t = np.array([x.time for x in scans])
    by_scans, by_region = breakdown(r, t, scans_per_bin=s, cell=2.0)
    for rows in (by_scans, by_region):
        assert sum(b["tested"] for b in rows) == r.tested and sum(b["contradicting"] for b in rows) == r.contradicting
        assert abs(sum(b["share"] for b in rows) - 1.0) < 1e-9
    assert by_scans[0]["first"] == 0 and by_scans[-1]["last"] == len(scans) - 1
    rates = np.array([b["rate"] for b in by_scans[:8]])
    assert rates.argmax() == 4 and rates[4] > 5 * np.median(rates)
    assert all(a["contradicting"] >= b["contradicting"] for a, b in zip(by_region, by_region[1:]))
    with pytest.raises(ValueError, match="scans_per_bin"):
        breakdown(r, t, scans_per_bin=0)
    with pytest.raises(ValueError, match="scan_times"):
        breakdown(r, t * np.nan)
