"""localize_query: selected response frames -> one world point and its query-frame vector."""

from __future__ import annotations

import numpy as np
import pytest

from egoloc.errors import InputError
from egoloc.geometry.camera import Camera
from egoloc.geometry.depth import DepthEstimate
from egoloc.geometry.pose import look_at
from egoloc.geometry.sfm.record import ClipPoses
from egoloc.geometry.sim3 import Sim3
from egoloc.retrieval.result import QueryResponse, SelectedFrame
from egoloc.vq3d import LocalizationConfig, localize_query

CAM = Camera.pinhole(100.0, 100.0, 80.0, 60.0, 160, 120)
OBJECT = np.array([1.0, 2.0, 0.8])


def _poses(eyes: np.ndarray, model_id: np.ndarray | None = None, registered: bool = True):
    n = len(eyes)
    poses = ClipPoses.unposed(np.arange(n), CAM)
    poses.T_world_cam[:] = np.stack([look_at(e, OBJECT) for e in eyes])
    poses.source[:] = "mapper"
    poses.model_id[:] = 0 if model_id is None else model_id
    if registered:
        poses.sim3 = Sim3.identity()
    return poses


def _response(poses: ClipPoses, frames: list[int], scores: list[float], query_frame: int):
    """A response whose selected boxes are centred on the object's true projection."""
    selected = []
    for f, s in zip(frames, scores, strict=True):
        T = poses.T_world_cam[f]
        p = CAM.project((np.linalg.inv(T) @ np.r_[OBJECT, 1.0])[:3])
        selected.append(SelectedFrame(f, (p[0] - 5, p[1] - 5, p[0] + 5, p[1] + 5), s))
    n = query_frame
    return QueryResponse(
        "clip", 0, "1", query_frame, np.arange(n), np.full(n, 0.1), np.zeros((n, 4)), selected
    )


class TrueZ:
    """The exact z-depth of the object in each frame (optionally scaled, or missing)."""

    name = "test"

    def __init__(self, poses: ClipPoses, scale: float = 1.0, missing: tuple[int, ...] = ()):
        self.poses, self.scale, self.missing = poses, scale, missing

    def object_depth(self, frame, box, image=None):
        if frame in self.missing:
            return None
        z = (np.linalg.inv(self.poses.T_world_cam[frame]) @ np.r_[OBJECT, 1.0])[2]
        return DepthEstimate(self.scale * z, 1, self.name)


EYES = np.array(
    [[3.0, 0.0, 1.6], [2.5, -0.5, 1.6], [0.0, -1.0, 1.5], [-1.0, 0.5, 1.7], [0.5, 4.0, 1.6]]
)


def test_exact_depth_recovers_the_object_and_its_query_frame_vector():
    poses = _poses(EYES)
    resp = _response(poses, [0, 1, 2], [0.9, 0.5, 0.7], query_frame=4)
    loc = localize_query(resp, poses, TrueZ(poses), LocalizationConfig(aggregation="weighted"))
    np.testing.assert_allclose(loc.world, OBJECT, atol=1e-9)
    # in the query camera (eye 4 looks at the object): straight ahead at the eye distance
    np.testing.assert_allclose(loc.query, [0, 0, np.linalg.norm(EYES[4] - OBJECT)], atol=1e-9)
    assert loc.units == "metres" and loc.reason is None and loc.frames == (0, 1, 2)


def test_weighted_aggregation_of_wrong_depths_by_hand():
    # frame 0 reports twice the true depth (its point lies twice as far along its ray), frame 1
    # the true one: the score-weighted mean is (0.9 * p0 + 0.3 * object) / 1.2
    poses = _poses(EYES)
    far = 2.0

    class Mixed(TrueZ):
        def object_depth(self, frame, box, image=None):
            est = super().object_depth(frame, box, image)
            return DepthEstimate(est.depth * (far if frame == 0 else 1.0), 1, "x")

    resp = _response(poses, [0, 1], [0.9, 0.3], query_frame=4)
    loc = localize_query(resp, poses, Mixed(poses), LocalizationConfig(aggregation="weighted"))
    p0 = EYES[0] + far * (OBJECT - EYES[0])  # twice as far along the ray
    expected = (0.9 * p0 + 0.3 * OBJECT) / 1.2
    np.testing.assert_allclose(loc.world, expected, atol=1e-9)
    last = localize_query(resp, poses, Mixed(poses), LocalizationConfig(aggregation="last"))
    np.testing.assert_allclose(last.world, OBJECT, atol=1e-9)  # frame 1 is the latest


