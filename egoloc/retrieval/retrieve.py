"""``egoloc retrieve``: VQ2D retrieval over a dataset, written as one VQ2D result.

Each clip's queries are scored in one pass (:func:`egoloc.retrieval.scoring.score_clip`,
cached and resumable in the work folder), their response frames are selected with the peak
settings (:mod:`egoloc.retrieval.peaks`), and every query goes into one VQ2D result JSON
(:mod:`egoloc.retrieval.result`), with a score plot per query when asked. Selection is cheap:
re-running with another strategy reuses the cached scores.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from tqdm.auto import tqdm

from egoloc.data.ego4d.records import QueryKey
from egoloc.data.ego4d.vq2d import load_vq2d
from egoloc.data.manifest import Manifest
from egoloc.errors import InputError
from egoloc.retrieval.peaks import ORACLES, STRATEGIES, PeakConfig
from egoloc.retrieval.plot import save_score_plot
from egoloc.retrieval.result import QueryResponse, VQ2DResult, select_responses, true_track
from egoloc.retrieval.scoring import ScoringConfig, model_identity, score_clip

if TYPE_CHECKING:  # importing it would pull in Lightning
    from egoloc.models.module import RetrievalModel


def retrieve_dataset(
    manifest: Manifest,
    model: RetrievalModel,
    work_dir: str | os.PathLike[str],
    peaks: PeakConfig | None = None,
    scoring: ScoringConfig | None = None,
    *,
    clips: Sequence[str] | None = None,
    plots_dir: str | os.PathLike[str] | None = None,
) -> VQ2DResult:
    """Score and select every valid query of a dataset (or of some of its clips).

    Args:
        manifest: the dataset (its VQ2D file and frames).
        model: the retrieval model.
        work_dir: the work folder (one sub-folder per clip holds its score cache).
        peaks: peak and selection settings (the paper's, ``last_peak``, by default).
        scoring: batching and workers.
        clips: only these clips (default: every clip with a valid query).
        plots_dir: write ``<clip_uid>_<annotation>_<qset>.png`` score plots there.

    Returns:
        The VQ2D result, queries in the VQ2D file's order.

    Raises:
        InputError: an unknown clip, or an oracle strategy (``gt_track``...) for a query
            without a response track.
    """
    peaks = peaks or PeakConfig()
    scoring = scoring or ScoringConfig()
    vq2d = load_vq2d(manifest.vq2d)
    wanted = list(dict.fromkeys(q.key.clip_uid for q in vq2d.queries))
    if clips is not None:
        unknown = sorted(set(clips) - set(wanted))
        if unknown:
            raise InputError(manifest.vq2d, "clips", "clips with valid queries", unknown)
        wanted = [c for c in wanted if c in set(clips)]
    if peaks.strategy in ORACLES:
        for q in vq2d.queries:
            if q.key.clip_uid in wanted and not q.response_track:
                raise InputError(
                    manifest.vq2d, str(q.key), f"a response track (strategy {peaks.strategy})", None
                )
    model_id = model_identity(model)
    by_key: dict[QueryKey, QueryResponse] = {}
    for clip in tqdm(wanted, desc="retrieve", unit="clip"):
        clip_queries = vq2d.by_clip(clip)
        responses = score_clip(
            model,
            manifest.frames,
            clip,
            clip_queries,
            scoring,
            cache_dir=work_dir,
            model_id=model_id,
        )
        selected = select_responses(responses, clip_queries, peaks)
        for q, chosen in zip(clip_queries, selected, strict=True):
            by_key[q.key] = chosen
            if plots_dir is not None:
                name = f"{q.key.clip_uid}_{q.key.annotation_index}_{q.key.qset_id}.png"
                save_score_plot(chosen, Path(plots_dir) / name, peaks, true_frames=true_track(q)[0])
    ordered = [by_key[q.key] for q in vq2d.queries if q.key in by_key]
    settings = {
        "dataset": str(manifest.root),
        "model": model_id,
        "peaks": dataclasses.asdict(peaks),
    }
    return VQ2DResult(ordered, settings)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``egoloc retrieve``."""
    d = PeakConfig()
    parser.add_argument("--dataset", required=True, help="dataset folder (or its manifest.json)")
    parser.add_argument("--checkpoint", help="retrieval model (default: the shipped one)")
    parser.add_argument("--work", required=True, help="work folder (per-clip score caches)")
    parser.add_argument("--out", required=True, help="the VQ2D result JSON to write")
    parser.add_argument("--strategy", choices=STRATEGIES, default=d.strategy)
    parser.add_argument(
        "--score-threshold",
        type=float,
        default=d.score_threshold,
        help="drop peaks whose smoothed score is below it",
    )
    parser.add_argument(
        "--window-ratio",
        type=float,
        default=d.window_ratio,
        help="peak_window: keep frames scoring >= this x the peak",
    )
    parser.add_argument("--clips", nargs="+", help="only these clip uids")
    parser.add_argument("--plots", help="folder for one score plot per query")
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cuda")
    parser.add_argument("--batch-size", type=int, default=ScoringConfig.batch_size)
    parser.add_argument(
        "--num-workers", type=int, default=ScoringConfig.num_workers, help="frame-reading processes"
    )


def run(args: argparse.Namespace) -> int:
    """Run retrieval and print a one-line summary per strategy outcome."""
    from egoloc.models.module import DEFAULT_CHECKPOINT, load_retrieval_model

    peaks = PeakConfig(
        strategy=args.strategy,
        score_threshold=args.score_threshold,
        window_ratio=args.window_ratio,
    )
    scoring = ScoringConfig(batch_size=args.batch_size, num_workers=args.num_workers)
    model = load_retrieval_model(args.checkpoint or DEFAULT_CHECKPOINT, device=args.device)
    result = retrieve_dataset(
        Manifest.load(args.dataset),
        model,
        args.work,
        peaks,
        scoring,
        clips=args.clips,
        plots_dir=args.plots,
    )
    out = result.save(args.out)
    answered = sum(bool(q.selected) for q in result.queries)
    print(
        f"{out}: {len(result.queries)} queries, {answered} with response frames ({args.strategy})"
    )
    return 0
