"""The ground truth of a synthetic world (what Ego4D does not give): its files, written while
the world is generated and read back here.

Files under the dataset's ``ground_truth/`` folder (the pipeline never reads them; tests,
detector training and benchmarks do, through this module):

* ``world.json``: ``{"format": "egoloc-synthetic-truth", "version": 1, "seed", "settings",
  "scenes": [{scene_index, scan_uid, video_uid, name, room_size [L, W, H], camera
  (Camera.to_dict), objects: [{object_id, title, centre [x, y, z] (scan frame), size
  [sx, sy, sz], yaw (rad about +z), support, is_distractor, lookalike_of, pattern}],
  furniture, lighting, clips: [clip_uid...]}], "clips": {clip_uid: {scan_uid, video_uid,
  scene_index, n_frames, frames, depth, ids, placements}}, "queries": [{clip_uid,
  annotation_index, qset_id, object_id, vq3d, moved}]}``; ``queries`` lists every VQ2D query
  set (``vq3d`` false for the 2D-only annotations that are ``{}`` placeholders in
  ``vq3d.json``, whose annotation indices are the same as in ``vq2d.json``). A scene's
  object ``centre``/``yaw``/``support`` are where the scan has it. In worlds whose objects
  move (:mod:`egoloc.data.synthetic.moves`), each clip has ``placements``: per object, in
  id order, ``[{frames [start, stop), centre [x, y, z] (scan frame), yaw, support}]`` in
  frame order (one entry for an object that stays put), and each query ``moved`` (its object
  moves during the clip; its VQ3D box is then the object's place during the response
  track). Worlds whose objects never move (``easy``) have neither key: every object rests at
  its scene place for the whole clip, and no query is moved.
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

import io
import os
import zipfile
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from egoloc.data.ego4d.records import QueryKey
from egoloc.data.manifest import MANIFEST_NAME, Manifest
from egoloc.data.synthetic.moves import Placement, placement_at
from egoloc.data.synthetic.scene import Scene
from egoloc.errors import InputError
from egoloc.geometry.camera import Camera
from egoloc.geometry.sim3 import Sim3, estimate_sim3
from egoloc.utils.io import read_json, write_json

TRUTH_FORMAT = "egoloc-synthetic-truth"


@dataclass(frozen=True, eq=False)
class ObjectTruth:
    """One object of a scene, during one clip.

    Attributes:
        object_id: id-map value and ``boxes`` column + 1.
        title: its ``object_title``.
        centre: box centre in the scan frame where the scan has it, shape ``(3,)``.
        size: full box extents, shape ``(3,)``.
        yaw: rotation about +z where the scan has it, radians.
        is_distractor: a look-alike of ``lookalike_of``.
        lookalike_of: the imitated object (0 if none).
        support: what it rests on in the scan.
        placements: where it rests during the clip, in frame order (one for an object that
            stays put).
    """

    object_id: int
    title: str
    centre: np.ndarray
    size: np.ndarray
    yaw: float
    is_distractor: bool
    lookalike_of: int
    support: str
    placements: tuple[Placement, ...]

    @property
    def moved(self) -> bool:
        """Whether it moves during the clip."""
        return len(self.placements) > 1


@dataclass(frozen=True, eq=False)
class ClipTruth:
    """Ground truth of one clip.

    Attributes:
        clip_uid, video_uid, scan_uid: identifiers.
        T_world_cam: camera-to-scan pose per frame, shape ``(F, 4, 4)``.
        camera: the clip camera model.
        room_size: ``(L, W, H)`` of the room, metres.
        objects: the scene's objects with their placements in this clip,
            ``objects[k].object_id == k + 1``.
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

    def placement(self, object_id: int, frame: int) -> Placement:
        """Where an object rests at a frame."""
        self._check_frame(frame, "frames.npz")
        return placement_at(self.object(object_id).placements, int(frame))

    def object_centre(self, object_id: int, frame: int) -> np.ndarray:
        """An object's box centre at a frame, scan frame, shape ``(3,)``."""
        return self.placement(object_id, frame).centre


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


def _placement(p: dict[str, Any]) -> Placement:
    start, stop = p["frames"]
    return Placement(
        int(start), int(stop), np.asarray(p["centre"], float), float(p["yaw"]), str(p["support"])
    )


def _objects(scene: dict[str, Any], clip: dict[str, Any]) -> tuple[ObjectTruth, ...]:
    """The scene's objects during a clip (its ``placements``, or every object put)."""
    out = []
    for i, o in enumerate(scene["objects"]):
        centre, yaw, support = np.asarray(o["centre"], float), float(o["yaw"]), str(o["support"])
        if "placements" in clip:
            placements = tuple(_placement(p) for p in clip["placements"][i])
        else:
            placements = (Placement(0, int(clip["n_frames"]), centre, yaw, support),)
        out.append(
            ObjectTruth(
                int(o["object_id"]),
                str(o["title"]),
                centre,
                np.asarray(o["size"], float),
                yaw,
                bool(o["is_distractor"]),
                int(o["lookalike_of"]),
                support,
                placements,
            )
        )
    return tuple(out)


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
        objects=_objects(scene, entry),
        all_boxes=data["boxes"],
        visible_fraction=data["visible_fraction"],
        folder=(folder / entry["frames"]).parent,
    )