def test_triangulation_needs_no_depth():
    poses = _poses(EYES)
    resp = _response(poses, [0, 2, 3], [0.9, 0.8, 0.7], query_frame=4)
    loc = localize_query(resp, poses, None, LocalizationConfig(method="triangulate"))
    np.testing.assert_allclose(loc.world, OBJECT, atol=1e-6)


def test_triangulation_of_views_that_disagree_is_refused():
    """Two boxes of three on something else: least squares puts the point where no view sees
    it; a median reprojection error above the limit gives a null with the reason."""
    poses = _poses(EYES)
    resp = _response(poses, [0, 2, 3], [0.9, 0.8, 0.7], query_frame=4)
    x1, y1, x2, y2 = resp.selected[1].box
    resp.selected[1] = SelectedFrame(2, (x1 + 40, y1 + 25, x2 + 40, y2 + 25), 0.8)
    resp.selected[2] = SelectedFrame(3, (x1 - 40, y1 - 25, x2 - 40, y2 - 25), 0.7)
    loc = localize_query(resp, poses, None, LocalizationConfig(method="triangulate"))
    assert loc.world is None and "views disagree" in loc.reason
    lenient = LocalizationConfig(method="triangulate", max_reprojection_px=1e9)
    assert localize_query(resp, poses, None, lenient).world is not None


def test_unposed_query_frame_gives_a_world_point_but_no_query_vector():
    poses = _poses(EYES)
    poses.source[4] = "none"
    resp = _response(poses, [0, 1], [0.9, 0.5], query_frame=4)
    loc = localize_query(resp, poses, TrueZ(poses), LocalizationConfig())
    assert loc.world is not None and loc.query is None and loc.query_pose is None
    assert loc.reason == "query frame has no pose"


def test_frames_without_pose_depth_or_in_another_model_are_not_used():
    poses = _poses(EYES, model_id=np.array([0, 1, 0, 0, 0]))
    poses.source[2] = "none"
    resp = _response(poses, [0, 1, 2, 3], [0.9, 0.9, 0.9, 0.9], query_frame=4)
    loc = localize_query(resp, poses, TrueZ(poses, missing=(3,)), LocalizationConfig())
    assert loc.frames == (0,)  # 1: other model, 2: no pose, 3: no depth


def test_explicit_nulls_with_reasons():
    poses = _poses(EYES)
    empty = _response(poses, [], [], query_frame=4)
    loc = localize_query(empty, poses, TrueZ(poses), LocalizationConfig())
    assert loc.world is None and loc.query is None and "no response" in loc.reason
    nodepth = localize_query(
        _response(poses, [0], [0.9], 4), poses, TrueZ(poses, missing=(0,)), LocalizationConfig()
    )
    assert nodepth.world is None and "depth" in nodepth.reason
    one = localize_query(
        _response(poses, [0], [0.9], 4), poses, None, LocalizationConfig(method="triangulate")
    )
    assert one.world is None and "two" in one.reason


def test_unregistered_poses_say_reconstruction_units():
    poses = _poses(EYES, registered=False)
    loc = localize_query(_response(poses, [0], [0.9], 4), poses, TrueZ(poses), LocalizationConfig())
    assert loc.units == "reconstruction"


def test_bad_settings_are_named():
    with pytest.raises(InputError, match="aggregation"):
        LocalizationConfig(aggregation="median")
    with pytest.raises(InputError, match="method"):
        LocalizationConfig(method="guess")
