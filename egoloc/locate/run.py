"""The chain of stages behind ``egoloc locate`` (:func:`locate`): the calls of
:func:`egoloc.pipeline.run_clip` (:mod:`egoloc.stages`), on a video instead of a dataset's clip
and with an answer instead of a prediction::

    clip      = decode_clip(video, out, config)                # 5 fps frames + their times
    models    = Models(retrieval, load_depth(config))          # the networks, loaded once
    poses     = pose_clip(clip.frame_paths(), None, out / "work/sfm", conf.sfm, camera)
    scale     = metric_scale(clip, poses, qf, models.depth, n)  # metres per unit, or None
    scored    = score_clip(models.retrieval, clip.frames, ..., crops={key: photo})
    (picked,) = select_responses(scored, [query], conf.peaks)  # the response frames
    decision  = decide(picked, poses, depth, conf.consensus, units_per_metre=...)  # clip-level
    where     = localize(decision.response, poses, conf.localization, clip.read, models.depth)

(``conf`` is ``config.pipeline``, ``retrieval`` the model of :func:`load_model`; localisation
falls back to the other method when the first gives no point), then
:func:`~egoloc.locate.answer.assemble_answer`, the report
(:func:`egoloc.report.locate.write_report`), with ``config.rerun`` a Rerun recording
(:mod:`egoloc.report.recording`), and ``answer.json``; each step is timed and logged by
:class:`egoloc.stages.steps.Steps`.

Conventions this module fixes:

* The query frame is the requested one (:func:`egoloc.locate.inputs.requested_frame`); when
  it has no camera pose, the latest posed frame before it stands in (and the answer says so).
  The search window is ``[0, query frame)``, as in VQ2D.
* Units: the reconstruction has no scale of its own. With a metric depth network
  (``LocateConfig.depth_model``), :func:`egoloc.geometry.depth.estimate_scale` gives metres per
  reconstruction unit and the answer is in metres; otherwise it is in reconstruction units and
  says so.
* The depth network is loaded once, before the long steps: the one of ``--depth-model``, or,
  when the localisation settings back-project with the network (the first method or the
  fallback), the one of their ``depth_settings`` or the usual cache
  (:func:`egoloc.stages.models.load_depth_network`).
"""

from __future__ import annotations

import dataclasses
import logging
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import ArrayLike

from egoloc.data.ego4d.records import FrameBox, QueryKey
from egoloc.data.ego4d.vq2d import VQ2DQuery
from egoloc.data.video import DecodedVideo
from egoloc.errors import InputError
from egoloc.geometry.clip_poses import pose_clip
from egoloc.geometry.depth import estimate_scale
from egoloc.geometry.sfm.record import ClipPoses
from egoloc.locate.answer import (
    EXIT_NO_RECONSTRUCTION,
    LocateAnswer,
    LocateError,
    ModelInfo,
    assemble_answer,
    format_time,
    model_info,
)
from egoloc.locate.config import LocateConfig
from egoloc.locate.inputs import (
    CLIP_UID,
    decode_clip,
    load_intrinsics,
    load_query_photo,
    requested_frame,
)
from egoloc.report.locate import write_report
from egoloc.report.recording import (
    INSTALL,
    ClipView,
    QueryView,
    check_recording_target,
    write_recording,
)
from egoloc.retrieval.appearance import crop_agreement
from egoloc.retrieval.result import QueryResponse, select_responses
from egoloc.retrieval.scoring import score_clip
from egoloc.stages.consensus import ClipDecision, decide, scene_units_per_metre
from egoloc.stages.depth import make_depth_source
from egoloc.stages.localize import localize, query_depth
from egoloc.stages.models import Models, load_depth_network, load_models
from egoloc.stages.steps import Steps
from egoloc.utils.io import folder_lock, write_json
from egoloc.vq3d import LocalizationConfig, QueryLocation

if TYPE_CHECKING:
    from egoloc.models.module import RetrievalModel

log = logging.getLogger("egoloc.locate")


