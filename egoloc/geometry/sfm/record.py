"""The posed-clip record, :class:`ClipPoses`: every frame's pose (or none) with the sparse
points of one clip, and its files (``poses.json`` and ``poses.npz``).

Conventions: poses follow :mod:`egoloc.geometry.pose` (``T_world_cam``); pixels follow
:mod:`egoloc.geometry.camera`. A frame's pose has a source: ``"mapper"`` (registered by the
mapper), ``"localized"`` (posed afterwards against the map) or ``"none"`` (no pose; its
``T_world_cam`` is NaN). Its quality is the number of 2D-3D inliers supporting it and, for
localised frames, the inlier ratio of its correspondences. A pose that a check could not
verify (:mod:`egoloc.geometry.sfm.verify`) keeps its values but is listed in ``unverified``
with the reason; :meth:`ClipPoses.trusted` drops such poses before anything answers from
them. A clip's frames share one camera (``camera``); images posed each with their own
intrinsics (a folder of photos, ``SfMConfig.camera_per_image``) keep them in
``frame_cameras``, and :meth:`ClipPoses.camera_of` gives any frame's.

While a result is assembled, each posed frame is a :class:`PosedFrame`;
:func:`assemble_poses` packs them into a :class:`ClipPoses` and :func:`posed_frames` unpacks
them again.
"""

from __future__ import annotations

import dataclasses
import os
import uuid
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from egoloc.errors import InputError
from egoloc.geometry.camera import Camera
from egoloc.geometry.sim3 import Sim3
from egoloc.utils.io import atomic_path, check_zip, read_json, write_json

SOURCES = ("none", "mapper", "localized")
"""The possible pose sources, in order of the codes stored on disk."""

POSES_JSON = "poses.json"
POSES_NPZ = "poses.npz"
_FORMAT = "egoloc-clip-poses"


@dataclass(eq=False)
class ClipPoses:
    """Every frame's pose (or none) with the sparse points of one clip.

    Attributes:
        camera: the intrinsics of the clip's frames (``None`` when unknown: failure); where
            frames have their own (``frame_cameras``), the one the others fall back to.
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
        unverified: posed frames whose pose could not be verified, by frame number, with why
            (in words); :meth:`trusted` unposes them.
        frame_cameras: the intrinsics of posed frames that have their own, by frame number
            (empty when every frame has ``camera``'s).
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
    unverified: dict[int, str] = field(default_factory=dict)
    frame_cameras: dict[int, Camera] = field(default_factory=dict)

    @classmethod
    def unposed(
        cls, frame_numbers: ArrayLike, camera: Camera | None = None, failure: str | None = None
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

    @property
    def verified(self) -> np.ndarray:
        """Which frames have a pose that no check refused, shape ``(F,)`` bool."""
        flagged = np.isin(self.frame_numbers, np.array(sorted(self.unverified), dtype=np.int64))
        return self.posed & ~flagged

    def trusted(self) -> ClipPoses:
        """A copy where the frames of unverified poses have no pose (``unverified`` still says
        which and why): what the stages answer from."""
        return self.unpose(self.posed & ~self.verified)

    def index(self, frame_number: int) -> int:
        """The row of a frame number; :class:`KeyError` when the clip does not have it."""
        i = int(np.searchsorted(self.frame_numbers, frame_number))
        if i >= len(self.frame_numbers) or self.frame_numbers[i] != frame_number:
            raise KeyError(f"frame {frame_number} is not a frame of this clip")
        return i

    def camera_of(self, frame_number: int) -> Camera | None:
        """The intrinsics of a frame: its own when it has them, else the clip's ``camera``."""
        return self.frame_cameras.get(int(frame_number), self.camera)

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
        return replace_frames(
            self, {fn: r for fn, r in posed_frames(self).items() if not mask[self.index(fn)]}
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
            "unverified": len(self.unverified),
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
                np.savez_compressed(f, allow_pickle=False, **arrays)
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
            "unverified": {str(fn): why for fn, why in sorted(self.unverified.items())},
            "frame_cameras": {str(fn): c.to_dict() for fn, c in sorted(self.frame_cameras.items())},
            "summary": self.summary(),
        }
        path = directory / POSES_JSON
        write_json(path, meta, checksum=True)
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
        meta = read_json(meta_path, _FORMAT, checksum=True)
        if not npz_path.is_file():
            raise InputError(npz_path, None, "an existing file (written with poses.json)")
        check_zip(npz_path)
        try:
            with np.load(npz_path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as e:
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
        unverified = meta.get("unverified") or {}
        if not isinstance(unverified, dict) or not all(
            isinstance(k, str) and k.lstrip("-").isdigit() and isinstance(v, str)
            for k, v in unverified.items()
        ):
            raise InputError(meta_path, "unverified", "an object of frame number -> reason")
        frame_cameras = meta.get("frame_cameras") or {}
        if not isinstance(frame_cameras, dict) or not all(
            isinstance(k, str) and k.lstrip("-").isdigit() for k in frame_cameras
        ):
            raise InputError(meta_path, "frame_cameras", "an object of frame number -> camera")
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
            unverified={int(k): v for k, v in unverified.items()},
            frame_cameras={
                int(k): Camera.from_dict(v, f"{meta_path}: frame_cameras: {k}")
                for k, v in frame_cameras.items()
            },
        )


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
    "frame_cameras",
)


