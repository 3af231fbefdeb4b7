"""A plot of one query's score signal: raw and smoothed scores, peaks, selected frames, the query
frame and, where known, the true response track. Drawn with matplotlib's Agg canvas (no display,
no pyplot state), so it works in workers and on headless machines."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from egoloc.retrieval.peaks import PeakConfig, find_signal_peaks
from egoloc.retrieval.result import QueryResponse
from egoloc.utils.io import atomic_path


def _runs(frames: np.ndarray) -> list[tuple[int, int]]:
    """Consecutive runs of sorted frame numbers as inclusive ``(first, last)`` pairs."""
    if frames.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(frames) > 1)
    starts = np.r_[frames[0], frames[breaks + 1]]
    ends = np.r_[frames[breaks], frames[-1]]
    return [(int(a), int(b)) for a, b in zip(starts, ends, strict=True)]


def score_figure(
    response: QueryResponse,
    config: PeakConfig | None = None,
    true_frames: np.ndarray | None = None,
    title: str | None = None,
) -> Figure:
    """The figure of one query's score signal.

    Artists carry labels: ``"score"`` (raw), ``"smoothed"``, ``"peaks"``, ``"selected"``,
    ``"query frame"`` and ``"true track"`` (one shaded span per run of the track).

    Args:
        response: the query's signal (and selection, if made).
        config: the peak settings used to smooth and find peaks (the paper's by default).
        true_frames: ``(T,)`` clip frames of the true response track, if known.
        title: the plot title (default: the query id and strategy).
    """
    config = config or PeakConfig()
    fig = Figure(figsize=(11, 3.2), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    frames = response.frames
    if true_frames is not None:
        track = np.unique(np.asarray(true_frames, dtype=np.int64))
        for i, (a, b) in enumerate(_runs(track)):
            ax.axvspan(
                a - 0.5,
                b + 0.5,
                color="tab:green",
                alpha=0.25,
                label="true track" if i == 0 else None,
            )
    if frames.size:
        found = find_signal_peaks(response.scores, config)
        ax.plot(frames, response.scores, color="0.6", lw=0.8, label="score")
        ax.plot(frames, found.smoothed, color="tab:blue", lw=1.4, label="smoothed")
        ax.plot(
            frames[found.peaks],
            found.smoothed[found.peaks],
            "v",
            color="tab:red",
            ms=8,
            label="peaks",
        )
    else:
        ax.text(
            0.5,
            0.5,
            f"no signal: {response.note or 'nothing searched'}",
            transform=ax.transAxes,
            ha="center",
            va="center",
        )
    if response.selected:
        ax.plot(
            [s.frame for s in response.selected],
            [s.score for s in response.selected],
            ".",
            color="tab:orange",
            ms=6,
            label="selected",
        )
    ax.axvline(response.query_frame, color="k", ls="--", lw=1, label="query frame")
    ax.set_xlim(-1, response.query_frame + 1)
    ax.set_ylim(0, 1.05)
    ax.set_xlabel("clip frame")
    ax.set_ylabel("top-1 score")
    strategy = f" ({response.strategy})" if response.strategy else ""
    ax.set_title(title or f"{response.query_id}{strategy}")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)  # outside the data
    fig.tight_layout()
    return fig


def save_score_plot(
    response: QueryResponse,
    path: str | os.PathLike[str],
    config: PeakConfig | None = None,
    true_frames: np.ndarray | None = None,
    title: str | None = None,
) -> Path:
    """Draw :func:`score_figure` and write it atomically (format from the suffix, e.g. .png).

    Returns:
        ``path``.
    """
    path = Path(path)
    fig = score_figure(response, config, true_frames, title)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=path.suffix.lstrip(".") or "png")
    return path