def load_model(config: LocateConfig) -> tuple[RetrievalModel, ModelInfo]:
    """The retrieval model of the settings (the shipped synthetic one by default)."""
    from egoloc.models.module import DEFAULT_CHECKPOINT

    path = Path(config.model) if config.model else DEFAULT_CHECKPOINT
    try:
        return load_models(path, device=config.device).retrieval, model_info(path)
    except InputError as e:
        raise LocateError.explaining(
            e,
            problem=f"The retrieval model {path} cannot be loaded ({e}).",
            advice="Pass a trained checkpoint with --model (docs/locate.md: getting a model).",
        ) from None


STEPS = (
    "decode",
    "models",
    "poses",
    "scale",
    "retrieval",
    "decision",
    "localisation",
    "report",
    "recording",
)


def _poses(clip: DecodedVideo, out_dir: Path, config: LocateConfig) -> ClipPoses:
    camera = None
    if config.intrinsics:
        camera = load_intrinsics(config.intrinsics, clip.width, clip.height)
    poses = pose_clip(
        clip.frame_paths(), None, out_dir / "work" / "sfm", config.pipeline.sfm, camera
    )
    if not poses.posed.any():
        raise LocateError(
            clip.video,
            None,
            "a video the scene can be reconstructed from",
            poses.failure,
            problem="The scene could not be reconstructed from this video"
            + (f" ({poses.failure})." if poses.failure else "."),
            advice="Move the camera more (walk or sweep it sideways, not only turning on the "
            "spot), slowly enough to avoid blur, and film textured surfaces rather than blank "
            "walls.",
            exit_code=EXIT_NO_RECONSTRUCTION,
        )
    return poses


def _query_frame(clip: DecodedVideo, poses: ClipPoses, requested: int) -> int:
    """The requested frame if posed, else the latest posed frame before it."""
    posed = poses.frame_numbers[poses.posed]
    before = posed[posed <= requested]
    if before.size:
        return int(before[-1])
    raise LocateError(
        clip.video,
        None,
        "a camera pose at or before the query frame",
        requested,
        problem=f"No frame up to the query frame {requested} "
        f"({format_time(clip.times[requested])}) has a camera pose, so there is no 'you' to "
        "point from.",
        advice="Choose a later query time with --at, or start the video with a slow sideways "
        "sweep of the room.",
        exit_code=EXIT_NO_RECONSTRUCTION,
    )


def load_depth(config: LocateConfig) -> Any | None:
    """The metric depth network of the settings (``--depth-model``, or the one the
    localisation settings use, see the module docstring), or ``None`` when none is needed."""
    loc = config.pipeline.localization
    backprojects = loc.method == "backproject" or config.fallback
    if not config.depth_model and not (backprojects and "network" in loc.depth):
        return None
    try:
        return load_depth_network(config.depth_model, loc.depth_settings, config.device)
    except InputError as e:
        raise LocateError.explaining(
            e,
            problem=f"The depth network {config.depth_model or e.source} cannot be loaded ({e}).",
            advice="Give a Depth Anything V2 metric checkpoint with --depth-model, or leave it "
            "out for an answer in reconstruction units.",
        ) from None


def metric_scale(
    clip: DecodedVideo, poses: ClipPoses, query_frame: int, network: Any | None, frames: int
) -> tuple[float | None, str | None]:
    """Metres per reconstruction unit, or ``(None, why not)``.

    Args:
        clip: the decoded video.
        poses: its poses.
        query_frame: the scale is measured in this frame's reconstruction (model).
        network: a metric depth network (``DepthNet``), or ``None``.
        frames: how many posed frames, spread over the clip, it is measured on.
    """
    unknown = "reconstruction units, whose size in metres is unknown."
    if network is None:
        why = f"No metric depth network was given (--depth-model): distances are in {unknown}"
        return None, why
    model_id = poses.model_id[poses.index(query_frame)]
    posed = poses.frame_numbers[poses.posed & (poses.model_id == model_id)]
    pick = posed[np.linspace(0, posed.size - 1, min(frames, posed.size)).astype(int)]
    source = make_depth_source("network", model=network)
    scale, n = estimate_scale(poses, source, ((int(f), clip.read(int(f))) for f in pick))
    if scale is None:
        return (
            None,
            f"The depth network gave too few points ({n}) for a scale: distances are in {unknown}",
        )
    return scale, None


