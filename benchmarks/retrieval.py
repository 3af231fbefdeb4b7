"""Benchmark of VQ2D retrieval on the synthetic world (a benchmark, not a test).

On a synthetic world made from ``--seed`` (not one of ``SHIPPED_MODEL_SEEDS``, the worlds the
shipped model was trained and validated on), with the shipped retrieval model (or
``--checkpoint``), it reports:

- ``selected_precision``: per selection strategy, the fraction of selected response frames whose
  box holds the query's object (IoU >= 0.5 with the object's true box in that frame), over every
  query; also how many frames and queries each strategy selected. ``default`` is the pipeline's
  own selection, the clip-level decision (:mod:`egoloc.stages.consensus`) on the clip's poses
  (posed and registered as the pipeline does, cached in the work folder); ``fused_boxes`` is
  the same decision with each frame's boxes on the chosen place fused (``fuse_iou`` 0.3); the
  others are the per-frame strategies of :mod:`egoloc.retrieval.peaks` with their default
  settings;
- speed, measured in one run on one machine over the first ``--speed-frames`` frames of one
  clip: ``floor_s_per_frame`` (the bare detector forward on frames already in memory, the
  floor), ``one_query_s_per_frame`` (:func:`score_clip` with one query: frame reading, crop,
  detector, head, top-1) and ``four_queries_s_per_frame`` (four queries of that clip in one
  pass); each the best wall-clock time of ``--repeats`` interleaved rounds, with the CPU time of
  the process beside it (``cpu_s_per_frame``).

Usage::

    python benchmarks/retrieval.py --seed 11 --json retrieval.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torchvision.ops import box_iou
from tqdm.auto import tqdm

from egoloc.cli import setup_logging
from egoloc.data.ego4d.vq2d import VQ2DQuery, load_vq2d
from egoloc.data.images import image_to_tensor
from egoloc.data.synthetic.cli import add_world_arguments, world_settings
from egoloc.data.synthetic.export import generate_world
from egoloc.data.synthetic.settings import WorldSettings
from egoloc.data.synthetic.truth import load_clip_truth, query_object
from egoloc.geometry.sfm.record import ClipPoses
from egoloc.models.module import DEFAULT_CHECKPOINT, SHIPPED_MODEL_SEEDS, RetrievalModel
from egoloc.pipeline import Dataset, PipelineConfig, clip_poses, decide_query
from egoloc.retrieval.peaks import STRATEGIES, PeakConfig
from egoloc.retrieval.result import QueryResponse, select_responses
from egoloc.retrieval.scoring import ScoringConfig, model_identity, score_clip
from egoloc.stages.models import Models, load_models
from egoloc.utils.io import write_json

log = logging.getLogger("egoloc.benchmarks.retrieval")
IOU = 0.5


WORLD = WorldSettings(scenes=3, clips_per_scene=1, frames=150, queries_per_clip=6)
"""The default world: three rooms of one 150-frame clip, 6 queries a clip (at least 4 are needed
for the speed run), with the reference renderings that register the poses in metres (the
clip-level decision's distances)."""
MEASURED = tuple(s for s in STRATEGIES if s != "gt_track_boxes")
"""The strategies whose selection precision is measured (the boxes oracle selects the true
boxes: 1 by construction)."""


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, required=True, help="seed of the synthetic world")
    p.add_argument("--json", type=Path, required=True, help="where to write the figures")
    p.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT), help="retrieval model")
    p.add_argument("--work", type=Path, help="folder for the world (default: a temporary one)")
    add_world_arguments(p, WORLD)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--num-workers", type=int, default=0, help="frame-reading processes")
    p.add_argument("--repeats", type=int, default=6, help="speed rounds; the best is kept")
    p.add_argument("--speed-frames", type=int, default=32, help="frames searched per speed run")
    return p.parse_args(argv)


DECISIONS = {
    "default": PipelineConfig(),
    "fused_boxes": dataclasses.replace(
        PipelineConfig(), consensus=dataclasses.replace(PipelineConfig().consensus, fuse_iou=0.3)
    ),
}
"""The clip-level decisions measured: the pipeline's default, and the same with each response
frame's boxes on the chosen place fused."""


def _decided(
    dataset: Dataset,
    clip: str,
    queries: list[VQ2DQuery],
    responses: list[QueryResponse],
    poses: ClipPoses,
    models: Models,
    config: PipelineConfig,
) -> list[QueryResponse]:
    """A clip-level decision's selection of a clip's queries."""
    return [
        decide_query(dataset, clip, q, r, poses, models, config).response
        for q, r in zip(queries, responses, strict=True)
    ]


