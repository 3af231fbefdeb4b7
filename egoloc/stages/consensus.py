"""The clip-level decision: which of a query's scored candidates is the object, and where.

Instead of betting on one frame's best box, every posed frame before the query frame offers
its top-N candidate boxes (:attr:`QueryResponse.candidate_boxes`); each is lifted to a 3D point
(its box centre back-projected at the object depth of the box, the frame's pose; a box without
depth, as small boxes often are, at the point where its ray meets those of other depthless
boxes, :mod:`egoloc.geometry.triangulate`), and
:func:`egoloc.geometry.consensus.find_hypotheses` clusters them: the views of the queried
object agree in 3D, wrong boxes scatter or gather on a look-alike.

A candidate weighs its head score times its colour agreement with the visual crop
(:mod:`egoloc.retrieval.appearance`, to the power ``appearance``): the head tells objects from
background, the colours tell the queried object from objects of other colours, which the head
scores alike on small objects.

The winning hypothesis (:func:`egoloc.geometry.consensus.choose_hypothesis`: the most recently
seen of the well-supported places) gives the response: the last run of frames before the query
frame that see it, each with its best box there (or, with ``fuse_iou`` below 1, the
score-weighted mean of its boxes there that overlap the best one: :func:`fuse_boxes`).
Optionally the visual crop helps to recognise the object's cluster: the crop's own frame (after
the query frame) is lifted like a candidate, and a supported hypothesis within ``crop_radius``
of it is preferred. With ``crop_colour`` that place is first checked in the frames before the
query frame: where most of its views there agree in colour with the crop (against its views from
the crop's frame on), it is the answer even without a cluster (the short track of a small
object); where they do not, the object was put there after the query frame and nothing gathered
there is chosen. With ``presence`` ``classifier`` those views are judged instead
by a classifier of the object against its surroundings, learnt per query from the place's views
around the crop's frame (:mod:`egoloc.retrieval.presence`): on a small box the colours and the
head describe mostly the surroundings, which stay the same when the object is put there later.
It judges where the place has ``presence_min_views`` searched views, and the object was there
when ``presence_seen`` of them show it. The crop never gives the answer itself: the answer's
point always comes from the sightings before the query frame, and an object moved after the
query frame has no such sighting near the crop.

With ``expansion``, the chosen place's confident views (those that look like the crop and
whose 3D point lies at the chosen place: a look-alike elsewhere is refused) become extra visual
queries: the kept proposals are scored again with them (:mod:`egoloc.retrieval.expansion`, no
detector pass) and the decision is taken once more on those scores.

The returned response has ``strategy="consensus"`` and its ``selected`` frames; localisation
then back-projects and fuses those views as for any selection. A query whose candidates give
no supported hypothesis (no posed frame, no depth, one-frame clusters only) gets no selected
frame and a ``note`` that says why, never a guess.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from torchvision.ops import box_iou

from egoloc.geometry.consensus import (
    ConsensusConfig,
    Hypothesis,
    choose_hypothesis,
    eligible_hypothesis,
    find_hypotheses,
    last_run,
)
from egoloc.geometry.depth import DepthSource, point_depths
from egoloc.geometry.localize import backproject, box_center, box_extent
from egoloc.geometry.pose import invert_pose, transform_points
from egoloc.geometry.sfm.record import ClipPoses
from egoloc.geometry.triangulate import group_sightings
from egoloc.retrieval.appearance import BoxAgreement
from egoloc.retrieval.expansion import Expander
from egoloc.retrieval.presence import PlaceLearner
from egoloc.retrieval.result import QueryResponse, SelectedFrame, box4

log = logging.getLogger("egoloc.consensus")

BoxScorer = Callable[[list[int], list[np.ndarray]], list[float]]
"""``score_boxes(frames, boxes) -> scores``: the head's similarity of one box per frame."""

Rule = Literal["crop_cluster", "crop_place", "recent"]
"""Which rule of the decision gave its answer: ``crop_cluster``, the supported hypothesis
nearest the lifted visual crop (within ``crop_radius``); ``crop_place``, the crop's place
itself, seen in the searched frames before the query frame (by its colours, the classifier
of :mod:`egoloc.retrieval.presence` or re-detection) with no cluster there; ``recent``, the
most recent of the well-supported hypotheses
(:func:`egoloc.geometry.consensus.choose_hypothesis`), the only rule without a crop frame.
An object carried after the query frame makes the first two answer with the place it was put
at later, so :mod:`egoloc.diagnostics` counts each rule's answers apart."""
RULES: tuple[Rule, ...] = ("crop_cluster", "crop_place", "recent")


