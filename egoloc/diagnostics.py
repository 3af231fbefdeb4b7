"""Why a query's answer failed, against the synthetic world's truth.

Each VQ3D query of a run falls in one class:

* ``ok``: the answer is within the success radius of the official metric;
* ``wrong_object``: the answer is nearer another object (or another place the queried object
  rested at during the clip) than the queried object's place at its response track; which
  kind of place it is nearest is counted too (:data:`WRONG_PLACES`);
* ``off``: nearest the right place, but farther than the success radius;
* ``no_depth``: no answer, because no selected view had an object depth;
* ``no_pose``: no answer, because the clip or the views had no pose (or the clip failed);
* ``not_found``: no answer for another reason (nothing selected, no supported hypothesis).

Queries are also split into ``moved`` (their object was carried during the clip) and
``unmoved`` by the truth's ``moved`` flag, so a run's figures can be read for both.

A wrong object is chosen because the detector never proposed the queried one, because the head
ranked it below the kept candidates, or because the decision passed it over.
:func:`track_recall` tells them apart: over the frames of the query's true response track (its
last sighting before the query frame), how often one of the frame's proposals covers the true
box (IoU >= 0.5; where the run kept them, ``ScoringConfig.proposals``), how often one of the
query's kept candidates does, and how often one of the candidates the clip-level decision
lifted to 3D does; :func:`truth_hypothesis` tells whether the decision had a hypothesis at
the true place at all (:data:`WRONG_CAUSES`). :func:`rule_counts` tells which rule of the
decision gave each answer (:data:`egoloc.stages.consensus.Rule`) and how many of those answers
are right: the rules that lean on the visual crop's place answer an object carried after the
query frame with the place it was put at later.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence
from typing import Any, Literal

import numpy as np
import torch
from torchvision.ops import box_iou

from egoloc.data.ego4d.records import FrameBox, QueryKey
from egoloc.data.synthetic.truth import ObjectTruth, load_clip_truth, query_object
from egoloc.evaluation import EvalResult, evaluate, success_threshold
from egoloc.pipeline import ClipResult, Dataset, predictions_for
from egoloc.retrieval.result import QueryResponse
from egoloc.stages.consensus import RULES, ClipDecision, LiftedCandidates

CLASSES = ("ok", "wrong_object", "off", "no_depth", "no_pose", "not_found")
WrongPlace = Literal["earlier_place", "later_place", "other_object"]
WRONG_PLACES: tuple[WrongPlace, ...] = ("earlier_place", "later_place", "other_object")
"""Where a wrong-object answer lies: nearest a place the queried object left before its
response track (``earlier_place``), one it was carried to afterwards (``later_place``: where
the visual crop shows it), or another object (``other_object``)."""
WrongCause = Literal["passed_over", "not_gathered"]
WRONG_CAUSES: tuple[WrongCause, ...] = ("passed_over", "not_gathered")
"""Why the clip-level decision answered with a wrong object: one of its hypotheses lay at the
true place and another was chosen (``passed_over``: the decision's rules are what failed), or
none did (``not_gathered``: the candidates never agreed there, so the detector and the head
are what failed)."""
NO_RULE = "none"
"""The rule of a query no clip-level rule answered: a per-frame selection, or no answer."""
TRACK_IOU = 0.5
"""The IoU with the true box at which a candidate box covers the object (:func:`track_recall`)."""


def _covers(boxes: np.ndarray, truth: np.ndarray) -> bool:
    """Whether one of ``boxes (N, 4)`` (NaN rows: none) has IoU >= :data:`TRACK_IOU` with
    ``truth (4,)``."""
    boxes = np.asarray(boxes, dtype=np.float64)
    boxes = boxes[np.isfinite(boxes).all(1)]
    if boxes.shape[0] == 0:
        return False
    iou = box_iou(torch.from_numpy(boxes).double(), torch.from_numpy(truth[None]).double())
    return bool((iou >= TRACK_IOU).any())


def track_recall(
    track: Sequence[FrameBox], response: QueryResponse, lifted: LiftedCandidates | None = None
) -> dict[str, Any] | None:
    """How often the queried object was proposed, and among the candidates, on its true
    response track.

    Args:
        track: the query's true response track (boxes in original pixels).
        response: the query's scored signal with its kept candidates (and the frames'
            proposals, where the run kept them).
        lifted: the candidates the clip-level decision lifted to 3D (``None``: no decision).

    Returns:
        ``{"frames": T, "proposed": p, "candidates": c, "lifted": l}``: of the ``T`` track
        frames that were searched, the fraction where one of the frame's proposals covers the
        true box (``None`` without ``response.proposals``; with the crop view, the proposals
        it embedded), where a kept candidate does, and where a lifted one does (``None``
        without ``lifted``); ``None`` when no track frame was searched.
    """
    boxes, _ = response.candidates()
    rows = {int(f): j for j, f in enumerate(response.frames.tolist())}
    seen = [(rows[b.frame_number], b) for b in track if b.frame_number in rows]
    if not seen:
        return None

    def share(boxes_of: Callable[[int, FrameBox], np.ndarray]) -> float:
        """The fraction of the searched track frames ``(row j, true box b)`` where one of
        ``boxes_of(j, b)`` covers the true box."""
        return float(np.mean([_covers(boxes_of(j, b), b.xyxy) for j, b in seen]))

    props = response.proposals
    return {
        "frames": len(seen),
        "proposed": None if props is None else share(lambda j, _: props.boxes[j]),
        "candidates": share(lambda j, _: boxes[j]),
        "lifted": (
            None
            if lifted is None
            else share(lambda _, b: lifted.boxes[lifted.frames == b.frame_number])
        ),
    }


def nearest_other_place(
    answer: np.ndarray,
    answer_place: np.ndarray,
    objects: Sequence[ObjectTruth],
    object_id: int,
) -> tuple[float, WrongPlace | None]:
    """The nearest place to an answer other than the queried object's place at its response
    track, and which kind of place it is (:data:`WRONG_PLACES`).

    Args:
        answer: ``(3,)`` the answer (scan frame).
        answer_place: ``(3,)`` the true answer: the queried object's centre at its response
            track.
        objects: the clip's objects with their placements (:class:`ObjectTruth`).
        object_id: the queried object.

    Returns:
        ``(distance, kind)``; ``(inf, None)`` when there is no other place.
    """
    places: list[tuple[np.ndarray, WrongPlace]] = []
    for o in objects:
        if o.object_id != object_id:
            places += [(p.centre, "other_object") for p in o.placements]
            continue
        at = next((p for p in o.placements if np.allclose(p.centre, answer_place, atol=1e-6)), None)
        for p in o.placements:
            if p is not at:
                later = at is not None and p.start >= at.stop
                places.append((p.centre, "later_place" if later else "earlier_place"))
    if not places:
        return float(np.inf), None
    dist = [float(np.linalg.norm(np.asarray(answer) - c)) for c, _ in places]
    i = int(np.argmin(dist))
    return dist[i], places[i][1]


def truth_hypothesis(
    decision: ClipDecision,
    answer_place: np.ndarray,
    objects: Sequence[ObjectTruth],
    object_id: int,
) -> int | None:
    """Where the true place is among a decision's hypotheses.

    Args:
        decision: the query's clip-level decision (hypotheses in the scan frame).
        answer_place: ``(3,)`` the true answer (:func:`nearest_other_place`'s).
        objects: the clip's objects with their placements.
        object_id: the queried object.

    Returns:
        The index in ``decision.hypotheses`` (by decreasing support) of the first hypothesis
        nearer the true place than any other place (:func:`nearest_other_place`: chosen, it
        would not be a wrong object); ``None`` when none is.
    """
    for i, h in enumerate(decision.hypotheses):
        centre = np.asarray(h.centre)
        other, _ = nearest_other_place(centre, answer_place, objects, object_id)
        if float(np.linalg.norm(centre - answer_place)) < other:
            return i
    return None


def _no_answer_class(reason: str | None) -> str:
    text = (reason or "").lower()
    if "depth" in text:
        return "no_depth"
    if "pose" in text or "reconstruct" in text or "register" in text or "camera" in text:
        return "no_pose"
    return "not_found"


def classify(
    dataset: Dataset, results: Sequence[ClipResult]
) -> tuple[EvalResult, dict[QueryKey, dict[str, Any]]]:
    """Score a run and put each annotated VQ3D query in a class.

    Args:
        dataset: a synthetic dataset (its manifest has ``ground_truth``).
        results: the run's clip results.

    Returns:
        ``(metrics, per_query)``: the official evaluation, and per VQ3D key its ``class``,
        ``moved`` flag, ``l2``, ``success``, ``track`` (:func:`track_recall`, ``None``
        without a response or a searched track frame), ``rule`` (the decision's
        :data:`~egoloc.stages.consensus.Rule`, or :data:`NO_RULE`), ``wrong_place`` (for
        a wrong object, the kind of place it answered, :func:`nearest_other_place`; else
        ``None``), ``truth_rank`` (:func:`truth_hypothesis`, for a decision on poses registered
        to the scan; else ``None``) and ``wrong_cause`` (for a wrong object answered by such a
        decision, :data:`WRONG_CAUSES`; else ``None``).
    """
    manifest = dataset.manifest
    if manifest is None or manifest.ground_truth is None:
        raise ValueError("classify needs a synthetic dataset with ground truth")
    evaluation = evaluate(dataset.vq3d, predictions_for(dataset, results))
    locations = {k: loc for r in results for k, loc in r.locations.items()}
    responses = {k: resp for r in results for k, resp in r.responses.items()}
    decisions = {k: d for r in results for k, d in r.decisions.items()}
    # the decisions whose hypotheses are in the scan frame, as the truth is
    in_scan = {r.clip_uid for r in results if r.poses is not None and r.poses.registered}
    rows = {row.key: row for row in evaluation.rows}
    gt = {q.key: q for q in dataset.vq3d.queries}
    truths: dict[str, Any] = {}
    out: dict[QueryKey, dict[str, Any]] = {}
    for q3, q2 in dataset.links:
        row = rows.get(q3.key)
        if row is None:
            continue
        clip = q2.key.clip_uid
        if clip not in truths:
            truths[clip] = load_clip_truth(manifest, clip)
        truth = truths[clip]
        object_id = query_object(manifest, q2.key)
        moved = truth.object(object_id).moved
        loc = locations.get(q2.key)
        wrong_place = None
        target = gt[q3.key]
        assert target.box1 is not None
        decision = decisions.get(q2.key)
        judged = decision if clip in in_scan else None  # its hypotheses can meet the truth
        truth_rank = (
            None
            if judged is None
            else truth_hypothesis(judged, target.box1.center_scan, truth.objects, object_id)
        )
        if loc is None or loc.world is None or row.l2 is None:
            cls = _no_answer_class(None if loc is None else loc.reason)
        else:
            nearest_other, place = nearest_other_place(
                loc.world, target.box1.center_scan, truth.objects, object_id
            )
            if nearest_other < row.l2:
                cls, wrong_place = "wrong_object", place
            elif row.l2 > success_threshold(target) or not row.success:
                cls = "off"
            else:
                cls = "ok"
        response = responses.get(q2.key)
        track = (
            None
            if response is None
            else track_recall(
                q2.response_track, response, None if decision is None else decision.lifted
            )
        )
        out[q3.key] = {
            "class": cls,
            "moved": moved,
            "l2": row.l2,
            "success": row.success,
            "track": track,
            "rule": decision.rule if decision is not None and decision.rule else NO_RULE,
            "wrong_place": wrong_place,
            "truth_rank": truth_rank,
            "wrong_cause": (
                None
                if cls != "wrong_object" or judged is None
                else "not_gathered"
                if truth_rank is None
                else "passed_over"
            ),
        }
    return evaluation, out


def _groups(per_query: dict[QueryKey, dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """The queries of each group: ``all``, ``moved`` and ``unmoved``."""
    return {
        "all": list(per_query.values()),
        "moved": [v for v in per_query.values() if v["moved"]],
        "unmoved": [v for v in per_query.values() if not v["moved"]],
    }


def _counts(
    per_query: dict[QueryKey, dict[str, Any]], field: str, names: Sequence[str]
) -> dict[str, dict[str, int]]:
    """Per group (:func:`_groups`), how many queries have each of ``names`` as ``field``."""
    out = {}
    for group, values in _groups(per_query).items():
        counts = Counter(v[field] for v in values)
        out[group] = {name: counts.get(name, 0) for name in names}
    return out


def class_counts(per_query: dict[QueryKey, dict[str, Any]]) -> dict[str, dict[str, int]]:
    """Per group (``all``, ``moved``, ``unmoved``), the number of queries in each class."""
    return _counts(per_query, "class", CLASSES)


def wrong_place_counts(per_query: dict[QueryKey, dict[str, Any]]) -> dict[str, dict[str, int]]:
    """Per group (``all``, ``moved``, ``unmoved``), the wrong-object answers nearest each kind
    of place (:data:`WRONG_PLACES`; a query's ``wrong_place`` is ``None`` unless its class is
    ``wrong_object``)."""
    return _counts(per_query, "wrong_place", WRONG_PLACES)


def wrong_cause_counts(per_query: dict[QueryKey, dict[str, Any]]) -> dict[str, dict[str, int]]:
    """Per group (``all``, ``moved``, ``unmoved``), the wrong-object answers of each cause
    (:data:`WRONG_CAUSES`; a query's ``wrong_cause`` is ``None`` unless a clip-level decision
    on registered poses gave a wrong object)."""
    return _counts(per_query, "wrong_cause", WRONG_CAUSES)


def rule_counts(
    per_query: dict[QueryKey, dict[str, Any]],
) -> dict[str, dict[str, dict[str, int]]]:
    """Per group (``all``, ``moved``, ``unmoved``) and per rule (each
    :data:`~egoloc.stages.consensus.RULES`, then :data:`NO_RULE`), how many queries it
    answered (``queries``) and how many of them are ``ok``."""
    return {
        name: {
            rule: {
                "queries": sum(v["rule"] == rule for v in values),
                "ok": sum(v["rule"] == rule and v["class"] == "ok" for v in values),
            }
            for rule in (*RULES, NO_RULE)
        }
        for name, values in _groups(per_query).items()
    }


def l2_summary(per_query: dict[QueryKey, dict[str, Any]], moved: bool | None = None) -> dict:
    """A group's figures (``moved`` True or False; ``None``: all queries): how many, Succ (%),
    mean and median L2 (m), how many answers are over 1 m away, and the mean
    :func:`track_recall` fractions over the queries that have them (``track_proposed``,
    ``track_candidates``, ``track_lifted``; ``None`` when none has)."""
    group = [v for v in per_query.values() if moved is None or v["moved"] == moved]
    l2 = [v["l2"] for v in group if v["l2"] is not None]

    def track_mean(name: str) -> float | None:
        values = [
            v["track"][name] for v in group if v.get("track") and v["track"][name] is not None
        ]
        return float(np.mean(values)) if values else None

    return {
        "track_proposed": track_mean("proposed"),
        "track_candidates": track_mean("candidates"),
        "track_lifted": track_mean("lifted"),
        "queries": len(group),
        "answered": len(l2),
        "succ": 100.0 * sum(v["success"] for v in group) / len(group) if group else None,
        "mean_l2": float(np.mean(l2)) if l2 else None,
        "median_l2": float(np.median(l2)) if l2 else None,
        "over_1m": int(sum(x > 1.0 for x in l2)),
    }
