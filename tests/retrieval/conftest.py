"""Fixtures shared by the retrieval tests."""

from __future__ import annotations

import numpy as np
import pytest

from egoloc.retrieval.result import QueryResponse


@pytest.fixture
def two_sightings() -> QueryResponse:
    """Searched frames 10..129 before query frame 130: a strong sighting at frames 40..50 and a
    weaker one at 100..110; frame ``f``'s box is ``(f, f + 1, f + 20.5, f + 30.25)``."""
    frames = np.arange(10, 130)
    scores = np.full(frames.size, 0.02, dtype=np.float32)
    scores[(frames >= 40) & (frames <= 50)] = 0.9
    scores[(frames >= 100) & (frames <= 110)] = 0.6
    boxes = np.stack([frames, frames + 1, frames + 20.5, frames + 30.25], 1).astype(np.float32)
    return QueryResponse("clip-a", 2, "3", 130, frames, scores, boxes)