@dataclass(frozen=True)
class LiftedCandidates:
    """A query's candidates that became 3D points.

    Attributes:
        points: ``(P, 3)`` world points (the clip's world frame).
        scores: ``(P,)`` their detection scores.
        frames: ``(P,)`` their clip frames.
        boxes: ``(P, 4)`` their boxes (original pixels).
        depths: ``(P,)`` their object depths (camera z).
        sigmas: ``(P,)`` position uncertainty (``relative_sigma`` x depth).
        considered: candidates scoring at least ``min_score``.
        no_pose: of those, how many were in a frame without a pose.
        no_depth: of those, how many had no object depth (and no triangulated point).
        triangulated: how many were lifted by triangulation instead of a depth
            (:func:`egoloc.geometry.triangulate.group_sightings`).
    """

    points: np.ndarray
    scores: np.ndarray
    frames: np.ndarray
    boxes: np.ndarray
    depths: np.ndarray
    sigmas: np.ndarray
    considered: int
    no_pose: int
    no_depth: int
    triangulated: int = 0


@dataclass(frozen=True)
class ClipDecision:
    """What the clip-level decision found for one query.

    Attributes:
        response: the query's response with the chosen hypothesis' last run selected.
        hypotheses: every hypothesis, by decreasing support.
        chosen: the index of the chosen one in ``hypotheses``, or ``None``.
        anchor: ``(3,)`` the visual crop lifted to 3D, or ``None``.
        lifted: the lifted candidates (counts of those without pose or depth included).
        reason: why no hypothesis was chosen, else ``None``.
        expansion: with query expansion, the frames of the views used (``views``) and how
            many look-alikes elsewhere were refused (``refused``); else ``None``.
        rule: the :data:`Rule` that chose the answer (that of the second pass with
            expansion); ``None`` when none was chosen.
    """

    response: QueryResponse
    hypotheses: list[Hypothesis]
    chosen: int | None
    anchor: np.ndarray | None
    lifted: LiftedCandidates
    reason: str | None = None
    expansion: dict[str, Any] | None = None
    rule: Rule | None = None

    def summary(self) -> dict[str, Any]:
        """JSON-ready figures: the clusters (for the report's map) and the counts."""
        return {
            "chosen": self.chosen,
            "rule": self.rule,
            "reason": self.reason,
            "anchor": None if self.anchor is None else [float(x) for x in self.anchor],
            "candidates": self.lifted.considered,
            "lifted": int(self.lifted.points.shape[0]),
            "no_pose": self.lifted.no_pose,
            "no_depth": self.lifted.no_depth,
            "triangulated": self.lifted.triangulated,
            "hypotheses": [h.summary() for h in self.hypotheses[:8]],
            "expansion": self.expansion,
        }


