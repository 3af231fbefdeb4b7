"""The Ego4D annotation files of a synthetic world, gathered clip by clip while it is rendered
and written by the project's Ego4D writers (:mod:`egoloc.data.ego4d`).

The files are those of the real validation split, with every key of the real files:
``vq2d.json`` (VQ2D annotations), ``vq3d.json`` (VQ3D annotations, index-aligned with
``vq2d.json``; the first annotation of each scene's first clip, when the clip has two or more,
is 2D-only: a ``{}`` placeholder), ``mapping.json`` (VQ3D -> VQ2D, each query to itself) and
``vq3d_template.json`` (the test-style template: same nesting, no 3D boxes, an
``annotation_uid`` per annotation). A VQ3D box is the object where it rests during the
response track (for an object that moves, :mod:`~egoloc.data.synthetic.moves`, its second
place). Query sets are grouped by three into annotations. Clips
of a video follow each other, 10 s apart: ``video_frame_number = video_start_frame + 6 *
frame_number`` (a 30 fps video, 5 fps clips).
"""

from __future__ import annotations

import uuid
from pathlib import Path
from typing import Any

import numpy as np

from egoloc.data.ego4d.mapping import write_mapping
from egoloc.data.ego4d.records import ClipInfo, FrameBox, QueryKey
from egoloc.data.ego4d.vq2d import VQ2DQuery, write_vq2d
from egoloc.data.ego4d.vq3d import Box3D, VQ3DQuery, write_vq3d
from egoloc.data.synthetic.moves import Placement, placement_at
from egoloc.data.synthetic.queries import Query
from egoloc.data.synthetic.scene import Scene
from egoloc.data.synthetic.settings import DIFFICULTIES, WorldSettings
from egoloc.data.synthetic.trajectory import FPS
from egoloc.geometry.pose import scan_to_annotation

VIDEO_FPS = 30.0
SPLIT = "val"
_DATE = "230101"


def random_uid(rng: np.random.Generator) -> str:
    """A uid in Ego4D's form (a random UUID, version 4) drawn from ``rng``."""
    return str(uuid.UUID(bytes=rng.bytes(16), version=4))


def clip_info(
    clip_uid: str, video_uid: str, source_uid: str, index: int, settings: WorldSettings
) -> ClipInfo:
    """Clip ``index`` of its video as a VQ2D file describes it (clips of a video follow each
    other, 10 s apart)."""
    length = settings.frames / FPS
    start = index * (length + 10.0)
    return ClipInfo(
        clip_uid,
        video_uid,
        fps=FPS,
        clip_start_frame=0,
        clip_end_frame=int(round(length * VIDEO_FPS)),
        clip_start_sec=0.0,
        clip_end_sec=length,
        video_start_frame=int(round(start * VIDEO_FPS)),
        video_end_frame=int(round((start + length) * VIDEO_FPS)),
        video_start_sec=start,
        video_end_sec=start + length,
        source_clip_uid=source_uid,
        extra={"annotation_complete": True},
    )


def _video_frame(info: ClipInfo, frame: int) -> int:
    assert info.video_start_frame is not None
    return info.video_start_frame + int(round(frame * VIDEO_FPS / FPS))


def _frame_box(xyxy: np.ndarray, frame: int, info: ClipInfo, settings: WorldSettings) -> FrameBox:
    x1, y1, x2, y2 = (round(float(v), 2) for v in xyxy)
    return FrameBox(
        frame,
        x1,
        y1,
        x2,
        y2,
        settings.width,
        settings.height,
        video_frame_number=_video_frame(info, frame),
    )


def _box3d(centre: np.ndarray, size: np.ndarray, yaw: float) -> Box3D:
    """A box in the annotation frame: the centre rotated, yaw +90 degrees (the frames differ
    by a rotation about z)."""
    yaw_a = (yaw + np.pi / 2 + np.pi) % (2 * np.pi) - np.pi
    return Box3D(scan_to_annotation(centre), np.array([0.0, 0.0, yaw_a]), np.asarray(size, float))


