"""Shared test fixtures: paths to the real fibre-bundle images and the shipped configuration."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data" / "pyfibrebundle"


@pytest.fixture(scope="session")
def bundle_data_dir() -> Path:
    """The real fibre-bundle images that sit beside the project (../shared/data/pyfibrebundle)."""
    if not SHARED_DATA.is_dir():
        raise FileNotFoundError(f"real fibre-bundle images expected at {SHARED_DATA}")
    return SHARED_DATA
