"""The score-signal plot shows the signal, its peaks, the selection and the true track."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from egoloc.retrieval.plot import save_score_plot, score_figure
from egoloc.retrieval.result import QueryResponse


def artists(fig, label: str) -> list:
    ax = fig.axes[0]
    return [a for a in [*ax.lines, *ax.patches, *ax.collections] if a.get_label() == label]


def test_figure_holds_signal_peaks_selection_and_track(two_sightings: QueryResponse) -> None:
    r = two_sightings.select(strategy="all_peaks")
    track = np.array([100, 101, 102, 103, 107, 108])
    fig = score_figure(r, true_frames=track)
    (peaks,) = artists(fig, "peaks")
    np.testing.assert_array_equal(peaks.get_xdata(), [45, 105])
    (selected,) = artists(fig, "selected")
    np.testing.assert_array_equal(selected.get_xdata(), [45, 105])
    (raw,) = artists(fig, "score")
    np.testing.assert_array_equal(raw.get_xdata(), r.frames)
    (query,) = artists(fig, "query frame")
    assert list(query.get_xdata()) == [130, 130]
    spans = [a for a in fig.axes[0].patches if a.get_facecolor()[:3] != (1.0, 1.0, 1.0)]
    xs = sorted(round(p.get_x() + 0.5) for p in spans)
    assert xs == [100, 107]  # two runs of the track: 100..103 and 107..108
    assert "clip-a/2/3 (all_peaks)" in fig.axes[0].get_title()


def test_saved_png(two_sightings: QueryResponse, tmp_path: Path) -> None:
    out = save_score_plot(two_sightings.select(), tmp_path / "plots" / "q.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert list(out.parent.iterdir()) == [out]  # no temporary left behind


def test_empty_signal_still_plots(tmp_path: Path) -> None:
    empty = QueryResponse("c", 0, "1", 0, [], [], np.zeros((0, 4)), note="query frame 0")
    fig = score_figure(empty)
    assert "query frame 0" in fig.axes[0].texts[0].get_text()
    assert save_score_plot(empty, tmp_path / "e.png").stat().st_size > 0
