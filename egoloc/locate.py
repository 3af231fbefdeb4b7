"""``egoloc locate``: where did I last see this object, in my own video?

Given a video (any common container) and a photo of an object, :func:`locate` answers the VQ3D
question for the video's last frame (or the frame ``--at`` names): when the object was last
seen, the 3D vector from the query frame's camera to it, that vector in words, and a
confidence. It chains the pipeline's stages the way :func:`egoloc.pipeline.run_clip` does::

    clip    = decode_video(video, out/"frames")                 # 5 fps frames + their times
    poses   = pose_clip(clip.frames, None, out/"work/sfm", ...)  # self-calibration + SfM
    scored  = score_clip(model, ..., crops={key: photo})        # one pass, the photo as crop
    picked  = scored.select(peaks)                              # the response frames
    where   = localize_query(picked, poses, depth, ...)         # triangulation (or depth)

and writes a report (:func:`write_report`): ``index.html`` with the score signal, the best
response frames with their boxes, a top-down map and the query frame, plus ``scene.ply`` (the
sparse scene with the object marked) and ``answer.json``.

Conventions this module fixes:

* The query frame is the last decoded frame unless ``at_frame``/``at_seconds`` is given; when
  it has no camera pose, the latest posed frame before it stands in (and the answer says so).
  The search window is ``[0, query frame)``, as in VQ2D.
* Units: the reconstruction has no scale of its own. With a metric depth network
  (``LocateConfig.depth_model``), :func:`egoloc.geometry.depth.estimate_scale` gives metres per
  reconstruction unit and the answer is in metres; otherwise it is in reconstruction units and
  says so.
* Direction words (:func:`describe_direction`) are relative to the query camera with the
  world's vertical (:func:`egoloc.report.estimate_up`): *ahead* is the camera's viewing
  direction flattened onto the ground, *left/right* the camera's, *eye level* the camera's
  height.
* Confidence (:func:`confidence`) is ``score x views x pose`` in ``[0, 1]``: ``score`` is the
  mean detection score of the response frames that gave a point, ``views = 1 - 0.5 ** (n + 1)``
  for ``n`` such frames (one view 0.75, two 0.875, three 0.94), and ``pose`` is the median over
  those frames and the query frame of ``min(1, inliers / 100)``, the 2D-3D inliers supporting
  each camera pose. ``high`` from 0.6, ``medium`` from 0.3, else ``low``.

Exit codes of the command: 0 the object was located; 2 bad input (not a video, an unreadable,
tiny or blank photo, a bad option); 3 the video cannot be reconstructed (too short, too dark,
no camera motion SfM can use); 4 the object was not found (or found but not placed in 3D).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import os
import re
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from numpy.typing import ArrayLike

from egoloc.data.ego4d import FrameBox, QueryKey, VQ2DQuery
from egoloc.data.video import CLIP_FPS, DecodedVideo, decode_video
from egoloc.errors import InputError
from egoloc.geometry.camera import Camera
from egoloc.geometry.clip_poses import ClipPoses, pose_clip
from egoloc.geometry.depth import estimate_scale, make_depth_source
from egoloc.geometry.localize import to_camera_frame
from egoloc.geometry.pose import camera_center
from egoloc.pipeline import PipelineConfig
from egoloc.report import (
    MARKER_COLORS,
    ReportPage,
    draw_box,
    estimate_up,
    fit_image,
    save_figure,
    save_image,
    scene_cloud,
    sparse_point_colors,
    topdown_figure,
    unit_label,
    write_ply,
)
from egoloc.retrieval.peaks import PeakConfig
from egoloc.retrieval.result import QueryResponse
from egoloc.utils.io import read_json, write_json
from egoloc.vq3d import LocalizationConfig, QueryLocation, localize_query

if TYPE_CHECKING:
    from egoloc.models.module import RetrievalModel

log = logging.getLogger("egoloc.locate")

EXIT_FOUND, EXIT_BAD_INPUT, EXIT_NO_RECONSTRUCTION, EXIT_NOT_FOUND = 0, 2, 3, 4
CLIP_UID = "video"
MIN_PHOTO_SIDE = 12
"""Pixels: a query photo (or its box) smaller than this on either side is refused (the
synthetic world's visual crops of small objects are about 15 pixels)."""


class LocateError(InputError):
    """Input that cannot give an answer, told in plain words with what to try.

    Args:
        source, field, expected, got: as :class:`~egoloc.errors.InputError`.
        problem: what went wrong, one plain sentence.
        advice: what to try.
        exit_code: :data:`EXIT_BAD_INPUT` or :data:`EXIT_NO_RECONSTRUCTION`.
    """

    def __init__(
        self,
        source: str | os.PathLike[str],
        field: str | None,
        expected: str,
        got: object | None = None,
        *,
        problem: str,
        advice: str,
        exit_code: int = EXIT_BAD_INPUT,
    ) -> None:
        super().__init__(source, field, expected, got)
        self.problem, self.advice, self.exit_code = problem, advice, exit_code
        self.args = (f"{problem} What to try: {advice}",)

    @classmethod
    def explaining(cls, error: InputError, *, problem: str, advice: str) -> LocateError:
        """``error`` (its source, field, expected and got) told in plain words."""
        return cls(
            error.source, error.field, error.expected, error.got, problem=problem, advice=advice
        )


FOUND_SCORE = 0.5
"""A peak whose smoothed score is below this is not a sighting: the head's own decision
boundary (its scores are the sigmoid of a logit trained with binary cross-entropy)."""


def default_pipeline() -> PipelineConfig:
    """The pipeline settings of ``locate``: peak windows of sightings scoring at least
    :data:`FOUND_SCORE`, and triangulation (see :class:`LocateConfig`); SfM, scoring and
    aggregation as the VQ3D pipeline's."""
    return PipelineConfig(
        peaks=PeakConfig(strategy="peak_window", score_threshold=FOUND_SCORE),
        localization=LocalizationConfig(method="triangulate"),
    )


@dataclass(frozen=True)
class LocateConfig:
    """Settings of :func:`locate`.

    Args:
        fps: the clip rate the video is sampled at.
        max_side: longest side of the decoded frames, pixels (``None``: as recorded); 640
            keeps SfM and the detector fast on a CPU.
        min_frames: fewer decoded frames than this is too short to reconstruct.
        min_brightness: a video whose median frame brightness (mean grey level, 0-255) is
            below this is too dark.
        intrinsics: a camera JSON file (``Camera.to_dict``: ``{"model", "width", "height",
            "params"}``, COLMAP's model names and parameter order) for the video's frames;
            ``None`` self-calibrates. A camera of another resolution with the frames' aspect
            ratio is rescaled to them.
        model: the retrieval checkpoint (``None``: the shipped synthetic model).
        depth_model: a metric depth network checkpoint (:mod:`egoloc.models.depth_net`);
            with it the answer is in metres.
        scale_frames: posed frames the metric scale is measured on.
        device: where the networks run.
        decoder: ``"auto"``, ``"pyav"`` or ``"opencv"``.
        pipeline: the VQ3D pipeline's settings (SfM, scoring, peaks, localisation). The
            default (:func:`default_pipeline`) keeps the peaks scoring at least
            :data:`FOUND_SCORE` (none: the object was not found), grows each into its window of
            frames and triangulates the box centres of those views, which needs no depth.
        fallback: when the localisation method gives no point (too little parallax for
            triangulation, no SfM point in the box for back-projection), try the other one.
        report: write the HTML report, the map and the PLY.
        max_thumbnails: response frames shown in the report.
        progress: progress bars.
    """

    fps: float = CLIP_FPS
    max_side: int | None = 640
    min_frames: int = 15
    min_brightness: float = 20.0
    intrinsics: str | None = None
    model: str | None = None
    depth_model: str | None = None
    scale_frames: int = 10
    device: str = "cpu"
    decoder: str = "auto"
    pipeline: PipelineConfig = field(default_factory=default_pipeline)
    fallback: bool = True
    report: bool = True
    max_thumbnails: int = 6
    progress: bool = True


@dataclass(frozen=True)
class ModelInfo:
    """Which retrieval model answered, and what it was trained on.

    Attributes:
        path: the checkpoint.
        trained_on: the training data, in words (``"unknown"`` when the checkpoint says
            nothing).
        synthetic_only: trained only on the synthetic world: unreliable on real video.
    """

    path: Path
    trained_on: str
    synthetic_only: bool

    def warning(self) -> str | None:
        """What a person must know about the model, or ``None``."""
        if not self.synthetic_only:
            return None
        return (
            f"The retrieval model ({self.path.name}) was trained only on egoloc's synthetic "
            "world: on real video its detections, and so this answer, are unreliable. "
            "docs/locate.md explains how to get a model for real video (COCO weights + "
            "train.py on Ego4D VQ2D)."
        )


@dataclass(frozen=True)
class LocateAnswer:
    """The answer of :func:`locate`.

    Attributes:
        found: whether the object was located in 3D.
        reason: why not (plain words), else ``None``.
        query_frame: the clip frame the answer is relative to; ``query_time`` its time (s).
        requested_frame: the frame asked for (differs when it had no camera pose).
        last_seen_frame: the latest response frame; ``last_seen_time`` its time (s).
        vector: ``(3,)`` the object in the query camera's coordinates (x right, y down,
            z forward), in :attr:`units`.
        world: ``(3,)`` the object in the reconstruction's world frame (scaled like
            :attr:`vector`).
        distance: ``|vector|``.
        units: ``"metres"`` or ``"reconstruction"``.
        metric_scale: metres per reconstruction unit, when measured.
        direction: :attr:`vector` in words.
        confidence: in ``[0, 1]`` (see the module docstring); ``confidence_terms`` its factors.
        confidence_level: ``"high"``, ``"medium"`` or ``"low"``.
        frames_used: response frames that gave a 3D point.
        model: the retrieval model.
        timings: seconds per step.
        notes: other things the person should know (plain words).
        out_dir: where the report and work files are.
    """

    found: bool
    reason: str | None
    query_frame: int
    query_time: float
    requested_frame: int
    last_seen_frame: int | None = None
    last_seen_time: float | None = None
    vector: np.ndarray | None = None
    world: np.ndarray | None = None
    distance: float | None = None
    units: str = "reconstruction"
    metric_scale: float | None = None
    direction: str | None = None
    confidence: float = 0.0
    confidence_level: str = "low"
    confidence_terms: dict[str, float] = field(default_factory=dict)
    frames_used: tuple[int, ...] = ()
    model: ModelInfo | None = None
    timings: dict[str, float] = field(default_factory=dict)
    notes: tuple[str, ...] = ()
    out_dir: Path | None = None

    @property
    def exit_code(self) -> int:
        """:data:`EXIT_FOUND` or :data:`EXIT_NOT_FOUND`."""
        return EXIT_FOUND if self.found else EXIT_NOT_FOUND

    def headline(self) -> str:
        """The answer in one sentence."""
        if not self.found:
            return f"Not found: {self.reason}"
        ago = self.query_time - (self.last_seen_time or 0.0)
        return (
            f"Last seen at {format_time(self.last_seen_time or 0.0)} (frame "
            f"{self.last_seen_frame}, {ago:.1f} s before the query frame): {self.direction}."
        )

    def lines(self) -> list[str]:
        """The answer as the command prints it."""
        out = [self.headline()]
        q = f"Query frame: {self.query_frame} at {format_time(self.query_time)}"
        if self.requested_frame != self.query_frame:
            q += f" (frame {self.requested_frame} had no camera pose)"
        out.append(q)
        if self.found and self.vector is not None:
            v = ", ".join(f"{c:+.2f}" for c in self.vector)
            units = "m" if self.units == "metres" else "reconstruction units (no metric scale)"
            out.append(f"Vector from the query camera (x right, y down, z forward): [{v}] {units}")
            t = self.confidence_terms
            out.append(
                f"Confidence: {self.confidence:.2f} ({self.confidence_level}) = score "
                f"{t['score']:.2f} x views {t['views']:.2f} ({len(self.frames_used)} views) x "
                f"pose {t['pose']:.2f}"
            )
        warning = self.model.warning() if self.model else None
        out += [f"Note: {n}" for n in self.notes]
        if warning:
            out.append(f"Warning: {warning}")
        if self.out_dir is not None and (self.out_dir / "index.html").is_file():
            out.append(f"Report: {self.out_dir / 'index.html'}")
        if self.timings:
            steps = ", ".join(f"{k} {v:.1f} s" for k, v in self.timings.items())
            out.append(f"Time per step: {steps} (total {sum(self.timings.values()):.1f} s)")
        return out

    def to_json(self) -> dict[str, Any]:
        """The answer as JSON (``answer.json``)."""

        def vec(v: np.ndarray | None) -> list[float] | None:
            return None if v is None else [float(x) for x in v]

        return {
            "format": "egoloc-locate-answer",
            "version": 1,
            "found": self.found,
            "reason": self.reason,
            "headline": self.headline(),
            "query_frame": self.query_frame,
            "query_time": self.query_time,
            "requested_frame": self.requested_frame,
            "last_seen_frame": self.last_seen_frame,
            "last_seen_time": self.last_seen_time,
            "vector_query_frame": vec(self.vector),
            "world": vec(self.world),
            "distance": self.distance,
            "units": self.units,
            "metric_scale": self.metric_scale,
            "direction": self.direction,
            "confidence": self.confidence,
            "confidence_level": self.confidence_level,
            "confidence_terms": self.confidence_terms,
            "frames_used": list(self.frames_used),
            "model": None
            if self.model is None
            else {
                "path": str(self.model.path),
                "trained_on": self.model.trained_on,
                "synthetic_only": self.model.synthetic_only,
            },
            "timings": self.timings,
            "notes": list(self.notes),
        }


# ------------------------------------------------------------------------------ parsing


def format_time(seconds: float) -> str:
    """``75.4 -> "1:15.4"``; ``3725 -> "1:02:05.0"``."""
    minutes, s = divmod(max(float(seconds), 0.0), 60.0)
    h, m = divmod(int(minutes), 60)
    return f"{h}:{m:02d}:{s:04.1f}" if h else f"{m}:{s:04.1f}"


_TIME = re.compile(r"^(?:(?:(\d+):)?(\d+):)?(\d+(?:\.\d*)?)s?$")


def parse_time(text: str) -> float:
    """Seconds from ``"12.5"``, ``"12.5s"``, ``"1:05"`` or ``"1:02:03.5"``."""
    m = _TIME.match(text.strip())
    if not m:
        raise LocateError(
            "--at",
            None,
            "a time such as 12.5, 1:05 or 1:02:03.5",
            text,
            problem=f"--at {text!r} is not a time.",
            advice="Give seconds (12.5) or minutes:seconds (1:05).",
        )
    h, mnt, s = m.groups()
    return int(h or 0) * 3600 + int(mnt or 0) * 60 + float(s)


def parse_box(text: str) -> np.ndarray:
    """``"x1,y1,x2,y2"`` -> ``(4,)`` float64 with ``x2 > x1`` and ``y2 > y1``."""
    try:
        box = np.array([float(v) for v in text.split(",")], dtype=np.float64)
    except ValueError:
        box = np.zeros(0)
    if box.shape != (4,) or not np.all(np.isfinite(box)) or box[2] <= box[0] or box[3] <= box[1]:
        raise LocateError(
            "--query-box",
            None,
            "x1,y1,x2,y2 pixels with x2 > x1 and y2 > y1",
            text,
            problem=f"--query-box {text!r} is not a box.",
            advice="Give the object's box in the photo as x1,y1,x2,y2 pixels, e.g. 120,80,260,240.",
        )
    return box


# ------------------------------------------------------------------------------ query photo


def load_query_photo(path: str | os.PathLike[str], box: ArrayLike | None = None) -> np.ndarray:
    """The object's picture: the photo, or the part of it inside ``box``.

    Args:
        path: an image file (JPEG, PNG, ...).
        box: ``(4,)`` ``x1, y1, x2, y2`` pixels of the photo (clipped to it), optional.

    Returns:
        RGB uint8 ``(H, W, 3)``, at least :data:`MIN_PHOTO_SIDE` pixels a side.

    Raises:
        LocateError: a missing, unreadable, tiny or blank photo, or a box outside it.
    """
    path = Path(path)
    if not path.is_file():
        raise LocateError(
            path,
            None,
            "an existing image file",
            problem=f"The query photo {path} does not exist.",
            advice="Check the path of the photo given to --query.",
        )
    image = cv2.imread(os.fspath(path), cv2.IMREAD_COLOR)
    if image is None:
        raise LocateError(
            path,
            None,
            "an image file (JPEG, PNG, BMP, TIFF, WebP)",
            problem=f"The query photo {path.name} is not an image I can read.",
            advice="Save the photo of the object as a JPEG or PNG file and try again.",
        )
    image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    h, w = image.shape[:2]
    what = "photo"
    if box is not None:
        x1, y1, x2, y2 = np.asarray(box, dtype=np.float64)
        c1, r1 = max(int(math.floor(x1)), 0), max(int(math.floor(y1)), 0)
        c2, r2 = min(int(math.ceil(x2)), w), min(int(math.ceil(y2)), h)
        if c2 <= c1 or r2 <= r1:
            raise LocateError(
                "--query-box",
                None,
                f"a box overlapping the {w}x{h} photo",
                [x1, y1, x2, y2],
                problem=f"The --query-box lies outside the {w}x{h} pixels of the photo.",
                advice="Give the box in the photo's own pixels: x1,y1,x2,y2 from its top-left.",
            )
        image, what = image[r1:r2, c1:c2], "box in the photo"
    h, w = image.shape[:2]
    if min(h, w) < MIN_PHOTO_SIDE:
        raise LocateError(
            path,
            None,
            f"an object at least {MIN_PHOTO_SIDE} pixels a side",
            f"{w}x{h}",
            problem=f"The query {what} is only {w}x{h} pixels: too small to recognise the object.",
            advice="Use a closer or larger photo of the object (or a larger --query-box).",
        )
    if float(image.std()) < 2.0:
        raise LocateError(
            path,
            None,
            "a photo showing the object",
            "one flat colour",
            problem=f"The query {what} is blank: one flat colour, nothing to recognise.",
            advice="Use a photo in which the object is visible (check --query-box).",
        )
    return np.ascontiguousarray(image)


# ------------------------------------------------------------------------------ words, confidence


def describe_direction(vector: ArrayLike, units: str, up: ArrayLike | None = None) -> str:
    """A query-frame vector in words, e.g. ``"1.8 m ahead, slightly to your left, below eye
    level"``.

    Args:
        vector: ``(3,)`` the object in the query camera's frame (x right, y down, z forward).
        units: ``"metres"`` or ``"reconstruction"`` (then the distance is in "units").
        up: ``(3,)`` the world's up direction in the same camera frame (default: camera
            ``-y``, i.e. the camera held level).

    Returns:
        Distance, then the horizontal direction (ahead / to your left / right / behind you)
        and the height (below / at / above eye level), or "above you"/"below you" when the
        object is more than 65 degrees off the horizontal.
    """
    v = np.asarray(vector, dtype=np.float64).reshape(3)
    u = np.array([0.0, -1.0, 0.0]) if up is None else np.asarray(up, dtype=np.float64).reshape(3)
    u = u / np.linalg.norm(u)
    dist = float(np.linalg.norm(v))
    amount = f"{dist:.2f} m" if units == "metres" else f"{dist:.2f} units"
    if dist < 1e-9:
        return f"{amount}: right where the camera is"
    forward = np.array([0.0, 0.0, 1.0]) - u[2] * u
    if np.linalg.norm(forward) < 1e-6:  # camera pointing straight up or down
        forward = np.array([0.0, 1.0, 0.0]) * (1 if u[2] > 0 else -1) - u[1] * u
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, u)
    height = float(v @ u)
    ahead, side = float(v @ forward), float(v @ right)
    elevation = math.degrees(math.atan2(height, math.hypot(ahead, side)))
    if elevation > 65:
        return f"{amount} above you"
    if elevation < -65:
        return f"{amount} below you"
    azimuth = math.degrees(math.atan2(side, ahead))
    hand = "right" if azimuth > 0 else "left"
    a = abs(azimuth)
    if a <= 10:
        where = "straight ahead"
    elif a <= 30:
        where = f"ahead, slightly to your {hand}"
    elif a <= 60:
        where = f"ahead and to your {hand}"
    elif a <= 120:
        where = f"to your {hand}"
    elif a <= 160:
        where = f"behind you, to your {hand}"
    else:
        where = "behind you"
    level = (
        "above eye level"
        if elevation >= 15
        else "below eye level"
        if elevation <= -15
        else "at eye level"
    )
    return f"{amount} {where}, {level}"


