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

from egoloc.utils.checks import as_array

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
    pts = as_array(points, (3,), "points")
    if pts.ndim != 2:
        raise ValueError(f"points: expected shape (N, 3), got {pts.shape}")
    n = len(pts)
    w = np.asarray(scores, dtype=np.float64)
    if w.shape != (n,):
        raise ValueError(f"scores: expected shape ({n},), got {w.shape}")
    frames = None if frame_numbers is None else np.asarray(frame_numbers)
    if frames is not None and frames.shape != (n,):
        raise ValueError(f"frame_numbers: expected shape ({n},), got {frames.shape}")
    if method not in AGGREGATIONS:
        raise ValueError(f"method: expected one of {', '.join(AGGREGATIONS)}, got {method!r}")
    if not radius > 0:
        raise ValueError(f"radius: expected > 0, got {radius}")
    if n == 0:
        raise ValueError("aggregate: no points")
    keep = np.all(np.isfinite(pts), axis=-1) & np.isfinite(w)
    if not keep.any():
        raise ValueError(f"aggregate: none of the {n} points is finite")
    if not keep.all():
        logger.debug("aggregate: dropped %d of %d non-finite rows", n - keep.sum(), n)
        pts, w = pts[keep], w[keep]
        frames = None if frames is None else frames[keep]

    if method == "last":
        if frames is None:
            return pts[-1].copy()
        # lexsort: last key is primary; the final index is the latest frame, best score.
        return pts[np.lexsort((w, frames))[-1]].copy()
    if method == "mean":
        return pts.mean(axis=0)
    if method == "weighted":
        return _weighted_mean(pts, w)
    best = pts[np.argmax(w)]
    near = np.linalg.norm(pts - best, axis=-1) <= radius
    return _weighted_mean(pts[near], w[near])
