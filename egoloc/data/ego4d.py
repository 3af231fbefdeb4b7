"""Ego4D Visual Queries files: typed records, loaders and writers.

The files (``shared/docs/FORMATS.md`` describes them; the real files win where they differ):
VQ2D annotations (``vq_*.json``), VQ3D annotations and templates (``vq3d_*.json``), the
VQ3D-to-VQ2D query mapping, per-scan fisheye intrinsics and reference-rendering lists.

Conventions (this module owns them):

* A query is identified by a :class:`QueryKey` ``(clip_uid, annotation_index, qset_id)``:
  ``annotation_index`` is the index in the clip's ``annotations`` list *including* the empty
  ``{}`` placeholders of VQ3D files, ``qset_id`` the query-set key (``"1"``, ``"2"``, ...).
  Clip uids are unique within a file.
* Image boxes become :class:`FrameBox` ``x1, y1, x2, y2`` (float pixels of the original
  frame) at the loader; :meth:`FrameBox.to_ego4d` converts back to Ego4D's
  ``x, y, width, height`` (top-left corner and size).
* 3D boxes (:class:`Box3D`) stay in the scan's annotation frame, as in the files;
  :attr:`Box3D.center_scan` is the centre in the scan frame
  (:func:`egoloc.geometry.pose.annotation_to_scan`).
* A query set that carries none of ``object_title``, ``3d_annotation_1``, ``3d_annotation_2``
  is unannotated (the test template's ``{}``): its boxes are ``None``. One that carries any of
  them must carry both boxes.
* Predictions (:class:`Prediction`) are written into, and read from, the query sets of a VQ3D
  file under the keys in :data:`PREDICTION_KEYS`; nothing else of the file is touched.
* Every bad input raises :class:`egoloc.errors.InputError` naming the file and the field path,
  e.g. ``videos[3].clips[0].annotations[2].query_sets['1'].visual_crop``.
"""

from __future__ import annotations

import copy
import logging
import math
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from egoloc.errors import InputError
from egoloc.geometry.camera import Camera
from egoloc.geometry.pose import annotation_to_scan
from egoloc.utils.io import atomic_write, read_json, write_json

logger = logging.getLogger("egoloc.data.ego4d")

PathLike = str | os.PathLike[str]

WORLD_KEY = "pred_3d_vec_world"
QUERY_KEY = "pred_3d_vec_query_frame"
QUERY_KEY_OFFICIAL = "pred_3d_vec"  # the same vector, under the name the Ego4D evaluator reads
POSE_KEY = "query_frame_pose"
PREDICTION_KEYS = (WORLD_KEY, QUERY_KEY, QUERY_KEY_OFFICIAL, POSE_KEY)
_VQ3D_ANNOTATION_KEYS = ("object_title", "3d_annotation_1", "3d_annotation_2")
_POSE_TOL = 1e-3  # rotation orthonormality accepted in a pose read from JSON


class QueryKey(NamedTuple):
    """One query set of a VQ2D or VQ3D file."""

    clip_uid: str
    annotation_index: int
    qset_id: str

    def __str__(self) -> str:
        return f"clip {self.clip_uid} annotation {self.annotation_index} query set {self.qset_id}"


# ----------------------------------------------------------------------------- field checks


def _field(parent: str, key: str | int) -> str:
    if isinstance(key, int):
        return f"{parent}[{key}]"
    if re.fullmatch(r"\w+", key) and not key.isdigit():
        return f"{parent}.{key}" if parent else key
    return f"{parent}[{key!r}]"


def _get(obj: Mapping[str, Any], key: str, source: PathLike, parent: str, expected: str) -> Any:
    if key not in obj:
        raise InputError(source, _field(parent, key), expected + " (missing)")
    return obj[key]


def _dict(value: Any, source: PathLike, field: str | None, expected: str = "an object") -> dict:
    if not isinstance(value, dict):
        raise InputError(source, field, expected, value)
    return value


def _list(value: Any, source: PathLike, field: str, expected: str = "a list") -> list:
    if not isinstance(value, list):
        raise InputError(source, field, expected, value)
    return value


def _str(value: Any, source: PathLike, field: str) -> str:
    if not isinstance(value, str) or not value:
        raise InputError(source, field, "a non-empty string", value)
    return value


def _int(value: Any, source: PathLike, field: str, minimum: int | None = 0) -> int:
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int):
        raise InputError(source, field, "an integer", value)
    if minimum is not None and value < minimum:
        raise InputError(source, field, f"an integer >= {minimum}", value)
    return value


