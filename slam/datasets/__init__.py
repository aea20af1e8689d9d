"""Dataset readers, one module per format. ``data_root()`` finds the shared real datasets."""
from __future__ import annotations

import os
from pathlib import Path

DATA_ENV = "GTSAM_SENSOR_MODELS_DATA"
REPO_ROOT = Path(__file__).resolve().parents[2]


def data_root() -> Path:
    """Folder of the shared real datasets: $GTSAM_SENSOR_MODELS_DATA, else ../shared/data beside the repo."""
    env = os.environ.get(DATA_ENV)
    return Path(env) if env else REPO_ROOT.parent / "shared" / "data"


def dataset_path(*parts: str) -> Path:
    """Path of a file or folder under ``data_root()``; FileNotFoundError naming it and the env variable."""
    p = data_root().joinpath(*parts)
    if not p.exists():
        raise FileNotFoundError(f"{p} not found (set {DATA_ENV} to the folder holding the shared datasets)")
    return p
