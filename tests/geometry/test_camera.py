"""Camera models: round trips, agreement with pycolmap (the reference definitions), I/O."""

from __future__ import annotations

import json

import numpy as np
import pycolmap
import pytest

from egoloc.errors import InputError
from egoloc.geometry.camera import MODELS, Camera

W, H = 640, 480

CAMERAS = [
    Camera("SIMPLE_PINHOLE", W, H, [500.0, 320.0, 240.0]),
    Camera.pinhole(500.0, 510.0, 321.0, 239.0, W, H),
    Camera("SIMPLE_RADIAL", W, H, [500.0, 320.0, 240.0, -0.1]),
    Camera("RADIAL", W, H, [500.0, 322.0, 238.0, -0.1, 0.02]),
    # Ego4D's 1440x1080 fisheye (unict_Scooter mechanic_31) at 640x480: corners ~69 degrees.
    Camera.radial_fisheye(316.8, 320.0, 240.0, 0.0574, 0.0022, W, H),
    Camera("OPENCV", W, H, [500.0, 505.0, 320.0, 240.0, -0.1, 0.02, 0.001, -0.002]),
]
IDS = [c.model for c in CAMERAS]


def points_in_view(camera: Camera, n: int, rng: np.random.Generator) -> np.ndarray:
    """Random camera-frame points (n, 3) whose projections fall inside the image."""
    pix = rng.uniform([1.0, 1.0], [camera.width - 1.0, camera.height - 1.0], (n, 2))
    depth = rng.uniform(0.3, 8.0, n)
    return camera.unproject(pix) * depth[:, None]


def test_every_model_is_covered() -> None:
    assert sorted(IDS) == sorted(MODELS)


@pytest.mark.parametrize("camera", CAMERAS, ids=IDS)
def test_project_unproject_round_trip(camera: Camera) -> None:
    rng = np.random.default_rng(0)
    pix = rng.uniform([0.0, 0.0], [W, H], (500, 2))
    depth = rng.uniform(0.2, 10.0, 500)
    points = camera.unproject(pix) * depth[:, None]
    np.testing.assert_allclose(points[:, 2], depth, rtol=0, atol=1e-12)
    np.testing.assert_allclose(camera.project(points), pix, rtol=0, atol=1e-8)


def test_fisheye_wide_angles_round_trip() -> None:
    camera = CAMERAS[IDS.index("RADIAL_FISHEYE")]
    rng = np.random.default_rng(1)
    # Rays from the axis up to 85 degrees off it, in every direction.
    theta = np.radians(rng.uniform(0.0, 85.0, 400))
    phi = rng.uniform(0.0, 2 * np.pi, 400)
    rays = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
    points = rays * rng.uniform(0.5, 5.0, (400, 1))
    pix = camera.project(points)
    back = camera.unproject(pix) * points[:, 2:]
    np.testing.assert_allclose(back, points, rtol=1e-9, atol=1e-9)
    # Agrees with COLMAP's projection at these angles too.
    np.testing.assert_allclose(camera.to_colmap().img_from_cam(points), pix, atol=1e-8)


@pytest.mark.parametrize("camera", CAMERAS, ids=IDS)
def test_distort_undistort_round_trip_within_fov(camera: Camera) -> None:
    rng = np.random.default_rng(2)
    points = points_in_view(camera, 500, rng)
    xy = points[:, :2] / points[:, 2:]
    np.testing.assert_allclose(camera.undistort(camera.distort(xy)), xy, rtol=0, atol=1e-10)


