"""VQ3D annotation files and templates (``vq3d_*.json``): their 3D boxes (:class:`Box3D`) and
query sets (:class:`VQ3DQuery`), the loader and the writer."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from egoloc.data.ego4d.fields import (
    PathLike,
    as_object,
    as_str,
    as_xyz,
    field_path,
    readonly_array,
    required,
)
from egoloc.data.ego4d.records import (
    ClipInfo,
    QueryFile,
    QueryKey,
    QuerySite,
    assemble_videos,
    group_by_clip,
    read_source,
    walk_file,
)
from egoloc.errors import InputError
from egoloc.geometry.pose import annotation_to_scan
from egoloc.utils.io import write_json

_VQ3D_ANNOTATION_KEYS = ("object_title", "3d_annotation_1", "3d_annotation_2")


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
            value = readonly_array(getattr(self, name), (3,), "Box3D", name)
            object.__setattr__(self, name, value)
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
        data = as_object(data, source, field, "a 3D box {position, rotation, dimension}")

        def xyz(key: str, positive: bool = False) -> np.ndarray:
            value = required(data, key, source, field, "an object {x, y, z}")
            return as_xyz(value, source, field_path(field, key), positive)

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


def _parse_vq3d_query(site: QuerySite, source: PathLike) -> VQ3DQuery:
    q, f = site.qset, site.field
    boxes: list[Box3D | None] = [None, None]
    title = None
    if any(k in q for k in _VQ3D_ANNOTATION_KEYS):
        for i, name in enumerate(("3d_annotation_1", "3d_annotation_2")):
            expected = "both 3D boxes in an annotated query set"
            box = required(q, name, source, f, expected)
            boxes[i] = Box3D.from_ego4d(box, source, field_path(f, name))
        if q.get("object_title") is not None:
            title = as_str(q["object_title"], source, f + ".object_title")
    video, vfield = site.video, site.video_field
    scan = required(video, "scan_uid", source, vfield, "a scan uid")
    return VQ3DQuery(
        key=site.key,
        video_uid=video["video_uid"],
        scan_uid=as_str(scan, source, vfield + ".scan_uid"),
        object_title=title,
        box1=boxes[0],
        box2=boxes[1],
        annotation_uid=site.annotation_uid(source),
    )


@dataclass(frozen=True, eq=False)
class VQ3DFile(QueryFile[VQ3DQuery]):
    """A loaded VQ3D file, annotations or an unannotated template
    (:class:`~egoloc.data.ego4d.records.QueryFile`: ``queries`` holds every query set, the
    ``n_annotations`` of ``clips`` count the placeholders).

    Attributes:
        n_placeholders: empty ``{}`` annotations (kept in ``raw``, counted in indices).
    """

    n_placeholders: int = 0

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
    raw, source, path = read_source(data)
    walk = walk_file(raw, source)
    queries = [_parse_vq3d_query(site, source) for site in walk.sites]
    clips = walk.clip_infos(source)
    return VQ3DFile(path, walk.split, queries, clips, raw, walk.n_placeholders)


def write_vq3d(
    path: PathLike,
    queries: Sequence[VQ3DQuery],
    split: str,
    clips: Mapping[str, ClipInfo] | None = None,
    header: Mapping[str, Any] | None = None,
) -> None:
    """Write a VQ3D file (annotations, or a template when the boxes are ``None``) that
    :func:`load_vq3d` reads back (atomically). Gaps in annotation indices become ``{}``
    placeholders.

    Args:
        path: output JSON.
        queries: the query sets.
        split: the ``split`` of every video.
        clips: the clips, in the order they are written (clips without queries included; an
            ``n_annotations`` past the last query adds placeholders); default: the clips of
            the queries, in the order of their first query.
        header: the file's keys before ``videos`` (default: ``version`` "1" and the
            ``description`` "VQ3D annotations").
    """
    by_clip = group_by_clip(queries)
    if clips is None:
        clips = {
            uid: ClipInfo(uid, qs[0].video_uid, scan_uid=qs[0].scan_uid)
            for uid, qs in by_clip.items()
        }
    missing = sorted(set(by_clip) - set(clips))
    if missing:
        raise InputError(path, "clips", "a ClipInfo for every query's clip", missing)
    for uid, qs in by_clip.items():
        info = clips[uid]
        odd = next(
            (q for q in qs if (q.video_uid, q.scan_uid) != (info.video_uid, info.scan_uid)), None
        )
        if odd is not None:
            raise InputError(path, str(odd.key), "the video_uid and scan_uid of its clip's queries")
    entries = (
        (info, [(q.key, q.annotation_uid, q.to_ego4d()) for q in by_clip.get(uid, [])])
        for uid, info in clips.items()
    )
    if header is None:
        header = {"version": "1", "description": "VQ3D annotations"}
    write_json(path, assemble_videos(entries, split, header, path))