def confidence(
    scores: ArrayLike, inliers: ArrayLike, query_inliers: int
) -> tuple[float, dict[str, float]]:
    """The answer's confidence (formula in the module docstring).

    Args:
        scores: ``(N,)`` detection scores of the response frames that gave a 3D point.
        inliers: ``(N,)`` 2D-3D inliers of those frames' poses.
        query_inliers: inliers of the query frame's pose.

    Returns:
        ``(confidence, {"score", "views", "pose"})``.
    """
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    if scores.size == 0:
        return 0.0, {"score": 0.0, "views": 0.0, "pose": 0.0}
    quality = np.minimum(1.0, np.r_[np.asarray(inliers, float).reshape(-1), query_inliers] / 100)
    terms = {
        "score": float(np.clip(scores.mean(), 0.0, 1.0)),
        "views": 1.0 - 0.5 ** (scores.size + 1),
        "pose": float(np.median(quality)),
    }
    return terms["score"] * terms["views"] * terms["pose"], terms


def confidence_level(value: float) -> str:
    """``"high"`` (>= 0.6), ``"medium"`` (>= 0.3) or ``"low"``."""
    return "high" if value >= 0.6 else "medium" if value >= 0.3 else "low"


# ------------------------------------------------------------------------------ the model


def model_info(checkpoint: str | os.PathLike[str]) -> ModelInfo:
    """What a retrieval checkpoint says it was trained on.

    The record is ``egoloc.trained_on``: the training datasets' names (a string or a list;
    synthetic worlds are named ``synthetic-...``). A checkpoint without it is judged by its
    detector: one whose weights are a shipped ``asset:...synthetic...`` file was trained on the
    synthetic world, as is the shipped default model; anything else is "unknown".
    """
    from egoloc.models.detector import read_checkpoint
    from egoloc.models.module import DEFAULT_CHECKPOINT

    path = Path(checkpoint)
    data, _ = read_checkpoint(path)
    record = (data.get("egoloc") or {}).get("trained_on")
    if record:
        names = [record] if isinstance(record, str) else [str(r) for r in record]
        synthetic = all(n.startswith("synthetic") for n in names)
        return ModelInfo(path, ", ".join(names), synthetic)
    weights = str(((data.get("hyper_parameters") or {}).get("detector") or {}).get("weights"))
    if (weights.startswith("asset:") and "synthetic" in weights) or path.resolve() == (
        DEFAULT_CHECKPOINT.resolve()
    ):
        return ModelInfo(path, "the synthetic world (on a synthetic-world detector)", True)
    return ModelInfo(path, "unknown (the checkpoint does not say)", False)


