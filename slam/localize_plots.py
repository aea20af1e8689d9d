"""Plots of a localization run: the particle cloud over the map at a few instants."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from slam.plots import save_png


def plot_particles(path: str | Path, grid, snapshots: dict, poses: np.ndarray,
                   reference: np.ndarray | None = None, title: str = "") -> Path:
    """One panel per snapshot (scan index -> particles (n, 3)): the map, the particles, the
    estimated trajectory so far (and the reference)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    keys = sorted(snapshots)
    n = max(1, len(keys))
    cols = min(n, 3)
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(5.5 * cols, 5.5 * rows), squeeze=False)
    x0, x1, y0, y1 = grid.extent
    img = 1.0 - grid.probability()
    for ax, k in zip(axes.ravel(), keys):
        ax.imshow(img, origin="lower", extent=(x0, x1, y0, y1), cmap="gray", vmin=0, vmax=1)
        p = snapshots[k]
        ax.scatter(p[:, 0], p[:, 1], s=1.0, c="tab:red", alpha=0.4, linewidths=0)
        if reference is not None:
            ax.plot(reference[:k + 1, 0], reference[:k + 1, 1], "-", c="tab:green", lw=0.8, label="reference")
        ax.plot(poses[:k + 1, 0], poses[:k + 1, 1], "-", c="tab:blue", lw=0.8, label="estimate")
        ax.plot(*poses[k, :2], "o", c="tab:blue", ms=4)
        ax.set_title(f"scan {k}: {p.shape[0]} particles", fontsize=9)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
    for ax in axes.ravel()[len(keys):]:
        ax.axis("off")
    axes[0, 0].legend(loc="upper right", fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    return save_png(fig, path)


def snapshot_indices(n: int, global_start: bool) -> tuple[int, ...]:
    """A few instants worth looking at: early ones for a global start, spread over the log."""
    early = (0, 5, 20, 60) if global_start else (0,)
    late = tuple(int(round(f * (n - 1))) for f in (0.33, 0.66, 1.0))
    return tuple(sorted({i for i in early + late if 0 <= i < n}))
