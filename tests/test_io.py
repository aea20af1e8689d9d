"""Saving and copying what factors/ builds: pickle / deepcopy of the noise and scan-core objects."""
from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest

from factors import noise
from factors.beam import BeamMixture
from factors.fields import DistanceField
from factors.scan import EndPointResidual, ScanToMap, ScanToScan


def _noise_objects():
    beam = BeamMixture(z_hit=0.7, z_short=0.1, z_max=0.05, z_rand=0.15, sigma_hit=0.2,
                       lambda_short=0.5, range_max=10.0)
    return [noise.GaussianUniform([0.02, 0.1], 0.9, 0.05),
            noise.ScaleMixture(0.1, [1.0, 4.0], [0.7, 0.3], dim=3),
            noise.ScaleMixture(0.1, [1.0, 4.0], [0.6, 0.3], outlier_density=0.02),
            noise.MaxMixture([0.1, 0.2], [1.0, 5.0], [0.8, 0.2]),
            noise.BeamRange(beam, 3.0)]


@pytest.mark.parametrize("i", range(5))
@pytest.mark.parametrize("how", ["pickle", "deepcopy"])
def test_noise_objects_copy_after_model(i, how):
    """Copies made after .model() was called give a working model with the same loss/weight."""
    obj = _noise_objects()[i]
    m = obj.model()
    dup = pickle.loads(pickle.dumps(obj)) if how == "pickle" else copy.deepcopy(obj)
    m2 = dup.model()
    assert m2 is not m and type(dup) is type(obj)
    for s in (0.0, 0.3, 1.7, 6.0):
        assert m2.robust().loss(s) == m.robust().loss(s)
        assert m2.robust().weight(s) == m.robust().weight(s)
    r = np.full((4, obj.sigma.size if hasattr(obj.sigma, "size") else 1), 0.05)
    if hasattr(obj, "logpdf"):
        np.testing.assert_array_equal(dup.logpdf(r if obj.dim > 1 else r[:, 0]),
                                      obj.logpdf(r if obj.dim > 1 else r[:, 0]))
    assert str(m2) == str(m)  # the estimator's name carries the class and its parameters


def _field():
    t = np.linspace(0, 2 * np.pi, 800)
    return DistanceField.from_points(np.c_[4 * np.cos(t), 2 * np.sin(t)], 0.05, max_dist=0.5)


@pytest.mark.parametrize("how", ["pickle", "deepcopy"])
def test_scan_cores_copy(how):
    field = _field()
    rng = np.random.default_rng(0)
    pts = np.c_[4 * np.cos(np.linspace(0, 6, 50)), 2 * np.sin(np.linspace(0, 6, 50))] + rng.normal(0, 0.02, (50, 2))
    res = EndPointResidual.make(0.05, 0.9, 0.5, 20.0, alpha=0.5)
    cores = [ScanToMap(field, pts, res), ScanToScan(pts, pts + 0.01, res, resolution=0.05)]
    dup = pickle.loads(pickle.dumps(cores)) if how == "pickle" else copy.deepcopy(cores)
    e0, J0 = cores[0].error_vector((0.02, -0.01, 0.01))
    e1, J1 = dup[0].error_vector((0.02, -0.01, 0.01))
    np.testing.assert_array_equal(e0, e1)
    np.testing.assert_array_equal(J0, J1)
    a = cores[1].error_vector((0.0, 0.0, 0.0), (0.01, 0.0, 0.02))
    b = dup[1].error_vector((0.0, 0.0, 0.0), (0.01, 0.0, 0.02))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