def lift_candidates(
    response: QueryResponse,
    poses: ClipPoses,
    depth: DepthSource,
    config: ConsensusConfig,
    read_image: Callable[[int], np.ndarray] | None = None,
    agreement: BoxAgreement | None = None,
) -> LiftedCandidates:
    """Lift a query's candidates scoring at least ``config.min_score`` to world points.

    Args:
        response: the query's scored signal (its candidates; without them, the top-1 boxes).
        poses: the clip's poses.
        depth: the object-depth source.
        config: ``min_score``, ``relative_sigma`` and the triangulation of candidates without
            depth (``triangulate``, ``triangulate_px``, ``min_parallax_deg``, ``min_frames``).
        read_image: ``read_image(frame)`` for depth sources that need the image.
        agreement: the candidates' colour agreement with the visual crop
            (:func:`egoloc.retrieval.appearance.crop_agreement`); with ``config.appearance``
            above 0, a lifted candidate's score is the head's times the agreement to that power
            (``min_score`` still applies to the head's); one whose colours agree with nothing
            (score 0) is not lifted: it would add a frame to a place without adding support.

    Returns:
        The lifted candidates (those without a depth at the point triangulated from the
        depthless candidates of other frames that see it, when there is one) and the counts
        of those that could not be lifted.
    """
    boxes, scores = response.candidates()
    pts, sc, fr, bx, dp = [], [], [], [], []
    depthless: list[tuple[int, np.ndarray, float, np.ndarray]] = []  # frame, box, score, pose
    considered = no_pose = 0
    camera = poses.camera
    for j, frame in enumerate(response.frames.tolist()):
        keep = (scores[j] >= config.min_score) & np.isfinite(boxes[j]).all(1)
        if not keep.any():
            continue
        considered += int(keep.sum())
        T = poses.pose(frame)
        if T is None or camera is None:
            no_pose += int(keep.sum())
            continue
        image = read_image(frame) if read_image is not None else None
        kept = np.flatnonzero(keep)
        weights = scores[j, kept].astype(np.float64)
        if agreement is not None and config.appearance > 0:
            weights = weights * agreement(frame, boxes[j, kept]) ** config.appearance
        for c, weight in zip(kept.tolist(), weights.tolist(), strict=True):
            if weight <= 0:
                continue
            est = depth.object_depth(frame, boxes[j, c], image)
            if est is None or not np.isfinite(est.depth) or est.depth <= 0:
                depthless.append((frame, boxes[j, c], weight, T))
                continue
            pts.append(backproject(box_center(boxes[j, c]), est.depth, camera, T))
            sc.append(weight)
            fr.append(frame)
            bx.append(boxes[j, c])
            dp.append(float(est.depth))
    triangulated = 0
    if config.triangulate and camera is not None and len(depthless) >= config.min_frames:
        groups = group_sightings(
            box_center(np.stack([d[1] for d in depthless])),
            [d[0] for d in depthless],
            [d[2] for d in depthless],
            camera,
            np.stack([d[3] for d in depthless]),
            max_px=config.triangulate_px,
            min_parallax_deg=config.min_parallax_deg,
            min_frames=config.min_frames,
        )
        for g in groups:
            for m in g.members.tolist():
                frame, box, score, T = depthless[m]
                pts.append(g.point)
                sc.append(score)
                fr.append(frame)
                bx.append(box)
                dp.append(float(transform_points(invert_pose(T), g.point)[2]))
            triangulated += g.members.size
    no_depth = len(depthless) - triangulated
    return LiftedCandidates(
        points=np.array(pts, dtype=np.float64).reshape(-1, 3),
        scores=np.array(sc, dtype=np.float64),
        frames=np.array(fr, dtype=np.int64),
        boxes=np.array(bx, dtype=np.float64).reshape(-1, 4),
        depths=np.array(dp, dtype=np.float64),
        sigmas=config.relative_sigma * np.array(dp, dtype=np.float64),
        considered=considered,
        no_pose=no_pose,
        no_depth=no_depth,
        triangulated=triangulated,
    )


TYPICAL_DEPTH_M = 2.0
"""The assumed median distance (metres) from the camera to what it sees, indoors: the size of
a reconstruction unit when nothing else gives it (:func:`scene_units_per_metre`)."""


def scene_units_per_metre(poses: ClipPoses, frames: int = 30) -> float:
    """A reconstruction's units per metre when no metric scale is known: the median z-depth
    of the sparse points seen from up to ``frames`` posed frames, taken as
    :data:`TYPICAL_DEPTH_M` (1 when there is no point)."""
    posed = poses.frame_numbers[poses.posed]
    picked = posed[np.linspace(0, posed.size - 1, min(frames, posed.size)).astype(int)]
    depths = [point_depths(poses, int(f))[1] for f in picked]
    depths = [z for z in depths if z.size]
    if not depths:
        return 1.0
    z = np.concatenate(depths)
    z = z[np.isfinite(z) & (z > 0)]
    return float(np.median(z)) / TYPICAL_DEPTH_M if z.size else 1.0


def lift_crop(
    crop: tuple[int, np.ndarray] | None, poses: ClipPoses, depth: DepthSource
) -> tuple[np.ndarray, np.ndarray] | None:
    """The visual crop in 3D: ``crop = (frame, box (4,))`` in the clip (original pixels).

    Returns:
        ``(centre (3,), extent (2,))``: its box centre back-projected, and the box's width and
        height in world units at that depth; ``None`` without a crop frame, its pose or its
        depth.
    """
    if crop is None or poses.camera is None:
        return None
    frame, box = crop
    box = np.asarray(box, dtype=np.float64)
    T = poses.pose(int(frame))
    if T is None:
        return None
    est = depth.object_depth(int(frame), box, None)
    if est is None or not np.isfinite(est.depth) or est.depth <= 0:
        return None
    extent = box_extent(box, est.depth, poses.camera.focal)
    return backproject(box_center(box), est.depth, poses.camera, T), extent