def _float(value: Any, source: PathLike, field: str, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(source, field, "a finite number", value)
    if positive and value <= 0:
        raise InputError(source, field, "a positive number", value)
    return float(value)


def _xyz(value: Any, source: PathLike, field: str, positive: bool = False) -> np.ndarray:
    value = _dict(value, source, field, "an object {x, y, z}")
    return np.array(
        [
            _float(_get(value, a, source, field, "a number"), source, _field(field, a), positive)
            for a in "xyz"
        ]
    )


def _readonly(values: Any, shape: tuple[int, ...], source: str, field: str) -> np.ndarray:
    """``values`` as a read-only float64 array of ``shape``, all finite; else InputError."""
    try:
        arr = np.array(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(source, field, f"numbers of shape {shape}", values) from None
    if arr.shape != shape:
        raise InputError(source, field, f"numbers of shape {shape}", values)
    if not np.all(np.isfinite(arr)):
        raise InputError(source, field, "finite numbers", values)
    arr.setflags(write=False)
    return arr


# ----------------------------------------------------------------------------- walking a file


@dataclass(frozen=True)
class _Site:
    """One query set of a file, with its surroundings and its field path."""

    key: QueryKey
    video: dict
    video_field: str
    annotation: dict
    annotation_field: str
    qset: dict
    field: str


@dataclass(frozen=True)
class _Walk:
    split: str | None
    clips: list[tuple[dict, str, dict, str]]  # (video, its field path, clip, its field path)
    sites: list[_Site]
    n_placeholders: int


def _walk(raw: Any, source: PathLike) -> _Walk:
    """Check the ``videos / clips / annotations / query_sets`` nesting and list its query sets."""
    raw = _dict(raw, source, None, "a JSON object with a 'videos' list")
    videos = _list(_get(raw, "videos", source, "", "a list of videos"), source, "videos")
    splits: set[str] = set()
    clips: list[tuple[dict, str, dict, str]] = []
    sites: list[_Site] = []
    seen: set[str] = set()
    n_placeholders = 0
    for vi, video in enumerate(videos):
        vfield = _field("videos", vi)
        video = _dict(video, source, vfield)
        _str(_get(video, "video_uid", source, vfield, "a video uid"), source, vfield + ".video_uid")
        if "split" in video:
            splits.add(_str(video["split"], source, vfield + ".split"))
        vclips = _list(_get(video, "clips", source, vfield, "a list"), source, vfield + ".clips")
        for ci, clip in enumerate(vclips):
            cfield = _field(vfield + ".clips", ci)
            clip = _dict(clip, source, cfield)
            uid = _get(clip, "clip_uid", source, cfield, "a clip uid")
            uid = _str(uid, source, cfield + ".clip_uid")
            if uid in seen:
                raise InputError(source, cfield + ".clip_uid", "clip uids unique in the file", uid)
            seen.add(uid)
            clips.append((video, vfield, clip, cfield))
            afield = cfield + ".annotations"
            annotations = _list(_get(clip, "annotations", source, cfield, "a list"), source, afield)
            for ai, annotation in enumerate(annotations):
                field = _field(afield, ai)
                annotation = _dict(annotation, source, field)
                if not annotation:
                    n_placeholders += 1
                    continue
                qfield = field + ".query_sets"
                expected = "an object of query sets (or an empty {} placeholder annotation)"
                qsets = _dict(
                    _get(annotation, "query_sets", source, field, expected), source, qfield
                )
                for qset_id, qset in qsets.items():
                    sfield = _field(qfield, qset_id)
                    qset = _dict(qset, source, sfield, "a query set object")
                    key = QueryKey(uid, ai, qset_id)
                    sites.append(_Site(key, video, vfield, annotation, field, qset, sfield))
    if len(splits) > 1:
        raise InputError(source, "videos[].split", "one split for the whole file", sorted(splits))
    split = splits.pop() if splits else None
    return _Walk(split, clips, sites, n_placeholders)


def _source_of(data: PathLike | Mapping[str, Any]) -> tuple[Any, PathLike | str, Path | None]:
    """(raw JSON, name for messages, path or None) of a path or an already-read JSON object."""
    if isinstance(data, Mapping):
        return data, "<in-memory JSON>", None
    return read_json(data), data, Path(data)


# ----------------------------------------------------------------------------- VQ2D


@dataclass(frozen=True)
class FrameBox:
    """An image box of one clip frame, ``x1, y1, x2, y2`` in original pixels.

    Attributes:
        frame_number: clip frame number (0-based, 5 fps).
        x1, y1, x2, y2: corners; ``x2 > x1`` and ``y2 > y1`` (may reach slightly outside
            the image, as in the annotations).
        rotation: the annotation tool's box rotation, degrees (0 almost everywhere).
        original_width, original_height: size of the original video frame, pixels.
        video_frame_number: the frame number in the source video, if the file has it.
    """

    frame_number: int
    x1: float
    y1: float
    x2: float
    y2: float
    original_width: int
    original_height: int
    rotation: float = 0.0
    video_frame_number: int | None = None

    def __post_init__(self) -> None:
        if not (self.x2 > self.x1 and self.y2 > self.y1):
            raise InputError(
                "FrameBox", None, "x2 > x1 and y2 > y1", (self.x1, self.y1, self.x2, self.y2)
            )

    @property
    def xyxy(self) -> np.ndarray:
        """``[x1, y1, x2, y2]``, shape ``(4,)`` float64."""
        return np.array([self.x1, self.y1, self.x2, self.y2], dtype=np.float64)

    @property
    def width(self) -> float:
        """``x2 - x1``, pixels."""
        return self.x2 - self.x1

    @property
    def height(self) -> float:
        """``y2 - y1``, pixels."""
        return self.y2 - self.y1

    @classmethod
    def from_ego4d(cls, data: Any, source: PathLike, field: str) -> FrameBox:
        """Parse an Ego4D box ``{frame_number, x, y, width, height, ...}``."""
        data = _dict(data, source, field, "a box object {frame_number, x, y, width, height}")

        def num(key: str, positive: bool = False) -> float:
            value = _get(data, key, source, field, "a number")
            return _float(value, source, _field(field, key), positive)

        def integer(key: str, minimum: int) -> int:
            value = _get(data, key, source, field, "an integer")
            return _int(value, source, _field(field, key), minimum)

        x, y = num("x"), num("y")
        width, height = num("width", positive=True), num("height", positive=True)
        vfn = data.get("video_frame_number")
        return cls(
            frame_number=integer("frame_number", 0),
            x1=x,
            y1=y,
            x2=x + width,
            y2=y + height,
            original_width=integer("original_width", 1),
            original_height=integer("original_height", 1),
            rotation=_float(data.get("rotation", 0.0), source, _field(field, "rotation")),
            video_frame_number=(
                None if vfn is None else _int(vfn, source, _field(field, "video_frame_number"))
            ),
        )

    def to_ego4d(self) -> dict[str, Any]:
        """The Ego4D form ``{frame_number, x, y, width, height, rotation, original_width,
        original_height[, video_frame_number]}``."""
        out: dict[str, Any] = {
            "frame_number": self.frame_number,
            "x": self.x1,
            "y": self.y1,
            "width": self.width,
            "height": self.height,
            "rotation": self.rotation,
            "original_width": self.original_width,
            "original_height": self.original_height,
        }
        if self.video_frame_number is not None:
            out["video_frame_number"] = self.video_frame_number
        return out


@dataclass(frozen=True)
class ClipInfo:
    """A clip of a VQ2D or VQ3D file: what the file says about it (``None`` where absent).

    Attributes:
        clip_uid, video_uid: identifiers.
        n_annotations: length of the clip's ``annotations`` list, placeholders included.
        scan_uid: the video's Matterport scan (VQ3D files).
        fps: ``clip_fps`` (5.0 in Ego4D: frame numbers index a 5 fps clip).
        clip_start_frame ... source_clip_uid: the clip's position in its source video.
    """

    clip_uid: str
    video_uid: str
    n_annotations: int = 0
    scan_uid: str | None = None
    fps: float | None = None
    clip_start_frame: int | None = None
    clip_end_frame: int | None = None
    clip_start_sec: float | None = None
    clip_end_sec: float | None = None
    video_start_frame: int | None = None
    video_end_frame: int | None = None
    video_start_sec: float | None = None
    video_end_sec: float | None = None
    source_clip_uid: str | None = None

    @classmethod
    def from_ego4d(
        cls, video: dict, video_field: str, clip: dict, field: str, source: PathLike
    ) -> ClipInfo:
        """Parse a clip object (and its video's ``video_uid`` / ``scan_uid``)."""
        values: dict[str, Any] = {}
        for attr, (key, parse) in _CLIP_FIELDS.items():
            if clip.get(key) is not None:
                values[attr] = parse(clip[key], source, _field(field, key))
        scan = video.get("scan_uid")
        return cls(
            clip_uid=clip["clip_uid"],
            video_uid=video["video_uid"],
            n_annotations=len(clip["annotations"]),
            scan_uid=None if scan is None else _str(scan, source, video_field + ".scan_uid"),
            **values,
        )

    def to_ego4d(self) -> dict[str, Any]:
        """The clip-level keys of an Ego4D clip object (those that are not ``None``)."""
        out: dict[str, Any] = {"clip_uid": self.clip_uid}
        for attr, (key, _) in _CLIP_FIELDS.items():
            if getattr(self, attr) is not None:
                out[key] = getattr(self, attr)
        return out


# ClipInfo attribute -> (key in the file, parser)
_CLIP_FIELDS = {
    "fps": ("clip_fps", _float),
    "clip_start_frame": ("clip_start_frame", _int),
    "clip_end_frame": ("clip_end_frame", _int),
    "clip_start_sec": ("clip_start_sec", _float),
    "clip_end_sec": ("clip_end_sec", _float),
    "video_start_frame": ("video_start_frame", _int),
    "video_end_frame": ("video_end_frame", _int),
    "video_start_sec": ("video_start_sec", _float),
    "video_end_sec": ("video_end_sec", _float),
    "source_clip_uid": ("source_clip_uid", _str),
}


def _clip_infos(walk: _Walk, source: PathLike) -> dict[str, ClipInfo]:
    infos = (ClipInfo.from_ego4d(v, vf, c, cf, source) for v, vf, c, cf in walk.clips)
    return {info.clip_uid: info for info in infos}


def _annotation_uid(site: _Site, source: PathLike) -> str | None:
    uid = site.annotation.get("annotation_uid")
    return None if uid is None else _str(uid, source, site.annotation_field + ".annotation_uid")


@dataclass(frozen=True)
class VQ2DQuery:
    """One VQ2D query set.

    Attributes:
        key: where it is in its file.
        video_uid: the source video.
        query_frame: clip frame of the query; the search window is ``[0, query_frame)``.
        visual_crop: the box showing the object.
        response_track: the object's last appearance before the query frame, one box a frame
            (empty in test files).
        object_title: the object's name (``None`` in test files).
        annotation_uid: the annotation's uid (test files only).
        is_valid: the annotators' validity flag.
    """

    key: QueryKey
    video_uid: str
    query_frame: int
    visual_crop: FrameBox
    response_track: tuple[FrameBox, ...] = ()
    object_title: str | None = None
    annotation_uid: str | None = None
    is_valid: bool = True

    def to_ego4d(self) -> dict[str, Any]:
        """The Ego4D query-set object (``response_track`` and ``object_title`` when known)."""
        out: dict[str, Any] = {
            "is_valid": self.is_valid,
            "query_frame": self.query_frame,
            "visual_crop": self.visual_crop.to_ego4d(),
        }
        if self.object_title is not None:
            out["object_title"] = self.object_title
        if self.response_track:
            out["response_track"] = [b.to_ego4d() for b in self.response_track]
        return out


def _parse_vq2d_query(site: _Site, source: PathLike) -> VQ2DQuery:
    q, f = site.qset, site.field
    if not q:
        raise InputError(source, f, "a query set with query_frame and visual_crop", q)
    track = _list(q.get("response_track", []), source, f + ".response_track")
    title = q.get("object_title")
    is_valid = q.get("is_valid", True)
    if not isinstance(is_valid, bool):
        raise InputError(source, f + ".is_valid", "true or false", is_valid)
    return VQ2DQuery(
        key=site.key,
        video_uid=site.video["video_uid"],
        query_frame=_int(
            _get(q, "query_frame", source, f, "an integer"), source, f + ".query_frame"
        ),
        visual_crop=FrameBox.from_ego4d(
            _get(q, "visual_crop", source, f, "a box"), source, f + ".visual_crop"
        ),
        response_track=tuple(
            FrameBox.from_ego4d(b, source, _field(f + ".response_track", i))
            for i, b in enumerate(track)
        ),
        object_title=None if title is None else _str(title, source, f + ".object_title"),
        annotation_uid=_annotation_uid(site, source),
        is_valid=is_valid,
    )


@dataclass(frozen=True, eq=False)
class VQ2DFile:
    """A loaded VQ2D file.

    Attributes:
        path: the file.
        split: the videos' ``split`` (``None`` when the file has none).
        queries: the query sets, in file order (invalid ones skipped unless asked for).
        clips: every clip of the file, by uid, in file order.
        raw: the JSON as read.
        n_invalid: query sets skipped because ``is_valid`` is false.
    """

    path: Path
    split: str | None
    queries: list[VQ2DQuery]
    clips: dict[str, ClipInfo]
    raw: dict
    n_invalid: int = 0

    @cached_property
    def by_key(self) -> dict[QueryKey, VQ2DQuery]:
        """The queries by key."""
        return {q.key: q for q in self.queries}

    @cached_property
    def _by_clip(self) -> dict[str, list[VQ2DQuery]]:
        out: dict[str, list[VQ2DQuery]] = {uid: [] for uid in self.clips}
        for q in self.queries:
            out[q.key.clip_uid].append(q)
        return out

    def by_clip(self, clip_uid: str) -> list[VQ2DQuery]:
        """The queries of one clip, in file order (empty for a clip not in the file)."""
        return list(self._by_clip.get(clip_uid, []))


def load_vq2d(path: PathLike, include_invalid: bool = False) -> VQ2DFile:
    """Load a VQ2D annotation file (train/val with response tracks, or a test file).

    Args:
        path: the JSON file.
        include_invalid: keep query sets whose ``is_valid`` is false (they are then parsed
            like the others and must be complete).

    Returns:
        The parsed file.
    """
    raw = read_json(path)
    walk = _walk(raw, path)
    queries: list[VQ2DQuery] = []
    n_invalid = 0
    for site in walk.sites:
        if not include_invalid and site.qset.get("is_valid", True) is False:
            n_invalid += 1
            continue
        queries.append(_parse_vq2d_query(site, path))
    if n_invalid:
        logger.info("%s: skipped %d query sets marked is_valid=false", path, n_invalid)
    clips = _clip_infos(walk, path)
    return VQ2DFile(Path(path), walk.split, queries, clips, raw, n_invalid)


# ----------------------------------------------------------------------------- VQ3D


@dataclass(frozen=True, eq=False)
class Box3D:
    """A 3D box of a VQ3D annotation, in the scan's annotation frame.

    Attributes:
        center: box centre, shape ``(3,)``, metres, annotation frame.
        rotation: Euler angles ``(x, y, z)``, radians, shape ``(3,)``.
        size: full side lengths, shape ``(3,)``, metres, all positive.
    """

    center: np.ndarray
    rotation: np.ndarray
    size: np.ndarray

    def __post_init__(self) -> None:
        for name in ("center", "rotation", "size"):
            object.__setattr__(self, name, _readonly(getattr(self, name), (3,), "Box3D", name))
        if np.any(self.size <= 0):
            raise InputError("Box3D", "size", "positive sizes", self.size.tolist())

    @property
    def center_scan(self) -> np.ndarray:
        """The centre in the scan frame, shape ``(3,)``."""
        return annotation_to_scan(self.center)

    @property
    def diagonal(self) -> float:
        """Length of the box diagonal, ``||size||``, metres."""
        return float(np.linalg.norm(self.size))

    @classmethod
    def from_ego4d(cls, data: Any, source: PathLike, field: str) -> Box3D:
        """Parse ``{position: {x,y,z}, rotation: {x,y,z}, dimension: {x,y,z}}``."""
        data = _dict(data, source, field, "a 3D box {position, rotation, dimension}")

        def xyz(key: str, positive: bool = False) -> np.ndarray:
            value = _get(data, key, source, field, "an object {x, y, z}")
            return _xyz(value, source, _field(field, key), positive)

        return cls(xyz("position"), xyz("rotation"), xyz("dimension", positive=True))

    def to_ego4d(self) -> dict[str, dict[str, float]]:
        """The Ego4D form ``{position, rotation, dimension}``."""

        def xyz(v: np.ndarray) -> dict[str, float]:
            return {a: float(c) for a, c in zip("xyz", v, strict=True)}

        return {
            "position": xyz(self.center),
            "rotation": xyz(self.rotation),
            "dimension": xyz(self.size),
        }


@dataclass(frozen=True, eq=False)
class VQ3DQuery:
    """One VQ3D query set.

    Attributes:
        key: where it is in its file.
        video_uid, scan_uid: the video and its Matterport scan.
        object_title: the object's name (``None`` when unannotated).
        box1, box2: the two independent 3D boxes (``None`` in an unannotated template).
        annotation_uid: the annotation's uid (test files only).
    """

    key: QueryKey
    video_uid: str
    scan_uid: str
    object_title: str | None = None
    box1: Box3D | None = None
    box2: Box3D | None = None
    annotation_uid: str | None = None

    def __post_init__(self) -> None:
        if (self.box1 is None) != (self.box2 is None):
            raise InputError("VQ3DQuery", str(self.key), "both 3D boxes or neither")
        if self.box1 is None and self.object_title is not None:
            raise InputError("VQ3DQuery", str(self.key), "an object_title only with 3D boxes")

    @property
    def is_annotated(self) -> bool:
        """Whether the query has its two 3D boxes (ground truth)."""
        return self.box1 is not None and self.box2 is not None

    def to_ego4d(self) -> dict[str, Any]:
        """The Ego4D query-set object (``{}`` when unannotated)."""
        out: dict[str, Any] = {}
        if self.object_title is not None:
            out["object_title"] = self.object_title
        if self.box1 is not None and self.box2 is not None:  # both or neither
            out["3d_annotation_1"] = self.box1.to_ego4d()
            out["3d_annotation_2"] = self.box2.to_ego4d()
        return out


def _parse_vq3d_query(site: _Site, source: PathLike) -> VQ3DQuery:
    q, f = site.qset, site.field
    boxes: list[Box3D | None] = [None, None]
    title = None
    if any(k in q for k in _VQ3D_ANNOTATION_KEYS):
        for i, name in enumerate(("3d_annotation_1", "3d_annotation_2")):
            expected = "both 3D boxes in an annotated query set"
            boxes[i] = Box3D.from_ego4d(_get(q, name, source, f, expected), source, _field(f, name))
        if q.get("object_title") is not None:
            title = _str(q["object_title"], source, f + ".object_title")
    video, vfield = site.video, site.video_field
    scan = _get(video, "scan_uid", source, vfield, "a scan uid")
    return VQ3DQuery(
        key=site.key,
        video_uid=video["video_uid"],
        scan_uid=_str(scan, source, vfield + ".scan_uid"),
        object_title=title,
        box1=boxes[0],
        box2=boxes[1],
        annotation_uid=_annotation_uid(site, source),
    )


@dataclass(frozen=True, eq=False)
class VQ3DFile:
    """A loaded VQ3D file (annotations, or an unannotated template).

    Attributes:
        path: the file (``None`` when parsed from JSON in memory).
        split: the videos' ``split``.
        queries: every query set, in file order.
        clips: every clip, by uid, in file order (``n_annotations`` counts placeholders).
        raw: the JSON as read.
        n_placeholders: empty ``{}`` annotations (kept in ``raw``, counted in indices).
    """

    path: Path | None
    split: str | None
    queries: list[VQ3DQuery]
    clips: dict[str, ClipInfo]
    raw: dict
    n_placeholders: int = 0

    @cached_property
    def by_key(self) -> dict[QueryKey, VQ3DQuery]:
        """The queries by key."""
        return {q.key: q for q in self.queries}

    @property
    def n_annotations(self) -> int:
        """Annotations of all clips, placeholders included."""
        return sum(c.n_annotations for c in self.clips.values())


def load_vq3d(data: PathLike | Mapping[str, Any]) -> VQ3DFile:
    """Load a VQ3D annotation file or template (a path, or JSON already read).

    Args:
        data: the JSON file, or its parsed content.

    Returns:
        The parsed file; placeholders and every key stay in ``raw``.
    """
    raw, source, path = _source_of(data)
    walk = _walk(raw, source)
    queries = [_parse_vq3d_query(site, source) for site in walk.sites]
    clips = _clip_infos(walk, source)
    return VQ3DFile(path, walk.split, queries, clips, raw, walk.n_placeholders)


# ----------------------------------------------------------------------------- writers


def _assemble(
    clips: Iterable[tuple[ClipInfo, list[tuple[QueryKey, str | None, dict[str, Any]]]]],
    split: str,
    header: Mapping[str, Any],
    source: PathLike,
) -> dict[str, Any]:
    """Build the ``videos`` nesting from clips and their query sets (key, annotation uid,
    query-set object); missing annotation indices become ``{}`` placeholders."""
    videos: dict[str, dict[str, Any]] = {}
    for info, qsets in clips:
        video = videos.setdefault(
            info.video_uid, {"video_uid": info.video_uid, "split": split, "clips": []}
        )
        if info.scan_uid is not None:
            if video.setdefault("scan_uid", info.scan_uid) != info.scan_uid:
                raise InputError(source, f"video {info.video_uid}", "one scan_uid per video")
        n = max([info.n_annotations] + [k.annotation_index + 1 for k, _, _ in qsets])
        annotations: list[dict[str, Any]] = [{} for _ in range(n)]
        for key, uid, qset in qsets:
            annotation = annotations[key.annotation_index]
            if key.qset_id in annotation.get("query_sets", {}):
                raise InputError(source, str(key), "each query once")
            annotation.setdefault("query_sets", {})[key.qset_id] = qset
            if uid is not None:
                annotation["annotation_uid"] = uid
        video["clips"].append({**info.to_ego4d(), "annotations": annotations})
    return {**header, "videos": list(videos.values())}


def _group(queries: Iterable[Any]) -> dict[str, list[Any]]:
    out: dict[str, list[Any]] = {}
    for q in queries:
        out.setdefault(q.key.clip_uid, []).append(q)
    return out


def write_vq2d(
    path: PathLike,
    queries: Sequence[VQ2DQuery],
    clips: Mapping[str, ClipInfo],
    split: str,
    description: str = "VQ2D annotations",
) -> None:
    """Write a VQ2D file that :func:`load_vq2d` reads back (atomically).

    Args:
        path: output JSON.
        queries: the query sets; each one's clip must be in ``clips``.
        clips: the clips, in the order they are written (clips without queries included).
        split: the ``split`` of every video.
        description: the file's ``description``.
    """
    by_clip = _group(queries)
    missing = sorted(set(by_clip) - set(clips))
    if missing:
        raise InputError(path, "clips", "a ClipInfo for every query's clip", missing)
    for q in queries:
        if clips[q.key.clip_uid].video_uid != q.video_uid:
            raise InputError(path, str(q.key), "the video_uid of its clip", q.video_uid)
    entries = (
        (info, [(q.key, q.annotation_uid, q.to_ego4d()) for q in by_clip.get(uid, [])])
        for uid, info in clips.items()
    )
    header = {"version": "1", "description": description}
    write_json(path, _assemble(entries, split, header, path))


def write_vq3d(
    path: PathLike,
    queries: Sequence[VQ3DQuery],
    split: str,
    description: str = "VQ3D annotations",
) -> None:
    """Write a VQ3D file (annotations, or a template when the boxes are ``None``) that
    :func:`load_vq3d` reads back (atomically). Clips appear in the order of their first query;
    gaps in annotation indices become ``{}`` placeholders.

    Args:
        path: output JSON.
        queries: the query sets.
        split: the ``split`` of every video.
        description: the file's ``description``.
    """
    by_clip = _group(queries)
    for qs in by_clip.values():
        odd = next(
            (q for q in qs if (q.video_uid, q.scan_uid) != (qs[0].video_uid, qs[0].scan_uid)), None
        )
        if odd is not None:
            raise InputError(path, str(odd.key), "the video_uid and scan_uid of its clip's queries")
    entries = (
        (
            ClipInfo(uid, qs[0].video_uid, scan_uid=qs[0].scan_uid),
            [(q.key, q.annotation_uid, q.to_ego4d()) for q in qs],
        )
        for uid, qs in by_clip.items()
    )
    header = {"version": "1", "description": description}
    write_json(path, _assemble(entries, split, header, path))


# ----------------------------------------------------------------------------- mapping


def load_mapping(path: PathLike) -> dict[QueryKey, QueryKey]:
    """Load the VQ3D-to-VQ2D query mapping.

    The file is ``{video_uid: {clip_uid: {vq3d_annotation_index: {vq3d_qset_id:
    {"ai": vq2d_annotation_index, "qset_id": vq2d_qset_id}}}}}``; placeholders map to ``{}``.

    Returns:
        VQ3D query key -> VQ2D query key (same clip).
    """
    raw = _dict(read_json(path), path, None, "an object keyed by video uid")
    out: dict[QueryKey, QueryKey] = {}
    for video_uid, clips in raw.items():
        clips = _dict(clips, path, _field("", video_uid), "an object keyed by clip uid")
        for clip_uid, indices in clips.items():
            cfield = _field(_field("", video_uid), clip_uid)
            indices = _dict(indices, path, cfield, "an object keyed by annotation index")
            for ai, qsets in indices.items():
                afield = _field(cfield, ai)
                if not ai.isdigit():
                    raise InputError(path, afield, "an annotation index (digits)", ai)
                qsets = _dict(qsets, path, afield, "an object keyed by query-set id")
                for qset_id, target in qsets.items():
                    tfield = _field(afield, qset_id)
                    target = _dict(target, path, tfield, 'an object {"ai", "qset_id"}')
                    tai = _get(target, "ai", path, tfield, "an annotation index")
                    tq = _get(target, "qset_id", path, tfield, "a query-set id")
                    out[QueryKey(clip_uid, int(ai), qset_id)] = QueryKey(
                        clip_uid,
                        _int(tai, path, tfield + ".ai"),
                        _str(tq, path, tfield + ".qset_id"),
                    )
    return out


def link_vq3d_to_vq2d(
    vq3d: VQ3DFile, vq2d: VQ2DFile, mapping: Mapping[QueryKey, QueryKey]
) -> list[tuple[VQ3DQuery, VQ2DQuery]]:
    """Pair every VQ3D query with its VQ2D query (visual crop, query frame), in VQ3D order.

    Raises:
        InputError: a VQ3D query without a mapping entry, or whose VQ2D query is not in the
            VQ2D file (or was skipped as invalid).
    """
    pairs = []
    source = vq3d.path or "VQ3D file"
    for q3 in vq3d.queries:
        if q3.key not in mapping:
            raise InputError(source, str(q3.key), "an entry in the VQ3D-to-VQ2D mapping")
        target = mapping[q3.key]
        if target not in vq2d.by_key:
            expected = f"its mapped VQ2D query ({target}) among the valid queries"
            raise InputError(vq2d.path, str(q3.key), expected)
        pairs.append((q3, vq2d.by_key[target]))
    return pairs


# ----------------------------------------------------------------------------- predictions


def _check_pose(pose: np.ndarray, source: str, field: str) -> None:
    R = pose[:3, :3]
    rigid = (
        np.allclose(pose[3], [0.0, 0.0, 0.0, 1.0], atol=_POSE_TOL)
        and np.abs(R.T @ R - np.eye(3)).max() < _POSE_TOL
        and np.linalg.det(R) > 0
    )
    if not rigid:
        raise InputError(source, field, "a rigid 4x4 camera-to-scan pose", pose.tolist())


@dataclass(frozen=True, eq=False)
class Prediction:
    """A VQ3D prediction for one query.

    Attributes:
        world: object centre in the scan frame, shape ``(3,)``, metres; ``None`` when there
            is no estimate.
        query: object centre in the query frame's camera coordinates (x right, y down,
            z forward), shape ``(3,)``; ``None`` when the query frame has no pose.
        query_pose: the camera-to-scan pose ``T_scan_cam`` of the query frame, shape
            ``(4, 4)``; ``None`` when it has none.
    """

    world: np.ndarray | None = None
    query: np.ndarray | None = None
    query_pose: np.ndarray | None = None

    def __post_init__(self) -> None:
        shapes = {"world": (3,), "query": (3,), "query_pose": (4, 4)}
        for name, shape in shapes.items():
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, _readonly(value, shape, "Prediction", name))
        if self.query_pose is not None:
            _check_pose(self.query_pose, "Prediction", "query_pose")

    def to_ego4d(self) -> dict[str, Any]:
        """The query-set keys of a submission; ``pred_3d_vec_world`` is left out when
        ``world`` is ``None`` (the official evaluator tests its presence)."""
        out: dict[str, Any] = {}
        if self.world is not None:
            out[WORLD_KEY] = self.world.tolist()
        query = None if self.query is None else self.query.tolist()
        out[QUERY_KEY] = query
        out[QUERY_KEY_OFFICIAL] = query
        out[POSE_KEY] = None if self.query_pose is None else self.query_pose.tolist()
        return out


def fill_vq3d_template(
    template: PathLike | VQ3DFile,
    predictions: Mapping[QueryKey, Prediction],
    out_path: PathLike,
) -> None:
    """Write a submission: the template (or an annotation file) with predictions filled in.

    The output is a deep copy of the template's JSON in which only the prediction keys
    (:data:`PREDICTION_KEYS`) of query sets change: any present are removed, then those of
    ``predictions`` are written. Order, placeholders and every other key are preserved.
    Written atomically.

    Args:
        template: the VQ3D template or annotation file (a path, or a loaded file).
        predictions: per query key; queries without one are left without prediction keys.
        out_path: the submission JSON.

    Raises:
        InputError: a prediction for a key that is not in the template.
    """
    vq3d = template if isinstance(template, VQ3DFile) else load_vq3d(template)
    raw = copy.deepcopy(vq3d.raw)
    source = vq3d.path or "VQ3D template"
    sites = {s.key: s for s in _walk(raw, source).sites}
    extra = [k for k in predictions if k not in sites]
    if extra:
        raise InputError(
            source,
            str(extra[0]),
            f"predictions only for queries of the template ({len(extra)} are not)",
        )
    for key, site in sites.items():
        for k in PREDICTION_KEYS:
            site.qset.pop(k, None)
        if key in predictions:
            site.qset.update(predictions[key].to_ego4d())
    write_json(out_path, raw)
    logger.info("wrote %d predictions into %s", len(predictions), out_path)


@dataclass(frozen=True, eq=False)
class PredictionFile:
    """The predictions of a submission file.

    Attributes:
        path: the file (``None`` when parsed from JSON in memory).
        split: the videos' ``split``.
        predictions: per query set that has any prediction key.
        invalid: query sets with a malformed field (non-finite, wrong length, not a rigid
            pose) -> the reason; that field is ``None`` in ``predictions``.
        clip_uids: every clip of the file.
    """

    path: Path | None
    split: str | None
    predictions: dict[QueryKey, Prediction]
    invalid: dict[QueryKey, str]
    clip_uids: frozenset[str]


def load_predictions(data: PathLike | Mapping[str, Any]) -> PredictionFile:
    """Read the predictions of a submission (a filled VQ3D template or annotation file).

    The query-frame vector is read from ``pred_3d_vec_query_frame`` when that key is
    present, else from ``pred_3d_vec``. A ``null`` field is no prediction; a malformed one is
    counted in ``invalid`` (with a warning) and treated as no prediction.

    Args:
        data: the JSON file, or its parsed content.
    """
    raw, source, path = _source_of(data)
    walk = _walk(raw, source)
    predictions: dict[QueryKey, Prediction] = {}
    invalid: dict[QueryKey, str] = {}
    for site in walk.sites:
        q = site.qset
        if not any(k in q for k in PREDICTION_KEYS):
            continue
        qkey = QUERY_KEY if QUERY_KEY in q else QUERY_KEY_OFFICIAL
        values: dict[str, Any] = {}
        for name, key, shape in (
            ("world", WORLD_KEY, (3,)),
            ("query", qkey, (3,)),
            ("query_pose", POSE_KEY, (4, 4)),
        ):
            if q.get(key) is None:
                continue
            try:
                values[name] = _readonly(q[key], shape, str(source), _field(site.field, key))
                if name == "query_pose":
                    _check_pose(values[name], str(source), _field(site.field, key))
            except InputError as e:
                values.pop(name, None)
                invalid[site.key] = str(e)
        predictions[site.key] = Prediction(**values)
    if invalid:
        logger.warning(
            "%s: %d query sets have malformed predictions (treated as missing), e.g. %s",
            source,
            len(invalid),
            next(iter(invalid.values())),
        )
    clip_uids = frozenset(c["clip_uid"] for _, _, c, _ in walk.clips)
    return PredictionFile(path, walk.split, predictions, invalid, clip_uids)


# ----------------------------------------------------------------------------- cameras, scans


@dataclass(frozen=True)
class FisheyeIntrinsics:
    """COLMAP ``RADIAL_FISHEYE`` intrinsics of one scan's videos at one resolution.

    Attributes:
        f: focal length, pixels. cx, cy: principal point, pixels.
        k1, k2: radial distortion coefficients. width, height: image size, pixels.
    """

    f: float
    cx: float
    cy: float
    k1: float
    k2: float
    width: int
    height: int

    @property
    def colmap_params(self) -> np.ndarray:
        """``[f, cx, cy, k1, k2]``, shape ``(5,)``, in COLMAP RADIAL_FISHEYE order."""
        return np.array([self.f, self.cx, self.cy, self.k1, self.k2], dtype=np.float64)

    @property
    def camera(self) -> Camera:
        """The same camera as a :class:`~egoloc.geometry.camera.Camera`."""
        return Camera.radial_fisheye(
            self.f, self.cx, self.cy, self.k1, self.k2, self.width, self.height
        )

    def to_ego4d(self) -> dict[str, float]:
        """The file's ``{f, cx, cy, k1, k2}`` (the resolution is the key around it)."""
        return {"f": self.f, "cx": self.cx, "cy": self.cy, "k1": self.k1, "k2": self.k2}


_RESOLUTION = re.compile(r"\s*[(\[]?\s*['\"]?(\d+)['\"]?\s*[,x]\s*['\"]?(\d+)['\"]?\s*[)\]]?\s*")


def _resolution_key(width: int, height: int) -> str:
    return f"('{width}', '{height}')"


def load_intrinsics(path: PathLike) -> dict[str, dict[tuple[int, int], FisheyeIntrinsics]]:
    """Load per-scan intrinsics ``{scan_uid: {"('W', 'H')": {f, cx, cy, k1, k2}}}``.

    Resolution keys are read as two integers (``"('1920', '1080')"``, ``"(1920, 1080)"``,
    ``"1920x1080"`` all work).

    Returns:
        scan uid -> ``(width, height)`` -> intrinsics.
    """
    raw = _dict(read_json(path), path, None, "an object keyed by scan uid")
    out: dict[str, dict[tuple[int, int], FisheyeIntrinsics]] = {}
    for scan, resolutions in raw.items():
        sfield = _field("", scan)
        resolutions = _dict(resolutions, path, sfield, "an object keyed by \"('W', 'H')\"")
        out[scan] = {}
        for key, params in resolutions.items():
            rfield = _field(sfield, key)
            m = _RESOLUTION.fullmatch(key)
            if m is None:
                raise InputError(path, rfield, "a resolution key like \"('1920', '1080')\"", key)
            size = (int(m.group(1)), int(m.group(2)))
            params = _dict(params, path, rfield, "an object {f, cx, cy, k1, k2}")
            values = {
                k: _float(
                    _get(params, k, path, rfield, "a number"), path, _field(rfield, k), k == "f"
                )
                for k in ("f", "cx", "cy", "k1", "k2")
            }
            out[scan][size] = FisheyeIntrinsics(**values, width=size[0], height=size[1])
    return out


def write_intrinsics(path: PathLike, intrinsics: Mapping[str, Iterable[FisheyeIntrinsics]]) -> None:
    """Write per-scan intrinsics in the format :func:`load_intrinsics` reads (atomically)."""
    data = {
        scan: {_resolution_key(c.width, c.height): c.to_ego4d() for c in cams}
        for scan, cams in intrinsics.items()
    }
    write_json(path, data, indent=4)


def load_renderings(path: PathLike) -> list[tuple[str, np.ndarray]]:
    """Load a reference-rendering list: ``name X Y Z`` a line (camera centre, scan frame).

    Blank lines are skipped; names contain no spaces and are unique.

    Returns:
        ``(image name, centre (3,))`` in file order.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise InputError(path, None, "an existing file") from None
    except (IsADirectoryError, UnicodeDecodeError):
        raise InputError(path, None, "a text file of 'name X Y Z' lines") from None
    out: list[tuple[str, np.ndarray]] = []
    seen: set[str] = set()
    for n, line in enumerate(text.splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        field = f"line {n}"
        if len(parts) != 4:
            raise InputError(path, field, "'name X Y Z' (4 fields)", line)
        try:
            centre = np.array([float(v) for v in parts[1:]])
        except ValueError:
            raise InputError(path, field, "three numbers after the name", line) from None
        if not np.all(np.isfinite(centre)):
            raise InputError(path, field, "finite coordinates", line)
        if parts[0] in seen:
            raise InputError(path, field, "each image name once", parts[0])
        seen.add(parts[0])
        out.append((parts[0], centre))
    if not out:
        raise InputError(path, None, "at least one 'name X Y Z' line")
    return out


def write_renderings(path: PathLike, renderings: Iterable[tuple[str, np.ndarray]]) -> None:
    """Write a ``name X Y Z`` list that :func:`load_renderings` reads back (atomically)."""
    with atomic_write(path) as f:
        for name, centre in renderings:
            if not name or any(c.isspace() for c in name):
                raise InputError(path, name, "an image name without spaces")
            x, y, z = (repr(float(v)) for v in np.asarray(centre, dtype=np.float64).reshape(3))
            f.write(f"{name} {x} {y} {z}\n")
