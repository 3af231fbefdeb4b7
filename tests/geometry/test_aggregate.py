"""Aggregation methods on hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from egoloc.geometry.aggregate import AGGREGATIONS, aggregate

POINTS = np.array(
    [
        [0.0, 0.0, 0.0],
        [0.2, 0.0, 0.0],
        [5.0, 5.0, 5.0],
        [0.0, 0.4, 0.0],
    ]
)
SCORES = np.array([0.9, 0.3, 0.5, -0.2])
FRAMES = np.array([10, 12, 40, 20])


def test_last_uses_frame_numbers_or_row_order() -> None:
    # Largest frame number is 40 (row 2).
    np.testing.assert_array_equal(aggregate(POINTS, SCORES, "last", FRAMES), [5.0, 5.0, 5.0])
    # No frame numbers: the last row.
    np.testing.assert_array_equal(aggregate(POINTS, SCORES, "last"), [0.0, 0.4, 0.0])
    # A tie on the latest frame goes to the higher score (row 1: 0.3 > -0.2).
    np.testing.assert_array_equal(aggregate(POINTS, SCORES, "last", [1, 7, 3, 7]), [0.2, 0.0, 0.0])


def test_mean() -> None:
    # x: (0 + 0.2 + 5 + 0) / 4 = 1.3; y: (0 + 0 + 5 + 0.4) / 4 = 1.35; z: 5 / 4 = 1.25.
    np.testing.assert_allclose(aggregate(POINTS, SCORES, "mean"), [1.3, 1.35, 1.25])


def test_weighted() -> None:
    # Weights clip(-0.2) -> 0: (0.9, 0.3, 0.5, 0), sum 1.7.
    # x: (0.3 * 0.2 + 0.5 * 5) / 1.7 = 2.56 / 1.7; y: 2.5 / 1.7; z: 2.5 / 1.7.
    np.testing.assert_allclose(
        aggregate(POINTS, SCORES, "weighted"), [2.56 / 1.7, 2.5 / 1.7, 2.5 / 1.7]
    )
    # All weights zero after clipping: plain mean of the two points.
    np.testing.assert_allclose(aggregate(POINTS[:2], [0.0, -1.0], "weighted"), [0.1, 0.0, 0.0])


def test_nms() -> None:
    # Most confident: row 0 at the origin. Within 0.5: rows 0 (0), 1 (0.2), 3 (0.4); row 2
    # is ignored. Weights (0.9, 0.3, 0): x = 0.3 * 0.2 / 1.2 = 0.05, y = 0, z = 0.
    np.testing.assert_allclose(aggregate(POINTS, SCORES, "nms"), [0.05, 0.0, 0.0])
    # Radius 0.3 keeps rows 0 and 1 only, same result since row 3's weight is 0.
    np.testing.assert_allclose(aggregate(POINTS, SCORES, "nms", radius=0.3), [0.05, 0.0, 0.0])
    # With row 3 at weight 0.6: x = 0.06 / 1.8, y = 0.6 * 0.4 / 1.8.
    scores = np.array([0.9, 0.3, 0.5, 0.6])
    np.testing.assert_allclose(aggregate(POINTS, scores, "nms"), [0.06 / 1.8, 0.24 / 1.8, 0.0])
    np.testing.assert_allclose(aggregate(POINTS, scores, "nms", radius=0.3), [0.06 / 1.2, 0, 0])


def test_non_finite_rows_are_dropped() -> None:
    points = np.vstack([POINTS, [[np.nan, 0.0, 0.0]]])
    scores = np.r_[SCORES, 10.0]
    frames = np.r_[FRAMES, 99]
    for method in AGGREGATIONS:
        np.testing.assert_allclose(
            aggregate(points, scores, method, frames), aggregate(POINTS, SCORES, method, FRAMES)
        )
    # A NaN score drops its row too (row 2 would otherwise dominate the mean).
    np.testing.assert_allclose(
        aggregate(POINTS, [0.9, 0.3, np.nan, 0.1], "mean"), [0.2 / 3, 0.4 / 3, 0.0]
    )


def test_errors() -> None:
    with pytest.raises(ValueError, match="no points"):
        aggregate(np.zeros((0, 3)), np.zeros(0), "mean")
    with pytest.raises(ValueError, match="finite"):
        aggregate(np.full((2, 3), np.nan), np.ones(2), "mean")
    with pytest.raises(ValueError, match="method"):
        aggregate(POINTS, SCORES, "median")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="scores"):
        aggregate(POINTS, SCORES[:3], "mean")
    with pytest.raises(ValueError, match="frame_numbers"):
        aggregate(POINTS, SCORES, "last", FRAMES[:2])
