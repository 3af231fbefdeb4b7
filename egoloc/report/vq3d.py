"""The VQ3D inference report: ``report.md`` with its tables and plots, in the output folder.

It holds the metric table (when the answered file has ground truth), one row per clip (pose
coverage, registration residual, time per stage, failure), one row per query (selected
frames, whether it has a world point, its L2 error when known, why not), and for the first
queries of the run their score signal (:mod:`egoloc.retrieval.plot`) and a top-down map
(:func:`egoloc.report.figures.topdown_figure`) under ``report/``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from egoloc.pipeline import ClipResult, Dataset, PipelineConfig
from egoloc.report.figures import save_figure, topdown_figure
from egoloc.retrieval.plot import score_figure
from egoloc.retrieval.result import true_track
from egoloc.utils.io import atomic_write

MAX_PLOTS = 6


def _fmt(value: float | None, digits: int = 2) -> str:
    return "-" if value is None or not np.isfinite(value) else f"{value:.{digits}f}"


def write_report(
    out: str | Path,
    dataset: Dataset,
    results: Sequence[ClipResult],
    config: PipelineConfig,
    metrics_table: str | None = None,
    max_plots: int = MAX_PLOTS,
) -> Path:
    """Write ``out/report.md`` (and its figures under ``out/report/``).

    Args:
        out: the run's output folder.
        dataset: the answered dataset (for ground truth, where it has it).
        results: the clips' results.
        config: the settings that produced them.
        metrics_table: the evaluator's table, when the run has been scored.
        max_plots: how many queries get a score-signal plot and a top-down map.

    Returns:
        The path of ``report.md``.
    """
    out = Path(out)
    fig_dir = out / "report"
    truth = {q2.key: q3 for q3, q2 in dataset.links}
    lines = ["# VQ3D inference report", ""]
    loc = config.localization
    lines += [
        f"Retrieval strategy `{config.peaks.strategy}`, localisation `{loc.method}`, "
        f"aggregation `{loc.aggregation}`, depth `{loc.depth}`.",
        "",
    ]
    if metrics_table:
        lines += ["## Metrics", "", "```", metrics_table, "```", ""]
    lines += [
        "## Clips",
        "",
        "| clip | frames | posed | registered | residual (m) | poses (s) | retrieval (s) "
        "| failure |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        s = r.poses.summary() if r.poses is not None else {}
        lines.append(
            f"| {r.clip_uid[:8]} | {s.get('frames', '-')} | {_fmt(s.get('posed_fraction'))} | "
            f"{s.get('registered', False)} | {_fmt(s.get('sim3_residual'), 3)} | "
            f"{_fmt(r.timings.get('poses'), 1)} | {_fmt(r.timings.get('retrieval'), 1)} | "
            f"{r.failure or ''} |"
        )
    lines += [
        "",
        "## Queries",
        "",
        "| query | object | selected frames | views used | L2 (m) | reason |",
        "|---|---|---|---|---|---|",
    ]
    plots = 0
    figures: list[str] = []
    for r in results:
        for key, location in r.locations.items():
            q3 = truth.get(key)
            gt = q3.box1.center_scan if q3 is not None and q3.box1 is not None else None
            l2 = (
                float(np.linalg.norm(location.world - gt))
                if gt is not None and location.world is not None and location.units == "metres"
                else None
            )
            response = r.responses.get(key)
            selected = [s.frame for s in response.selected] if response is not None else []
            title = q3.object_title if q3 is not None and q3.object_title else ""
            label = f"{key.clip_uid[:8]} {key.annotation_index}/{key.qset_id}"
            lines.append(
                f"| {label} | {title} | {_summarise(selected)} | {len(location.frames)} | "
                f"{_fmt(l2)} | {location.reason or ''} |"
            )
            if plots < max_plots and response is not None:
                plots += 1
                _query_figures(fig_dir, key, response, location, r, gt, config, dataset, figures)
    if figures:
        lines += ["", "## Score signals and maps", ""] + figures
    path = out / "report.md"
    with atomic_write(path) as f:
        f.write("\n".join(lines) + "\n")
    return path


def _summarise(frames: Sequence[int]) -> str:
    if not frames:
        return "none"
    if len(frames) <= 4:
        return ", ".join(map(str, frames))
    return f"{frames[0]}..{frames[-1]} ({len(frames)})"


def _query_figures(fig_dir, key, response, location, result, gt, config, dataset, lines) -> None:
    """Add the score signal and the top-down map of one query to the report."""
    name = f"{key.clip_uid[:8]}_{key.annotation_index}_{key.qset_id}"
    q2 = dataset.vq2d.by_key.get(key)
    track = true_track(q2)[0] if q2 is not None else None
    images = [f"report/{name}_signal.png"]
    save_figure(score_figure(response, config.peaks, track), fig_dir / f"{name}_signal.png")
    poses = result.poses
    decision = result.decisions.get(key)
    if poses is not None and poses.posed.any():
        fig = topdown_figure(
            poses.T_world_cam[poses.posed],
            query_pose=location.query_pose,
            target=location.world,
            response_points=location.points if len(location.points) else None,
            truth=gt if location.units == "metres" else None,
            points=poses.points3d,
            clusters=np.array([h.centre for h in decision.hypotheses]) if decision else None,
            cluster_support=np.array([h.support for h in decision.hypotheses])
            if decision
            else None,
            up=np.array([0.0, 0.0, 1.0]) if poses.registered else None,
            units=location.units,
            title=f"query {key.annotation_index}/{key.qset_id}",
        )
        save_figure(fig, fig_dir / f"{name}_map.png")
        images.append(f"report/{name}_map.png")
    lines += [f"### {name}", ""] + [f"![{name}]({src})" for src in images] + [""]
