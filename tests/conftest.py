"""Shared test fixtures.

The real Ego4D annotation files live in ``../shared/fixtures/ego4d`` beside the checkout
(override with ``EGOLOC_FIXTURES``); tests that need them are skipped with a reason when the
folder is absent.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
FIXTURES = Path(os.environ.get("EGOLOC_FIXTURES", REPO.parent / "shared" / "fixtures" / "ego4d"))


@pytest.fixture(scope="session")
def ego4d_dir() -> Path:
    """The folder of real Ego4D validation annotation files (read-only)."""
    if not (FIXTURES / "vq3d_val.json").is_file():
        pytest.skip(f"Ego4D fixtures not found at {FIXTURES}")
    return FIXTURES
