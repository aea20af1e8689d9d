"""Readers of Plaza, MR.CLAM and Victoria Park: counts from the READMEs, ground-truth consistency,
bad files raise errors naming file and line."""
import gzip

import numpy as np
import pytest
import scipy.io

from slam.datasets.landmark_log import ParseError
from slam.datasets.mrclam import integrate_unicycle, load_mrclam
from slam.datasets.plaza import load_plaza
from slam.datasets.victoria import gtsam_graph_error, load_victoria
from slam.evaluate import interpolate_poses
from slam.se2 import compose_chain


# ----------------------------------------------------------------------------- Plaza (gtsam wheel)
@pytest.mark.parametrize("name,dr,td,gt", [("plaza1", 9657, 3529, 9658), ("plaza2", 4090, 1816, 4091)])
def test_plaza_counts_from_wheel(name, dr, td, gt):
    log = load_plaza(name)
    assert (log.extra["dr_rows"], log.extra["td_rows"], log.extra["gt_rows"]) == (dr, td, gt)
    assert len(log.meas_pose) == td and sorted(log.gt_landmarks) == [0, 1, 5, 6]
    assert np.all(np.isnan(log.meas_bearing)) and np.all(log.meas_range > 0)
    # every range sits on a keyframe at its own time (steps split at range times)
    assert np.all(np.diff(log.times) > 0)
    # the split keyframes compose exactly to the plain DR chain at the DR row times
    plain = compose_chain(log.start, np.column_stack([log.extra["dr_steps"][:, 0], np.zeros(dr),
                                                      log.extra["dr_steps"][:, 1]]))
    ours = log.dead_reckoning()
    idx = np.searchsorted(log.times, log.extra["dr_times"])
    assert np.allclose(ours[idx, :2], plain[1:, :2], atol=1e-8)


def test_plaza_ground_truth_alignment_readme_scale():
    """Ranges vs distance from the interpolated GT path to the surveyed beacons: measured = a + b true
    with b ~ 1.07 and residual std ~0.56 m (README: P2 a=0.01, b=1.070, std 0.56)."""
    log = load_plaza("plaza2")
    g, m = interpolate_poses(log.gt_times, log.gt_poses, log.times[log.meas_pose])
    bea = np.array([log.gt_landmarks[j] for j in log.meas_landmark[m]])
    true = np.hypot(*(g[:, :2] - bea).T)
    (a, b), *_ = np.linalg.lstsq(np.column_stack([np.ones_like(true), true]), log.meas_range[m], rcond=None)
    res = log.meas_range[m] - (a + b * true)
    assert abs(b - 1.070) < 0.005 and abs(a) < 0.3 and abs(res.std() - 0.56) < 0.05


def test_plaza_shared_text_equals_wheel(shared_data):
    shared_data("plaza", "Plaza2_TD.txt")
    a, b = load_plaza("plaza2"), load_plaza("shared:plaza2")
    assert np.allclose(a.meas_range, b.meas_range) and np.array_equal(a.meas_landmark, b.meas_landmark)
    assert np.allclose(a.gt_poses, b.gt_poses) and len(a.times) == len(b.times)


def _plaza_folder(tmp_path, td_bad_line: str | None = None):
    t = 100.0 + np.arange(6) * 0.1
    np.savetxt(tmp_path / "Plaza9_DR.txt", np.column_stack([t[1:], np.full(5, 0.1), np.zeros(5)]))
    np.savetxt(tmp_path / "Plaza9_GT.txt", np.column_stack([t, np.arange(6) * 0.1, np.zeros(6), np.zeros(6)]))
    np.savetxt(tmp_path / "Plaza9_TL.txt", np.array([[0, 5.0, 5.0]]))
    rows = [f"{100.05 + 0.1 * k} 2 0 {7.0 - 0.05 * k}" for k in range(4)]
    if td_bad_line is not None:
        rows[2] = td_bad_line
    (tmp_path / "Plaza9_TD.txt").write_text("\n".join(rows) + "\n")
    return tmp_path