@pytest.mark.parametrize("camera", CAMERAS, ids=IDS)
def test_agrees_with_pycolmap(camera: Camera) -> None:
    rng = np.random.default_rng(3)
    colmap = camera.to_colmap()
    assert colmap.model.name == camera.model
    np.testing.assert_array_equal(colmap.params, camera.params)
    assert (colmap.width, colmap.height) == (W, H)
    assert Camera.from_colmap(colmap) == camera
    points = points_in_view(camera, 300, rng)
    np.testing.assert_allclose(camera.project(points), colmap.img_from_cam(points), atol=1e-9)
    pix = rng.uniform([0.0, 0.0], [W, H], (300, 2))
    # pycolmap's own iterative undistortion stops at ~1e-11; ours is tighter.
    np.testing.assert_allclose(camera.unproject(pix)[:, :2], colmap.cam_from_img(pix), atol=1e-9)
    np.testing.assert_allclose(camera.K, colmap.calibration_matrix(), atol=0)


def test_intrinsics_hand_values() -> None:
    cam = Camera("OPENCV", W, H, [500.0, 505.0, 320.0, 241.0, -0.1, 0.02, 0.001, -0.002])
    np.testing.assert_array_equal(cam.focal, [500.0, 505.0])
    np.testing.assert_array_equal(cam.principal_point, [320.0, 241.0])
    np.testing.assert_array_equal(cam.K, [[500.0, 0.0, 320.0], [0.0, 505.0, 241.0], [0, 0, 1]])
    fish = Camera.radial_fisheye(180.0, 321.0, 239.0, 0.05, -0.01, W, H)
    np.testing.assert_array_equal(fish.focal, [180.0, 180.0])
    np.testing.assert_array_equal(fish.principal_point, [321.0, 239.0])


def test_pinhole_projection_hand_computed() -> None:
    cam = Camera.pinhole(500.0, 400.0, 320.0, 240.0, W, H)
    # (1, -0.5, 2) -> normalised (0.5, -0.25) -> (500*0.5+320, 400*-0.25+240) = (570, 140).
    np.testing.assert_allclose(cam.project([1.0, -0.5, 2.0]), [570.0, 140.0])
    np.testing.assert_allclose(cam.unproject([570.0, 140.0]), [0.5, -0.25, 1.0])


def test_fisheye_distortion_hand_computed() -> None:
    cam = Camera.radial_fisheye(100.0, 0.0, 0.0, 0.1, 0.01, W, H)
    # (u, v) = (1, 0): theta = atan(1) = pi/4, theta_d = theta (1 + 0.1 theta^2 + 0.01 theta^4).
    th = np.pi / 4
    np.testing.assert_allclose(cam.distort([1.0, 0.0]), [th * (1 + 0.1 * th**2 + 0.01 * th**4), 0])


def test_fisheye_pixels_beyond_90_degrees_are_nan() -> None:
    # f = 180: the corner's distorted angle 400 / 180 = 2.2 rad exceeds theta_d(90 degrees) =
    # 1.571 (1 + 0.05 * 1.571^2 - 0.01 * 1.571^4) = 1.669: no ray in front of the camera.
    cam = Camera.radial_fisheye(180.0, 320.0, 240.0, 0.05, -0.01, W, H)
    rays = cam.unproject([[0.0, 0.0], [320.0, 0.0]])
    assert np.isnan(rays[0, :2]).all() and np.isfinite(rays[1]).all()


def test_real_ego4d_intrinsics(ego4d_dir) -> None:
    data = json.loads((ego4d_dir / "scan_to_intrinsics_egoloc.json").read_text())
    rng = np.random.default_rng(6)
    for sizes in data.values():
        for size, p in sizes.items():
            width, height = (int(v.strip(" '")) for v in size.strip("()").split(","))
            cam = Camera.radial_fisheye(p["f"], p["cx"], p["cy"], p["k1"], p["k2"], width, height)
            pix = rng.uniform([0.0, 0.0], [width, height], (200, 2))
            points = cam.unproject(pix) * rng.uniform(0.5, 5.0, (200, 1))
            np.testing.assert_allclose(cam.project(points), pix, atol=1e-8)
            np.testing.assert_allclose(cam.to_colmap().img_from_cam(points), pix, atol=1e-8)


def test_points_behind_camera_are_nan() -> None:
    cam = CAMERAS[IDS.index("RADIAL_FISHEYE")]
    px = cam.project([[0.1, 0.2, -1.0], [0.1, 0.2, 0.0], [0.1, 0.2, 1.0]])
    assert np.isnan(px[:2]).all() and np.isfinite(px[2]).all()


