"""Pose2 arithmetic on (N, 3) arrays (x, y, theta), vectorised; angles wrapped to (-pi, pi]."""
from __future__ import annotations

import numpy as np

from factors.detection import wrap_angle


def relative_pose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """between(a, b) in a's frame for (N, 3) arrays: (R_a^T (t_b - t_a), wrap(th_b - th_a))."""
    a = np.atleast_2d(a)
    b = np.atleast_2d(b)
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(b[:, 2] - a[:, 2])], axis=1)


def compose(a: np.ndarray, d: np.ndarray) -> np.ndarray:
    """a ⊕ d for (N, 3) arrays (Pose2 compose)."""
    a = np.atleast_2d(a)
    d = np.atleast_2d(d)
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    return np.stack([a[:, 0] + c * d[:, 0] - s * d[:, 1], a[:, 1] + s * d[:, 0] + c * d[:, 1],
                     wrap_angle(a[:, 2] + d[:, 2])], axis=1)


def compose_chain(start: np.ndarray, deltas: np.ndarray, wrap: bool = True) -> np.ndarray:
    """Poses (N+1, 3) x_0 = start, x_{i+1} = x_i (+) delta_i (Pose2 compose), vectorised through the
    cumulative heading; ``wrap=False`` leaves the headings unwrapped (start + the summed turns)."""
    start = np.asarray(start, dtype=float).reshape(3)
    d = np.asarray(deltas, dtype=float).reshape(-1, 3)
    th = start[2] + np.concatenate([[0.0], np.cumsum(d[:, 2])])
    c, s = np.cos(th[:-1]), np.sin(th[:-1])
    x = start[0] + np.concatenate([[0.0], np.cumsum(c * d[:, 0] - s * d[:, 1])])
    y = start[1] + np.concatenate([[0.0], np.cumsum(s * d[:, 0] + c * d[:, 1])])
    return np.column_stack([x, y, wrap_angle(th) if wrap else th])


def logmap(d: np.ndarray) -> np.ndarray:
    """Tangent (v_x, v_y, omega) of (N, 3) relative poses: gtsam's Pose2.Logmap, vectorised."""
    d = np.atleast_2d(d)
    th = wrap_angle(d[:, 2])
    ht = 0.5 * th
    small = np.abs(th) < 1e-9
    t = np.where(small, 1.0, ht / np.tan(np.where(small, 1.0, ht)))
    return np.stack([t * d[:, 0] + ht * d[:, 1], -ht * d[:, 0] + t * d[:, 1], th], axis=1)


def expmap(v: np.ndarray) -> np.ndarray:
    """Relative poses (N, 3) of tangents (v_x, v_y, omega): gtsam's Pose2.Expmap, vectorised (the
    pose after one unit of time at constant body velocity; inverse of ``logmap``)."""
    v = np.atleast_2d(v)
    w = v[:, 2]
    small = np.abs(w) < 1e-9
    ws = np.where(small, 1.0, w)
    s = np.where(small, 1.0 - w ** 2 / 6.0, np.sin(ws) / ws)          # sin w / w
    c = np.where(small, 0.5 * w, (1.0 - np.cos(ws)) / ws)              # (1 - cos w) / w
    return np.stack([s * v[:, 0] - c * v[:, 1], c * v[:, 0] + s * v[:, 1], wrap_angle(w)], axis=1)
