"""Poses, COLMAP conversion and world frames."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from egoloc.geometry.camera import Camera
from egoloc.geometry.pose import (
    R_SCAN_FROM_ANNOTATION,
    annotation_to_scan,
    camera_center,
    invert_pose,
    look_at,
    make_pose,
    pose_from_colmap,
    pose_to_colmap,
    rotation_about_axis,
    rotation_angle_deg,
    scan_to_annotation,
    transform_points,
)


def random_rotations(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3, 3) random rotations."""
    return rotation_about_axis(rng.normal(size=(n, 3)), rng.uniform(-180, 180, n))


def test_make_invert_transform_round_trip() -> None:
    rng = np.random.default_rng(0)
    T = make_pose(random_rotations(6, rng).reshape(2, 3, 3, 3), rng.normal(size=(2, 3, 3)))
    assert T.shape == (2, 3, 4, 4)
    np.testing.assert_allclose(T @ invert_pose(T), np.broadcast_to(np.eye(4), T.shape), atol=1e-12)
    points = rng.normal(size=(2, 3, 3))
    back = transform_points(invert_pose(T), transform_points(T, points))
    np.testing.assert_allclose(back, points, atol=1e-12)
    np.testing.assert_array_equal(camera_center(T), T[..., :3, 3])


def test_transform_points_hand_computed_and_broadcast() -> None:
    # 90 degrees about z, then +1 in x: (1, 0, 0) -> (0, 1, 0) + (1, 0, 0) = (1, 1, 0).
    T = make_pose(rotation_about_axis([0, 0, 1], 90.0), [1.0, 0.0, 0.0])
    np.testing.assert_allclose(transform_points(T, [1.0, 0.0, 0.0]), [1.0, 1.0, 0.0], atol=1e-15)
    # One (4, 4) pose against (5, 7, 3) points.
    assert transform_points(T, np.zeros((5, 7, 3))).shape == (5, 7, 3)
    with pytest.raises(ValueError, match=r"points: expected shape \(\.\.\., 3\)"):
        transform_points(T, np.zeros((5, 2)))


def test_rotation_about_axis_and_angle() -> None:
    R = rotation_about_axis([0, 0, 2.0], 90.0)
    np.testing.assert_allclose(R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)
    rng = np.random.default_rng(1)
    angles = np.array([0.0, 1e-6, 0.5, 30.0, 179.9, 180.0])
    Ra = random_rotations(len(angles), rng)
    Rb = Ra @ rotation_about_axis(rng.normal(size=(len(angles), 3)), angles)
    np.testing.assert_allclose(rotation_angle_deg(Ra, Rb), angles, atol=1e-9)


def test_annotation_to_scan_hand_computed() -> None:
    np.testing.assert_array_equal(annotation_to_scan([1.0, 2.0, 3.0]), [2.0, -1.0, 3.0])
    np.testing.assert_array_equal(scan_to_annotation([2.0, -1.0, 3.0]), [1.0, 2.0, 3.0])
    np.testing.assert_allclose(
        R_SCAN_FROM_ANNOTATION, rotation_about_axis([0, 0, 1], -90.0), atol=1e-15
    )
    pts = np.random.default_rng(2).normal(size=(4, 2, 3))
    np.testing.assert_allclose(scan_to_annotation(annotation_to_scan(pts)), pts)


def test_look_at() -> None:
    T = look_at([0.0, 0.0, 1.0], [3.0, 1.0, 1.0])
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R[:, 2], np.array([3.0, 1.0, 0.0]) / np.sqrt(10))  # z at target
    np.testing.assert_allclose(R[:, 1], [0.0, 0.0, -1.0], atol=1e-15)  # y down = -up
    assert R[2, 0] == 0.0  # x horizontal
    # The target is straight ahead: camera coordinates (0, 0, distance).
    np.testing.assert_allclose(
        transform_points(invert_pose(T), [3.0, 1.0, 1.0]), [0, 0, np.sqrt(10)], atol=1e-12
    )
    with pytest.raises(ValueError, match="parallel"):
        look_at([0, 0, 0], [0, 0, 5])
    with pytest.raises(ValueError, match="coincide"):
        look_at([1, 1, 1], [1, 1, 1])


def make_reconstruction(camera: Camera, cam_from_world: pycolmap.Rigid3d) -> pycolmap.Image:
    rec = pycolmap.Reconstruction()
    colmap_cam = camera.to_colmap()
    colmap_cam.camera_id = 1
    rec.add_camera_with_trivial_rig(colmap_cam)
    rec.add_image_with_trivial_frame(
        pycolmap.Image(name="f.jpg", camera_id=1, image_id=1), cam_from_world
    )
    return rec.images[1]


def test_colmap_pose_round_trip_and_projection() -> None:
    rng = np.random.default_rng(3)
    camera = Camera.radial_fisheye(316.8, 320.0, 240.0, 0.0574, 0.0022, 640, 480)
    T_world_cam = look_at([1.0, 2.0, 1.5], [4.0, -1.0, 0.5])
    rigid = pose_to_colmap(T_world_cam)
    np.testing.assert_allclose(pose_from_colmap(rigid), T_world_cam, atol=1e-12)
    image = make_reconstruction(camera, rigid)
    np.testing.assert_allclose(pose_from_colmap(image), T_world_cam, atol=1e-12)
    np.testing.assert_allclose(image.projection_center(), camera_center(T_world_cam), atol=1e-12)
    # Points in front of the camera project identically through COLMAP and through us.
    cam_points = np.c_[rng.uniform(-1, 1, (20, 2)), rng.uniform(1, 4, 20)]
    world = transform_points(T_world_cam, cam_points)
    ours = camera.project(transform_points(invert_pose(T_world_cam), world))
    theirs = np.array([image.project_point(p) for p in world])
    np.testing.assert_allclose(ours, theirs, atol=1e-8)


def test_colmap_pose_rejects_non_rigid() -> None:
    with pytest.raises(ValueError, match="rotation"):
        pose_to_colmap(np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="no pose"):
        pose_from_colmap(pycolmap.Image(name="x.jpg"))
