"""The official Ego4D VQ3D metric (``shared/docs/FORMATS.md``, "The official metric").

For every query set of the ground truth (``total``), with ``c1, c2`` the two boxes' centres in
the scan frame and ``s1, s2`` their size vectors:

* ``L2 = ||pred_world - c1||`` (first box only);
* success when ``||pred_world - (c1 + c2) / 2|| < 6 * (||c1 - c2|| + exp(-m))`` with
  ``m = (||s1|| + ||s2||) / 2``, the mean box diagonal: two annotations far apart (an ambiguous
  object) widen the threshold;
* angle ``arccos(p . g / (|p| |g|))`` (radians) between the predicted query-frame vector ``p``
  and ``g``, the first box's centre expressed in the query frame through the prediction's own
  ``query_frame_pose``.

Aggregates (ratios in percent): ``succ`` = successes that also have a query-frame vector /
``total``; ``succ_star`` = successes / ``n_world`` (queries with a world vector); ``qwp`` =
``n_query`` / ``total`` where ``n_query`` counts queries with both a world and a query-frame
vector; ``l2`` and ``angle`` are means over the queries where each was computed (``None`` when
there are none, like ``succ_star`` when ``n_world`` is 0).

Readings where the official scripts leave a choice:

* A query without a world vector fails and counts only in ``total`` (no angle either, as in
  the official scripts, which skip such a query); a prediction for a query that is not in the
  ground truth is counted (``extra``) and reported, never scored.
* The query-frame vector is read from ``pred_3d_vec_query_frame``, or from ``pred_3d_vec``
  when that key is absent (:func:`egoloc.data.ego4d.predictions.load_predictions`).
* A query-frame vector without a ``query_frame_pose`` counts for ``succ`` and ``qwp`` (the
  official scripts test only the vector), but has no angle: the ground truth cannot be
  expressed in a query frame whose pose is unknown. Such queries are counted (``no_pose``).
  A zero-length vector has no angle either.
* A malformed prediction field (non-finite, wrong length, a pose that is not rigid) is counted
  as invalid and treated as missing.
* A predictions file of another split than the ground truth, or one whose clips are all
  absent from it, is refused (:class:`~egoloc.errors.InputError`).

This module does not import torch, so ``egoloc evaluate`` starts fast.
"""

from __future__ import annotations

import argparse
import csv
import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeGuard, cast

import numpy as np

from egoloc.data.ego4d.fields import PathLike
from egoloc.data.ego4d.predictions import Prediction, load_predictions
from egoloc.data.ego4d.records import QueryKey
from egoloc.data.ego4d.vq3d import VQ3DFile, VQ3DQuery, load_vq3d
from egoloc.errors import InputError
from egoloc.geometry.pose import invert_pose, transform_points
from egoloc.utils.io import atomic_write, write_json

logger = logging.getLogger("egoloc.evaluation")

METRIC_KEYS = ("succ", "succ_star", "l2", "angle", "qwp", "total", "n_world", "n_query")
CSV_COLUMNS = (
    "clip_uid",
    "annotation_index",
    "qset_id",
    "l2",
    "success",
    "angle",
    "has_world",
    "has_query",
    "has_pose",
)


@dataclass(frozen=True)
class QueryResult:
    """The score of one ground-truth query.

    Attributes:
        key: the query.
        l2: distance to the first box's centre, metres (``None`` without a world vector).
        success: the success criterion (``False`` without a world vector).
        angle: radians (``None`` unless a world vector, a query-frame vector and its pose
            are given).
        has_world, has_query, has_pose: which prediction fields were given (and valid).
    """

    key: QueryKey
    l2: float | None
    success: bool
    angle: float | None
    has_world: bool
    has_query: bool
    has_pose: bool


def success_threshold(gt: VQ3DQuery) -> float:
    """``6 * (||c1 - c2|| + exp(-m))``, metres, for an annotated query."""
    if gt.box1 is None or gt.box2 is None:
        raise ValueError(f"{gt.key}: the success threshold needs both 3D boxes")
    d_gt = float(np.linalg.norm(gt.box1.center_scan - gt.box2.center_scan))
    m = (gt.box1.diagonal + gt.box2.diagonal) / 2.0
    return 6.0 * (d_gt + math.exp(-m))