def _project_box(
    poses: ClipPoses, frame: int, centre: np.ndarray, extent: np.ndarray
) -> np.ndarray | None:
    """``(4,)`` the box a world point of ``extent (2,)`` (world units) makes in a frame, or
    ``None`` (no pose, behind the camera, outside the image)."""
    camera, T = poses.camera, poses.pose(frame)
    if camera is None or T is None:
        return None
    pc = transform_points(invert_pose(T), centre[None])[0]
    if pc[2] <= 0:
        return None
    uv = camera.project(pc)
    if not camera.in_image(uv):
        return None
    half = extent * camera.focal / pc[2] / 2
    return np.r_[uv - half, uv + half]


def _crop_place_views(
    frames: np.ndarray,
    anchor: tuple[np.ndarray, np.ndarray],
    poses: ClipPoses,
    most: int | None = None,
) -> tuple[list[int], list[np.ndarray]]:
    """Of ``frames (F,)`` (up to ``most`` of them, spread; ``None``: all), those the crop's
    place projects into, and its box in each."""
    centre, extent = anchor
    if most is not None:
        frames = np.unique(
            frames[np.linspace(0, frames.size - 1, min(most, frames.size)).astype(int)]
        )
    tries, boxes = [], []
    for frame in frames.tolist():
        box = _project_box(poses, frame, centre, extent)
        if box is not None:
            tries.append(frame)
            boxes.append(box)
    return tries, boxes


def _place_hypothesis(
    response: QueryResponse,
    centre: np.ndarray,
    tries: list[int],
    boxes: list[np.ndarray],
    scores: np.ndarray,
    seen: np.ndarray,
) -> tuple[Hypothesis, dict[int, np.ndarray]]:
    """The crop's place as a hypothesis seen in the tried frames marked ``seen``, with their
    scores, and the box of each of those frames."""
    frames_seen = np.array(tries)[seen]
    first = int(response.frames[0])
    hypothesis = Hypothesis(
        centre=centre,
        members=np.zeros(0, dtype=np.int64),
        frames=frames_seen,
        frame_scores=scores[seen],
        support=float(scores[seen].sum()),
        span=float((frames_seen[-1] - frames_seen[0]) / max(response.query_frame - first, 1)),
        best_score=float(scores[seen].max()),
    )
    return hypothesis, {f: b for f, b, ok in zip(tries, boxes, seen, strict=True) if ok}


def _crop_place_seen(
    response: QueryResponse,
    anchor: tuple[np.ndarray, np.ndarray],
    poses: ClipPoses,
    config: ConsensusConfig,
    score_boxes: BoxScorer,
    frames: int = 48,
) -> tuple[Hypothesis, dict[int, np.ndarray]] | None:
    """Re-detection at the crop's place when no candidate cluster is there: the place is
    projected into up to ``frames`` searched frames (spread over the search window) and the
    head scores the box; the place is a hypothesis when ``min_frames`` of them score
    ``redetect_min_score``. An object moved after the query frame was not there before it,
    so its crop's place gets no such sightings.

    Returns:
        The hypothesis and the box of each of its frames, or ``None``.
    """
    tries, boxes = _crop_place_views(response.frames, anchor, poses, frames)
    if not tries:
        return None
    scores = np.array(score_boxes(tries, boxes))
    seen = scores >= config.redetect_min_score
    if seen.sum() < config.min_frames:
        return None
    return _place_hypothesis(response, anchor[0], tries, boxes, scores, seen)


def _crop_place_colours(
    response: QueryResponse,
    anchor: tuple[np.ndarray, np.ndarray],
    crop_frame: int,
    poses: ClipPoses,
    config: ConsensusConfig,
    agreement: BoxAgreement,
) -> tuple[bool, tuple[Hypothesis, dict[int, np.ndarray]] | None]:
    """Was the object at the crop's place before the query frame? The place is projected into
    the crop's own frame and the posed frames up to ``redetect_window`` after it, where the
    object is, and into every searched frame it is in view of. A searched view sees the object
    when its box agrees in colour with the crop at least ``crop_colour`` times as well as the
    median of the views from the crop's frame on (the same place with the object in it: the
    measure adapts to how far the object's colours stand out from what surrounds it). The
    object was there when at least half of the searched views see it (an object put there
    after the query frame leaves them showing the surface, or whatever stood there; a view now
    and then is occluded).

    Returns:
        ``(looked, place)``: whether the test could be made (the place in view from the crop's
        frame on and in a searched frame), and the place as a hypothesis with the box of
        each frame seeing it (``None`` when not seen there).
    """
    posed = poses.frame_numbers[poses.posed]
    near = posed[(posed >= crop_frame) & (posed <= crop_frame + config.redetect_window)]
    ref_frames, ref_boxes = _crop_place_views(near, anchor, poses)
    tries, boxes = _crop_place_views(response.frames, anchor, poses)
    if not tries or not ref_frames:
        return False, None

    def colours(frames: list[int], boxes: list[np.ndarray]) -> np.ndarray:
        return np.array([agreement(f, b[None])[0] for f, b in zip(frames, boxes, strict=True)])

    reference = float(np.median(colours(ref_frames, ref_boxes)))
    before = colours(tries, boxes)
    seen = before >= config.crop_colour * reference
    if not seen.any() or seen.mean() < 0.5:
        return True, None
    return True, _place_hypothesis(response, anchor[0], tries, boxes, before, seen)


