"""Was the object on offer? The recall of the candidates on the true response track."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from egoloc.data.ego4d.records import FrameBox, QueryKey
from egoloc.data.synthetic.moves import Placement
from egoloc.data.synthetic.truth import ObjectTruth
from egoloc.diagnostics import (
    NO_RULE,
    l2_summary,
    nearest_other_place,
    rule_counts,
    track_recall,
    wrong_place_counts,
)
from egoloc.retrieval.result import ClipProposals, QueryResponse
from egoloc.stages.consensus import LiftedCandidates

TRUE = np.array([20.0, 20.0, 40.0, 40.0])
NAN = np.full(4, np.nan)


def _track(*frames: int) -> list[FrameBox]:
    return [FrameBox(f, *TRUE.tolist(), original_width=100, original_height=100) for f in frames]


def _response() -> QueryResponse:
    """Frames 10-12 searched, two candidates each: frame 10 has the true box second; frame 11 a
    box half a width off (IoU 1/3); frame 12 a box of half the true one's height inside it
    (IoU exactly 0.5), then nothing."""
    boxes = np.array(
        [
            [[60.0, 60.0, 80.0, 80.0], TRUE],
            [[30.0, 20.0, 50.0, 40.0], NAN],
            [[20.0, 20.0, 40.0, 30.0], NAN],
        ]
    )
    scores = np.array([[0.9, 0.3], [0.5, 0.0], [0.4, 0.0]])
    return QueryResponse(
        clip_uid="c",
        annotation_index=0,
        qset_id="1",
        query_frame=20,
        frames=np.array([10, 11, 12]),
        scores=scores[:, 0],
        boxes=boxes[:, 0],
        candidate_boxes=boxes,
        candidate_scores=scores,
    )


def _lifted(frames: list[int], boxes: list[np.ndarray]) -> LiftedCandidates:
    n = len(frames)
    return LiftedCandidates(
        points=np.zeros((n, 3)),
        scores=np.ones(n),
        frames=np.array(frames, dtype=np.int64),
        boxes=np.array(boxes, dtype=np.float64).reshape(-1, 4),
        depths=np.ones(n),
        sigmas=np.ones(n),
        considered=n,
        no_pose=0,
        no_depth=0,
    )


def test_track_recall_counts_the_searched_track_frames_a_candidate_covers():
    # frame 13 is on the track but was not searched: it does not count
    out = track_recall(_track(10, 11, 12, 13), _response())
    assert out == {"frames": 3, "proposed": None, "candidates": 2 / 3, "lifted": None}


def test_track_recall_counts_the_frames_whose_proposals_hold_the_object():
    # each frame's proposals hold its kept candidates; frame 11 also proposed the true box, which
    # the head ranked below its kept one: proposed, not a candidate. NaN rows cover nothing.
    def with_proposals(frame_11: list[list[float]]) -> QueryResponse:
        props = np.full((3, 3, 4), np.nan, dtype=np.float32)
        props[0, :2] = [[60.0, 60.0, 80.0, 80.0], TRUE]
        props[1, : len(frame_11)] = frame_11
        props[2, 0] = [20.0, 20.0, 40.0, 30.0]
        proposals = ClipProposals(props, np.ones((3, 3)), np.zeros((3, 3, 2), np.float16))
        return dataclasses.replace(_response(), proposals=proposals)

    out = track_recall(_track(10, 11, 12), with_proposals([[30.0, 20.0, 50.0, 40.0], TRUE]))
    assert out is not None and out["proposed"] == 1.0 and out["candidates"] == 2 / 3
    out = track_recall(_track(10, 11, 12), with_proposals([[30.0, 20.0, 50.0, 40.0]]))
    assert out is not None and out["proposed"] == 2 / 3


def test_track_recall_of_the_lifted_candidates_looks_at_each_frame_apart():
    # the true box lifted in frame 11 does not cover frame 10's object; frame 10's lifted box
    # is the wrong one
    lifted = _lifted([10, 11], [np.array([60.0, 60.0, 80.0, 80.0]), TRUE])
    out = track_recall(_track(10, 11, 12), _response(), lifted)
    assert out is not None
    assert out["lifted"] == 1 / 3
    none_lifted = track_recall(_track(10, 11, 12), _response(), _lifted([], []))
    assert none_lifted is not None and none_lifted["lifted"] == 0.0


def test_track_recall_without_a_searched_track_frame_is_none():
    assert track_recall(_track(30, 31), _response()) is None
    assert track_recall([], _response()) is None


def test_the_summary_averages_the_track_recall_of_the_queries_that_have_it():
    key = QueryKey("c", 0, "1")
    per_query = {
        key: {
            "moved": True,
            "l2": 0.1,
            "success": True,
            "track": {"proposed": 1.0, "candidates": 0.5, "lifted": 0.25},
        },
        QueryKey("c", 0, "2"): {
            "moved": True,
            "l2": 2.0,
            "success": False,
            "track": {"proposed": None, "candidates": 1.0, "lifted": None},
        },
        QueryKey("c", 0, "3"): {"moved": False, "l2": None, "success": False, "track": None},
    }
    moved = l2_summary(per_query, True)
    assert moved["track_proposed"] == 1.0  # only the query that kept its proposals
    assert moved["track_candidates"] == 0.75
    assert moved["track_lifted"] == 0.25
    unmoved = l2_summary(per_query, False)
    assert unmoved["track_candidates"] is None and unmoved["track_lifted"] is None
    assert unmoved["track_proposed"] is None


def test_rule_counts_tell_the_answers_of_each_decision_rule_apart():
    def query(moved: bool, rule: str, cls: str) -> dict:
        return {"moved": moved, "rule": rule, "class": cls}

    per_query = {
        QueryKey("c", 0, "1"): query(True, "crop_place", "wrong_object"),
        QueryKey("c", 0, "2"): query(True, "crop_cluster", "wrong_object"),
        QueryKey("c", 0, "3"): query(True, "recent", "ok"),
        QueryKey("c", 1, "1"): query(False, "crop_cluster", "ok"),
        QueryKey("c", 1, "2"): query(False, "crop_cluster", "off"),
        QueryKey("c", 1, "3"): query(False, NO_RULE, "not_found"),
    }
    counts = rule_counts(per_query)
    assert counts["moved"] == {
        "crop_cluster": {"queries": 1, "ok": 0},
        "crop_place": {"queries": 1, "ok": 0},
        "recent": {"queries": 1, "ok": 1},
        NO_RULE: {"queries": 0, "ok": 0},
    }
    assert counts["unmoved"]["crop_cluster"] == {"queries": 2, "ok": 1}
    assert counts["unmoved"][NO_RULE] == {"queries": 1, "ok": 0}
    assert counts["all"]["crop_cluster"] == {"queries": 3, "ok": 1}
    assert sum(c["queries"] for c in counts["all"].values()) == len(per_query)


def _object(object_id: int, *places: tuple[int, int, tuple[float, float, float]]) -> ObjectTruth:
    placements = tuple(Placement(a, b, np.array(c), 0.0, "table") for a, b, c in places)
    return ObjectTruth(
        object_id, f"object {object_id}", placements[0].centre, np.full(3, 0.1), 0.0,
        False, 0, "table", placements,
    )  # fmt: skip


def test_a_wrong_answer_is_told_by_the_kind_of_place_it_is_nearest():
    # object 1 rests at x = 0 (frames 0-49), at x = 2 (50-99, its response track: the
    # answer) and at x = 4 (100-199, where the visual crop shows it); object 2 stands at y = 3
    objects = [
        _object(
            1, (0, 50, (0.0, 0.0, 0.0)), (50, 100, (2.0, 0.0, 0.0)), (100, 200, (4.0, 0.0, 0.0))
        ),
        _object(2, (0, 200, (0.0, 3.0, 0.0))),
    ]
    answer = np.array([2.0, 0.0, 0.0])
    assert nearest_other_place(np.array([0.1, 0.0, 0.0]), answer, objects, 1) == (
        pytest.approx(0.1), "earlier_place",
    )  # fmt: skip
    assert nearest_other_place(np.array([3.9, 0.0, 0.0]), answer, objects, 1) == (
        pytest.approx(0.1), "later_place",
    )  # fmt: skip
    d, kind = nearest_other_place(np.array([0.0, 2.5, 0.0]), answer, objects, 1)
    assert kind == "other_object" and d == pytest.approx(0.5)
    # asked for object 2, every place of object 1 is another object's
    assert (
        nearest_other_place(np.array([3.9, 0.0, 0.0]), np.array([0.0, 3.0, 0.0]), objects, 2)[1]
        == "other_object"
    )
    assert nearest_other_place(answer, answer, [], 1) == (np.inf, None)
    per_query = {
        QueryKey("c", 0, "1"): {
            "moved": True,
            "class": "wrong_object",
            "wrong_place": "later_place",
        },
        QueryKey("c", 0, "2"): {"moved": True, "class": "ok", "wrong_place": None},
        QueryKey("c", 0, "3"): {
            "moved": False,
            "class": "wrong_object",
            "wrong_place": "other_object",
        },
    }
    counts = wrong_place_counts(per_query)
    assert counts["moved"] == {"earlier_place": 0, "later_place": 1, "other_object": 0}
    assert counts["all"] == {"earlier_place": 0, "later_place": 1, "other_object": 1}
