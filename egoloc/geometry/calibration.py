"""Self-calibration of a clip's camera when no intrinsics are given.

The sharpness of a frame is the variance of its Laplacian (grey levels 0-255, full
resolution). The window of ``SfMConfig.calib_num_frames`` contiguous frames (in frame-number
order) holding the most frames sharper than ``SfMConfig.calib_min_sharpness`` is chosen, and
its sharp frames are reconstructed (:func:`egoloc.geometry.sfm.reconstruction.reconstruct`,
no localisation) with a single ``SfMConfig.camera_model`` camera (``RADIAL_FISHEYE`` by
default) whose focal length and distortion the mapper refines from an initial guess. The
refined camera is the result. Too few sharp frames, or a model that poses too few of them, is
a :class:`~egoloc.geometry.sfm.config.SfMFailure` of the clip.

The result is cached in ``work_dir/calibration.json`` with the hash of its settings and inputs.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import ArrayLike
from tqdm import tqdm

from egoloc.errors import InputError
from egoloc.geometry.camera import Camera
from egoloc.geometry.sfm.config import SfMConfig, SfMFailure
from egoloc.geometry.sfm.reconstruction import reconstruct
from egoloc.utils.io import read_json, write_json

log = logging.getLogger("egoloc.calibration")

CALIBRATION_JSON = "calibration.json"


def laplacian_variance(image: np.ndarray) -> float:
    """Sharpness of an image: the variance of its Laplacian.

    Args:
        image: grey ``(H, W)`` or colour ``(H, W, 3)`` (any channel order), uint8 levels.

    Returns:
        The variance (higher is sharper; about 100 separates sharp from blurred frames of
        ordinary video).
    """
    image = np.asarray(image)
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim != 2:
        raise ValueError(f"image: expected (H, W) or (H, W, 3), got {image.shape}")
    return float(cv2.Laplacian(image.astype(np.float64), cv2.CV_64F).var())


def frame_sharpness(frames: Sequence[tuple[int, str | os.PathLike[str]]]) -> np.ndarray:
    """:func:`laplacian_variance` of every frame, shape ``(F,)``, in the order given.

    Raises:
        InputError: when a frame cannot be read.
    """
    out = np.empty(len(frames))
    for i, (_, path) in enumerate(tqdm(frames, desc="sharpness", unit="frame", leave=False)):
        image = cv2.imread(os.fspath(path), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise InputError(path, None, "a readable image file")
        out[i] = laplacian_variance(image)
    return out


def select_calibration_frames(
    frame_numbers: ArrayLike, sharpness: ArrayLike, conf: SfMConfig
) -> list[int]:
    """The sharp frames of the best window of ``conf.calib_num_frames`` contiguous frames.

    Args:
        frame_numbers: the clip's frames, shape ``(F,)``.
        sharpness: their sharpness, shape ``(F,)``.
        conf: ``calib_num_frames``, ``calib_min_sharpness``, ``calib_min_frames``.

    Returns:
        Frame numbers, sorted; the earliest window wins ties.

    Raises:
        SfMFailure: when the best window has fewer than ``conf.calib_min_frames`` sharp frames.
    """
    fn = np.asarray(frame_numbers, dtype=np.int64)
    sharp = np.asarray(sharpness, dtype=np.float64)
    if fn.shape != sharp.shape:
        raise ValueError(
            f"frame_numbers, sharpness: expected equal shapes, got {fn.shape}, {sharp.shape}"
        )
    order = np.argsort(fn, kind="stable")
    fn, ok = fn[order], sharp[order] > conf.calib_min_sharpness
    window = max(1, min(conf.calib_num_frames, len(fn)))
    counts = np.convolve(ok.astype(np.int64), np.ones(window, dtype=np.int64), mode="valid")
    start = int(np.argmax(counts)) if len(counts) else 0
    chosen = fn[start : start + window][ok[start : start + window]]
    if len(chosen) < conf.calib_min_frames:
        raise SfMFailure(
            f"too few sharp frames to calibrate: {len(chosen)} of {window} contiguous frames have "
            f"a variance of the Laplacian above {conf.calib_min_sharpness:g} "
            f"({conf.calib_min_frames} needed; {int(ok.sum())} sharp in the clip)"
        )
    return [int(f) for f in chosen]


def calibrate(
    frames: Sequence[tuple[int, str | os.PathLike[str]]],
    work_dir: str | os.PathLike[str],
    conf: SfMConfig,
) -> Camera:
    """Self-calibrate the camera of a clip (cached in ``work_dir/calibration.json``).

    Args:
        frames: ``(frame number, image path)`` of the clip's frames.
        work_dir: folder of the calibration reconstruction and its result.
        conf: settings (``calib_*``, ``camera_model``, ``initial_focal_factor``, features,
            matching, mapping).

    Returns:
        The refined camera.

    Raises:
        SfMFailure: too few sharp frames, no model, or a model posing fewer than
            ``conf.calib_min_registered`` of the chosen frames.
    """
    work_dir = Path(work_dir)
    frames = sorted((int(fn), Path(p)) for fn, p in frames)
    calib_conf = dataclasses.replace(conf, localize=False, map_every=1)  # its few frames all mapped
    key = calib_conf.fingerprint([(fn, str(p)) for fn, p in frames])
    cache = work_dir / CALIBRATION_JSON
    if cache.is_file():
        try:
            cached = read_json(cache)
            if isinstance(cached, dict) and cached.get("key") == key:
                return Camera.from_dict(cached["camera"], str(cache))
        except InputError:
            log.warning("%s: unreadable, calibrating again", cache)
    sharpness = frame_sharpness(frames)
    chosen = select_calibration_frames([fn for fn, _ in frames], sharpness, conf)
    log.info("self-calibration from %d sharp frames (%d..%d)", len(chosen), chosen[0], chosen[-1])
    subset = [(fn, p) for fn, p in frames if fn in set(chosen)]
    poses = reconstruct(subset, work_dir / "sfm", calib_conf, camera=None)
    posed = int(np.sum(poses.model_id == 0))
    if poses.camera is None or posed < conf.calib_min_registered * len(chosen):
        raise SfMFailure(
            f"self-calibration failed: the largest model poses {posed} of the {len(chosen)} "
            f"sharp frames ({conf.calib_min_registered:.0%} needed)"
        )
    camera = poses.camera
    write_json(
        cache,
        {
            "key": key,
            "camera": camera.to_dict(),
            "frames": chosen,
            "posed": posed,
            "sharpness_median": float(np.median(sharpness)),
            "timings": poses.timings,
        },
    )
    log.info("self-calibrated %s: %s", camera.model, np.round(camera.params, 4).tolist())
    return camera
