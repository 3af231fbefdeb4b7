"""Back-projection, query-frame vectors, box centres and triangulation."""

from __future__ import annotations

import numpy as np
import pytest

from egoloc.geometry.camera import Camera
from egoloc.geometry.localize import (
    backproject,
    box_center,
    box_extent,
    to_camera_frame,
    triangulate,
)
from egoloc.geometry.pose import (
    invert_pose,
    look_at,
    make_pose,
    rotation_about_axis,
    transform_points,
)

FISHEYE = Camera.radial_fisheye(316.8, 320.0, 240.0, 0.0574, 0.0022, 640, 480)
PINHOLE = Camera.pinhole(500.0, 500.0, 320.0, 240.0, 640, 480)


@pytest.mark.parametrize("camera", [FISHEYE, PINHOLE], ids=["fisheye", "pinhole"])
def test_backproject_then_project_returns_pixel_and_depth(camera: Camera) -> None:
    rng = np.random.default_rng(0)
    T = make_pose(
        rotation_about_axis(rng.normal(size=(50, 3)), rng.uniform(-90, 90, 50)),
        rng.normal(size=(50, 3)),
    )
    pixels = rng.uniform([0, 0], [640, 480], (50, 2))
    depth = rng.uniform(0.3, 6.0, 50)
    world = backproject(pixels, depth, camera, T)
    cam_pts = transform_points(invert_pose(T), world)
    np.testing.assert_allclose(cam_pts[:, 2], depth, atol=1e-12)
    np.testing.assert_allclose(camera.project(cam_pts), pixels, atol=1e-8)


def test_backproject_hand_computed_and_shared_pose() -> None:
    # Camera at (1, 2, 3) looking along world +x (look_at): camera z = +x, x = -y, y = -z.
    T = look_at([1.0, 2.0, 3.0], [5.0, 2.0, 3.0])
    # Pixel (570, 140): normalised (0.5, -0.2); depth 2 -> camera (1, -0.4, 2)
    # -> world (1, 2, 3) + 2 * x_w + 1 * (-y_w) + (-0.4) * (-z_w) = (3, 1, 3.4).
    out = backproject([[570.0, 140.0], [320.0, 240.0]], [2.0, 4.0], PINHOLE, T)
    np.testing.assert_allclose(out, [[3.0, 1.0, 3.4], [5.0, 2.0, 3.0]], atol=1e-12)


def test_backproject_invalid_depth_is_nan() -> None:
    out = backproject(np.full((3, 2), 100.0), [0.0, -1.0, np.nan], PINHOLE, np.eye(4))
    assert np.isnan(out).all()
    with pytest.raises(ValueError, match="broadcast"):
        backproject(np.zeros((3, 2)), np.ones(4), PINHOLE, np.eye(4))


def test_to_camera_frame_hand_computed() -> None:
    # Camera at (1, 0, 0), rotated 90 degrees about world z: camera x = world y,
    # camera y = -world x. World point (1, 2, 5): displacement (0, 2, 5) -> camera
    # (x, y, z) = (d . R[:, 0], d . R[:, 1], d . R[:, 2]) = (0*0 + 2*1, 0*-1 + 2*0, 5) = (2, 0, 5).
    T = make_pose(rotation_about_axis([0, 0, 1], 90.0), [1.0, 0.0, 0.0])
    np.testing.assert_allclose(to_camera_frame([1.0, 2.0, 5.0], T), [2.0, 0.0, 5.0], atol=1e-15)
    # The inverse of backproject: a point at depth 3 straight ahead.
    T2 = look_at([0.0, 0.0, 1.0], [4.0, 3.0, 1.0])
    np.testing.assert_allclose(to_camera_frame([2.4, 1.8, 1.0], T2), [0, 0, 3.0], atol=1e-12)


def test_box_center() -> None:
    np.testing.assert_array_equal(box_center([10.0, 20.0, 30.0, 60.0]), [20.0, 40.0])
    assert box_center(np.zeros((2, 5, 4))).shape == (2, 5, 2)
    with pytest.raises(ValueError, match="xyxy"):
        box_center([1.0, 2.0, 3.0])


def test_box_extent_hand_computed_and_the_inverse_of_projecting_an_extent() -> None:
    # 20 x 10 px at depth 2 with focal lengths (500, 250): 20 * 2 / 500 = 0.08 wide,
    # 10 * 2 / 250 = 0.08 tall
    np.testing.assert_allclose(
        box_extent([0.0, 0.0, 20.0, 10.0], 2.0, [500.0, 250.0]), [0.08, 0.08]
    )
    # the extent of a world-size (w, h) projected at depth z is its box: sides (w, h) f / z
    rng = np.random.default_rng(1)
    extent, depth = rng.uniform(0.05, 0.5, (30, 2)), rng.uniform(0.5, 6.0, 30)
    centre = rng.uniform(100, 300, (30, 2))
    half = extent * PINHOLE.focal / depth[:, None] / 2
    boxes = np.concatenate([centre - half, centre + half], axis=1)
    np.testing.assert_allclose(box_extent(boxes, depth, PINHOLE.focal), extent, rtol=1e-12)
    with pytest.raises(ValueError, match="xyxy"):
        box_extent([1.0, 2.0, 3.0], 1.0, PINHOLE.focal)


def test_triangulate_known_point_from_three_views() -> None:
    point = np.array([1.0, 2.0, 0.5])
    eyes = np.array([[-2.0, 0.0, 1.5], [0.0, -2.0, 1.6], [3.0, 0.0, 1.4]])
    T = look_at(eyes, point + [[0.1, 0.0, 0.0], [0.0, 0.2, 0.1], [-0.1, 0.0, 0.0]])
    pixels = FISHEYE.project(transform_points(invert_pose(T), point))
    est, errors = triangulate(pixels, FISHEYE, T)
    np.testing.assert_allclose(est, point, atol=1e-9)
    assert errors.shape == (3,) and errors.max() < 1e-6
    # Noisy pixels: Gauss-Newton lowers the error below the linear estimate and stays close.
    noisy = pixels + [[0.5, -0.3], [-0.4, 0.2], [0.1, 0.6]]
    est_n, err_n = triangulate(noisy, FISHEYE, T)
    assert np.linalg.norm(est_n - point) < 0.02
    assert np.sqrt((err_n**2).mean()) < np.sqrt(
        (np.array([0.5, 0.3, 0.4, 0.2, 0.1, 0.6]) ** 2).sum() / 3
    )


def test_triangulate_insufficient_baseline() -> None:
    point = np.array([0.0, 5.0, 0.0])
    same = look_at(np.zeros((2, 3)), np.stack([point, point + 0.1]))
    px = PINHOLE.project(transform_points(invert_pose(same), point))
    with pytest.raises(ValueError, match="baseline"):
        triangulate(px, PINHOLE, same)
    # 1 mm apart, 5 m away: parallax ~0.01 degrees.
    close = look_at([[0.0, 0.0, 0.0], [0.001, 0.0, 0.0]], np.stack([point, point]))
    px = PINHOLE.project(transform_points(invert_pose(close), point))
    with pytest.raises(ValueError, match="parallax"):
        triangulate(px, PINHOLE, close)
    with pytest.raises(ValueError, match="at least 2"):
        triangulate(px[:1], PINHOLE, close[:1])
