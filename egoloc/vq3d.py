"""From a query's selected response frames to a VQ3D prediction (the paper's Sec. 3.3-3.4).

Each selected response frame with a camera pose and an object depth gives one 3D point: the
centre of its top-1 box back-projected through the real camera model at that depth
(:func:`egoloc.geometry.localize.backproject`). The points are fused into one world point
(:func:`egoloc.geometry.aggregate.aggregate`: ``last``, ``mean``, ``nms`` or score-``weighted``),
or, with ``method="triangulate"``, the box centres of the posed response frames are
triangulated instead (no depth at all). The world point is then expressed in the query
frame's camera coordinates.

Only poses of one reconstruction are mixed: a response frame posed in a different model than
the query frame (different world frames unless registered) is not used. A query without a
usable answer gets explicit nulls and a ``reason``; the metric then counts it as failed, as the
benchmark requires. World points are in the scan frame (metres) once the clip's poses are
registered; :attr:`QueryLocation.units` says which.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from egoloc.geometry.aggregate import AGGREGATIONS, Aggregation, aggregate
from egoloc.geometry.depth import DepthSource
from egoloc.geometry.localize import backproject, box_center, to_camera_frame, triangulate
from egoloc.geometry.sfm.record import ClipPoses
from egoloc.retrieval.result import QueryResponse
from egoloc.utils.checks import require_one_of

log = logging.getLogger("egoloc.vq3d")

METHODS = ("backproject", "triangulate")
PLACES = ("answer", "fallback")


@dataclass(frozen=True)
class LocalizationConfig:
    """How selected response frames become one 3D point.

    Args:
        method: ``backproject`` (box centre at its depth, per frame, then aggregated) or
            ``triangulate`` (N-view triangulation of the box centres; needs two posed frames
            with parallax).
        aggregation: one of ``last``, ``mean``, ``nms``, ``weighted``.
        nms_radius: metres (or reconstruction units): points fused around the best one by
            ``nms``.
        depth: the depth source name (:func:`egoloc.stages.depth.make_depth_source`):
            ``sfm``, ``network``, ``true``, ``noisy:<inner>``, ``random``.
        depth_settings: extra settings of the depth source (``min_points``, ``shrink``,
            ``scale_sigma``, ...), and of the network where it is loaded (``weights``,
            ``arch``, ``max_depth``: :func:`egoloc.stages.models.load_depth_network`).
        min_score: response frames whose score is below it are not used.
        max_reprojection_px: a triangulated point whose median reprojection error over the
            views exceeds this is refused (the views do not see one point: some box is on
            something else, and least squares then lands anywhere along the rays).
        triangulate_missing: with ``backproject``, when no view has a depth (small boxes
            often hold no SfM point), triangulate the views' box centres instead (with the
            parallax and reprojection checks of ``triangulate``); failing that, the place where
            the clip-level decision saw the object (:attr:`QueryResponse.place`), if any.
        place: ``answer``: where the clip-level decision gives a place, it is the answer (the
            mode of its sightings before the query frame, each at its own depth; or the
            visual crop's place once the views before the query frame showed the object
            there), and the selected frames only say which views saw it; ``fallback``: the
            selected frames are back-projected as for any selection, and the place is used
            only when none of them has a depth.
    """

    method: Literal["backproject", "triangulate"] = "backproject"
    aggregation: Aggregation = "weighted"
    nms_radius: float = 0.5
    depth: str = "sfm"
    depth_settings: dict[str, Any] = field(default_factory=dict)
    min_score: float = 0.0
    max_reprojection_px: float = 20.0
    triangulate_missing: bool = True
    place: Literal["answer", "fallback"] = "answer"

    def __post_init__(self) -> None:
        require_one_of("localization config", "method", METHODS, self.method)
        require_one_of("localization config", "aggregation", AGGREGATIONS, self.aggregation)
        require_one_of("localization config", "place", PLACES, self.place)


@dataclass(frozen=True)
class QueryLocation:
    """The answer for one query.

    Attributes:
        world: ``(3,)`` the object centre in the clip's world frame, or ``None``.
        query: ``(3,)`` the same point in the query frame's camera coordinates, or ``None``
            (no pose for the query frame).
        query_pose: ``(4, 4)`` the query frame's ``T_world_cam`` that was used, or ``None``.
        units: ``"metres"`` (registered to the scan) or ``"reconstruction"``.
        frames: the response frames that contributed a point.
        points: ``(N, 3)`` their world points (back-projection only; empty for triangulation).
        scores: ``(N,)`` their detection scores.
        reason: why ``world`` (or ``query``) is missing, else ``None``.
    """

    world: np.ndarray | None
    query: np.ndarray | None
    query_pose: np.ndarray | None
    units: str
    frames: tuple[int, ...] = ()
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    scores: np.ndarray = field(default_factory=lambda: np.zeros(0))
    reason: str | None = None

    def to_json(self) -> dict[str, Any]:
        def vec(v: np.ndarray | None) -> list[float] | None:
            return None if v is None else [float(x) for x in np.ravel(v)]

        return {
            "world": vec(self.world),
            "query": vec(self.query),
            "query_pose": None if self.query_pose is None else np.asarray(self.query_pose).tolist(),
            "units": self.units,
            "frames": list(self.frames),
            "points": np.asarray(self.points).tolist(),
            "scores": [float(s) for s in self.scores],
            "reason": self.reason,
        }


def _frame_pose(poses: ClipPoses, frame: int) -> tuple[np.ndarray | None, int]:
    """The pose and model id of a frame (``None, -1`` when the frame has none or is unknown)."""
    try:
        i = poses.index(frame)
    except KeyError:
        return None, -1
    if poses.source[i] == "none":
        return None, -1
    return poses.T_world_cam[i].copy(), int(poses.model_id[i])


def localize_query(
    response: QueryResponse,
    poses: ClipPoses,
    depth: DepthSource | None,
    config: LocalizationConfig,
    read_image: Callable[[int], np.ndarray] | None = None,
) -> QueryLocation:
    """Localise one query from its selected response frames.

    Args:
        response: the query's score signal with its ``selected`` frames.
        poses: the clip's poses (ideally registered to the scan frame).
        depth: the object-depth source (``None`` only with ``method="triangulate"``).
        config: method, aggregation and depth settings.
        read_image: ``read_image(frame) -> (H, W, 3) uint8``, for depth sources that look at
            the image (the network); ``None`` when the source needs no image.

    Returns:
        The :class:`QueryLocation`; missing parts are ``None`` with a ``reason``.
    """
    units = "metres" if poses.registered else "reconstruction"
    query_pose, query_model = _frame_pose(poses, response.query_frame)

    def missing(
        reason: str, frames: list[int] | None = None, scores: np.ndarray | None = None
    ) -> QueryLocation:
        return QueryLocation(
            None,
            None,
            query_pose,
            units,
            tuple(frames or ()),
            scores=np.zeros(0) if scores is None else scores,
            reason=reason,
        )

    if poses.camera is None:
        return missing(f"clip has no camera: {poses.failure}")
    if not response.selected:
        return missing(response.note or "no response frame selected")

    used: list[
        tuple[int, np.ndarray, np.ndarray, float, int]
    ] = []  # frame, pose, box, score, model
    for sel in response.selected:
        if sel.score < config.min_score:
            continue
        pose, model = _frame_pose(poses, sel.frame)
        if pose is not None:
            used.append(
                (sel.frame, pose, np.asarray(sel.box, dtype=np.float64), float(sel.score), model)
            )
    if not used:
        return missing("no selected response frame has a pose")
    # one world frame: the query frame's model, or (query frame unposed) the best-supported one
    target = query_model if query_model >= 0 else Counter(u[4] for u in used).most_common(1)[0][0]
    used = [u for u in used if u[4] == target]
    if not used:
        return missing("no response frame is posed in the query frame's model")

    frames = [u[0] for u in used]
    scores = np.array([u[3] for u in used])
    if config.place == "answer" and response.place is not None:
        return _located(
            np.array(response.place), query_pose, units, frames, np.zeros((0, 3)), scores
        )
    centers = box_center(np.stack([u[2] for u in used]))

    def triangulated() -> np.ndarray | str:
        """The views' box centres triangulated, or why not."""
        assert poses.camera is not None
        if len(used) < 2:
            return "triangulation needs two posed response frames"
        try:
            world, errors = triangulate(centers, poses.camera, np.stack([u[1] for u in used]))
        except ValueError as e:
            return f"triangulation failed: {e}"
        residual = float(np.median(errors))
        if residual > config.max_reprojection_px:
            return (
                f"triangulation refused: the views disagree (median reprojection error "
                f"{residual:.0f} px > {config.max_reprojection_px:g})"
            )
        return world

    if config.method == "triangulate":
        found = triangulated()
        if isinstance(found, str):
            return missing(found, frames, scores)
        world, points = found, np.zeros((0, 3))
    else:
        if depth is None:
            raise ValueError("localize_query: a depth source is needed for back-projection")
        pts, kept, kept_scores = [], [], []
        for (frame, pose, box, score, _), c in zip(used, centers, strict=True):
            image = read_image(frame) if read_image is not None else None
            est = depth.object_depth(frame, box, image)
            if est is None or not np.isfinite(est.depth) or est.depth <= 0:
                continue
            pts.append(backproject(c, est.depth, poses.camera, pose))
            kept.append(frame)
            kept_scores.append(score)
        if pts:
            points = np.stack(pts)
            frames, scores = kept, np.array(kept_scores)
            world = aggregate(
                points, scores, config.aggregation, np.array(frames), radius=config.nms_radius
            )
        else:
            why = "no depth for any posed response frame"
            if not config.triangulate_missing:
                return missing(why, frames, scores)
            found = triangulated()
            if isinstance(found, str) and response.place is None:
                return missing(f"{why} ({found})", frames, scores)
            # the clip-level decision's place: the point its views saw the object at
            world = np.array(response.place) if isinstance(found, str) else found
            points = np.zeros((0, 3))
    return _located(world, query_pose, units, frames, points, scores)


def _located(
    world: np.ndarray,
    query_pose: np.ndarray | None,
    units: str,
    frames: list[int],
    points: np.ndarray,
    scores: np.ndarray,
) -> QueryLocation:
    """The location of a world point ``(3,)`` found from ``frames``, in the query camera's
    coordinates too when the query frame has a pose."""
    query = None if query_pose is None else to_camera_frame(world, query_pose)
    reason = None if query_pose is not None else "query frame has no pose"
    return QueryLocation(world, query, query_pose, units, tuple(frames), points, scores, reason)
