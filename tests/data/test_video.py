"""Decoding a video into a 5 fps clip: sampling, rotation, resizing, caching, bad files."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from egoloc.data.video import INDEX_NAME, DecodedVideo, decode_video, upright, write_video
from egoloc.errors import InputError


def _frames(n: int, h: int = 48, w: int = 64) -> list[np.ndarray]:
    """Frames whose grey level encodes their index (4 levels a frame) and a white square in
    the top-left quadrant (so a rotation is visible)."""
    out = []
    for i in range(n):
        im = np.zeros((h, w, 3), np.uint8)
        im[:] = 4 * i
        im[4:16, 4:20] = 255
        out.append(im)
    return out


def _index_of(image: np.ndarray) -> int:
    """The source frame a decoded picture came from (its grey level away from the square)."""
    return int(round(float(np.median(image[30:, 30:])) / 4))


@pytest.fixture(scope="module")
def video30(tmp_path_factory) -> os.PathLike:
    """2 s at 30 fps."""
    path = tmp_path_factory.mktemp("v") / "clip.mp4"
    return write_video(_frames(60), path, fps=30)


def test_constant_rate_source_gives_every_sixth_frame(video30, tmp_path):
    d = decode_video(video30, tmp_path, progress=False)
    assert d.num_frames == 10 and d.decoder == "pyav"
    np.testing.assert_allclose(d.times, np.arange(10) / 5.0, atol=1e-6)
    assert [_index_of(d.read(k)) for k in range(10)] == list(range(0, 60, 6))
    assert (d.width, d.height) == (64, 48) and d.source_fps == pytest.approx(30.0)
    # the frames are a clip a FrameSource reads
    assert d.frames.frame_numbers(d.clip_uid) == list(range(10))
    assert d.frame_paths()[3] == (3, tmp_path / "video" / "000003.jpg")


def test_non_integer_rate_ratio_stays_within_half_a_source_frame(tmp_path):
    path = write_video(_frames(36), tmp_path / "v12.mp4", fps=12)  # 3 s
    d = decode_video(path, tmp_path / "out", progress=False)
    assert d.num_frames == 15
    assert np.all(np.abs(d.times - np.arange(15) / 5.0) <= 0.5 / 12 + 1e-9)
    assert np.all(np.diff(d.times) > 0)


def test_slow_source_keeps_every_frame(tmp_path):
    path = write_video(_frames(8), tmp_path / "v2.mp4", fps=2)
    d = decode_video(path, tmp_path / "out", progress=False)
    np.testing.assert_allclose(d.times, np.arange(8) / 2.0, atol=1e-6)


def test_display_rotation_is_applied_by_both_decoders(tmp_path):
    path = write_video(_frames(10), tmp_path / "rot.mp4", fps=5, rotation=90)
    expected = np.rot90(_frames(10)[4], 1)  # 90 degrees counter-clockwise
    for backend in ("pyav", "opencv"):
        d = decode_video(path, tmp_path / backend, backend=backend, progress=False)
        assert (d.width, d.height) == (48, 64) and d.decoder == backend
        assert np.abs(d.read(4).astype(int) - expected).mean() < 4


def test_upright_round_trip():
    im = np.arange(24, dtype=np.uint8).reshape(2, 4, 3)
    assert upright(im, 0) is im
    np.testing.assert_array_equal(upright(upright(im, 90), -90), im)
    np.testing.assert_array_equal(upright(im, 180), im[::-1, ::-1])


def test_max_side_shrinks_the_longer_side(video30, tmp_path):
    d = decode_video(video30, tmp_path, max_side=32, progress=False)
    assert (d.width, d.height) == (32, 24) and d.read(0).shape == (24, 32, 3)


def test_brightness_is_the_mean_grey_level(tmp_path):
    dark = [np.full((32, 32, 3), 10, np.uint8)] * 5
    d = decode_video(write_video(dark, tmp_path / "dark.mp4"), tmp_path / "o", progress=False)
    assert np.all(np.abs(d.brightness - 10) < 3)


def test_second_decode_is_read_from_the_index(video30, tmp_path):
    first = decode_video(video30, tmp_path, progress=False)
    stamp = (tmp_path / INDEX_NAME).stat().st_mtime_ns
    again = decode_video(video30, tmp_path, progress=False)
    assert (tmp_path / INDEX_NAME).stat().st_mtime_ns == stamp
    np.testing.assert_array_equal(again.times, first.times)
    assert DecodedVideo.load(tmp_path).num_frames == 10


def test_other_settings_replace_the_old_frames(video30, tmp_path):
    decode_video(video30, tmp_path, progress=False)
    d = decode_video(video30, tmp_path, fps=2.0, progress=False)
    assert d.num_frames == 4
    assert d.frames.frame_numbers(d.clip_uid) == list(range(4))  # no stale frame 4..9
    assert json.loads((tmp_path / INDEX_NAME).read_text())["fps"] == 2.0


def test_time_and_frame_lookups(video30, tmp_path):
    d = decode_video(video30, tmp_path, progress=False)
    assert d.frame_at(0.0) == 0 and d.frame_at(0.39) == 1 and d.frame_at(0.4) == 2
    assert d.frame_at(1.9) == 9 and d.time_of(9) == pytest.approx(1.8)
    assert d.duration == pytest.approx(1.8)
    with pytest.raises(InputError, match="--at"):
        d.frame_at(10.0)
    with pytest.raises(InputError, match="--at"):
        d.frame_at(-1.0)
    with pytest.raises(InputError, match="--at-frame.*0 to 9"):
        d.time_of(10)


def test_not_a_video_names_the_file(tmp_path):
    bad = tmp_path / "notes.mp4"
    bad.write_text("this is not a video\n" * 50)
    with pytest.raises(InputError, match=r"notes\.mp4.*video file"):
        decode_video(bad, tmp_path / "o", progress=False)
    image = tmp_path / "photo.png"
    import cv2

    cv2.imwrite(str(image), np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(InputError, match=r"photo\.png.*not a still image"):
        decode_video(image, tmp_path / "o", progress=False)


def test_missing_file_and_bad_settings(tmp_path):
    with pytest.raises(InputError, match="an existing video file"):
        decode_video(tmp_path / "nope.mp4", tmp_path / "o")
    (tmp_path / "x.mp4").write_bytes(b"\0")
    with pytest.raises(InputError, match="--fps"):
        decode_video(tmp_path / "x.mp4", tmp_path / "o", fps=0)
    with pytest.raises(InputError, match="--decoder"):
        decode_video(tmp_path / "x.mp4", tmp_path / "o", backend="gstreamer")


def test_write_video_refuses_odd_sizes_and_no_frames(tmp_path):
    with pytest.raises(ValueError, match="even"):
        write_video([np.zeros((5, 8, 3), np.uint8)], tmp_path / "o.mp4")
    with pytest.raises(ValueError, match="no frames"):
        write_video([], tmp_path / "o.mp4")
    assert not (tmp_path / "o.mp4").exists()
