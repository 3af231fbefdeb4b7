"""Camera poses of one clip by structure from motion with pycolmap, every frame posed or
explicitly marked unposed.

:func:`reconstruct` chains small steps, each a helper of its own:

1. :func:`link_images`: the clip's frames appear in ``work_dir/images/frames/`` under names
   that carry their frame numbers (``000123.jpg``), symbolic links where possible;
2. :func:`extract_features`: SIFT into ``work_dir/database.db``, one camera for every frame
   (known intrinsics, held fixed later, or an initial guess that the mapper refines);
3. :func:`match_sequential`: each frame against its ``overlap`` successors (plus quadratic
   steps), with loop detection when a vocabulary tree is given;
4. :func:`run_mapping`: COLMAP's incremental mapper (the paper's settings) or the global
   mapper, every model kept, on every frame (or every ``map_every``-th: a faster map, the
   others localised);
5. :func:`merge_models`: models that share registered frames are aligned into the largest
   one; the others stay separate, told apart by ``model_id``;
6. :func:`localize_unregistered`: frames the mapper left out are matched to their nearest
   posed frames and, wherever they may be looking, to keyframes of the whole clip
   (:func:`match_to_keyframes`); their 2D-3D correspondences come through those matches
   (keypoints of posed frames that see map points, plus keypoints seen by two or more posed
   frames, triangulated from their poses) and their poses are estimated and refined by
   pycolmap (LO-RANSAC, then non-linear refinement).

Conventions: poses follow :mod:`egoloc.geometry.pose` (``T_world_cam``; COLMAP's
``cam_from_world`` is converted only there); pixel coordinates follow
:mod:`egoloc.geometry.camera` (COLMAP's: the centre of the top-left pixel is ``(0.5, 0.5)``).
A frame's pose has a source: ``"mapper"`` (registered by the mapper), ``"localized"``
(posed afterwards against the map) or ``"none"`` (no pose; its ``T_world_cam`` is NaN). Its
quality is the number of 2D-3D inliers supporting it and, for localised frames, the inlier
ratio of its correspondences.

Resuming: ``work_dir/state.json`` (:class:`StepLog`) records each step done with the hash of
the settings it used. Other frames, intrinsics or feature settings rebuild the folder; other
matching or mapping settings redo matching and mapping; a step not recorded (an interrupted
run) is redone from its start, and a database that SQLite cannot read is rebuilt.
Localisation is recomputed on every call (it takes seconds).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import re
import shutil
import sqlite3
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pycolmap
from tqdm import tqdm

from egoloc.errors import EgolocError, InputError
from egoloc.geometry.camera import MODELS, Camera
from egoloc.geometry.localize import triangulate
from egoloc.geometry.pose import Sim3, pose_from_colmap
from egoloc.utils.io import atomic_path, read_json, settings_hash, write_json

log = logging.getLogger("egoloc.sfm")

SOURCES = ("none", "mapper", "localized")
"""The possible pose sources, in order of the codes stored on disk."""

FRAMES_FOLDER = "frames"
POSES_JSON = "poses.json"
POSES_NPZ = "poses.npz"
_FORMAT = "egoloc-clip-poses"
_FRAME_NAME = re.compile(rf"^{FRAMES_FOLDER}/(\d+)\.[^/]+$")


class SfMFailure(EgolocError):
    """A clip that cannot be posed (the message says why, in words)."""


@dataclass(frozen=True)
class SfMConfig:
    """Settings of the pose stage (calibration, reconstruction, localisation, registration).

    The mapping defaults are the paper's (``abs_pose_min_num_inliers`` 15,
    ``init_min_tri_angle`` 12, ``abs_pose_min_inlier_ratio`` 0.2,
    ``ba_global_max_num_iterations`` 30).
    """

    # camera
    camera_model: str = "RADIAL_FISHEYE"
    initial_focal_factor: float = 0.55  # unknown intrinsics: f = factor * max(width, height)
    # features
    max_image_size: int = -1  # longest side SIFT sees (-1: full resolution)
    max_num_features: int = 8192
    peak_threshold: float = 0.003  # SIFT contrast threshold (COLMAP: 0.0067); more in blur
    # matching
    overlap: int = 10
    quadratic_overlap: bool = True
    vocab_tree_path: str | None = None  # enables loop detection
    loop_detection_period: int = 10
    two_view_min_inliers: int = 15
    # guided matching finds more matches along each verified two-view geometry; it helped on
    # fast turns but can corrupt the map where a pair is fitted by a homography (rotation)
    guided_matching: bool = False
    # mapping
    mapper: str = "incremental"  # or "global"
    abs_pose_min_num_inliers: int = 15
    init_min_tri_angle: float = 12.0
    abs_pose_min_inlier_ratio: float = 0.2
    ba_global_max_num_iterations: int = 30
    min_model_size: int = 10
    map_every: int = 1  # the mapper sees every k-th frame; the others are localised
    # localisation of unregistered frames
    localize: bool = True
    loc_neighbors: int = 10  # nearest posed frames each unposed frame is matched against
    loc_guided_matching: bool = False  # match those pairs again, with guided matching
    loc_keyframes: bool = True  # also match unposed frames to keyframes of the whole clip
    keyframes: int = 30  # posed frames an image of unknown place is first matched against
    keyframe_refs: int = 3  # best of those whose neighbourhoods are matched next
    loc_rounds: int = 2  # localised frames serve as references in the next round
    loc_min_inliers: int = 15
    loc_min_inlier_ratio: float = 0.1
    loc_max_error: float = 8.0  # pixels
    loc_min_tri_angle: float = 2.0  # degrees: parallax of points triangulated for localisation
    loc_tri_max_error: float = 4.0  # pixels: their reprojection error in every reference
    # self-calibration (egoloc.geometry.calibration)
    calib_num_frames: int = 100
    calib_min_sharpness: float = 100.0  # variance of the Laplacian
    calib_min_frames: int = 30
    calib_min_registered: float = 0.5  # fraction of the chosen frames the model must pose
    # registration to the scan frame (egoloc.geometry.registration)
    reg_min_renderings: int = 3
    reg_max_error: float = 0.3  # metres: Sim3 inlier distance of a rendering's centre
    # run
    num_threads: int = 2
    seed: int = 0

    def __post_init__(self) -> None:
        if self.camera_model not in MODELS:
            raise InputError(
                "SfMConfig", "camera_model", f"one of {', '.join(MODELS)}", self.camera_model
            )
        if self.mapper not in ("incremental", "global"):
            raise InputError("SfMConfig", "mapper", '"incremental" or "global"', self.mapper)
        if self.map_every < 1:
            raise InputError("SfMConfig", "map_every", "a positive integer", self.map_every)
        if self.reg_min_renderings < 3:
            raise InputError(
                "SfMConfig",
                "reg_min_renderings",
                "at least 3 (a Sim3 needs three)",
                self.reg_min_renderings,
            )


# ---------------------------------------------------------------------------- result type


@dataclass(eq=False)
class ClipPoses:
    """Every frame's pose (or none) with the sparse points of one clip.

    Attributes:
        camera: the intrinsics of the clip's frames (``None`` when unknown: failure).
        frame_numbers: sorted clip frame numbers, shape ``(F,)``.
        T_world_cam: camera-to-world poses, shape ``(F, 4, 4)``, NaN where no pose.
        source: ``"mapper"``, ``"localized"`` or ``"none"`` per frame, shape ``(F,)``.
        num_inliers: 2D-3D inliers supporting each pose (0 without), shape ``(F,)``.
        inlier_ratio: inliers over correspondences of localised frames, NaN otherwise,
            shape ``(F,)``.
        model_id: the reconstruction each pose belongs to (0 the largest, -1 none); poses of
            different models are in different frames unless registered, shape ``(F,)``.
        points3d: sparse points in the world frame, shape ``(P, 3)``.
        point_model_id: the model of each point, shape ``(P,)``.
        obs_offsets: frame ``i``'s observations are ``obs_*[obs_offsets[i]:obs_offsets[i+1]]``,
            shape ``(F + 1,)``.
        obs_pixels: observed pixels, shape ``(N, 2)``.
        obs_point_ids: indices into ``points3d``, shape ``(N,)``.
        obs_keypoints: indices of the keypoints in the frame's database image, shape ``(N,)``.
        sim3: the transform applied to reach the scan frame, ``None`` if not registered.
        sim3_residual: RMS distance (metres) between the registered renderings' centres and
            their given positions, over the Sim3's inliers.
        units: ``"metres"`` once registered, else ``"reconstruction"``.
        timings: seconds per step.
        failure: why the clip (or its registration) failed, in words; ``None`` when it did not.
        report: JSON-friendly details (models, localisation, registration).
        settings_hash: fingerprint of the settings and inputs that produced it.
    """

    camera: Camera | None
    frame_numbers: np.ndarray
    T_world_cam: np.ndarray
    source: np.ndarray
    num_inliers: np.ndarray
    inlier_ratio: np.ndarray
    model_id: np.ndarray
    points3d: np.ndarray
    point_model_id: np.ndarray
    obs_offsets: np.ndarray
    obs_pixels: np.ndarray
    obs_point_ids: np.ndarray
    obs_keypoints: np.ndarray
    sim3: Sim3 | None = None
    sim3_residual: float | None = None
    units: str = "reconstruction"
    timings: dict[str, float] = field(default_factory=dict)
    failure: str | None = None
    report: dict[str, Any] = field(default_factory=dict)
    settings_hash: str = ""

    @classmethod
    def unposed(
        cls, frame_numbers: Sequence[int], camera: Camera | None = None, failure: str | None = None
    ) -> ClipPoses:
        """A result where no frame has a pose (e.g. a failed clip).

        Args:
            frame_numbers: the clip's frames, shape ``(F,)``.
            camera: the intrinsics, if known.
            failure: the reason, in words.
        """
        fn = np.unique(np.asarray(frame_numbers, dtype=np.int64))
        n = len(fn)
        return cls(
            camera=camera,
            frame_numbers=fn,
            T_world_cam=np.full((n, 4, 4), np.nan),
            source=np.full(n, "none", dtype="<U9"),
            num_inliers=np.zeros(n, dtype=np.int64),
            inlier_ratio=np.full(n, np.nan),
            model_id=np.full(n, -1, dtype=np.int64),
            points3d=np.zeros((0, 3)),
            point_model_id=np.zeros(0, dtype=np.int64),
            obs_offsets=np.zeros(n + 1, dtype=np.int64),
            obs_pixels=np.zeros((0, 2)),
            obs_point_ids=np.zeros(0, dtype=np.int64),
            obs_keypoints=np.zeros(0, dtype=np.int64),
            failure=failure,
        )

    @property
    def registered(self) -> bool:
        """Whether the poses are in the scan frame (metres)."""
        return self.sim3 is not None

    @property
    def posed(self) -> np.ndarray:
        """Which frames have a pose, shape ``(F,)`` bool."""
        return self.source != "none"

    def index(self, frame_number: int) -> int:
        """The row of a frame number; :class:`KeyError` when the clip does not have it."""
        i = int(np.searchsorted(self.frame_numbers, frame_number))
        if i >= len(self.frame_numbers) or self.frame_numbers[i] != frame_number:
            raise KeyError(f"frame {frame_number} is not a frame of this clip")
        return i

    def pose(self, frame_number: int) -> np.ndarray | None:
        """The ``T_world_cam`` of a frame, shape ``(4, 4)``, or ``None`` without a pose."""
        i = self.index(frame_number)
        return None if self.source[i] == "none" else self.T_world_cam[i].copy()

    def observations(self, frame_number: int) -> tuple[np.ndarray, np.ndarray]:
        """The sparse points seen in a frame.

        Returns:
            ``(pixels (M, 2), point_ids (M,))``; ``points3d[point_ids]`` are their positions.
        """
        i = self.index(frame_number)
        sl = slice(self.obs_offsets[i], self.obs_offsets[i + 1])
        return self.obs_pixels[sl].copy(), self.obs_point_ids[sl].copy()

    def unpose(self, frames: np.ndarray) -> ClipPoses:
        """A copy where the frames of a mask lose their poses and observations.

        Args:
            frames: which frames to unpose, shape ``(F,)`` bool.
        """
        mask = np.asarray(frames, dtype=bool)
        return _with_records(
            self, {fn: r for fn, r in _records(self).items() if not mask[self.index(fn)]}
        )

    def summary(self) -> dict[str, Any]:
        """Counts for logs and reports."""
        n = max(len(self.frame_numbers), 1)
        return {
            "frames": int(len(self.frame_numbers)),
            "mapper": int(np.sum(self.source == "mapper")),
            "localized": int(np.sum(self.source == "localized")),
            "none": int(np.sum(self.source == "none")),
            "posed_fraction": float(np.sum(self.posed) / n),
            "models": int(len(np.unique(self.model_id[self.model_id >= 0]))),
            "points": int(len(self.points3d)),
            "registered": self.registered,
            "sim3_residual": self.sim3_residual,
            "failure": self.failure,
        }

    def save(self, directory: str | os.PathLike[str]) -> Path:
        """Write ``poses.npz`` then ``poses.json`` atomically into ``directory``.

        The JSON file is written last and names the npz content it belongs to, so a reader
        never pairs a new array file with an old JSON file.

        Returns:
            The path of ``poses.json``.
        """
        directory = Path(directory)
        content_id = uuid.uuid4().hex
        arrays = {
            "frame_numbers": self.frame_numbers,
            "T_world_cam": self.T_world_cam,
            "source": np.array([SOURCES.index(s) for s in self.source], dtype=np.int8),
            "num_inliers": self.num_inliers,
            "inlier_ratio": self.inlier_ratio,
            "model_id": self.model_id,
            "points3d": self.points3d,
            "point_model_id": self.point_model_id,
            "obs_offsets": self.obs_offsets,
            "obs_pixels": self.obs_pixels,
            "obs_point_ids": self.obs_point_ids,
            "obs_keypoints": self.obs_keypoints,
            "content_id": np.array(content_id),
        }
        with atomic_path(directory / POSES_NPZ) as tmp:
            with open(tmp, "wb") as f:
                np.savez_compressed(f, **arrays)
        meta = {
            "format": _FORMAT,
            "version": 1,
            "content_id": content_id,
            "camera": None if self.camera is None else self.camera.to_dict(),
            "sim3": None if self.sim3 is None else self.sim3.to_dict(),
            "sim3_residual": self.sim3_residual,
            "units": self.units,
            "timings": self.timings,
            "failure": self.failure,
            "report": self.report,
            "settings_hash": self.settings_hash,
            "summary": self.summary(),
        }
        path = directory / POSES_JSON
        write_json(path, meta)
        return path

    @classmethod
    def load(cls, directory: str | os.PathLike[str]) -> ClipPoses:
        """Read what :meth:`save` wrote.

        Raises:
            InputError: when a file is missing, malformed, or the two files do not belong
                together.
        """
        directory = Path(directory)
        meta_path, npz_path = directory / POSES_JSON, directory / POSES_NPZ
        meta = read_json(meta_path, _FORMAT)
        try:
            with np.load(npz_path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except FileNotFoundError:
            raise InputError(npz_path, None, "an existing file (written with poses.json)") from None
        except (OSError, ValueError) as e:
            raise InputError(npz_path, None, "a readable npz file", str(e)) from None
        if str(arrays.get("content_id")) != meta.get("content_id"):
            raise InputError(
                npz_path,
                "content_id",
                f"the content named by {meta_path}",
                str(arrays.get("content_id")),
            )
        fn = arrays["frame_numbers"].astype(np.int64)
        n = len(fn)
        shapes = {
            "T_world_cam": (n, 4, 4),
            "source": (n,),
            "num_inliers": (n,),
            "inlier_ratio": (n,),
            "model_id": (n,),
            "obs_offsets": (n + 1,),
        }
        for key, shape in shapes.items():
            if key not in arrays or arrays[key].shape != shape:
                raise InputError(
                    npz_path,
                    key,
                    f"an array of shape {shape}",
                    None if key not in arrays else arrays[key].shape,
                )
        codes = arrays["source"].astype(np.int64)
        if np.any((codes < 0) | (codes >= len(SOURCES))):
            raise InputError(npz_path, "source", f"codes 0..{len(SOURCES) - 1}")
        camera = meta.get("camera")
        sim3 = meta.get("sim3")
        return cls(
            camera=None if camera is None else Camera.from_dict(camera, f"{meta_path}: camera"),
            frame_numbers=fn,
            T_world_cam=arrays["T_world_cam"].astype(np.float64),
            source=np.array(SOURCES, dtype="<U9")[codes],
            num_inliers=arrays["num_inliers"].astype(np.int64),
            inlier_ratio=arrays["inlier_ratio"].astype(np.float64),
            model_id=arrays["model_id"].astype(np.int64),
            points3d=arrays["points3d"].astype(np.float64).reshape(-1, 3),
            point_model_id=arrays["point_model_id"].astype(np.int64),
            obs_offsets=arrays["obs_offsets"].astype(np.int64),
            obs_pixels=arrays["obs_pixels"].astype(np.float64).reshape(-1, 2),
            obs_point_ids=arrays["obs_point_ids"].astype(np.int64),
            obs_keypoints=arrays["obs_keypoints"].astype(np.int64),
            sim3=None if sim3 is None else Sim3.from_dict(sim3, f"{meta_path}: sim3"),
            sim3_residual=meta.get("sim3_residual"),
            units=str(meta.get("units", "reconstruction")),
            timings=dict(meta.get("timings") or {}),
            failure=meta.get("failure"),
            report=dict(meta.get("report") or {}),
            settings_hash=str(meta.get("settings_hash", "")),
        )


# ---------------------------------------------------------------------------- frame records

_PER_FRAME = (
    "T_world_cam",
    "source",
    "num_inliers",
    "inlier_ratio",
    "model_id",
    "obs_offsets",
    "obs_pixels",
    "obs_point_ids",
    "obs_keypoints",
)


@dataclass
class _Posed:
    """One frame's pose while a result is being assembled."""

    T_world_cam: np.ndarray
    source: str
    model_id: int
    keypoints: np.ndarray  # (M,) keypoint indices in the database image
    pixels: np.ndarray  # (M, 2)
    point_ids: np.ndarray  # (M,) indices into the result's points
    inlier_ratio: float = float("nan")