class WorldAnnotations:
    """The annotation files of a world, gathered while its clips are rendered.

    Attributes:
        truth_queries: every VQ2D query set for the ground truth's ``queries``
            (:mod:`egoloc.data.synthetic.truth`).
    """

    def __init__(self, seed: int, settings: WorldSettings) -> None:
        self.seed, self.settings = seed, settings
        self.moves = DIFFICULTIES[settings.difficulty].moved_fraction > 0
        self.vq2d_clips: dict[str, ClipInfo] = {}
        self.vq3d_clips: dict[str, ClipInfo] = {}
        self.vq2d: list[VQ2DQuery] = []
        self.vq3d: list[VQ3DQuery] = []
        self.template: list[VQ3DQuery] = []
        self.mapping: dict[QueryKey, QueryKey] = {}
        self.truth_queries: list[dict[str, Any]] = []

    def add_clip(
        self,
        info: ClipInfo,
        scan_uid: str,
        scene: Scene,
        queries: list[Query],
        placements: list[tuple[Placement, ...]],
        placeholder_first: bool,
        rng: np.random.Generator,
    ) -> None:
        """Add one clip's query sets to the VQ2D, VQ3D, mapping and template files; the 3D
        boxes are the objects where they rest during the response track (``placements``,
        :func:`~egoloc.data.synthetic.moves.clip_placements`); ``rng`` draws the second
        annotator's 3D boxes and the template's annotation uids."""
        s = self.settings
        groups = [queries[i : i + 3] for i in range(0, len(queries), 3)]
        self.vq2d_clips[info.clip_uid] = info
        self.vq3d_clips[info.clip_uid] = ClipInfo(
            info.clip_uid, info.video_uid, n_annotations=len(groups), scan_uid=scan_uid
        )
        for ai, group in enumerate(groups):
            only_2d = placeholder_first and ai == 0 and len(groups) >= 2
            keys_3d = []
            for qi, q in enumerate(group):
                key = QueryKey(info.clip_uid, ai, str(qi + 1))
                obj = scene.objects[q.object_id - 1]
                track = zip(q.track_frames, q.track_boxes, strict=True)
                self.vq2d.append(
                    VQ2DQuery(
                        key,
                        info.video_uid,
                        q.query_frame,
                        visual_crop=_frame_box(q.crop_box, q.crop_frame, info, s),
                        response_track=tuple(_frame_box(b, int(f), info, s) for f, b in track),
                        object_title=obj.title,
                        extra={
                            "errors": [],
                            "warnings": [],
                            "query_video_frame": _video_frame(info, q.query_frame),
                        },
                    )
                )
                record = {
                    "clip_uid": info.clip_uid,
                    "annotation_index": ai,
                    "qset_id": key.qset_id,
                    "object_id": obj.object_id,
                    "vq3d": not only_2d,
                }
                if self.moves:
                    record["moved"] = q.moved
                self.truth_queries.append(record)
                if only_2d:
                    continue
                rest = placement_at(placements[q.object_id - 1], int(q.track_frames[-1]))
                box1 = _box3d(rest.centre, obj.size, rest.yaw)
                jitter_c = rest.centre + rng.normal(0.0, 0.02, 3)
                jitter_s = obj.size * np.clip(1.0 + rng.normal(0.0, 0.08, 3), 0.7, 1.3)
                box2 = _box3d(jitter_c, jitter_s, rest.yaw + rng.normal(0.0, 0.05))
                self.vq3d.append(VQ3DQuery(key, info.video_uid, scan_uid, obj.title, box1, box2))
                self.mapping[key] = key
                keys_3d.append(key)
            if not only_2d:
                uid = random_uid(rng)
                self.template += [
                    VQ3DQuery(k, info.video_uid, scan_uid, annotation_uid=uid) for k in keys_3d
                ]

    def write(self, root: Path) -> None:
        """Write ``vq2d.json``, ``vq3d.json``, ``vq3d_template.json`` and ``mapping.json``."""
        manifest = f"synthetic://egoloc/seed-{self.seed}"

        def header(description: str, version: str = "1", **more: str) -> dict[str, str]:
            return {
                "version": version,
                **more,
                "date": _DATE,
                "description": description,
                "manifest": manifest,
            }

        write_vq2d(
            root / "vq2d.json",
            self.vq2d,
            self.vq2d_clips,
            SPLIT,
            header=header("VQ Annotations (synthetic val)"),
            annotation_extra={"warnings": []},
        )
        write_vq3d(
            root / "vq3d.json",
            self.vq3d,
            SPLIT,
            clips=self.vq3d_clips,
            header=header("VQ3D annotations (synthetic val)"),
        )
        write_vq3d(
            root / "vq3d_template.json",
            self.template,
            SPLIT,
            clips=self.vq3d_clips,
            header=header(
                "VQ3D annotations (synthetic val, unannotated)",
                version="1.0",
                challenge="ego4d_vq3d_challenge",
            ),
        )
        write_mapping(root / "mapping.json", self.mapping, self.vq3d_clips)