def _crop_place_learnt(
    response: QueryResponse,
    anchor: tuple[np.ndarray, np.ndarray],
    crop: tuple[int, np.ndarray],
    poses: ClipPoses,
    config: ConsensusConfig,
    learn: PlaceLearner,
) -> tuple[bool, tuple[Hypothesis, dict[int, np.ndarray]] | None] | None:
    """:func:`_crop_place_colours`' question answered by a classifier of the object against
    its surroundings (:mod:`egoloc.retrieval.presence`), learnt from the crop's box in its own
    frame and the place's box in the unbroken run of frames around it that see the place
    (from the query frame on, within ``presence_window`` frames). Up to ``presence_views``
    searched views of the place are judged; the object was there when at least
    ``presence_seen`` of them show it.

    Returns:
        ``(looked, place)`` as :func:`_crop_place_colours`; ``None`` when the test cannot be
        made (fewer than ``presence_min_views`` searched views, or nothing to learn from).
    """
    tries, boxes = _crop_place_views(response.frames, anchor, poses, config.presence_views)
    if len(tries) < config.presence_min_views:
        return None
    crop_frame = int(crop[0])
    ref_frames, ref_boxes = [crop_frame], [np.asarray(crop[1], dtype=np.float64)]
    clip_frames = set(poses.frame_numbers.tolist())
    for step in (1, -1):
        frame = crop_frame + step
        while (
            frame in clip_frames
            and frame >= response.query_frame
            and abs(frame - crop_frame) <= config.presence_window
            and (box := _project_box(poses, frame, *anchor)) is not None
        ):
            ref_frames.append(frame)
            ref_boxes.append(box)
            frame += step
    score = learn(ref_frames, ref_boxes)
    if score is None:
        return None
    p = score(tries, boxes)
    seen = p >= 0.5
    if not seen.any() or seen.mean() < config.presence_seen:
        return True, None
    return True, _place_hypothesis(response, anchor[0], tries, boxes, p, seen)


def empty_views(
    hypothesis: Hypothesis, response: QueryResponse, poses: ClipPoses, min_score: float
) -> int:
    """How many searched frames after a place's last sighting see it empty: the place
    projects into the image (5 % margin) in front of the camera, yet none of the frame's
    kept candidates scoring ``min_score`` holds it (an object carried away leaves its place
    empty; one still there is a candidate in most views)."""
    camera = poses.camera
    if camera is None:
        return 0
    boxes, scores = response.candidates()
    empty = 0
    for j in np.flatnonzero(response.frames > hypothesis.last_frame).tolist():
        T = poses.pose(int(response.frames[j]))
        if T is None:
            continue
        pc = transform_points(invert_pose(T), hypothesis.centre[None])[0]
        if pc[2] <= 0:
            continue
        uv = camera.project(pc)
        margin = 0.05 * np.array([camera.width, camera.height])
        if not (np.all(uv >= margin) and np.all(uv <= [camera.width, camera.height] - margin)):
            continue
        b, live = boxes[j], scores[j] >= min_score
        holds = (b[:, 0] <= uv[0]) & (uv[0] <= b[:, 2]) & (b[:, 1] <= uv[1]) & (uv[1] <= b[:, 3])
        empty += int(not (holds & live).any())
    return empty


def _not_emptied(
    hypotheses: list[Hypothesis],
    response: QueryResponse,
    poses: ClipPoses,
    config: ConsensusConfig,
) -> list[Hypothesis]:
    """The hypotheses without the places seen empty (:func:`empty_views`) in
    ``empty_frames`` frames or more after their last sighting while a more recent place is
    supported: where the object was before it was carried, whatever its support."""
    if config.empty_frames <= 0:
        return hypotheses
    eligible = [h for h in hypotheses if eligible_hypothesis(h, config)]
    latest = max((h.last_frame for h in eligible), default=-1)
    return [
        h
        for h in hypotheses
        if not (
            eligible_hypothesis(h, config)
            and h.last_frame < latest
            and empty_views(h, response, poses, config.min_score) >= config.empty_frames
        )
    ]


