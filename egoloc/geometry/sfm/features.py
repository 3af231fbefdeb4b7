"""SIFT features of a clip's images into its COLMAP database, with the camera they share
(known intrinsics, or :func:`initial_camera`'s guess that the mapper refines), or with a camera
each (``SfMConfig.camera_per_image``: the same guess, refined image by image).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pycolmap

from egoloc.geometry.camera import MODELS, Camera
from egoloc.geometry.sfm.config import SfMConfig
from egoloc.geometry.sfm.database import colmap_quiet, open_database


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
    new camera ``camera``, or with ``conf.camera_per_image`` each with a new camera of its own
    equal to ``camera``; images that already have features are skipped by pycolmap.

    Args:
        prior_focal: whether the camera's focal length is known (it seeds the mapper's
            initialisation; unknown focal lengths are guessed and refined). A fisheye guess
            is always used as a prior: COLMAP verifies fisheye pairs only through an essential
            matrix on the rays (without one, every pair fails verification).
    """
    if conf.first_octave is None:
        raise ValueError("extract_features: settings not decided for the clip (SfMConfig.for_clip)")
    cam = camera.to_colmap()
    cam.has_prior_focal_length = prior_focal or cam.is_perspective_fisheye()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera.model
    if conf.camera_per_image:
        reader.camera_params = ",".join(repr(float(v)) for v in camera.params)
        mode = pycolmap.CameraMode.PER_IMAGE
    else:
        with open_database(db_path) as db:
            reader.existing_camera_id = db.write_camera(cam)
        mode = pycolmap.CameraMode.SINGLE
    options = pycolmap.FeatureExtractionOptions()
    options.num_threads = conf.threads
    options.max_image_size = conf.max_image_size
    options.sift.max_num_features = conf.max_num_features
    options.sift.peak_threshold = conf.peak_threshold
    options.sift.first_octave = conf.first_octave
    with colmap_quiet():
        pycolmap.extract_features(
            db_path,
            image_dir,
            image_names=list(names),
            camera_mode=mode,
            reader_options=reader,
            extraction_options=options,
            device=pycolmap.Device.cpu,
        )
    if conf.camera_per_image:  # pycolmap takes given parameters as a known focal length
        wanted = set(names)
        with open_database(db_path) as db:
            ids = {image.camera_id for image in db.read_all_images() if image.name in wanted}
            for own in db.read_all_cameras():
                if own.camera_id in ids:
                    own.has_prior_focal_length = cam.has_prior_focal_length
                    db.update_camera(own)