def _query(manifest_or_dir: Manifest | str | os.PathLike[str], key: QueryKey) -> dict[str, Any]:
    """A query's ``world.json`` record (:class:`InputError` when there is none)."""
    for q in load_world(manifest_or_dir)["queries"]:
        if (q["clip_uid"], int(q["annotation_index"]), str(q["qset_id"])) == tuple(key):
            return q
    raise InputError(truth_folder(manifest_or_dir) / "world.json", "queries", f"the query {key}")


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
    return int(_query(manifest_or_dir, key)["object_id"])


def query_moved(manifest_or_dir: Manifest | str | os.PathLike[str], key: QueryKey) -> bool:
    """Whether a query's object moves during its clip (so its VQ3D answer is a place the
    object leaves again, and neither its first sighting nor the visual crop shows it there).

    Args:
        manifest_or_dir: the dataset.
        key: a query of its VQ2D or VQ3D file.

    Returns:
        The query's ``moved`` flag (False in worlds whose objects never move).

    Raises:
        InputError: when the dataset has no such query.
    """
    return bool(_query(manifest_or_dir, key).get("moved", False))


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


# ----------------------------------------------------------------------------- writing


class NpzWriter:
    """An ``.npz`` written one array at a time (``np.load`` reads it), deflated (fast level),
    with fixed zip timestamps so the bytes depend on the arrays only."""

    def __init__(self, path: Path) -> None:
        self._zip = zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED)

    def add(self, name: str, array: np.ndarray) -> None:
        """Store ``array`` under ``name``."""
        buf = io.BytesIO()
        np.lib.format.write_array(buf, np.ascontiguousarray(array), allow_pickle=False)
        info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
        self._zip.writestr(info, buf.getvalue(), zipfile.ZIP_DEFLATED, compresslevel=1)

    def close(self) -> None:
        """Finish the file."""
        self._zip.close()


def write_clip_frames(folder: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write a clip's ``frames.npz`` into ``folder``, its arrays in the given order (the keys
    and shapes of the module docstring)."""
    npz = NpzWriter(folder / "frames.npz")
    for name, array in arrays.items():
        npz.add(name, array)
    npz.close()


def placements_truth(placements: list[tuple[Placement, ...]]) -> list[list[dict[str, Any]]]:
    """A clip's ``placements`` entry of ``world.json`` (per object, the module docstring's
    records)."""
    return [
        [
            {
                "frames": [p.start, p.stop],
                "centre": np.asarray(p.centre, float).tolist(),
                "yaw": float(p.yaw),
                "support": p.support,
            }
            for p in object_placements
        ]
        for object_placements in placements
    ]


def scene_truth(
    scene: Scene, index: int, scan_uid: str, video_uid: str, camera: Camera, clips: list[str]
) -> dict[str, Any]:
    """The ``world.json`` entry of scene ``index`` (its scan, video, camera and clips)."""
    return {
        "scene_index": index,
        "scan_uid": scan_uid,
        "video_uid": video_uid,
        "name": scene.name,
        "room_size": scene.room_size.tolist(),
        "camera": camera.to_dict(),
        "objects": [
            {
                "object_id": o.object_id,
                "title": o.title,
                "centre": o.centre.tolist(),
                "size": o.size.tolist(),
                "yaw": o.yaw,
                "support": o.support,
                "is_distractor": o.is_distractor,
                "lookalike_of": o.lookalike_of,
                "pattern": o.pattern,
            }
            for o in scene.objects
        ],
        "furniture": [
            {"name": f.name, "kind": f.kind, "footprint": list(f.footprint), "height": f.height}
            for f in scene.furniture
        ],
        "lighting": {
            "ambient": scene.lighting.ambient,
            "sun": scene.lighting.sun.tolist(),
            "sun_strength": scene.lighting.sun_strength,
            "lamp": scene.lighting.lamp.tolist(),
            "lamp_strength": scene.lighting.lamp_strength,
        },
        "clips": clips,
    }


def write_world(
    folder: Path,
    seed: int,
    settings: dict[str, Any],
    scenes: list[dict[str, Any]],
    clips: dict[str, Any],
    queries: list[dict[str, Any]],
) -> None:
    """Write ``world.json`` into ``folder`` (the format of the module docstring)."""
    write_json(
        folder / "world.json",
        {
            "format": TRUTH_FORMAT,
            "version": 1,
            "seed": int(seed),
            "settings": settings,
            "scenes": scenes,
            "clips": clips,
            "queries": queries,
        },
    )