def load_model(config: LocateConfig) -> tuple[RetrievalModel, ModelInfo]:
    """The retrieval model of the settings (the shipped synthetic one by default)."""
    from egoloc.models.module import DEFAULT_CHECKPOINT, load_retrieval_model

    path = Path(config.model) if config.model else DEFAULT_CHECKPOINT
    try:
        return load_retrieval_model(path, device=config.device), model_info(path)
    except InputError as e:
        raise LocateError.explaining(
            e,
            problem=f"The retrieval model {path} cannot be loaded ({e}).",
            advice="Pass a trained checkpoint with --model (docs/locate.md: getting a model).",
        ) from None


# ------------------------------------------------------------------------------ stages


class _Steps:
    """Times named steps and logs each as it starts (``step 2/6: poses``)."""

    def __init__(self, names: tuple[str, ...]) -> None:
        self.names, self.timings = names, {}

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        log.info("step %d/%d: %s", self.names.index(name) + 1, len(self.names), name)
        t = time.perf_counter()
        try:
            yield
        finally:
            self.timings[name] = round(time.perf_counter() - t, 3)


STEPS = ("decode", "models", "poses", "scale", "retrieval", "localisation", "report")


def _decode(video: Path, out_dir: Path, config: LocateConfig) -> DecodedVideo:
    try:
        clip = decode_video(
            video,
            out_dir / "frames",
            fps=config.fps,
            max_side=config.max_side,
            clip_uid=CLIP_UID,
            backend=config.decoder,
            progress=config.progress,
        )
    except LocateError:
        raise
    except InputError as e:
        if not video.is_file():
            problem, advice = (
                f"The video {video} does not exist.",
                "Check the path given to --video.",
            )
        else:
            problem = f"{video.name} is not a video I can read ({e.expected})."
            advice = "Give a video file (mp4, mov, mkv, avi, webm); re-export it if it is damaged."
        raise LocateError.explaining(e, problem=problem, advice=advice) from None
    if clip.num_frames < config.min_frames:
        need = config.min_frames / config.fps
        raise LocateError(
            video,
            None,
            f"at least {config.min_frames} frames at {config.fps:g} fps",
            f"{clip.num_frames} frames",
            problem="The video is too short to reconstruct: "
            f"{clip.duration + 1 / config.fps:.1f} s gives {clip.num_frames} frames at "
            f"{config.fps:g} fps, and at least {config.min_frames} ({need:.0f} s) are needed.",
            advice="Record a longer video (10 s or more), moving slowly around the place where "
            "the object was.",
            exit_code=EXIT_NO_RECONSTRUCTION,
        )
    brightness = float(np.median(clip.brightness))
    if brightness < config.min_brightness:
        raise LocateError(
            video,
            None,
            f"a median brightness of at least {config.min_brightness:g} (0-255)",
            round(brightness, 1),
            problem=f"The video is too dark to reconstruct (median brightness {brightness:.0f} "
            "of 255): no features can be matched between its frames.",
            advice="Record again with the lights on, or brighten the video before running locate.",
            exit_code=EXIT_NO_RECONSTRUCTION,
        )
    return clip


