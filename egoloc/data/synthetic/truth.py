"""Reading back the ground truth of a synthetic world (what Ego4D does not give).

Files under the dataset's ``ground_truth/`` folder (the pipeline never reads them; tests,
detector training and benchmarks do, through this module):

* ``world.json``: ``{"format": "egoloc-synthetic-truth", "version": 1, "seed", "settings",
  "scenes": [{scene_index, scan_uid, video_uid, name, room_size [L, W, H], camera
  (Camera.to_dict), objects: [{object_id, title, centre [x, y, z] (scan frame), size
  [sx, sy, sz], yaw (rad about +z), support, is_distractor, lookalike_of, pattern}],
  furniture, lighting, clips: [clip_uid...]}], "clips": {clip_uid: {scan_uid, video_uid,
  scene_index, n_frames, frames, depth, ids}}, "queries": [{clip_uid, annotation_index,
  qset_id, object_id, vq3d}]}``; ``queries`` lists every VQ2D query set (``vq3d`` false for
  the 2D-only annotations that are ``{}`` placeholders in ``vq3d.json``, whose annotation
  indices are the same as in ``vq2d.json``).
* ``{clip_uid}/frames.npz``: ``T_world_cam (F, 4, 4)`` float64 (scan frame), ``boxes (F, N, 4)``
  float32 ``x1, y1, x2, y2`` of each object's visible pixels (NaN when not visible),
  ``visible_fraction (F, N)``, ``visible_pixels (F, N)``, ``unoccluded_pixels (F, N)``,
  ``exposure_gain (F,)``, ``blur (F, 2)`` (motion blur vector, pixels). Column ``k`` is object
  id ``k + 1``.
* ``{clip_uid}/depth.npz``: one float16 ``(H, W)`` z-depth map in metres per frame, key
  ``"{frame:06d}"``.
* ``{clip_uid}/ids.npz``: one ``(H, W)`` object-id map per frame (0 = no object), same keys.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from egoloc.data.ego4d import QueryKey
from egoloc.data.manifest import MANIFEST_NAME, Manifest
from egoloc.errors import InputError
from egoloc.geometry.camera import Camera
from egoloc.geometry.pose import Sim3, estimate_sim3
from egoloc.utils.io import read_json

TRUTH_FORMAT = "egoloc-synthetic-truth"


@dataclass(frozen=True, eq=False)
class ObjectTruth:
    """One object of a scene.

    Attributes:
        object_id: id-map value and ``boxes`` column + 1.
        title: its ``object_title``.
        centre: box centre in the scan frame, shape ``(3,)``.
        size: full box extents, shape ``(3,)``.
        yaw: rotation about +z, radians.
        is_distractor: a look-alike of ``lookalike_of``.
        lookalike_of: the imitated object (0 if none).
        support: what it rests on.
    """

    object_id: int
    title: str
    centre: np.ndarray
    size: np.ndarray
    yaw: float
    is_distractor: bool
    lookalike_of: int
    support: str


@dataclass(frozen=True, eq=False)
class ClipTruth:
    """Ground truth of one clip.

    Attributes:
        clip_uid, video_uid, scan_uid: identifiers.
        T_world_cam: camera-to-scan pose per frame, shape ``(F, 4, 4)``.
        camera: the clip camera model.
        room_size: ``(L, W, H)`` of the room, metres.
        objects: the scene's objects, ``objects[k].object_id == k + 1``.
        all_boxes: per-frame boxes of every object, shape ``(F, N, 4)``, NaN if unseen.
        visible_fraction: shape ``(F, N)``.
        folder: the clip's ground-truth folder.
    """

    clip_uid: str
    video_uid: str
    scan_uid: str
    T_world_cam: np.ndarray
    camera: Camera
    room_size: np.ndarray
    objects: tuple[ObjectTruth, ...]
    all_boxes: np.ndarray
    visible_fraction: np.ndarray
    folder: Path

    @property
    def n_frames(self) -> int:
        """Number of frames."""
        return len(self.T_world_cam)

    @cached_property
    def _depth(self) -> Any:
        return np.load(self.folder / "depth.npz")

    @cached_property
    def _ids(self) -> Any:
        return np.load(self.folder / "ids.npz")

    def _check_frame(self, frame: int, what: str) -> str:
        if not 0 <= int(frame) < self.n_frames:
            raise InputError(
                self.folder / what, f"frame {frame}", f"a frame in [0, {self.n_frames})"
            )
        return f"{int(frame):06d}"

    def depth(self, frame: int) -> np.ndarray:
        """The z-depth map of a frame in metres, float32 ``(H, W)``."""
        return self._depth[self._check_frame(frame, "depth.npz")].astype(np.float32)

    def ids(self, frame: int) -> np.ndarray:
        """The object-id map of a frame (0 = no object), int32 ``(H, W)``."""
        return self._ids[self._check_frame(frame, "ids.npz")].astype(np.int32)

    def boxes(self, frame: int) -> dict[int, tuple[np.ndarray, float]]:
        """The objects visible in a frame: ``object_id -> (x1, y1, x2, y2) (4,), visible
        fraction``."""
        self._check_frame(frame, "frames.npz")
        b, f = self.all_boxes[frame], self.visible_fraction[frame]
        visible = np.flatnonzero(np.isfinite(b[:, 0]))
        return {int(k) + 1: (b[k].astype(np.float64), float(f[k])) for k in visible}

    def object(self, object_id: int) -> ObjectTruth:
        """An object by id."""
        if not 1 <= object_id <= len(self.objects):
            raise InputError(
                self.folder, "object_id", f"an id in [1, {len(self.objects)}]", object_id
            )
        return self.objects[object_id - 1]


def truth_folder(manifest_or_dir: Manifest | str | os.PathLike[str]) -> Path:
    """The ``ground_truth`` folder of a dataset (a :class:`Manifest` or its folder)."""
    manifest = (
        manifest_or_dir if isinstance(manifest_or_dir, Manifest) else Manifest.load(manifest_or_dir)
    )
    if manifest.ground_truth is None:
        raise InputError(
            manifest.root / MANIFEST_NAME,
            "ground_truth",
            "a synthetic dataset's ground_truth folder",
        )
    return manifest.ground_truth


def load_world(manifest_or_dir: Manifest | str | os.PathLike[str]) -> dict[str, Any]:
    """The parsed ``world.json`` of a dataset (format checked)."""
    path = truth_folder(manifest_or_dir) / "world.json"
    return read_json(path, TRUTH_FORMAT)


def _objects(scene: dict[str, Any]) -> tuple[ObjectTruth, ...]:
    return tuple(
        ObjectTruth(
            int(o["object_id"]),
            str(o["title"]),
            np.asarray(o["centre"], float),
            np.asarray(o["size"], float),
            float(o["yaw"]),
            bool(o["is_distractor"]),
            int(o["lookalike_of"]),
            str(o["support"]),
        )
        for o in scene["objects"]
    )


def load_clip_truth(manifest_or_dir: Manifest | str | os.PathLike[str], clip_uid: str) -> ClipTruth:
    """Ground truth of one clip of a synthetic dataset.

    Args:
        manifest_or_dir: the dataset (its :class:`Manifest`, or its folder).
        clip_uid: the clip.

    Returns:
        The :class:`ClipTruth`.

    Raises:
        InputError: when the dataset has no ground truth or no such clip.
    """
    folder = truth_folder(manifest_or_dir)
    world = load_world(manifest_or_dir)
    clips = world["clips"]
    if clip_uid not in clips:
        raise InputError(folder / "world.json", "clips", f"clip {clip_uid!r}")
    entry = clips[clip_uid]
    scene = world["scenes"][int(entry["scene_index"])]
    data = np.load(folder / entry["frames"])
    return ClipTruth(
        clip_uid=clip_uid,
        video_uid=str(entry["video_uid"]),
        scan_uid=str(entry["scan_uid"]),
        T_world_cam=data["T_world_cam"],
        camera=Camera.from_dict(scene["camera"], str(folder / "world.json")),
        room_size=np.asarray(scene["room_size"], float),
        objects=_objects(scene),
        all_boxes=data["boxes"],
        visible_fraction=data["visible_fraction"],
        folder=(folder / entry["frames"]).parent,
    )


def query_object(manifest_or_dir: Manifest | str | os.PathLike[str], key: QueryKey) -> int:
    """The object a query asks for.

    Args:
        manifest_or_dir: the dataset.
        key: a query of its VQ2D or VQ3D file (the two are index-aligned).

    Returns:
        The object id.

    Raises:
        InputError: when the dataset has no such query.
    """
    for q in load_world(manifest_or_dir)["queries"]:
        if (q["clip_uid"], int(q["annotation_index"]), str(q["qset_id"])) == tuple(key):
            return int(q["object_id"])
    raise InputError(truth_folder(manifest_or_dir) / "world.json", "queries", f"the query {key}")


def centre_errors(
    T_est: np.ndarray, T_true: np.ndarray, room_size: np.ndarray
) -> tuple[np.ndarray, Sim3]:
    """How well estimated camera centres match the truth, up to a similarity.

    The Sim3 from the estimated to the true centres is fitted by least squares over every
    posed frame; errors are then relative to the room's size, its longest side.

    Args:
        T_est: estimated poses in any frame and scale, NaN for unposed frames, shape
            ``(F, 4, 4)``.
        T_true: true ``T_world_cam``, shape ``(F, 4, 4)``.
        room_size: ``(L, W, H)``.

    Returns:
        ``(errors (F,), sim3)``: centre error over the longest room side per frame (NaN where
        unposed) and the fitted transform.

    Raises:
        ValueError: with fewer than three posed frames.
    """
    est, true = np.asarray(T_est)[:, :3, 3], np.asarray(T_true)[:, :3, 3]
    posed = np.all(np.isfinite(est), axis=1)
    if posed.sum() < 3:
        raise ValueError(f"centre_errors: {int(posed.sum())} posed frames, a Sim3 needs 3")
    sim3 = estimate_sim3(est[posed], true[posed])
    errors = np.full(len(est), np.nan)
    errors[posed] = np.linalg.norm(sim3.apply(est[posed]) - true[posed], axis=1) / float(
        np.max(room_size[:2])
    )
    return errors, sim3