def fuse_boxes(boxes: np.ndarray, scores: np.ndarray, min_iou: float) -> np.ndarray:
    """One frame's box of a place from its candidate boxes there.

    Args:
        boxes: ``(K, 4)`` the place's boxes in one frame (``K >= 1``), ``x1, y1, x2, y2``.
        scores: ``(K,)`` their weights (> 0).
        min_iou: the boxes overlapping the best-scoring one by at least this IoU are fused
            (1: the best box alone).

    Returns:
        ``(4,)`` the score-weighted mean of those boxes (the best one is always among them).
    """
    both = torch.from_numpy(np.asarray(boxes, dtype=np.float64))
    iou = box_iou(both[int(np.argmax(scores))][None], both)[0].numpy()
    near = iou >= min_iou - 1e-9
    return (boxes[near] * scores[near, None]).sum(axis=0) / scores[near].sum()


def _prefer_crop(
    hypotheses: list[Hypothesis], anchor: np.ndarray | None, config: ConsensusConfig
) -> Hypothesis | None:
    """The supported hypothesis nearest the lifted visual crop, within ``crop_radius``."""
    if anchor is None or config.crop_radius <= 0:
        return None
    near = [
        h
        for h in hypotheses
        if eligible_hypothesis(h, config)
        and np.linalg.norm(h.centre - anchor) <= config.crop_radius
    ]
    return min(near, key=lambda h: float(np.linalg.norm(h.centre - anchor)), default=None)


def _redetect(
    response: QueryResponse,
    chosen: Hypothesis,
    members: np.ndarray,
    lifted: LiftedCandidates,
    poses: ClipPoses,
    config: ConsensusConfig,
    score_boxes: BoxScorer,
) -> QueryResponse:
    """Re-detection around the chosen place's last run: in the searched frames within
    ``redetect_window`` of the run that it has no view of, the place is projected (a box of
    the run's boxes' size in metres, at that frame's depth) and the head scores the box; those
    scoring ``redetect_min_score`` join the response, which is then the last run again. The
    response's signal shows, in each of its frames, the chosen box and its score."""
    camera = poses.camera
    assert camera is not None
    run = [s.frame for s in response.selected]
    extent = np.median(box_extent(lifted.boxes[members], lifted.depths[members], camera.focal), 0)
    searched = response.frames
    near = searched[
        (searched >= run[0] - config.redetect_window)
        & (searched <= run[-1] + config.redetect_window)
        & ~np.isin(searched, run)
    ]
    tries, boxes = [], []
    for frame in near.tolist():
        box = _project_box(poses, frame, chosen.centre, extent)
        if box is not None:
            tries.append(frame)
            boxes.append(box)
    found = {}
    if tries:
        for frame, box, score in zip(tries, boxes, score_boxes(tries, boxes), strict=True):
            if score >= config.redetect_min_score:
                found[frame] = SelectedFrame(frame, box4(box), float(score))
    if not found:
        return response
    merged = {s.frame: s for s in response.selected} | found
    keep = last_run(np.array(sorted(merged)), config.max_gap)
    selected = [merged[int(f)] for f in keep]
    scores, boxes_arr = response.scores.copy(), response.boxes.copy()
    idx = np.searchsorted(response.frames, [s.frame for s in selected])
    scores[idx] = [s.score for s in selected]
    boxes_arr[idx] = [s.box for s in selected]
    log.debug("%s: re-detection added %d frames", response.query_id, len(found))
    return dataclasses.replace(response, selected=selected, scores=scores, boxes=boxes_arr)


def _at_crop_place(
    response: QueryResponse,
    place: tuple[Hypothesis, dict[int, np.ndarray]],
    hyps: list[Hypothesis],
    anchor: np.ndarray | None,
    lifted: LiftedCandidates,
    config: ConsensusConfig,
) -> ClipDecision:
    """The decision when re-detection saw the object at the crop's place before the query
    frame: the last run of its re-detected frames, with their boxes, is the response."""
    hypothesis, boxes = place
    run = set(last_run(hypothesis.frames, config.max_gap).tolist())
    selected = [
        SelectedFrame(frame, box4(boxes[frame]), float(score))
        for frame, score in zip(
            hypothesis.frames.tolist(), hypothesis.frame_scores.tolist(), strict=True
        )
        if frame in run
    ]
    out = dataclasses.replace(
        response, selected=selected, strategy="consensus", place=tuple(hypothesis.centre)
    )
    return ClipDecision(out, [*hyps, hypothesis], len(hyps), anchor, lifted, rule="crop_place")