def _requested_frame(clip: DecodedVideo, at_seconds: float | None, at_frame: int | None) -> int:
    """The frame ``--at``/``--at-frame`` names, or the last one."""
    try:
        if at_frame is not None:
            clip.time_of(at_frame)  # the range check
            return at_frame
        return clip.num_frames - 1 if at_seconds is None else clip.frame_at(at_seconds)
    except InputError as e:
        end = f"{format_time(clip.times[-1])} (frame {clip.num_frames - 1})"
        raise LocateError.explaining(
            e,
            problem=f"The query {'frame' if at_frame is not None else 'time'} {e.got} is not "
            f"in the video, which runs from 0:00.0 (frame 0) to {end}.",
            advice="Give a time within the video with --at, or leave it out to use the end.",
        ) from None


def load_intrinsics(path: str | os.PathLike[str], width: int, height: int) -> Camera:
    """The camera of a JSON file (see :class:`LocateConfig`), at ``width x height``.

    Raises:
        LocateError: a missing or bad file, or a camera of another aspect ratio.
    """
    path = Path(path)
    try:
        camera = Camera.from_dict(read_json(path), str(path))
    except InputError as e:
        raise LocateError.explaining(
            e,
            problem=f"The intrinsics file {path} is not a camera I can read ({e}).",
            advice='Write it as {"model": "OPENCV", "width": W, "height": H, "params": [...]} '
            "(COLMAP's models), or leave --intrinsics out to self-calibrate.",
        ) from None
    if (camera.width, camera.height) == (width, height):
        return camera
    if abs(camera.width / camera.height - width / height) > 0.01:
        raise LocateError(
            path,
            "width, height",
            f"a camera of the frames' aspect ratio ({width}x{height})",
            f"{camera.width}x{camera.height}",
            problem=f"The intrinsics are for {camera.width}x{camera.height} images, but the "
            f"video's frames are {width}x{height} (another shape).",
            advice="Give the intrinsics of this video's camera and orientation, or leave "
            "--intrinsics out to self-calibrate.",
        )
    return camera.scaled(width, height)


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