def _retrieve(
    models: Models,
    clip: DecodedVideo,
    photo: np.ndarray,
    query_frame: int,
    out_dir: Path,
    config: LocateConfig,
) -> QueryResponse:
    """The score signal of the photo over the frames before ``query_frame``, and its selected
    response frames."""
    h, w = photo.shape[:2]
    query = VQ2DQuery(
        key=QueryKey(CLIP_UID, 0, "1"),
        video_uid=CLIP_UID,
        query_frame=query_frame,
        visual_crop=FrameBox(query_frame, 0.0, 0.0, float(w), float(h), w, h),
    )
    scored = score_clip(
        models.retrieval,
        clip.frames,
        CLIP_UID,
        [query],
        config.pipeline.scoring,
        cache_dir=out_dir / "work",
        model_id=models.retrieval_id,
        crops={query.key: photo},
    )
    (response,) = select_responses(scored, [query], config.pipeline.peaks)
    return response


def _decide(
    response: QueryResponse,
    poses: ClipPoses,
    clip: DecodedVideo,
    photo: np.ndarray,
    models: Models,
    scale: float | None,
    config: LocateConfig,
) -> ClipDecision:
    """The clip-level decision on the photo's candidates (the photo is no frame of the clip,
    so no crop place helps; its colours weigh the candidates); distances in metres need the
    metric scale, else the scene's own (:func:`egoloc.stages.consensus.scene_units_per_metre`)."""
    conf = config.pipeline
    depth, reader = query_depth(conf.localization, poses, clip.read, models.depth)
    units = 1.0 / scale if scale else scene_units_per_metre(poses)
    h, w = photo.shape[:2]
    agreement = (
        crop_agreement(photo, np.array([0.0, 0.0, w, h]), clip.read, conf.consensus.appearance_bins)
        if conf.consensus.appearance > 0
        else None
    )
    return decide(
        response,
        poses,
        depth,
        conf.consensus,
        read_image=reader,
        units_per_metre=units,
        agreement=agreement,
    )


def _localize(
    response: QueryResponse,
    poses: ClipPoses,
    clip: DecodedVideo,
    models: Models,
    config: LocateConfig,
) -> tuple[QueryLocation, str | None]:
    """The query's location, and a note when the fallback method gave it."""

    def run(loc: LocalizationConfig) -> QueryLocation:
        return localize(response, poses, loc, clip.read, models.depth)

    first = config.pipeline.localization
    location = run(first)
    if location.world is not None or not config.fallback:
        return location, None
    other: Literal["backproject", "triangulate"] = (
        "backproject" if first.method == "triangulate" else "triangulate"
    )
    second = run(dataclasses.replace(first, method=other))
    if second.world is None:
        return location, None
    return second, f"{first.method} gave no point ({location.reason}); {other} placed the object."


def _check_recording(path: str) -> None:
    """That the Rerun recording can be written (the SDK installed, a writable file), told as a
    :class:`LocateError`."""
    try:
        check_recording_target(path)
    except InputError as e:
        raise LocateError.explaining(
            e,
            problem=f"The Rerun recording cannot be written ({e}).",
            advice=f"Install the Rerun SDK ({INSTALL}), or give --rerun a file in a folder "
            "you can write to; or leave --rerun out.",
        ) from None


def _record(
    path: str,
    answer: LocateAnswer,
    clip: DecodedVideo,
    poses: ClipPoses,
    response: QueryResponse,
    decision: ClipDecision | None,
    location: QueryLocation | None,
    config: LocateConfig,
) -> None:
    """The Rerun recording of the run: every decoded frame, the query frame's reconstruction
    (in its own units), the photo's boxes, score signal, decision and answer."""
    if location is None:  # no response frame: the answer says why
        location = QueryLocation(None, None, None, answer.units, reason=answer.reason)
    notes = [answer.headline(), *answer.notes]
    if answer.metric_scale is not None:
        notes.append(f"one reconstruction unit is {answer.metric_scale:.3f} m")
    view = ClipView(
        CLIP_UID,
        range(clip.num_frames),
        clip.read,
        poses,
        [QueryView("query", response, location, decision)],
        fps=clip.fps,
        model_id=int(poses.model_id[poses.index(answer.query_frame)]),
        notes=notes,
    )
    write_recording(path, [view], name=f"egoloc locate {clip.video.name}", progress=config.progress)


