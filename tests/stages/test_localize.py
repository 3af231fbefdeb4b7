"""localize: the depth source of the settings, given the loaded network or the truth."""

from __future__ import annotations

import numpy as np
import pytest

from egoloc.errors import InputError
from egoloc.geometry.camera import Camera
from egoloc.geometry.pose import look_at
from egoloc.geometry.sfm.record import ClipPoses
from egoloc.geometry.sim3 import Sim3
from egoloc.retrieval.result import QueryResponse, SelectedFrame
from egoloc.stages.localize import localize
from egoloc.vq3d import LocalizationConfig

CAM = Camera.pinhole(100.0, 100.0, 80.0, 60.0, 160, 120)
OBJECT = np.array([1.0, 2.0, 0.8])
EYES = np.array([[3.0, 0.0, 1.6], [2.5, -0.5, 1.6], [0.0, -1.0, 1.5], [0.5, 4.0, 1.6]])


def _scene() -> tuple[ClipPoses, QueryResponse, np.ndarray]:
    """Registered poses looking at the object, a response whose boxes are centred on it in
    frames 0-2 (query frame 3), and the object's z-depth in each frame."""
    poses = ClipPoses.unposed(np.arange(len(EYES)), CAM)
    poses.T_world_cam[:] = np.stack([look_at(e, OBJECT) for e in EYES])
    poses.source[:] = "mapper"
    poses.model_id[:] = 0
    poses.sim3 = Sim3.identity()
    z = np.array([(np.linalg.inv(T) @ np.r_[OBJECT, 1.0])[2] for T in poses.T_world_cam])
    selected = []
    for f in range(3):
        u, v = CAM.project((np.linalg.inv(poses.T_world_cam[f]) @ np.r_[OBJECT, 1.0])[:3])
        selected.append(SelectedFrame(f, (u - 5, v - 5, u + 5, v + 5), 0.9))
    n = 3
    response = QueryResponse(
        "clip", 0, "1", 3, np.arange(n), np.full(n, 0.1), np.zeros((n, 4)), selected
    )
    return poses, response, z


class FrameDepthNet:
    """A stand-in depth network: the frame's true object depth everywhere (the frame number is
    read from the image ``read_image`` gives)."""

    def __init__(self, z: np.ndarray):
        self.z = z

    def predict(self, image, input_size=None):
        return np.full(image.shape[:2], self.z[int(image[0, 0, 0])], np.float32)


def read_image(frame: int) -> np.ndarray:
    return np.full((CAM.height, CAM.width, 3), frame, np.uint8)


def test_the_given_network_gives_the_depth():
    poses, response, z = _scene()
    config = LocalizationConfig(depth="network", aggregation="mean")
    loc = localize(response, poses, config, read_image, depth_model=FrameDepthNet(z))
    np.testing.assert_allclose(loc.world, OBJECT, atol=1e-6)
    assert loc.frames == (0, 1, 2)
    with pytest.raises(InputError, match="'model'"):  # never loaded behind the caller's back
        localize(response, poses, config, read_image)


def test_the_truth_is_asked_only_by_the_true_depth():
    poses, response, z = _scene()
    asked = []

    def truth():
        asked.append(True)
        return {"depth_fn": lambda f: np.full((CAM.height, CAM.width), z[f], np.float32)}

    loc = localize(response, poses, LocalizationConfig(depth="true"), read_image, truth=truth)
    np.testing.assert_allclose(loc.world, OBJECT, atol=1e-6)
    assert asked == [True]
    localize(response, poses, LocalizationConfig(method="triangulate"), read_image, truth=truth)
    assert asked == [True]
