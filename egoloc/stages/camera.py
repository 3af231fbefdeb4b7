"""The known camera of a clip's frames: given intrinsics rescaled to the frames' resolution.

Ego4D gives each scan's intrinsics at one or more resolutions, and ``egoloc locate`` takes one
camera file; frames of another resolution of the same camera get the camera of the closest
aspect ratio scaled to them (:meth:`egoloc.geometry.camera.Camera.scaled`).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping

from egoloc.geometry.camera import Camera

log = logging.getLogger("egoloc.stages.camera")


def frames_camera(cameras: Mapping[tuple[int, int], Camera], width: int, height: int) -> Camera:
    """The camera of ``width x height`` frames.

    Args:
        cameras: per ``(width, height)``, the camera at that resolution (at least one).
        width, height: the frames' size, pixels.

    Returns:
        The camera of that size, else the one of the closest aspect ratio rescaled to it.
    """
    if (width, height) in cameras:
        return cameras[(width, height)]
    (w, h), camera = min(cameras.items(), key=lambda kv: abs(kv[0][0] / kv[0][1] - width / height))
    log.info("intrinsics for %dx%d rescaled from %dx%d", width, height, w, h)
    return camera.scaled(width, height)