def test_plaza_text_folder_reads(tmp_path):
    log = load_plaza(_plaza_folder(tmp_path))
    assert len(log.meas_pose) == 4 and len(log.times) == 6 + 4
    # each range sits on its own keyframe (times merged from DR and TD) with the values written above
    np.testing.assert_array_equal(log.meas_pose, [1, 3, 5, 7])
    np.testing.assert_allclose(log.times[log.meas_pose], 100.05 + 0.1 * np.arange(4))
    np.testing.assert_allclose(log.meas_range, 7.0 - 0.05 * np.arange(4))
    np.testing.assert_array_equal(log.meas_landmark, [0, 0, 0, 0])
    assert set(log.gt_landmarks) == {0} and np.allclose(log.gt_landmarks[0], [5.0, 5.0])


@pytest.mark.parametrize("bad,what", [("100.25 2 0 nan", "non-finite"), ("100.25 2 0", "expected 4"),
                                      ("100.25 2 0 -3.0", "negative"), ("100.25 2 0.5 3.0", "integer"),
                                      ("100.25 2 zero 3.0", "non-numeric")])
def test_plaza_bad_line_names_file_and_line(tmp_path, bad, what):
    folder = _plaza_folder(tmp_path, bad)
    with pytest.raises(ParseError, match=rf"Plaza9_TD\.txt:3: .*{what}"):
        load_plaza(folder)


def test_plaza_bad_mat_names_variable_and_row(tmp_path):
    import gtsam
    m = scipy.io.loadmat(gtsam.findExampleDataFile("Plaza2_.mat"))
    m["DR"][10, 1] = np.nan
    p = tmp_path / "Plaza2_.mat"
    scipy.io.savemat(p, {k: v for k, v in m.items() if not k.startswith("__")})
    with pytest.raises(ParseError, match="variable DR row 11: non-finite"):
        load_plaza(p)
    with pytest.raises(FileNotFoundError):
        load_plaza(tmp_path / "nothere" / "Plaza1_.mat")


# ----------------------------------------------------------------------------- MR.CLAM
def test_mrclam_counts_and_ground_truth(shared_data):
    folder = shared_data("utias_mrclam", "MRCLAM_Dataset7")
    log = load_mrclam(folder, robot=1)
    e = log.extra
    assert e["measurement_rows"] == 3228 and e["landmark_rows"] == 2578
    assert len(e["robot_measurements"]) == 3228 - 2578 and e["unknown_barcode_rows"] == 0
    assert set(np.unique(e["robot_measurements"][:, 1])) <= {2, 3, 4, 5}  # other robots, not itself
    assert len(log.gt_landmarks) == 15 and set(log.meas_landmark) <= set(range(6, 21))
    # README: range residual median 0.044 m, bearing median -0.001 rad against Vicon
    t = log.times[log.meas_pose]
    g, m = interpolate_poses(log.gt_times, log.gt_poses, t)
    lm = np.array([log.gt_landmarks[j] for j in log.meas_landmark[m]])
    d = lm - g[:, :2]
    er = log.meas_range[m] - np.hypot(*d.T)
    eb = (log.meas_bearing[m] - (np.arctan2(d[:, 1], d[:, 0]) - g[:, 2]) + np.pi) % (2 * np.pi) - np.pi
    assert abs(np.median(er) - 0.044) < 0.003 and abs(np.median(eb) + 0.001) < 0.002
    assert np.all(np.diff(log.times) <= 0.5 + 1e-9)


def test_mrclam_robot3_unknown_barcodes_kept_apart(shared_data):
    folder = shared_data("utias_mrclam", "MRCLAM_Dataset7")
    log = load_mrclam(folder, robot=3)
    assert log.extra["unknown_barcode_rows"] == 9 and log.extra["landmark_rows"] == 4425


def test_integrate_unicycle_arc():
    # constant v, w from t=0: a circle of radius v / w
    v, w = 0.5, 0.25
    times = np.array([0.0, 1.0, 2.0, 4.0])
    P = integrate_unicycle(np.array([0.0, 1.3, 2.9]), np.full(3, v), np.full(3, w), times)
    th = w * times
    assert np.allclose(P[:, 0], v / w * np.sin(th)) and np.allclose(P[:, 1], v / w * (1 - np.cos(th)))