def _angle(p: np.ndarray, g: np.ndarray) -> float | None:
    norms = float(np.linalg.norm(p) * np.linalg.norm(g))
    if norms == 0.0:
        return None
    return float(np.arccos(np.clip(float(p @ g) / norms, -1.0, 1.0)))


def score_query(gt: VQ3DQuery, pred: Prediction | None) -> QueryResult:
    """Score one prediction (or its absence) against an annotated query."""
    pred = pred or Prediction()
    if gt.box1 is None or gt.box2 is None:
        raise ValueError(f"{gt.key}: scoring needs both 3D boxes")
    has_world, has_query = pred.world is not None, pred.query is not None
    has_pose = pred.query_pose is not None
    l2 = angle = None
    success = False
    if pred.world is not None:
        c1, c2 = gt.box1.center_scan, gt.box2.center_scan
        l2 = float(np.linalg.norm(pred.world - c1))
        success = bool(np.linalg.norm(pred.world - (c1 + c2) / 2.0) < success_threshold(gt))
    if pred.world is not None and pred.query is not None and pred.query_pose is not None:
        g = transform_points(invert_pose(pred.query_pose), gt.box1.center_scan)
        angle = _angle(pred.query, g)
    return QueryResult(gt.key, l2, success, angle, has_world, has_query, has_pose)


