"""The VQ2D result: selection in frame numbers, the selection stage, JSON round trip, bad
files."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from egoloc.errors import InputError
from egoloc.retrieval.peaks import PeakConfig
from egoloc.retrieval.result import QueryResponse, SelectedFrame, VQ2DResult, select_responses


def test_select_reports_clip_frames_boxes_and_scores(two_sightings: QueryResponse) -> None:
    r = two_sightings
    last = r.select(PeakConfig(strategy="last_peak"))
    assert last.strategy == "last_peak"
    assert [s.frame for s in last.selected] == [105]
    assert last.selected[0] == SelectedFrame(105, (105.0, 106.0, 125.5, 135.25), pytest.approx(0.6))
    top = r.select(strategy="top_peak")
    assert [s.frame for s in top.selected] == [45]
    window = r.select(strategy="peak_window")
    assert [s.frame for s in window.selected] == list(range(40, 51)) + list(range(100, 111))
    assert r.selected == []  # the original is unchanged


def test_gt_track_maps_frame_numbers(two_sightings: QueryResponse) -> None:
    r = two_sightings
    oracle = r.select(strategy="gt_track", true_frames=np.array([131, 3, 60, 61, 125]))
    # 131 is after the query frame, 3 before the first searched frame
    assert [s.frame for s in oracle.selected] == [60, 61, 125]
    np.testing.assert_array_equal(r.track_indices(np.array([10, 129, 130])), [0, 119])


def test_gt_track_boxes_selects_the_true_boxes(two_sightings: QueryResponse) -> None:
    r = two_sightings
    boxes = r.boxes.copy()
    boxes[r.frames == 61] = np.nan  # no proposal there: the true box still counts
    r = QueryResponse(r.clip_uid, 2, "3", 130, r.frames, r.scores, boxes)
    frames = np.array([131, 3, 60, 61, 125])
    true = np.array([[0, 0, 1, 1], [1, 1, 2, 2], [60, 60, 70, 70], [61, 62, 71, 72], [5, 6, 7, 8]])
    oracle = r.select(strategy="gt_track_boxes", true_frames=frames, true_boxes=true)
    assert oracle.strategy == "gt_track_boxes"
    assert oracle.selected == [
        SelectedFrame(60, (60.0, 60.0, 70.0, 70.0), pytest.approx(0.02)),
        SelectedFrame(61, (61.0, 62.0, 71.0, 72.0), pytest.approx(0.02)),
        SelectedFrame(125, (5.0, 6.0, 7.0, 8.0), pytest.approx(0.02)),
    ]
    # the model's boxes for the same frames, without the frame that has none
    assert [s.frame for s in r.select(strategy="gt_track", true_frames=frames).selected] == [
        60, 125,
    ]  # fmt: skip
    with pytest.raises(InputError, match="true_boxes"):
        r.select(strategy="gt_track_boxes", true_frames=frames, true_boxes=true[:2])
    with pytest.raises(InputError, match="true_boxes"):
        r.select(strategy="gt_track_boxes", true_frames=frames)


def test_select_responses_gives_each_query_its_true_track(two_sightings: QueryResponse) -> None:
    from egoloc.data.ego4d.records import FrameBox, QueryKey
    from egoloc.data.ego4d.vq2d import VQ2DQuery

    track = tuple(FrameBox(f, f, f, f + 10, f + 10, 320, 240) for f in (60, 61, 125))
    crop = FrameBox(129, 0, 0, 10, 10, 320, 240)
    query = VQ2DQuery(QueryKey("clip-a", 2, "3"), "video-a", 130, crop, track)
    (oracle,) = select_responses([two_sightings], [query], PeakConfig(strategy="gt_track_boxes"))
    assert [s.frame for s in oracle.selected] == [60, 61, 125]
    assert oracle.selected[0].box == (60.0, 60.0, 70.0, 70.0)
    untracked = dataclasses.replace(query, response_track=())
    (last,) = select_responses([two_sightings], [untracked], PeakConfig(strategy="last_peak"))
    assert [s.frame for s in last.selected] == [105]
    with pytest.raises(InputError, match="response track"):  # an oracle needs the track
        select_responses([two_sightings], [untracked], PeakConfig(strategy="gt_track_boxes"))
    with pytest.raises(ValueError):  # one signal per query
        select_responses([two_sightings], [query, query], PeakConfig())


def test_frames_without_proposals_are_never_selected(two_sightings: QueryResponse) -> None:
    r = two_sightings
    boxes = r.boxes.copy()
    boxes[(r.frames >= 100) & (r.frames <= 102)] = np.nan
    r = QueryResponse(r.clip_uid, 2, "3", 130, r.frames, r.scores, boxes)
    window = r.select(strategy="peak_window")
    assert [s.frame for s in window.selected] == list(range(40, 51)) + list(range(103, 111))


def test_json_round_trip(two_sightings: QueryResponse, tmp_path: Path) -> None:
    r = two_sightings.select(strategy="peak_window")
    boxes = r.boxes.copy()
    boxes[5] = np.nan
    r = QueryResponse(
        r.clip_uid, 2, "3", 130, r.frames, r.scores, boxes, r.selected, r.strategy, None,
        place=(1.0, -2.5, 0.25),
    )  # fmt: skip
    empty = QueryResponse("clip-b", 0, "1", 0, [], [], np.zeros((0, 4)), note="query frame 0")
    result = VQ2DResult([r, empty], {"peaks": {"strategy": "peak_window"}})
    path = result.save(tmp_path / "out" / "vq2d.json")
    raw = json.loads(path.read_text())
    assert raw["format"] == "egoloc-vq2d-result" and raw["version"] == 1
    assert raw["queries"][0]["boxes"][5] is None
    back = VQ2DResult.load(path)
    assert back.settings == {"peaks": {"strategy": "peak_window"}}
    a, b = back.queries
    np.testing.assert_array_equal(a.frames, r.frames)
    np.testing.assert_allclose(a.scores, r.scores, atol=1e-6)
    np.testing.assert_allclose(a.boxes, r.boxes, atol=0.01)
    assert np.isnan(a.boxes[5]).all()
    assert [s.frame for s in a.selected] == [s.frame for s in r.selected]
    np.testing.assert_allclose([s.box for s in a.selected], [s.box for s in r.selected], atol=0.01)
    np.testing.assert_allclose([s.score for s in a.selected], [s.score for s in r.selected], 1e-6)
    assert (a.strategy, a.note, a.query_id) == ("peak_window", None, "clip-a/2/3")
    assert a.place == (1.0, -2.5, 0.25) and b.place is None
    assert b.frames.size == 0 and b.boxes.shape == (0, 4) and b.note == "query frame 0"


def test_bad_responses_are_refused(two_sightings: QueryResponse) -> None:
    r = two_sightings
    with pytest.raises(InputError, match="before the query frame 100"):
        QueryResponse("c", 0, "1", 100, r.frames, r.scores, r.boxes)
    with pytest.raises(InputError, match="one score and one box per frame"):
        QueryResponse("c", 0, "1", 200, r.frames, r.scores[:-1], r.boxes)
    with pytest.raises(InputError, match="ascending"):
        QueryResponse("c", 0, "1", 200, r.frames[::-1], r.scores, r.boxes)
    with pytest.raises(InputError, match=r"in \[0, 1\]"):
        QueryResponse("c", 0, "1", 200, r.frames, r.scores + 1, r.boxes)
    with pytest.raises(InputError, match="place: expected three finite numbers"):
        QueryResponse("c", 0, "1", 200, r.frames, r.scores, r.boxes, place=(1.0, np.nan, 0.0))


def test_bad_files_name_the_field(two_sightings: QueryResponse, tmp_path: Path) -> None:
    good = VQ2DResult([two_sightings.select()]).save(tmp_path / "good.json")
    data = json.loads(good.read_text())

    def write(mutate) -> Path:
        d = json.loads(json.dumps(data))
        mutate(d)
        p = tmp_path / "bad.json"
        p.write_text(json.dumps(d))
        return p

    with pytest.raises(InputError, match="bad.json: format"):
        VQ2DResult.load(write(lambda d: d.update(format="other")))
    with pytest.raises(InputError, match=r"queries\[0\]\.scores: expected a list of numbers"):
        VQ2DResult.load(write(lambda d: d["queries"][0].update(scores="high")))
    with pytest.raises(InputError, match=r"queries\[0\]\.boxes\[3\]"):
        VQ2DResult.load(write(lambda d: d["queries"][0]["boxes"].__setitem__(3, [1, 2])))
    with pytest.raises(InputError, match=r"queries\[0\]\.selected\[0\]\.frame"):
        VQ2DResult.load(write(lambda d: d["queries"][0]["selected"][0].pop("frame")))
    with pytest.raises(InputError, match=r"queries\[0\]\.place: expected \[x, y, z\]"):
        VQ2DResult.load(write(lambda d: d["queries"][0].update(place=[1, 2])))
    with pytest.raises(InputError, match=r"queries\[0\]\.frames: expected frames before"):
        VQ2DResult.load(write(lambda d: d["queries"][0].update(query_frame=5)))