def _assemble(
    frame_numbers: np.ndarray,
    posed: dict[int, _Posed],
    points3d: np.ndarray,
    point_model_id: np.ndarray,
    camera: Camera | None,
) -> ClipPoses:
    """Pack per-frame records into a :class:`ClipPoses`."""
    out = ClipPoses.unposed(frame_numbers, camera)
    counts = np.zeros(len(out.frame_numbers), dtype=np.int64)
    kp, px, ids = [], [], []
    for i, fn in enumerate(out.frame_numbers):
        p = posed.get(int(fn))
        if p is None:
            continue
        out.T_world_cam[i] = p.T_world_cam
        out.source[i] = p.source
        out.model_id[i] = p.model_id
        out.num_inliers[i] = len(p.point_ids)
        out.inlier_ratio[i] = p.inlier_ratio
        counts[i] = len(p.point_ids)
        kp.append(p.keypoints)
        px.append(p.pixels)
        ids.append(p.point_ids)
    out.obs_offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    if kp:
        out.obs_keypoints = np.concatenate(kp).astype(np.int64)
        out.obs_pixels = np.concatenate(px).reshape(-1, 2).astype(np.float64)
        out.obs_point_ids = np.concatenate(ids).astype(np.int64)
    out.points3d = np.asarray(points3d, dtype=np.float64).reshape(-1, 3)
    out.point_model_id = np.asarray(point_model_id, dtype=np.int64)
    return out


