"""slam.evaluate: SE(2) alignment, ATE raw/aligned, ground-truth interpolation, landmark errors."""
import numpy as np
import pytest

from slam.evaluate import align_se2, apply_se2, ate, interpolate_poses, landmark_errors

rng = np.random.default_rng(3)


def _rot(a):
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


@pytest.mark.parametrize("angle", [0.0, 0.3, -2.5, np.pi])
def test_align_se2_recovers_rigid_transform(angle):
    p = rng.uniform(-20, 20, (50, 2))
    R, t = _rot(angle), np.array([3.0, -7.0])
    q = apply_se2(R, t, p)
    R2, t2 = align_se2(p, q)
    assert np.allclose(R2, R, atol=1e-10) and np.allclose(t2, t, atol=1e-9)
    assert np.isclose(np.linalg.det(R2), 1.0)  # a rotation, never a reflection


def test_align_se2_no_reflection_on_mirrored_data():
    p = rng.uniform(-5, 5, (30, 2))
    q = p * np.array([1.0, -1.0])
    R, _ = align_se2(p, q)
    assert np.isclose(np.linalg.det(R), 1.0)


def test_align_se2_least_squares_optimal():
    p = rng.uniform(-10, 10, (40, 2))
    q = apply_se2(_rot(0.4), np.array([1.0, 2.0]), p) + rng.normal(0, 0.3, (40, 2))
    R, t = align_se2(p, q)
    best = np.sum((apply_se2(R, t, p) - q) ** 2)
    for da in (-1e-3, 1e-3):  # a perturbed rotation (with its best translation) is worse
        R2 = _rot(da) @ R
        t2 = q.mean(0) - R2 @ p.mean(0)
        assert np.sum((apply_se2(R2, t2, p) - q) ** 2) > best


def test_interpolate_poses_linear_and_wrapped():
    gt_t = np.array([0.0, 1.0, 2.0])
    gt = np.array([[0.0, 0.0, np.pi - 0.1], [1.0, 2.0, -np.pi + 0.1], [3.0, 2.0, -np.pi + 0.3]])
    g, m = interpolate_poses(gt_t, gt, np.array([-1.0, 0.5, 1.5, 5.0]))
    assert m.tolist() == [False, True, True, False]
    assert np.allclose(g[0, :2], [0.5, 1.0]) and np.allclose(g[1, :2], [2.0, 2.0])
    assert np.isclose(abs(g[0, 2]), np.pi)  # halfway across the +-pi seam, not through 0
    with pytest.raises(ValueError, match="no timestamp"):
        interpolate_poses(gt_t, gt, np.array([10.0, 11.0]))


def test_ate_raw_and_aligned():
    t = np.linspace(0, 10, 200)
    gt = np.column_stack([np.cos(t), np.sin(2 * t), t])
    est = gt.copy()
    est[:, :2] = apply_se2(_rot(0.2), np.array([1.0, -1.0]), gt[:, :2])
    a = ate(t, est, t, gt)
    assert a.rmse_aligned < 1e-9 and a.rmse_raw > 0.5 and a.n == 200
    shift = gt.copy()
    shift[:, 0] += 0.5
    assert np.isclose(ate(t, shift, t, gt).rmse_raw, 0.5)
    with pytest.raises(ValueError, match="mismatched"):
        ate(t[:10], est, t, gt)
    with pytest.raises(ValueError, match="weights"):  # all-zero weights: was a silent NaN alignment
        align_se2(est, gt, weights=np.zeros(len(t)))
    with pytest.raises(ValueError, match="mismatched"):
        align_se2(est, gt, weights=np.ones(3))


def test_landmark_errors_with_trajectory_transform():
    gt = {1: [0.0, 0.0], 2: [10.0, 0.0], 3: [0.0, 5.0]}
    R, t = _rot(0.5), np.array([2.0, 1.0])
    est = {k: np.linalg.solve(R, np.asarray(v) - t) for k, v in gt.items()}  # gt = R est + t
    est[4] = [100.0, 100.0]  # unknown to the ground truth: ignored
    le = landmark_errors(est, gt, R, t)
    assert le.ids == [1, 2, 3] and le.rmse_aligned < 1e-9 and le.rmse_raw > 1.0
    assert np.allclose(le.own_aligned, 0.0, atol=1e-9)
    with pytest.raises(ValueError, match="no landmark id in common"):
        landmark_errors({9: [0, 0]}, gt)
