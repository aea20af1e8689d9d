"""Writing figures: the one place a matplotlib figure becomes a PNG file."""
from __future__ import annotations

from pathlib import Path


def save_png(fig, path: str | Path, dpi: int = 110, tight: bool = True) -> Path:
    """Lay out ``fig``, write it to ``path`` (parent folders made) and close it; returns the path."""
    import matplotlib.pyplot as plt
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if tight:
        fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path