def _with_records(poses: ClipPoses, records: dict[int, _Posed]) -> ClipPoses:
    """``poses`` with its per-frame fields replaced by ``records`` (frames, points and the
    rest unchanged)."""
    packed = _assemble(
        poses.frame_numbers, records, poses.points3d, poses.point_model_id, poses.camera
    )
    return dataclasses.replace(poses, **{name: getattr(packed, name) for name in _PER_FRAME})


def _records(poses: ClipPoses) -> dict[int, _Posed]:
    """The per-frame records of a result (inverse of :func:`_assemble`)."""
    records = {}
    for i, fn in enumerate(poses.frame_numbers):
        if poses.source[i] == "none":
            continue
        sl = slice(poses.obs_offsets[i], poses.obs_offsets[i + 1])
        records[int(fn)] = _Posed(
            poses.T_world_cam[i].copy(),
            str(poses.source[i]),
            int(poses.model_id[i]),
            poses.obs_keypoints[sl].copy(),
            poses.obs_pixels[sl].copy(),
            poses.obs_point_ids[sl].copy(),
            float(poses.inlier_ratio[i]),
        )
    return records


# ---------------------------------------------------------------------------- pycolmap plumbing


@contextlib.contextmanager
def colmap_quiet() -> Iterator[None]:
    """Keep COLMAP's own log to warnings and errors unless egoloc logs at DEBUG."""
    previous = pycolmap.logging.minloglevel
    if not log.isEnabledFor(logging.DEBUG):
        pycolmap.logging.minloglevel = 2
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = previous


@contextlib.contextmanager
def open_database(path: Path) -> Iterator[pycolmap.Database]:
    """Open a COLMAP database and close it afterwards (pycolmap's writers open it again)."""
    db = pycolmap.Database.open(path)
    try:
        yield db
    finally:
        db.close()


def database_readable(path: Path) -> bool:
    """Whether ``path`` is an SQLite database with COLMAP's tables that passes a quick check."""
    if not path.is_file():
        return False
    try:
        with contextlib.closing(sqlite3.connect(f"file:{path}?mode=ro", uri=True)) as con:
            if con.execute("PRAGMA quick_check").fetchone()[0] != "ok":
                return False
            tables = {
                r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")
            }
    except sqlite3.DatabaseError:
        return False
    return {"cameras", "images", "keypoints", "descriptors", "matches"} <= tables


def image_ids_by_name(db_path: Path) -> dict[str, int]:
    """Database image id of every image name."""
    with open_database(db_path) as db:
        return {im.name: int(im.image_id) for im in db.read_all_images()}


def frame_images(db_path: Path) -> dict[int, tuple[int, str]]:
    """Database image id and name of every clip frame (images named
    ``frames/<number>.<ext>``), by frame number."""
    out = {}
    for name, image_id in image_ids_by_name(db_path).items():
        m = _FRAME_NAME.match(name)
        if m:
            out[int(m.group(1))] = (image_id, name)
    return out


def frame_image_ids(db_path: Path) -> dict[int, int]:
    """Database image id of every clip frame, by frame number."""
    return {fn: image_id for fn, (image_id, _) in frame_images(db_path).items()}


