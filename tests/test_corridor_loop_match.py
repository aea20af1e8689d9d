"""A loop match in a corridor: its score surface is a ridge along the corridor (lattice posterior,
Olson 2009), so the loop search drops it as ambiguous (``LoopConfig.max_sigma``)."""
import numpy as np

from slam.frontend2d import FrontEndConfig
from slam.loops2d import Candidate, LoopConfig, LoopSearch
from slam.se2 import relative_pose


def _corridor(length: float = 40.0, half_width: float = 1.0, end: float | None = None) -> np.ndarray:
    """Points of two parallel walls y = +-half_width along x in [-length/2, length/2] (+ an end wall at x = end)."""
    x = np.arange(-length / 2, length / 2, 0.02)
    pts = [np.c_[x, np.full_like(x, half_width)], np.c_[x, np.full_like(x, -half_width)]]
    if end is not None:
        y = np.arange(-half_width, half_width, 0.02)
        pts.append(np.c_[np.full_like(y, end), y])
    return np.concatenate(pts)


def _scan_of(walls: np.ndarray, pose: np.ndarray, max_range: float = 6.0) -> np.ndarray:
    """The walls' points within ``max_range`` of ``pose``, in its frame (a scan along the corridor)."""
    local = relative_pose(np.broadcast_to(pose, (walls.shape[0], 3)), np.c_[walls, np.zeros(len(walls))])[:, :2]
    return local[np.hypot(local[:, 0], local[:, 1]) < max_range][::3]


def test_corridor_match_is_dropped_as_ambiguous():
    """A corridor 40 m long, 2 m wide, no end in view over the window: the match is a ridge along the
    corridor and is dropped (``loop_ambiguous``), in a wide window and in the smallest one."""
    walls = _corridor()
    n = 40
    truth = np.array([0.6, 0.25, 0.04])
    kf_pose = [np.zeros(3)] * (n - 1) + [np.array([1.5, 0.0, 0.0])]
    kf_points = [_scan_of(walls, np.zeros(3), 12.0)] * (n - 1)
    scan = _scan_of(walls, truth, 6.0)            # inside the submap over the whole window: no end in view
    for window in (3.0, LoopConfig().min_window_xy):
        search = LoopSearch(LoopConfig(), FrontEndConfig())
        prior = np.diag([(window / 3) ** 2, (window / 3) ** 2, 0.1 ** 2])
        found = search.search(n - 1, scan, [Candidate(0, window, 0.35, prior)], kf_pose, kf_points + [scan],
                              info_scale=1.0)
        assert found == [] and search.stats["loop_ambiguous"] == 1
