"""Poses of a folder of photos in no order (or a video's frames), checked, and registered to
known camera centres when some are given: :func:`pose_folder`.

The images are the folder's ``.jpg``/``.jpeg``/``.png`` files in natural name order
(``geo_2`` before ``geo_10``); image ``k`` of that order is frame ``k`` of the
:class:`~egoloc.geometry.sfm.record.ClipPoses` (its names are listed beside the poses). They must
all have one size; their intrinsics are unknown and refined by the mapper, each image's own with
``SfMConfig.camera_per_image`` (``ClipPoses.frame_cameras``), else one camera's. The chain::

    frames = folder_frames(images_dir)                    # (frame, path), all one size
    poses = reconstruct(frames, work_dir, conf)           # matching="unordered" or sequential
    poses = join_models(poses, work_dir / "database.db", conf)  # smaller models into the largest
    poses, regs = register_to_known(poses, known, conf)   # a Sim3 per model, to the centres
    poses = verify_poses(poses, conf)                     # flags what no check supports
    poses, errors = flag_far_from_known(poses, known, m)  # flags centres far from the given

:func:`pose_folder` runs it with a progress bar over the steps and returns a
:class:`FolderPoses`: the poses (flagged ones included; ``trusted()`` drops them), the image
names, the registrations and a row per image.

When the mapper splits the images into several models, the images of the smaller ones are
localised in the largest one like frames it left out (:func:`join_models`); those it cannot
place keep their own model. Each model is then registered on its own
(:func:`register_to_known`): a model still apart from the largest one is placed in the known
frame by its own images' centres, or, when fewer than ``reg_min_renderings`` of them agree, its
poses are dropped there (never placed in another model's frame). Without known centres the
models stay apart, told apart by ``model_id``, in reconstruction units.
"""

from __future__ import annotations

import dataclasses
import logging
import re
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from egoloc.errors import InputError
from egoloc.geometry.registration import (
    Registration,
    apply_registration,
    estimate_registration,
)
from egoloc.geometry.sfm.config import SfMConfig
from egoloc.geometry.sfm.database import image_size, writing_database
from egoloc.geometry.sfm.localization import localize_unregistered
from egoloc.geometry.sfm.reconstruction import reconstruct
from egoloc.geometry.sfm.record import ClipPoses, posed_frames, replace_frames
from egoloc.geometry.sfm.verify import flag_far_from_known, pose_fits, verify_poses

log = logging.getLogger("egoloc.poses")

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
"""The files of a folder that are its images (any case)."""


