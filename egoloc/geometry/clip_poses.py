"""The pose stage of one clip: intrinsics, reconstruction, localisation, registration.

:func:`pose_clip` chains the steps, each one call::

    camera = calibrate(frames, work_dir / "calibration", conf)   # unless intrinsics are given
    poses = reconstruct(frames, work_dir / "sfm", conf, camera)  # mapper + localised frames
    poses = register(poses, renderings, work_dir / "sfm", conf)  # to the scan frame (metres)
    poses = verify_poses(poses, conf)                            # flag what no check supports
    poses.save(work_dir)                                         # poses.json + poses.npz
    return poses.trusted()                                       # what the stages answer from

and is skipped when ``work_dir/poses.json`` exists with the same settings hash (settings,
intrinsics, frame files, renderings). A clip that cannot be posed (too few sharp frames to
calibrate, nothing reconstructed, unreadable frames) is saved as a :class:`ClipPoses` whose
``failure`` says why and whose frames all have source ``"none"``; renderings that do not
register leave the poses in reconstruction units with ``failure`` set. Either way other clips
are unaffected, and an interrupted run resumes from the steps it finished
(:class:`egoloc.geometry.sfm.steps.StepLog`). Every pose is checked
(:func:`egoloc.geometry.sfm.verify.verify_poses`): the saved poses keep the unverified ones,
listed in ``unverified`` with why, and the stages get them without those poses
(:meth:`~egoloc.geometry.sfm.record.ClipPoses.trusted`), so neither the VQ3D pipeline nor
``egoloc locate`` answers from a pose no check supports.

The result is a :class:`egoloc.geometry.sfm.record.ClipPoses`; the settings are an
:class:`egoloc.geometry.sfm.config.SfMConfig`.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from collections.abc import Sequence
from pathlib import Path

from egoloc.errors import InputError
from egoloc.geometry.calibration import calibrate
from egoloc.geometry.camera import Camera
from egoloc.geometry.registration import ReferenceRenderings, register
from egoloc.geometry.sfm.config import SfMConfig, SfMFailure
from egoloc.geometry.sfm.reconstruction import reconstruct
from egoloc.geometry.sfm.record import POSES_JSON, ClipPoses
from egoloc.geometry.sfm.verify import verify_poses
from egoloc.utils.io import read_json

log = logging.getLogger("egoloc.poses")


def pose_clip(
    frames: Sequence[tuple[int, str | os.PathLike[str]]],
    renderings: ReferenceRenderings | None,
    work_dir: str | os.PathLike[str],
    conf: SfMConfig,
    camera: Camera | None = None,
    overwrite: bool = False,
) -> ClipPoses:
    """Pose every frame of a clip and register it to the scan frame, with caching.

    Args:
        frames: ``(frame number, image path)`` of the clip's frames.
        renderings: the scan's reference renderings; ``None`` to stay in reconstruction units.
        work_dir: the clip's folder for this stage.
        conf: settings.
        camera: the frames' intrinsics (Ego4D's per-scan file); ``None`` to self-calibrate.
        overwrite: recompute even when a cached result with the same settings exists.

    Returns:
        The clip's trusted poses (those saved in ``work_dir`` less the unverified ones, still
        listed in ``unverified``); check ``failure`` and ``registered``.
    """
    work_dir = Path(work_dir)
    if conf.camera_per_image:
        raise InputError("SfMConfig", "camera_per_image",
                         "false for a clip's frames (one camera: the stages read its intrinsics)",
                         True)  # fmt: skip
    conf = conf.for_clip(len(frames))
    key = conf.fingerprint(
        None if camera is None else camera.to_dict(),
        sorted((int(fn), str(p)) for fn, p in frames),
        None if renderings is None else renderings.fingerprint(),
    )
    cached = work_dir / POSES_JSON
    if not overwrite and cached.is_file():
        try:
            if read_json(cached).get("settings_hash") == key:
                log.info("%s: poses cached", work_dir)
                return ClipPoses.load(work_dir).trusted()
        except (InputError, AttributeError):
            log.warning("%s: unreadable cached poses, posing again", cached)
    t = time.perf_counter()
    timings: dict[str, float] = {}
    try:
        if camera is None:
            camera = calibrate(frames, work_dir / "calibration", conf)
            timings["calibration"] = time.perf_counter() - t
        poses = reconstruct(frames, work_dir / "sfm", conf, camera)
        if renderings is not None:
            poses = register(poses, renderings, work_dir / "sfm", conf)
        poses = verify_poses(poses, conf)
    except (SfMFailure, InputError) as e:
        log.error("%s: clip not posed: %s", work_dir, e)
        poses = ClipPoses.unposed([fn for fn, _ in frames], camera, failure=str(e))
    timings.update(poses.timings)
    timings["total"] = time.perf_counter() - t
    poses = dataclasses.replace(poses, timings=timings, settings_hash=key)
    poses.save(work_dir)
    summary = poses.summary()
    log.info(
        "%s: %d/%d frames posed (%d mapper, %d localised, %d of them unverified), %s",
        work_dir,
        summary["mapper"] + summary["localized"],
        summary["frames"],
        summary["mapper"],
        summary["localized"],
        summary["unverified"],
        "registered" if poses.registered else f"not registered ({poses.failure})",
    )
    return poses.trusted()
