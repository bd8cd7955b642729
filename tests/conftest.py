"""Shared fixtures: paths to the example scenarios."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"


@pytest.fixture(scope="session")
def paper_finite_path() -> Path:
    return EXAMPLES / "paper_finite.json"
