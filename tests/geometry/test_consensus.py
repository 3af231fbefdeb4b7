"""Clip-level consensus on small hand-built candidate sets."""

import numpy as np
import pytest

from egoloc.errors import InputError
from egoloc.geometry.consensus import (
    ConsensusConfig,
    choice_support,
    choose_hypothesis,
    find_hypotheses,
    last_run,
)


def _cloud(centre, n, frames, score, rng, spread=0.03):
    pts = np.asarray(centre, float) + rng.normal(0, spread, (n, 3))
    return pts, np.full(n, score), np.asarray(frames)


def test_supported_cluster_beats_single_high_scoring_outlier():
    rng = np.random.default_rng(0)
    a = _cloud([1.0, 2.0, 0.5], 6, [10, 11, 12, 13, 14, 15], 0.5, rng)
    outlier = (np.array([[4.0, 0.0, 1.0]]), np.array([0.98]), np.array([16]))
    pts, sc, fr = (np.concatenate(x) for x in zip(a, outlier, strict=True))
    conf = ConsensusConfig(min_frames=2)
    hyps = find_hypotheses(pts, sc, fr, conf)
    assert len(hyps) == 2
    assert hyps[0].support == pytest.approx(3.0)
    assert np.linalg.norm(hyps[0].centre - [1.0, 2.0, 0.5]) < 0.05
    chosen = choose_hypothesis(hyps, conf)
    assert chosen is hyps[0]
    # the outlier is the most recent sighting, but one frame is no support
    assert hyps[1].frames.tolist() == [16]


def test_one_frame_counts_once_however_many_of_its_boxes_land_there():
    pts = np.array([[0, 0, 1.0], [0.01, 0, 1.0], [0.02, 0, 1.0], [3, 3, 1.0], [3.01, 3, 1.0]])
    sc = np.array([0.6, 0.5, 0.4, 0.5, 0.5])
    fr = np.array([5, 5, 5, 6, 7])
    hyps = find_hypotheses(pts, sc, fr, ConsensusConfig(min_frames=1))
    by_x = sorted(hyps, key=lambda h: h.centre[0])
    assert by_x[0].frames.tolist() == [5]
    assert by_x[0].support == pytest.approx(0.6)  # the frame's best box, not 1.5
    assert by_x[1].support == pytest.approx(1.0)
    assert hyps[0] is by_x[1]


def test_most_recent_well_supported_place_wins():
    rng = np.random.default_rng(1)
    old = _cloud([0, 0, 1], 8, range(0, 8), 0.6, rng)  # where it stood first
    new = _cloud([2, 1, 1], 5, range(40, 45), 0.6, rng)  # where it was put down later
    pts, sc, fr = (np.concatenate(x) for x in zip(old, new, strict=True))
    hyps = find_hypotheses(pts, sc, fr, ConsensusConfig(), frame_range=(0, 50))
    assert hyps[0].frames.size == 8  # the older place has more support
    chosen = choose_hypothesis(hyps, ConsensusConfig(recency=0.5))
    assert np.linalg.norm(chosen.centre - [2, 1, 1]) < 0.05
    assert chosen.span == pytest.approx(4 / 50)
    # with recency 1 only the best-supported counts: summed over all frames, the older place;
    # by the best two frames (0.6 + 0.6 each) they tie, and the more recent wins
    chosen = choose_hypothesis(hyps, ConsensusConfig(recency=1.0, support_views=0))
    assert np.linalg.norm(chosen.centre - [0, 0, 1]) < 0.05
    chosen = choose_hypothesis(hyps, ConsensusConfig(recency=1.0, support_views=2))
    assert np.linalg.norm(chosen.centre - [2, 1, 1]) < 0.05


def test_the_choice_support_sums_the_best_few_frames():
    hyp = find_hypotheses(np.zeros((4, 3)), [0.2, 0.7, 0.4, 0.1], [1, 2, 3, 4], ConsensusConfig())[
        0
    ]
    assert hyp.support == pytest.approx(1.4)
    assert choice_support(hyp, ConsensusConfig(support_views=0)) == pytest.approx(1.4)
    assert choice_support(hyp, ConsensusConfig(support_views=2)) == pytest.approx(1.1)
    assert choice_support(hyp, ConsensusConfig(support_views=9)) == pytest.approx(1.4)


def test_uncertain_points_join_a_wider_kernel():
    pts = np.array([[0, 0, 0.0], [0.6, 0, 0.0]])
    sc = np.array([0.5, 0.5])
    fr = np.array([1, 2])
    narrow = find_hypotheses(pts, sc, fr, ConsensusConfig(bandwidth=0.1, min_frames=1))
    wide = find_hypotheses(pts, sc, fr, ConsensusConfig(bandwidth=0.1), sigmas=[0.5, 0.5])
    assert len(narrow) == 2
    assert len(wide) == 1 and wide[0].frames.tolist() == [1, 2]
    assert wide[0].centre == pytest.approx([0.3, 0, 0], abs=1e-3)


def test_no_points_and_no_eligible_hypothesis():
    assert find_hypotheses(np.zeros((0, 3)), [], [], ConsensusConfig()) == []
    hyps = find_hypotheses([[0, 0, 1]], [0.9], [3], ConsensusConfig())
    assert choose_hypothesis(hyps, ConsensusConfig(min_frames=2)) is None


def test_last_run():
    assert last_run([1, 2, 3, 20, 21, 23], max_gap=1).tolist() == [20, 21, 23]
    assert last_run([1, 2, 3, 20, 21, 24], max_gap=1).tolist() == [24]
    assert last_run([5, 1, 3], max_gap=5).tolist() == [1, 3, 5]
    assert last_run([], max_gap=2).size == 0


def test_bad_input():
    with pytest.raises(ValueError, match="one score"):
        find_hypotheses([[0, 0, 0]], [0.5, 0.5], [1], ConsensusConfig())
    with pytest.raises(ValueError, match="finite"):
        find_hypotheses([[np.nan, 0, 0]], [0.5], [1], ConsensusConfig())
    with pytest.raises(InputError, match="bandwidth"):
        ConsensusConfig(bandwidth=0)
    with pytest.raises(InputError, match="recency"):
        ConsensusConfig(recency=0)
    with pytest.raises(InputError, match="presence: expected colour or classifier"):
        ConsensusConfig(presence="head")  # type: ignore[arg-type]
    with pytest.raises(InputError, match="presence_seen: expected a number in"):
        ConsensusConfig(presence_seen=1.5)
