"""Mapping of a clip's matched images with COLMAP's incremental (the paper's settings) or
global mapper, every model kept (:func:`run_mapping`); the incremental mapper continued from
the largest model over frames left unposed (:func:`extend_model`); with a camera per image,
the cameras of a model whose focal lengths agree pooled into one (:func:`pool_intrinsics`); and
the models' merge into one result: models that share registered frames are aligned into the
largest one, the others stay separate, told apart by ``model_id`` (:func:`merge_models`).
"""

from __future__ import annotations

import logging
import os
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pycolmap

from egoloc.errors import InputError
from egoloc.geometry.camera import Camera
from egoloc.geometry.pose import pose_from_colmap
from egoloc.geometry.sfm.config import SfMConfig
from egoloc.geometry.sfm.database import colmap_quiet
from egoloc.geometry.sfm.record import ClipPoses, PosedFrame, assemble_poses
from egoloc.geometry.sim3 import Sim3

log = logging.getLogger("egoloc.sfm")

_Options = TypeVar("_Options", pycolmap.IncrementalPipelineOptions, pycolmap.GlobalPipelineOptions)


def _pipeline_options(
    opts: _Options, conf: SfMConfig, names: Sequence[str], min_model_size: int
) -> _Options:
    """``opts`` with the settings both mappers share: threads, seed, the images to map and the
    smallest model kept."""
    opts.num_threads = conf.threads
    opts.random_seed = conf.seed
    opts.image_names = list(names)
    opts.min_model_size = min_model_size
    opts.mapper.num_threads = conf.threads
    opts.mapper.random_seed = conf.seed
    return opts


def _mapping_options_incremental(
    conf: SfMConfig, names: Sequence[str], refine_intrinsics: bool
) -> pycolmap.IncrementalPipelineOptions:
    opts = _pipeline_options(
        pycolmap.IncrementalPipelineOptions(), conf, names, conf.min_model_size
    )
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
    return opts


def _mapping_options_global(
    conf: SfMConfig, names: Sequence[str], refine_intrinsics: bool
) -> pycolmap.GlobalPipelineOptions:
    opts = _pipeline_options(
        pycolmap.GlobalPipelineOptions(), conf, names, min(conf.min_model_size, 3)
    )
    mapper = opts.mapper
    mapper.bundle_adjustment.refine_focal_length = refine_intrinsics
    mapper.bundle_adjustment.refine_extra_params = refine_intrinsics
    mapper.bundle_adjustment.refine_principal_point = False
    mapper.global_positioning.use_gpu = False
    mapper.bundle_adjustment.ceres.use_gpu = False
    return opts


def focal_groups(focals: np.ndarray, tolerance: float) -> list[np.ndarray]:
    """Images whose focal lengths agree: sorted by focal length, a new group starts at the
    first one that exceeds its group's smallest by more than ``tolerance`` (a fraction), so no
    group spans more than that.

    Args:
        focals: one per image, pixels, shape ``(N,)``.

    Returns:
        The groups as indices into ``focals``, smallest focal lengths first.
    """
    values = np.asarray(focals, dtype=np.float64)
    groups: list[list[int]] = []
    for i in np.argsort(values, kind="stable").tolist():
        if not groups or values[i] > values[groups[-1][0]] * (1.0 + tolerance):
            groups.append([])
        groups[-1].append(i)
    return [np.asarray(g, dtype=np.int64) for g in groups]


def pool_intrinsics(rec: pycolmap.Reconstruction, tolerance: float) -> list[int]:
    """Give the registered images of a model with a camera each the median intrinsics of
    their :func:`focal_groups`, then bundle-adjust poses and points with the intrinsics held
    (the gauge fixed by three points; a model whose images share one camera is left as is).

    Returns:
        The groups' sizes, in the order of their focal lengths.
    """
    images = [image for image in rec.images.values() if image.has_pose]
    if len({image.camera_id for image in images}) < 2:
        return [len(images)] if images else []
    params = np.array([rec.cameras[image.camera_id].params for image in images])
    groups = focal_groups(params[:, 0], tolerance)
    for group in groups:
        median = np.median(params[group], axis=0).tolist()
        for i in group:
            rec.cameras[images[i].camera_id].params = median
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = False
    options.refine_principal_point = False
    options.refine_extra_params = False
    options.print_summary = False
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        config.add_image(image_id)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.THREE_POINTS)
    # the adjuster itself: pycolmap.bundle_adjustment logs its heading whatever the log level
    pycolmap.create_default_bundle_adjuster(options, config, rec).solve()
    return [len(g) for g in groups]


