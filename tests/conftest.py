"""Shared fixtures. Real datasets live in the repository's ``data/``: a missing file is a failure."""
from __future__ import annotations

from pathlib import Path

import pytest

from slam.datasets import data_root


@pytest.fixture
def shared_data():
    """``shared_data("intel_lab", "intel.clf.bz2")`` -> Path under ``data/``; fails if missing (never skips)."""

    def get(*parts: str) -> Path:
        p = data_root().joinpath(*parts)
        if not p.exists():
            pytest.fail(f"dataset file {p} missing from data/ (it is part of the repository)")
        return p

    return get