def _num_threads(conf: SfMConfig) -> int:
    return max(1, int(conf.num_threads))


def link_images(items: Sequence[tuple[str, str | os.PathLike[str]]], folder: Path) -> list[str]:
    """Make image files appear in ``folder`` under given names (symbolic links, else copies).

    Args:
        items: ``(name, source path)`` pairs; ``name`` is relative to ``folder``.
        folder: where the names appear.

    Returns:
        The names, in order.

    Raises:
        InputError: when a source file does not exist.
    """
    names = []
    for name, src in items:
        src = Path(src)
        if not src.is_file():
            raise InputError(src, None, f"an image file (for {name})")
        dst = folder / name
        dst.parent.mkdir(parents=True, exist_ok=True)
        if dst.is_symlink() or dst.exists():
            if dst.is_symlink() and Path(os.readlink(dst)) == src.resolve():
                names.append(name)
                continue
            dst.unlink()
        try:
            dst.symlink_to(src.resolve())
        except OSError:
            shutil.copyfile(src, dst)
        names.append(name)
    return names


def frame_items(frames: Sequence[tuple[int, str | os.PathLike[str]]]) -> list[tuple[str, Path]]:
    """``(database name, path)`` of clip frames: ``frames/<frame number, 6 digits><ext>``.

    Raises:
        InputError: on a repeated or negative frame number.
    """
    seen: set[int] = set()
    items = []
    for fn, path in frames:
        fn = int(fn)
        if fn < 0 or fn in seen:
            raise InputError(str(path), "frame_number", "distinct non-negative frame numbers", fn)
        seen.add(fn)
        suffix = Path(path).suffix.lower() or ".jpg"
        items.append((f"{FRAMES_FOLDER}/{fn:06d}{suffix}", Path(path)))
    return items