def locate(
    video: str | os.PathLike[str],
    query_image: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    config: LocateConfig | None = None,
    *,
    query_box: ArrayLike | None = None,
    at_seconds: float | None = None,
    at_frame: int | None = None,
    model: tuple[RetrievalModel, ModelInfo] | None = None,
) -> LocateAnswer:
    """Where was the object of ``query_image`` last seen in ``video``?

    Args:
        video: the video file.
        query_image: a photo of the object.
        out_dir: the output folder (frames, work files, report); reruns reuse its caches.
        config: settings (defaults: :class:`LocateConfig`).
        query_box: ``(4,)`` the object's box in the photo, ``x1, y1, x2, y2`` pixels.
        at_seconds: the query time (default: the end of the video).
        at_frame: the query frame instead (0-based at ``config.fps``).
        model: an already loaded ``(model, info)`` (default: :func:`load_model`).

    Returns:
        The answer (``found`` false with a ``reason`` when the object was not found or not
        placed); also written to ``out_dir/answer.json``, with the report.

    Raises:
        LocateError: input that cannot give an answer (its exit codes: :mod:`egoloc.locate.answer`).
        InputError: another run is writing into ``out_dir`` (one run holds a folder:
            :func:`~egoloc.utils.io.folder_lock`).
    """
    config = config or LocateConfig()
    video, out_dir = Path(video), Path(out_dir)
    if at_seconds is not None and at_frame is not None:
        raise LocateError(
            "--at",
            None,
            "either --at or --at-frame",
            problem="Both --at and --at-frame were given.",
            advice="Give only one of them.",
        )
    if config.rerun:  # told before the long work
        _check_recording(config.rerun)
    with folder_lock(out_dir, "egoloc locate", wait=False):  # one run writes a folder
        photo = load_query_photo(query_image, query_box)
        return _locate(video, photo, out_dir, config, (at_seconds, at_frame), model)


def _locate(
    video: Path,
    photo: np.ndarray,
    out_dir: Path,
    config: LocateConfig,
    at: tuple[float | None, int | None],
    model: tuple[RetrievalModel, ModelInfo] | None,
) -> LocateAnswer:
    """:func:`locate`'s work once it holds ``out_dir``; ``at``: ``(at_seconds, at_frame)``."""
    at_seconds, at_frame = at
    steps = Steps(STEPS, log)
    with steps("decode"):
        clip = decode_clip(video, out_dir, config)
        requested = requested_frame(clip, at_seconds, at_frame)
    with steps("models"):  # before the long steps: a bad checkpoint is told at once
        retrieval_model, info = model or load_model(config)
        models = Models(retrieval_model, load_depth(config))
    with steps("poses"):
        poses = _poses(clip, out_dir, config)
        qf = _query_frame(clip, poses, requested)
    notes: list[str] = []
    if qf != requested:
        notes.append(
            f"The query frame {requested} has no camera pose: the answer is relative to frame "
            f"{qf} ({format_time(clip.times[qf])}), the last one before it that has."
        )
    with steps("scale"):
        scale, no_scale = metric_scale(clip, poses, qf, models.depth, config.scale_frames)
    if no_scale:
        notes.append(no_scale)
    with steps("retrieval"):
        response = _retrieve(models, clip, photo, qf, out_dir, config)
    decision = None
    if config.pipeline.decides_by_clip:
        with steps("decision"):
            decision = _decide(response, poses, clip, photo, models, scale, config)
            response = decision.response
    with steps("localisation"):
        location = None
        if response.selected:
            location, fallback_note = _localize(response, poses, clip, models, config)
            if fallback_note:
                notes.append(fallback_note[0].upper() + fallback_note[1:])
    answer = assemble_answer(
        clip, poses, response, location, qf, requested, scale, info, notes, out_dir
    )
    if config.report:
        answer = dataclasses.replace(answer, timings=dict(steps.timings))
        with steps("report"):
            write_report(answer, clip, poses, response, location, photo, out_dir, config, decision)
    if config.rerun:
        with steps("recording"):
            _record(config.rerun, answer, clip, poses, response, decision, location, config)
    answer = dataclasses.replace(answer, timings=dict(steps.timings))
    write_json(out_dir / "answer.json", answer.to_json())
    return answer