def decide(
    response: QueryResponse,
    poses: ClipPoses,
    depth: DepthSource,
    config: ConsensusConfig,
    *,
    crop: tuple[int, np.ndarray] | None = None,
    read_image: Callable[[int], np.ndarray] | None = None,
    units_per_metre: float = 1.0,
    score_boxes: BoxScorer | None = None,
    expand: Expander | None = None,
    agreement: BoxAgreement | None = None,
    learn: PlaceLearner | None = None,
) -> ClipDecision:
    """The clip-level decision for one query.

    Args:
        response: the query's scored signal with its candidates.
        poses: the clip's poses (registered: the bandwidth is in metres).
        depth: the object-depth source that lifts the candidates.
        config: clustering and choice settings.
        crop: ``(frame, box (4,))`` of the visual crop in the clip, to recognise the object's
            cluster (``None``: a query photo from elsewhere).
        read_image: for depth sources that need the image.
        units_per_metre: the poses' world units per metre (1 once registered to the scan);
            the config's distances are in metres.
        score_boxes: ``score_boxes(frames, boxes) -> scores``, the head's similarity of given
            boxes (one ``(4,)`` box per frame), for ``config.redetect``.
        expand: the second scoring pass with the chosen place's views as extra queries
            (:func:`egoloc.retrieval.expansion.query_expander`), for ``config.expansion``.
        agreement: the colour agreement of boxes with the visual crop, for
            ``config.appearance`` (:func:`lift_candidates`) and ``config.crop_colour``.
        learn: the classifier of the object learnt from views of the crop's place, for
            ``config.presence`` (:func:`egoloc.retrieval.presence.place_learner`).

    Returns:
        The decision; its ``response`` has ``strategy="consensus"`` and the selected frames
        (none, with a ``note``, when nothing is supported).
    """
    if units_per_metre != 1.0:
        config = dataclasses.replace(
            config,
            bandwidth=config.bandwidth * units_per_metre,
            crop_radius=config.crop_radius * units_per_metre,
            expansion_radius=config.expansion_radius * units_per_metre,
        )
    once = functools.partial(
        _decide_once,
        poses=poses,
        depth=depth,
        config=config,
        crop=crop,
        read_image=read_image,
        score_boxes=score_boxes,
        agreement=agreement,
        learn=learn,
    )
    decision = once(response)
    if not config.expansion or expand is None or decision.chosen is None:
        return decision
    if response.proposals is None:
        log.warning("%s: query expansion needs the kept proposals", response.query_id)
        return decision
    views, refused = expansion_views(decision, config)
    summary = {"views": [int(f) for f, _ in views], "refused": refused}
    if not views:
        return dataclasses.replace(decision, expansion=summary)
    again = once(expand(response, [f for f, _ in views], [b for _, b in views]))
    log.debug(
        "%s: expansion with %d views (%d refused): %s response frames",
        response.query_id,
        len(views),
        refused,
        len(again.response.selected),
    )
    return dataclasses.replace(again, expansion=summary)


def expansion_views(
    decision: ClipDecision, config: ConsensusConfig
) -> tuple[list[tuple[int, np.ndarray]], int]:
    """The views of the chosen place that may serve as extra visual queries.

    A candidate qualifies when it looks like the visual crop (scores at least
    ``expansion_min_score`` against it) and its 3D point lies within ``expansion_radius`` of
    the chosen hypothesis' centre; a look-alike elsewhere in the clip is refused however well
    it scores. Of those, the best of each frame, up to ``expansion_views`` of them, the best
    first.

    Returns:
        ``([(frame, box (4,)), ...], refused)``: the views, and how many candidates looked
        like the crop but lay elsewhere.
    """
    assert decision.chosen is not None
    centre = decision.hypotheses[decision.chosen].centre
    lifted = decision.lifted
    confident = lifted.scores >= config.expansion_min_score
    near = np.linalg.norm(lifted.points - centre, axis=1) <= config.expansion_radius
    refused = int((confident & ~near).sum())
    views: dict[int, int] = {}
    for i in np.flatnonzero(confident & near)[np.argsort(-lifted.scores[confident & near])]:
        views.setdefault(int(lifted.frames[i]), int(i))
    best = sorted(views.values(), key=lambda i: -lifted.scores[i])[: config.expansion_views]
    return [(int(lifted.frames[i]), lifted.boxes[i]) for i in best], refused