def _mean(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


def _percent(count: int, of: int) -> float | None:
    return 100.0 * count / of if of else None


@dataclass(frozen=True)
class EvalResult:
    """The scores of a predictions file against the ground truth.

    Attributes:
        rows: one per ground-truth query, in ground-truth order.
        extra_keys: predicted queries that are not in the ground truth (not scored).
        invalid_keys: ground-truth or extra queries with a malformed prediction field.
        split: the ground truth's split.
    """

    rows: list[QueryResult]
    extra_keys: list[QueryKey]
    invalid_keys: list[QueryKey]
    split: str | None = None

    @property
    def metrics(self) -> dict[str, float | int | None]:
        """``succ, succ_star, l2, angle, qwp`` (ratios in percent) and the counts
        ``total, n_world, n_query``."""
        total = len(self.rows)
        world = [r for r in self.rows if r.has_world]
        both = [r for r in world if r.has_query]
        return {
            "succ": _percent(sum(r.success for r in both), total),
            "succ_star": _percent(sum(r.success for r in world), len(world)),
            "l2": _mean([r.l2 for r in world if r.l2 is not None]),
            "angle": _mean([r.angle for r in self.rows if r.angle is not None]),
            "qwp": _percent(len(both), total),
            "total": total,
            "n_world": len(world),
            "n_query": len(both),
        }

    @property
    def counts(self) -> dict[str, int]:
        """Diagnostics: queries without a world vector, with a query-frame vector but no
        pose, with a malformed field, and predictions outside the ground truth."""
        return {
            "missing": sum(not r.has_world for r in self.rows),
            "no_pose": sum(r.has_query and not r.has_pose for r in self.rows),
            "invalid": len(self.invalid_keys),
            "extra": len(self.extra_keys),
        }

    def to_json(self) -> dict[str, Any]:
        """``{"split", "metrics", "counts"}``, the content of ``egoloc evaluate --json``."""
        return {"split": self.split, "metrics": self.metrics, "counts": self.counts}

    def format_table(self) -> str:
        """The metrics as a small text table, with the diagnostic counts below it."""
        m = self.metrics

        def show(value: float | int | None, digits: int) -> str:
            return "-" if value is None else f"{value:.{digits}f}"

        head = ("Succ %", "Succ* %", "L2 m", "Angle rad", "QwP %")
        cells = (
            show(m["succ"], 2),
            show(m["succ_star"], 2),
            show(m["l2"], 3),
            show(m["angle"], 3),
            show(m["qwp"], 2),
        )
        widths = [max(len(h), len(c)) for h, c in zip(head, cells, strict=True)]
        c = self.counts
        return "\n".join(
            [
                f"VQ3D ({self.split or 'unknown split'}): {m['total']} queries, "
                f"{m['n_world']} with a world vector, {m['n_query']} with both vectors",
                "  ".join(h.rjust(w) for h, w in zip(head, widths, strict=True)),
                "  ".join(v.rjust(w) for v, w in zip(cells, widths, strict=True)),
                f"missing {c['missing']}, query vector without pose {c['no_pose']}, "
                f"invalid {c['invalid']}, not in ground truth {c['extra']}",
            ]
        )

    def write_per_query_csv(self, path: PathLike) -> None:
        """One line per ground-truth query (:data:`CSV_COLUMNS`), written atomically."""
        with atomic_write(path) as f:
            writer = csv.writer(f, lineterminator="\n")
            writer.writerow(CSV_COLUMNS)
            for r in self.rows:
                writer.writerow(
                    [
                        *r.key,
                        "" if r.l2 is None else f"{r.l2:.6f}",
                        int(r.success),
                        "" if r.angle is None else f"{r.angle:.6f}",
                        int(r.has_world),
                        int(r.has_query),
                        int(r.has_pose),
                    ]
                )


def _is_prediction_mapping(data: Mapping[Any, Any]) -> TypeGuard[Mapping[QueryKey, Prediction]]:
    return "videos" not in data and all(isinstance(k, QueryKey) for k in data)


def evaluate(
    annotations: VQ3DFile | PathLike,
    predictions: PathLike | Mapping[str, Any] | Mapping[QueryKey, Prediction],
) -> EvalResult:
    """Score predictions with the official VQ3D metric.

    Args:
        annotations: the VQ3D ground truth (a labelled file such as ``vq3d_val.json``).
        predictions: a submission file (the template or the annotation file filled with
            predictions), its parsed JSON, or predictions by query key.

    Returns:
        Per-query scores and aggregates.

    Raises:
        InputError: unlabelled ground truth, or predictions of another split or of clips
            that are all absent from the ground truth.
    """
    gt = annotations if isinstance(annotations, VQ3DFile) else load_vq3d(annotations)
    gt_source = gt.path or "annotations"
    if not gt.queries:
        raise InputError(gt_source, None, "at least one query set")
    unlabelled = next((q for q in gt.queries if not q.is_annotated), None)
    if unlabelled is not None:
        raise InputError(gt_source, str(unlabelled.key), "3D boxes (labelled ground truth)")

    if isinstance(predictions, Mapping) and _is_prediction_mapping(predictions):
        preds = predictions
        invalid: list[QueryKey] = []
        clips = {k.clip_uid for k in preds}
        pred_source: PathLike = "predictions"
    else:
        # not predictions by query key: a submission file or its parsed JSON
        loaded = load_predictions(cast("PathLike | Mapping[str, Any]", predictions))
        preds, invalid, clips = loaded.predictions, list(loaded.invalid), set(loaded.clip_uids)
        pred_source = loaded.path or "predictions"
        if gt.split is not None and loaded.split is not None and loaded.split != gt.split:
            expected = f"split {gt.split!r}, the split of the ground truth"
            raise InputError(pred_source, "videos[].split", expected, loaded.split)
        if not clips:
            raise InputError(pred_source, "videos", "a submission with videos and clips")
    if clips and not clips & set(gt.clips):
        expected = f"clips of the ground truth {gt_source} (none of its {len(clips)} is)"
        raise InputError(pred_source, "videos[].clips[].clip_uid", expected)

    rows = [score_query(q, preds.get(q.key)) for q in gt.queries]
    extra = [k for k in preds if k not in gt.by_key]
    if extra:
        logger.warning(
            "%s: %d predictions for queries not in the ground truth (ignored), e.g. %s",
            pred_source,
            len(extra),
            extra[0],
        )
    result = EvalResult(rows, extra, invalid, gt.split)
    if result.counts["no_pose"]:
        logger.warning(
            "%d queries have a query-frame vector but no query_frame_pose: no angle for them",
            result.counts["no_pose"],
        )
    return result


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``egoloc evaluate``."""
    parser.add_argument(
        "--annotations", required=True, type=Path, help="VQ3D ground truth (vq3d_val.json)"
    )
    parser.add_argument(
        "--predictions", required=True, type=Path, help="submission: the filled VQ3D file"
    )
    parser.add_argument("--json", type=Path, help="write the metrics and counts here")
    parser.add_argument("--per-query", type=Path, help="write one CSV line per query here")


def run(args: argparse.Namespace) -> int:
    """``egoloc evaluate``: print the metric table, optionally write JSON and CSV."""
    result = evaluate(args.annotations, args.predictions)
    print(result.format_table())
    if args.json is not None:
        write_json(args.json, result.to_json())
    if args.per_query is not None:
        result.write_per_query_csv(args.per_query)
    return 0