def _write_mapped(
    out_dir: Path,
    mapper: Callable[[Path], dict[int, pycolmap.Reconstruction]],
    pool_tolerance: float | None = None,
) -> list[pycolmap.Reconstruction]:
    """Run ``mapper`` (its output folder as argument) in a scratch folder and write the
    models it returns atomically to ``out_dir/<k>``, largest first; they are returned in that
    order. With ``pool_tolerance``, each model's intrinsics are pooled first
    (:func:`pool_intrinsics`)."""
    tmp = out_dir.with_name(out_dir.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    with colmap_quiet():
        models = mapper(tmp / "raw")
        ordered = sorted(models.values(), key=lambda r: -r.num_reg_images())
        if pool_tolerance is not None:
            for k, rec in enumerate(ordered):
                sizes = pool_intrinsics(rec, pool_tolerance)
                log.info("model %d: cameras of %s images by focal length", k,
                         " + ".join(map(str, sizes)))  # fmt: skip
    shutil.rmtree(tmp / "raw", ignore_errors=True)
    for k, rec in enumerate(ordered):
        (tmp / str(k)).mkdir()
        rec.write(tmp / str(k))
    shutil.rmtree(out_dir, ignore_errors=True)
    os.replace(tmp, out_dir)
    return ordered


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
    pycolmap.set_random_seed(conf.seed)
    pool = _pool_tolerance(conf, refine_intrinsics)
    if conf.mapper == "incremental":
        incremental = _mapping_options_incremental(conf, names, refine_intrinsics)
        return _write_mapped(
            out_dir,
            lambda raw: pycolmap.incremental_mapping(db_path, image_dir, raw, incremental),
            pool,
        )
    global_ = _mapping_options_global(conf, names, refine_intrinsics)
    return _write_mapped(
        out_dir, lambda raw: pycolmap.global_mapping(db_path, image_dir, raw, global_), pool
    )


def _pool_tolerance(conf: SfMConfig, refine_intrinsics: bool) -> float | None:
    """The focal length tolerance models are pooled with (a camera each, refined), else
    ``None``."""
    return conf.camera_group_tolerance if conf.camera_per_image and refine_intrinsics else None


def extend_model(
    db_path: Path,
    image_dir: Path,
    names: Sequence[str],
    model_dir: Path,
    out_dir: Path,
    conf: SfMConfig,
    refine_intrinsics: bool,
) -> list[pycolmap.Reconstruction]:
    """Continue the incremental mapper from the model in ``model_dir`` over the images
    ``names`` (its own and those to add), registering new ones with
    ``conf.extend_min_num_inliers`` and ``conf.extend_min_inlier_ratio``; the grown model is
    written atomically to ``out_dir/0`` and returned in a list (empty when the mapper gave
    none)."""
    opts = _mapping_options_incremental(conf, names, refine_intrinsics)
    opts.multiple_models = False
    opts.mapper.abs_pose_min_num_inliers = conf.extend_min_num_inliers
    opts.mapper.abs_pose_min_inlier_ratio = conf.extend_min_inlier_ratio
    pycolmap.set_random_seed(conf.seed)
    return _write_mapped(
        out_dir,
        lambda raw: pycolmap.incremental_mapping(
            db_path, image_dir, raw, opts, input_path=model_dir
        ),
        _pool_tolerance(conf, refine_intrinsics),
    )


def read_model(folder: Path) -> pycolmap.Reconstruction:
    """The COLMAP model in ``folder``.

    Raises:
        InputError: naming ``folder`` when COLMAP cannot read it (a file missing, cut short or
            changed).
    """
    try:
        return pycolmap.Reconstruction(folder)
    except (ValueError, IndexError, RuntimeError) as e:  # what pycolmap raises on bad files
        raise InputError(folder, None, "a COLMAP model as the mapper wrote it",
                         f"unreadable: {e}") from e  # fmt: skip


def load_models(out_dir: Path) -> list[pycolmap.Reconstruction]:
    """The models :func:`run_mapping` or :func:`extend_model` wrote, largest first.

    Raises:
        InputError: naming the model folder that COLMAP cannot read (their writes are atomic,
            so only from outside: :func:`read_model`).
    """
    if not out_dir.is_dir():
        return []
    return [
        read_model(out_dir / str(k))
        for k in sorted(int(p.name) for p in out_dir.iterdir() if p.name.isdigit())
    ]


def merge_models(
    models: Sequence[pycolmap.Reconstruction],
    frame_ids: dict[int, int],
    camera: Camera | None,
    frame_numbers: np.ndarray,
    own_cameras: bool = False,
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
        camera: the clip's intrinsics (``None``: taken from the largest model, refined; with
            ``own_cameras``, its first image's, what frames without their own fall back to).
        frame_numbers: every frame of the clip, shape ``(F,)`` (those without features in
            the database too: they get no pose).
        own_cameras: each frame keeps the intrinsics its model refined for its own camera
            (``ClipPoses.frame_cameras``; images with a camera each), else all have
            ``camera``.

    Returns:
        ``(poses, report)``: the mapper's poses (sources ``"mapper"`` or ``"none"``) and one
        JSON-friendly entry per model.
    """
    id_to_frame = {v: k for k, v in frame_ids.items()}
    if camera is None and models:
        cam_id = next(iter(models[0].images.values())).camera_id
        camera = Camera.from_colmap(models[0].cameras[cam_id])
    groups: list[int] = []  # index of the base model of each group
    posed: dict[int, PosedFrame] = {}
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
                group, to_group = g, Sim3.from_colmap(s)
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
            posed[fn] = PosedFrame(
                to_group.apply_pose(pose_from_colmap(image)),
                "mapper",
                group,
                np.array(image.get_observation_point2D_idxs(), dtype=np.int64),
                np.array([p.xy for p in observed], dtype=np.float64).reshape(-1, 2),
                np.array([index[int(p.point3D_id)] for p in observed], dtype=np.int64),
                camera=Camera.from_colmap(rec.cameras[image.camera_id]) if own_cameras else None,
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
    return assemble_poses(frame_numbers, posed, pts, pm, camera), report