def _mrclam_folder(tmp_path, bad_meas: str | None = None):
    (tmp_path / "Barcodes.dat").write_text("# h\n1 5\n2 14\n6 63\n7 81\n")
    (tmp_path / "Landmark_Groundtruth.dat").write_text("6 1.0 2.0 0.001 0.001\n7 -1.0 2.0 0.001 0.001\n")
    t = np.arange(0, 5, 0.1)
    with gzip.open(tmp_path / "Robot1_Odometry.dat.gz", "wt") as f:
        np.savetxt(f, np.column_stack([t, np.full_like(t, 0.1), np.zeros_like(t)]))
    with gzip.open(tmp_path / "Robot1_Groundtruth.dat.gz", "wt") as f:
        np.savetxt(f, np.column_stack([t, 0.1 * t, np.zeros_like(t), np.zeros_like(t)]))
    rows = ["# t barcode r b", "1.0 63 2.1 1.1", "1.5 14 1.0 0.2", "2.0 81 2.5 2.0"]
    if bad_meas:
        rows[2] = bad_meas
    (tmp_path / "Robot1_Measurement.dat").write_text("\n".join(rows) + "\n")
    return tmp_path


def test_mrclam_tiny_folder_and_bad_lines(tmp_path):
    log = load_mrclam(_mrclam_folder(tmp_path), robot=1)
    assert len(log.meas_pose) == 2 and len(log.extra["robot_measurements"]) == 1
    for bad, what in (("1.5 14 -1.0 0.2", "negative"), ("1.5 14 1.0", "expected 4"),
                      ("1.5 14 inf 0.2", "non-finite"), ("0.5 14 1.0 0.2", "backwards")):
        folder = _mrclam_folder(tmp_path, bad)
        with pytest.raises(ParseError, match=rf"Robot1_Measurement\.dat:3: .*{what}"):
            load_mrclam(folder, robot=1)
    with pytest.raises(ValueError, match="robot"):
        load_mrclam(tmp_path, robot=7)


# ----------------------------------------------------------------------------- Victoria Park
def test_victoria_counts_and_gtsam_graph():
    import gtsam
    log = load_victoria()  # shared copy or the gtsam wheel's
    assert log.extra["odometry_lines"] == 6968 and log.extra["landmark_lines"] == 3640
    assert len(log.times) == 6969 and len(log.landmark_ids) == 151
    assert np.isclose(log.range_sigma, np.sqrt(0.4)) and np.isclose(log.bearing_sigma, np.sqrt(0.04))
    # our dead reckoning + landmarks from gtsam's own initial values give gtsam's initial error
    graph, init = gtsam.load2D(log.extra["source"])
    dr = log.dead_reckoning()
    pid = log.extra["pose_ids"]
    assert np.allclose([init.atPose2(int(p)).x() for p in pid[::500]], dr[::500, 0], atol=1e-6)
    from gtsam.symbol_shorthand import L
    lms = {int(j): np.asarray(init.atPoint2(L(int(j)))) for j in log.landmark_ids}
    assert np.isclose(gtsam_graph_error(log, dr, lms), graph.error(init), rtol=1e-6)


@pytest.mark.parametrize("line,what", [("ODOMETRY 1 2 0.1 0 0 0.0001 0 0 4e-06 0", "needs 11"),
                                       ("LANDMARK 7 99 1.0 2.0 0.4 0 0.4", "pose 7 not"),
                                       ("ODOMETRY 1 2 0.1 0 nan 0.0001 0 0 4e-06 0 4e-06", "non-finite"),
                                       ("FOO 1 2", "unknown line tag"),
                                       ("ODOMETRY 5 6 0.1 0 0 0.0001 0 0 4e-06 0 4e-06", "chain")])
def test_victoria_bad_line_names_file_and_line(tmp_path, line, what):
    p = tmp_path / "vp.txt"
    p.write_text("ODOMETRY 0 1 0.1 0 0 0.0001 0 0 4e-06 0 4e-06\nLANDMARK 1 9 3.0 1.0 0.4 0 0.4\n" + line + "\n")
    with pytest.raises(ParseError, match=rf"vp\.txt:3: .*{what}"):
        load_victoria(p)