def natural_key(name: str) -> list[str | int]:
    """Sort key putting ``geo_2`` before ``geo_10``: digit runs compare as numbers."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name)]


def folder_frames(images_dir: str | Path) -> list[tuple[int, Path]]:
    """The images of a folder as ``(frame number, path)``, in natural name order.

    Raises:
        InputError: naming the folder when it has fewer than two images, or the image that
            cannot be read or whose size differs from the first's.
    """
    folder = Path(images_dir)
    if not folder.is_dir():
        raise InputError(folder, None, "a folder of images")
    paths = sorted(
        (p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES),
        key=lambda p: natural_key(p.name),
    )
    if len(paths) < 2:
        found = "none" if not paths else f"one ({paths[0].name})"
        raise InputError(folder, None, f"at least two images ({', '.join(IMAGE_SUFFIXES)})", found)
    size = image_size(paths[0])
    for path in paths[1:]:
        other = image_size(path)
        if other != size:
            raise InputError(
                path,
                None,
                f"{size[0]}x{size[1]} pixels like {paths[0].name} (images of one size)",
                f"{other[0]}x{other[1]}",
            )
    return list(enumerate(paths))


def known_centres(
    renderings: Sequence[tuple[str, np.ndarray]],
    frames: Sequence[tuple[int, Path]],
    source: str | Path,
    min_lines: int = 3,
) -> dict[int, np.ndarray]:
    """Known camera centres (``name X Y Z`` lines, as
    :func:`egoloc.data.ego4d.renderings.load_renderings` reads them) by frame number.

    Args:
        renderings: ``(image name, centre (3,))``.
        frames: the folder's images (:func:`folder_frames`).
        source: the file the lines came from (for errors).
        min_lines: the fewest lines a Sim3 needs.

    Raises:
        InputError: naming ``source`` when a line names no image of the folder, or when fewer
            than ``min_lines`` lines are given.
    """
    by_name = {path.name: fn for fn, path in frames}
    out: dict[int, np.ndarray] = {}
    for name, centre in renderings:
        if name not in by_name:
            folder = frames[0][1].parent
            raise InputError(source, name, f"the name of an image in {folder}", "no such image")
        out[by_name[name]] = np.asarray(centre, dtype=np.float64).reshape(3)
    if len(out) < min_lines:
        raise InputError(
            source, None, f"at least {min_lines} 'name X Y Z' lines (a Sim3 needs three)", len(out)
        )
    return out


def join_models(poses: ClipPoses, db_path: Path, conf: SfMConfig) -> ClipPoses:
    """The images of the models other than the largest (``model_id`` 0) localised in it
    (:func:`~egoloc.geometry.sfm.localization.localize_unregistered`, its thresholds); those it
    cannot place keep their pose in their own model.

    Returns:
        The poses; ``report["joined"]`` counts the images tried and those joined.
    """
    smaller = poses.posed & (poses.model_id > 0)
    if not smaller.any():
        return poses
    with writing_database(db_path):  # the localisation's matches are kept for a rerun
        trial, _ = localize_unregistered(poses.unpose(smaller), db_path, conf)
    records, original = posed_frames(trial), posed_frames(poses)
    tried = [int(fn) for fn in poses.frame_numbers[smaller]]
    kept = [fn for fn in tried if fn not in records]
    records.update({fn: original[fn] for fn in kept})  # their point ids are still valid
    log.info("%d images of the smaller models: %d localised in the largest", len(tried),
             len(tried) - len(kept))  # fmt: skip
    joined = replace_frames(trial, records)
    report = {"tried": len(tried), "joined": len(tried) - len(kept)}
    return dataclasses.replace(joined, report={**poses.report, "joined": report})


def register_to_known(
    poses: ClipPoses, known: Mapping[int, np.ndarray], conf: SfMConfig
) -> tuple[ClipPoses, list[Registration]]:
    """Register each model to the known centres by the robust Sim3 of the VQ3D pipeline's
    renderings (:func:`egoloc.geometry.registration.estimate_registration`, RANSAC with
    ``conf.reg_max_error`` metres).

    Args:
        poses: in reconstruction units.
        known: frame number -> known centre, shape ``(3,)``, metres.
        conf: the ``reg_*`` settings.

    Returns:
        ``(poses, registrations)``: the registered models in the known frame (those that did
        not register lose their poses; ``failure`` set when none did), and each model's
        registration (its ``names`` are frame numbers as text).
    """
    registrations = []
    for model in np.unique(poses.model_id[poses.model_id >= 0]):
        rows = np.flatnonzero((poses.model_id == model) & poses.posed)
        rows = np.array([i for i in rows if int(poses.frame_numbers[i]) in known], dtype=np.int64)
        fns = [int(poses.frame_numbers[i]) for i in rows]
        registrations.append(
            estimate_registration(
                int(model),
                [str(fn) for fn in fns],
                poses.T_world_cam[rows, :3, 3].reshape(-1, 3),
                np.array([known[fn] for fn in fns]).reshape(-1, 3),
                conf,
            )
        )
    if not any(r.sim3 is not None for r in registrations):
        why = "; ".join(r.failure or "" for r in registrations) or "no posed image"
        return dataclasses.replace(poses, failure=f"registration failed: {why}"), registrations
    for r in registrations:
        if r.sim3 is None:
            log.warning("model %d not registered (%s): its poses are dropped", r.model_id,
                        r.failure)  # fmt: skip
    return apply_registration(poses, registrations), registrations


@dataclass
class FolderPoses:
    """The poses of a folder of images.

    Attributes:
        poses: frame ``k`` is image ``names[k]``; flagged poses are kept, listed in
            ``poses.unverified``.
        names: the image names in frame order, shape ``(F,)``.
        registrations: each model's registration to the known centres (empty without).
        centre_errors: frame -> distance of its registered centre from the known one, metres.
        timings: seconds per step.
    """

    poses: ClipPoses
    names: list[str]
    registrations: list[Registration] = field(default_factory=list)
    centre_errors: dict[int, float] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)

    def rows(self) -> list[dict[str, Any]]:
        """One JSON-friendly row per image: ``image``, ``posed``, ``verified``, ``reason`` (why
        not verified, else ``None``), ``model``, ``inliers``, ``reprojection_error_px``,
        ``focal_px`` (its intrinsics' focal length, mean of x and y), ``centre_error_m``
        (``None`` without a known centre); ``None`` where unposed."""
        fits = pose_fits(self.poses)
        out = []
        for i, fn in enumerate(int(f) for f in self.poses.frame_numbers):
            posed = bool(self.poses.posed[i])
            fit = fits.get(fn)
            error = self.centre_errors.get(fn)
            camera = self.poses.camera_of(fn)
            out.append(
                {
                    "image": self.names[i],
                    "posed": posed,
                    "verified": bool(self.poses.verified[i]),
                    "reason": self.poses.unverified.get(fn),
                    "model": int(self.poses.model_id[i]) if posed else None,
                    "inliers": int(self.poses.num_inliers[i]),
                    "reprojection_error_px": (
                        None if fit is None or not np.isfinite(fit.mean_error) else fit.mean_error
                    ),
                    "focal_px": (
                        float(np.mean(camera.focal)) if posed and camera is not None else None
                    ),
                    "centre_error_m": error,
                }
            )
        return out


def pose_folder(
    frames: Sequence[tuple[int, Path]],
    work_dir: str | Path,
    conf: SfMConfig,
    known: Mapping[int, np.ndarray] | None = None,
    known_max_error: float = 0.05,
) -> FolderPoses:
    """Pose a folder's images, check every pose and register to known centres when given.

    Args:
        frames: the images (:func:`folder_frames`).
        work_dir: the SfM folder (database, models, step log: a rerun resumes from it).
        conf: settings (``matching`` "unordered" for photos in no order).
        known: frame -> known centre (:func:`known_centres`), ``None`` for none.
        known_max_error: metres: a registered centre farther from its known one is flagged.

    Returns:
        The :class:`FolderPoses`.

    Raises:
        SfMFailure: when nothing could be reconstructed.
    """
    steps = ["reconstruction", "registration", "verification"] if known else [
        "reconstruction", "verification"]  # fmt: skip
    timings: dict[str, float] = {}
    registrations: list[Registration] = []
    errors: dict[int, float] = {}
    with tqdm(total=len(steps), desc="poses", unit="step") as bar:
        bar.set_postfix_str("reconstruction")
        t = time.perf_counter()
        poses = reconstruct(frames, Path(work_dir), conf)
        poses = join_models(poses, Path(work_dir) / "database.db", conf)
        timings = {**poses.timings, "reconstruction": time.perf_counter() - t}
        bar.update()
        if known:
            bar.set_postfix_str("registration")
            t = time.perf_counter()
            poses, registrations = register_to_known(poses, known, conf)
            timings["registration"] = time.perf_counter() - t
            bar.update()
        bar.set_postfix_str("verification")
        t = time.perf_counter()
        poses = verify_poses(poses, conf)
        if known and poses.registered:
            poses, errors = flag_far_from_known(poses, known, known_max_error)
        timings["verification"] = time.perf_counter() - t
        bar.update()
    names = [Path(path).name for _, path in sorted(frames, key=lambda f: int(f[0]))]
    poses = dataclasses.replace(poses, timings=timings)
    return FolderPoses(poses, names, registrations, errors, timings)
