"""Self-calibration: sharpness, choice of the calibration window, and the recovered camera on
a small synthetic clip."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from egoloc.data.ego4d.intrinsics import load_intrinsics
from egoloc.data.synthetic.export import generate_world
from egoloc.data.synthetic.settings import WorldSettings
from egoloc.geometry.calibration import (
    CALIBRATION_JSON,
    calibrate,
    laplacian_variance,
    select_calibration_frames,
)
from egoloc.geometry.clip_poses import pose_clip
from egoloc.geometry.sfm.config import SfMConfig, SfMFailure
from egoloc.pipeline import clip_frames


def test_laplacian_variance_known_answer() -> None:
    image = np.zeros((5, 5), dtype=np.uint8)
    image[2, 2] = 10
    # Laplacian: -40 at the centre, +10 at its four neighbours, 0 elsewhere (mean 0)
    assert laplacian_variance(image) == pytest.approx((40**2 + 4 * 10**2) / 25)
    assert laplacian_variance(np.full((8, 8, 3), 77, dtype=np.uint8)) == 0.0


def test_blur_lowers_sharpness() -> None:
    rng = np.random.default_rng(0)
    image = (rng.random((64, 64)) > 0.5).astype(np.uint8) * 255
    blurred = cv2.GaussianBlur(image, (0, 0), 3.0)
    assert laplacian_variance(image) > 100 > laplacian_variance(blurred)
    with pytest.raises(ValueError, match="expected"):
        laplacian_variance(np.zeros((2, 2, 2, 2)))


def test_select_calibration_frames_takes_the_sharpest_window() -> None:
    frames = np.arange(100, 120)
    sharp = np.full(20, 50.0)
    sharp[[2, 11, 12, 13, 15, 17]] = 500.0
    conf = SfMConfig(calib_num_frames=8, calib_min_frames=3)
    # windows of 8: frames 110..117 hold 5 sharp frames (the most)
    assert select_calibration_frames(frames[::-1], sharp[::-1], conf) == [111, 112, 113, 115, 117]
    with pytest.raises(SfMFailure, match="too few sharp frames to calibrate: 5 of 8"):
        select_calibration_frames(frames, sharp, SfMConfig(calib_num_frames=8, calib_min_frames=6))
    # a clip shorter than the window uses all its frames
    short = select_calibration_frames(
        [3, 4, 5], [200.0, 10.0, 300.0], conf.__class__(calib_num_frames=100, calib_min_frames=2)
    )
    assert short == [3, 5]


@pytest.fixture(scope="module")
def fisheye_clip(tmp_path_factory):
    settings = WorldSettings(
        scenes=1,
        clips_per_scene=1,
        frames=36,
        queries_per_clip=0,
        difficulty="medium",
        width=320,
        height=240,
        renderings_per_scan=0,
    )
    manifest = generate_world(tmp_path_factory.mktemp("calib") / "world", 3, settings)
    (clip_uid,) = {p.name for p in manifest.frames.root.iterdir()}
    frames = clip_frames(manifest.frames, clip_uid)
    (scan,) = load_intrinsics(manifest.intrinsics).values()
    return frames, scan[(320, 240)]


@pytest.mark.slow
def test_calibrate_recovers_the_fisheye_camera(fisheye_clip, tmp_path) -> None:
    frames, truth = fisheye_clip
    conf = SfMConfig(calib_num_frames=30, calib_min_frames=20, max_num_features=2048)
    camera = calibrate(frames, tmp_path, conf)
    assert camera.model == "RADIAL_FISHEYE" and (camera.width, camera.height) == (320, 240)
    f, cx, cy, k1, k2 = camera.params
    assert f == pytest.approx(truth.f, rel=0.03)
    assert (cx, cy) == (160.0, 120.0)  # principal point held at the centre
    # the distortion it found bends rays like the true one over the image
    theta = np.linspace(0.05, 0.8, 16)
    bend = theta * (1 + k1 * theta**2 + k2 * theta**4) * f
    true_bend = theta * (1 + truth.k1 * theta**2 + truth.k2 * theta**4) * truth.f
    np.testing.assert_allclose(bend, true_bend, rtol=0.03)
    assert (tmp_path / CALIBRATION_JSON).is_file()
    assert calibrate(frames, tmp_path, conf) == camera  # cached


@pytest.mark.slow
def test_too_few_sharp_frames_fail_the_clip_only(fisheye_clip, tmp_path) -> None:
    frames, _ = fisheye_clip
    blurred = []
    for fn, path in frames:
        out = tmp_path / "blurred" / f"{fn:06d}.jpg"
        out.parent.mkdir(exist_ok=True)
        cv2.imwrite(str(out), cv2.GaussianBlur(cv2.imread(str(path)), (0, 0), 4.0))
        blurred.append((fn, out))
    poses = pose_clip(blurred, None, tmp_path / "work", SfMConfig(calib_min_frames=20))
    assert poses.failure.startswith("too few sharp frames to calibrate")
    assert not poses.posed.any() and poses.camera is None
    assert (tmp_path / "work" / "poses.json").is_file()