def selection_figures(
    manifest: Any,
    queries: list[VQ2DQuery],
    model: RetrievalModel,
    scoring: ScoringConfig,
    work: Path,
) -> dict[str, Any]:
    """Score every clip once; per strategy, count selected frames that hold the object."""
    model_id = model_identity(model)
    names = (*DECISIONS, *MEASURED)
    hits = dict.fromkeys(names, 0)
    selected = dict.fromkeys(names, 0)
    answered = dict.fromkeys(names, 0)
    dataset = Dataset.from_manifest(manifest)
    models = Models(model)
    clips = sorted({q.key.clip_uid for q in queries})
    for clip in tqdm(clips, desc="retrieval benchmark", unit="clip"):
        clip_queries = [q for q in queries if q.key.clip_uid == clip]
        columns = [query_object(manifest, q.key) - 1 for q in clip_queries]
        truth = load_clip_truth(manifest, clip)
        responses = score_clip(
            model, manifest.frames, clip, clip_queries, scoring, model_id=model_id
        )
        # the decisions differ in their consensus settings only: one pose stage serves them
        poses = clip_poses(dataset, clip, work, DECISIONS["default"].sfm)
        for strategy in names:
            if strategy in DECISIONS:
                config = DECISIONS[strategy]
                chosen = _decided(dataset, clip, clip_queries, responses, poses, models, config)
            else:
                chosen = select_responses(responses, clip_queries, PeakConfig(strategy=strategy))
            for column, r in zip(columns, chosen, strict=True):
                picked = r.selected
                selected[strategy] += len(picked)
                answered[strategy] += bool(picked)
                for s in picked:
                    true = truth.all_boxes[s.frame, column]
                    if np.all(np.isfinite(true)):
                        iou = box_iou(torch.tensor([s.box]), torch.tensor(true[None]).float())
                        hits[strategy] += bool(iou.item() >= IOU)
    return {
        "selected_precision": {s: (hits[s] / selected[s] if selected[s] else None) for s in names},
        "selected_frames": selected,
        "queries_with_selection": answered,
        "queries": len(queries),
    }


def _timed(fn: Callable[[], Any], device: torch.device) -> tuple[float, float]:
    """Wall-clock and CPU seconds (this process, all threads) of ``fn()``."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter() - wall, time.process_time() - cpu


def speed_figures(
    manifest: Any,
    queries: list[VQ2DQuery],
    model: RetrievalModel,
    scoring: ScoringConfig,
    repeats: int,
    window: int,
) -> dict[str, Any]:
    """Per-frame cost of the bare detector, of one query and of four queries of one clip.

    The four queries are real queries of one clip (their visual crops), all asked at frame
    ``window`` so that every run searches the same frames ``[0, window)``; the runs are short
    and interleaved in a rotating order, and the best of ``repeats`` is kept, so that a busy
    spell of a shared machine does not land on one of them only.
    """
    by_clip: dict[str, list[VQ2DQuery]] = {}
    for q in queries:
        by_clip.setdefault(q.key.clip_uid, []).append(q)
    clip, clip_queries = max(by_clip.items(), key=lambda kv: len(kv[1]))
    if len(clip_queries) < 4:
        raise SystemExit(
            f"no clip has 4 queries (most: {len(clip_queries)}); raise --queries-per-clip"
        )
    frames = [f for f in manifest.frames.frame_numbers(clip) if f < window]
    four = [dataclasses.replace(q, query_frame=window) for q in clip_queries[:4]]
    device = next(model.parameters()).device
    images = [image_to_tensor(manifest.frames.read(clip, f)).to(device) for f in frames]
    batches = [
        images[i : i + scoring.batch_size] for i in range(0, len(images), scoring.batch_size)
    ]

    def floor() -> None:
        for b in batches:
            model.detector(b)

    runs = [
        ("floor", floor),
        ("one", lambda: score_clip(model, manifest.frames, clip, four[:1], scoring)),
        ("four", lambda: score_clip(model, manifest.frames, clip, four, scoring)),
    ]
    model.detector(batches[0])  # warm-up
    wall = {name: float("inf") for name, _ in runs}
    cpu = dict(wall)
    for r in tqdm(range(repeats), desc="speed", unit="round"):
        for name, fn in runs[r % 3 :] + runs[: r % 3]:
            w, c = _timed(fn, device)
            wall[name], cpu[name] = min(wall[name], w), min(cpu[name], c)
    n = len(frames)
    return {
        "floor_s_per_frame": wall["floor"] / n,
        "one_query_s_per_frame": wall["one"] / n,
        "four_queries_s_per_frame": wall["four"] / n,
        "one_query_over_floor": wall["one"] / wall["floor"],
        "four_queries_over_one": wall["four"] / wall["one"],
        "cpu_s_per_frame": {name: cpu[name] / n for name in wall},
        "speed_clip": clip,
        "speed_frames": n,
        "speed_repeats": repeats,
    }


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    if args.seed in SHIPPED_MODEL_SEEDS and args.checkpoint == str(DEFAULT_CHECKPOINT):
        raise SystemExit(f"seed {args.seed} made the shipped model's training data: pick another")
    setup_logging()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    start = time.perf_counter()
    settings = world_settings(args)
    with tempfile.TemporaryDirectory(prefix="egoloc-retrieval-bench-") as tmp:
        work = args.work or Path(tmp)
        manifest = generate_world(work / f"world-seed{args.seed}", args.seed, settings)
        queries = load_vq2d(manifest.vq2d).queries
        model = load_models(args.checkpoint, device=args.device).retrieval
        scoring = ScoringConfig(
            batch_size=args.batch_size, num_workers=args.num_workers, progress=False
        )
        figures = selection_figures(manifest, queries, model, scoring, work / "work")
        figures |= speed_figures(manifest, queries, model, scoring, args.repeats, args.speed_frames)
    out = {
        "benchmark": "retrieval",
        "seed": args.seed,
        "checkpoint": str(args.checkpoint),
        "objectness_weight": model.score_config.objectness_weight,
        "device": str(args.device)
        + (f" ({torch.cuda.get_device_name()})" if args.device.startswith("cuda") else ""),
        "torch_threads": args.threads,
        "world": dataclasses.asdict(settings) | {"scene": None, "queries": None},
        "scoring": {"batch_size": args.batch_size, "num_workers": args.num_workers},
        "peaks": dataclasses.asdict(PeakConfig()),
        **figures,
        "elapsed_s": time.perf_counter() - start,
    }
    write_json(args.json, out)
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
