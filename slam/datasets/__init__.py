"""Dataset readers, one module per format. ``data_root()`` finds the real datasets in ``data/``."""
from __future__ import annotations

import os
from pathlib import Path

DATA_ENV = "GTSAM_SENSOR_MODELS_DATA"
REPO_ROOT = Path(__file__).resolve().parents[2]


def data_root() -> Path:
    """Folder of the real datasets: the repository's ``data/`` (or ``$GTSAM_SENSOR_MODELS_DATA``)."""
    env = os.environ.get(DATA_ENV)
    return Path(env) if env else REPO_ROOT / "data"


def dataset_path(*parts: str) -> Path:
    """Path of a file or folder under ``data_root()``; FileNotFoundError naming it."""
    p = data_root().joinpath(*parts)
    if not p.exists():
        raise FileNotFoundError(f"{p} not found (the datasets live in {REPO_ROOT / 'data'}; "
                                f"{DATA_ENV} points elsewhere)")
    return p
