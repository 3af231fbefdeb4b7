"""Camera poses of one clip by structure from motion with pycolmap, every frame posed or
explicitly marked unposed: :func:`reconstruct`.

It chains small steps, each a helper of its own:

1. :func:`~egoloc.geometry.sfm.database.link_images`: the clip's frames appear in
   ``work_dir/images/frames/`` under names that carry their frame numbers (``000123.jpg``),
   symbolic links where possible;
2. :func:`~egoloc.geometry.sfm.features.extract_features`: SIFT into ``work_dir/database.db``,
   one camera for every frame (known intrinsics, held fixed later, or an initial guess that
   the mapper refines), or with ``camera_per_image`` (a folder of photos) a camera each with
   that guess;
3. :func:`~egoloc.geometry.sfm.matching.match_sequential`: each frame against its
   ``overlap`` successors (plus quadratic steps), with loop detection when a vocabulary tree
   is given; images in no order (``matching="unordered"``) by
   :func:`~egoloc.geometry.sfm.matching.match_unordered` (every pair, or retrieved ones); or,
   with ``map_every`` k > 1, the map frames (one in each run of k, the one with most
   keypoints: :func:`~egoloc.geometry.sfm.matching.choose_map_frames`) so among themselves
   and every other frame with its ``map_neighbors`` nearest map frames
   (:func:`~egoloc.geometry.sfm.matching.map_frame_pairs`);
4. :func:`~egoloc.geometry.sfm.mapping.run_mapping`: COLMAP's incremental mapper (the
   paper's settings) or the global mapper, every model kept, on the map frames (with a camera
   each, the cameras whose focal lengths agree are pooled after:
   :func:`~egoloc.geometry.sfm.mapping.pool_intrinsics`);
5. :func:`~egoloc.geometry.sfm.mapping.merge_models`: models that share registered frames
   are aligned into the largest one; the others stay separate, told apart by ``model_id``;
6. :func:`~egoloc.geometry.sfm.localization.localize_unregistered`: frames the mapper left
   out are posed against the map through their matches with the nearest posed frames; those
   it cannot place so are matched, wherever they may be looking, to keyframes of the whole
   clip (:func:`~egoloc.geometry.sfm.matching.match_to_keyframes`) and tried again;
7. :func:`~egoloc.geometry.sfm.mapping.extend_model` (``extend``): when frames are still
   unposed, the incremental mapper goes on from the largest model over them (with the
   matches localisation added, and looser registration thresholds), the models are merged
   again with the grown one first, and the frames still left are localised again. A resumed
   run whose extension was done takes its grown model at once, as the run it resumes did.

Resuming: ``work_dir/state.json`` (:class:`~egoloc.geometry.sfm.steps.StepLog`) records each
step done with the hash of the settings it used. Other frames, intrinsics or feature settings
rebuild the folder; other matching or mapping settings redo matching and mapping; a step not
recorded (an interrupted run) is redone from its start, and a database that SQLite cannot read
or that changed at rest (its seal, :func:`~egoloc.geometry.sfm.database.writing_database`) is
rebuilt; a model folder that COLMAP cannot read is redone by its step (the mapper's with the
matching). Localisation is recomputed on every call (it takes seconds).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from egoloc.errors import InputError
from egoloc.geometry.camera import Camera
from egoloc.geometry.sfm.config import SfMConfig, SfMFailure
from egoloc.geometry.sfm.database import (
    database_intact,
    frame_image_ids,
    frame_items,
    frame_number,
    image_size,
    keypoint_counts,
    link_images,
    open_database,
    remove_database,
    writing_database,
)
from egoloc.geometry.sfm.features import extract_features, initial_camera
from egoloc.geometry.sfm.localization import localize_unregistered
from egoloc.geometry.sfm.mapping import extend_model, load_models, merge_models, run_mapping
from egoloc.geometry.sfm.matching import (
    choose_map_frames,
    map_frame_pairs,
    match_pairs,
    match_sequential,
    match_unordered,
)
from egoloc.geometry.sfm.record import ClipPoses
from egoloc.geometry.sfm.steps import StepLog
from egoloc.utils.io import settings_hash

log = logging.getLogger("egoloc.sfm")


def _prepare_database(steps: StepLog, db_path: Path, mapping_key: str) -> None:
    """Drop what an interrupted or corrupted run left: the database when its features are
    not complete or SQLite cannot read it, its matches when matching was not completed with
    the current settings (matching and mapping are redone together, so a model never depends
    on the pairs that localisation or registration matched later)."""
    if db_path.exists() and (not steps.done("features") or not database_intact(db_path)):
        log.warning("%s: incomplete, unreadable or damaged database, rebuilding it", db_path)
        remove_database(db_path)
        steps.forget("features", "matching", "mapping", "extension")
    elif db_path.exists() and not (
        steps.done("matching", mapping_key) and steps.done("mapping", mapping_key)
    ):
        with writing_database(db_path), open_database(db_path) as db:
            db.clear_matches()
            db.clear_two_view_geometries()
        steps.forget("matching", "mapping", "extension")


def _cached_models(
    steps: StepLog, step: str, key: str, folder: Path, *after: str
) -> list[pycolmap.Reconstruction] | None:
    """The models that ``step``, done with settings ``key``, wrote to ``folder``; ``None``
    when it is not done, or when they cannot be read: then it and the steps ``after`` it are
    forgotten, to be redone."""
    if not steps.done(step, key):
        return None
    try:
        return load_models(folder)
    except InputError as e:
        log.warning("%s; redoing the %s", e, step)
        steps.forget(step, *after)
        return None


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
        camera: the frames' intrinsics, held fixed; ``None`` to guess and refine them (one
            camera for all, or with ``conf.camera_per_image`` one for each frame).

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
    conf = conf.for_clip(len(items))
    if camera is not None:  # known intrinsics are every frame's
        conf = dataclasses.replace(conf, camera_per_image=False)
    frame_numbers = np.array(sorted(int(fn) for fn, _ in frames), dtype=np.int64)
    key = conf.fingerprint(
        None if camera is None else camera.to_dict(),
        [(name, str(p)) for name, p in items],
        step="features",
    )
    mapping_key = conf.fingerprint(step="mapping")
    steps = StepLog(work_dir, key)
    image_dir = work_dir / "images"
    db_path = work_dir / "database.db"
    models_dir = work_dir / "models"
    names = link_images(items, image_dir)
    # damaged models are redone with their matching (before the database is prepared for it)
    models = _cached_models(steps, "mapping", mapping_key, models_dir, "extension")
    _prepare_database(steps, db_path, mapping_key)
    timings: dict[str, float] = {}

    if not steps.done("features"):
        t = time.perf_counter()
        width, height = image_size(items[0][1])
        if camera is not None and (camera.width, camera.height) != (width, height):
            raise InputError(
                items[0][1],
                None,
                f"frames of {camera.width}x{camera.height} pixels (the intrinsics' size)",
                f"{width}x{height}",
            )
        with writing_database(db_path):
            extract_features(
                db_path,
                image_dir,
                names,
                initial_camera(conf, width, height) if camera is None else camera,
                conf,
                camera is not None,
            )
        steps.mark("features", time.perf_counter() - t)
    timings["features"] = steps.seconds("features")
    ordered = sorted(names)  # frame names carry their numbers: time order
    every = conf.map_every or 1  # decided by for_clip
    map_names = ordered
    if every > 1:
        map_names = choose_map_frames(ordered, keypoint_counts(db_path, ordered), every)
    if not steps.done("matching", mapping_key):
        t = time.perf_counter()
        with writing_database(db_path):
            if every > 1:
                match_pairs(db_path, map_frame_pairs(ordered, map_names, conf), conf)
            elif conf.matching == "unordered":
                match_unordered(db_path, ordered, conf)
            else:
                match_sequential(db_path, conf)
        steps.mark("matching", time.perf_counter() - t, mapping_key)
    timings["matching"] = steps.seconds("matching")
    if not steps.done("mapping", mapping_key):
        t = time.perf_counter()
        run_mapping(
            db_path, image_dir, map_names, models_dir, conf, refine_intrinsics=camera is None
        )
        steps.mark("mapping", time.perf_counter() - t, mapping_key)
        models = None
    timings["mapping"] = steps.seconds("mapping")
    if models is None:
        models = load_models(models_dir)
    if not models:
        raise SfMFailure(
            f"the {conf.mapper} mapper reconstructed no model from {len(items)} frames"
        )
    # a read rewrites the file too (SQLite folds its write-ahead log back in): one block seals
    # the database after the reads and the localisation's matches (kept for a rerun)
    with writing_database(db_path):
        ids = frame_image_ids(db_path)
        t = time.perf_counter()
        poses, model_report = merge_models(
            models, ids, camera, frame_numbers, conf.camera_per_image
        )
        timings["merging"] = time.perf_counter() - t
        missing = sorted(set(frame_numbers.tolist()) - set(ids))
        if missing:
            log.warning(
                "%d frames have no features in the database (unreadable?), e.g. %s",
                len(missing),
                missing[:5],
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
            # the frames left out of the map were matched with their nearest map frames already
            left_out = (frame_number(n) for n in set(ordered) - set(map_names))
            matched = {fn for fn in left_out if fn is not None}
            ext_key = conf.fingerprint(key, mapping_key)
            # a resumed run takes the grown model of the run it resumes as that run did,
            # whatever a first localisation would pose this time
            cached = (
                _cached_models(steps, "extension", ext_key, work_dir / "extended")
                if conf.extend
                else None
            )
            extended = cached or []
            if not extended:
                poses, report["localization"] = localize_unregistered(poses, db_path, conf, matched)
                timings["localization"] = time.perf_counter() - t
            if conf.extend and cached is None:
                unposed = set(poses.frame_numbers[~poses.posed].tolist())
                names = [n for n in ordered if frame_number(n) in unposed]
                # the mapper can add only frames with keypoints enough for a pose
                counts = keypoint_counts(db_path, names) if names else []
                grow = [
                    n
                    for n, c in zip(names, counts, strict=True)
                    if c >= conf.extend_min_num_inliers
                ]
                if grow:
                    t = time.perf_counter()
                    extended = extend_model(db_path, image_dir, sorted({*map_names, *grow}),
                                            models_dir / "0", work_dir / "extended", conf,
                                            camera is None)  # fmt: skip
                    steps.mark("extension", time.perf_counter() - t, ext_key,
                               unposed_before=len(unposed))  # fmt: skip
            if conf.extend and steps.done("extension", ext_key):
                timings["extension"] = steps.seconds("extension")
                merge_report: list[dict[str, Any]] = []
                if extended:  # the grown model first, the mapper's after it for what it lost
                    t = time.perf_counter()
                    poses, merge_report = merge_models(
                        [*extended, *models], ids, camera, frame_numbers, conf.camera_per_image
                    )
                    poses, report["localization"] = localize_unregistered(
                        poses, db_path, conf, matched
                    )
                    timings["localization"] = (
                        timings.get("localization", 0.0) + time.perf_counter() - t
                    )
                before = steps.info("extension").get("unposed_before")
                left = int(np.sum(~poses.posed))
                report["extension"] = {
                    "unposed_before": before,
                    "unposed_after": left,
                    "models": merge_report,
                }
                log.info("extension: %s frames unposed after localisation, %d after the "
                         "extension", before, left)  # fmt: skip
    return dataclasses.replace(
        poses, timings=timings, report=report, settings_hash=settings_hash(key, mapping_key)
    )
