"""Peak finding and response-frame selection on hand-made score signals."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from egoloc.errors import InputError
from egoloc.retrieval.peaks import (
    STRATEGIES,
    PeakConfig,
    find_signal_peaks,
    select_frames,
    smooth_signal,
)


def boxes(n: int, *runs: tuple[int, int, float]) -> np.ndarray:
    """A signal of ``n`` zeros with ``value`` on each ``[start, stop)`` run."""
    s = np.zeros(n)
    for start, stop, value in runs:
        s[start:stop] = value
    return s


def test_defaults_are_the_papers() -> None:
    c = PeakConfig()
    assert (c.median_kernel, c.distance, c.width, c.prominence, c.wlen, c.rel_height) == (
        5,
        25,
        3.0,
        0.2,
        50,
        0.5,
    )
    assert c.strategy == "last_peak"


def test_median_filter_known_answers() -> None:
    np.testing.assert_array_equal(smooth_signal(np.array([0, 0, 1, 0, 0.0]), 5), np.zeros(5))
    np.testing.assert_array_equal(smooth_signal(np.array([1, 1, 0, 1, 1.0]), 5), np.ones(5))
    # edges repeat the end value: a run at the end keeps its height there
    np.testing.assert_array_equal(
        smooth_signal(np.array([0, 0, 0, 1, 1.0]), 5), np.array([0, 0, 0, 1, 1.0])
    )
    np.testing.assert_array_equal(smooth_signal(np.array([3, 1, 2.0]), 1), [3, 1, 2])


def test_two_sightings_each_strategy() -> None:
    # an early strong sighting (plateau 30..40, shoulder 41..50) and a later weaker one
    s = boxes(200, (30, 41, 0.9), (41, 51, 0.6), (51, 56, 0.3), (140, 151, 0.6))
    peaks = find_signal_peaks(s).peaks
    np.testing.assert_array_equal(peaks, [35, 145])  # middles of the two plateaus
    np.testing.assert_array_equal(select_frames(s, "last_peak"), [145])
    np.testing.assert_array_equal(select_frames(s, "top_peak"), [35])
    np.testing.assert_array_equal(select_frames(s, "all_peaks"), [35, 145])
    # window: >= 0.45 around the first (its 0.6 shoulder, not the 0.3 tail), >= 0.3 the second
    window = select_frames(s, "peak_window")
    np.testing.assert_array_equal(window, np.r_[30:51, 140:151])
    narrow = select_frames(s, "peak_window", PeakConfig(window_ratio=0.9))
    np.testing.assert_array_equal(narrow, np.r_[30:41, 140:151])
    # the threshold drops the weak sighting
    strong = PeakConfig(score_threshold=0.7)
    np.testing.assert_array_equal(select_frames(s, "all_peaks", strong), [35])
    assert select_frames(s, "last_peak", strong).tolist() == [35]


def test_strategy_defaults_to_config() -> None:
    s = boxes(200, (30, 41, 0.9), (140, 151, 0.6))
    assert select_frames(s).tolist() == [145]
    assert select_frames(s, config=PeakConfig(strategy="top_peak")).tolist() == [35]


def test_distance_merges_close_peaks() -> None:
    s = boxes(120, (50, 56, 0.8), (66, 72, 0.6))  # plateau middles 52 and 68: 16 apart
    assert select_frames(s, "all_peaks").tolist() == [52]
    assert select_frames(s, "all_peaks", PeakConfig(distance=10)).tolist() == [52, 68]


def test_prominence_and_fallback() -> None:
    s = boxes(150, (20, 31, 0.15), (100, 111, 0.8))
    assert select_frames(s, "all_peaks").tolist() == [105]  # 0.15 is not prominent enough
    weak = boxes(150, (20, 31, 0.15))
    # nothing passes: the maximum stands in, unless disabled
    assert select_frames(weak, "last_peak").tolist() == [30]  # the latest sample of the max
    off = PeakConfig(fallback_to_max=False)
    assert select_frames(weak, "last_peak", off).size == 0
    assert select_frames(np.zeros(80), "last_peak").size == 0  # nothing ever scored


def test_width_filter() -> None:
    spike = boxes(100, (50, 51, 1.0))
    raw = PeakConfig(median_kernel=1, fallback_to_max=False)
    assert select_frames(spike, "all_peaks", raw).size == 0  # 1 sample wide < 3
    assert select_frames(spike, "all_peaks", dataclasses.replace(raw, width=1)).tolist() == [50]
    # the median filter removes a one-frame blip entirely
    assert find_signal_peaks(spike).smoothed.max() == 0


def test_dropout_inside_a_sighting_is_smoothed_over() -> None:
    s = boxes(100, (40, 61, 0.8))
    s[50] = 0.0
    raw = PeakConfig(median_kernel=1, distance=1)
    assert len(select_frames(s, "all_peaks", raw)) == 2
    assert select_frames(s, "all_peaks", PeakConfig(distance=1)).tolist() == [50]


def test_sighting_running_into_the_query_frame_is_a_peak() -> None:
    s = boxes(100, (90, 100, 0.9))
    assert select_frames(s, "last_peak", PeakConfig(fallback_to_max=False)).tolist() == [94]
    s = boxes(100, (0, 10, 0.9))
    assert select_frames(s, "last_peak", PeakConfig(fallback_to_max=False)).tolist() == [4]


def test_top_peak_ties_go_to_the_latest() -> None:
    s = boxes(200, (30, 41, 0.7), (140, 151, 0.7))
    assert select_frames(s, "top_peak").tolist() == [145]


def test_gt_track_oracle() -> None:
    s = np.zeros(50)
    np.testing.assert_array_equal(
        select_frames(s, "gt_track", true_track=np.array([12, 10, 11, 60, -1])), [10, 11, 12]
    )
    with pytest.raises(InputError, match="ground-truth response track"):
        select_frames(s, "gt_track")
    # the boxes oracle selects the same frames (its boxes come from the response)
    np.testing.assert_array_equal(
        select_frames(s, "gt_track_boxes", true_track=np.array([12, 10, 11])), [10, 11, 12]
    )
    with pytest.raises(InputError, match="response track for 'gt_track_boxes'"):
        select_frames(s, "gt_track_boxes")


def test_empty_signal_selects_nothing() -> None:
    for strategy in STRATEGIES:
        assert select_frames(np.zeros(0), strategy, true_track=np.zeros(0)).size == 0


@pytest.mark.parametrize(
    "bad",
    [
        {"median_kernel": 4},
        {"distance": 0},
        {"rel_height": 0},
        {"strategy": "first_peak"},
        {"window_ratio": 1.5},
        {"wlen": 2},
    ],
)
def test_bad_config(bad: dict) -> None:
    field = next(iter(bad))
    with pytest.raises(InputError, match=f"peak config: {field}"):
        PeakConfig(**bad)


def test_bad_signal() -> None:
    with pytest.raises(InputError, match="1-D"):
        select_frames(np.zeros((3, 4)), "last_peak")
    with pytest.raises(InputError, match="finite"):
        select_frames(np.array([0.1, np.nan, 0.2]), "last_peak")
    with pytest.raises(InputError, match="strategy"):
        select_frames(np.zeros(5), "best")
