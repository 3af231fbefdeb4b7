"""frames_camera: the given intrinsics at the frames' resolution."""

from __future__ import annotations

import numpy as np

from egoloc.geometry.camera import Camera
from egoloc.stages.camera import frames_camera


def test_the_camera_of_the_size_else_the_closest_aspect_rescaled():
    wide = Camera.pinhole(100.0, 100.0, 80.0, 45.0, 160, 90)
    square = Camera.pinhole(50.0, 50.0, 50.0, 50.0, 100, 100)
    cameras = {(160, 90): wide, (100, 100): square}
    assert frames_camera(cameras, 160, 90) is wide
    half = frames_camera(cameras, 320, 180)
    assert (half.width, half.height) == (320, 180)
    np.testing.assert_allclose(half.params, wide.scaled(320, 180).params)
    assert frames_camera(cameras, 200, 200).width == 200