def image_size(path: Path) -> tuple[int, int]:
    """``(width, height)`` of an image file.

    Raises:
        InputError: when it cannot be read.
    """
    image = cv2.imread(os.fspath(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise InputError(path, None, "a readable image file")
    return int(image.shape[1]), int(image.shape[0])


def initial_camera(conf: SfMConfig, width: int, height: int) -> Camera:
    """A guess of unknown intrinsics: ``conf.camera_model``, focal length
    ``initial_focal_factor * max(width, height)``, principal point at the centre, no
    distortion."""
    f = conf.initial_focal_factor * max(width, height)
    values = {"f": f, "fx": f, "fy": f, "cx": width / 2.0, "cy": height / 2.0}
    params = [values.get(name, 0.0) for name in MODELS[conf.camera_model]]
    return Camera(conf.camera_model, width, height, np.array(params))


def extract_features(
    db_path: Path,
    image_dir: Path,
    names: Sequence[str],
    camera: Camera,
    conf: SfMConfig,
    prior_focal: bool = True,
) -> None:
    """SIFT features of ``names`` (relative to ``image_dir``) into the database, all with one
    new camera ``camera``; images that already have features are skipped by pycolmap.

    Args:
        prior_focal: whether the camera's focal length is known (it seeds the mapper's
            initialisation; unknown focal lengths are guessed and refined). A fisheye guess
            is always used as a prior: COLMAP verifies fisheye pairs only through an essential
            matrix on the rays (without one, every pair fails verification).
    """
    cam = camera.to_colmap()
    cam.has_prior_focal_length = prior_focal or cam.is_perspective_fisheye()
    with open_database(db_path) as db:
        camera_id = db.write_camera(cam)
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera.model
    reader.existing_camera_id = camera_id
    options = pycolmap.FeatureExtractionOptions()
    options.num_threads = _num_threads(conf)
    options.max_image_size = conf.max_image_size
    options.sift.max_num_features = conf.max_num_features
    options.sift.peak_threshold = conf.peak_threshold
    with colmap_quiet():
        pycolmap.extract_features(
            db_path,
            image_dir,
            image_names=list(names),
            camera_mode=pycolmap.CameraMode.SINGLE,
            reader_options=reader,
            extraction_options=options,
            device=pycolmap.Device.cpu,
        )


def _match(
    matcher: Callable[..., None],
    db_path: Path,
    pairing: pycolmap.SequentialPairingOptions | pycolmap.ImportedPairingOptions,
    conf: SfMConfig,
    guided: bool,
) -> None:
    """Run a pycolmap matcher (``match_sequential``, ``match_image_pairs``) on the CPU with
    its ``pairing`` options and the matching and verification options of ``conf``."""
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = _num_threads(conf)
    matching.guided_matching = guided
    verification = pycolmap.TwoViewGeometryOptions()
    verification.min_num_inliers = conf.two_view_min_inliers
    verification.ransac.random_seed = conf.seed
    with colmap_quiet():
        matcher(
            db_path,
            matching_options=matching,
            pairing_options=pairing,
            verification_options=verification,
            device=pycolmap.Device.cpu,
        )


def match_sequential(db_path: Path, conf: SfMConfig) -> None:
    """Match each image to its ``conf.overlap`` successors in name order (plus quadratic
    steps); loop detection with ``conf.vocab_tree_path`` when given."""
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = conf.overlap
    pairing.quadratic_overlap = conf.quadratic_overlap
    pairing.num_threads = _num_threads(conf)
    if conf.vocab_tree_path:
        if not Path(conf.vocab_tree_path).is_file():
            raise InputError(
                conf.vocab_tree_path, None, "a COLMAP vocabulary tree file (vocab_tree_path)"
            )
        pairing.loop_detection = True
        pairing.loop_detection_period = conf.loop_detection_period
        pairing.vocab_tree_path = str(conf.vocab_tree_path)
    _match(pycolmap.match_sequential, db_path, pairing, conf, conf.guided_matching)


def match_pairs(
    db_path: Path, pairs: Sequence[tuple[str, str]], conf: SfMConfig, guided: bool = False
) -> None:
    """Match and verify given image pairs (by name).

    Args:
        guided: match again with guided matching (more matches along the epipolar geometry
            of the verified ones), replacing earlier matches of these pairs; otherwise pairs
            already matched are skipped.
    """
    if not pairs:
        return
    if guided:
        ids = image_ids_by_name(db_path)
        with open_database(db_path) as db:
            for a, b in pairs:
                if db.exists_matches(ids[a], ids[b]):
                    db.delete_matches(ids[a], ids[b])
                if db.exists_two_view_geometry(ids[a], ids[b]):
                    db.delete_two_view_geometry(ids[a], ids[b])
    pairing = pycolmap.ImportedPairingOptions()
    with atomic_path(db_path.parent / "pairs.txt") as tmp:
        tmp.write_text("".join(f"{a} {b}\n" for a, b in pairs))
        pairing.match_list_path = str(tmp)
        _match(pycolmap.match_image_pairs, db_path, pairing, conf, guided)


def _mapping_options_incremental(
    conf: SfMConfig, names: Sequence[str], refine_intrinsics: bool
) -> pycolmap.IncrementalPipelineOptions:
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = _num_threads(conf)
    opts.random_seed = conf.seed
    opts.image_names = list(names)
    opts.min_model_size = conf.min_model_size
    opts.multiple_models = True
    opts.extract_colors = False
    opts.ba_global_max_num_iterations = conf.ba_global_max_num_iterations
    opts.ba_refine_focal_length = refine_intrinsics
    opts.ba_refine_extra_params = refine_intrinsics
    opts.ba_refine_principal_point = False
    mapper = opts.mapper
    mapper.abs_pose_min_num_inliers = conf.abs_pose_min_num_inliers
    mapper.init_min_tri_angle = conf.init_min_tri_angle
    mapper.abs_pose_min_inlier_ratio = conf.abs_pose_min_inlier_ratio
    mapper.abs_pose_refine_focal_length = refine_intrinsics
    mapper.abs_pose_refine_extra_params = refine_intrinsics
    mapper.num_threads = _num_threads(conf)
    mapper.random_seed = conf.seed
    return opts


def _mapping_options_global(
    conf: SfMConfig, names: Sequence[str], refine_intrinsics: bool
) -> pycolmap.GlobalPipelineOptions:
    opts = pycolmap.GlobalPipelineOptions()
    opts.num_threads = _num_threads(conf)
    opts.random_seed = conf.seed
    opts.image_names = list(names)
    opts.min_model_size = min(conf.min_model_size, 3)
    mapper = opts.mapper
    mapper.num_threads = _num_threads(conf)
    mapper.random_seed = conf.seed
    mapper.bundle_adjustment.refine_focal_length = refine_intrinsics
    mapper.bundle_adjustment.refine_extra_params = refine_intrinsics
    mapper.bundle_adjustment.refine_principal_point = False
    mapper.global_positioning.use_gpu = False
    mapper.bundle_adjustment.ceres.use_gpu = False
    return opts


def run_mapping(
    db_path: Path,
    image_dir: Path,
    names: Sequence[str],
    out_dir: Path,
    conf: SfMConfig,
    refine_intrinsics: bool,
) -> list[pycolmap.Reconstruction]:
    """Map the images ``names`` with ``conf.mapper``; every model is written atomically to
    ``out_dir/<k>`` (largest first) and returned in that order.

    Args:
        refine_intrinsics: refine focal length and distortion (unknown intrinsics); known
            intrinsics are held fixed.
    """
    tmp = out_dir.with_name(out_dir.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    pycolmap.set_random_seed(conf.seed)
    with colmap_quiet():
        if conf.mapper == "incremental":
            opts = _mapping_options_incremental(conf, names, refine_intrinsics)
            models = pycolmap.incremental_mapping(db_path, image_dir, tmp / "raw", opts)
        else:
            opts = _mapping_options_global(conf, names, refine_intrinsics)
            models = pycolmap.global_mapping(db_path, image_dir, tmp / "raw", opts)
    ordered = sorted(models.values(), key=lambda r: -r.num_reg_images())
    shutil.rmtree(tmp / "raw", ignore_errors=True)
    for k, rec in enumerate(ordered):
        (tmp / str(k)).mkdir()
        rec.write(tmp / str(k))
    shutil.rmtree(out_dir, ignore_errors=True)
    os.replace(tmp, out_dir)
    return ordered


def load_models(out_dir: Path) -> list[pycolmap.Reconstruction]:
    """The models :func:`run_mapping` wrote, largest first."""
    if not out_dir.is_dir():
        return []
    ks = sorted(int(p.name) for p in out_dir.iterdir() if p.name.isdigit())
    return [pycolmap.Reconstruction(out_dir / str(k)) for k in ks]


def _sim3_from_colmap(s: pycolmap.Sim3d) -> Sim3:
    """A pycolmap ``Sim3d`` (``x -> s R x + t``) as the project's :class:`Sim3`."""
    return Sim3(
        float(np.asarray(s.scale)), np.asarray(s.rotation.matrix()), np.asarray(s.translation)
    )


def merge_models(
    models: Sequence[pycolmap.Reconstruction],
    frame_ids: dict[int, int],
    camera: Camera | None,
) -> tuple[ClipPoses, list[dict[str, Any]]]:
    """Frames and points of every model, those aligned to a larger model expressed in its
    frame.

    Each model is aligned (a Sim3 through the reprojections of their common registered
    frames) to the first earlier group it shares frames with; models that align to none start
    a group of their own. A frame registered in several models keeps the pose of the first
    (largest). Group ids are the result's ``model_id``.

    Args:
        models: reconstructions, largest first.
        frame_ids: database image id of every clip frame.
        camera: the clip's intrinsics (``None``: taken from the largest model, refined).

    Returns:
        ``(poses, report)``: the mapper's poses (sources ``"mapper"`` or ``"none"``) and one
        JSON-friendly entry per model.
    """
    id_to_frame = {v: k for k, v in frame_ids.items()}
    if camera is None and models:
        cam_id = next(iter(models[0].images.values())).camera_id
        camera = Camera.from_colmap(models[0].cameras[cam_id])
    groups: list[int] = []  # index of the base model of each group
    posed: dict[int, _Posed] = {}
    points: list[np.ndarray] = []
    point_model: list[np.ndarray] = []
    n_points = 0
    report = []
    for k, rec in enumerate(models):
        group, to_group = len(groups), Sim3.identity()
        for g, base in enumerate(groups):
            if not set(rec.reg_image_ids()) & set(models[base].reg_image_ids()):
                continue
            s = pycolmap.align_reconstructions_via_reprojections(rec, models[base])
            if s is not None:
                group, to_group = g, _sim3_from_colmap(s)
                break
        if group == len(groups):
            groups.append(k)
        ids = np.array(sorted(rec.point3D_ids()), dtype=np.int64)
        index = dict(zip(ids.tolist(), range(n_points, n_points + len(ids)), strict=True))
        xyz = np.array([rec.points3D[int(pid)].xyz for pid in ids]).reshape(-1, 3)
        points.append(to_group.apply(xyz))
        point_model.append(np.full(len(ids), group, dtype=np.int64))
        n_points += len(ids)
        added = 0
        for image_id in rec.reg_image_ids():
            fn = id_to_frame.get(int(image_id))
            if fn is None or fn in posed:
                continue
            image = rec.images[image_id]
            observed = image.get_observation_points2D()
            posed[fn] = _Posed(
                to_group.apply_pose(pose_from_colmap(image)),
                "mapper",
                group,
                np.array(image.get_observation_point2D_idxs(), dtype=np.int64),
                np.array([p.xy for p in observed], dtype=np.float64).reshape(-1, 2),
                np.array([index[int(p.point3D_id)] for p in observed], dtype=np.int64),
            )
            added += 1
        report.append(
            {
                "model": k,
                "model_id": group,
                "aligned_to": None if groups[group] == k else groups[group],
                "registered": int(rec.num_reg_images()),
                "new_frames": added,
                "points": int(len(ids)),
            }
        )
    pts = np.concatenate(points) if points else np.zeros((0, 3))
    pm = np.concatenate(point_model) if point_model else np.zeros(0, dtype=np.int64)
    return _assemble(np.array(sorted(frame_ids)), posed, pts, pm, camera), report


# ---------------------------------------------------------------------------- localisation


@dataclass
class Localization:
    """A pose estimated for one image against the map.

    Attributes:
        T_world_cam: shape ``(4, 4)``.
        model_id: the model whose points it was posed against.
        keypoints: inlier keypoint indices of the image, shape ``(M,)``.
        pixels: their pixels, shape ``(M, 2)``.
        points: the world points they see, shape ``(M, 3)``.
        point_ids: indices of those points in the map, -1 for points triangulated for this
            image (not in the map yet), shape ``(M,)``.
        num_correspondences: 2D-3D correspondences tried.
        camera: the intrinsics used (refined when the focal length was estimated).
    """

    T_world_cam: np.ndarray
    model_id: int
    keypoints: np.ndarray
    pixels: np.ndarray
    points: np.ndarray
    point_ids: np.ndarray
    num_correspondences: int
    camera: Camera

    @property
    def inlier_ratio(self) -> float:
        """Inliers over correspondences tried."""
        return len(self.point_ids) / max(self.num_correspondences, 1)


@dataclass(frozen=True)
class Reference:
    """A posed image of the map, as a reference for localising others.

    Attributes:
        T_world_cam: its pose, shape ``(4, 4)``.
        keypoints: its keypoints that see map points, shape ``(M,)``.
        point_ids: the points they see, shape ``(M,)``.
    """

    T_world_cam: np.ndarray
    keypoints: np.ndarray
    point_ids: np.ndarray


def map_references(poses: ClipPoses, frame_ids: dict[int, int]) -> dict[int, dict[int, Reference]]:
    """The posed frames of every model as references, by model id then database image id."""
    refs: dict[int, dict[int, Reference]] = {}
    for i, fn in enumerate(poses.frame_numbers):
        if poses.source[i] == "none" or int(fn) not in frame_ids:
            continue
        sl = slice(poses.obs_offsets[i], poses.obs_offsets[i + 1])
        refs.setdefault(int(poses.model_id[i]), {})[frame_ids[int(fn)]] = Reference(
            poses.T_world_cam[i], poses.obs_keypoints[sl], poses.obs_point_ids[sl]
        )
    return refs


def pair_matches(db: pycolmap.Database, image_id: int, ref_id: int) -> np.ndarray:
    """Keypoint index pairs ``(M, 2)`` (image, reference): the verified inliers when the pair
    passed geometric verification, else the raw descriptor matches (empty if unmatched)."""
    geometry = db.read_two_view_geometry(image_id, ref_id)
    if geometry.config not in (
        pycolmap.TwoViewGeometryConfiguration.UNDEFINED,
        pycolmap.TwoViewGeometryConfiguration.DEGENERATE,
    ):
        inliers = np.asarray(geometry.inlier_matches)
        if len(inliers):
            return inliers.reshape(-1, 2).astype(np.int64)
    if not db.exists_matches(image_id, ref_id):
        return np.zeros((0, 2), dtype=np.int64)
    return np.asarray(db.read_matches(image_id, ref_id)).reshape(-1, 2).astype(np.int64)


def correspondences_2d3d(
    matches: dict[int, np.ndarray], refs: dict[int, Reference]
) -> tuple[np.ndarray, np.ndarray]:
    """2D-3D correspondences of an image through its matches to posed reference images.

    Args:
        matches: keypoint index pairs ``(M, 2)`` (image, reference) per reference image id.
        refs: the references (their keypoints that see map points).

    Returns:
        ``(keypoint indices (K,), point ids (K,))``, unique pairs.
    """
    kps, pids = [], []
    for ref_id, m in matches.items():
        ref = refs.get(ref_id)
        if ref is None or not len(ref.keypoints) or not len(m):
            continue
        lookup = np.full(int(max(ref.keypoints.max(), m[:, 1].max())) + 1, -1, dtype=np.int64)
        lookup[ref.keypoints] = ref.point_ids
        pid = lookup[m[:, 1]]
        keep = pid >= 0
        kps.append(m[keep, 0])
        pids.append(pid[keep])
    if not kps:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    pairs = np.unique(np.stack([np.concatenate(kps), np.concatenate(pids)], axis=1), axis=0)
    return pairs[:, 0], pairs[:, 1]


def triangulated_correspondences(
    matches: dict[int, np.ndarray],
    refs: dict[int, Reference],
    ref_keypoints: dict[int, np.ndarray],
    skip: np.ndarray,
    camera: Camera,
    conf: SfMConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """New 2D-3D correspondences of an image: its keypoints matched in two or more posed
    references, triangulated from those references' known poses.

    This recovers images whose overlap with the map lies in keypoints the mapper never
    triangulated (fast turns: a frame shares little with each neighbour, but its neighbours
    on either side share that little with each other through it).

    Args:
        matches: keypoint index pairs ``(M, 2)`` (image, reference) per reference image id.
        refs: the references (their poses).
        ref_keypoints: pixels of every keypoint of each reference, ``(N, 2)`` per image id.
        skip: keypoints of the image that already have a correspondence, shape ``(S,)``.
        camera: the references' intrinsics.
        conf: ``loc_min_tri_angle`` (degrees) and ``loc_tri_max_error`` (pixels).

    Returns:
        ``(keypoint indices (K,), world points (K, 3))``.
    """
    views: dict[int, list[tuple[int, int]]] = {}
    skipped = set(np.asarray(skip).tolist())
    for ref_id, m in matches.items():
        if ref_id not in refs:
            continue
        for k, r in m:
            if int(k) not in skipped:
                views.setdefault(int(k), []).append((ref_id, int(r)))
    kps, points = [], []
    for k, seen in views.items():
        if len(seen) < 2:
            continue
        pixels = np.array([ref_keypoints[ref_id][r] for ref_id, r in seen])
        T = np.stack([refs[ref_id].T_world_cam for ref_id, _ in seen])
        try:
            point, errors = triangulate(pixels, camera, T, min_parallax_deg=conf.loc_min_tri_angle)
        except ValueError:
            continue
        if np.all(errors < conf.loc_tri_max_error):
            kps.append(k)
            points.append(point)
    return np.array(kps, dtype=np.int64), np.array(points, dtype=np.float64).reshape(-1, 3)


def estimate_pose(
    pixels: np.ndarray,
    points: np.ndarray,
    camera: Camera,
    conf: SfMConfig,
    estimate_focal: bool = False,
) -> tuple[np.ndarray, np.ndarray, Camera] | None:
    """Absolute pose from 2D-3D correspondences (pycolmap's LO-RANSAC and refinement).

    Args:
        pixels: shape ``(K, 2)``.
        points: world points, shape ``(K, 3)``.
        camera: the intrinsics (its focal length a guess when ``estimate_focal``).
        estimate_focal: estimate and refine the focal length too.

    Returns:
        ``(T_world_cam (4, 4), inlier mask (K,), camera)`` or ``None`` when no pose was found.
    """
    if len(pixels) < 4:
        return None
    cam = camera.to_colmap()
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.estimate_focal_length = estimate_focal
    est.ransac.max_error = conf.loc_max_error
    est.ransac.min_inlier_ratio = conf.loc_min_inlier_ratio
    est.ransac.random_seed = conf.seed
    ref = pycolmap.AbsolutePoseRefinementOptions()
    ref.refine_focal_length = estimate_focal
    with colmap_quiet():
        result = pycolmap.estimate_and_refine_absolute_pose(
            np.ascontiguousarray(pixels, dtype=np.float64),
            np.ascontiguousarray(points, dtype=np.float64),
            cam,
            est,
            ref,
        )
    if result is None:
        return None
    mask = np.asarray(result["inlier_mask"], dtype=bool).reshape(-1)
    used = Camera.from_colmap(cam) if estimate_focal else camera
    return pose_from_colmap(result["cam_from_world"]), mask, used


def localize_images(
    db_path: Path,
    image_ids: Sequence[int],
    poses: ClipPoses,
    frame_ids: dict[int, int],
    camera: Camera,
    conf: SfMConfig,
    estimate_focal: bool = False,
    desc: str = "localising",
    model_ids: Sequence[int] | None = None,
) -> dict[int, Localization]:
    """Pose images against the map of ``poses`` through their matches to its posed frames.

    For each model, the image's matches to that model's frames give 2D-3D correspondences
    (:func:`correspondences_2d3d`, plus :func:`triangulated_correspondences` for keypoints
    matched in several posed frames but seeing no map point); the model with the most is
    used. Poses with fewer than ``conf.loc_min_inliers`` inliers or an inlier ratio under
    ``conf.loc_min_inlier_ratio`` are rejected.

    Args:
        db_path: the database holding the images' features and their matches.
        image_ids: database ids of the images to pose.
        poses: the map (posed frames with their observations, points).
        frame_ids: database image id of every clip frame.
        camera: the images' intrinsics.
        estimate_focal: estimate the focal length (images of unknown intrinsics).
        model_ids: the models to try (default: all).

    Returns:
        The poses found, by image id.
    """
    refs_by_model = map_references(poses, frame_ids)
    if model_ids is not None:
        refs_by_model = {m: refs for m, refs in refs_by_model.items() if m in set(model_ids)}
    ref_keypoints: dict[int, np.ndarray] = {}
    found: dict[int, Localization] = {}
    with open_database(db_path) as db:
        for image_id in tqdm(list(image_ids), desc=desc, unit="image", leave=False):
            image_id = int(image_id)
            keypoints = np.asarray(db.read_keypoints(image_id))
            if not len(keypoints):
                continue
            best = None
            for model_id, refs in refs_by_model.items():
                matches = {
                    r: pair_matches(db, image_id, r) for r in refs if db.exists_matches(image_id, r)
                }
                matches = {r: m for r, m in matches.items() if len(m)}
                kp, pid = correspondences_2d3d(matches, refs)
                for r in matches:
                    if r not in ref_keypoints:
                        ref_keypoints[r] = np.asarray(db.read_keypoints(r))[:, :2].astype(
                            np.float64
                        )
                kp_new, xyz_new = triangulated_correspondences(
                    matches, refs, ref_keypoints, kp, poses.camera, conf
                )
                candidate = (
                    model_id,
                    np.concatenate([kp, kp_new]),
                    np.concatenate([poses.points3d[pid], xyz_new]),
                    np.concatenate([pid, np.full(len(kp_new), -1, dtype=np.int64)]),
                )
                if best is None or len(candidate[1]) > len(best[1]):
                    best = candidate
            if best is None or len(best[1]) < conf.loc_min_inliers:
                continue
            model_id, kp, xyz, pid = best
            estimate = estimate_pose(keypoints[kp, :2], xyz, camera, conf, estimate_focal)
            if estimate is None:
                continue
            T, mask, used = estimate
            loc = Localization(
                T,
                model_id,
                kp[mask],
                keypoints[kp[mask], :2].astype(np.float64),
                xyz[mask],
                pid[mask],
                len(kp),
                used,
            )
            if (
                len(loc.point_ids) >= conf.loc_min_inliers
                and loc.inlier_ratio >= conf.loc_min_inlier_ratio
            ):
                found[image_id] = loc
    return found


def _keyframes(poses: ClipPoses, count: int) -> list[int]:
    """Up to ``count`` posed frames spread evenly over the clip, per model."""
    chosen: list[int] = []
    for model in np.unique(poses.model_id[poses.model_id >= 0]):
        fns = poses.frame_numbers[poses.model_id == model]
        take = np.unique(np.linspace(0, len(fns) - 1, min(count, len(fns))).round().astype(int))
        chosen.extend(int(f) for f in fns[take])
    return chosen


def match_to_keyframes(
    db_path: Path, names: Sequence[str], poses: ClipPoses, conf: SfMConfig
) -> None:
    """Match images (by name) to the clip's posed frames without knowing where they are:
    first to ``conf.keyframes`` posed frames spread evenly over each model, then to the posed
    frames around the ``conf.keyframe_refs`` keyframes each image matched best."""
    frames = frame_images(db_path)
    keyframes = [fn for fn in _keyframes(poses, conf.keyframes) if fn in frames]
    match_pairs(db_path, [(r, frames[k][1]) for r in names for k in keyframes], conf)
    posed = np.array([int(f) for f in poses.frame_numbers[poses.posed] if int(f) in frames])
    if len(keyframes) < 2 or not len(posed):
        return
    radius = max(1, int(np.ceil(np.median(np.diff(sorted(keyframes))))))
    ids = image_ids_by_name(db_path)
    with open_database(db_path) as db:
        pair_ids, counts = db.read_two_view_geometry_num_inliers()
    inliers = dict(zip(pair_ids, counts, strict=True))
    pairs = []
    for r in names:
        scores = np.array(
            [
                inliers.get(pycolmap.image_pair_to_pair_id(ids[r], frames[k][0]), 0)
                for k in keyframes
            ]
        )
        for j in np.argsort(-scores, kind="stable")[: conf.keyframe_refs]:
            if scores[j] > 0:
                near = posed[np.abs(posed - keyframes[j]) <= radius]
                pairs.extend((r, frames[int(f)][1]) for f in near)
    match_pairs(db_path, sorted(set(pairs)), conf)


def _neighbour_pairs(
    targets: Sequence[int], posed: Sequence[int], names: dict[int, str], k: int
) -> list[tuple[str, str]]:
    """Pairs of each target frame with its ``k`` nearest posed frames (by frame number)."""
    posed_arr = np.array(sorted(posed), dtype=np.int64)
    pairs = []
    for t in targets:
        order = np.argsort(np.abs(posed_arr - t), kind="stable")[:k]
        pairs.extend((names[t], names[int(p)]) for p in posed_arr[order])
    return pairs


def localize_unregistered(
    poses: ClipPoses, db_path: Path, conf: SfMConfig
) -> tuple[ClipPoses, dict[str, Any]]:
    """Pose the frames the mapper left without a pose.

    In each of ``conf.loc_rounds`` rounds, every unposed frame is matched to its
    ``conf.loc_neighbors`` nearest posed frames (again, with guided matching, when
    ``conf.loc_guided_matching``; pairs of an earlier round are not matched again) and localised
    (:func:`localize_images`); the points triangulated for a localised frame join the map,
    and frames posed in a round serve as references in the next.

    Returns:
        ``(poses, report)``: the new poses (source ``"localized"``) and counts per round.
    """
    if poses.camera is None:
        raise SfMFailure("cannot localise frames without intrinsics")
    images = frame_images(db_path)
    ids = {fn: image_id for fn, (image_id, _) in images.items()}
    names = {fn: name for fn, (_, name) in images.items()}
    id_to_frame = {v: k for k, v in ids.items()}
    report: dict[str, Any] = {"rounds": []}
    current = poses
    matched: set[tuple[str, str]] = set()
    for r in range(conf.loc_rounds):
        targets = [int(fn) for fn in current.frame_numbers[~current.posed] if int(fn) in ids]
        posed = [int(fn) for fn in current.frame_numbers[current.posed]]
        if not targets or not posed:
            break
        pairs = [
            p
            for p in _neighbour_pairs(targets, posed, names, conf.loc_neighbors)
            if p not in matched
        ]
        match_pairs(db_path, pairs, conf, guided=conf.loc_guided_matching)
        matched.update(pairs)
        if conf.loc_keyframes and r == 0:
            match_to_keyframes(db_path, [names[t] for t in targets], current, conf)
        found = localize_images(
            db_path,
            [ids[t] for t in targets],
            current,
            ids,
            current.camera,
            conf,
            desc=f"localising (round {r + 1})",
        )
        records = _records(current)
        points, point_model = [current.points3d], [current.point_model_id]
        n_points, n_new = len(current.points3d), 0
        for image_id, loc in found.items():
            new = loc.point_ids < 0
            point_ids = loc.point_ids.copy()
            point_ids[new] = n_points + np.arange(int(new.sum()))
            n_points += int(new.sum())
            n_new += int(new.sum())
            points.append(loc.points[new])
            point_model.append(np.full(int(new.sum()), loc.model_id, dtype=np.int64))
            records[id_to_frame[image_id]] = _Posed(
                loc.T_world_cam,
                "localized",
                loc.model_id,
                loc.keypoints,
                loc.pixels,
                point_ids,
                loc.inlier_ratio,
            )
        current = _with_records(
            dataclasses.replace(
                current,
                points3d=np.concatenate(points),
                point_model_id=np.concatenate(point_model),
            ),
            records,
        )
        report["rounds"].append(
            {
                "targets": len(targets),
                "new_pairs": len(pairs),
                "localized": len(found),
                "new_points": n_new,
            }
        )
        log.info(
            "localisation round %d: %d of %d unposed frames posed", r + 1, len(found), len(targets)
        )
        if not found:
            break
    return current, report


# ---------------------------------------------------------------------------- resumable steps


class StepLog:
    """The steps done in a work folder, for resuming (``state.json``).

    Each step is recorded with the fingerprint of the settings it used; a step recorded with
    other settings, or not recorded (an interrupted run), counts as not done.

    Args:
        folder: the work folder.
        key: fingerprint of the inputs and settings every step depends on; a folder made
            with another key is emptied.
    """

    def __init__(self, folder: Path, key: str) -> None:
        self.folder = folder
        self.path = folder / "state.json"
        state: Any = None
        if self.path.is_file():
            try:
                state = read_json(self.path)
            except InputError:
                state = None
        if not isinstance(state, dict) or state.get("key") != key:
            if folder.exists():
                log.info("%s: settings changed or no state, starting afresh", folder)
                for p in folder.iterdir():
                    if p.is_dir() and not p.is_symlink():
                        shutil.rmtree(p)
                    else:
                        p.unlink()
            state = {"key": key, "done": {}}
        folder.mkdir(parents=True, exist_ok=True)
        self.state = state

    def done(self, step: str, key: str = "") -> bool:
        """Whether ``step`` was completed with settings ``key``."""
        entry = self.state["done"].get(step)
        return isinstance(entry, dict) and entry.get("key") == key

    def seconds(self, step: str) -> float:
        """How long ``step`` took when it was done (0 if not done)."""
        entry = self.state["done"].get(step)
        return float(entry.get("seconds", 0.0)) if isinstance(entry, dict) else 0.0

    def mark(self, step: str, seconds: float, key: str = "") -> None:
        """Record ``step`` as done with settings ``key`` (written at once)."""
        self.state["done"][step] = {"seconds": float(seconds), "key": key}
        write_json(self.path, self.state)

    def forget(self, *steps: str) -> None:
        """Record ``steps`` as not done."""
        for step in steps:
            self.state["done"].pop(step, None)
        write_json(self.path, self.state)


_FEATURE_SETTINGS = (
    "camera_model",
    "initial_focal_factor",
    "max_image_size",
    "max_num_features",
    "peak_threshold",
)
_MAPPING_SETTINGS = (
    "overlap",
    "quadratic_overlap",
    "vocab_tree_path",
    "loop_detection_period",
    "two_view_min_inliers",
    "guided_matching",
    "mapper",
    "abs_pose_min_num_inliers",
    "init_min_tri_angle",
    "abs_pose_min_inlier_ratio",
    "ba_global_max_num_iterations",
    "min_model_size",
    "map_every",
    "seed",
)


def _prepare_database(steps: StepLog, db_path: Path, mapping_key: str) -> None:
    """Drop what an interrupted or corrupted run left: the database when its features are
    not complete or SQLite cannot read it, its matches when matching was not completed with
    the current settings (matching and mapping are redone together, so a model never depends
    on the pairs that localisation or registration matched later)."""
    if db_path.exists() and (not steps.done("features") or not database_readable(db_path)):
        log.warning("%s: incomplete or unreadable database, rebuilding it", db_path)
        db_path.unlink()
        for suffix in ("-journal", "-wal", "-shm"):
            Path(str(db_path) + suffix).unlink(missing_ok=True)
        steps.forget("features", "matching", "mapping")
    elif db_path.exists() and not (
        steps.done("matching", mapping_key) and steps.done("mapping", mapping_key)
    ):
        with open_database(db_path) as db:
            db.clear_matches()
            db.clear_two_view_geometries()
        steps.forget("matching", "mapping")


def reconstruct(
    frames: Sequence[tuple[int, str | os.PathLike[str]]],
    work_dir: str | os.PathLike[str],
    conf: SfMConfig,
    camera: Camera | None = None,
) -> ClipPoses:
    """Pose a clip's frames by structure from motion, then localise the frames left out.

    Args:
        frames: ``(frame number, image path)`` of the clip's frames.
        work_dir: folder for the database, the models and the state (reused when resuming).
        conf: settings.
        camera: the frames' intrinsics, held fixed; ``None`` to guess and refine them.

    Returns:
        Poses in the reconstruction's frame (``units="reconstruction"``).

    Raises:
        SfMFailure: when no model could be reconstructed.
        InputError: when a frame file is missing or unreadable.
    """
    work_dir = Path(work_dir)
    items = frame_items(frames)
    if not items:
        raise SfMFailure("the clip has no frames")
    frame_numbers = np.array(sorted(int(fn) for fn, _ in frames), dtype=np.int64)
    settings = dataclasses.asdict(conf)
    key = settings_hash(
        {k: settings[k] for k in _FEATURE_SETTINGS},
        None if camera is None else camera.to_dict(),
        [(name, str(p)) for name, p in items],
    )
    mapping_key = settings_hash({k: settings[k] for k in _MAPPING_SETTINGS})
    steps = StepLog(work_dir, key)
    image_dir = work_dir / "images"
    db_path = work_dir / "database.db"
    models_dir = work_dir / "models"
    names = link_images(items, image_dir)
    _prepare_database(steps, db_path, mapping_key)
    timings: dict[str, float] = {}

    if not steps.done("features"):
        t = time.perf_counter()
        width, height = image_size(items[0][1])
        known = camera is not None
        if known and (camera.width, camera.height) != (width, height):
            raise InputError(
                items[0][1],
                None,
                f"frames of {camera.width}x{camera.height} pixels (the intrinsics' size)",
                f"{width}x{height}",
            )
        extract_features(
            db_path,
            image_dir,
            names,
            camera if known else initial_camera(conf, width, height),
            conf,
            known,
        )
        steps.mark("features", time.perf_counter() - t)
    timings["features"] = steps.seconds("features")
    if not steps.done("matching", mapping_key):
        t = time.perf_counter()
        match_sequential(db_path, conf)
        steps.mark("matching", time.perf_counter() - t, mapping_key)
    timings["matching"] = steps.seconds("matching")
    if not steps.done("mapping", mapping_key):
        t = time.perf_counter()
        keyframes = [n for i, n in enumerate(sorted(names)) if i % conf.map_every == 0]
        run_mapping(
            db_path, image_dir, keyframes, models_dir, conf, refine_intrinsics=camera is None
        )
        steps.mark("mapping", time.perf_counter() - t, mapping_key)
    timings["mapping"] = steps.seconds("mapping")

    models = load_models(models_dir)
    ids = frame_image_ids(db_path)
    if not models:
        raise SfMFailure(
            f"the {conf.mapper} mapper reconstructed no model from {len(items)} frames"
        )
    t = time.perf_counter()
    poses, model_report = merge_models(models, ids, camera)
    timings["merging"] = time.perf_counter() - t
    missing = sorted(set(frame_numbers.tolist()) - set(ids))
    if missing:
        log.warning(
            "%d frames have no features in the database (unreadable?), e.g. %s",
            len(missing),
            missing[:5],
        )
    poses = _assemble(
        frame_numbers, _records(poses), poses.points3d, poses.point_model_id, poses.camera
    )
    n_mapper = int(np.sum(poses.source == "mapper"))
    log.info(
        "mapper: %d of %d frames posed in %d models", n_mapper, len(frame_numbers), len(models)
    )
    report: dict[str, Any] = {
        "models": model_report,
        "mapper_posed": n_mapper,
        "frames_without_features": len(missing),
    }
    if conf.localize:
        t = time.perf_counter()
        poses, report["localization"] = localize_unregistered(poses, db_path, conf)
        timings["localization"] = time.perf_counter() - t
    return dataclasses.replace(
        poses, timings=timings, report=report, settings_hash=settings_hash(key, mapping_key)
    )