def load_depth_network(config: LocateConfig) -> Any | None:
    """The metric depth network of the settings, or ``None`` when none is given."""
    if not config.depth_model:
        return None
    from egoloc.models.depth_net import load_depth_model

    try:
        return load_depth_model(config.depth_model, device=config.device)
    except InputError as e:
        raise LocateError.explaining(
            e,
            problem=f"The depth network {config.depth_model} cannot be loaded ({e}).",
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
    model: RetrievalModel,
    clip: DecodedVideo,
    photo: np.ndarray,
    query_frame: int,
    out_dir: Path,
    config: LocateConfig,
) -> QueryResponse:
    from egoloc.retrieval.scoring import score_clip

    key = QueryKey(CLIP_UID, 0, "1")
    h, w = photo.shape[:2]
    query = VQ2DQuery(
        key=key,
        video_uid=CLIP_UID,
        query_frame=query_frame,
        visual_crop=FrameBox(query_frame, 0.0, 0.0, float(w), float(h), w, h),
    )
    (response,) = score_clip(
        model,
        clip.frames,
        CLIP_UID,
        [query],
        config.pipeline.scoring,
        cache_dir=out_dir / "work",
        crops={key: photo},
    )
    return response.select(config.pipeline.peaks)


def _localize(
    response: QueryResponse, poses: ClipPoses, clip: DecodedVideo, config: LocateConfig
) -> tuple[QueryLocation, str | None]:
    """The query's location, and a note when the fallback method gave it."""

    def run(loc: LocalizationConfig) -> QueryLocation:
        depth = None
        read_image: Callable[[int], np.ndarray] | None = None
        if loc.method == "backproject":
            depth = make_depth_source(loc.depth, clip_poses=poses, **loc.depth_settings)
            if "network" in loc.depth:
                read_image = clip.read
        return localize_query(response, poses, depth, loc, read_image)

    first = config.pipeline.localization
    location = run(first)
    if location.world is not None or not config.fallback:
        return location, None
    other = "backproject" if first.method == "triangulate" else "triangulate"
    second = run(dataclasses.replace(first, method=other))
    if second.world is None:
        return location, None
    return second, f"{first.method} gave no point ({location.reason}); {other} placed the object."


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
        LocateError: input that cannot give an answer (see the module docstring).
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
    photo = load_query_photo(query_image, query_box)
    steps = _Steps(STEPS)
    with steps("decode"):
        clip = _decode(video, out_dir, config)
        requested = _requested_frame(clip, at_seconds, at_frame)
    with steps("models"):  # before the long steps: a bad checkpoint is told at once
        retrieval_model, info = model or load_model(config)
        depth_net = load_depth_network(config)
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
        scale, no_scale = metric_scale(clip, poses, qf, depth_net, config.scale_frames)
    if no_scale:
        notes.append(no_scale)
    with steps("retrieval"):
        response = _retrieve(retrieval_model, clip, photo, qf, out_dir, config)
    with steps("localisation"):
        location = None
        if response.selected:
            location, fallback_note = _localize(response, poses, clip, config)
            if fallback_note:
                notes.append(fallback_note[0].upper() + fallback_note[1:])
    answer = assemble_answer(
        clip, poses, response, location, qf, requested, scale, info, notes, out_dir
    )
    if config.report:
        answer = dataclasses.replace(answer, timings=dict(steps.timings))
        with steps("report"):
            write_report(answer, clip, poses, response, location, photo, out_dir, config)
    answer = dataclasses.replace(answer, timings=dict(steps.timings))
    write_json(out_dir / "answer.json", answer.to_json())
    return answer