def _decide_once(
    response: QueryResponse,
    *,
    poses: ClipPoses,
    depth: DepthSource,
    config: ConsensusConfig,
    crop: tuple[int, np.ndarray] | None,
    read_image: Callable[[int], np.ndarray] | None,
    score_boxes: BoxScorer | None,
    agreement: BoxAgreement | None,
    learn: PlaceLearner | None,
) -> ClipDecision:
    """One decision on one set of scores (:func:`decide`'s arguments; distances in the
    poses' units)."""
    lifted = lift_candidates(response, poses, depth, config, read_image, agreement)
    first = int(response.frames[0]) if response.frames.size else 0
    hyps = find_hypotheses(
        lifted.points,
        lifted.scores,
        lifted.frames,
        config,
        sigmas=lifted.sigmas,
        frame_range=(first, response.query_frame),
    )
    lifted_crop = lift_crop(crop, poses, depth)
    anchor = None if lifted_crop is None else lifted_crop[0]
    chosen = _prefer_crop(hyps, anchor, config)
    candidates = hyps
    checked = None
    if lifted_crop is not None and config.crop_colour > 0:
        assert crop is not None  # lifted
        if config.presence == "classifier" and learn is not None:
            checked = _crop_place_learnt(response, lifted_crop, crop, poses, config, learn)
        if checked is None and agreement is not None:
            checked = _crop_place_colours(
                response, lifted_crop, int(crop[0]), poses, config, agreement
            )
    if checked is not None:
        assert lifted_crop is not None  # checked
        looked, place = checked
        if looked and place is None:
            # the crop's place was seen without the object before the query frame: it was
            # put there later, and what gathers there is something else
            chosen = None
            candidates = [
                h for h in hyps if np.linalg.norm(h.centre - lifted_crop[0]) > config.crop_radius
            ]
        elif place is not None and chosen is None:
            return _at_crop_place(response, place, hyps, anchor, lifted, config)
    elif chosen is None and lifted_crop is not None and config.redetect and score_boxes:
        confirmed = _crop_place_seen(response, lifted_crop, poses, config, score_boxes)
        if confirmed is not None:
            return _at_crop_place(response, confirmed, hyps, anchor, lifted, config)
    rule: Rule = "crop_cluster"
    if chosen is None:
        chosen = choose_hypothesis(_not_emptied(candidates, response, poses, config), config)
        rule = "recent"

    def empty(reason: str) -> ClipDecision:
        _, scores = response.candidates()
        reason += f" (best score {float(scores.max()) if scores.size else 0.0:.2f})"
        note = "; ".join(n for n in (response.note, reason) if n)
        out = dataclasses.replace(response, selected=[], strategy="consensus", note=note)
        return ClipDecision(out, hyps, None, anchor, lifted, reason)

    if chosen is None:
        if lifted.considered == 0:
            return empty(
                f"no candidate scores at least the consensus min_score {config.min_score:g}"
            )
        if lifted.points.shape[0] == 0:
            why = "no pose" if lifted.no_pose == lifted.considered else "no depth"
            return empty(f"no candidate could be lifted to 3D ({why})")
        return empty(
            f"no hypothesis is seen in {config.min_frames} frames or more with a view scoring "
            f"at least {config.min_best_score:g}"
        )
    run = last_run(chosen.frames, config.max_gap)
    members = chosen.members[np.isin(lifted.frames[chosen.members], run)]
    selected = []
    for frame in run.tolist():
        here = members[lifted.frames[members] == frame]
        box = fuse_boxes(lifted.boxes[here], lifted.scores[here], config.fuse_iou)
        selected.append(SelectedFrame(int(frame), box4(box), float(lifted.scores[here].max())))
    out = dataclasses.replace(
        response, selected=selected, strategy="consensus", place=tuple(chosen.centre)
    )
    if config.redetect and score_boxes is not None:
        out = _redetect(out, chosen, members, lifted, poses, config, score_boxes)
    index = next(i for i, h in enumerate(hyps) if h is chosen)
    log.debug(
        "%s: hypothesis %d of %d (support %.2f, %d frames), %d response frames",
        response.query_id,
        index,
        len(hyps),
        chosen.support,
        chosen.frames.size,
        len(selected),
    )
    return ClipDecision(out, hyps, index, anchor, lifted, rule=rule)