def test_batch_dimensions() -> None:
    cam = CAMERAS[IDS.index("OPENCV")]
    points = np.random.default_rng(4).uniform([-1, -1, 1], [1, 1, 3], (2, 5, 3))
    assert cam.project(points).shape == (2, 5, 2)
    assert cam.unproject(cam.project(points)).shape == (2, 5, 3)
    assert cam.in_image(cam.project(points)).shape == (2, 5)
    with pytest.raises(ValueError, match="points_cam"):
        cam.project(np.zeros((4, 2)))


def test_undistort_beyond_fold_is_nan() -> None:
    # r_d = r (1 - 0.3 r^2) peaks at r = sqrt(1/0.9), r_d = 0.703: r_d = 1 has no preimage.
    cam = Camera("SIMPLE_RADIAL", W, H, [100.0, 320.0, 240.0, -0.3])
    out = cam.undistort([[1.0, 0.0], [0.5, 0.0]])
    assert np.isnan(out[0]).all() and np.isfinite(out[1]).all()


def test_in_image() -> None:
    cam = CAMERAS[0]
    pix = [[0.0, 0.0], [640.0, 480.0], [-0.01, 10.0], [10.0, 480.01], [np.nan, 1.0]]
    np.testing.assert_array_equal(cam.in_image(pix), [True, True, False, False, False])


def test_scaled_follows_pixel_centre_convention() -> None:
    cam = Camera("SIMPLE_RADIAL", W, H, [500.0, 320.0, 240.0, -0.1])
    half = cam.scaled(320, 240)
    np.testing.assert_array_equal(half.params, [250.0, 160.0, 120.0, -0.1])
    # Every point lands at exactly half its pixel coordinates: with pixel centres at +0.5, the
    # half image's top-left pixel centre (0.5, 0.5) is full-image (1, 1), the centre of the
    # 2x2 block it was averaged from.
    points = points_in_view(cam, 100, np.random.default_rng(5))
    np.testing.assert_allclose(half.project(points), cam.project(points) / 2, atol=1e-10)
    colmap = cam.to_colmap()
    colmap.rescale(320, 240)
    np.testing.assert_allclose(half.params, colmap.params)


def test_dict_round_trip_through_json() -> None:
    for cam in CAMERAS:
        assert Camera.from_dict(json.loads(json.dumps(cam.to_dict()))) == cam


def test_from_dict_bad_input_names_source_and_field() -> None:
    form = r"\{model, width, height, params\}"
    with pytest.raises(
        InputError, match=rf"cams\.json: params: expected a field of a camera {form}"
    ):
        Camera.from_dict({"model": "PINHOLE", "width": 2, "height": 2}, source="cams.json")
    with pytest.raises(InputError, match=rf"cams\.json: expected a camera object {form}, got"):
        Camera.from_dict([1, 2], source="cams.json")
    with pytest.raises(InputError, match="cams.json.*4 params"):
        Camera.from_dict(
            {"model": "PINHOLE", "width": 2, "height": 2, "params": [1, 2]}, source="cams.json"
        )


def test_invalid_cameras_raise() -> None:
    with pytest.raises(ValueError, match="FOV"):
        Camera("FOV", W, H, [1.0, 2.0, 3.0, 4.0, 5.0])
    with pytest.raises(ValueError, match="focal"):
        Camera.pinhole(-1.0, 1.0, 0.0, 0.0, W, H)
    with pytest.raises(ValueError, match="width"):
        Camera.pinhole(1.0, 1.0, 0.0, 0.0, 0, H)


def test_from_colmap_unsupported_model() -> None:
    cam = pycolmap.Camera(model="FOV", width=W, height=H, params=[300.0, 300.0, 320, 240, 0.5])
    with pytest.raises(ValueError, match="FOV"):
        Camera.from_colmap(cam)