def assemble_answer(
    clip: DecodedVideo,
    poses: ClipPoses,
    response: QueryResponse,
    location: QueryLocation | None,
    qf: int,
    requested: int,
    scale: float | None,
    info: ModelInfo,
    notes: list[str],
    out_dir: Path,
) -> LocateAnswer:
    """The answer from the stages' results.

    Args:
        clip: the decoded video (frame times).
        poses: the clip's poses.
        response: the query's score signal with its selected frames (none: not found).
        location: the localisation of the selected frames (``None``: none was tried).
        qf: the query frame used; ``requested``: the one asked for.
        scale: metres per reconstruction unit, or ``None``.
        info: the retrieval model.
        notes: what else the person should know.
        out_dir: the output folder.
    """
    base = dict(
        query_frame=qf,
        query_time=float(clip.times[qf]),
        requested_frame=requested,
        model=info,
        notes=tuple(notes),
        out_dir=out_dir,
    )
    if not response.selected:
        best = float(np.nanmax(response.scores)) if response.scores.size else 0.0
        why = response.note or (
            f"no frame before the query frame scores high enough (best score {best:.2f})"
        )
        return LocateAnswer(False, f"the object was not found in the video: {why}.", **base)
    last = max(s.frame for s in response.selected)
    base.update(last_seen_frame=last, last_seen_time=float(clip.times[last]))
    if location is None or location.query is None:
        why = location.reason if location is not None else "no response frame could be placed"
        return LocateAnswer(
            False, f"the object was seen but could not be placed in 3D: {why}.", **base
        )
    k = 1.0 if scale is None else scale
    vector, world = location.query * k, location.world * k
    T_query = poses.T_world_cam[poses.index(qf)]
    up_cam = T_query[:3, :3].T @ estimate_up(poses.T_world_cam[poses.posed])
    units = "metres" if scale is not None else "reconstruction"
    inliers = [poses.num_inliers[poses.index(f)] for f in location.frames]
    value, terms = confidence(location.scores, inliers, int(poses.num_inliers[poses.index(qf)]))
    return LocateAnswer(
        True,
        None,
        **base,
        vector=vector,
        world=world,
        distance=float(np.linalg.norm(vector)),
        units=units,
        metric_scale=scale,
        direction=describe_direction(vector, units, up_cam),
        confidence=round(value, 4),
        confidence_level=confidence_level(value),
        confidence_terms={k: round(v, 4) for k, v in terms.items()},
        frames_used=tuple(int(f) for f in location.frames),
    )


