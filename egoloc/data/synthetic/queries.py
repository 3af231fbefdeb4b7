"""Visual queries drawn from a rendered clip's per-frame object visibility.

A query asks for one (non-distractor) object at a query frame ``q``:

* the *response track* is the object's last contiguous run of frames before ``q`` in which
  it is visible: visible fraction at least ``min_fraction`` and a box at least
  ``min_side`` pixels wide and high (:func:`visible_mask`); the object is not visible
  between the end of that run and ``q``, nor at ``q``;
* the *visual crop* comes from a frame after ``q`` where the object is well visible
  (visible fraction at least ``crop_fraction``, box sides at least ``crop_min_side`` times
  the image's smaller side).

An object that moves during the clip (:mod:`egoloc.data.synthetic.moves`) is asked for by
its own queries, drawn from the same options (:func:`candidate_queries`, :func:`draw_query`).
Boxes are ``x1, y1, x2, y2`` pixels (:mod:`egoloc.data.synthetic.render`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class QueryRules:
    """Thresholds of :func:`select_queries`.

    Attributes:
        min_fraction: least visible fraction of a response-track frame.
        min_side: least box side (pixels) of a response-track frame.
        crop_fraction: least visible fraction of the visual-crop frame.
        crop_min_side: least box side of the visual crop, as a fraction of the image's
            smaller side.
    """

    min_fraction: float = 0.1
    min_side: float = 4.0
    crop_fraction: float = 0.7
    crop_min_side: float = 0.05


@dataclass(frozen=True)
class Query:
    """One visual query.

    Attributes:
        object_id: the queried object.
        query_frame: the clip frame of the question.
        track_frames: response-track frames, contiguous, shape ``(K,)``.
        track_boxes: their boxes, shape ``(K, 4)``.
        crop_frame: the visual crop's frame (after ``query_frame``).
        crop_box: the visual crop's box, shape ``(4,)``.
        moved: the object moves during the clip (:mod:`egoloc.data.synthetic.moves`).
    """

    object_id: int
    query_frame: int
    track_frames: np.ndarray
    track_boxes: np.ndarray
    crop_frame: int
    crop_box: np.ndarray
    moved: bool = False


def _sides(boxes: np.ndarray) -> np.ndarray:
    """Smaller box side, NaN boxes give 0; ``boxes (..., 4)`` -> ``(...)``."""
    s = np.minimum(boxes[..., 2] - boxes[..., 0], boxes[..., 3] - boxes[..., 1])
    return np.nan_to_num(s, nan=0.0)


def visible_mask(
    boxes: np.ndarray, fractions: np.ndarray, rules: QueryRules = QueryRules()
) -> np.ndarray:
    """Frames where each object counts as visible for a response track.

    Args:
        boxes: per-frame object boxes, shape ``(F, N, 4)`` (NaN when unseen).
        fractions: visible fractions, shape ``(F, N)``.
        rules: the thresholds.

    Returns:
        Boolean mask, shape ``(F, N)``.
    """
    return (fractions >= rules.min_fraction) & (_sides(boxes) >= rules.min_side)


def crop_mask(
    boxes: np.ndarray, fractions: np.ndarray, image_side: float, rules: QueryRules = QueryRules()
) -> np.ndarray:
    """Frames where each object is well enough visible for a visual crop.

    Args:
        boxes: per-frame object boxes, shape ``(F, N, 4)`` (NaN when unseen).
        fractions: visible fractions, shape ``(F, N)``.
        image_side: the image's smaller side in pixels.
        rules: the thresholds.

    Returns:
        Boolean mask, shape ``(F, N)``.
    """
    big = _sides(boxes) >= rules.crop_min_side * image_side
    return (fractions >= rules.crop_fraction) & big


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Contiguous True runs of a 1D mask as ``(start, stop)`` (stop exclusive)."""
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(m))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))


def candidate_queries(
    object_id: int,
    boxes: np.ndarray,
    fractions: np.ndarray,
    image_side: float,
    rules: QueryRules = QueryRules(),
) -> list[tuple[tuple[int, int], list[int], np.ndarray]]:
    """Every possible (response run, query frames, crop frames) of one object.

    Args:
        object_id: the object (column ``object_id - 1`` of the arrays).
        boxes: shape ``(F, N, 4)``.
        fractions: shape ``(F, N)``.
        image_side: the image's smaller side in pixels.
        rules: the thresholds.

    Returns:
        A list of ``((start, stop), query_frames, crop_frames)``: the response run, the frames
        ``q`` it answers (after the run, before the object's next appearance), and the frames
        after the first such ``q`` good for a visual crop (``(M,)`` array).
    """
    k = object_id - 1
    vis = visible_mask(boxes[:, k], fractions[:, k], rules)
    good = crop_mask(boxes[:, k], fractions[:, k], image_side, rules)
    runs = _runs(vis)
    out = []
    n = len(vis)
    for i, (start, stop) in enumerate(runs):
        limit = runs[i + 1][0] if i + 1 < len(runs) else n
        frames = list(range(stop, limit))
        crops = np.flatnonzero(good)
        crops = crops[crops > stop]
        frames = [q for q in frames if np.any(crops > q)]
        if frames:
            out.append(((start, stop), frames, crops))
    return out


def select_queries(
    object_ids: list[int],
    boxes: np.ndarray,
    fractions: np.ndarray,
    n_queries: int,
    image_side: float,
    rng: np.random.Generator,
    rules: QueryRules = QueryRules(),
) -> list[Query]:
    """Draw up to ``n_queries`` queries, distinct objects first.

    Args:
        object_ids: the objects that may be queried (distractors excluded by the caller).
        boxes: per-frame boxes of all objects, shape ``(F, N, 4)``.
        fractions: visible fractions, shape ``(F, N)``.
        n_queries: how many to draw.
        image_side: the image's smaller side in pixels.
        rng: random source.
        rules: the thresholds.

    Returns:
        The queries (fewer when the clip does not offer enough).
    """
    options = {o: candidate_queries(o, boxes, fractions, image_side, rules) for o in object_ids}
    options = {o: c for o, c in options.items() if c}
    queries: list[Query] = []
    used: set[tuple[int, int]] = set()
    while len(queries) < n_queries and options:
        for o in [int(x) for x in rng.permutation(sorted(options))]:
            if len(queries) >= n_queries:
                break
            cands = [c for c in options[o] if (o, c[0][0]) not in used]
            if not cands:
                del options[o]
                continue
            option = cands[int(rng.integers(0, len(cands)))]
            used.add((o, option[0][0]))
            queries.append(draw_query(o, option, boxes, rng))
    return queries


def draw_query(
    object_id: int,
    option: tuple[tuple[int, int], list[int], np.ndarray],
    boxes: np.ndarray,
    rng: np.random.Generator,
    moved: bool = False,
) -> Query:
    """The query of one of :func:`candidate_queries`' options: a query frame drawn from its
    frames, then a crop frame from its crop frames after that.

    Args:
        object_id: the object.
        option: ``((start, stop), query_frames, crop_frames)``.
        boxes: per-frame boxes of all objects, shape ``(F, N, 4)``.
        rng: random source.
        moved: the :attr:`Query.moved` flag.

    Returns:
        The :class:`Query`.
    """
    (start, stop), frames, crops = option
    q = int(frames[int(rng.integers(0, len(frames)))])
    after = crops[crops > q]
    c = int(after[int(rng.integers(0, len(after)))])
    k = object_id - 1
    track = np.arange(start, stop)
    return Query(object_id, q, track, boxes[track, k].copy(), c, boxes[c, k].copy(), moved)
