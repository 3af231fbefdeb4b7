"""Depth sources: hand-computed medians, noise statistics, the oracle, scale estimation."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest

from egoloc.errors import InputError
from egoloc.geometry.camera import Camera
from egoloc.geometry.depth import (
    DepthEstimate,
    NoisyDepth,
    RandomDepth,
    SfMPointsDepth,
    TrueDepth,
    box_pixel_mask,
    estimate_scale,
    shrink_box,
    widen_box,
)
from egoloc.geometry.pose import look_at, transform_points

CAMERA = Camera.pinhole(100.0, 100.0, 50.0, 40.0, width=100, height=80)


@dataclass
class FakeClipPoses:
    """The ClipPoses members the depth stage uses, filled by hand."""

    camera: Camera
    points3d: np.ndarray
    poses: dict[int, np.ndarray] = field(default_factory=dict)
    obs: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)

    def pose(self, frame_number: int) -> np.ndarray | None:
        return self.poses.get(frame_number)

    def observations(self, frame_number: int) -> tuple[np.ndarray, np.ndarray]:
        return self.obs.get(frame_number, (np.zeros((0, 2)), np.zeros(0, dtype=int)))


def clip_with_points(points_cam: np.ndarray, T_world_cam: np.ndarray, frame: int = 3):
    """A clip whose frame ``frame`` sees ``points_cam`` (camera coordinates) from a pose."""
    points_world = transform_points(T_world_cam, points_cam)
    clip = FakeClipPoses(CAMERA, points_world)
    clip.poses[frame] = T_world_cam
    clip.obs[frame] = (CAMERA.project(points_cam), np.arange(len(points_cam)))
    return clip


# A pose that is neither identity nor axis-aligned, so a wrong transform direction shows.
POSE = look_at(eye=[1.0, -2.0, 1.5], target=[3.0, 1.0, 0.5], up=[0.0, 0.0, 1.0])


def test_sfm_depth_median_of_points_in_box_ignores_others():
    # Pixels: (x, y) = 100 * (X/Z, Y/Z) + (50, 40). Inside box (30, 20, 70, 60): the first four.
    points_cam = np.array(
        [
            [0.0, 0.0, 2.0],  # pixel (50, 40)
            [0.3, 0.0, 3.0],  # (60, 40)
            [0.0, -0.4, 4.0],  # (50, 30)
            [-0.5, 0.5, 5.0],  # (40, 50)
            [3.0, 0.0, 10.0],  # (80, 40): outside the box
        ]
    )
    clip = clip_with_points(points_cam, POSE)
    est = SfMPointsDepth(clip).object_depth(3, [30.0, 20.0, 70.0, 60.0])
    assert est.depth == pytest.approx(3.5)  # median(2, 3, 4, 5)
    assert (est.support, est.source) == (4, "sfm")
    # central half of the box (40, 30, 60, 50) still holds all four (on its border)
    assert SfMPointsDepth(clip, shrink=0.5).object_depth(3, [30, 20, 70, 60]).support == 4
    # a box holding only the point at (80, 40)
    assert SfMPointsDepth(clip, min_points=1).object_depth(3, [75, 35, 85, 45]).depth == (
        pytest.approx(10.0)
    )


def test_sfm_depth_shrink_excludes_border_points():
    points_cam = np.array([[0.0, 0.0, 2.0], [0.1, 0.0, 4.0], [0.18, 0.0, 9.0]])  # x = 50, 52.5, 52
    clip = clip_with_points(points_cam, POSE)
    box = [40.0, 30.0, 60.0, 50.0]  # shrink 0.5 -> (45, 35, 55, 45): all three inside
    assert SfMPointsDepth(clip, min_points=1).object_depth(3, box).depth == pytest.approx(4.0)
    clip = clip_with_points(np.array([[0.0, 0.0, 2.0], [0.09, 0.0, 1.0]]), POSE)  # x = 50, 59
    assert SfMPointsDepth(clip, min_points=1).object_depth(3, box).support == 2
    est = SfMPointsDepth(clip, min_points=1, shrink=0.5).object_depth(3, box)
    assert est.support == 1 and est.depth == pytest.approx(2.0)


def test_sfm_depth_too_few_points_or_no_pose_gives_none():
    points_cam = np.array([[0.0, 0.0, 2.0], [0.3, 0.0, 3.0]])
    clip = clip_with_points(points_cam, POSE)
    assert SfMPointsDepth(clip, min_points=3).object_depth(3, [30, 20, 70, 60]) is None
    assert SfMPointsDepth(clip, min_points=2).object_depth(3, [30, 20, 70, 60]).depth == 2.5
    assert SfMPointsDepth(clip, min_points=1).object_depth(4, [30, 20, 70, 60]) is None  # no pose
    failed = FakeClipPoses(None, np.zeros((0, 3)))  # a failed clip: no camera, no poses
    image = np.zeros((80, 100, 3), np.uint8)
    assert SfMPointsDepth(failed).object_depth(0, [30, 20, 70, 60], image) is None


def test_sfm_depth_grows_a_box_that_holds_too_few_points():
    # pixels (50, 40) z=2, (60, 40) z=3 and (80, 40) z=10; the box (45, 35, 55, 45) holds one
    points_cam = np.array([[0.0, 0.0, 2.0], [0.3, 0.0, 3.0], [3.0, 0.0, 10.0]])
    clip = clip_with_points(points_cam, POSE)
    box = [45.0, 35.0, 55.0, 45.0]
    assert SfMPointsDepth(clip, min_points=2, grow=()).object_depth(3, box) is None
    # x2 -> (40, 30, 60, 50): (50, 40) and (60, 40) on its border -> median(2, 3)
    est = SfMPointsDepth(clip, min_points=2, grow=(2.0, 8.0)).object_depth(3, box)
    assert est.depth == pytest.approx(2.5) and est.support == 2
    # three points needed: x2 is not enough, x8 -> (10, 0, 90, 80) holds all three
    est = SfMPointsDepth(clip, min_points=3, grow=(2.0, 8.0)).object_depth(3, box)
    assert est.depth == pytest.approx(3.0) and est.support == 3


def test_sfm_depth_widens_a_tiny_box_to_the_minimum_window():
    # the camera is 100x80: min_window 0.1 is a 10 px window; points at (50, 40) z=2,
    # (60, 40) z=3 and (80, 40) z=10
    points_cam = np.array([[0.0, 0.0, 2.0], [0.3, 0.0, 3.0], [3.0, 0.0, 10.0]])
    clip = clip_with_points(points_cam, POSE)
    box = [54.0, 39.0, 56.0, 41.0]  # 2 px about (55, 40): x2 and x3 (6 px) hold no point
    assert SfMPointsDepth(clip, min_points=2, min_window=0.0).object_depth(3, box) is None
    # x2 widened to 10 px -> (50, 35, 60, 45): the two nearest points on its border
    est = SfMPointsDepth(clip, min_points=2).object_depth(3, box)
    assert est.depth == pytest.approx(2.5) and est.support == 2
    # the box itself is never widened: one point at its centre is enough for min_points=1
    clip = clip_with_points(
        np.array([[0.2, 0.0, 4.0], [0.0, 0.0, 2.0]]), POSE
    )  # (55, 40), (50, 40)
    est = SfMPointsDepth(clip, min_points=1).object_depth(3, box)
    assert est.depth == pytest.approx(4.0) and est.support == 1


def test_widen_box():
    np.testing.assert_allclose(widen_box([0, 0, 4, 30], 10), [-3, 0, 7, 30])
    np.testing.assert_allclose(widen_box([5, 5, 25, 25], 10), [5, 5, 25, 25])


def test_sfm_depth_rescales_observations_to_the_image_size():
    # The SfM camera is 100x80; the frame is 200x160 and the box is in its pixels.
    points_cam = np.array([[0.0, 0.0, 2.0], [0.3, 0.0, 3.0], [3.0, 0.0, 10.0]])
    clip = clip_with_points(points_cam, POSE)
    image = np.zeros((160, 200, 3), np.uint8)
    source = SfMPointsDepth(clip, min_points=1)
    est = source.object_depth(3, [60.0, 40.0, 140.0, 120.0], image)  # = (30, 20, 70, 60) at 1x
    assert est.support == 2 and est.depth == pytest.approx(2.5)


def test_sfm_depth_rejects_point_ids_outside_points3d():
    clip = clip_with_points(np.array([[0.0, 0.0, 2.0]]), POSE)
    clip.obs[3] = (clip.obs[3][0], np.array([5]))
    with pytest.raises(ValueError, match="index points3d"):
        SfMPointsDepth(clip).object_depth(3, [30, 20, 70, 60])


def test_box_pixel_mask_uses_pixel_centres():
    # Columns whose centres (i + 0.5) lie in [1.7, 3.4]: 2 only; rows in [0.6, 2.6]: 1, 2.
    mask = box_pixel_mask([1.7, 0.6, 3.4, 2.6], (5, 5))
    expected = np.zeros((5, 5), bool)
    expected[1:3, 2] = True
    np.testing.assert_array_equal(mask, expected)
    # a box thinner than a pixel: the pixel holding its centre (2.2, 3.9) -> column 2, row 3
    thin = box_pixel_mask([2.1, 3.8, 2.3, 4.0], (5, 5))
    assert thin.sum() == 1 and thin[3, 2]
    assert not box_pixel_mask([10, 10, 20, 20], (5, 5)).any()  # outside the image
    np.testing.assert_allclose(shrink_box([0, 0, 10, 4], 0.5), [2.5, 1.0, 7.5, 3.0])


def synthetic_depth(h: int = 40, w: int = 60):
    """Background at 5 m, an object (id 7) at 2 m in rows 10..19, columns 20..39, one NaN."""
    depth = np.full((h, w), 5.0, np.float32)
    ids = np.zeros((h, w), np.int32)
    depth[10:20, 20:40] = 2.0
    ids[10:20, 20:40] = 7
    depth[15, 30] = np.nan
    return depth, ids


def test_true_depth_object_pixels_with_id_map():
    depth, ids = synthetic_depth()
    # a loose box around the object: half of it is background
    box = [10.0, 5.0, 50.0, 25.0]
    oracle = TrueDepth(lambda f: depth, ids_fn=lambda f: ids, object_id=7)
    est = oracle.object_depth(0, box)
    assert est.depth == 2.0 and est.support == 10 * 20 - 1  # the NaN pixel is not valid
    # whole box without ids: background dominates (200 object pixels of 800)
    assert TrueDepth(lambda f: depth, shrink=1.0).object_depth(0, box).depth == 5.0
    # central patch (20, 10, 40, 20) is the object
    assert TrueDepth(lambda f: depth, shrink=0.5).object_depth(0, box).depth == 2.0
    # a box on the background only: no object pixel, the central patch gives 5 m
    assert oracle.object_depth(0, [0.0, 25.0, 20.0, 40.0]).depth == 5.0


def test_true_depth_checks_sizes():
    depth, ids = synthetic_depth()
    with pytest.raises(InputError, match="frame's size"):
        TrueDepth(lambda f: depth).object_depth(0, [0, 0, 10, 10], np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(ValueError, match="both"):
        TrueDepth(lambda f: depth, ids_fn=lambda f: ids)


class ConstantDepth:
    name = "const"

    def __init__(self, depth: float):
        self.depth = depth

    def object_depth(self, frame_number, box_xyxy, image=None):
        return DepthEstimate(self.depth, 5, self.name)


def test_noisy_depth_scale_and_shift_statistics():
    frames = range(4000)
    box = [0, 0, 1, 1]
    scaled = NoisyDepth(ConstantDepth(2.0), scale_sigma=0.1, shift_sigma=0.0, seed=1)
    ratios = np.array([scaled.object_depth(f, box).depth / 2.0 for f in frames])
    # mean 1 +- 4 standard errors (0.1 / sqrt(4000) = 0.0016); std within 5%
    assert abs(ratios.mean() - 1.0) < 0.0064
    assert ratios.std() == pytest.approx(0.1, rel=0.05)
    shifted = NoisyDepth(ConstantDepth(2.0), scale_sigma=0.0, shift_sigma=0.2, seed=1)
    diffs = np.array([shifted.object_depth(f, box).depth - 2.0 for f in frames])
    assert abs(diffs.mean()) < 0.0127 and diffs.std() == pytest.approx(0.2, rel=0.05)
    est = scaled.object_depth(5, box)
    assert est.source == "noisy:const" and est.support == 5


def test_noisy_depth_is_a_function_of_seed_and_frame():
    a = NoisyDepth(ConstantDepth(2.0), 0.1, 0.05, seed=3)
    forward = [a.object_depth(f, [0, 0, 1, 1]).depth for f in range(20)]
    backward = [a.object_depth(f, [0, 0, 1, 1]).depth for f in reversed(range(20))][::-1]
    assert forward == backward
    other = NoisyDepth(ConstantDepth(2.0), 0.1, 0.05, seed=4)
    assert forward != [other.object_depth(f, [0, 0, 1, 1]).depth for f in range(20)]
    # huge noise: the depth stays in front of the camera
    wild = NoisyDepth(ConstantDepth(1.0), 5.0, 5.0, seed=0)
    assert min(wild.object_depth(f, [0, 0, 1, 1]).depth for f in range(200)) >= 1e-3
    # a source that cannot tell stays silent
    none = NoisyDepth(TrueDepth(lambda f: np.full((4, 4), np.nan, np.float32)), 0.1, 0.0)
    assert none.object_depth(0, [0, 0, 4, 4]) is None


def test_random_depth_range_and_determinism():
    source = RandomDepth(low=0.5, high=4.0, seed=2)
    depths = np.array([source.object_depth(f, [0, 0, 1, 1]).depth for f in range(3000)])
    assert depths.min() >= 0.5 and depths.max() < 4.0
    assert depths.min() < 0.55 and depths.max() > 3.95  # the whole range is drawn
    assert depths.mean() == pytest.approx(2.25, abs=0.06)  # uniform: 1.01 / sqrt(3000) * 3
    assert source.object_depth(7, [0, 0, 1, 1]).depth == depths[7]
    assert source.object_depth(7, [0, 0, 1, 1]).support == 0
    with pytest.raises(ValueError):
        RandomDepth(low=2.0, high=1.0)


def scale_clip(scale: float, n_frames: int = 4, n_points: int = 30, outliers: float = 0.2):
    """A reconstruction in its own units and depth maps of the same scene in metres.

    Depth maps hold the metric depth ``scale * z`` at each observed point's pixel (NaN
    elsewhere), except a fraction ``outliers`` of the points, given a depth 10x too far.
    """
    rng = np.random.default_rng(0)
    clip = FakeClipPoses(CAMERA, np.zeros((0, 3)))
    maps, points = {}, []
    for f in range(n_frames):
        T = look_at(eye=rng.normal(size=3), target=[5.0, 0.0, 0.0] + rng.normal(size=3))
        cam_pts = np.column_stack(
            [rng.uniform(-0.4, 0.4, n_points), rng.uniform(-0.3, 0.3, n_points)]
        )
        z = rng.uniform(1.0, 6.0, n_points)
        cam_pts = np.column_stack([cam_pts * z[:, None], z])
        pixels = CAMERA.project(cam_pts)
        ids = np.arange(n_points) + len(points) * n_points
        points.append(transform_points(T, cam_pts))
        clip.poses[f] = T
        clip.obs[f] = (pixels, ids)
        m = np.full((CAMERA.height, CAMERA.width), np.nan, np.float32)
        metric = scale * z
        metric[: int(outliers * n_points)] *= 10.0
        cols, rows = np.floor(pixels).astype(int).T
        m[rows, cols] = metric
        maps[f] = m
    clip.points3d = np.concatenate(points)
    return clip, maps


def test_estimate_scale_recovers_a_known_scale_despite_outliers():
    clip, maps = scale_clip(scale=2.5)
    frames = [(f, None) for f in range(4)] + [(99, None)]  # frame 99 has no pose: skipped
    scale, n = estimate_scale(clip, TrueDepth(lambda f: maps[f]), frames)
    # 24 of 30 points per frame carry the exact ratio 2.5 (float32 maps: ~1e-7 relative)
    assert scale == pytest.approx(2.5, rel=1e-5)
    assert n == 4 * 30  # every observed point in front of a posed frame


def test_estimate_scale_too_few_points_gives_none():
    clip, maps = scale_clip(scale=2.5, n_frames=1, n_points=10)
    scale, n = estimate_scale(clip, TrueDepth(lambda f: maps[f]), [(0, None)], min_points=20)
    assert scale is None and n <= 10
    with pytest.raises(ValueError, match="depth_map"):
        estimate_scale(clip, ConstantDepth(1.0), [(0, None)])