# ------------------------------------------------------------------------------ report


def write_report(
    answer: LocateAnswer,
    clip: DecodedVideo,
    poses: ClipPoses,
    response: QueryResponse,
    location: QueryLocation | None,
    photo: np.ndarray,
    out_dir: Path,
    config: LocateConfig,
) -> Path:
    """Write ``index.html`` and its pictures, and ``scene.ply``, into ``out_dir``.

    The page: the answer and its warnings; the photo beside the query frame (the object circled
    when it is in view); the top-down map beside the best response view; the score signal;
    the best response frames with their boxes; the answer's facts and the time per step.

    Returns:
        The path of ``index.html``.
    """
    from egoloc.retrieval.plot import save_score_plot

    a = answer
    save_image(out_dir / "query.jpg", fit_image(photo, 240, enlarge=True))
    save_score_plot(
        response,
        out_dir / "scores.png",
        config.pipeline.peaks,
        title="How much each frame looks like the photo (top-1 detection score)",
    )
    circled = _save_query_frame(clip, poses, a.query_frame, location, out_dir / "query_frame.jpg")
    thumbs = _save_response_frames(clip, response, config.max_thumbnails, out_dir)
    _save_scene(a, poses, clip, location, out_dir)
    now = f"Now: the query frame {a.query_frame} ({format_time(a.query_time)})"
    row = [("map.png", "Top-down map: the camera path, you and the object")]
    if thumbs:
        best = max(response.selected, key=lambda s: (s.score, s.frame))  # ties: the latest
        row.append(next((src, f"Best view: {cap}") for src, cap, f in thumbs if f == best.frame))
    page = ReportPage(
        title="Where did I leave it?",
        headline=a.headline(),
        subline=f"Confidence {a.confidence:.2f} ({a.confidence_level})" if a.found else "",
        failed=not a.found,
        warnings=[w for w in [a.model.warning() if a.model else None] if w] + list(a.notes),
        figures=[
            [
                ("query.jpg", "The object (your photo)"),
                ("query_frame.jpg", now + (", the object circled" if circled else "")),
            ],
            row,
            [("scores.png", "The score signal, its peaks and the selected response frames")],
        ],
        galleries=[("Where it was seen", [(src, cap) for src, cap, _ in thumbs])] if thumbs else [],
        tables=[
            ("Answer", _facts(a, poses, clip)),
            ("Time per step", [(k, f"{v:.1f} s") for k, v in a.timings.items()]),
        ],
        links=[
            ("scene.ply", "the sparse scene with the object marked (PLY)"),
            ("answer.json", "the answer (JSON)"),
        ],
    )
    return page.write(out_dir / "index.html")