@dataclass
class PosedFrame:
    """One frame's pose while a result is being assembled.

    Attributes:
        T_world_cam: shape ``(4, 4)``.
        source: ``"mapper"`` or ``"localized"``.
        model_id: the reconstruction the pose belongs to.
        keypoints: keypoint indices of its observations in the database image, shape ``(M,)``.
        pixels: their pixels, shape ``(M, 2)``.
        point_ids: the points they see, indices into the result's points, shape ``(M,)``.
        inlier_ratio: inliers over correspondences (localised frames), else NaN.
        camera: its own intrinsics, ``None`` when it has the clip's.
    """

    T_world_cam: np.ndarray
    source: str
    model_id: int
    keypoints: np.ndarray
    pixels: np.ndarray
    point_ids: np.ndarray
    inlier_ratio: float = float("nan")
    camera: Camera | None = None


def assemble_poses(
    frame_numbers: np.ndarray,
    posed: dict[int, PosedFrame],
    points3d: np.ndarray,
    point_model_id: np.ndarray,
    camera: Camera | None,
) -> ClipPoses:
    """Pack per-frame records into a :class:`ClipPoses`.

    Args:
        frame_numbers: the clip's frames, shape ``(F,)``.
        posed: the posed ones, by frame number; the others get no pose.
        points3d: the sparse points, shape ``(P, 3)``.
        point_model_id: their models, shape ``(P,)``.
        camera: the intrinsics.
    """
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
        if p.camera is not None:
            out.frame_cameras[int(fn)] = p.camera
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


def replace_frames(poses: ClipPoses, records: dict[int, PosedFrame]) -> ClipPoses:
    """``poses`` with its per-frame fields replaced by ``records`` (frames, points and the
    rest unchanged)."""
    packed = assemble_poses(
        poses.frame_numbers, records, poses.points3d, poses.point_model_id, poses.camera
    )
    return dataclasses.replace(poses, **{name: getattr(packed, name) for name in _PER_FRAME})


def posed_frames(poses: ClipPoses) -> dict[int, PosedFrame]:
    """The per-frame records of a result's posed frames, by frame number (inverse of
    :func:`assemble_poses`)."""
    records = {}
    for i, fn in enumerate(poses.frame_numbers):
        if poses.source[i] == "none":
            continue
        sl = slice(poses.obs_offsets[i], poses.obs_offsets[i + 1])
        records[int(fn)] = PosedFrame(
            poses.T_world_cam[i].copy(),
            str(poses.source[i]),
            int(poses.model_id[i]),
            poses.obs_keypoints[sl].copy(),
            poses.obs_pixels[sl].copy(),
            poses.obs_point_ids[sl].copy(),
            float(poses.inlier_ratio[i]),
            poses.frame_cameras.get(int(fn)),
        )
    return records
