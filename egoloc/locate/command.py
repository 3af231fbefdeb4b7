"""The ``egoloc locate`` command line: :func:`main`, a typed function exposed with jsonargparse
(:func:`cli`), so that the command reads the YAML dialect of ``infer.py`` (``--config
configs/locate.yaml``) and every setting of the pipeline section (``--pipeline.sfm.*``,
``--pipeline.scoring.*``, ``--pipeline.peaks.*``, ``--pipeline.localization.*``)::

    egoloc locate --video kitchen.mp4 --query keys.jpg --out where-are-my-keys
    egoloc locate --config configs/locate.yaml --video kitchen.mp4 --query keys.jpg
    egoloc locate --video kitchen.mp4 --query keys.jpg --pipeline.peaks.score_threshold 0.4
    egoloc locate --video kitchen.mp4 --query keys.jpg --rerun keys.rrd   # then: rerun keys.rrd

Options may be spelled with dashes (``--query-box``, ``--at-frame``) as well as with the
underscores of the parameter names (``--query_box``); ``--no-report`` is ``--report false``.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

from egoloc.locate.answer import LocateAnswer, LocateError
from egoloc.locate.config import LocateConfig, default_pipeline
from egoloc.locate.inputs import parse_box, parse_time
from egoloc.locate.run import locate
from egoloc.pipeline import PipelineConfig
from egoloc.utils.argv import underscored

PROG = "egoloc locate"
USAGE = f"{PROG} --video VIDEO --query PHOTO [--config YAML] [options]"
"""The usage line (jsonargparse's own would list every setting of the pipeline)."""


def main(
    video: Path,
    query: Path,
    query_box: str | None = None,
    at: str | None = None,
    at_frame: int | None = None,
    out: Path | None = None,
    intrinsics: str | None = None,
    model: str | None = None,
    depth_model: str | None = None,
    max_side: int | None = LocateConfig.max_side,
    device: str = LocateConfig.device,
    report: bool = LocateConfig.report,
    rerun: Path | None = None,
    pipeline: PipelineConfig = default_pipeline(),  # noqa: B008 (a frozen dataclass)
) -> LocateAnswer:
    """Where did I last see this object? (your video + a photo)

    Args:
        video: your video (mp4, mov, mkv, avi, webm).
        query: a photo of the object.
        query_box: the object's box in the photo: ``x1,y1,x2,y2`` pixels (default: the whole
            photo).
        at: the query time, e.g. ``12.5`` or ``1:05`` (default: the end of the video).
        at_frame: the query frame instead (at the clip rate, 5 fps).
        out: the output folder (default: ``locate-<video name>``).
        intrinsics: a camera JSON of the video (default: self-calibrate).
        model: the retrieval checkpoint (default: the shipped synthetic one).
        depth_model: a metric depth network checkpoint: the answer is then in metres.
        max_side: longest side of the decoded frames, pixels (``null``: as recorded).
        device: where the networks run: ``cpu``, ``cuda``, ``cuda:1``, ...
        report: write the HTML report, the map and the PLY.
        rerun: also write a Rerun recording of the run to this ``.rrd`` file (open it with
            ``rerun FILE.rrd``; needs ``pip install 'egoloc[rerun]'``).
        pipeline: the VQ3D pipeline's settings (sections ``sfm``, ``scoring``, ``peaks``,
            ``localization``; the default is :func:`~egoloc.locate.config.default_pipeline`).

    Returns:
        The answer (also written to ``out/answer.json``).

    Raises:
        LocateError: input that cannot give an answer.
    """
    config = LocateConfig(
        max_side=max_side,
        intrinsics=intrinsics,
        model=model,
        depth_model=depth_model,
        device=device,
        report=report,
        rerun=None if rerun is None else str(rerun),
        pipeline=pipeline,
    )
    out_dir = Path(out) if out else Path(f"locate-{Path(video).stem}")
    return locate(
        video,
        query,
        out_dir,
        config,
        query_box=None if query_box is None else parse_box(query_box),
        at_seconds=None if at is None else parse_time(at),
        at_frame=at_frame,
    )


def cli(argv: Sequence[str]) -> int:
    """Run :func:`main` on ``argv`` and print the answer; the exit code says how it went
    (:mod:`egoloc.locate.answer`). A :class:`LocateError` is told in plain words, with what to
    try."""
    from jsonargparse import CLI

    try:
        answer = CLI(
            main,
            args=underscored(argv, {"--no-report": "--report=false"}),
            as_positional=False,
            prog=PROG,
            usage=USAGE,
        )
    except LocateError as e:
        print(f"egoloc locate: {e.problem}\n  What to try: {e.advice}", file=sys.stderr)
        return e.exit_code
    for line in answer.lines():
        print(line)
    return answer.exit_code