def _save_query_frame(
    clip: DecodedVideo, poses: ClipPoses, qf: int, location: QueryLocation | None, path: Path
) -> bool:
    """Save the query frame, the object circled where it projects; whether it was in view."""
    image = clip.read(qf)
    in_view = False
    if location is not None and location.world is not None and poses.camera is not None:
        T = poses.T_world_cam[poses.index(qf)]
        pixel = poses.camera.project(to_camera_frame(location.world, T))
        in_view = bool(poses.camera.in_image(pixel))
        if in_view:
            r = max(6, round(max(image.shape[:2]) / 30))
            centre = (int(round(pixel[0])), int(round(pixel[1])))
            cv2.circle(image, centre, r, MARKER_COLORS["object"], max(2, r // 4), cv2.LINE_AA)
    save_image(path, fit_image(image, 640))
    return in_view


def _save_response_frames(
    clip: DecodedVideo, response: QueryResponse, count: int, out_dir: Path
) -> list[tuple[str, str, int]]:
    """Save the ``count`` best-scored response frames (ties: the latest) with their boxes, in
    time order.

    Returns:
        ``(file name, caption, frame)`` of each.
    """
    ranked = sorted(response.selected, key=lambda s: (-s.score, -s.frame))[:count]
    out = []
    for i, sel in enumerate(sorted(ranked, key=lambda s: s.frame)):
        name = f"response_{i}.jpg"
        image = draw_box(clip.read(sel.frame), sel.box, f"{sel.score:.2f}")
        save_image(out_dir / name, fit_image(image, 640))
        when = f"frame {sel.frame} at {format_time(clip.times[sel.frame])}"
        out.append((name, f"{when}, score {sel.score:.2f}", sel.frame))
    return out


def _save_scene(
    answer: LocateAnswer,
    poses: ClipPoses,
    clip: DecodedVideo,
    location: QueryLocation | None,
    out_dir: Path,
) -> None:
    """The top-down map (``map.png``) and the coloured sparse scene (``scene.ply``), both in
    the answer's units, of the query frame's reconstruction."""
    k = 1.0 if answer.metric_scale is None else answer.metric_scale
    qf = answer.query_frame
    T_query = poses.T_world_cam[poses.index(qf)]
    model_id = poses.model_id[poses.index(qf)]
    same = poses.posed & (poses.model_id == model_id)
    in_model = poses.point_model_id == model_id
    points = poses.points3d[in_model] * k
    world = None if location is None or location.world is None else location.world * k
    fig = topdown_figure(
        _scaled_poses(poses.T_world_cam[same & (poses.frame_numbers <= qf)], k),
        query_pose=_scaled_poses(T_query, k),
        target=world,
        response_points=None if location is None else location.points * k,
        points=points,
        units=answer.units,
        title="Seen from above: you (green), the object (red star)",
    )
    save_figure(fig, out_dir / "map.png")
    frames = [int(f) for f in poses.frame_numbers[same]]
    colors = sparse_point_colors(len(poses.points3d), poses.observations, frames, clip.read)
    cloud, rgb = scene_cloud(
        points,
        colors[in_model],
        camera_center(poses.T_world_cam[same]) * k,
        target=world,
        query_center=T_query[:3, 3] * k,
    )
    write_ply(out_dir / "scene.ply", cloud, rgb)


def _facts(a: LocateAnswer, poses: ClipPoses, clip: DecodedVideo) -> list[tuple[str, str]]:
    """The report's table of the answer."""
    label, t = unit_label(a.units), a.confidence_terms
    facts = [("query frame", f"{a.query_frame} at {format_time(a.query_time)}")]
    if a.found and a.vector is not None:
        facts += [
            ("last seen", f"frame {a.last_seen_frame} at {format_time(a.last_seen_time or 0)}"),
            ("vector (x right, y down, z forward)", ", ".join(f"{c:+.3f}" for c in a.vector)),
            ("distance", f"{a.distance:.2f} {label}"),
            (
                "confidence",
                f"{a.confidence:.2f} ({a.confidence_level}): score {t['score']:.2f} x views "
                f"{t['views']:.2f} x pose {t['pose']:.2f}",
            ),
            ("response frames used", ", ".join(map(str, a.frames_used))),
        ]
    n = poses.summary()
    metric = "metres (scale from the depth network)"
    posed = f"{n['mapper'] + n['localized']} of {n['frames']} frames, {n['points']} points"
    size = f"{clip.num_frames} frames at {clip.fps:g} fps, {clip.width}x{clip.height}"
    return facts + [
        ("units", metric if a.units == "metres" else "reconstruction units (no metric scale)"),
        ("camera poses", posed),
        ("video", f"{clip.video.name}: {size}"),
        ("model", f"{a.model.path.name} (trained on {a.model.trained_on})" if a.model else "none"),
    ]


def _scaled_poses(T: np.ndarray, scale: float) -> np.ndarray:
    """Poses ``(..., 4, 4)`` of a world scaled by ``scale`` (camera centres scaled)."""
    out = T.copy()
    out[..., :3, 3] *= scale
    return out


# ------------------------------------------------------------------------------ command


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``egoloc locate``."""
    d = LocateConfig()
    parser.add_argument("--video", required=True, help="your video (mp4, mov, mkv, avi, webm)")
    parser.add_argument("--query", required=True, help="a photo of the object")
    parser.add_argument("--query-box", help="the object's box in the photo: x1,y1,x2,y2 pixels")
    at = parser.add_mutually_exclusive_group()
    at.add_argument("--at", help="query time (default: the end), e.g. 12.5 or 1:05")
    at.add_argument("--at-frame", type=int, help=f"query frame instead (at {d.fps:g} fps)")
    parser.add_argument("--out", help="output folder (default: locate-<video name>)")
    parser.add_argument("--intrinsics", help="camera JSON of the video (default: self-calibrate)")
    parser.add_argument("--model", help="retrieval checkpoint (default: the shipped synthetic one)")
    parser.add_argument("--depth-model", help="metric depth network checkpoint: answers in metres")
    parser.add_argument("--max-side", type=int, default=d.max_side, help="frame size, pixels")
    parser.add_argument("--device", default=d.device, help="cpu, cuda, cuda:1, ...")
    parser.add_argument("--no-report", action="store_true", help="skip the HTML report and PLY")


def run(args: argparse.Namespace) -> int:
    """Run :func:`locate` and print the answer; the exit code says how it went."""
    config = LocateConfig(
        max_side=args.max_side,
        intrinsics=args.intrinsics,
        model=args.model,
        depth_model=args.depth_model,
        device=args.device,
        report=not args.no_report,
    )
    out = Path(args.out) if args.out else Path(f"locate-{Path(args.video).stem}")
    try:
        answer = locate(
            args.video,
            args.query,
            out,
            config,
            query_box=None if args.query_box is None else parse_box(args.query_box),
            at_seconds=None if args.at is None else parse_time(args.at),
            at_frame=args.at_frame,
        )
    except LocateError as e:
        print(f"egoloc locate: {e.problem}\n  What to try: {e.advice}", file=sys.stderr)
        return e.exit_code
    for line in answer.lines():
        print(line)
    return answer.exit_code
