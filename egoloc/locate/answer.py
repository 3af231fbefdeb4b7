"""The answer of ``egoloc locate``: when the object was last seen, the vector to it in the query
camera's frame, that vector in words, a confidence and which model said so; and how the command
ends (its exit codes, :class:`LocateError` for input that cannot give an answer).

Conventions this module fixes:

* Direction words (:func:`describe_direction`) are relative to the query camera with the
  world's vertical (:func:`egoloc.geometry.pose.estimate_up`): *ahead* is the camera's viewing
  direction flattened onto the ground, *left/right* the camera's, *eye level* the camera's
  height.
* Confidence (:func:`confidence`) is ``score x views x pose`` in ``[0, 1]``: ``score`` is the
  mean detection score of the response frames that gave a point, ``views = 1 - 0.5 ** (n + 1)``
  for ``n`` such frames (one view 0.75, two 0.875, three 0.94), and ``pose`` is the median over
  those frames and the query frame of ``min(1, inliers / 100)``, the 2D-3D inliers supporting
  each camera pose. ``high`` from 0.6, ``medium`` from 0.3, else ``low``.
* Provenance (:func:`model_info`): what the retrieval checkpoint says it was trained on; a
  model trained only on the synthetic world is said to be unreliable on real video.

Exit codes of the command: 0 the object was located; 2 bad input (not a video, an unreadable,
tiny or blank photo, a bad option); 3 the video cannot be reconstructed (too short, too dark,
no camera motion SfM can use); 4 the object was not found (or found but not placed in 3D).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from egoloc.data.video import DecodedVideo
from egoloc.errors import InputError
from egoloc.geometry.pose import estimate_up
from egoloc.geometry.sfm.record import ClipPoses
from egoloc.retrieval.result import QueryResponse
from egoloc.vq3d import QueryLocation

EXIT_FOUND, EXIT_BAD_INPUT, EXIT_NO_RECONSTRUCTION, EXIT_NOT_FOUND = 0, 2, 3, 4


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


def format_time(seconds: float) -> str:
    """``75.4 -> "1:15.4"``; ``3725 -> "1:02:05.0"``."""
    minutes, s = divmod(max(float(seconds), 0.0), 60.0)
    h, m = divmod(int(minutes), 60)
    return f"{h}:{m:02d}:{s:04.1f}" if h else f"{m}:{s:04.1f}"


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
    base: dict[str, Any] = dict(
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
    if location is None or location.query is None or location.world is None:
        unplaced = location.reason if location is not None else "no response frame could be placed"
        return LocateAnswer(
            False, f"the object was seen but could not be placed in 3D: {unplaced}.", **base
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
