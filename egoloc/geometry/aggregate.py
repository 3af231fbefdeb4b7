"""Fusing the 3D points of several response frames into one object position.

Each response frame of a query gives a world point (back-projected detection) and the
detection's score. The methods (:data:`AGGREGATIONS`):

* ``last``: the point of the latest frame (the object's last sighting); ties by frame number
  go to the higher score; without frame numbers, the last row.
* ``mean``: the plain mean.
* ``weighted``: the mean weighted by the scores clipped at 0 (all-zero weights: plain mean).
* ``nms``: the most confident point and the points within ``radius`` of it, fused by the
  weighted mean; the other points are ignored as outliers.

Rows with a non-finite point or score (e.g. a frame without depth) are dropped first.
"""

from __future__ import annotations

import logging
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from egoloc.geometry.pose import as_array

logger = logging.getLogger("egoloc.geometry")

Aggregation = Literal["last", "mean", "nms", "weighted"]
AGGREGATIONS: tuple[str, ...] = ("last", "mean", "nms", "weighted")


def _weighted_mean(points: np.ndarray, scores: np.ndarray) -> np.ndarray:
    """Mean of ``points (N, 3)`` weighted by ``max(scores, 0)``; plain mean if all are 0."""
    w = np.clip(scores, 0.0, None)
    if w.sum() <= 0:
        return points.mean(axis=0)
    return (w[:, None] * points).sum(axis=0) / w.sum()


def aggregate(
    points: ArrayLike,
    scores: ArrayLike,
    method: Aggregation,
    frame_numbers: ArrayLike | None = None,
    radius: float = 0.5,
) -> np.ndarray:
    """Fuse scored 3D points into one.

    Args:
        points: shape ``(N, 3)``.
        scores: detection scores, shape ``(N,)``.
        method: one of :data:`AGGREGATIONS`.
        frame_numbers: the frame of each point, shape ``(N,)`` (used by ``last``).
        radius: the fusion radius of ``nms``, in the points' units, > 0.

    Returns:
        The fused point, shape ``(3,)``.

    Raises:
        ValueError: on bad shapes or arguments, no points, or no finite point.
    """
    points = as_array(points, (3,), "points")
    if points.ndim != 2:
        raise ValueError(f"points: expected shape (N, 3), got {points.shape}")
    n = len(points)
    scores = np.asarray(scores, dtype=np.float64)
    if scores.shape != (n,):
        raise ValueError(f"scores: expected shape ({n},), got {scores.shape}")
    if frame_numbers is not None:
        frame_numbers = np.asarray(frame_numbers)
        if frame_numbers.shape != (n,):
            raise ValueError(f"frame_numbers: expected shape ({n},), got {frame_numbers.shape}")
    if method not in AGGREGATIONS:
        raise ValueError(f"method: expected one of {', '.join(AGGREGATIONS)}, got {method!r}")
    if not radius > 0:
        raise ValueError(f"radius: expected > 0, got {radius}")
    if n == 0:
        raise ValueError("aggregate: no points")
    keep = np.all(np.isfinite(points), axis=-1) & np.isfinite(scores)
    if not keep.any():
        raise ValueError(f"aggregate: none of the {n} points is finite")
    if not keep.all():
        logger.debug("aggregate: dropped %d of %d non-finite rows", n - keep.sum(), n)
        points, scores = points[keep], scores[keep]
        frame_numbers = None if frame_numbers is None else frame_numbers[keep]

    if method == "last":
        if frame_numbers is None:
            return points[-1].copy()
        # lexsort: last key is primary; the final index is the latest frame, best score.
        return points[np.lexsort((scores, frame_numbers))[-1]].copy()
    if method == "mean":
        return points.mean(axis=0)
    if method == "weighted":
        return _weighted_mean(points, scores)
    best = points[np.argmax(scores)]
    near = np.linalg.norm(points - best, axis=-1) <= radius
    return _weighted_mean(points[near], scores[near])
