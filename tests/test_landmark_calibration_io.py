"""The landmark pipeline's calibration factors (slam/landmarks.py) save and load through factors.io."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import L, X

from factors import io
from factors.noise import GaussianUniform
from slam.landmarks import ODO_KEY, SCALE_KEY, calibrated_odometry_factor, scaled_range_factor


def _graph_and_values():
    g = gtsam.NonlinearFactorGraph()
    g.add(calibrated_odometry_factor(X(0), X(1), [1.0, 0.1, 0.05], gtsam.noiseModel.Diagonal.Sigmas([0.1, 0.1, 0.02])))
    g.add(scaled_range_factor(X(1), L(0), 4.2, gtsam.noiseModel.Isotropic.Sigma(1, 0.1)))
    g.add(scaled_range_factor(X(0), L(0), 5.0, GaussianUniform([0.02, 0.1], 0.9, 1 / (2 * np.pi * 20)).model(),
                              bearing=0.7))
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose2(0.0, 0.0, 0.1))
    v.insert(X(1), gtsam.Pose2(1.1, 0.2, 0.12))
    v.insert(L(0), gtsam.Point2(3.0, 3.5))
    v.insert(SCALE_KEY, gtsam.Point2(0.05, 1.02))
    v.insert(ODO_KEY, gtsam.Point3(0.98, 1.01, 0.02))
    return g, v


@pytest.mark.parametrize("index", [0, 1, 2])
def test_calibration_factors_round_trip(tmp_path, index):
    g, v = _graph_and_values()
    path = tmp_path / "g.npz"
    io.save_graph(path, g, v)
    g2, v2 = io.load_graph(path)
    assert g2.size() == g.size()
    f, f2 = g.at(index), g2.at(index)
    assert f2.error(v2) == pytest.approx(f.error(v), rel=1e-12)
    assert f2.error(v2) > 0.0
    A, A2 = f.linearize(v).jacobian()[0], f2.linearize(v2).jacobian()[0]
    np.testing.assert_allclose(A2, A, rtol=1e-12, atol=1e-12)
    assert "landmarks." in io.describe(f)
