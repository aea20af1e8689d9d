"""Shared fixtures. Real-data tests skip when ../shared/data is absent, but fail under CI=true."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

from slam.datasets import data_root

STRICT = os.environ.get("CI", "").lower() in ("1", "true", "yes")


def pytest_addoption(parser):
    parser.addoption("--require-data", action="store_true",
                     help="fail instead of skip when a shared dataset is missing (implied by CI=true)")


@pytest.fixture
def shared_data(request):
    """``shared_data("intel_lab", "intel.clf.bz2")`` -> Path; skip (or fail when strict) if missing."""
    strict = STRICT or request.config.getoption("--require-data")

    def get(*parts: str) -> Path:
        p = data_root().joinpath(*parts)
        if not p.exists():
            msg = f"shared dataset {p} missing"
            if strict:
                pytest.fail(msg + " (CI=true / --require-data: missing data is a failure)")
            pytest.skip(msg)
        return p

    return get
